//! `poe-calib import-data`, end to end: tracker and CMM exports (CSV, TSV) in every rotation form,
//! units, named targets, and errors that name the row and the column.

use crate::util::TestEnv;
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use poe_calib_client::{simulate, Noise, SimConfig};
use poe_calib_proto::{builtin, formats, lie, MeasurementSet, Target};
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// A checked-in file of `tests/data/csv/`.
fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/csv")
        .join(name)
}

fn load(path: &Path) -> MeasurementSet {
    formats::load_measurements(path, None).expect("the written file loads")
}

const PUMA_DEG: &str = "j1_deg,j2_deg,j3_deg,j4_deg,j5_deg,j6_deg";

/// The rounding of a value printed with `decimals` decimals, with room for the arithmetic.
fn rounding(decimals: i32) -> f64 {
    0.5 * 10f64.powi(-decimals) * (1.0 + 1e-4) + 1e-15
}

#[test]
fn acceptance_a_tracker_csv_in_metres_degrees_and_quaternions_round_trips() {
    let env = TestEnv::new("import-accept");
    let sim = simulate(
        &builtin::puma560_actual(),
        &SimConfig {
            poses: 60,
            seed: 11,
            ..Default::default()
        },
    );
    assert_eq!(sim.length_unit.as_deref(), Some("mm"));
    // A tracker-like layout: a preamble, a timestamp and a point id the import ignores, joint
    // angles in degrees with 6 decimals, metres and quaternions with 9.
    let mut csv = String::from(
        "# Exported by TrackerSuite 4.2 (simulated)\n\
         # Units: metres, degrees\n\
         \n\
         timestamp, point_id, j1_deg, j2_deg, j3_deg, j4_deg, j5_deg, j6_deg, x_m, y_m, z_m, \
         qw, qx, qy, qz\n",
    );
    for (i, s) in sim.samples.iter().enumerate() {
        let Target::Pose(p) = s.target else {
            panic!("a full-pose simulation")
        };
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p.rot));
        let t = p.trans / 1000.0;
        write!(
            csv,
            "2024-05-03T10:{:02}:{:02}.250Z,P{:04}",
            i / 60,
            i % 60,
            i + 1
        )
        .unwrap();
        for x in &s.q[..6] {
            write!(csv, ",{:.6}", x.to_degrees()).unwrap();
        }
        for x in [t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
            write!(csv, ",{x:.9}").unwrap();
        }
        csv.push('\n');
    }
    let input = env.write("scan.csv", &csv);
    let out = env.path("scan.json");
    let summary: serde_json::Value = serde_json::from_str(&env.ok(&[
        "import-data",
        "--csv",
        &input,
        "--joints",
        PUMA_DEG,
        "--angle-unit",
        "deg",
        "--position",
        "x_m,y_m,z_m",
        "--quaternion",
        "qw,qx,qy,qz",
        "--length-unit",
        "m",
        "--model",
        "puma560-nominal",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]))
    .expect("--json prints JSON");
    assert_eq!(summary["format"], "poe-calib-import-data/1");
    assert_eq!(summary["rows"], 60);
    assert_eq!(summary["samples"], 60);
    assert_eq!(summary["pose_samples"], 60);
    assert_eq!(summary["position_samples"], 0);
    assert_eq!(summary["length_unit"], "m");
    assert_eq!(summary["angle_unit"], "deg");
    assert_eq!(summary["reorthonormalised"], 0);
    assert_eq!(summary["targets"], serde_json::json!([]));

    let set = load(&out);
    assert_eq!(set.length_unit.as_deref(), Some("m"));
    assert_eq!(set.robot, "puma560-nominal");
    assert_eq!(set.n_joints, 6);
    assert_eq!(set.samples.len(), sim.samples.len());
    let angle_tol = rounding(6).to_radians();
    for (i, (got, want)) in set.samples.iter().zip(&sim.samples).enumerate() {
        for (a, b) in got.q.iter().zip(&want.q) {
            assert!((a - b).abs() <= angle_tol, "sample {i}: q {a} vs {b}");
        }
        let (Target::Pose(g), Target::Pose(w)) = (got.target, want.target) else {
            panic!("sample {i} is not a pose")
        };
        let dp = (g.trans - w.trans / 1000.0).amax();
        assert!(dp <= rounding(9), "sample {i}: position off by {dp:e} m");
        // Four quaternion components, each rounded, enter each entry of R at most twice.
        let dr = (g.rot - w.rot).amax();
        assert!(
            dr <= 8.0 * rounding(9),
            "sample {i}: rotation off by {dr:e}"
        );
        assert!(lie::Se3::orthonormality_error(&g.rot) < 1e-14);
    }
    // The stated unit is honoured: in the model's unit the positions are the simulated ones.
    let mut in_mm = set.clone();
    formats::convert_units(&mut in_mm, &builtin::puma560_nominal(), "scan.json").unwrap();
    for (got, want) in in_mm.samples.iter().zip(&sim.samples) {
        let (Target::Pose(g), Target::Pose(w)) = (got.target, want.target) else {
            panic!()
        };
        assert!((g.trans - w.trans).amax() <= 1000.0 * rounding(9));
    }

    // The text summary says what was read.
    let text = env.run(&[
        "import-data",
        "--csv",
        "scan.csv",
        "--joints",
        PUMA_DEG,
        "--angle-unit",
        "deg",
        "--position",
        "x_m,y_m,z_m",
        "--quaternion",
        "qw,qx,qy,qz",
        "--length-unit",
        "m",
        "--out",
        "again.json",
    ]);
    assert!(text.status.success());
    let err = String::from_utf8(text.stderr).unwrap();
    assert!(
        err.contains("wrote again.json: 60 samples (60 full poses) from scan.csv")
            && err.contains("lengths in m, angles converted from deg")
            && err.contains("no --model: every joint read as an angle"),
        "{err}"
    );
    assert_eq!(
        load(&env.path("again.json")).samples,
        set.samples,
        "the model changes nothing for revolute joints"
    );
}

#[test]
fn a_tsv_with_rotation_vectors_in_degrees_round_trips() {
    let env = TestEnv::new("import-rotvec");
    let sim = simulate(
        &builtin::puma560_actual(),
        &SimConfig {
            poses: 25,
            seed: 5,
            noise: Noise::None,
            ..Default::default()
        },
    );
    // Tab-separated, detected from the header; the rotation vector follows --angle-unit.
    let mut tsv = String::from("a1\ta2\ta3\ta4\ta5\ta6\tX\tY\tZ\tRx\tRy\tRz\n");
    for s in &sim.samples {
        let Target::Pose(p) = s.target else { panic!() };
        let w = lie::so3_log(&p.rot);
        let cells: Vec<String> = s.q[..6]
            .iter()
            .chain(&[w.x, w.y, w.z])
            .map(|x| format!("{:.8}", x.to_degrees()))
            .collect();
        let t: Vec<String> = p.trans.iter().map(|x| format!("{x:.6}")).collect();
        writeln!(
            tsv,
            "{}\t{}\t{}",
            cells[..6].join("\t"),
            t.join("\t"),
            cells[6..].join("\t")
        )
        .unwrap();
    }
    let input = env.write("pose.tsv", &tsv);
    let out = env.path("pose.json");
    env.ok(&[
        "import-data",
        "--csv",
        &input,
        "--joints",
        "a1,a2,a3,a4,a5,a6",
        "--angle-unit",
        "deg",
        "--position",
        "X,Y,Z",
        "--rotvec",
        "Rx,Ry,Rz",
        "--length-unit",
        "mm",
        "--out",
        out.to_str().unwrap(),
    ]);
    let set = load(&out);
    assert_eq!(set.length_unit.as_deref(), Some("mm"));
    let angle_tol = rounding(8).to_radians();
    for (got, want) in set.samples.iter().zip(&sim.samples) {
        let (Target::Pose(g), Target::Pose(w)) = (got.target, want.target) else {
            panic!()
        };
        for (a, b) in got.q.iter().zip(&want.q) {
            assert!((a - b).abs() <= angle_tol);
        }
        assert!((g.trans - w.trans).amax() <= rounding(6));
        // A rotation-vector error of e moves R by at most about 2 e per entry.
        assert!(
            (g.rot - w.rot).amax() <= 4.0 * angle_tol,
            "{}",
            g.rot - w.rot
        );
    }
}

#[test]
fn a_tracker_tsv_of_three_named_smrs_gives_named_targets() {
    let env = TestEnv::new("import-smr");
    let out = env.path("smr.json");
    let args = |out: &str| {
        vec![
            "import-data".to_string(),
            "--csv".into(),
            fixture("tracker_smr.tsv").display().to_string(),
            "--joints".into(),
            "J1 [deg],J2 [deg],J3 [deg],J4 [deg],J5 [deg],J6 [deg]".into(),
            "--angle-unit".into(),
            "deg".into(),
            "--position".into(),
            "X [mm], Y [mm], Z [mm]".into(),
            "--target".into(),
            "Point ID".into(),
            "--length-unit".into(),
            "mm".into(),
            "--out".into(),
            out.to_string(),
        ]
    };
    let a = args(out.to_str().unwrap());
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let run = env.run(&a);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let err = String::from_utf8(run.stderr).unwrap();
    assert!(
        err.contains("12 samples (12 positions of 3 named targets: SMR-A, SMR-B, SMR-C)"),
        "{err}"
    );
    let set = load(&out);
    let names: Vec<&str> = set.targets.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["SMR-A", "SMR-B", "SMR-C"]);
    assert!(set.targets.iter().all(|t| t.nominal.is_none()));
    // The file is a noise-free simulation with the nests at these places on the tool (see its
    // preamble): every imported sample is the truth's prediction, to the export's rounding (4
    // decimals: 0.9 um of joint angle over a lever of ~0.3 m, 50 nm of position).
    let truth = builtin::puma560_actual();
    let nests = [
        Vector3::new(0.0, 0.0, 60.0),
        Vector3::new(45.0, 0.0, 25.0),
        Vector3::new(0.0, 45.0, 25.0),
    ];
    for (i, s) in set.samples.iter().enumerate() {
        let Target::Named { position, target } = s.target else {
            panic!("sample {i} is not a named target")
        };
        assert_eq!(target, i % 3, "sample {i}");
        let predicted = truth.forward(&s.q[..6]).transform_point(&nests[target]);
        let d = (position - predicted).amax();
        assert!(d < 2e-3, "sample {i}: {d} mm from the truth");
    }

    // An empty target cell, and a ninth target, are refused with row and column. Line 15 is the
    // second row after the comment in the middle of the file.
    let text = std::fs::read_to_string(fixture("tracker_smr.tsv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines[14].contains("\tSMR-B\t3\t"), "{}", lines[14]);
    let edit = |line: usize, from: &str, to: &str| {
        let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        l[line - 1] = l[line - 1].replacen(from, to, 1);
        l.join("\n") + "\n"
    };
    env.write("tracker_smr.tsv", &edit(15, "\tSMR-B\t", "\t\t"));
    let a = args("x.json");
    let mut a: Vec<&str> = a.iter().map(String::as_str).collect();
    a[2] = "tracker_smr.tsv";
    let e = env.fails(&a);
    assert!(
        e.contains("tracker_smr.tsv: row 15, column \"Point ID\": empty"),
        "{e}"
    );
    let mut many = String::from("J1,J2,X,Y,Z,smr\n");
    for k in 1..=9 {
        writeln!(many, "0.1,0.2,1,2,3,nest{k}").unwrap();
    }
    env.write("many.csv", &many);
    let e = env.fails(&[
        "import-data",
        "--csv",
        "many.csv",
        "--joints",
        "J1,J2",
        "--position",
        "X,Y,Z",
        "--target",
        "smr",
        "--length-unit",
        "mm",
        "--out",
        "x.json",
    ]);
    assert!(
        e.contains("many.csv: row 10, column \"smr\": \"nest9\" would be target 9; at most 8"),
        "{e}"
    );
}

#[test]
fn cmm_rotation_matrices_with_6_decimals_are_repaired_and_counted_but_bad_ones_refused() {
    let env = TestEnv::new("import-matrix");
    let args = |csv: &str| {
        let mut a = crate::util::matrix_import_args(csv, "cmm.json");
        a.push("--json".into());
        a
    };
    let path = fixture("cmm_matrix.csv").display().to_string();
    let s: serde_json::Value =
        serde_json::from_str(&env.ok(&args(&path).iter().map(String::as_str).collect::<Vec<_>>()))
            .unwrap();
    assert_eq!(s["samples"], 5);
    assert_eq!(s["pose_samples"], 5);
    assert_eq!(s["reorthonormalised"], 5, "{s}");
    let set = load(&env.path("cmm.json"));
    let truth = builtin::puma560_actual();
    for (i, smp) in set.samples.iter().enumerate() {
        let Target::Pose(p) = smp.target else {
            panic!()
        };
        assert!(lie::Se3::orthonormality_error(&p.rot) < 1e-14, "sample {i}");
        let want = truth.forward(&smp.q[..6]);
        assert!((p.rot - want.rot).amax() < 1e-5, "sample {i}");
        assert!((p.trans - want.trans).amax() < 1e-4, "sample {i}");
    }
    // The text summary reports the count too.
    let run = env.run(&args(&path).iter().map(String::as_str).collect::<Vec<_>>()[..13]);
    let err = String::from_utf8(run.stderr).unwrap();
    assert!(err.contains("5 rotations re-orthonormalised"), "{err}");

    // One entry off by 1e-3 (pose 3, line 6: r22 0.236806 -> 0.237806) is not rounding.
    let text = std::fs::read_to_string(fixture("cmm_matrix.csv")).unwrap();
    assert_eq!(text.matches(",0.236806,").count(), 1);
    env.write("bad.csv", &text.replace(",0.236806,", ",0.237806,"));
    let e = env.fails(
        &args("bad.csv")
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(
        e.contains("bad.csv: row 6, columns \"r11\", ")
            && e.contains("\"r22\"")
            && e.contains("not orthonormal"),
        "{e}"
    );
    // A reflection is refused although it is orthonormal.
    let mirrored = text.replace(
        "0.999015,-0.043231,0.010029,",
        "-0.999015,0.043231,-0.010029,",
    );
    env.write("mirror.csv", &mirrored);
    let e = env.fails(
        &args("mirror.csv")
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(
        e.contains("mirror.csv: row 4, columns") && e.contains("reflection"),
        "{e}"
    );
}

#[test]
fn errors_name_the_file_the_row_and_the_column() {
    let env = TestEnv::new("import-errors");
    // Windows line ends, a comment and blank lines: rows are the lines an editor shows.
    let good = "# export\r\n\r\nJ1,J2,J3,X,Y,Z,note\r\n0.1,0.2,0.3,1,2,3,ok\r\n\r\n# pause\r\n0.4,0.5,0.6,4,5,6,\r\n";
    let base = [
        "import-data",
        "--csv",
        "scan.csv",
        "--joints",
        "J1,J2,J3",
        "--position",
        "X,Y,Z",
        "--length-unit",
        "mm",
        "--out",
        "scan.json",
    ];
    env.write("scan.csv", good);
    env.ok(&base);
    let set = load(&env.path("scan.json"));
    assert_eq!(set.samples.len(), 2);
    assert_eq!(
        set.samples[1].target.position(),
        Some(Vector3::new(4.0, 5.0, 6.0))
    );
    assert!(
        matches!(set.samples[1].target, Target::Position { point, .. } if point == Vector3::zeros())
    );

    let cases = [
        (
            ",0.5,",
            ",abc,",
            "scan.csv: row 7, column \"J2\": \"abc\" is not a number",
        ),
        (",0.5,", ",,", "scan.csv: row 7, column \"J2\": empty"),
        (
            ",0.5,",
            ",NaN,",
            "scan.csv: row 7, column \"J2\": \"NaN\" is not a finite number",
        ),
        (
            ",0.5,",
            ",inf,",
            "scan.csv: row 7, column \"J2\": \"inf\" is not a finite number",
        ),
        (
            ",4,5,",
            ",4,1e300,",
            "scan.csv: row 7, column \"Y\": 1e300 is out of range",
        ),
        (
            "0.4,0.5,0.6,4,5,6,",
            "0.4,0.5,0.6,4",
            "scan.csv: row 7: 4 fields, but the header (line 3) has 7",
        ),
        (
            "3,ok",
            "3,ok,5",
            "scan.csv: row 4: 8 fields, but the header (line 3) has 7",
        ),
    ];
    for (from, to, want) in cases {
        env.write("scan.csv", &good.replacen(from, to, 1));
        let e = env.fails(&base);
        assert!(e.contains(want), "{to}: {e}");
    }
    // A trailing delimiter is no shifted column.
    env.write(
        "scan.csv",
        &good
            .replace("ok\r\n", "ok,\r\n")
            .replace("6,\r\n", "6,,\r\n"),
    );
    env.ok(&base);

    env.write("scan.csv", good);
    let mut a = base;
    a[4] = "J1,j2,J4";
    let e = env.fails(&a);
    assert!(
        e.contains("scan.csv: no column \"j2\" in the header (line 3); did you mean \"J2\"?")
            && e.contains("\"J1\", \"J2\", \"J3\", \"X\", \"Y\", \"Z\", \"note\""),
        "{e}"
    );
    a[4] = "J1,J2,J3,J3";
    let e = env.fails(&a);
    assert!(e.contains("column \"J3\" is chosen twice"), "{e}");

    // A quaternion off unit norm by more than 1e-3 is a unit or column error.
    env.write(
        "q.csv",
        "J1,X,Y,Z,w,x,y,z\n0.1,1,2,3,1,0,0,0\n0.2,1,2,3,0.7071,0.7071,0,0\n0.3,1,2,3,0.9,0,0,0\n",
    );
    let mut a = base.to_vec();
    a[2] = "q.csv";
    a[4] = "J1";
    a.extend(["--quaternion", "w,x,y,z"]);
    let e = env.fails(&a);
    assert!(
        e.contains("q.csv: row 4, columns \"w\", \"x\", \"y\", \"z\": not a unit quaternion: its norm is 0.900000"),
        "{e}"
    );

    // The unit is never guessed; the input is never overwritten.
    let e = env.fails(&[&base[..7], &base[9..]].concat());
    assert!(e.contains("--length-unit"), "{e}");
    let mut a = base;
    a[10] = "scan.csv";
    let e = env.fails(&a);
    assert!(e.contains("is the input file"), "{e}");
    assert_eq!(std::fs::read_to_string(env.path("scan.csv")).unwrap(), good);
    // Rotations go with full poses only.
    let e = env.fails(&[&base[..], &["--target", "note", "--rotvec", "X,Y,Z"]].concat());
    assert!(e.contains("cannot be used with"), "{e}");
}

#[test]
fn a_prismatic_joint_stays_a_length_under_angle_unit_deg() {
    let env = TestEnv::new("import-scara");
    // SCARA: J3 is the quill, in mm (the --length-unit); J1, J2, J4 in degrees. Semicolons.
    env.write(
        "scara.csv",
        "J1;J2;J3;J4;X;Y;Z\n30;-45;120.5;90;400;100;50\n-10;20;35;-180;500;-50;20\n",
    );
    let args = |model: Option<&str>, joints: &str| {
        let mut a = vec![
            "import-data",
            "--csv",
            "scara.csv",
            "--delimiter",
            ";",
            "--joints",
            joints,
            "--angle-unit",
            "deg",
            "--position",
            "X,Y,Z",
            "--length-unit",
            "mm",
            "--out",
            "scara.json",
        ];
        if let Some(m) = model {
            a.extend(["--model", m]);
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let run = |a: Vec<String>| env.run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let out = run(args(Some("scara-nominal"), "J1,J2,J3,J4"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("prismatic joint 3 in mm"), "{err}");
    let set = load(&env.path("scara.json"));
    assert_eq!(set.robot, "scara-nominal");
    assert_eq!(set.length_unit.as_deref(), Some("mm"));
    let q = set.q(0);
    assert_eq!(q[2], 120.5, "the quill's value is a length, not converted");
    assert_eq!(set.q(1)[2], 35.0);
    assert!((q[0] - 30f64.to_radians()).abs() < 1e-15);
    assert!((q[1] + 45f64.to_radians()).abs() < 1e-15);
    assert!((q[3] - 90f64.to_radians()).abs() < 1e-15);
    // Without --model every joint is an angle, and the summary says so.
    let out = run(args(None, "J1,J2,J3,J4"));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no --model"));
    assert!((load(&env.path("scara.json")).q(0)[2] - 120.5f64.to_radians()).abs() < 1e-15);
    // The model checks the joint count.
    let out = run(args(Some("scara-nominal"), "J1,J2,J4"));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        !out.status.success()
            && err.contains("3 columns, but the model scara-nominal has 4 joints"),
        "{err}"
    );
}

#[test]
fn angles_that_do_not_fit_the_angle_unit_are_warned_about() {
    let env = TestEnv::new("import-warn");
    env.write("deg.csv", "J1,J2,X,Y,Z\n30,-120,1,2,3\n45,170,1,2,3\n");
    let out = env.run(&[
        "import-data",
        "--csv",
        "deg.csv",
        "--joints",
        "J1,J2",
        "--position",
        "X,Y,Z",
        "--length-unit",
        "mm",
        "--out",
        "o.json",
    ]);
    assert!(out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("warning: deg.csv: row 3: a joint angle of 170 with --angle-unit rad")
            && err.contains("--angle-unit deg"),
        "{err}"
    );
}

#[test]
fn help_documents_every_option_and_the_units() {
    let env = TestEnv::new("import-help");
    let help = env.ok(&["import-data", "--help"]);
    for needle in [
        "Usage: poe-calib import-data",
        "--csv",
        "--joints",
        "--angle-unit",
        "--position",
        "--quaternion",
        "--rotvec",
        "--matrix",
        "--target",
        "--length-unit",
        "--delimiter",
        "--model",
        "--robot",
        "--out",
        "--json",
        "never guessed",
        "every joint is read as an angle",
        "in --angle-unit",
    ] {
        assert!(help.contains(needle), "{needle}: {help}");
    }
}

#[test]
fn byte_order_marks_latin_1_headers_and_old_mac_line_ends_are_read() {
    let env = TestEnv::new("import-encoding");
    let args = |csv: &str, joints: &str| {
        [
            "import-data",
            "--csv",
            csv,
            "--joints",
            joints,
            "--angle-unit",
            "deg",
            "--position",
            "X,Y,Z",
            "--length-unit",
            "mm",
            "--out",
            "o.json",
        ]
        .map(String::from)
    };
    let run = |a: [String; 13]| env.run(&a.each_ref().map(String::as_str));
    // Excel's UTF-8 with a byte-order mark: the first column is still "J1".
    env.write("bom.csv", "\u{feff}J1,X,Y,Z\n90,1,2,3\n");
    assert!(run(args("bom.csv", "J1")).status.success());
    assert!((load(&env.path("o.json")).q(0)[0] - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    // A Windows tool's Latin-1 degree sign.
    std::fs::write(env.path("latin1.csv"), b"J1 [\xb0],X,Y,Z\n45,1,2,3\n").unwrap();
    let out = run(args("latin1.csv", "J1 [\u{b0}]"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Carriage returns alone end the lines: row numbers still count them.
    env.write("mac.csv", "# old export\rJ1,X,Y,Z\r1,1,2,3\r\r2,1,x,3\r");
    let out = run(args("mac.csv", "J1"));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("mac.csv: row 5, column \"Y\": \"x\" is not a number"),
        "{err}"
    );
}
