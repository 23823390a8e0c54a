//! Measurements as a calibration cell produces them, end to end through the CLI: another length
//! unit, an instrument's frame, targets whose place on the tool is not known.

use crate::util::{read_json, TestEnv};
use poe_calib_proto::{formats, urdf, Se3};
use std::path::Path;

/// `file` rewritten in metres (every length divided by 1000), stating `"length_unit": "m"` or
/// not at all.
fn in_metres(env: &TestEnv, file: &str, out: &str, state_unit: bool) -> String {
    let mut set = formats::load_measurements(Path::new(file), None).unwrap();
    set.scale_lengths(1e-3, &[false; 6]);
    set.length_unit = state_unit.then(|| "m".to_string());
    env.write(out, &formats::measurements_to_json(&set))
}

#[test]
fn metres_are_converted_when_stated_and_refused_when_not_and_degrees_are_named() {
    let env = TestEnv::new("units");
    let mm = env.simulate(
        "mm.json",
        "puma560-actual",
        20,
        &["--noise", "none", "--seed", "2"],
    );
    let stated = in_metres(&env, &mm, "m.json", true);
    let out = env.ok(&[
        "solve",
        "--model",
        "puma560-nominal",
        "--data",
        &stated,
        "--out",
        &env.path("c.json").display().to_string(),
        "--truth",
        "puma560-actual",
    ]);
    assert!(
        out.contains("lengths converted from m to the model's mm (x1000)"),
        "{out}"
    );
    let r = env.solve_json("puma560-nominal", &stated, &["--truth", "puma560-actual"]);
    assert!(
        r["zero_pose_distance"]["calibrated"].as_f64().unwrap() < 1e-6,
        "{r}"
    );

    let silent = in_metres(&env, &mm, "m-silent.json", false);
    let err = env.fails(&[
        "solve",
        "--model",
        "puma560-nominal",
        "--data",
        &silent,
        "--out",
        "x.json",
    ]);
    assert!(
        err.contains("m-silent.json")
            && err.contains("positions")
            && err.contains("look like m")
            && err.contains("--force"),
        "{err}"
    );
    // With --force it runs, and says what it is doing.
    let forced = env.run(&[
        "solve",
        "--model",
        "puma560-nominal",
        "--data",
        &silent,
        "--out",
        &env.path("f.json").display().to_string(),
        "--force",
    ]);
    assert!(String::from_utf8_lossy(&forced.stderr).contains("warning:"));

    let mut set = formats::load_measurements(Path::new(&mm), None).unwrap();
    for s in &mut set.samples {
        for q in &mut s.q[..6] {
            *q = q.to_degrees();
        }
    }
    let deg = env.write("deg.json", &formats::measurements_to_json(&set));
    let err = env.fails(&[
        "solve",
        "--model",
        "puma560-nominal",
        "--data",
        &deg,
        "--out",
        "x.json",
    ]);
    assert!(
        err.contains("deg.json") && err.contains("look like degrees") && err.contains("samples["),
        "{err}"
    );
}

/// The Puma as built, standing 3 m from the instrument and turned half a turn.
fn instrument_truth(env: &TestEnv) -> String {
    let mut m = poe_calib_proto::builtin::puma560_actual();
    let axis = nalgebra::Vector3::new(0.0, 0.2, 1.0).normalize();
    m.base = Se3::new(
        poe_calib_proto::lie::so3_exp(&(axis * std::f64::consts::PI)),
        nalgebra::Vector3::new(3000.0, 400.0, -250.0),
    );
    env.write("truth-in-instrument.json", &formats::model_to_json(&m))
}

#[test]
fn an_instruments_frame_is_estimated_and_the_corrected_urdf_stays_in_the_robots_frame() {
    let env = TestEnv::new("instrument");
    let p = |f: &str| env.path(f).display().to_string();
    let puma = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/puma560.urdf");
    env.ok(&[
        "import",
        "--urdf",
        puma,
        "--length-unit",
        "mm",
        "--out",
        &p("nominal.json"),
    ]);
    let truth = instrument_truth(&env);
    let data = env.simulate("data.json", &truth, 40, &["--seed", "8"]);
    let held = env.simulate("held.json", &truth, 60, &["--seed", "9"]);

    // Without the option the summary says the data are in another frame and names it.
    let out = env.ok(&[
        "solve",
        "--model",
        &p("nominal.json"),
        "--data",
        &data,
        "--out",
        &p("folded.json"),
    ]);
    assert!(
        out.contains("another frame") && out.contains("--base estimate"),
        "{out}"
    );

    let out = env.ok(&[
        "solve",
        "--model",
        &p("nominal.json"),
        "--data",
        &data,
        "--out",
        &p("cal.json"),
        "--base",
        "estimate",
        "--validate",
        &held,
    ]);
    assert!(out.contains("robot base in the measurement frame"), "{out}");
    assert!(!out.contains("another frame"), "{out}");
    let r = env.solve_json(
        &p("nominal.json"),
        &data,
        &["--base", "estimate", "--validate", &held],
    );
    assert_eq!(r["termination"], "converged", "{r}");
    // "Before" is the nominal registered into the instrument's frame: millimetres, not metres.
    let before = r["validation"]["initial"]["position_rms"].as_f64().unwrap();
    let after = r["validation"]["calibrated"]["position_rms"]
        .as_f64()
        .unwrap();
    assert!(
        before < 100.0 && after < before / 3.0,
        "before {before}, after {after}"
    );
    let cal = read_json(Path::new(&p("cal.json")));
    let t = cal["base"][0][3].as_f64().unwrap();
    assert!((t - 3000.0).abs() < 20.0, "{cal}");
    assert_eq!(
        cal["joints"][0]["name"], "joint1",
        "joint names come through: {cal}"
    );

    // The corrected URDF: the base pose is beside the overlay, not in the first joint, so every
    // joint origin stays within millimetres of the nominal's.
    env.ok(&[
        "export",
        "--model",
        &p("cal.json"),
        "--urdf",
        puma,
        "--length-unit",
        "mm",
        "--out",
        &p("corrected.urdf"),
        "--overlay",
        &p("overlay.json"),
    ]);
    let opts = urdf::UrdfOptions {
        length_unit: Some("mm".into()),
        ..Default::default()
    };
    let (_, nominal_chain) = urdf::load_urdf(Path::new(puma), &opts).unwrap();
    let (_, corrected_chain) = urdf::load_urdf(Path::new(&p("corrected.urdf")), &opts).unwrap();
    let mut worst = 0.0f64;
    for (a, b) in nominal_chain.joints.iter().zip(&corrected_chain.joints) {
        worst = worst.max((a.origin.trans - b.origin.trans).norm());
    }
    assert!(worst < 50.0, "a joint origin moved by {worst} mm");
    let overlay = read_json(Path::new(&p("overlay.json")));
    let bx = overlay["base"][0][3].as_f64().unwrap();
    assert!(
        (bx - 3.0).abs() < 0.02,
        "the overlay's base is in metres: {overlay}"
    );
}

#[test]
fn named_targets_are_estimated_from_the_cli() {
    let env = TestEnv::new("targets-cli");
    let data = env.simulate(
        "smr.json",
        "puma560-actual",
        30,
        &[
            "--position-only",
            "--tool-points",
            "40,0,30;-20,50,25;0,-45,60",
            "--named-targets",
            "--noise",
            "none",
        ],
    );
    let text = std::fs::read_to_string(&data).unwrap();
    assert!(
        text.contains("\"target\":\"t1\"") && !text.contains("\"point\""),
        "{}",
        &text[..400]
    );
    let out = env.ok(&[
        "solve",
        "--model",
        "puma560-nominal",
        "--data",
        &data,
        "--out",
        &env.path("c.json").display().to_string(),
    ]);
    for t in ["t1", "t2", "t3"] {
        assert!(out.contains(&format!("target      {t} at (")), "{out}");
    }
    let cal = read_json(&env.path("c.json"));
    assert_eq!(cal["targets"].as_array().unwrap().len(), 3, "{cal}");
    // The calibrated model knows its targets: the same data evaluate exactly against it.
    let r = env.solve_json(
        &env.path("c.json").display().to_string(),
        &data,
        &["--max-iterations", "1"],
    );
    assert!(
        r["before"]["position_rms"].as_f64().unwrap() < 1e-6,
        "{}",
        r["before"]
    );
}

/// The README's walk-through from a vendor URDF and a tracker export, run as written: its shell
/// block, in a directory that sees the repository's `examples/` and `tests/`.
#[test]
fn the_readme_tracker_walkthrough_runs_as_written() {
    let env = TestEnv::new("readme-tracker");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let section = readme
        .split("## From a vendor URDF and a tracker export to a corrected URDF")
        .nth(1)
        .expect("the README has the walk-through");
    let script = section
        .split("```sh\n")
        .nth(1)
        .and_then(|s| s.split("```").next())
        .expect("a sh block");
    let path = env.for_scripts();
    let out = std::process::Command::new("bash")
        .args(["-euo", "pipefail", "-c", script])
        .current_dir(env.path(""))
        .env("PATH", path)
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{script}\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("robot base in the measurement frame"),
        "{text}"
    );
    assert!(text.contains("target      SMR1 at ("), "{text}");
    // The calibrated model predicts the held-out tracker points to the noise (0.02 mm per
    // coordinate), and the nominal registered into the tracker's frame did not.
    let r = env.solve_json(
        &env.path("ur5.json").display().to_string(),
        &env.path("data.json").display().to_string(),
        &[
            "--base",
            "estimate",
            "--validate",
            &env.path("check.json").display().to_string(),
        ],
    );
    // The URDF's joint names come through to the report's parameters.
    let names: Vec<&str> = r["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p["name"].as_str())
        .collect();
    assert!(
        names.contains(&"shoulder_pan_joint.w.x") && names.contains(&"wrist_3_joint.v.z"),
        "{names:?}"
    );
    let v = &r["validation"];
    let (before, after) = (
        v["initial"]["position_rms"].as_f64().unwrap(),
        v["calibrated"]["position_rms"].as_f64().unwrap(),
    );
    assert!(
        after < 0.1 && before > 10.0 * after,
        "before {before} mm, after {after} mm"
    );
    for f in [
        "ur5-corrected.urdf",
        "ur5-corrected.overlay.json",
        "ur5-report.html",
    ] {
        assert!(env.path(f).exists(), "{f} was not written");
    }
    let corrected = std::fs::read_to_string(env.path("ur5-corrected.urdf")).unwrap();
    assert!(
        corrected.contains("<transmission"),
        "the vendor's blocks are kept"
    );
}
