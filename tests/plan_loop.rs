//! The plan closes the loop: `plan --out` writes configurations, `simulate --poses FILE`
//! measures exactly those, `solve` calibrates from them, and `plan --samples` tops up a data set
//! already measured.

use crate::util::{read_json, TestEnv};
use serde_json::Value;

/// The joint configurations of a `poe-poses/1` file.
fn poses_of(path: &str) -> Vec<Vec<f64>> {
    let doc = read_json(std::path::Path::new(path));
    assert_eq!(doc["format"], "poe-poses/1", "{doc}");
    doc["q"]
        .as_array()
        .unwrap()
        .iter()
        .map(|q| {
            q.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}

/// The joint values of every sample of a `poe-measurements/1` file.
fn sample_qs(path: &str) -> Vec<Vec<f64>> {
    let doc = read_json(std::path::Path::new(path));
    doc["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            s["q"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}

/// `poe-calib plan --model puma560-nominal --count K --candidates 300 --seed 2 EXTRA.. --json`.
fn plan(env: &TestEnv, count: usize, extra: &[&str]) -> Value {
    let k = count.to_string();
    let mut args = vec![
        "plan",
        "--model",
        "puma560-nominal",
        "--count",
        &k,
        "--candidates",
        "300",
        "--seed",
        "2",
        "--json",
    ];
    args.extend_from_slice(extra);
    serde_json::from_str(&env.ok(&args)).expect("plan --json prints JSON")
}

/// `simulate --truth puma560-actual --poses POSES EXTRA.. --out OUT`; returns OUT.
fn simulate_at(env: &TestEnv, poses: &str, out: &str, extra: &[&str]) -> String {
    let out = env.path(out).display().to_string();
    let mut args = vec![
        "simulate",
        "--truth",
        "puma560-actual",
        "--poses",
        poses,
        "--out",
        &out,
    ];
    args.extend_from_slice(extra);
    env.ok(&args);
    out
}

#[test]
fn planned_configurations_are_simulated_exactly_and_calibrate() {
    let env = TestEnv::new("plan-loop");
    let poses = env.path("poses.json").display().to_string();
    let r = plan(&env, 12, &["--out", &poses]);
    assert_eq!(r["existing_samples"], 0, "{r}");
    let planned = poses_of(&poses);
    assert_eq!(planned.len(), 12);

    // Full poses with the paper's noise: one sample per planned configuration, in its order.
    let d = simulate_at(&env, &poses, "d.json", &["--seed", "7"]);
    assert_eq!(sample_qs(&d), planned);
    let s = env.solve_json("puma560-nominal", &d, &["--truth", "puma560-actual"]);
    assert_eq!(s["termination"], "converged", "{s}");
    let zpd = &s["zero_pose_distance"];
    assert!(
        zpd["calibrated"].as_f64().unwrap() < zpd["initial"].as_f64().unwrap() / 5.0,
        "{zpd}"
    );

    // Position-only with three targets, exact: every configuration measured at every target,
    // and the calibration recovers the truth exactly (so the joint values are the ones measured).
    let p = simulate_at(
        &env,
        &poses,
        "p.json",
        &[
            "--noise",
            "none",
            "--position-only",
            "--tool-points",
            "0,0,0;100,0,0;0,100,0",
        ],
    );
    let qs = sample_qs(&p);
    assert_eq!(qs.len(), 36);
    for (i, q) in qs.iter().enumerate() {
        assert_eq!(q, &planned[i / 3], "sample {i}");
    }
    let s = env.solve_json("puma560-nominal", &p, &["--truth", "puma560-actual"]);
    assert_eq!(s["termination"], "converged", "{s}");
    assert_eq!(s["problem"]["position_samples"], 36);
    let zpd = &s["zero_pose_distance"];
    assert!(zpd["calibrated"].as_f64().unwrap() < 1e-6, "{zpd}");

    // The same file and seed give the same data; a count still draws at random.
    let again = simulate_at(&env, &poses, "again.json", &["--seed", "7"]);
    assert_eq!(
        std::fs::read_to_string(&d).unwrap(),
        std::fs::read_to_string(&again).unwrap()
    );
    let drawn = simulate_at(&env, "12", "drawn.json", &["--seed", "7"]);
    assert_ne!(sample_qs(&drawn), planned);
}

/// Ten samples bunched about one configuration.
fn bunched_poses(env: &TestEnv) -> String {
    let base = [0.3, -0.5, 0.4, 0.2, -0.3, 0.6];
    let q: Vec<Vec<f64>> = (0..10)
        .map(|i| {
            base.iter()
                .enumerate()
                .map(|(j, x)| x + 0.01 * (((i * 7 + j * 3) % 5) as f64 - 2.0))
                .collect()
        })
        .collect();
    env.write(
        "bunched.json",
        &serde_json::json!({"format": "poe-poses/1", "robot": "puma560", "q": q}).to_string(),
    )
}

/// A measurement file with the samples of `a` and then those of `b`.
fn merged(env: &TestEnv, name: &str, a: &str, b: &str) -> String {
    let mut doc = read_json(std::path::Path::new(a));
    let more = read_json(std::path::Path::new(b))["samples"].clone();
    doc["samples"]
        .as_array_mut()
        .unwrap()
        .extend(more.as_array().unwrap().iter().cloned());
    env.write(name, &doc.to_string())
}

/// `log det F` of the samples of `data` (what a plan starting from them reports before its
/// first pick; same candidates, hence the same regularisation).
fn log_det_of(env: &TestEnv, data: &str) -> f64 {
    let r = plan(env, 1, &["--samples", data]);
    r["log_det_before"].as_f64().unwrap()
}

#[test]
fn plan_with_samples_tops_up_a_bunched_data_set() {
    let env = TestEnv::new("plan-samples");
    let bunched = bunched_poses(&env);
    let existing = simulate_at(&env, &bunched, "existing.json", &[]);
    let with_out = env.path("with.json").display().to_string();
    let without_out = env.path("without.json").display().to_string();
    let k = 6;
    let with = plan(&env, k, &["--samples", &existing, "--out", &with_out]);
    let without = plan(&env, k, &["--out", &without_out]);
    assert_eq!(with["existing_samples"], 10, "{with}");
    let (before, after) = (
        with["log_det_before"].as_f64().unwrap(),
        with["log_det_after"].as_f64().unwrap(),
    );
    assert!(after > before, "{with}");
    // The bunched samples carry information: the fresh plan starts from less.
    assert!(
        without["log_det_before"].as_f64().unwrap() < before,
        "{without}"
    );
    assert_ne!(with["chosen"], without["chosen"]);

    // Measured and added to the existing samples, the configurations planned for them give a
    // larger log det than those planned without them.
    let with_data = simulate_at(&env, &with_out, "with-d.json", &["--seed", "3"]);
    let without_data = simulate_at(&env, &without_out, "without-d.json", &["--seed", "3"]);
    let both_with = log_det_of(&env, &merged(&env, "both-with.json", &existing, &with_data));
    let both_without = log_det_of(
        &env,
        &merged(&env, "both-without.json", &existing, &without_data),
    );
    // The plan's own bookkeeping agrees with the information of the merged file.
    assert!(
        (both_with - after).abs() < 1e-6 * after.abs().max(1.0),
        "{both_with} vs {after}"
    );
    assert!(
        both_with > both_without + 1e-3,
        "with the samples {both_with}, without {both_without}"
    );

    // The predicted calibration counts the existing samples in: topping up the bunched set
    // identifies everything, and the text output says what it started from.
    assert_eq!(with["planned"]["rank"], 36, "{with}");
    let text = env.ok(&[
        "plan",
        "--model",
        "puma560-nominal",
        "--count",
        "6",
        "--candidates",
        "300",
        "--seed",
        "2",
        "--samples",
        &existing,
    ]);
    assert!(text.contains("added to 10 existing samples"), "{text}");
    assert!(
        text.contains(&format!("{before:.3} -> {after:.3}")),
        "{text}"
    );

    // Samples of another robot are refused as solve refuses them.
    let elbow = env.path("elbow.json").display().to_string();
    env.ok(&[
        "simulate",
        "--truth",
        "elbow3r-actual",
        "--poses",
        "5",
        "--out",
        &elbow,
    ]);
    let err = env.fails(&[
        "plan",
        "--model",
        "puma560-nominal",
        "--count",
        "2",
        "--samples",
        &elbow,
    ]);
    assert!(
        err.contains("elbow.json") && err.contains("6 joints"),
        "{err}"
    );
}

#[test]
fn bad_poses_files_name_the_file_and_the_field() {
    let env = TestEnv::new("plan-bad-poses");
    let out = env.path("x.json").display().to_string();
    let fails = |file: &str, text: &str| {
        let path = env.write(file, text);
        env.fails(&[
            "simulate",
            "--truth",
            "puma560-actual",
            "--poses",
            &path,
            "--out",
            &out,
        ])
    };
    let err = fails(
        "wrong-format.json",
        r#"{"format": "poe-measurements/1", "q": [[0, 0, 0, 0, 0, 0]]}"#,
    );
    assert!(
        err.contains("wrong-format.json: format:") && err.contains("poe-poses/1"),
        "{err}"
    );
    let err = fails("no-format.json", r#"{"q": [[0, 0, 0, 0, 0, 0]]}"#);
    assert!(err.contains("no-format.json: format: missing"), "{err}");
    let err = fails(
        "short.json",
        r#"{"format": "poe-poses/1", "q": [[0, 0, 0, 0, 0, 0], [0, 0, 0]]}"#,
    );
    assert!(
        err.contains("short.json: q[1]: 3 joint values") && err.contains("6 joints"),
        "{err}"
    );
    let err = fails(
        "nan.json",
        r#"{"format": "poe-poses/1", "q": [[0, 0, null, 0, 0, 0]]}"#,
    );
    assert!(
        err.contains("nan.json: q[0][2]") && err.contains("finite"),
        "{err}"
    );
    let err = fails(
        "huge.json",
        r#"{"format": "poe-poses/1", "q": [[0, 0, 0, 0, 1e300, 0]]}"#,
    );
    assert!(
        err.contains("huge.json: q[0][4]") && err.contains("out of range"),
        "{err}"
    );
    let err = fails(
        "text.json",
        r#"{"format": "poe-poses/1", "q": [[0, "a", 0, 0, 0, 0]]}"#,
    );
    assert!(
        err.contains("text.json: q[0][1]") && err.contains("not a number"),
        "{err}"
    );
    let err = fails("empty.json", r#"{"format": "poe-poses/1", "q": []}"#);
    assert!(err.contains("empty.json: q: no configurations"), "{err}");
    let err = fails("no-q.json", r#"{"format": "poe-poses/1"}"#);
    assert!(err.contains("no-q.json: q: missing"), "{err}");
    let err = fails("broken.json", r#"{"format": "poe-poses/1", "q": [[0,"#);
    assert!(err.contains("broken.json") && err.contains("JSON"), "{err}");
    let missing = env.path("missing.json").display().to_string();
    let err = env.fails(&[
        "simulate",
        "--truth",
        "puma560-actual",
        "--poses",
        &missing,
        "--out",
        &out,
    ]);
    assert!(err.contains("missing.json"), "{err}");
    let err = env.fails(&[
        "simulate",
        "--truth",
        "puma560-actual",
        "--poses",
        "2.5",
        "--out",
        &out,
    ]);
    assert!(err.contains("neither a whole number"), "{err}");
    assert!(!env.path("x.json").exists(), "nothing is written on error");
}
