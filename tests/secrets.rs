//! Secrets end to end (docs/PROTOCOL.md §5): a robot's credential never travels, and what
//! another process of the namespace can see (every message, every batch) lets it neither learn
//! the credential nor change the robot; the daemon's data directory holds verifiers only.
//!
//! Each test here fails on the design before protocol 4, where `Register`, `Calibrate`,
//! `Rollback`, `Remove` and every `BatchHeader` carried the credential in clear (and the
//! registry kept it): a snooper read it off the wire and used it.

use crate::daemon::Served;
use crate::util::RawClient;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use poe_calib_client::{paper_dataset, Credential};
use poe_calib_proto::builtin;
use poe_calib_proto::services::{self, BatchService, BytesService};
use poe_calib_proto::wire::{
    self, codec, BatchHeader, CalibrateOptions, Envelope, ErrorCode, Reply, ReplyEnvelope, Request,
    SampleRecord, FLAG_REPEAT,
};
use std::time::{Duration, Instant};

type Bytes = [u8];

/// A node of the namespace, as another process of the same user would make.
fn node(srv: &Served) -> Node<ipc::Service> {
    srv.ns.node()
}

/// The bytes of plain-old-data values as they lie in shared memory (`BatchHeader` and
/// `SampleRecord` are `repr(C)` without padding).
fn bytes_of<T: Copy>(values: &[T]) -> &[u8] {
    // SAFETY: `T` is one of the wire's `Pod` types: every byte is initialised, none is padding.
    unsafe { std::slice::from_raw_parts(values.as_ptr().cast(), std::mem::size_of_val(values)) }
}

fn contains(hay: &[u8], needle: &[u8]) -> bool {
    hay.windows(needle.len()).any(|w| w == needle)
}

/// What of `credential` would give it away: its bytes, either half of them, its hex digits.
fn renderings(c: &Credential) -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("the raw bytes", c.0.to_vec()),
        ("the first half of the bytes", c.0[..8].to_vec()),
        ("the second half of the bytes", c.0[8..].to_vec()),
        ("the hex digits", c.to_string().into_bytes()),
        (
            "the upper-case hex digits",
            c.to_string().to_uppercase().into_bytes(),
        ),
    ]
}

/// Panics if `hay` holds any rendering of `c`.
fn assert_absent(c: &Credential, hay: &[u8], place: &str) {
    for (what, needle) in renderings(c) {
        assert!(
            !contains(hay, &needle),
            "{place} holds {what} of the credential"
        );
    }
}

/// Sends `env` from `raw` and requires its answer to be `Unauthorized`, nothing changed.
fn refused(raw: &RawClient, env: &Envelope, what: &str) {
    raw.send_env(env);
    let r = raw.reply_envelope();
    assert_eq!(r.request, env.request, "{what}: {:?}", r.body);
    match r.body {
        Reply::Error { code, message } => {
            assert_eq!(code, ErrorCode::Unauthorized, "{what}: {message}");
            assert!(
                message.contains("wrong credential") && message.contains("nothing was changed"),
                "{what}: {message}"
            );
        }
        other => panic!("{what}: expected Unauthorized, got {other:?}"),
    }
}

/// Sends a batch from `raw` as given and requires it to be rejected `Unauthorized`.
fn batch_refused(raw: &RawClient, h: &BatchHeader, records: &[SampleRecord], what: &str) {
    assert_eq!(raw.send_batch_as_is(h, records), 1, "the daemon listens");
    match raw.reply() {
        Reply::BatchRejected {
            sequence,
            code,
            message,
        } => {
            assert_eq!(
                (sequence, code),
                (h.sequence, ErrorCode::Unauthorized),
                "{what}: {message}"
            );
            assert!(message.contains("wrong credential"), "{what}: {message}");
        }
        other => panic!("{what}: expected Unauthorized, got {other:?}"),
    }
}

fn send_batch_on(
    publisher: &Publisher<ipc::Service, [SampleRecord], BatchHeader>,
    wake: &Notifier<ipc::Service>,
    h: &BatchHeader,
    records: &[SampleRecord],
    receivers: usize,
) {
    let loan = publisher.loan_slice_uninit(records.len()).unwrap();
    let mut s = loan.write_from_fn(|i| records[i]);
    *s.user_header_mut() = *h;
    assert_eq!(
        s.send().unwrap(),
        receivers,
        "the daemon (and a tap) listen"
    );
    let _ = wake.notify();
}

/// Subscribers of a snooping process on the shared control service and on one client's
/// request, batch and reply services: everything they carry, kept as it was seen.
struct Tap {
    control: Subscriber<ipc::Service, Bytes, ()>,
    requests: Subscriber<ipc::Service, Bytes, ()>,
    batches: Subscriber<ipc::Service, [SampleRecord], BatchHeader>,
    replies: Subscriber<ipc::Service, Bytes, ()>,
    /// Every message and batch seen (a batch as its header's and records' bytes).
    seen: Vec<Vec<u8>>,
    /// The request messages, raw and decoded.
    requests_seen: Vec<(Vec<u8>, Envelope)>,
    batches_seen: Vec<(BatchHeader, Vec<SampleRecord>)>,
    replies_seen: Vec<ReplyEnvelope>,
}

/// A client's own services, opened (not created) by another process.
struct Victim {
    request: BytesService,
    batch: BatchService,
    reply: BytesService,
}

impl Victim {
    fn open(node: &Node<ipc::Service>, id: u64) -> Victim {
        let name = |s: String| services::name(&s).unwrap();
        Victim {
            request: services::open_request_service(
                node,
                &name(wire::request_service(id)),
                services::Opener::Daemon,
            )
            .unwrap(),
            batch: services::open_batch_service(
                node,
                &name(wire::batch_service(id)),
                services::Opener::Daemon,
            )
            .unwrap(),
            reply: services::open_reply_service(
                node,
                &name(wire::reply_service(id)),
                services::Opener::Daemon,
            )
            .unwrap(),
        }
    }
}

impl Tap {
    fn new(control: &BytesService, v: &Victim) -> Tap {
        Tap {
            control: control
                .subscriber_builder()
                .buffer_size(wire::CONTROL_BUFFER)
                .create()
                .unwrap(),
            requests: v
                .request
                .subscriber_builder()
                .buffer_size(wire::REQUEST_BUFFER)
                .create()
                .unwrap(),
            batches: v
                .batch
                .subscriber_builder()
                .buffer_size(wire::BATCH_BUFFER)
                .create()
                .unwrap(),
            replies: v
                .reply
                .subscriber_builder()
                .buffer_size(wire::REPLY_BUFFER)
                .create()
                .unwrap(),
            seen: Vec::new(),
            requests_seen: Vec::new(),
            batches_seen: Vec::new(),
            replies_seen: Vec::new(),
        }
    }

    /// Takes everything that arrived.
    fn drain(&mut self) {
        while let Ok(Some(s)) = self.control.receive() {
            self.seen.push(s.payload().to_vec());
        }
        while let Ok(Some(s)) = self.requests.receive() {
            let bytes = s.payload().to_vec();
            self.seen.push(bytes.clone());
            let env = codec::decode::<Envelope>(&bytes).expect("a client's requests decode");
            self.requests_seen.push((bytes, env));
        }
        while let Ok(Some(s)) = self.batches.receive() {
            let (h, records) = (*s.user_header(), s.payload().to_vec());
            let mut bytes = bytes_of(std::slice::from_ref(&h)).to_vec();
            bytes.extend_from_slice(bytes_of(&records));
            self.seen.push(bytes);
            self.batches_seen.push((h, records));
        }
        while let Ok(Some(s)) = self.replies.receive() {
            self.seen.push(s.payload().to_vec());
            self.replies_seen
                .push(codec::decode(s.payload()).expect("the daemon's replies decode"));
        }
    }

    /// The recorded change requests (`Calibrate`, `Rollback`, `Remove`), raw and decoded.
    fn changes(&self) -> Vec<(Vec<u8>, Envelope)> {
        self.requests_seen
            .iter()
            .filter(|(_, e)| e.body.tag().is_some())
            .cloned()
            .collect()
    }
}

/// A snooper (its own iceoryx2 node, as another process of the user) subscribes to the shared
/// control service and to a victim client's request, batch and reply services before the victim
/// registers, pushes, calibrates, rolls back and removes a robot, and records every byte. No
/// rendering of the credential is in what it saw (nor in the daemon's log). Then it uses what it
/// saw: (a) the recorded changes and batches sent verbatim on the victim's own services from its
/// node: the changes are dropped (only the node that said Hello acts for the client id), the
/// batches are retransmissions answered as duplicates; (b) under its own client id, the recorded
/// changes and batches are refused `Unauthorized` (a tag binds client id and session);
/// (c) registering the victim's robot again with the recorded verifier and model succeeds (it is
/// idempotent), yet its `Remove` tagged with a guessed credential or with a recorded tag, and its
/// batch, are refused. The robot, its samples (exactly), its versions and the other robot are
/// unchanged, and the victim still pushes and calibrates.
///
/// Catches: a credential (or any half of it, or its hex) in any message or batch header (the
/// design before protocol 4 sent it in every `Register`, change and batch); a tag that does not
/// bind the client id or the session; requests taken from a node other than the Hello's; a
/// registration that hands over a robot to whoever repeats its verifier.
#[test]
fn a_passive_subscriber_learns_no_credential_and_cannot_use_what_it_saw() {
    let srv = Served::start("snoop", &[]);
    let victim = srv.client();
    let snoop = node(&srv);
    let control_name = services::name(wire::CONTROL_SERVICE).unwrap();
    let control = services::open_control(&snoop, &control_name).unwrap();
    let wake_svc = services::open_wake(&snoop, &control_name).unwrap();
    let wake = wake_svc.notifier_builder().create().unwrap();
    // The victim's services exist (its client made them); the snooper opens them by name.
    let vs = Victim::open(&snoop, victim.id());
    let mut tap = Tap::new(&control, &vs);

    // The victim's whole robot life, seen by the tap.
    let nominal = builtin::puma560_nominal();
    let arm = victim.register_robot("arm", &nominal).unwrap();
    let cred = arm.credential();
    let spare = victim.register_robot_with("spare", &nominal, cred).unwrap();
    arm.push(&paper_dataset(20, 1).samples).unwrap();
    let first = arm
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert_eq!(first.version, 1);
    arm.rollback(0).unwrap();
    arm.push(&paper_dataset(10, 2).samples).unwrap();
    let second = arm
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert_eq!(second.version, 2);
    spare.remove().unwrap();
    // Registered again under the same credential: a replayed Remove would take it away.
    victim.register_robot_with("spare", &nominal, cred).unwrap();
    assert_eq!(arm.status().unwrap().samples, 30);
    tap.drain();

    // It saw everything the victim sent and got.
    let kinds =
        |f: fn(&Request) -> bool| tap.requests_seen.iter().filter(|(_, e)| f(&e.body)).count();
    assert_eq!(kinds(|r| matches!(r, Request::Register { .. })), 3);
    assert_eq!(kinds(|r| matches!(r, Request::Calibrate { .. })), 2);
    assert_eq!(kinds(|r| matches!(r, Request::Rollback { .. })), 1);
    assert_eq!(kinds(|r| matches!(r, Request::Remove { .. })), 1);
    assert_eq!(tap.batches_seen.len(), 2);
    assert!(tap
        .replies_seen
        .iter()
        .any(|r| matches!(r.body, Reply::Calibrated { version: 2, .. })));
    // And none of it gives the credential away (nor does the daemon's log).
    for (k, bytes) in tap.seen.iter().enumerate() {
        assert_absent(&cred, bytes, &format!("message {k} the snooper saw"));
    }
    assert_absent(&cred, srv.d.log().as_bytes(), "the daemon's log");
    // What it learnt instead: the verifier, the model, tags.
    let (model, verifier) = tap
        .requests_seen
        .iter()
        .find_map(|(_, e)| match &e.body {
            Request::Register {
                robot,
                model,
                verifier,
            } if robot == "arm" => Some((model.clone(), *verifier)),
            _ => None,
        })
        .unwrap();
    assert_eq!(verifier, cred.verifier());
    // The scan above reads the bytes as they travel: it finds the verifier's in them.
    assert!(tap.seen.iter().any(|m| contains(m, &verifier.0)));
    let changes = tap.changes();
    let batches = tap.batches_seen.clone();
    let tag_of = |f: fn(&Request) -> bool| {
        *changes
            .iter()
            .find(|(_, e)| f(&e.body))
            .unwrap()
            .1
            .body
            .tag()
            .unwrap()
    };
    let remove_tag = tag_of(|r| matches!(r, Request::Remove { .. }));
    let calibrate_tag = tag_of(|r| matches!(r, Request::Calibrate { .. }));

    // (a) Verbatim, on the victim's own services, from the snooper's node.
    tap.replies_seen.clear();
    let publisher = vs
        .request
        .publisher_builder()
        .initial_max_slice_len(1 << 16)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .unwrap();
    for (bytes, _) in &changes {
        let s = publisher.loan_slice_uninit(bytes.len()).unwrap();
        assert_eq!(
            s.write_from_slice(bytes).send().unwrap(),
            2,
            "the daemon and the tap listen"
        );
        let _ = wake.notify();
    }
    let t = Instant::now();
    while !srv
        .d
        .log()
        .contains("a request for a client from another process dropped")
    {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the replayed changes were not dropped as another process's: {}",
            srv.d.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // Batches: a recorded batch sent again on the victim's batch service from another node is
    // dropped as another process's, unanswered (its tag would hold: it is the victim's, and
    // once the robot is registered anew, its sequences forgotten, it would be stored again).
    let batch_publisher = vs
        .batch
        .publisher_builder()
        .initial_max_slice_len(64)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .unwrap();
    for (h, records) in &batches {
        send_batch_on(&batch_publisher, &wake, h, records, 2);
    }
    let t = Instant::now();
    while !srv
        .d
        .log()
        .contains("a batch for a client from another process dropped")
    {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the replayed batches were not dropped as another process's: {}",
            srv.d.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(200));
    tap.drain();
    // Nothing was answered: neither the replayed changes nor the batches.
    assert_eq!(
        tap.replies_seen
            .iter()
            .map(|r| r.body.clone())
            .collect::<Vec<_>>(),
        Vec::<Reply>::new()
    );
    drop(tap);

    // (b) Under its own client id, after its own Hello and Welcome.
    let mine = RawClient::on(&snoop, 0x5000_0000_0000_0001);
    for (_, env) in &changes {
        let mut e = env.clone();
        e.client = mine.id;
        refused(&mine, &e, &format!("{:?} with a recorded tag", e.body));
    }
    for (h, records) in &batches {
        batch_refused(
            &mine,
            h,
            records,
            "a recorded batch under another client id",
        );
    }

    // (c) It registers the victim's robot again with what it saw: allowed (idempotent)...
    for robot in ["arm", "spare"] {
        let register = Request::Register {
            robot: robot.into(),
            model: model.clone(),
            verifier,
        };
        mine.send_env(&mine.envelope(100, register));
        assert_eq!(mine.reply(), Reply::Done, "{robot}");
    }
    // ...and still cannot change it.
    let remove = |tag| Request::Remove {
        robot: "arm".into(),
        tag,
    };
    let guess = Credential::random();
    refused(
        &mine,
        &mine.signed(101, remove([0; 16]), guess),
        "Remove tagged with a guessed credential",
    );
    refused(
        &mine,
        &mine.envelope(102, remove(remove_tag)),
        "Remove with the recorded Remove's tag",
    );
    refused(
        &mine,
        &mine.envelope(103, remove(calibrate_tag)),
        "Remove with the recorded Calibrate's tag",
    );
    let (h, records) = mine.signed_batch("arm", guess, 1, &paper_dataset(3, 9).samples);
    batch_refused(
        &mine,
        &h,
        &records,
        "a batch tagged with a guessed credential",
    );

    // Nothing of the victim's changed, and it carries on.
    let st = arm.status().unwrap();
    assert_eq!(
        (st.samples, st.batches, st.model_version, st.rejected),
        (30, 2, 2, 3),
        "samples, batches, current version, rejected batches"
    );
    let history = arm.history().unwrap();
    assert_eq!(
        history
            .iter()
            .map(|v| (v.version, v.current))
            .collect::<Vec<_>>(),
        [(0, false), (1, false), (2, true)]
    );
    let robots = victim.status().unwrap().robots;
    assert_eq!(
        robots
            .iter()
            .map(|r| (r.name.as_str(), r.samples))
            .collect::<Vec<_>>(),
        [("arm", 30), ("spare", 0)]
    );
    let acks = arm.push(&paper_dataset(5, 3).samples).unwrap();
    assert_eq!(
        acks.last().map(|a| (a.total, a.duplicate)),
        Some((35, false))
    );
    let third = arm
        .calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();
    assert_eq!(third.version, 3, "no replayed calibration ran in between");
    assert!(srv.d.log().contains("request refused: wrong credential"));
}

/// A change tagged with a credential one byte off; a correctly tagged change with one field
/// changed afterwards (the robot's name, to another robot under the same credential; the
/// version; the options; the request id); and batches changed after signing (a record's value,
/// a field of its kind, the header's flags, robot and sequence): each is refused
/// `Unauthorized` and nothing changes. The same client, tagging right, is then served, and its
/// correctly tagged change sent again is dropped unanswered.
///
/// Catches: a tag that does not cover the whole request or the whole batch (header and every
/// stored field of every record), a key that ignores part of the credential, and a change that can be applied
/// twice.
#[test]
fn a_forged_or_replayed_change_is_refused_and_the_robot_kept() {
    let srv = Served::start("forged", &[]);
    let owner = srv.client();
    let nominal = builtin::puma560_nominal();
    let r1 = owner.register_robot("r1", &nominal).unwrap();
    let cred = r1.credential();
    // A second robot of the same process under the same credential: the same key tags both.
    let r2 = owner.register_robot_with("r2", &nominal, cred).unwrap();
    r1.push(&paper_dataset(20, 1).samples).unwrap();
    r2.push(&paper_dataset(5, 2).samples).unwrap();
    for v in [1, 2] {
        let c = r1
            .calibrate(&CalibrateOptions::default(), |_, _| {})
            .unwrap();
        assert_eq!(c.version, v);
    }
    let snoop = node(&srv);
    let raw = RawClient::on(&snoop, 0xf0f0_0000_0000_0001);
    let samples = paper_dataset(5, 3).samples;

    // A credential one byte off.
    let mut off = cred;
    off.0[7] ^= 0x80;
    let calibrate = Request::Calibrate {
        robot: "r1".into(),
        options: CalibrateOptions::default(),
        tag: [0; 16],
    };
    let rollback = |robot: &str, version| Request::Rollback {
        robot: robot.into(),
        version,
        tag: [0; 16],
    };
    let remove = |robot: &str| Request::Remove {
        robot: robot.into(),
        tag: [0; 16],
    };
    refused(
        &raw,
        &raw.signed(1, calibrate.clone(), off),
        "Calibrate, one byte off",
    );
    refused(
        &raw,
        &raw.signed(2, rollback("r1", 1), off),
        "Rollback, one byte off",
    );
    refused(
        &raw,
        &raw.signed(3, remove("r1"), off),
        "Remove, one byte off",
    );
    let (h, records) = raw.signed_batch("r1", off, 1, &samples);
    batch_refused(&raw, &h, &records, "batch, one byte off");

    // Right tags, one field changed after signing.
    let mut e = raw.signed(4, remove("r1"), cred);
    if let Request::Remove { robot, .. } = &mut e.body {
        *robot = "r2".into();
    }
    refused(&raw, &e, "Remove of r1 sent for r2");
    let mut e = raw.signed(5, rollback("r1", 1), cred);
    if let Request::Rollback { version, .. } = &mut e.body {
        *version = 0;
    }
    refused(&raw, &e, "Rollback to 1 sent for 0");
    let mut e = raw.signed(6, calibrate.clone(), cred);
    if let Request::Calibrate { options, .. } = &mut e.body {
        options.max_iterations = Some(1);
    }
    refused(&raw, &e, "Calibrate with changed options");
    let mut e = raw.signed(7, rollback("r1", 1), cred);
    e.request = 8;
    refused(&raw, &e, "Rollback with a changed request id");

    // Batches changed after signing.
    type Change = fn(&mut BatchHeader, &mut [SampleRecord]);
    // (A `q` entry past `n_joints`, or a field the record's kind does not use, is neither
    // stored nor covered: docs/PROTOCOL.md §5.)
    let changed: [(&str, Change); 5] = [
        ("a record's translation", |_, r| r[0].translation[0] += 1e-3),
        ("a record's last joint value", |_, r| r[1].q[5] += 1e-3),
        ("the header's flags", |h, _| h.flags = FLAG_REPEAT),
        ("the header's robot", |h, _| h.robot[1] = b'2'),
        ("the header's sequence", |h, _| h.sequence += 1),
    ];
    for (k, (what, change)) in changed.into_iter().enumerate() {
        let (mut h, mut records) = raw.signed_batch("r1", cred, 10 + 2 * k as u64, &samples);
        change(&mut h, &mut records);
        batch_refused(&raw, &h, &records, what);
    }

    // Nothing changed.
    let st = r1.status().unwrap();
    assert_eq!(
        (st.samples, st.batches, st.model_version, st.rejected),
        (20, 1, 2, 5),
        "r1: samples, batches, current version, rejected batches"
    );
    assert_eq!(r1.history().unwrap().len(), 3);
    let st = r2.status().unwrap();
    assert_eq!((st.samples, st.model_version, st.rejected), (5, 0, 1), "r2");

    // The same client tagging right is served: its tags were refused for what was changed.
    raw.send_env(&raw.signed(20, rollback("r1", 1), cred));
    let r = raw.reply_envelope();
    assert_eq!((r.request, r.body), (20, Reply::Done));
    assert_eq!(r1.status().unwrap().model_version, 1);
    // Sent again, it is a replay, dropped unanswered: the next answer is the next change's (a
    // rollback's answer waits for its write, in order, so a second Done for 20 would come first).
    let again = codec::encode(&raw.signed(20, rollback("r1", 1), cred)).unwrap();
    assert_eq!(raw.send_request(&again), 1);
    raw.send_env(&raw.signed(21, rollback("r1", 2), cred));
    let r = raw.reply_envelope();
    assert_eq!((r.request, r.body), (21, Reply::Done));
    assert_eq!(r1.status().unwrap().model_version, 2);
    let (h, records) = raw.signed_batch("r1", cred, 100, &samples);
    assert_eq!(raw.send_batch_as_is(&h, &records), 1);
    assert_eq!(
        raw.reply(),
        Reply::BatchAck {
            sequence: 100,
            stored: 5,
            total: 25,
            duplicate: false
        }
    );
    assert_eq!(r1.history().unwrap().len(), 3);
}

/// After registration (and a push and a calibration), `registry.json` and
/// `registry.backup.json` hold each robot's verifier (64 hex digits) and no credential; no file
/// of the data directory holds any rendering of a credential; `daemon.key` is 32 bytes, mode
/// 0600, and kept across a restart, after which the credential still changes the robot.
///
/// Catches: a registry that stores the credential (as before protocol 4) or a copy that does, a
/// credential written into the journals, and a daemon key readable by others or made anew at
/// each start.
#[test]
fn the_registry_on_disk_holds_verifiers_not_credentials() {
    use std::os::unix::fs::PermissionsExt;
    let mut srv = Served::start("registry-secrets", &[]);
    let data = srv.env.path("data");
    let nominal = builtin::puma560_nominal();
    let creds = {
        let client = srv.client();
        let r1 = client.register_robot("r1", &nominal).unwrap();
        let r2 = client.register_robot("r2", &nominal).unwrap();
        r1.push(&paper_dataset(10, 1).samples).unwrap();
        r1.calibrate(&CalibrateOptions::default(), |_, _| {})
            .unwrap();
        [("r1", r1.credential()), ("r2", r2.credential())]
    };
    let check = |when: &str, log: &str| {
        for file in ["registry.json", "registry.backup.json"] {
            let text = std::fs::read_to_string(data.join(file)).unwrap();
            let reg: serde_json::Value = serde_json::from_str(&text).unwrap();
            let robots = reg["robots"].as_array().unwrap();
            assert_eq!(robots.len(), 2, "{when}: {file}");
            for (name, c) in &creds {
                let e = robots.iter().find(|e| e["name"] == *name).unwrap();
                assert_eq!(
                    e["verifier"].as_str(),
                    Some(c.verifier().to_string().as_str()),
                    "{when}: {file}: {name}"
                );
                assert!(e.get("credential").is_none(), "{when}: {file}: {e}");
            }
        }
        // No file of the data directory holds a credential, in any rendering.
        let mut dirs = vec![data.clone()];
        let mut files = 0;
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap().flatten() {
                let path = entry.path();
                if path.is_dir() {
                    dirs.push(path);
                    continue;
                }
                let bytes = std::fs::read(&path).unwrap();
                for (_, c) in &creds {
                    assert_absent(c, &bytes, &format!("{when}: {}", path.display()));
                }
                files += 1;
            }
        }
        assert!(files >= 5, "{when}: {files} files");
        for (_, c) in &creds {
            assert_absent(c, log.as_bytes(), &format!("{when}: the daemon's log"));
        }
        let key = data.join("daemon.key");
        let mode = std::fs::metadata(&key).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "{when}: daemon.key mode {mode:o}");
        std::fs::read(&key).unwrap()
    };
    let key = check("after registration", &srv.d.log());
    assert_eq!(key.len(), 32);
    srv.d.restart();
    let client = srv.client();
    let r1 = client.robot("r1").unwrap().with_credential(creds[0].1);
    assert_eq!(
        r1.push(&paper_dataset(5, 2).samples).unwrap()[0].total,
        15,
        "the credential still changes the robot after a restart"
    );
    assert_eq!(
        check("after a restart", &srv.d.log()),
        key,
        "daemon.key is kept"
    );
}
