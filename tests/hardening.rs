//! Hardening end to end: a real daemon against bad input on every channel, faults, stalls and
//! other robots' processes.

use crate::daemon::Served;
use crate::util::{RawClient, TestNs};
use std::process::Command;

#[test]
fn a_second_daemon_on_the_same_data_directory_is_refused() {
    let srv = Served::start("lock", &[]);
    srv.client().status().expect("the first daemon serves");
    let other = TestNs::new();
    let out = Command::new(env!("CARGO_BIN_EXE_poe-calib"))
        .args(["serve", "--namespace", other.name(), "--data-dir"])
        .arg(srv.env.path("data"))
        .output()
        .expect("spawn");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second daemon started: {err}");
    assert!(
        err.contains(&format!("in use by process {}", srv.d.pid())) && err.contains("daemon.lock"),
        "{err}"
    );
    // The first keeps serving.
    srv.client()
        .status()
        .expect("the first daemon still serves");
}

#[test]
fn one_robots_process_cannot_change_another_robot() {
    use poe_calib_client::{paper_dataset, ClientError, Credential};
    use poe_calib_proto::builtin;
    use poe_calib_proto::wire::{CalibrateOptions, ErrorCode};
    let srv = Served::start("credentials", &[]);
    let owner = srv.client();
    let nominal = builtin::puma560_nominal();
    let r1 = owner.register_robot("r1", &nominal).unwrap();
    r1.push(&paper_dataset(20, 1).samples).unwrap();
    r1.calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();

    // Another process (its own client), without r1's credential, and with one of its own.
    let other = srv.client();
    let own = other.register_robot("r2", &nominal).unwrap();
    let unauthorised = |what: &str, r: Result<(), ClientError>| match r {
        Err(ClientError::Daemon { code, message })
        | Err(ClientError::Rejected { code, message, .. }) => {
            assert_eq!(code, ErrorCode::Unauthorized, "{what}: {message}");
            assert!(
                message.contains("r1") && message.contains("nothing was changed"),
                "{what}: {message}"
            );
        }
        other => panic!("{what}: expected Unauthorized, got {other:?}"),
    };
    for (label, cred) in [
        ("no credential", Credential::NONE),
        ("r2's credential", own.credential()),
    ] {
        let h = other.robot("r1").unwrap().with_credential(cred);
        // Reads need no credential.
        assert_eq!(h.model(None).unwrap().0, 1, "{label}");
        unauthorised(label, h.push(&paper_dataset(5, 9).samples).map(|_| ()));
        unauthorised(
            label,
            h.calibrate(&CalibrateOptions::default(), |_, _| {})
                .map(|_| ()),
        );
        unauthorised(label, h.rollback(0));
        unauthorised(label, h.remove());
    }
    match other.register_robot("r1", &nominal) {
        Err(ClientError::Daemon { code, message }) => {
            assert_eq!(code, ErrorCode::Unauthorized, "{message}")
        }
        r => panic!(
            "re-registering r1 under another credential: {:?}",
            r.map(|_| ())
        ),
    }
    // Nothing of r1 changed; its owner still works, and re-registering with its credential is
    // idempotent.
    let st = r1.status().unwrap();
    assert_eq!((st.samples, st.model_version), (20, 1));
    assert_eq!(r1.history().unwrap().len(), 2);
    assert!(
        st.rejected >= 2,
        "refused batches are counted: {}",
        st.rejected
    );
    owner
        .register_robot_with("r1", &nominal, r1.credential())
        .unwrap();
    r1.rollback(0).unwrap();
    assert_eq!(r1.status().unwrap().model_version, 0);
    own.push(&paper_dataset(3, 4).samples).unwrap();
}

/// The sled-style crash test: SIGKILL the daemon at random moments while one client streams
/// batches and another calibrates (model writes), 50 times, and check after every restart that
/// nothing acknowledged was lost, nothing was stored twice and the model history is intact.
#[test]
fn fifty_sigkills_during_ingest_and_calibration_lose_and_duplicate_nothing() {
    crash_test(50, false);
}

/// The same with power losses: after each SIGKILL every log is cut back to what its last sync
/// made durable (the daemon notes it in a ledger, `--fault-power-loss-ledger`), so whatever was
/// only in the page cache is gone. Catches what a SIGKILL cannot: an acknowledgement sent
/// before the batch's `fdatasync`, a calibration answered before `models.log` is synced, a
/// skipped sync, and a restarted daemon answering retransmissions "duplicate" from bytes it
/// read back but never made durable.
#[test]
fn thirty_power_losses_during_ingest_and_calibration_lose_nothing_acknowledged() {
    crash_test(30, true);
}

/// `kills` crashes of the daemon under load, each a power loss if `power_loss`.
fn crash_test(kills: usize, power_loss: bool) {
    use crate::daemon::connect;
    use poe_calib_client::{paper_dataset, Client, ClientOptions};
    use poe_calib_proto::builtin;
    use poe_calib_proto::wire::CalibrateOptions;
    use rand::{Rng, SeedableRng};
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::SeqCst};
    use std::sync::Mutex;
    use std::time::Duration;

    const CHUNK: usize = 20;
    let kills_total = kills;
    let name = if power_loss { "powerloss" } else { "sigkill" };
    let env = crate::util::TestEnv::new(&format!("{name}-ledger"));
    let ledger = env.path("durable.ledger");
    let ledger_arg = ledger.display().to_string();
    let mut extra = vec!["--max-versions", "10000"];
    if power_loss {
        extra.extend(["--fault-power-loss-ledger", &ledger_arg]);
    }
    let mut srv = Served::start(name, &extra);
    let mut unsynced_cut = 0u64;
    let cred = {
        let c = srv.client();
        let r = c.register_robot("r1", &builtin::puma560_nominal()).unwrap();
        r.push(&paper_dataset(20, 1).samples).unwrap();
        r.credential()
    };
    let acked = AtomicU64::new(20);
    let stop = AtomicBool::new(false);
    let versions: Mutex<Vec<u32>> = Mutex::new(Vec::new());
    let calibrating = AtomicBool::new(false);
    let (mut kills_mid_solve, mut torn_tails) = (0, 0);
    let seed: u64 = std::env::var("POE_CALIB_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| rand::rng().random());
    eprintln!("crash test seed {seed} (POE_CALIB_CRASH_SEED reproduces the kill times)");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    /// Stops the client threads however the checks end (a failed check must not hang).
    struct StopOnDrop<'a>(&'a AtomicBool);
    impl Drop for StopOnDrop<'_> {
        fn drop(&mut self) {
            self.0.store(true, SeqCst);
        }
    }
    std::thread::scope(|s| {
        let _stop = StopOnDrop(&stop);
        let ns = &srv.ns;
        s.spawn(|| {
            let client = connect(ns);
            // The data are cycled: repeats on purpose, stored every time (exactly once per
            // push, which is what the test counts).
            let robot = client
                .robot("r1")
                .unwrap()
                .with_credential(cred)
                .with_repeats(true);
            let data = paper_dataset(2000, 9).samples;
            for chunk in data.chunks(CHUNK).cycle() {
                if stop.load(SeqCst) {
                    break;
                }
                // Blocks across crashes: retransmitted until a daemon acknowledges it.
                robot.push(chunk).unwrap();
                acked.fetch_add(chunk.len() as u64, SeqCst);
                // About 1000 samples a second: the solves stay short.
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        s.spawn(|| {
            let client = Client::connect_with(
                &ns.ns,
                ClientOptions {
                    timeout: Duration::from_secs(30),
                    retransmit_after: Duration::from_millis(300),
                },
            )
            .unwrap();
            let robot = client.robot("r1").unwrap().with_credential(cred);
            while !stop.load(SeqCst) {
                calibrating.store(true, SeqCst);
                // A solve cut short by a kill has no answer: its outcome is unknown, so it
                // counts only if it was answered.
                let r = robot.calibrate_within(
                    &CalibrateOptions::default(),
                    Duration::from_secs(2),
                    |_, _| {},
                );
                calibrating.store(false, SeqCst);
                if let Ok(c) = r {
                    versions.lock().unwrap().push(c.version);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        // Quick to notice the new daemon: its first request may go to the killed one's queue.
        let checker = Client::connect_with(
            &ns.ns,
            ClientOptions {
                timeout: Duration::from_secs(30),
                retransmit_after: Duration::from_millis(100),
            },
        )
        .unwrap();
        for kill in 0..kills_total {
            std::thread::sleep(Duration::from_millis(rng.random_range(10..120)));
            let at_kill = acked.load(SeqCst);
            let answered: Vec<u32> = versions.lock().unwrap().clone();
            kills_mid_solve += usize::from(calibrating.load(SeqCst));
            let t = std::time::Instant::now();
            if power_loss {
                unsynced_cut += srv.d.power_loss(&ledger);
            } else {
                srv.d.restart();
            }
            let st = checker.robot("r1").unwrap().status().unwrap();
            let up = t.elapsed();
            let after = acked.load(SeqCst);
            assert!(
                st.samples >= at_kill,
                "kill {kill}: {} stored but {at_kill} were acknowledged before it",
                st.samples
            );
            assert!(
                st.samples <= after + CHUNK as u64,
                "kill {kill}: {} stored, more than the {after} acknowledged plus one batch",
                st.samples
            );
            let h = checker.robot("r1").unwrap().history().unwrap();
            let listed: Vec<u32> = h.iter().map(|v| v.version).collect();
            assert!(
                listed[0] == 0 && listed.windows(2).all(|w| w[0] < w[1]),
                "kill {kill}: history {listed:?}"
            );
            for v in &answered {
                assert!(
                    listed.contains(v),
                    "kill {kill}: answered version {v} lost: {listed:?}"
                );
            }
            // With no rollbacks the newest version is the current one, and it loads.
            let current: Vec<u32> = h.iter().filter(|v| v.current).map(|v| v.version).collect();
            assert_eq!(current, [*listed.last().unwrap()], "kill {kill}: {h:?}");
            let (_, model) = checker
                .robot("r1")
                .unwrap()
                .model(Some(current[0]))
                .unwrap();
            assert!(model.validate().is_ok(), "kill {kill}");
            torn_tails += usize::from(!srv.d.last_recovery().contains("cut_bytes=0"));
            eprintln!(
                "kill {kill}: back in {up:?}, checked in {:?}; {} samples",
                t.elapsed(),
                st.samples
            );
        }
        stop.store(true, SeqCst);
    });
    // A clean stop, then a cold start: everything acknowledged is there exactly once, and the
    // logs end on a whole record.
    assert!(srv.d.terminate());
    srv.d.restart();
    let client = srv.client();
    let robot = client.robot("r1").unwrap();
    assert_eq!(
        robot.status().unwrap().samples,
        acked.load(SeqCst),
        "every acknowledged sample exactly once"
    );
    let log = srv.d.log();
    let recovered: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("store recovered"))
        .collect();
    assert_eq!(recovered.len(), kills_total + 2, "one recovery per start");
    assert!(
        recovered.last().unwrap().contains("cut_bytes=0"),
        "{}",
        recovered.last().unwrap()
    );
    let answered = versions.lock().unwrap().len();
    eprintln!(
        "{kills_total} {}: {kills_mid_solve} during a calibration, {torn_tails} left a torn tail, \
         {unsynced_cut} unsynced bytes cut; {} samples and {answered} calibrations acknowledged",
        if power_loss { "power losses" } else { "kills" },
        acked.load(SeqCst)
    );
    assert!(answered > 0, "some calibrations were answered");
}

/// A full disk (injected: journal writes fail with ENOSPC after writing part of a record): the
/// error is clear, nothing unstored is acknowledged or kept, reads go on, and ingest resumes
/// when space returns.
#[test]
fn a_full_disk_refuses_clearly_keeps_reads_and_resumes_when_space_returns() {
    use poe_calib_client::{paper_dataset, ClientError};
    use poe_calib_proto::builtin;
    use poe_calib_proto::wire::{CalibrateOptions, ErrorCode};
    let env = crate::util::TestEnv::new("diskfull");
    let full = env.path("disk-full");
    let full_arg = full.display().to_string();
    let mut srv = Served::start("diskfull", &["--fault-disk-full-file", &full_arg]);
    let client = srv.client();
    let nominal = builtin::puma560_nominal();
    let r1 = client.register_robot("r1", &nominal).unwrap();
    let r2 = client.register_robot("r2", &nominal).unwrap();
    r1.push(&paper_dataset(20, 1).samples).unwrap();
    r2.push(&paper_dataset(20, 2).samples).unwrap();

    std::fs::write(&full, b"").unwrap(); // the disk fills up
    let storage = |what: &str, r: Result<(), ClientError>| match r {
        Err(ClientError::Rejected { code, message, .. })
        | Err(ClientError::Daemon { code, message }) => {
            assert_eq!(code, ErrorCode::Storage, "{what}: {message}");
            assert!(
                message.contains("No space left on device") && message.contains("journal"),
                "{what}: {message}"
            );
        }
        other => panic!("{what}: expected a storage error, got {other:?}"),
    };
    for k in 0..3 {
        storage(
            "push",
            r1.push(&paper_dataset(5, 10 + k).samples).map(|_| ()),
        );
    }
    storage(
        "calibrate",
        r1.calibrate(&CalibrateOptions::default(), |_, _| {})
            .map(|_| ()),
    );
    storage(
        "push to r2",
        r2.push(&paper_dataset(5, 20).samples).map(|_| ()),
    );
    // Nothing of it is held, and reads keep working, for every robot.
    for r in [&r1, &r2] {
        assert_eq!(r.status().unwrap().samples, 20, "{}", r.name());
        assert_eq!(r.history().unwrap().len(), 1);
        assert_eq!(r.model(None).unwrap().0, 0);
    }
    assert_eq!(client.status().unwrap().robots.len(), 2);

    std::fs::remove_file(&full).unwrap(); // space returns
    r1.push(&paper_dataset(5, 30).samples).unwrap();
    let got = r1
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert_eq!(
        got.version, 1,
        "the failed calibration's number is given back"
    );
    r2.push(&paper_dataset(5, 31).samples).unwrap();
    // And so it is on disk: a cold start finds exactly what was acknowledged, no torn tail.
    srv.d.restart();
    let client = srv.client();
    let st = client.status().unwrap();
    let samples: Vec<u64> = st.robots.iter().map(|r| r.samples).collect();
    assert_eq!(samples, vec![25, 25]);
    let h = client.robot("r1").unwrap().history().unwrap();
    assert_eq!(h.iter().map(|v| v.version).collect::<Vec<_>>(), vec![0, 1]);
    let recovered = srv.d.last_recovery();
    assert!(recovered.contains("cut_bytes=0"), "{recovered}");
    assert!(
        srv.d.log().contains("injected fault"),
        "the daemon logs the failed writes"
    );
}

/// Reads a process's resident set, in KiB.
fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// Garbage on every service the daemon listens on, with the names and types a real client uses
/// (and a raw `[u8]` publisher where the type differs): the daemon answers what it can with a
/// typed error, drops the rest, never dies, stays within its memory, and keeps serving a good
/// client throughout.
#[test]
fn garbage_on_every_service_is_refused_and_good_clients_keep_being_served() {
    use iceoryx2::prelude::*;
    use poe_calib_client::paper_dataset;
    use poe_calib_proto::builtin;
    use poe_calib_proto::services;
    use poe_calib_proto::wire::{
        self, codec, BatchHeader, CalibrateOptions, Credential, Reply, ReplyEnvelope, Request,
        SampleRecord,
    };
    use rand::{Rng, SeedableRng};
    use std::collections::BTreeMap;
    use std::time::{Duration, Instant};

    let srv = Served::start("garbage", &[]);
    let good = srv.client();
    let robot = good
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    robot.push(&paper_dataset(20, 1).samples).unwrap();
    // The hostile (or buggy) process has a robot of its own, so its batches get past the
    // credential check to the header and record checks.
    let evil = good
        .register_robot("evil", &builtin::puma560_nominal())
        .unwrap()
        .credential();
    let rss_before = rss_kib(srv.d.pid());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);

    // The hostile process also makes itself a client, so that its batches are read.
    let id: u64 = 0x5eed_0000_0000_0001;
    let raw = RawClient::new(&srv.ns, id);
    let (replies, batch) = (&raw.replies, &raw.batch);
    // Everything on both the shared control service and the client's own request service.
    let send = |bytes: &[u8]| {
        raw.send(bytes);
        raw.send_request(bytes);
    };
    let wake = &raw.wake;
    let envelope = |request: u64, body: Request| raw.envelope(request, body);
    let batch_name = services::name(&wire::batch_service(id)).unwrap();
    let node = raw.node.as_ref().unwrap();

    let mut codes: BTreeMap<String, usize> = BTreeMap::new();
    let drain = |codes: &mut BTreeMap<String, usize>| {
        while let Ok(Some(s)) = replies.receive() {
            let r: ReplyEnvelope = codec::decode(s.payload()).expect("the daemon's replies decode");
            let key = match r.body {
                Reply::BatchRejected { code, .. } | Reply::Error { code, .. } => {
                    format!("{code:?}")
                }
                other => format!("{other:?}")
                    .split([' ', '{', '('])
                    .next()
                    .unwrap()
                    .to_string(),
            };
            *codes.entry(key).or_default() += 1;
        }
    };
    let valid = codec::encode(&envelope(
        9,
        Request::GetModel {
            robot: "r1".into(),
            version: None,
        },
    ))
    .unwrap();
    let mut sent = BTreeMap::<&str, usize>::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    for round in 0..40 {
        // Control: random bytes, truncations, wrong versions, huge length prefixes, requests
        // for robots it has no credential of, and messages claiming another client's id.
        for _ in 0..25 {
            let n = rng.random_range(0..600);
            let junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            send(&junk);
            let cut = rng.random_range(0..valid.len());
            send(&valid[..cut]);
            let mut wrong = valid.clone();
            wrong[0] = rng.random_range(3..250);
            send(&wrong);
            // GetModel with the robot's length claiming up to 2^56 bytes.
            let mut huge = valid[..4].to_vec();
            huge.push(253);
            huge.extend_from_slice(&rng.random::<u64>().to_le_bytes()[..7]);
            huge.push(0);
            send(&huge);
            let remove = Request::Remove {
                robot: "r1".into(),
                tag: rng.random(),
            };
            send(&codec::encode(&raw.signed(10, remove, Credential::random())).unwrap());
            let mut spoof = envelope(11, Request::Status);
            spoof.client = rng.random();
            send(&codec::encode(&spoof).unwrap());
            *sent.entry("control").or_default() += 6;
            let _ = wake.notify_with_custom_event_id(EventId::new(rng.random_range(0..4096)));
        }
        // Batches: random header fields and random record bits (NaN, infinities, denormals).
        for _ in 0..8 {
            let count = rng.random_range(0..48usize);
            let Ok(loan) = batch.loan_slice_uninit(count) else {
                continue;
            };
            let mut h = BatchHeader::new("evil", 6, rng.random(), count);
            // One header field in ten is random; the other batches reach the record checks.
            let field = rng.random_range(0..10);
            match field {
                0 => h.version = rng.random(),
                1 => h.n_joints = rng.random(),
                2 => h.count = rng.random(),
                3 => h.robot_len = rng.random(),
                4 => h.robot = std::array::from_fn(|_| rng.random()),
                5 => h.flags = rng.random(),
                _ => {}
            }
            let seed: u64 = rng.random();
            let mut loan = loan.write_from_fn(|i| {
                let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ i as u64);
                let mut x = || f64::from_bits(r.random());
                SampleRecord {
                    q: std::array::from_fn(|_| x()),
                    kind: (seed % 4) as u32,
                    flags: (seed >> 8) as u32 % 3,
                    rotation: std::array::from_fn(|_| x()),
                    translation: std::array::from_fn(|_| x()),
                    point: std::array::from_fn(|_| x()),
                    sigma: std::array::from_fn(|_| x()),
                }
            });
            // Tagged with the robot's key, as its process would (or, one in ten, a random tag).
            if field == 6 {
                h.tag = rng.random();
            } else {
                let key = evil.mac_key(&raw.key).unwrap();
                h.sign(&key, &raw.session, id, loan.payload());
            }
            *loan.user_header_mut() = h;
            if loan.send().is_ok() {
                *sent.entry("batch").or_default() += 1;
            }
            let _ = wake.notify();
        }
        std::thread::sleep(Duration::from_millis(5));
        drain(&mut codes);
        // The good client is served all along.
        if round % 5 == 0 {
            assert_eq!(robot.status().unwrap().samples, 20 + 4 * (round / 5));
            robot.push(&paper_dataset(4, round).samples).unwrap();
        }
        assert!(Instant::now() < deadline, "too slow");
    }
    std::thread::sleep(Duration::from_millis(200));
    drain(&mut codes);

    // A raw [u8] publisher on a batch service is refused by iceoryx2 itself (type mismatch).
    let raw = node
        .service_builder(&batch_name)
        .publish_subscribe::<[u8]>()
        .open();
    assert!(raw.is_err(), "a [u8] port opened the batch service");

    let st = robot.status().unwrap();
    assert_eq!(st.samples, 20 + 4 * 8, "the good robot's samples, exactly");
    robot
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    let robots = good.status().unwrap().robots;
    assert_eq!(robots.len(), 2, "nothing was registered or removed");
    assert_eq!(robots[0].name, "evil");
    assert_eq!(robots[0].samples, 0, "no garbage record was stored");
    let rss_after = rss_kib(srv.d.pid());
    eprintln!("sent {sent:?}; answers {codes:?}; daemon RSS {rss_before} -> {rss_after} KiB");
    assert!(
        rss_after < rss_before + 64 * 1024,
        "the daemon grew from {rss_before} to {rss_after} KiB"
    );
    // What reached the daemon and could be attributed was answered with a typed error (queues
    // are bounded: a flood loses its own messages and replies, never anyone else's).
    for (code, at_least) in [
        ("Unauthorized", 100),
        ("UnsupportedVersion", 100),
        ("Malformed", 30),
        ("InvalidSample", 30),
        ("JointCount", 10),
    ] {
        assert!(
            codes.get(code).copied().unwrap_or(0) >= at_least,
            "{code}: {codes:?}"
        );
    }
    assert!(
        !codes.contains_key("BatchAck"),
        "a garbage batch was stored: {codes:?}"
    );
    let log = srv.d.log();
    assert!(log.contains("undecodable") || log.contains("dropped"));
    // Bad input is logged a line a second, each counting what it stands for.
    let lines = log
        .lines()
        .filter(|l| l.contains("undecodable control message dropped"))
        .count();
    assert!(lines <= 30, "{lines} lines for undecodable messages");
    if lines > 1 {
        assert!(log.contains("suppressed_since_last"), "{log}");
    }
}

const CRASH_NS_ENV: &str = "POE_CALIB_TEST_CRASH_NS";
const CRASH_CRED_ENV: &str = "POE_CALIB_TEST_CRASH_CREDENTIAL";
const CRASH_WAIT_ENV: &str = "POE_CALIB_TEST_CRASH_WAIT";

/// Not a test of its own: one client process of
/// `a_thousand_crashing_clients_leak_nothing`. It connects, pushes (waiting for the
/// acknowledgement, or with the batch still in flight), then dies by SIGKILL: no Goodbye, no
/// destructor, its iceoryx2 resources left behind.
#[test]
#[ignore = "a helper process, started by another test"]
fn helper_crashing_client() {
    let Ok(ns) = std::env::var(CRASH_NS_ENV) else {
        return;
    };
    let ns = poe_calib_proto::wire::Namespace::new(&ns).unwrap();
    let credential = std::env::var(CRASH_CRED_ENV).unwrap().parse().unwrap();
    let client = poe_calib_client::Client::connect(&ns).unwrap();
    let robot = client
        .robot_with_joints("victim", 6)
        .with_credential(credential);
    let data = poe_calib_client::paper_dataset(3, std::process::id() as u64).samples;
    if std::env::var(CRASH_WAIT_ENV).is_ok_and(|v| v == "1") {
        robot.push(&data).unwrap();
    } else {
        robot.push_pipelined(&data).unwrap();
    }
    unsafe extern "C" {
        fn kill(pid: i32, sig: i32) -> i32;
    }
    // SAFETY: signals this very process; SIGKILL (9) does not return.
    unsafe { kill(std::process::id() as i32, 9) };
    unreachable!("SIGKILL");
}

/// Files the namespace holds in /dev/shm and under its root directory.
fn namespace_files(ns: &crate::util::TestNs) -> usize {
    fn count(dir: &std::path::Path) -> usize {
        std::fs::read_dir(dir).map_or(0, |rd| {
            rd.flatten()
                .map(|e| match e.file_type() {
                    Ok(t) if t.is_dir() => count(&e.path()),
                    _ => 1,
                })
                .sum()
        })
    }
    let prefix = ns.ns.prefix();
    let shm = std::fs::read_dir("/dev/shm").map_or(0, |rd| {
        rd.flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .count()
    });
    shm + count(&ns.ns.root_path())
}

#[test]
fn a_thousand_crashing_clients_leak_nothing() {
    use std::os::unix::process::ExitStatusExt;
    use std::time::{Duration, Instant};
    const CRASHES: usize = 1000;
    const AT_ONCE: usize = 4;
    let srv = Served::start("crashers", &[]);
    let client = srv.client();
    let victim = client
        .register_robot("victim", &poe_calib_proto::builtin::puma560_nominal())
        .unwrap();
    let pid = srv.d.pid();
    let fds = || {
        std::fs::read_dir(format!("/proc/{pid}/fd"))
            .unwrap()
            .count()
    };
    // The baseline in the steady state: the daemon's writer and solver threads open their own
    // iceoryx2 nodes as they start, which on a loaded machine can be after the first answer. So
    // push once, and wait until the count holds still.
    victim
        .push(&poe_calib_client::paper_dataset(3, 2).samples)
        .unwrap();
    let settle = Instant::now();
    let mut files0 = namespace_files(&srv.ns);
    loop {
        std::thread::sleep(Duration::from_millis(300));
        let now = namespace_files(&srv.ns);
        if now == files0 || settle.elapsed() > Duration::from_secs(10) {
            break;
        }
        files0 = now;
    }
    let (fds0, rss0) = (fds(), rss_kib(pid));
    let exe = std::env::current_exe().unwrap();
    let mut killed = 0;
    let mut rss_half = 0;
    let t = Instant::now();
    for round in 0..CRASHES / AT_ONCE {
        if round == CRASHES / AT_ONCE / 2 {
            rss_half = rss_kib(pid);
        }
        let children: Vec<_> = (0..AT_ONCE)
            .map(|k| {
                std::process::Command::new(&exe)
                    .args(["--exact", "hardening::helper_crashing_client", "--ignored"])
                    .env(CRASH_NS_ENV, srv.ns.name())
                    .env(CRASH_CRED_ENV, victim.credential().to_string())
                    .env(CRASH_WAIT_ENV, if k % 2 == 0 { "1" } else { "0" })
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .unwrap()
            })
            .collect();
        for mut c in children {
            killed += usize::from(c.wait().unwrap().signal() == Some(9));
        }
    }
    let crashed_in = t.elapsed();
    assert_eq!(killed, CRASHES, "every helper got as far as its crash");
    // The daemon notices each dead process and cleans its nodes and services.
    let t = Instant::now();
    loop {
        let (clients, files) = (client.status().unwrap().clients, namespace_files(&srv.ns));
        if clients == 1 && files <= files0 {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "after {CRASHES} crashes: {clients} clients, {files} files (from {files0})"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let (fds1, rss1) = (fds(), rss_kib(pid));
    let samples = victim.status().unwrap().samples;
    eprintln!(
        "{CRASHES} crashed clients in {crashed_in:?}, cleaned in {:?}: files {files0} -> {}, \
         fds {fds0} -> {fds1}, RSS {rss0} -> {rss_half} (half-way) -> {rss1} KiB, \
         {samples} samples stored",
        t.elapsed(),
        namespace_files(&srv.ns)
    );
    assert!(fds1 <= fds0 + 4, "file descriptors {fds0} -> {fds1}");
    // The heap's high-water mark is reached within the first crashes (freed memory stays with
    // the allocator, and moves a few MB either way); the second 500 must not grow it by more
    // than 16 MB, which a leak of 32 KiB per client would.
    assert!(
        rss1 < rss_half + 16 * 1024,
        "RSS {rss0} -> {rss_half} (half-way) -> {rss1} KiB"
    );
    // Acknowledged pushes (every other helper waited for its acknowledgement) are stored.
    assert!(
        samples >= 3 + 3 * (CRASHES as u64 / 2) && samples <= 3 + 3 * CRASHES as u64,
        "{samples}"
    );
    // And the daemon still serves.
    victim
        .push(&poe_calib_client::paper_dataset(3, 1).samples)
        .unwrap();
}

/// A client id is visible in service names, but only the process that said `Hello` acts for
/// it: another process's `Goodbye` (or `Hello`) under that id is dropped.
#[test]
fn only_the_process_that_said_hello_acts_for_its_client_id() {
    use poe_calib_proto::wire::{codec, Reply, Request};
    let srv = Served::start("spoof", &[]);
    // The daemon is listening once a library client (which retries its Hello) is answered.
    srv.client().status().unwrap();
    let id = 0x5b0f_0000_0000_0001;
    let real = RawClient::new(&srv.ns, id);
    let status = codec::encode(&real.envelope(1, Request::Status)).unwrap();
    real.send_request(&status);
    assert!(matches!(real.reply(), Reply::Status(_)));
    // Another port (as another process would have) speaks for the same id.
    let impostor = RawClient::impostor(&srv.ns, id);
    // On the client's own request service (where Goodbye travels) and on the shared one.
    let goodbye = codec::encode(&impostor.envelope(0, Request::Goodbye)).unwrap();
    impostor.send_request(&goodbye);
    impostor.send(&goodbye);
    std::thread::sleep(std::time::Duration::from_millis(300));
    // Still connected: a request of the real client is answered.
    real.send_request(&codec::encode(&real.envelope(2, Request::Status)).unwrap());
    match real.reply() {
        Reply::Status(_) => {}
        other => panic!("{other:?}"),
    }
    assert!(
        srv.d
            .log()
            .contains("a request for a client from another process dropped"),
        "{}",
        srv.d.log()
    );
}

/// Every sequence is either stored or refused: sequence 0, and one too far below the client's
/// highest to tell from a retransmission, are refused, never acknowledged as duplicates.
#[test]
fn a_batch_is_stored_or_refused_never_acknowledged_unstored() {
    use poe_calib_proto::wire::{ErrorCode, Reply};
    let srv = Served::start("sequences", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &poe_calib_proto::builtin::puma560_nominal())
        .unwrap();
    let cred = robot.credential();
    let raw = RawClient::new(&srv.ns, 0x5e9_0000_0000_0001);
    // The daemon opens this client's services on Hello; a status answered after it says they
    // are open.
    let status = poe_calib_proto::wire::codec::encode(
        &raw.envelope(1, poe_calib_proto::wire::Request::Status),
    )
    .unwrap();
    raw.send_request(&status);
    assert!(matches!(raw.reply(), Reply::Status(_)));
    let samples = poe_calib_client::paper_dataset(4, 1).samples;
    let refused = |reply: Reply, what: &str| match reply {
        Reply::BatchRejected { code, message, .. } => {
            assert_eq!(code, ErrorCode::InvalidSequence, "{what}: {message}");
            message
        }
        other => panic!("{what}: {other:?}"),
    };
    raw.send_batch("r1", cred, 0, &samples);
    let m = refused(raw.reply(), "sequence 0");
    assert!(m.contains("start at 1"), "{m}");
    raw.send_batch("r1", cred, 1, &samples);
    assert!(matches!(
        raw.reply(),
        Reply::BatchAck {
            duplicate: false,
            ..
        }
    ));
    // A retransmission is a duplicate: its samples are durable.
    raw.send_batch("r1", cred, 1, &samples);
    assert!(matches!(
        raw.reply(),
        Reply::BatchAck {
            duplicate: true,
            ..
        }
    ));
    let other = poe_calib_client::paper_dataset(4, 2).samples;
    raw.send_batch("r1", cred, 10_000, &other);
    assert!(matches!(
        raw.reply(),
        Reply::BatchAck {
            duplicate: false,
            ..
        }
    ));
    // 5 was never sent and lies more than the window below 10000: refused, not "duplicate".
    let third = poe_calib_client::paper_dataset(4, 3).samples;
    raw.send_batch("r1", cred, 5, &third);
    let m = refused(raw.reply(), "sequence 5");
    assert!(m.contains("cannot be told from a retransmission"), "{m}");
    assert_eq!(
        robot.status().unwrap().samples,
        8,
        "exactly the two stored batches"
    );
}

/// A client that floods requests: past its rate it is told so (`Limit`), its excess is dropped,
/// and another client is served all along. Its requests travel on its own request service, so
/// it fills only its own queue: while the flooder's sends find its queue full, another client's
/// every send is delivered (with one shared queue, they were refused together).
#[test]
fn a_flooding_client_is_limited_and_told_and_slows_nobody() {
    use poe_calib_proto::wire::{codec, ErrorCode, Reply, ReplyEnvelope, Request};
    // A low limit, so that the flood passes it however fast this machine drains it.
    let srv = Served::start("flood", &["--max-requests-per-second", "5000"]);
    let good = srv.client();
    let raw = RawClient::new(&srv.ns, 0xf100_d000_0000_0003);
    let other = RawClient::new(&srv.ns, 0x600d_0000_0000_0004);
    let status = codec::encode(&raw.envelope(1, Request::Status)).unwrap();
    let other_status = codec::encode(&other.envelope(1, Request::Status)).unwrap();
    let (mut answered, mut limited, mut served) = (0, Vec::new(), 0);
    let (mut flooder_refused, mut other_sent) = (0, 0);
    let t = std::time::Instant::now();
    while t.elapsed() < std::time::Duration::from_secs(2) {
        for _ in 0..500 {
            if raw.send_request(&status) == 0 {
                flooder_refused += 1;
            }
        }
        // Right after the burst, while the flooder's queue is full.
        assert_eq!(
            other.send_request(&other_status),
            1,
            "another client's request was refused beside the flooder (after {other_sent})"
        );
        other_sent += 1;
        while other.replies.receive().ok().flatten().is_some() {}
        while let Ok(Some(s)) = raw.replies.receive() {
            match codec::decode::<ReplyEnvelope>(s.payload()).unwrap().body {
                Reply::Status(_) => answered += 1,
                Reply::Error { code, message } => {
                    assert_eq!(code, ErrorCode::Limit, "{message}");
                    limited.push(message);
                }
                other => panic!("{other:?}"),
            }
        }
        if let Err(e) = good.status() {
            panic!(
                "the good client ({:016x}) is not served during the flood: {e}\n{}",
                good.id(),
                srv.d
                    .log()
                    .lines()
                    .filter(|l| l.contains("request rate"))
                    .collect::<Vec<_>>()
                    .join("\n")
            );
        }
        served += 1;
        // A well-behaved client: a request every millisecond or so, far below the limit.
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let elapsed = t.elapsed().as_secs_f64();
    eprintln!(
        "flood: {answered} answered in {elapsed:.2} s, {} told to slow down ({:?}), good client \
         served {served} times",
        limited.len(),
        limited.first()
    );
    assert!(!limited.is_empty(), "the flooder was never told");
    assert!(
        flooder_refused > 0,
        "the flooder's queue never filled, so the test showed nothing"
    );
    eprintln!("flooder: {flooder_refused} sends found its own queue full; the other client's {other_sent} all delivered");
    assert!(
        limited[0].contains("too many requests: at most 5000 a second"),
        "{}",
        limited[0]
    );
    // The limit is a token bucket of 500 (a tenth) refilled at 5,000/s, and every answer counted
    // was admitted between the first send and the last read, so at most 500 + 5,000 x elapsed
    // were: a slow machine only lowers the count, so the bound needs no margin for noise; 5 % is
    // for the bucket's rounding. Catches a limiter that admits twice its rate or never empties
    // (the older bound, 15,000 in 2 s, let a limit of 7,000/s pass).
    let most = 500.0 + 5000.0 * elapsed * 1.05;
    assert!(
        answered as f64 <= most,
        "{answered} answered in {elapsed:.2} s: more than the limit's {most:.0}"
    );
    // And the flooder is limited, not shut out: it is answered at a fraction of its rate at
    // least, even when its reply queue (64) overflows between its reads on a loaded machine.
    // Catches a bucket that never refills (500 answers in all).
    assert!(answered >= 1000, "{answered} answered in {elapsed:.2} s");
    assert!(
        limited.len() <= 3,
        "told at most once a second: {}",
        limited.len()
    );
    assert!(served > 10);
}

/// Numerically hostile data through the daemon: repeated poses, gross outliers, and values the
/// boundary refuses. Every calibration either fails with a clear reason or stores and returns a
/// finite model with a report that says what it could not identify.
#[test]
fn hostile_data_gives_a_diagnostic_and_never_a_non_finite_model() {
    use poe_calib_client::{paper_dataset, ClientError};
    use poe_calib_proto::wire::{CalibrateOptions, ErrorCode};
    use poe_calib_proto::{builtin, Target};
    let srv = Served::start("hostile", &[]);
    let client = srv.client();
    let nominal = builtin::puma560_nominal();
    let finite = |m: &poe_calib_proto::PoeModel| {
        m.validate().is_ok()
            && m.joints
                .iter()
                .all(|j| j.screw.iter().all(|x| x.is_finite()))
            && m.home.trans.iter().all(|x| x.is_finite())
    };

    // One pose, repeated 30 times: nothing beyond it can be identified.
    let same = client.register_robot("same", &nominal).unwrap();
    let one = paper_dataset(1, 3).samples[0];
    same.push(&vec![one; 30]).unwrap();
    let got = same
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert!(finite(&got.model));
    assert_eq!(
        got.report["termination"], "rank_deficient",
        "{}",
        got.report["message"]
    );
    assert!(got.report["unidentifiable"]
        .as_array()
        .is_some_and(|u| !u.is_empty()));

    // Gross outliers among good data: flagged, and the model stays finite.
    let out = client.register_robot("outliers", &nominal).unwrap();
    let mut data = paper_dataset(40, 4).samples;
    for s in data.iter_mut().step_by(10) {
        if let Target::Pose(p) = &mut s.target {
            p.trans.x += 5e4;
        }
    }
    out.push(&data).unwrap();
    let got = out
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert!(finite(&got.model));
    let flagged = got.report["outliers"].as_array().map_or(0, |o| o.len());
    assert!(flagged >= 4, "{} outliers flagged", flagged);

    // Values the boundary refuses, naming sample and field; nothing of the batch is stored.
    let mut bad = paper_dataset(3, 5).samples;
    bad[1].q[0] = 1e300;
    match out.push(&bad) {
        Err(ClientError::Rejected { code, message, .. }) => {
            assert_eq!(code, ErrorCode::InvalidSample);
            assert!(
                message.contains("sample 1")
                    && message.contains("q[0]")
                    && message.contains("out of range"),
                "{message}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(out.status().unwrap().samples, 40);
    // No samples at all: a clear failure, and the history is untouched.
    let empty = client.register_robot("empty", &nominal).unwrap();
    match empty.calibrate(&CalibrateOptions::default(), |_, _| {}) {
        Err(ClientError::Daemon { code, message }) => {
            assert_eq!(code, ErrorCode::CalibrationFailed, "{message}");
        }
        other => panic!("{:?}", other.map(|c| c.version)),
    }
    assert_eq!(empty.history().unwrap().len(), 1);
    // Everything stored is finite.
    for name in ["same", "outliers"] {
        let (_, m) = client.robot(name).unwrap().model(None).unwrap();
        assert!(finite(&m), "{name}");
    }
}

/// A client that missed its session's `Welcome` (a restarted daemon's answer lost in an
/// overflowing reply queue, or on a link) signs with a session the daemon no longer has. Its
/// first refusal comes after the `Welcome` sent again, so it can sign anew: here its batch is
/// stored once it does. Catches a client locked out for as long as it lives.
#[test]
fn a_client_that_missed_its_welcome_gets_it_again_with_the_refusal() {
    use poe_calib_proto::wire::{codec, ErrorCode, Reply, ReplyEnvelope};
    let srv = Served::start("rewelcome", &[]);
    let cred = srv
        .client()
        .register_robot("r1", &poe_calib_proto::builtin::puma560_nominal())
        .unwrap()
        .credential();
    let mut raw = RawClient::new(&srv.ns, 0x7e1c_0000_0000_0001);
    let session = raw.session;
    raw.session = [0xee; 16]; // the one it would have kept from the daemon before
    let samples = poe_calib_client::paper_dataset(4, 1).samples;
    raw.send_batch("r1", cred, 1, &samples);
    let next = || -> Reply {
        let t = std::time::Instant::now();
        loop {
            if let Ok(Some(s)) = raw.replies.receive() {
                return codec::decode::<ReplyEnvelope>(s.payload()).unwrap().body;
            }
            assert!(t.elapsed().as_secs() < 10, "no reply in 10 s");
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    };
    match next() {
        Reply::Welcome { session: s, .. } => assert_eq!(s, session),
        other => panic!("expected the Welcome again first, got {other:?}"),
    }
    assert!(matches!(
        next(),
        Reply::BatchRejected {
            code: ErrorCode::Unauthorized,
            ..
        }
    ));
    raw.session = session;
    raw.send_batch("r1", cred, 1, &samples);
    assert!(matches!(
        next(),
        Reply::BatchAck {
            duplicate: false,
            ..
        }
    ));
}
