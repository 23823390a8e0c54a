//! Drift watch end to end: a real daemon process, check batches pushed through the client
//! library, health in `status`, events received by a watcher in this process, automatic
//! recalibration on the recent window, and retention and `clear-samples` across `kill -9`.
//!
//! The measurements are a laser tracker's or CMM's as a cell produces them: full poses with
//! Gaussian noise of 0.05 mm per axis and 0.1 mrad per rotation component (the builtin Puma 560
//! is in millimetres), far below the drift the checks must reveal.

use crate::daemon::Served;
use poe_calib_client::{simulate, tilt_axis, Noise, Robot, SimConfig, Watcher};
use poe_calib_proto::wire::{CalibrateOptions, EventKind, Policy};
use poe_calib_proto::{builtin, PoeModel, Sample};
use std::time::{Duration, Instant};

/// The instrument's noise.
const NOISE: Noise = Noise::Gauss {
    pos: 0.05,
    rot: 1e-4,
};

/// The noise level a check can reach: the 3-D RMS of the position noise (sigma times root 3).
fn noise_level() -> f64 {
    0.05 * 3f64.sqrt()
}

fn samples(truth: &PoeModel, n: usize, seed: u64) -> Vec<Sample> {
    simulate(
        truth,
        &SimConfig {
            poses: n,
            noise: NOISE,
            seed,
            ..Default::default()
        },
    )
    .samples
}

/// The largest tool displacement a model change makes over `qs`.
fn max_displacement(a: &PoeModel, b: &PoeModel, qs: &[Sample]) -> f64 {
    qs.iter()
        .map(|s| {
            let n = a.dof();
            (a.forward(&s.q[..n]).trans - b.forward(&s.q[..n]).trans).norm()
        })
        .fold(0.0, f64::max)
}

fn health(robot: &Robot<'_>) -> poe_calib_proto::wire::Health {
    robot.status().expect("status").health
}

/// Waits for the robot's status to satisfy `done`.
fn wait_for(
    robot: &Robot<'_>,
    what: &str,
    done: impl Fn(&poe_calib_proto::wire::RobotStatus) -> bool,
) {
    let t = Instant::now();
    loop {
        let s = robot.status().expect("status");
        if done(&s) {
            return;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "{what}: still {s:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A robot registered on its nominal and calibrated on 60 poses of `truth`.
fn calibrated<'a>(client: &'a poe_calib_client::Client, name: &str, truth: &PoeModel) -> Robot<'a> {
    let robot = client
        .register_robot(name, &builtin::puma560_nominal())
        .expect("register");
    robot.push(&samples(truth, 60, 1)).expect("push");
    let cal = robot
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .expect("calibrate");
    assert_eq!(cal.version, 1);
    robot
}

#[test]
fn a_drifting_robot_is_caught_announced_and_recalibrated_from_its_recent_window() {
    let srv = Served::start("drift", &[]);
    let client = srv.client();
    let truth = builtin::puma560_actual();
    let robot = calibrated(&client, "cell-1", &truth);
    assert_eq!(health(&robot).state, "ok", "calibrated, no check yet");
    robot
        .set_policy(&Policy {
            auto_recalibrate: Some(true),
            window: Some(60),
            min_samples: Some(40),
            ..Default::default()
        })
        .expect("policy");
    let watcher = Watcher::open(&srv.ns.ns).expect("watcher");

    // Checks of the calibrated truth: ok, scored against version 1, near the noise level.
    for seed in 100..103 {
        robot
            .push_checks(&samples(&truth, 20, seed))
            .expect("checks");
    }
    let h = health(&robot);
    assert_eq!(h.state, "ok");
    assert_eq!(h.checked_version, Some(1));
    assert_eq!(h.checks, 3);
    let rms = h.check_rms.expect("a check RMS");
    assert!(
        rms < 1.5 * noise_level(),
        "check RMS {rms} against noise {}",
        noise_level()
    );
    assert!(h.threshold.expect("a threshold") > rms);
    assert!(h.last_check.expect("a time").ends_with('Z'));
    assert_eq!(
        robot.status().unwrap().samples,
        60,
        "checks are not fitting samples"
    );

    // The robot drifts: joint 2's axis tilts by 2 mrad. The cell keeps measuring.
    let drifted = tilt_axis(&truth, 1, 2e-3).expect("a revolute joint");
    let moved = max_displacement(&truth, &drifted, &samples(&truth, 200, 5));
    assert!(
        (0.5..3.0).contains(&moved),
        "the tilt moves the tool by up to {moved} mm"
    );
    robot
        .push(&samples(&drifted, 60, 2))
        .expect("recent samples");
    let mut turned = None;
    for k in 1..=3 {
        robot
            .push_checks(&samples(&drifted, 20, 200 + k))
            .expect("checks");
        // The point's state, not the robot's now: the automatic recalibration may already
        // have made a new version current (and started its test afresh, `ok`).
        let last = robot.accuracy().unwrap().pop().expect("a point");
        if last.state == "drifting" {
            turned = Some(k);
            break;
        }
    }
    let k = turned.expect("drifting within three check batches of 20");
    eprintln!("turned drifting after {k} check batch(es)");

    // A subscriber heard it, and then the automatic recalibration's new version.
    let (mut saw_drift, mut new_version) = (false, None);
    let t = Instant::now();
    while new_version.is_none() && t.elapsed() < Duration::from_secs(30) {
        for e in watcher.next_events(Duration::from_millis(500)).unwrap() {
            assert_eq!(e.robot, "cell-1");
            match e.kind {
                EventKind::Health { to, from, .. } if to == "drifting" => {
                    assert_eq!(from, "ok");
                    saw_drift = true;
                }
                EventKind::Version { version, reason } => {
                    assert!(saw_drift, "the version came after the drift event");
                    assert_eq!(reason, "drift");
                    new_version = Some(version);
                }
                EventKind::RecalibrationKept { reason } => panic!("recalibration kept: {reason}"),
                _ => {}
            }
        }
    }
    assert!(saw_drift, "a watcher received the health change");
    let v = new_version.expect("an automatic recalibration");
    assert_eq!(v, 2);
    let history = robot.history().unwrap();
    let h2 = history.iter().find(|h| h.version == 2).expect("version 2");
    assert_eq!(h2.reason, "drift");
    assert!(h2.current);
    assert_eq!(h2.samples, 60, "fitted on the recent window only");
    assert_eq!(history[1].reason, "requested");

    // Checks against the new version are back near the noise level, and the robot is ok.
    robot
        .push_checks(&samples(&drifted, 20, 300))
        .expect("checks");
    let h = health(&robot);
    assert_eq!(h.state, "ok");
    assert_eq!(h.checked_version, Some(2));
    let rms = h.check_rms.unwrap();
    assert!(
        rms < 1.5 * noise_level(),
        "check RMS {rms} after recalibration, noise level {}",
        noise_level()
    );
    // The accuracy record holds every point, with its version and state.
    let points = robot.accuracy().unwrap();
    assert_eq!(points.len() as u64, 3 + k + 1);
    assert!(points.iter().any(|p| p.state == "drifting"));
    assert_eq!(points.last().unwrap().version, 2);
}

/// The test's design: the drift test's decision boundary gives an in-control run length of
/// more than 1e5 batches (`engine::drift`), so 200 batches alarm with probability below 0.2 %;
/// the seeds are fixed, so this run is one draw, the same every time.
#[test]
fn two_hundred_check_batches_of_a_robot_that_holds_raise_no_alarm() {
    let srv = Served::start("drift-quiet", &[]);
    let client = srv.client();
    let truth = builtin::puma560_actual();
    let robot = calibrated(&client, "steady", &truth);
    let watcher = Watcher::open(&srv.ns.ns).expect("watcher");
    let mut worst: f64 = 0.0;
    for seed in 0..200 {
        robot
            .push_checks(&samples(&truth, 20, 10_000 + seed))
            .expect("checks");
        let h = health(&robot);
        assert_eq!(h.state, "ok", "a false alarm at batch {seed}: {h:?}");
        worst = worst.max(h.check_rms.unwrap());
    }
    eprintln!("200 check batches: worst batch RMS {worst:.4} mm");
    assert_eq!(health(&robot).checks, 200);
    let events = watcher.next_events(Duration::from_millis(200)).unwrap();
    assert!(
        events
            .iter()
            .all(|e| !matches!(e.kind, EventKind::Health { .. })),
        "no health event: {events:?}"
    );
}

#[test]
fn retention_clear_samples_and_checks_survive_kill_9() {
    let mut srv = Served::start("drift-durable", &[]);
    let truth = builtin::puma560_actual();
    let credential;
    {
        let client = srv.client();
        let robot = calibrated(&client, "kept", &truth);
        credential = robot.credential();
        robot.push_checks(&samples(&truth, 20, 50)).unwrap();
        // Retention: keep the last 100; 1500 more are trimmed at housekeeping.
        robot
            .set_policy(&Policy {
                keep: Some(100),
                ..Default::default()
            })
            .unwrap();
        robot.push(&samples(&truth, 1500, 3)).unwrap();
        wait_for(&robot, "retention", |s| s.samples == 100);
        // A fit on a window uses only the window.
        let cal = robot
            .calibrate(
                &CalibrateOptions {
                    window: Some(40),
                    ..Default::default()
                },
                |_, _| {},
            )
            .unwrap();
        assert_eq!(cal.version, 2);
        // A second robot forgets its samples and keeps its model.
        let other = calibrated(&client, "cleared", &truth);
        other.clear_samples().unwrap();
        assert_eq!(other.status().unwrap().samples, 0);
        other.push(&samples(&truth, 7, 9)).unwrap();
    }
    srv.d.kill9();
    srv.d.restart();
    let client = srv.client();
    let robot = client.robot("kept").unwrap().with_credential(credential);
    let s = robot.status().unwrap();
    assert_eq!(s.samples, 100, "the trim is durable");
    assert_eq!(s.policy.keep, Some(100), "the policy is durable");
    assert_eq!(s.model_version, 2);
    assert_eq!(
        robot.history().unwrap()[2].samples,
        40,
        "the window's version"
    );
    let points = robot.accuracy().unwrap();
    assert_eq!(points.len(), 1, "the accuracy record is durable");
    assert_eq!(points[0].version, 1);
    assert_eq!(
        s.health.state, "ok",
        "a new version is current; no check against it yet"
    );
    assert_eq!(s.health.checks, 0);
    let other = client.robot("cleared").unwrap();
    let s = other.status().unwrap();
    assert_eq!(s.samples, 7, "cleared, then 7 pushed");
    assert_eq!(s.model_version, 1, "the model history stays");
    // Checks kept in memory survive too: an automatic recalibration is judged on them.
    robot.push_checks(&samples(&truth, 20, 51)).unwrap();
    assert_eq!(robot.accuracy().unwrap().len(), 2);
    // The samples since a version: those stored after its solve started, counted across the
    // restart (the 100 kept are older than version 2).
    robot.push(&samples(&truth, 30, 52)).unwrap();
    let cal = robot
        .calibrate(
            &CalibrateOptions {
                since_version: Some(2),
                ..Default::default()
            },
            |_, _| {},
        )
        .unwrap();
    assert_eq!(cal.version, 3);
    assert_eq!(robot.history().unwrap()[3].samples, 30);
    let e = robot
        .calibrate(
            &CalibrateOptions {
                since_version: Some(9),
                ..Default::default()
            },
            |_, _| {},
        )
        .unwrap_err();
    assert!(e.to_string().contains("no version 9"), "{e}");
}

/// The verbs a cell's scripts use, on a CMM's CSV export (rad, mm, rotation matrices with 6
/// decimals, of the Puma as built): checks pushed from the CLI, health in `status --json`, an
/// event seen by `watch --json` in another process, the accuracy record as a report, the policy
/// and `clear-samples`.
#[test]
fn a_cmm_export_checks_from_the_command_line_and_a_watcher_process_sees_the_rollback() {
    let srv = Served::start("drift-cli", &[]);
    let (env, n) = (&srv.env, srv.ns.name().to_string());
    let ns = ["--namespace", n.as_str()];
    let data = env.path("cal.json").display().to_string();
    env.ok(&[
        "simulate",
        "--truth",
        "puma560-actual",
        "--poses",
        "60",
        "--noise",
        "gauss:0.05,0.0001",
        "--seed",
        "4",
        "--out",
        &data,
    ]);
    let reg: serde_json::Value = serde_json::from_str(
        &env.ok(&[
            &[
                "register",
                "--robot",
                "arm",
                "--model",
                "puma560-nominal",
                "--threshold",
                "0.4",
                "--json",
            ],
            &ns[..],
        ]
        .concat()),
    )
    .unwrap();
    let cred = reg["credential"].as_str().unwrap().to_string();
    let with = |args: &[&str]| -> Vec<String> {
        [args, &ns[..], &["--robot", "arm", "--credential", &cred]]
            .concat()
            .into_iter()
            .map(String::from)
            .collect()
    };
    let ok = |args: Vec<String>| env.ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    ok(with(&["push", "--data", &data]));
    ok(with(&["calibrate"]));
    let checks = env.path("checks.json").display().to_string();
    ok(crate::util::cmm_import_args(&checks));
    let pushed: serde_json::Value =
        serde_json::from_str(&ok(with(&["push", "--check", "--data", &checks, "--json"]))).unwrap();
    assert_eq!(pushed["format"], "poe-calib-check/1");
    assert_eq!(pushed["checked"], 5);
    assert_eq!(pushed["health"]["state"], "ok", "{pushed}");
    assert_eq!(pushed["health"]["checked_version"], 1);
    // Noise-free poses of the truth against a calibration from 0.05 mm data: well under 0.1 mm.
    let rms = pushed["health"]["check_rms"].as_f64().unwrap();
    assert!(rms > 0.0 && rms < 0.1, "{pushed}");
    let status: serde_json::Value =
        serde_json::from_str(&env.ok(&[&["status", "--json"], &ns[..]].concat())).unwrap();
    let robot = &status["robots"][0];
    assert_eq!(robot["samples"], 60, "checks are not fitting samples");
    assert_eq!(robot["health"]["state"], "ok");
    assert_eq!(robot["policy"]["threshold"], 0.4, "set at register");
    assert_eq!(robot["health"]["threshold"], 0.4, "and in force");
    assert!(robot["health"]["last_check"]
        .as_str()
        .unwrap()
        .ends_with('Z'));

    // A watcher in another process hears the rollback.
    let mut watch = std::process::Command::new(env!("CARGO_BIN_EXE_poe-calib"))
        .args(
            [
                &[
                    "watch",
                    "--robot",
                    "arm",
                    "--json",
                    "--count",
                    "1",
                    "--seconds",
                    "30",
                ],
                &ns[..],
            ]
            .concat(),
        )
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // It subscribes once started: roll back until it has heard one (each rollback is an event).
    let t = Instant::now();
    let mut version = 0;
    while watch.try_wait().unwrap().is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "the watcher heard nothing"
        );
        ok(with(&["rollback", "--version", &version.to_string()]));
        version = 1 - version;
        std::thread::sleep(Duration::from_millis(200));
    }
    let out = watch.wait_with_output().unwrap();
    assert!(out.status.success());
    let line: serde_json::Value =
        serde_json::from_str(String::from_utf8(out.stdout).unwrap().trim()).unwrap();
    assert_eq!(line["event"], "rollback", "{line}");
    assert_eq!(line["robot"], "arm");
    assert!(line["time"].as_str().unwrap().ends_with('Z'));

    // The accuracy record as a page, and the history's reasons.
    let page = env.path("drift.html").display().to_string();
    let rep: serde_json::Value = serde_json::from_str(
        &env.ok(&[
            &["report", "--robot", "arm", "--out", &page, "--json"],
            &ns[..],
        ]
        .concat()),
    )
    .unwrap();
    assert_eq!(rep["points"], 1, "{rep}");
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(
        html.contains("<svg") && html.contains("requested"),
        "the chart and the versions"
    );
    let history: serde_json::Value = serde_json::from_str(
        &env.ok(&[&["history", "--robot", "arm", "--json"], &ns[..]].concat()),
    )
    .unwrap();
    let versions = &history["versions"];
    assert_eq!(versions[0]["reason"], "nominal");
    assert_eq!(versions[1]["reason"], "requested");
    assert!(versions[1]["check_rms"].as_f64().is_some());

    // A bad policy is refused, naming the field; a good one is in force.
    let e = env.fails(
        &with(&["policy", "--threshold=-1"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(e.contains("policy.threshold"), "{e}");
    let p: serde_json::Value = serde_json::from_str(&ok(with(&[
        "policy",
        "--keep",
        "100",
        "--threshold",
        "0.5",
        "--json",
    ])))
    .unwrap();
    assert_eq!(p["policy"]["keep"], 100);
    assert_eq!(p["policy"]["threshold"], 0.5);
    ok(with(&["clear-samples"]));
    let status: serde_json::Value =
        serde_json::from_str(&env.ok(&[&["status", "--json"], &ns[..]].concat())).unwrap();
    assert_eq!(status["robots"][0]["samples"], 0);
}

/// Events until `want` returns true for one (or 30 s pass).
fn events_until(w: &Watcher, want: impl Fn(&EventKind) -> bool) -> Vec<EventKind> {
    let (mut seen, t) = (Vec::new(), Instant::now());
    while t.elapsed() < Duration::from_secs(30) {
        for e in w.next_events(Duration::from_millis(300)).unwrap() {
            let done = want(&e.kind);
            seen.push(e.kind);
            if done {
                return seen;
            }
        }
    }
    panic!("not seen; events: {seen:?}")
}

#[test]
fn a_drifting_robot_with_too_few_samples_is_told_why_then_recalibrated_once_it_has_them() {
    let srv = Served::start("drift-later", &[]);
    let client = srv.client();
    let truth = builtin::puma560_actual();
    let robot = calibrated(&client, "short", &truth);
    robot
        .set_policy(&Policy {
            auto_recalibrate: Some(true),
            window: Some(50),
            min_samples: Some(100),
            ..Default::default()
        })
        .unwrap();
    let watcher = Watcher::open(&srv.ns.ns).expect("watcher");
    let drifted = tilt_axis(&truth, 1, 2e-3).unwrap();
    robot.push_checks(&samples(&drifted, 20, 400)).unwrap();
    let seen = events_until(&watcher, |k| {
        matches!(k, EventKind::RecalibrationKept { .. })
    });
    let Some(EventKind::RecalibrationKept { reason }) = seen.last() else {
        unreachable!()
    };
    assert!(
        reason.contains("60 samples stored, the policy needs 100"),
        "{reason}"
    );
    assert_eq!(health(&robot).state, "drifting");
    assert_eq!(robot.status().unwrap().model_version, 1, "nothing changed");
    // The cell measures the robot again; the next check tries again, on the fresh window.
    robot.push(&samples(&drifted, 50, 401)).unwrap();
    robot.push_checks(&samples(&drifted, 20, 402)).unwrap();
    let seen = events_until(&watcher, |k| matches!(k, EventKind::Version { .. }));
    assert_eq!(
        seen.last(),
        Some(&EventKind::Version {
            version: 2,
            reason: "drift".into()
        })
    );
    assert_eq!(robot.history().unwrap()[2].samples, 50);
    robot.push_checks(&samples(&drifted, 20, 403)).unwrap();
    let h = health(&robot);
    assert_eq!((h.state.as_str(), h.checked_version), ("ok", Some(2)));
    assert!(h.check_rms.unwrap() < 1.5 * noise_level(), "{h:?}");
}
