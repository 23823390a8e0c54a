//! The daemon end to end: a real `poe-calib serve` process, real shared memory, clients in this
//! process (the client library) and in child processes (the CLI).

use crate::util::{Daemon, RawClient, TestEnv, TestNs};
use poe_calib_client::{
    paper_dataset, perturb, simulate, Client, ClientError, ClientOptions, Credential, Noise,
    SimConfig, SolveProgress,
};
use poe_calib_proto::formats::{load_model, model_to_json};
use poe_calib_proto::wire::{CalibrateOptions, ErrorCode};
use poe_calib_proto::{builtin, PoeModel, Sample};
use poe_calib_server::engine::{calibrate, Fixed, Loss, SolveOptions};
use std::time::{Duration, Instant};

pub(crate) fn connect(ns: &TestNs) -> Client {
    Client::connect_with(
        &ns.ns,
        ClientOptions {
            timeout: Duration::from_secs(30),
            retransmit_after: Duration::from_millis(300),
        },
    )
    .expect("connect")
}

/// A daemon with its namespace and directory; fields drop in order (daemon first).
pub(crate) struct Served {
    pub d: Daemon,
    pub ns: TestNs,
    pub env: TestEnv,
}

impl Served {
    pub fn start(name: &str, extra: &[&str]) -> Served {
        let env = TestEnv::new(name);
        let ns = TestNs::new();
        let d = Daemon::start(&ns, &env.path("data"), extra);
        Served { d, ns, env }
    }

    pub fn client(&self) -> Client {
        connect(&self.ns)
    }
}

fn max_param_diff(a: &PoeModel, b: &PoeModel) -> f64 {
    let mut d: f64 = 0.0;
    for (ja, jb) in a.joints.iter().zip(&b.joints) {
        d = d.max((ja.screw - jb.screw).abs().max());
    }
    d.max((a.home.rot - b.home.rot).abs().max())
        .max((a.home.trans - b.home.trans).abs().max())
}

#[test]
fn round_trip_matches_an_offline_solve() {
    let srv = Served::start("roundtrip", &[]);
    let client = srv.client();
    let nominal = builtin::puma560_nominal();
    let robot = client.register_robot("r1", &nominal).unwrap();
    let data = paper_dataset(20, 7);
    let acks = robot.push(&data.samples).unwrap();
    assert_eq!(acks.iter().map(|a| a.stored).sum::<u32>(), 20);
    let mut iterations = 0;
    let got = robot
        .calibrate(&CalibrateOptions::default(), |it, _| iterations = it)
        .unwrap();
    assert_eq!(got.version, 1);
    assert!(iterations >= 1, "progress was reported");
    let offline = calibrate(&nominal, &data, &SolveOptions::default()).unwrap();
    let diff = max_param_diff(&got.model, &offline.model);
    assert!(diff < 1e-9, "daemon and offline solve differ by {diff:e}");
    assert_eq!(
        got.report["problem"]["rank"].as_u64(),
        Some(offline.report.problem.rank as u64)
    );
    // The stored model is what `model` returns, and the history has both versions.
    let (v, current) = robot.model(None).unwrap();
    assert_eq!(v, 1);
    assert!(max_param_diff(&current, &got.model) == 0.0);
    let h = robot.history().unwrap();
    assert_eq!(h.iter().map(|v| v.version).collect::<Vec<_>>(), vec![0, 1]);
    assert!(h[1].current && h[1].samples == 20);
    // A timeout too short for any solve is reported as such.
    assert!(matches!(
        robot.calibrate_within(
            &CalibrateOptions::default(),
            Duration::from_nanos(1),
            |_, _| {}
        ),
        Err(ClientError::Timeout(..))
    ));
    // The daemon still finishes that solve and stores it as version 2.
    let t = Instant::now();
    while robot.history().unwrap().len() < 3 {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "the abandoned calibration never landed"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // Rollback to the nominal, then forward again.
    robot.rollback(0).unwrap();
    assert_eq!(robot.model(None).unwrap().0, 0);
    assert!(matches!(
        robot.rollback(9),
        Err(ClientError::Daemon {
            code: ErrorCode::UnknownVersion,
            ..
        })
    ));
}

/// What a calibrating thread heard: its robot, and a progress report (`None`: it ended).
type Heard = (String, Option<SolveProgress>);

/// Calibrates `robot` from a client of its own on another thread, sending everything it hears
/// (then `None` for the end) to `heard`.
fn calibrate_on_a_thread(
    ns: &TestNs,
    robot: &str,
    credential: Credential,
    options: CalibrateOptions,
    heard: std::sync::mpsc::Sender<Heard>,
) -> std::thread::JoinHandle<Result<u32, ClientError>> {
    let (ns, robot) = (ns.ns.clone(), robot.to_string());
    std::thread::spawn(move || {
        let got = (|| {
            let client = Client::connect_with(
                &ns,
                ClientOptions {
                    timeout: Duration::from_secs(300),
                    retransmit_after: Duration::from_millis(300),
                },
            )?;
            let r = client.robot(&robot)?.with_credential(credential);
            r.calibrate_watching(&options, Duration::from_secs(300), |p| {
                let _ = heard.send((robot.clone(), Some(p)));
            })
        })();
        let _ = heard.send((robot.clone(), None));
        got.map(|c| c.version)
    })
}

#[test]
fn large_solves_queue_in_order_and_say_so_while_a_small_one_goes_ahead() {
    // One thread for large solves: the second and third large calibrations must wait, in order.
    let srv = Served::start("pool", &["--solver-threads", "1"]);
    let client = srv.client();
    let nominal = builtin::puma560_nominal();
    let mut credentials = Vec::new();
    for k in 1..=3 {
        let r = client
            .register_robot(&format!("big-{k}"), &nominal)
            .unwrap();
        // Over 4096 samples: a large solve.
        r.push(&paper_dataset(6000, k).samples).unwrap();
        credentials.push(r.credential());
    }
    let small = client.register_robot("small", &nominal).unwrap();
    small.push(&paper_dataset(20, 9).samples).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let mut heard: Vec<Heard> = Vec::new();
    let mut wait_for = |what: &dyn Fn(&Heard) -> bool| loop {
        let m = rx
            .recv_timeout(Duration::from_secs(120))
            .unwrap_or_else(|_| panic!("no progress after {heard:?}"));
        let hit = what(&m);
        heard.push(m);
        if hit {
            break;
        }
    };
    // The first one cross-validates as well (90 more solves): the others queue behind it.
    let slow = CalibrateOptions {
        cv: Some(10),
        ..Default::default()
    };
    let plain = CalibrateOptions::default;
    let big1 = calibrate_on_a_thread(&srv.ns, "big-1", credentials[0], slow, tx.clone());
    wait_for(&|(r, p)| r == "big-1" && matches!(p, Some(SolveProgress::Iteration { .. })));
    let big2 = calibrate_on_a_thread(&srv.ns, "big-2", credentials[1], plain(), tx.clone());
    wait_for(&|(r, p)| r == "big-2" && matches!(p, Some(SolveProgress::Queued { ahead: 0 })));
    let big3 = calibrate_on_a_thread(&srv.ns, "big-3", credentials[2], plain(), tx.clone());
    wait_for(&|(r, p)| r == "big-3" && matches!(p, Some(SolveProgress::Queued { ahead: 1 })));
    // A small solve has its own thread: it is answered while the large ones still wait.
    let v = small
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap()
        .version;
    assert_eq!(v, 1);
    while let Ok(m) = rx.try_recv() {
        heard.push(m);
    }
    assert!(
        !heard.iter().any(|(r, p)| r == "big-3" && p.is_none()),
        "the small solve waited behind the large ones: {heard:?}"
    );
    drop(tx);
    while let Ok(m) = rx.recv_timeout(Duration::from_secs(300)) {
        heard.push(m);
    }
    let ended = |robot: &str| {
        heard
            .iter()
            .position(|(r, p)| r == robot && p.is_none())
            .unwrap_or_else(|| panic!("{robot} never ended: {heard:?}"))
    };
    for h in [big1, big2, big3] {
        assert_eq!(
            h.join().unwrap().unwrap(),
            1,
            "each large robot gets its first version"
        );
    }
    // In order: big-1, then big-2, then big-3.
    assert!(
        ended("big-1") < ended("big-2") && ended("big-2") < ended("big-3"),
        "{heard:?}"
    );
    // big-3 was told its place as it moved up, and only then iterated.
    let of = |robot: &str| -> Vec<SolveProgress> {
        heard
            .iter()
            .filter(|(r, _)| r == robot)
            .filter_map(|(_, p)| *p)
            .collect()
    };
    let big3_heard = of("big-3");
    let first_iteration = big3_heard
        .iter()
        .position(|p| matches!(p, SolveProgress::Iteration { .. }))
        .expect("big-3 iterated");
    let places: Vec<u32> = big3_heard[..first_iteration]
        .iter()
        .filter_map(|p| match p {
            SolveProgress::Queued { ahead } => Some(*ahead),
            _ => None,
        })
        .collect();
    assert!(places.contains(&1) && places.contains(&0), "{places:?}");
    assert!(
        places.windows(2).all(|w| w[1] <= w[0]),
        "its place only moved up: {places:?}"
    );
    assert!(
        of("big-1")
            .iter()
            .all(|p| !matches!(p, SolveProgress::Queued { .. })),
        "the first large solve started at once"
    );
}

#[test]
fn a_daemon_calibration_holds_what_it_is_told_to_and_gives_a_verdict() {
    let srv = Served::start("steer", &[]);
    let client = srv.client();
    let nominal = builtin::puma560_nominal();
    let robot = client.register_robot("r1", &nominal).unwrap();
    let data = paper_dataset(20, 8);
    robot.push(&data.samples).unwrap();
    let opts = CalibrateOptions {
        fix: vec!["gains".into(), "joint:2".into()],
        loss: Some("huber".into()),
        cv: Some(3),
        ..Default::default()
    };
    let got = robot.calibrate(&opts, |_, _| {}).unwrap();
    // The same options offline give the same model.
    let offline_opts = SolveOptions {
        fixed: Fixed {
            gains: true,
            joints: vec![1],
            ..Default::default()
        },
        loss: Loss::Huber(3.0),
        ..Default::default()
    };
    let offline = calibrate(&nominal, &data, &offline_opts).unwrap();
    let diff = max_param_diff(&got.model, &offline.model);
    assert!(diff < 1e-9, "daemon and offline solve differ by {diff:e}");
    assert_eq!(got.model.joints[1].screw, nominal.joints[1].screw);
    let r = &got.report;
    assert_eq!(r["held"], serde_json::json!(["gains", "joint:2"]));
    assert_eq!(r["problem"]["free"].as_u64(), Some(36 - 6 - 4));
    assert!(r["robust"]["loss"].as_str().unwrap().starts_with("huber"));
    assert_eq!(r["cross_validation"]["folds"].as_u64(), Some(3));
    assert!(r["verdict"]["usable"].is_boolean(), "{}", r["verdict"]);
    assert!(r["verdict"]["reasons"]
        .as_array()
        .is_some_and(|v| !v.is_empty()));
    // What the daemon cannot parse is refused, naming the field, and nothing is stored.
    for (opts, field) in [
        (
            CalibrateOptions {
                fix: vec!["elbow".into()],
                ..Default::default()
            },
            "options.fix/free",
        ),
        (
            CalibrateOptions {
                level: Some("most".into()),
                ..Default::default()
            },
            "options.level",
        ),
        (
            CalibrateOptions {
                cv: Some(1),
                ..Default::default()
            },
            "options.cv",
        ),
    ] {
        match robot.calibrate(&opts, |_, _| {}) {
            Err(ClientError::Daemon { code, message }) => {
                assert_eq!(code, ErrorCode::InvalidArgument);
                assert!(message.contains(field), "{message}");
            }
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }
    assert_eq!(robot.history().unwrap().len(), 2);
}

#[test]
fn cli_verbs_against_a_daemon() {
    let srv = Served::start("cliverbs", &[]);
    let n = srv.ns.name();
    let reg: serde_json::Value = serde_json::from_str(&srv.env.ok(&[
        "register",
        "--namespace",
        n,
        "--robot",
        "arm",
        "--model",
        "puma560-nominal",
        "--json",
    ]))
    .unwrap();
    let cred = reg["credential"].as_str().unwrap().to_string();
    assert_eq!(cred.len(), 32);
    let wrong = "0123456789abcdef0123456789abcdef";
    // A verb that changes a robot: its stdout on success (`ok`), else its stderr.
    let change = |ok: bool, verb: &str, robot: &str, cred: &str, extra: &[&str]| -> String {
        let mut a = vec![
            verb,
            "--namespace",
            n,
            "--robot",
            robot,
            "--credential",
            cred,
        ];
        a.extend_from_slice(extra);
        if ok {
            srv.env.ok(&a)
        } else {
            srv.env.fails(&a)
        }
    };
    let data = srv.env.simulate(
        "d.json",
        "puma560-actual",
        20,
        &["--noise", "paper", "--seed", "3"],
    );
    // Changes need the robot's credential: none is a usage error, a wrong one the daemon's.
    let err = srv
        .env
        .fails(&["push", "--namespace", n, "--robot", "arm", "--data", &data]);
    assert!(err.contains("--credential"), "{err}");
    let err = change(false, "push", "arm", wrong, &["--data", &data]);
    assert!(err.contains("wrong credential"), "{err}");
    change(true, "push", "arm", &cred, &["--data", &data]);
    let out = srv.env.path("cal.json").display().to_string();
    let report: serde_json::Value = serde_json::from_str(&change(
        true,
        "calibrate",
        "arm",
        &cred,
        &["--out", &out, "--json"],
    ))
    .unwrap();
    assert_eq!(report["version"], 1);
    let cal = load_model(std::path::Path::new(&out)).unwrap();
    assert!(cal.zero_pose_distance(&builtin::puma560_actual()) < 2.0);
    // The robot's current model straight from the daemon into the nominal URDF; with its
    // overlay, the corrected URDF imports back to that model.
    let urdf = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/puma560.urdf");
    let corrected = srv.env.path("corrected.urdf").display().to_string();
    let back = srv.env.path("back.json").display().to_string();
    srv.env.ok(&[
        "export",
        "--namespace",
        n,
        "--robot",
        "arm",
        "--urdf",
        urdf,
        "--out",
        &corrected,
    ]);
    let overlay = srv.env.path("corrected.overlay.json").display().to_string();
    srv.env.ok(&[
        "import",
        "--urdf",
        &corrected,
        "--length-unit",
        "mm",
        "--overlay",
        &overlay,
        "--out",
        &back,
    ]);
    let back = load_model(std::path::Path::new(&back)).unwrap();
    let q = [0.3, -0.7, 1.1, 0.2, -0.4, 2.0];
    assert!((back.forward(&q).trans - cal.forward(&q).trans).norm() < 1e-8);
    let status: serde_json::Value =
        serde_json::from_str(&srv.env.ok(&["status", "--namespace", n, "--json"])).unwrap();
    assert_eq!(status["robots"][0]["name"], "arm");
    assert_eq!(status["robots"][0]["samples"], 20);
    assert_eq!(status["robots"][0]["model_version"], 1);
    let model_out = srv.env.path("v0.json").display().to_string();
    srv.env.ok(&[
        "model",
        "--namespace",
        n,
        "--robot",
        "arm",
        "--version",
        "0",
        "--out",
        &model_out,
    ]);
    assert_eq!(
        model_to_json(&load_model(std::path::Path::new(&model_out)).unwrap()),
        model_to_json(&builtin::puma560_nominal())
    );
    assert!(srv
        .env
        .ok(&["history", "--namespace", n, "--robot", "arm"])
        .contains('*'));
    // A bad file is refused by push with the file, sample and field; nothing is stored.
    let bad = srv.env.write(
        "bad.json",
        &std::fs::read_to_string(&data)
            .unwrap()
            .replacen("\"q\":[", "\"q\":[\"x\",", 1),
    );
    let err = change(false, "push", "arm", &cred, &["--data", &bad]);
    assert!(
        err.contains("bad.json") && err.contains("samples[0]"),
        "{err}"
    );
    let err = change(false, "push", "ghost", &cred, &["--data", &data]);
    assert!(err.contains("ghost"), "{err}");
    let status: serde_json::Value =
        serde_json::from_str(&srv.env.ok(&["status", "--namespace", n, "--json"])).unwrap();
    assert_eq!(status["robots"][0]["samples"], 20);
    // A cell's data through the daemon: measured from a tracker 3 m away, in metres. The push
    // converts them to the model's millimetres; the calibration estimates the base.
    let reg: serde_json::Value = serde_json::from_str(&srv.env.ok(&[
        "register",
        "--namespace",
        n,
        "--robot",
        "cell",
        "--model",
        "puma560-nominal",
        "--json",
    ]))
    .unwrap();
    let cell = reg["credential"].as_str().unwrap().to_string();
    let mut truth = builtin::puma560_actual();
    truth.base = poe_calib_proto::Se3::new(
        poe_calib_proto::lie::so3_exp(&nalgebra::Vector3::new(0.0, 0.0, 3.0)),
        nalgebra::Vector3::new(3000.0, -200.0, 150.0),
    );
    let truth = srv.env.write("cell-truth.json", &model_to_json(&truth));
    let mm = srv.env.simulate("cell.json", &truth, 30, &["--seed", "6"]);
    let mut set =
        poe_calib_proto::formats::load_measurements(std::path::Path::new(&mm), None).unwrap();
    set.scale_lengths(1e-3, &[false; 6]);
    set.length_unit = Some("m".into());
    let metres = srv.env.write(
        "cell-m.json",
        &poe_calib_proto::formats::measurements_to_json(&set),
    );
    change(true, "push", "cell", &cell, &["--data", &metres]);
    let out = change(true, "calibrate", "cell", &cell, &["--base", "estimate"]);
    assert!(
        out.contains("robot base in the measurement frame at (2999."),
        "{out}"
    );
    let r: serde_json::Value = serde_json::from_str(&change(
        true,
        "calibrate",
        "cell",
        &cell,
        &["--base", "estimate", "--json"],
    ))
    .unwrap();
    let t = r["base"]["translation"][0].as_f64().unwrap();
    assert!((t - 3000.0).abs() < 20.0, "{}", r["base"]);
    assert!(
        r["after"]["position_rms"].as_f64().unwrap() < 2.0,
        "{}",
        r["after"]
    );
    let err = change(false, "remove", "arm", wrong, &[]);
    assert!(err.contains("wrong credential"), "{err}");
    change(true, "remove", "arm", &cred, &[]);
    change(true, "remove", "cell", &cell, &[]);
    let status: serde_json::Value =
        serde_json::from_str(&srv.env.ok(&["status", "--namespace", n, "--json"])).unwrap();
    assert_eq!(status["robots"].as_array().unwrap().len(), 0);
}

#[test]
fn eight_robots_at_once_without_cross_talk() {
    let srv = Served::start("eight", &[]);
    let results: Vec<(String, f64, f64, u64)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..8)
            .map(|k| {
                let ns = &srv.ns;
                s.spawn(move || {
                    let client = connect(ns);
                    let name = format!("robot-{k}");
                    let nominal = builtin::puma560_nominal();
                    let truth = perturb(&builtin::puma560_actual(), 2e-3, 0.5, 100 + k);
                    let data = simulate(
                        &truth,
                        &SimConfig {
                            poses: 30 + k as usize,
                            noise: Noise::None,
                            seed: k,
                            ..Default::default()
                        },
                    );
                    let robot = client.register_robot(&name, &nominal).unwrap();
                    for chunk in data.samples.chunks(7) {
                        robot.push_pipelined(chunk).unwrap();
                    }
                    client.flush().unwrap();
                    let got = robot
                        .calibrate(&CalibrateOptions::default(), |_, _| {})
                        .unwrap();
                    let other = perturb(&builtin::puma560_actual(), 2e-3, 0.5, 100 + (k + 1) % 8);
                    let stored = robot.status().unwrap().samples;
                    (
                        name,
                        got.model.zero_pose_distance(&truth),
                        got.model.zero_pose_distance(&other),
                        stored,
                    )
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (k, (name, own, other, stored)) in results.into_iter().enumerate() {
        assert_eq!(stored, 30 + k as u64, "{name} has exactly its own samples");
        assert!(
            own < 1e-6,
            "{name} recovers its own truth from noise-free data: {own:e}"
        );
        assert!(other > 1e-3, "{name} is not another robot's truth");
    }
}

fn nan_sample() -> Sample {
    let mut s = paper_dataset(1, 1).samples[0];
    s.q[2] = f64::NAN;
    s
}

#[test]
fn bad_batches_are_rejected_whole_and_the_daemon_keeps_serving() {
    let srv = Served::start("badinput", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    let good = paper_dataset(10, 2).samples;
    robot.push(&good).unwrap();

    // A non-finite value in sample 4 of a batch: the whole batch is refused, naming it.
    let mut batch = paper_dataset(6, 3).samples;
    batch[4] = nan_sample();
    match robot.push(&batch) {
        Err(ClientError::Rejected { code, message, .. }) => {
            assert_eq!(code, ErrorCode::InvalidSample);
            assert!(
                message.contains("sample 4") && message.contains("q[2]"),
                "{message}"
            );
        }
        other => panic!("expected a rejection, got {other:?}"),
    }
    // A wrong joint count.
    let wrong = client
        .robot_with_joints("r1", 3)
        .with_credential(robot.credential());
    match wrong.push(&good[..2]) {
        Err(ClientError::Rejected { code, message, .. }) => {
            assert_eq!(code, ErrorCode::JointCount);
            assert!(
                message.contains("3 joints") && message.contains('6'),
                "{message}"
            );
        }
        other => panic!("expected a rejection, got {other:?}"),
    }
    // An unknown robot, for batches and for requests.
    match client.robot_with_joints("ghost", 6).push(&good[..2]) {
        Err(ClientError::Rejected { code, .. }) => assert_eq!(code, ErrorCode::UnknownRobot),
        other => panic!("expected a rejection, got {other:?}"),
    }
    assert!(matches!(
        client.robot("ghost"),
        Err(ClientError::Daemon {
            code: ErrorCode::UnknownRobot,
            ..
        })
    ));
    // An invalid model and an invalid option.
    let mut broken = builtin::puma560_nominal();
    for k in 0..3 {
        broken.joints[0].screw[3 + k] = broken.joints[0].screw[k]; // w . v != 0
    }
    assert!(client.register_robot("r2", &broken).is_err());
    let opts = CalibrateOptions {
        method: Some("newton".into()),
        ..Default::default()
    };
    assert!(matches!(
        robot.calibrate(&opts, |_, _| {}),
        Err(ClientError::Daemon {
            code: ErrorCode::InvalidArgument,
            ..
        })
    ));
    // Nothing of the bad batches is stored, and the daemon still serves.
    let st = robot.status().unwrap();
    assert_eq!((st.samples, st.rejected), (10, 2));
    let acks = robot.push(&good[..5]).unwrap();
    assert_eq!(acks.last().unwrap().total, 15);
    assert!(robot
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .is_ok());
}

#[test]
fn the_sample_bound_is_reported_when_hit() {
    let srv = Served::start("bound", &["--max-samples", "25"]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    robot.push(&paper_dataset(20, 1).samples).unwrap();
    match robot.push(&paper_dataset(10, 2).samples) {
        Err(ClientError::Rejected { code, message, .. }) => {
            assert_eq!(code, ErrorCode::StoreFull);
            assert!(message.contains("25"), "{message}");
        }
        other => panic!("expected StoreFull, got {other:?}"),
    }
    let st = robot.status().unwrap();
    assert_eq!((st.samples, st.max_samples), (20, 25));
}

#[test]
fn kill_9_during_ingest_loses_no_acknowledged_sample_and_duplicates_none() {
    let mut srv = Served::start("crash", &[]);
    let (v1, model_v1, cred) = {
        let client = srv.client();
        let robot = client
            .register_robot("r1", &builtin::puma560_nominal())
            .unwrap();
        robot.push(&paper_dataset(20, 1).samples).unwrap();
        let got = robot
            .calibrate(&CalibrateOptions::default(), |_, _| {})
            .unwrap();
        (got.version, got.model, robot.credential())
    };
    let acked = std::sync::atomic::AtomicU64::new(0);
    let batches = 60u64;
    std::thread::scope(|s| {
        let pusher = s.spawn(|| {
            let client = connect(&srv.ns);
            let robot = client.robot("r1").unwrap().with_credential(cred);
            let data = paper_dataset(5 * batches as usize, 9).samples;
            for chunk in data.chunks(5) {
                // Blocks across the crash: retransmitted until the new daemon acknowledges.
                robot.push(chunk).unwrap();
                acked.fetch_add(chunk.len() as u64, std::sync::atomic::Ordering::SeqCst);
            }
        });
        let t = Instant::now();
        while acked.load(std::sync::atomic::Ordering::SeqCst) < 60
            && t.elapsed() < Duration::from_secs(30)
        {
            std::thread::sleep(Duration::from_millis(2));
        }
        let at_kill = acked.load(std::sync::atomic::Ordering::SeqCst);
        srv.d.kill9();
        // What was acknowledged before the kill is on disk: a fresh daemon has it.
        srv.d.restart();
        let client = srv.client();
        let st = client.robot("r1").unwrap().status().unwrap();
        assert!(
            st.samples >= 20 + at_kill,
            "{} stored, {} acknowledged before the kill",
            st.samples,
            20 + at_kill
        );
        pusher.join().unwrap();
    });
    let client = srv.client();
    let robot = client.robot("r1").unwrap();
    let st = robot.status().unwrap();
    assert_eq!(
        st.samples,
        20 + 5 * batches,
        "every sample stored exactly once"
    );
    let h = robot.history().unwrap();
    assert_eq!(h.iter().map(|v| v.version).collect::<Vec<_>>(), vec![0, v1]);
    let (v, m) = robot.model(None).unwrap();
    assert_eq!(v, v1);
    assert_eq!(model_to_json(&m), model_to_json(&model_v1));
    assert!(srv.d.log().contains("store recovered"));
}

#[test]
fn a_client_keeps_working_across_a_daemon_restart() {
    let mut srv = Served::start("restart", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    robot.push(&paper_dataset(10, 1).samples).unwrap();
    assert!(srv.d.terminate(), "SIGTERM ends the daemon with status 0");
    // Pushed while no daemon runs: held by the client, delivered to the next daemon.
    let seqs = robot.push_pipelined(&paper_dataset(10, 2).samples).unwrap();
    assert_eq!(seqs.len(), 1);
    std::thread::sleep(Duration::from_millis(200));
    srv.d.restart();
    client.flush().unwrap();
    assert_eq!(robot.status().unwrap().samples, 20);
    let got = robot
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert_eq!(got.version, 1);
    srv.d.kill9();
    srv.d.restart();
    assert_eq!(robot.history().unwrap().len(), 2);
    robot.push(&paper_dataset(5, 3).samples).unwrap();
    assert_eq!(robot.status().unwrap().samples, 25);
}

#[test]
fn a_flipped_byte_in_the_journal_loses_one_batch_not_the_ones_after_it() {
    let mut srv = Served::start("flip", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    let journal = srv.env.path("data").join("journal.log");
    let mut spans = Vec::new();
    for seed in 1..=5 {
        let before = std::fs::metadata(&journal).map_or(0, |m| m.len());
        robot.push(&paper_dataset(10, seed).samples).unwrap();
        spans.push((before, std::fs::metadata(&journal).unwrap().len()));
    }
    assert!(srv.d.terminate());
    let mut bytes = std::fs::read(&journal).unwrap();
    let (a, b) = spans[1];
    bytes[((a + b) / 2) as usize] ^= 0x40;
    std::fs::write(&journal, &bytes).unwrap();
    // The offline check finds it, where it is, and fails.
    let data = srv.env.path("data").display().to_string();
    let err = srv.env.fails(&["verify", "--data-dir", &data]);
    assert!(err.contains("damaged"), "{err}");
    let v = srv.env.run(&["verify", "--data-dir", &data, "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&v.stdout).unwrap();
    assert_eq!(v["logs"][0]["corrupt"][0][0], a, "{v}");
    assert_eq!(v["damaged"], true);
    srv.d.restart();
    client.flush().unwrap();
    // 4 of the 5 acknowledged batches are there; the damaged one is quarantined and said so.
    assert_eq!(robot.status().unwrap().samples, 40);
    let status: serde_json::Value =
        serde_json::from_str(
            &srv.env
                .ok(&["status", "--namespace", srv.ns.name(), "--json"]),
        )
        .unwrap();
    assert_eq!(status["storage"]["corrupt_records"], 1, "{status}");
    assert_eq!(status["storage"]["quarantined_bytes"], b - a, "{status}");
    let text = srv.env.ok(&["status", "--namespace", srv.ns.name()]);
    assert!(text.contains("1 damaged record"), "{text}");
    let q = srv.env.path("data").join("quarantine");
    assert_eq!(std::fs::read_dir(&q).unwrap().count(), 1);
    assert!(
        srv.d.log().contains("quarantined"),
        "the daemon logs what it found"
    );
}

#[test]
fn a_second_daemon_on_a_namespace_is_refused_whatever_its_data_directory() {
    let srv = Served::start("twice", &[]);
    // The first daemon is up once it answers.
    srv.client().status().unwrap();
    let other = srv.env.path("other-data");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_poe-calib"))
        .args(["serve", "--namespace", srv.ns.name(), "--data-dir"])
        .arg(&other)
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("a second daemon started on the namespace");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!status.success());
    let data = std::fs::canonicalize(srv.env.path("data")).unwrap();
    assert!(
        err.contains("already has a daemon")
            && err.contains(&format!("process {}", srv.d.pid()))
            && err.contains(&data.display().to_string()),
        "{err}"
    );
    // The first one still serves.
    assert_eq!(srv.client().status().unwrap().robots.len(), 0);
}

#[test]
fn a_client_verb_without_a_daemon_says_so_at_once() {
    let env = TestEnv::new("nodaemon");
    let ns = TestNs::new();
    let t = Instant::now();
    let err = env.fails(&["status", "--namespace", ns.name()]);
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    assert!(
        err.contains("no daemon serves namespace")
            && err.contains(&format!("poe-calib serve --namespace {}", ns.name())),
        "{err}"
    );
    // A daemon that has stopped leaves its lock file behind: still no daemon.
    let mut d = Daemon::start(&ns, &env.path("data"), &[]);
    connect(&ns).status().unwrap();
    assert!(d.terminate());
    let err = env.fails(&["status", "--namespace", ns.name()]);
    assert!(err.contains("no daemon serves namespace"), "{err}");
}

#[test]
fn a_push_repeated_by_another_process_stores_nothing_twice() {
    let mut srv = Served::start("idempotent", &[]);
    let n = srv.ns.name().to_string();
    let reg: serde_json::Value = serde_json::from_str(&srv.env.ok(&[
        "register",
        "--namespace",
        &n,
        "--robot",
        "r",
        "--model",
        "puma560-nominal",
        "--json",
    ]))
    .unwrap();
    let cred = reg["credential"].as_str().unwrap().to_string();
    let data = srv
        .env
        .simulate("d.json", "puma560-actual", 30, &["--seed", "2"]);
    let push = |srv: &Served, extra: &[&str]| {
        let mut a = vec![
            "push",
            "--namespace",
            &n,
            "--robot",
            "r",
            "--credential",
            &cred,
            "--data",
            &data,
        ];
        a.extend_from_slice(extra);
        srv.env.ok(&a)
    };
    let samples = |srv: &Served| {
        connect(&srv.ns)
            .robot("r")
            .unwrap()
            .status()
            .unwrap()
            .samples
    };
    push(&srv, &[]);
    // The same file again, from a new process (a new client id): said, and not stored twice.
    let again = push(&srv, &[]);
    assert!(again.contains("30 of them were stored already"), "{again}");
    assert_eq!(samples(&srv), 30);
    // Through the library, from another client: the same.
    {
        let client = srv.client();
        let set =
            poe_calib_proto::formats::load_measurements(std::path::Path::new(&data), None).unwrap();
        let robot = client
            .robot("r")
            .unwrap()
            .with_credential(cred.parse().unwrap());
        let acks = robot.push(&set.samples).unwrap();
        assert!(acks.iter().all(|a| a.duplicate), "{acks:?}");
    }
    assert_eq!(samples(&srv), 30);
    // A real repeat is stored when asked for.
    push(&srv, &["--allow-repeat"]);
    assert_eq!(samples(&srv), 60);
    // The digests are rebuilt from the journal at restart.
    assert!(srv.d.terminate());
    srv.d.restart();
    assert!(push(&srv, &[]).contains("stored already"));
    assert_eq!(samples(&srv), 60);
}

/// A push that timed out may have stored its samples: the daemon was stopped (SIGSTOP) while
/// the batches sat in its queue, the push gave up, and the daemon then stored them. The retry,
/// from another client, is answered `duplicate` for every batch and stores nothing twice.
/// Catches deduplication that holds only within one client (the retry's client id and
/// sequences are new), and a retry that duplicates what the timed-out push had stored.
#[test]
fn a_push_that_timed_out_and_is_retried_stores_nothing_twice() {
    let srv = Served::start("retried", &[]);
    let data = paper_dataset(9000, 3).samples; // three batches: 4096, 4096, 808
    let cred = {
        let c = srv.client();
        c.register_robot("r", &builtin::puma560_nominal())
            .unwrap()
            .credential()
    };
    let first = Client::connect_with(
        &srv.ns.ns,
        ClientOptions {
            timeout: Duration::from_secs(1),
            retransmit_after: Duration::from_millis(300),
        },
    )
    .unwrap();
    let robot = first.robot("r").unwrap().with_credential(cred);
    let pid = srv.d.pid().to_string();
    let signal = |sig: &str| {
        assert!(std::process::Command::new("kill")
            .args([sig, &pid])
            .status()
            .unwrap()
            .success())
    };
    signal("-STOP");
    let timed_out = robot.push(&data);
    signal("-CONT");
    assert!(
        matches!(timed_out, Err(ClientError::Timeout(..))),
        "{timed_out:?}"
    );
    // The stopped daemon's queue held the batches: it stores them once it runs again.
    let samples = || {
        connect(&srv.ns)
            .robot("r")
            .unwrap()
            .status()
            .unwrap()
            .samples
    };
    let t = Instant::now();
    while samples() < 9000 && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(samples(), 9000, "the timed-out push's batches were stored");
    // The retry, as a new process would make it: every batch a duplicate.
    let retry = srv.client();
    let acks = retry
        .robot("r")
        .unwrap()
        .with_credential(cred)
        .push(&data)
        .unwrap();
    assert_eq!(acks.len(), 3);
    assert!(acks.iter().all(|a| a.duplicate), "{acks:?}");
    assert_eq!(samples(), 9000, "nothing stored twice");
    drop(robot);
}

/// `poe-calib VERB ... | head` with the reader gone before the verb writes: every verb that
/// prints, offline or against a daemon, ends on SIGPIPE (status 141) without a panic or
/// iceoryx2's config-file warning, and a change it makes still takes effect. Catches a verb that panics on the broken pipe (exit 101,
/// as `status | head`, `solve | head` and `calibrate --json | head` did), which a test of one
/// verb would not see.
#[test]
fn every_verb_with_output_ends_quietly_on_a_closed_stdout() {
    let srv = Served::start("pipes", &[]);
    let n = srv.ns.name().to_string();
    let reg: serde_json::Value = serde_json::from_str(&srv.env.ok(&[
        "register",
        "--namespace",
        &n,
        "--robot",
        "arm",
        "--model",
        "puma560-nominal",
        "--json",
    ]))
    .unwrap();
    let cred = reg["credential"].as_str().unwrap().to_string();
    let data = srv
        .env
        .simulate("d.json", "puma560-actual", 20, &["--seed", "3"]);
    let bin = env!("CARGO_BIN_EXE_poe-calib");
    let closed = |args: &[&str]| {
        let quoted: Vec<String> = args.iter().map(|a| format!("'{a}'")).collect();
        let out = std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(
                "(sleep 0.3; '{bin}' {}) | true; echo \"status ${{PIPESTATUS[0]}}\"",
                quoted.join(" ")
            ))
            .current_dir(srv.env.path(""))
            .output()
            .unwrap();
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        assert!(
            stdout.contains("status 141") && !stderr.contains("panicked"),
            "{args:?}: {stdout}{stderr}"
        );
        // Nor does any verb print iceoryx2's warning about its missing config file.
        assert!(
            !stderr.contains("No config file was loaded"),
            "{args:?}: {stderr}"
        );
    };
    let ns = ["--namespace", n.as_str()];
    let robot = ["--robot", "arm"];
    let auth = ["--credential", cred.as_str()];
    fn with<'a>(parts: &[&[&'a str]]) -> Vec<&'a str> {
        parts.concat()
    }
    closed(&["builtin", "--json"]);
    let solved = srv.env.path("solved.json").display().to_string();
    let solve = [
        "solve",
        "--model",
        "puma560-nominal",
        "--data",
        &data,
        "--out",
        &solved,
    ];
    closed(&solve);
    closed(&with(&[&solve, &["--json"]]));
    closed(&with(&[&["push"], &ns, &robot, &auth, &["--data", &data]]));
    closed(&with(&[&["calibrate"], &ns, &robot, &auth]));
    closed(&with(&[&["calibrate"], &ns, &robot, &auth, &["--json"]]));
    closed(&with(&[&["status"], &ns]));
    closed(&with(&[&["status"], &ns, &["--json"]]));
    closed(&with(&[&["history"], &ns, &robot]));
    closed(&with(&[&["model"], &ns, &robot]));
    closed(&[
        "verify",
        "--data-dir",
        &srv.env.path("data").display().to_string(),
    ]);
    closed(&with(&[
        &["rollback"],
        &ns,
        &robot,
        &auth,
        &["--version", "1"],
    ]));
    closed(&with(&[
        &["register"],
        &ns,
        &["--robot", "arm2", "--model", "puma560-nominal"],
    ]));
    closed(&["plan", "--model", "puma560-nominal", "--count", "4"]);
    let urdf = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/puma560.urdf");
    let imported = srv.env.path("imported.json").display().to_string();
    closed(&["import", "--urdf", urdf, "--out", &imported]);
    // The changes made with a closed stdout took effect: the push, both calibrations, the
    // rollback and the registration.
    let c = connect(&srv.ns);
    let r = c.robot("arm").unwrap();
    assert_eq!(r.status().unwrap().samples, 20);
    assert_eq!(
        r.history().unwrap().len(),
        3,
        "nominal and two calibrations"
    );
    assert_eq!(r.status().unwrap().model_version, 1, "rolled back");
    assert!(c.robot("arm2").is_ok(), "registered");
}

/// A client that speaks the protocol by hand, floods requests and never reads a reply.
fn stuck_client(ns: &TestNs) -> impl Drop {
    use iceoryx2::prelude::*;
    use poe_calib_proto::services;
    use poe_calib_proto::wire::{self, codec, Envelope, Request, PROTOCOL_VERSION};
    let node = ns.node();
    let id = 0x5757_0000_0000_0001u64;
    let reply = services::name(&wire::reply_service(id)).unwrap();
    let batch = services::name(&wire::batch_service(id)).unwrap();
    let control = services::name(wire::CONTROL_SERVICE).unwrap();
    let r = services::open_reply_service(&node, &reply, services::Opener::Client).unwrap();
    let sub = r
        .subscriber_builder()
        .buffer_size(wire::REPLY_BUFFER)
        .create()
        .unwrap();
    let e = services::open_reply_event(&node, &reply, services::Opener::Client).unwrap();
    let listener = e.listener_builder().create().unwrap();
    let b = services::open_batch_service(&node, &batch, services::Opener::Client).unwrap();
    let c = services::open_control(&node, &control).unwrap();
    let publ = c
        .publisher_builder()
        .initial_max_slice_len(256)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .unwrap();
    let w = services::open_wake(&node, &control).unwrap();
    let notifier = w.notifier_builder().create().unwrap();
    // Hello on the shared control service, the flood on the client's own request service.
    let rq = services::open_request_service(
        &node,
        &services::name(&wire::request_service(id)).unwrap(),
        services::Opener::Client,
    )
    .unwrap();
    let rq_publ = rq
        .publisher_builder()
        .initial_max_slice_len(256)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .unwrap();
    let send = |request: u64, body: Request| {
        let port = if matches!(body, Request::Hello { .. }) {
            &publ
        } else {
            &rq_publ
        };
        let bytes = codec::encode(&Envelope {
            version: PROTOCOL_VERSION,
            client: id,
            request,
            body,
        })
        .unwrap();
        let n = port
            .loan_slice_uninit(bytes.len())
            .unwrap()
            .write_from_slice(&bytes)
            .send()
            .unwrap();
        notifier.notify().unwrap();
        n
    };
    send(
        1,
        Request::Hello {
            pid: std::process::id(),
        },
    );
    let mut delivered = 0;
    for k in 0..5000u64 {
        delivered += send(2 + k, Request::Status);
        if k % 64 == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    assert!(
        delivered > wire::REPLY_BUFFER,
        "the flood reached the daemon"
    );
    struct Hold<A, B, C, D, E, F, G, H>(A, B, C, D, E, F, G, H);
    impl<A, B, C, D, E, F, G, H> Drop for Hold<A, B, C, D, E, F, G, H> {
        fn drop(&mut self) {}
    }
    Hold(
        node,
        r,
        sub,
        e,
        listener,
        b,
        c,
        (publ, w, notifier, rq, rq_publ),
    )
}

#[test]
fn a_client_that_stops_reading_does_not_block_the_daemon_or_others() {
    let srv = Served::start("stuck", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    let _stuck = stuck_client(&srv.ns);
    // Its reply queue has overflowed many times over; the daemon still answers everyone else.
    let data = paper_dataset(40, 4).samples;
    for chunk in data.chunks(4) {
        robot.push(chunk).unwrap();
    }
    let st = client.status().unwrap();
    assert_eq!(st.clients, 2, "the stuck client is still connected");
    assert_eq!(st.robots[0].samples, 40);
    assert!(robot
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .is_ok());
}

/// CPU time of every thread of `pid`, in seconds, from the scheduler's own nanosecond
/// accounting (`/proc/PID/task/*/schedstat`; utime ticks are sampled and too coarse here).
fn cpu_seconds(pid: u32) -> f64 {
    thread_cpu(pid).iter().map(|(_, s)| s).sum()
}

/// CPU seconds per thread of `pid`, with the threads' names.
fn thread_cpu(pid: u32) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    for t in std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
    {
        let name = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
        if let Ok(s) = std::fs::read_to_string(t.path().join("schedstat")) {
            let ns: u64 = s
                .split_whitespace()
                .next()
                .and_then(|x| x.parse().ok())
                .unwrap_or(0);
            out.push((name.trim().to_string(), ns as f64 * 1e-9));
        }
    }
    out
}

#[test]
fn an_idle_daemon_uses_under_one_percent_cpu() {
    let srv = Served::start("idle", &[]);
    // With a robot and a connected client, then idle.
    let client = srv.client();
    client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let (t0, c0) = (Instant::now(), cpu_seconds(srv.d.pid()));
    let before = thread_cpu(srv.d.pid());
    std::thread::sleep(Duration::from_secs(4));
    let after = thread_cpu(srv.d.pid());
    let per_thread: Vec<String> = after
        .iter()
        .zip(&before)
        .map(|((n, a), (_, b))| format!("{n} {:.1} ms", (a - b) * 1e3))
        .collect();
    let (wall, cpu) = (t0.elapsed().as_secs_f64(), cpu_seconds(srv.d.pid()) - c0);
    eprintln!(
        "idle daemon: {:.3}% CPU ({cpu:.4} s over {wall:.1} s)",
        100.0 * cpu / wall
    );
    assert!(
        cpu / wall < 0.01,
        "idle daemon used {:.2}% CPU ({cpu:.3} s over {wall:.1} s): {per_thread:?}",
        100.0 * cpu / wall
    );
    drop(client);
}

const HELPER_ENV: &str = "POE_CALIB_TEST_HELPER_NS";

/// Not a test of its own: the client process of
/// `a_killed_client_is_dropped_and_its_resources_cleaned`, which runs this test binary again
/// with `HELPER_ENV` set. It connects, registers, pushes, prints its id and hangs until killed.
#[test]
#[ignore = "a helper process, started by another test"]
fn helper_client_process() {
    let Ok(ns) = std::env::var(HELPER_ENV) else {
        return;
    };
    let ns = poe_calib_proto::wire::Namespace::new(&ns).unwrap();
    let client = Client::connect(&ns).unwrap();
    let robot = client
        .register_robot("crasher", &builtin::puma560_nominal())
        .unwrap();
    robot.push(&paper_dataset(5, 1).samples).unwrap();
    println!("ready {:x} {}", client.id(), robot.credential());
    use std::io::Write;
    std::io::stdout().flush().unwrap();
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

#[test]
fn a_killed_client_is_dropped_and_its_resources_cleaned() {
    use std::io::BufRead;
    let srv = Served::start("deadclient", &[]);
    let client = srv.client();
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "daemon::helper_client_process",
            "--ignored",
            "--nocapture",
        ])
        .env(HELPER_ENV, srv.ns.name())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    while !line.starts_with("ready") {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "helper exited early");
    }
    let mut words = line.split_whitespace().skip(1);
    let id = u64::from_str_radix(words.next().unwrap(), 16).unwrap();
    let cred: poe_calib_client::Credential = words.next().unwrap().parse().unwrap();
    assert_eq!(client.status().unwrap().clients, 2);
    child.kill().unwrap();
    child.wait().unwrap();
    // The periodic sweep notices the dead process and drops its ports; the services it owned
    // go with it, and its samples stay (they were acknowledged).
    let cfg = srv.ns.ns.config().unwrap();
    let batch = poe_calib_proto::services::name(&poe_calib_proto::wire::batch_service(id)).unwrap();
    let t = Instant::now();
    loop {
        let st = client.status().unwrap();
        use iceoryx2::service::Service as _;
        let exists = iceoryx2::prelude::ipc::Service::does_exist(
            &batch,
            &cfg,
            iceoryx2::service::messaging_pattern::MessagingPattern::PublishSubscribe,
        )
        .unwrap();
        if st.clients == 1 && !exists {
            assert_eq!(st.robots[0].samples, 5);
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(15),
            "dead client still present: {} clients, batch service exists: {exists}",
            st.clients
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // Others are unaffected.
    let robot = client.robot("crasher").unwrap().with_credential(cred);
    robot.push(&paper_dataset(3, 2).samples).unwrap();
    assert_eq!(robot.status().unwrap().samples, 8);
}

#[test]
fn a_small_load_runs_end_to_end_and_loses_nothing() {
    let srv = Served::start("load", &[]);
    let out = srv.env.ok(&[
        "load",
        "--namespace",
        srv.ns.name(),
        "--robots",
        "4",
        "--duration",
        "2",
        "--batch",
        "50",
        "--calibrate-every",
        "20",
        "--keep",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["format"], "poe-calib-load/1");
    assert_eq!(v["removed_robots"], serde_json::Value::Null, "kept");
    assert_eq!(v["robots"], 4);
    assert_eq!(v["lost"], 0, "{v}");
    assert_eq!(v["errors"], 0, "{v}");
    assert!(v["samples_acked"].as_u64().unwrap() > 0);
    assert_eq!(v["samples_acked"], v["samples_sent"]);
    assert!(v["calibrations"].as_u64().unwrap() > 0);
    // The daemon's own count agrees.
    let status: serde_json::Value =
        serde_json::from_str(
            &srv.env
                .ok(&["status", "--namespace", srv.ns.name(), "--json"]),
        )
        .unwrap();
    let stored: u64 = status["robots"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["samples"].as_u64().unwrap())
        .sum();
    assert_eq!(stored, v["samples_acked"].as_u64().unwrap());
    // Without --keep, a load leaves the daemon as it found it: its robots are removed.
    let out = srv.env.ok(&[
        "load",
        "--namespace",
        srv.ns.name(),
        "--robots",
        "2",
        "--threads",
        "--duration",
        "0.5",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["removed_robots"], 2, "{v}");
    let status: serde_json::Value =
        serde_json::from_str(
            &srv.env
                .ok(&["status", "--namespace", srv.ns.name(), "--json"]),
        )
        .unwrap();
    assert_eq!(
        status["robots"].as_array().unwrap().len(),
        4,
        "the kept ones"
    );
}

/// A tracker's CSV export (metres, degrees, the instrument's frame), imported as the README's
/// walk-through does, pushed to a daemon robot made from the UR5's published URDF: converted to
/// the model's millimetres on the way, and pushed again it is said to be stored already and
/// stores nothing twice. Catches deduplication that holds only for our simulator's files (the
/// daemon does not take named targets yet, so the SMR column is left out here).
#[test]
fn a_tracker_export_pushed_twice_is_stored_once() {
    let srv = Served::start("trackerpush", &[]);
    let n = srv.ns.name().to_string();
    let root = env!("CARGO_MANIFEST_DIR");
    let model = srv.env.path("ur5.json").display().to_string();
    let urdf = format!("{root}/tests/data/urdf/ur5_robot.urdf");
    srv.env.ok(&[
        "import",
        "--urdf",
        &urdf,
        "--tip",
        "tool0",
        "--length-unit",
        "mm",
        "--out",
        &model,
    ]);
    let data = srv.env.path("data.json").display().to_string();
    let csv = format!("{root}/examples/ur5-tracker.csv");
    srv.env.ok(&[
        "import-data",
        "--csv",
        &csv,
        "--joints",
        "J1 [deg],J2 [deg],J3 [deg],J4 [deg],J5 [deg],J6 [deg]",
        "--angle-unit",
        "deg",
        "--position",
        "X [m],Y [m],Z [m]",
        "--length-unit",
        "m",
        "--model",
        &model,
        "--out",
        &data,
    ]);
    let reg: serde_json::Value = serde_json::from_str(&srv.env.ok(&[
        "register",
        "--namespace",
        &n,
        "--robot",
        "ur5",
        "--model",
        &model,
        "--json",
    ]))
    .unwrap();
    let cred = reg["credential"].as_str().unwrap().to_string();
    let push = || {
        srv.env.ok(&[
            "push",
            "--namespace",
            &n,
            "--robot",
            "ur5",
            "--credential",
            &cred,
            "--data",
            &data,
        ])
    };
    let samples = || {
        connect(&srv.ns)
            .robot("ur5")
            .unwrap()
            .status()
            .unwrap()
            .samples
    };
    push();
    let stored = samples();
    assert!(stored > 0);
    let again = push();
    assert!(
        again.contains(&format!("{stored} of them were stored already")),
        "{again}"
    );
    assert_eq!(samples(), stored, "nothing stored twice");
}

/// Ctrl-C on `calibrate` ends the wait, not the solve, and says so: the daemon finishes the
/// calibration and makes it current.
#[test]
fn ctrl_c_on_calibrate_says_the_daemon_finishes_and_stores_the_version() {
    let srv = Served::start("calib-sigint", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("big", &builtin::puma560_nominal())
        .unwrap();
    // Enough samples that the solve takes a while.
    let data = paper_dataset(100_000, 3);
    robot.push(&data.samples).unwrap();
    let cred = robot.credential().to_string();
    let mut cli = std::process::Command::new(env!("CARGO_BIN_EXE_poe-calib"))
        .args(["calibrate", "--namespace", srv.ns.name(), "--robot", "big"])
        .args(["--credential", &cred])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Once the daemon solves, the command is waiting (its handler is in place by then).
    let t = Instant::now();
    while !robot.status().unwrap().solving {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "the solve never started"
        );
        assert!(
            cli.try_wait().unwrap().is_none(),
            "calibrate ended before the solve"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // SAFETY: kill(2) on a child's pid.
    unsafe {
        libc::kill(cli.id() as i32, libc::SIGINT);
    }
    let out = cli.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(
        err.contains("the daemon still finishes this calibration of big")
            && err.contains("poe-calib rollback"),
        "{err}"
    );
    let t = Instant::now();
    while robot.status().unwrap().model_version != 1 {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "no version was stored"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_hello_that_comes_before_the_clients_services_is_answered_once_they_exist() {
    // Through a link a remote client's Hello crosses on the shared control service before the
    // link has mirrored the client's own services: the daemon keeps it and answers it then.
    use iceoryx2::prelude::*;
    use poe_calib_proto::services;
    use poe_calib_proto::wire::{self, codec, Envelope, Reply, ReplyEnvelope, Request};
    let srv = Served::start("early-hello", &[]);
    let other = srv.client();
    assert_eq!(other.status().unwrap().clients, 1, "the daemon serves");
    let node = srv.ns.node();
    let id = 0x4e11_0000_0000_0001u64;
    let control_name = services::name(wire::CONTROL_SERVICE).unwrap();
    let control = services::open_control(&node, &control_name).unwrap();
    let publ = control
        .publisher_builder()
        .initial_max_slice_len(256)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .unwrap();
    let wake = services::open_wake(&node, &control_name).unwrap();
    let notifier = wake.notifier_builder().create().unwrap();
    let hello = codec::encode(&Envelope {
        version: wire::PROTOCOL_VERSION,
        client: id,
        request: 7,
        body: Request::Hello {
            pid: std::process::id(),
        },
    })
    .unwrap();
    publ.loan_slice_uninit(hello.len())
        .unwrap()
        .write_from_slice(&hello)
        .send()
        .unwrap();
    notifier.notify().unwrap();
    // The services appear 300 ms later; the Hello is not said again.
    std::thread::sleep(Duration::from_millis(300));
    let raw = RawClient::ports(&node, id);
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    let welcome = loop {
        if let Some(s) = raw.replies.receive().unwrap() {
            break codec::decode::<ReplyEnvelope>(s.payload()).unwrap();
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no Welcome for an early Hello\n{}",
            srv.d.log()
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(welcome.request, 7);
    assert!(matches!(welcome.body, Reply::Welcome { .. }), "{welcome:?}");
    // And the client is known: it is counted among the connected.
    assert_eq!(other.status().unwrap().clients, 2);
    drop((raw, publ, notifier, wake, control, node));
}
