//! Tests written against an audit of tests that could not fail: each one holds a claim (the
//! README's, or the protocol's) to its size, and says in a comment which bug it catches.

use crate::daemon::{connect, Served};
use crate::util::{TestEnv, TestNs};
use poe_calib_client::{paper_dataset, BatchAck, Client, ClientError, ClientOptions, Credential};
use poe_calib_proto::builtin;
use poe_calib_proto::wire::{CalibrateOptions, ErrorCode};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_poe-calib");

/// A child process, killed and reaped when it drops (unless taken first).
struct Reaped(Option<Child>);

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Every answer the daemon publishes to one client, read beside the client library from a
/// second subscriber on the client's reply service: the library keeps one answer per
/// sequence, the tap sees them all.
struct ReplyTap {
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    _service: poe_calib_proto::services::BytesService,
    sub: iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, [u8], ()>,
    /// (sequence, duplicate) of every batch acknowledgement seen so far.
    acks: Vec<(u64, bool)>,
}

impl ReplyTap {
    fn new(ns: &TestNs, client: u64) -> ReplyTap {
        use poe_calib_proto::{services, wire};
        let node = ns.node();
        let name = services::name(&wire::reply_service(client)).unwrap();
        let service = services::open_reply_service(&node, &name, services::Opener::Daemon).unwrap();
        let sub = service
            .subscriber_builder()
            .buffer_size(wire::REPLY_BUFFER)
            .create()
            .unwrap();
        ReplyTap {
            _node: node,
            _service: service,
            sub,
            acks: Vec::new(),
        }
    }

    /// Reads what arrived (call it often: the service keeps the last 64 answers).
    fn drain(&mut self) {
        use poe_calib_proto::wire::{codec, Reply, ReplyEnvelope};
        while let Some(s) = self.sub.receive().unwrap() {
            if let Reply::BatchAck {
                sequence,
                duplicate,
                ..
            } = codec::decode::<ReplyEnvelope>(s.payload()).unwrap().body
            {
                self.acks.push((sequence, duplicate));
            }
        }
    }

    /// The `duplicate` flags of every answer to batch `sequence`, waiting up to 10 s until
    /// there are at least `n`.
    fn answers(&mut self, sequence: u64, n: usize) -> Vec<bool> {
        let t = Instant::now();
        loop {
            self.drain();
            let got: Vec<bool> = self
                .acks
                .iter()
                .filter(|a| a.0 == sequence)
                .map(|a| a.1)
                .collect();
            if got.len() >= n || t.elapsed() > Duration::from_secs(10) {
                return got;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// The same (client, sequence) twice on purpose, through the client library: after the first
/// is acknowledged, and at once (while the first may still be being written), and again after a
/// daemon crash. Every resend is answered `duplicate`, the flag reaches the caller, and the
/// samples are stored exactly once, also in what recovery reads back.
///
/// The robot pushes with repeats on, so the daemon's other deduplication (by content) is off:
/// only (client, sequence) can make a resend a duplicate, and the control push (the same samples
/// under a new sequence) is stored again. Catches: a daemon that stores a retransmission again,
/// or journals it twice (seen after the restart); one that forgets its (client, sequence) record
/// across a restart; one that answers a resend `duplicate: false`; a client library that drops
/// the flag on its way to the caller.
#[test]
fn the_same_client_and_sequence_twice_is_stored_once_across_a_restart() {
    let mut srv = Served::start("dupseq", &[]);
    let client = Client::connect_with(
        &srv.ns.ns,
        ClientOptions {
            timeout: Duration::from_secs(30),
            // Slow, so that the library's own retransmissions (whose answers could stand in
            // for the resends') are rare; the resends here are explicit.
            retransmit_after: Duration::from_secs(1),
        },
    )
    .unwrap();
    let mut tap = ReplyTap::new(&srv.ns, client.id());
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap()
        .with_repeats(true);
    let samples = |r: &poe_calib_client::Robot| r.status().unwrap().samples;
    let one = |acks: Vec<BatchAck>| {
        assert_eq!(acks.len(), 1, "{acks:?}");
        acks[0]
    };

    // (a) After the first is acknowledged.
    let a = paper_dataset(40, 1).samples;
    let first = one(robot.push(&a).unwrap());
    assert!(!first.duplicate, "{first:?}");
    assert_eq!(samples(&robot), 40);
    client.set_next_sequence(first.sequence);
    let again = one(robot.push(&a).unwrap());
    assert_eq!(again.sequence, first.sequence);
    assert!(
        again.duplicate,
        "a resend of an acknowledged batch is a duplicate: {again:?}"
    );
    assert_eq!(samples(&robot), 40, "the resend stored nothing");
    // The control: the same samples under a new sequence are stored (repeats are on).
    let control = one(robot.push(&a).unwrap());
    assert!(
        control.sequence > first.sequence && !control.duplicate,
        "{control:?}"
    );
    assert_eq!(samples(&robot), 80);

    // (b) At once: a full batch (the longest write), and the same sequence straight behind it.
    let b = paper_dataset(poe_calib_proto::wire::MAX_BATCH_SAMPLES, 2).samples;
    let seq_b = robot.push_pipelined(&b).unwrap();
    assert_eq!(seq_b.len(), 1);
    let seq_b = seq_b[0];
    client.set_next_sequence(seq_b);
    let got = one(robot.push(&b).unwrap());
    assert_eq!(got.sequence, seq_b);
    let answers = tap.answers(seq_b, 2);
    assert!(answers.len() >= 2, "two sends, one answer: {answers:?}");
    assert_eq!(
        answers.iter().filter(|d| !**d).count(),
        1,
        "exactly one send of batch {seq_b} is stored, every other is a duplicate: {answers:?}"
    );
    // The library hands on the first answer it got, flag and all.
    assert_eq!(got.duplicate, answers[0], "{got:?} {answers:?}");
    let stored = 80 + b.len() as u64;
    assert_eq!(samples(&robot), stored, "the batch is stored once");

    // (c) After a crash: recovery reads the journal back, and it holds each batch once; the
    // (client, sequence) records survive, so resends are still duplicates.
    srv.d.restart();
    assert_eq!(samples(&robot), stored, "after the restart");
    for (seq, data) in [(first.sequence, &a), (seq_b, &b)] {
        client.set_next_sequence(seq);
        let r = one(robot.push(data).unwrap());
        assert!(r.duplicate, "batch {seq} resent after the restart: {r:?}");
    }
    assert_eq!(samples(&robot), stored, "the resends after the restart");
    tap.drain();
    for seq in [first.sequence, seq_b] {
        let stored_answers = tap.acks.iter().filter(|x| x.0 == seq && !x.1).count();
        assert_eq!(stored_answers, 1, "batch {seq}: {:?}", tap.acks);
    }
}

/// `load` while the daemon loses everything: it is killed, its data directory wiped, and it
/// comes back empty, so the robots' acknowledged samples are gone and the robots unknown.
/// `load` must count them as lost and fail. Catches: the accounting that measures loss only
/// for robots that finish (here a robot's final count fails, as its robot is gone): `load`
/// then failed on "robot 1 failed" without a summary and without counting what was lost.
#[test]
fn load_counts_acknowledged_samples_a_wiped_daemon_lost() {
    let mut srv = Served::start("loadloss", &[]);
    let client = srv.client();
    client.status().unwrap();
    const BATCH: u64 = 50;
    const WINDOW: u64 = 8;
    let mut load = Reaped(Some(
        Command::new(BIN)
            .args(["load", "--namespace", srv.ns.name(), "--robots", "2"])
            .args(["--duration", "8", "--batch", &BATCH.to_string()])
            .args([
                "--window",
                &WINDOW.to_string(),
                "--prefix",
                "lost",
                "--json",
            ])
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    ));
    // Wait until the daemon holds 1000 samples of each robot: with at most 8 batches of 50 in
    // flight, each robot has then been acknowledged at least 1000 - 8 x 50 = 600 samples.
    const HELD: u64 = 1000;
    let t = Instant::now();
    loop {
        let st = client.status().unwrap();
        let held = |n: &str| {
            st.robots
                .iter()
                .find(|r| r.name == n)
                .map_or(0, |r| r.samples)
        };
        if held("lost-1") >= HELD && held("lost-2") >= HELD {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(6),
            "the load did not get going: {st:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(client);
    // Everything goes: the daemon, its data directory; it comes back empty.
    srv.d.kill9();
    std::fs::remove_dir_all(srv.env.path("data")).unwrap();
    srv.d.restart();
    let out = load.0.take().unwrap().wait_with_output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        !out.status.success(),
        "load succeeded although its samples are gone:\n{stdout}\n{stderr}"
    );
    let v: serde_json::Value = serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("load printed no summary ({e}):\n{stdout}\n{stderr}"));
    let lost = v["lost"].as_u64().unwrap();
    let least = 2 * (HELD - WINDOW * BATCH);
    assert!(
        lost >= least,
        "lost {lost}, but at least {least} acknowledged samples are gone: {v}"
    );
    assert!(lost <= v["samples_acked"].as_u64().unwrap(), "{v}");
    assert!(stderr.contains("lost"), "{stderr}");
}

/// A credential differing from the robot's only in its last byte, or only in its first, is
/// refused for a push and for a removal, through the library and through the CLI's hex
/// argument. Catches: a comparison over part of the 16 bytes (a prefix, a half, a zip over a
/// shortened slice), and a hex parser that drops or ignores a digit at either end.
#[test]
fn a_credential_one_byte_off_is_refused_for_push_and_remove() {
    let srv = Served::start("cred-byte", &[]);
    let client = srv.client();
    let robot = client
        .register_robot("r1", &builtin::puma560_nominal())
        .unwrap();
    let right = robot.credential();
    robot.push(&paper_dataset(10, 1).samples).unwrap();
    let data = srv
        .env
        .simulate("d.json", "puma560-actual", 5, &["--seed", "3"]);
    let ns = srv.ns.name();
    for (place, byte) in [("last", 15), ("first", 0)] {
        let mut wrong = right;
        wrong.0[byte] ^= 0x01;
        assert_ne!(wrong, right);
        let h = client.robot("r1").unwrap().with_credential(wrong);
        match h.push(&paper_dataset(5, 9).samples) {
            Err(ClientError::Rejected { code, .. }) => {
                assert_eq!(code, ErrorCode::Unauthorized, "push, {place} byte")
            }
            other => panic!("push with the {place} byte off: {other:?}"),
        }
        match h.remove() {
            Err(ClientError::Daemon { code, .. }) => {
                assert_eq!(code, ErrorCode::Unauthorized, "remove, {place} byte")
            }
            other => panic!("remove with the {place} byte off: {other:?}"),
        }
        // The CLI, from the hex digits: the wrong one differs from the right one in the last
        // (or first) digit only.
        let hex = wrong.to_string();
        assert_eq!(
            hex.chars()
                .zip(right.to_string().chars())
                .filter(|(a, b)| a != b)
                .count(),
            1
        );
        for verb in [&["push", "--data", data.as_str()][..], &["remove"][..]] {
            let mut args = vec![verb[0], "--namespace", ns, "--robot", "r1"];
            args.extend(["--credential", hex.as_str()]);
            args.extend(&verb[1..]);
            let err = srv.env.fails(&args);
            assert!(err.contains("wrong credential"), "{args:?}: {err}");
        }
    }
    let st = robot.status().unwrap();
    assert_eq!(
        st.samples, 10,
        "nothing was stored by the wrong credentials"
    );
    // The right one still does both.
    robot.push(&paper_dataset(5, 9).samples).unwrap();
    robot.remove().unwrap();
    assert!(client.status().unwrap().robots.is_empty());
}

/// Every rendering of a credential that a log line could plausibly hold.
fn renderings(c: &Credential) -> Vec<(String, Vec<u8>)> {
    let b = c.0;
    let hex = |bytes: &[u8]| bytes.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let mut rev = b;
    rev.reverse();
    let (lo, hi) = (
        u64::from_le_bytes(b[..8].try_into().unwrap()),
        u64::from_le_bytes(b[8..].try_into().unwrap()),
    );
    let b64 = |alphabet: &[u8; 64], pad: bool| {
        let mut s = String::new();
        for chunk in b.chunks(3) {
            let n = chunk
                .iter()
                .enumerate()
                .fold(0u32, |n, (i, x)| n | ((*x as u32) << (16 - 8 * i)));
            for i in 0..=chunk.len() {
                s.push(alphabet[((n >> (18 - 6 * i)) & 63) as usize] as char);
            }
            if pad {
                s.extend(std::iter::repeat_n('=', 3 - chunk.len()));
            }
        }
        s
    };
    let std64 = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let url64 = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_";
    let mut out: Vec<(&str, String)> = vec![
        ("hex", hex(&b)),
        ("upper-case hex", hex(&b).to_uppercase()),
        ("hex of the reversed bytes (a u128 LE)", hex(&rev)),
        ("its upper case", hex(&rev).to_uppercase()),
        ("u128 LE, decimal", u128::from_le_bytes(b).to_string()),
        ("u128 BE, decimal", u128::from_be_bytes(b).to_string()),
        ("first half as a u64 LE, hex", format!("{lo:016x}")),
        ("second half as a u64 LE, hex", format!("{hi:016x}")),
        ("first half, hex", hex(&b[..8])),
        ("second half, hex", hex(&b[8..])),
        ("base64", b64(std64, true)),
        ("base64 unpadded", b64(std64, false)),
        ("base64url", b64(url64, false)),
    ];
    // Debug of the array, in every layout (compared with whitespace removed).
    for f in [
        format!("{b:?}"),
        format!("{b:x?}"),
        format!("{b:X?}"),
        format!("{b:02x?}"),
        format!("{b:#04x?}"),
        format!("{b:#?}"),
    ] {
        out.push((
            "the array's Debug",
            f.chars().filter(|c| !c.is_whitespace()).collect(),
        ));
    }
    let mut v: Vec<(String, Vec<u8>)> = out
        .into_iter()
        .map(|(what, s)| (format!("{what} {s}"), s.into_bytes()))
        .collect();
    v.push(("the raw bytes".into(), b.to_vec()));
    v
}

/// A daemon at `RUST_LOG=trace` (and iceoryx2 at trace) through a robot's whole life, with
/// the right credential and wrong ones: its log never holds any of them in any rendering.
/// Catches: a credential in a `tracing` field or span (a request or batch header logged whole
/// with a derived Debug, a `credential = %c` field), at any level.
#[test]
fn the_daemon_never_logs_a_credential_even_at_trace() {
    let env = TestEnv::new("cred-log");
    let ns = TestNs::new();
    let log_path = env.path("serve.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let mut daemon = Reaped(Some(
        Command::new(BIN)
            .args(["serve", "--namespace", ns.name(), "--data-dir"])
            .arg(env.path("data"))
            .env("RUST_LOG", "trace")
            .env("IOX2_LOG_LEVEL", "trace")
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap(),
    ));
    let pid = daemon.0.as_ref().unwrap().id();
    let right = Credential::random();
    let mut wrong_last = right;
    wrong_last.0[15] ^= 0x01;
    let mut wrong_first = right;
    wrong_first.0[0] ^= 0x80;
    {
        let client = connect(&ns);
        let nominal = builtin::puma560_nominal();
        let robot = client.register_robot_with("r1", &nominal, right).unwrap();
        robot.push(&paper_dataset(20, 1).samples).unwrap();
        robot
            .calibrate(&CalibrateOptions::default(), |_, _| {})
            .unwrap();
        for wrong in [wrong_last, wrong_first] {
            assert!(client.register_robot_with("r1", &nominal, wrong).is_err());
            let h = client.robot("r1").unwrap().with_credential(wrong);
            assert!(h.push(&paper_dataset(3, 2).samples).is_err());
            assert!(h
                .calibrate(&CalibrateOptions::default(), |_, _| {})
                .is_err());
            assert!(h.rollback(0).is_err());
            assert!(h.remove().is_err());
        }
        robot.remove().unwrap();
        assert!(client.status().unwrap().robots.is_empty());
    }
    // SIGTERM, so that the daemon logs its shutdown and every buffered line is written.
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let t = Instant::now();
    while daemon.0.as_mut().unwrap().try_wait().unwrap().is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "the daemon did not stop"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let bytes = std::fs::read(&log_path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    // The log is not empty of what matters: it saw the robot and the refusals, at trace.
    assert!(text.contains("r1"), "{text}");
    assert!(text.contains("wrong credential"), "{text}");
    assert!(
        text.contains("TRACE") || text.contains("DEBUG"),
        "nothing below info was logged"
    );
    let squeezed: Vec<u8> = bytes
        .iter()
        .copied()
        .filter(|b| !b.is_ascii_whitespace())
        .collect();
    for (who, c) in [
        ("the right credential", right),
        ("a wrong one (last byte)", wrong_last),
        ("a wrong one (first byte)", wrong_first),
    ] {
        for (what, needle) in renderings(&c) {
            for hay in [&bytes, &squeezed] {
                assert!(
                    !hay.windows(needle.len()).any(|w| w == needle.as_slice()),
                    "the daemon's log holds {who} as {what}"
                );
            }
        }
    }
}

/// `HELPER_NS`: the namespace the helper process of
/// `a_dead_clients_process_is_dropped_within_a_second` connects to.
const HELPER_NS: &str = "POE_CALIB_TEST_AUDIT_NS";

/// Not a test of its own: the client process of
/// `a_dead_clients_process_is_dropped_within_a_second`. It connects, prints its id, and waits
/// to be killed.
#[test]
#[ignore = "a helper process, started by another test"]
fn helper_waiting_client() {
    let Ok(ns) = std::env::var(HELPER_NS) else {
        return;
    };
    let ns = poe_calib_proto::wire::Namespace::new(&ns).unwrap();
    let client = Client::connect(&ns).unwrap();
    println!("ready {:x}", client.id());
    use std::io::Write;
    std::io::stdout().flush().unwrap();
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// docs/RELIABILITY.md: "Clients whose process is gone are dropped within a second and their iceoryx2
/// resources cleaned." The daemon checks its clients' processes once a sweep interval (1 s by
/// default), so a client killed with SIGKILL is gone from `status`, and its batch service from
/// the namespace, within that second; the bound allows 2 s more for a loaded 2-core machine.
/// Catches: a sweep that runs only on the slow (10 s) period, or only when the loop is idle, or
/// drops the client but leaves its services (the older test allowed 15 s).
#[test]
fn a_dead_clients_process_is_dropped_within_a_second() {
    use std::io::BufRead;
    const BOUND: Duration = Duration::from_secs(3);
    let srv = Served::start("dropped", &[]);
    let client = srv.client();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "audit::helper_waiting_client",
            "--ignored",
            "--nocapture",
        ])
        .env(HELPER_NS, srv.ns.name())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    while !line.starts_with("ready") {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "helper exited early");
    }
    let id = u64::from_str_radix(line.split_whitespace().nth(1).unwrap(), 16).unwrap();
    assert_eq!(client.status().unwrap().clients, 2);
    let cfg = srv.ns.ns.config().unwrap();
    let batch = poe_calib_proto::services::name(&poe_calib_proto::wire::batch_service(id)).unwrap();
    let exists = || {
        use iceoryx2::service::Service as _;
        iceoryx2::prelude::ipc::Service::does_exist(
            &batch,
            &cfg,
            iceoryx2::service::messaging_pattern::MessagingPattern::PublishSubscribe,
        )
        .unwrap()
    };
    assert!(exists());
    child.kill().unwrap();
    child.wait().unwrap();
    let t = Instant::now();
    loop {
        let clients = client.status().unwrap().clients;
        if clients == 1 && !exists() {
            break;
        }
        assert!(
            t.elapsed() < BOUND,
            "{:?} after the kill: {clients} clients, its batch service exists: {}",
            t.elapsed(),
            exists()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    eprintln!("a killed client dropped in {:?}", t.elapsed());
}

/// docs/FORMATS.md: export rewrites only the chain's joint `<origin>` elements; "links, meshes,
/// transmissions, comments and formatting are kept byte for byte". With every joint origin
/// blanked out, the corrected URDF equals the nominal byte for byte, and every origin outside a
/// joint (visuals, collisions, inertials) is the nominal's. Catches: any reformatting,
/// reordering, dropped or added text outside the joint origins, and a rewritten link origin,
/// which the older checks (three substrings kept) could not see.
#[test]
fn export_keeps_everything_but_the_joint_origins_byte_for_byte() {
    let env = TestEnv::new("bytes");
    let p = |f: &str| env.path(f).display().to_string();
    let urdf = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/urdf/ur5_robot.urdf"
    );
    let chain = ["--tip", "tool0", "--length-unit", "mm"];
    let mut args = vec!["import", "--urdf", urdf, "--out"];
    let nominal = p("nominal.json");
    args.push(&nominal);
    args.extend(chain);
    env.ok(&args);
    let model = poe_calib_proto::formats::load_model(std::path::Path::new(&nominal)).unwrap();
    let cal = poe_calib_client::perturb(&model, 2e-3, 0.5, 7);
    let cal_file = env.write("cal.json", &poe_calib_proto::formats::model_to_json(&cal));
    let corrected = p("corrected.urdf");
    let mut args = vec![
        "export", "--model", &cal_file, "--urdf", urdf, "--out", &corrected,
    ];
    args.extend(chain);
    env.ok(&args);

    /// The text with each `<origin>` element replaced by a mark, and the origins, each with
    /// whether it is a joint's.
    fn split(text: &str) -> (String, Vec<(bool, &str)>) {
        let (mut rest, mut at) = (String::new(), 0);
        let mut origins = Vec::new();
        while let Some(k) = text[at..].find("<origin") {
            let start = at + k;
            let open = &text[start..];
            let tag_end = open.find('>').unwrap() + 1;
            let len = if open[..tag_end].ends_with("/>") {
                tag_end
            } else {
                open.find("</origin>").unwrap() + "</origin>".len()
            };
            let before = &text[..start];
            let in_joint = match (before.rfind("<joint"), before.rfind("</joint>")) {
                (Some(o), Some(c)) => o > c,
                (Some(_), None) => true,
                _ => false,
            };
            rest.push_str(&text[at..start]);
            rest.push_str("\u{1}origin\u{1}");
            origins.push((in_joint, &text[start..start + len]));
            at = start + len;
        }
        rest.push_str(&text[at..]);
        (rest, origins)
    }
    let (a, b) = (
        std::fs::read_to_string(urdf).unwrap(),
        std::fs::read_to_string(&corrected).unwrap(),
    );
    let ((rest_a, origins_a), (rest_b, origins_b)) = (split(&a), split(&b));
    if rest_a != rest_b {
        let at = rest_a
            .bytes()
            .zip(rest_b.bytes())
            .position(|(x, y)| x != y)
            .unwrap_or(rest_a.len().min(rest_b.len()));
        let show = |s: &str| s[at.saturating_sub(200)..(at + 200).min(s.len())].to_string();
        panic!(
            "outside the origins, the export differs from the nominal at byte {at}:\n--- nominal\n{}\n--- corrected\n{}",
            show(&rest_a),
            show(&rest_b)
        );
    }
    assert_eq!(origins_a.len(), origins_b.len());
    let mut moved = 0;
    for ((joint, x), (_, y)) in origins_a.iter().zip(&origins_b) {
        if *joint {
            moved += usize::from(x != y);
        } else {
            assert_eq!(x, y, "an origin outside a joint was rewritten");
        }
    }
    // The test is not vacuous: the six movable joints' frames (and the tool's) moved.
    assert!(moved >= 6, "{moved} joint origins rewritten");
    // And the comparison covers the UR5's 11 origins outside joints (visuals, collisions,
    // inertials).
    assert_eq!(origins_a.iter().filter(|o| !o.0).count(), 11);
}
