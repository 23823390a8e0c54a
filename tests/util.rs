//! Shared test environment: a private temporary directory per test and a handle on the binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A per-test environment; its directory is removed when it drops.
pub struct TestEnv {
    dir: tempfile::TempDir,
}

impl TestEnv {
    /// A fresh environment; `name` prefixes the directory for debugging.
    pub fn new(name: &str) -> Self {
        TestEnv {
            dir: tempfile::Builder::new()
                .prefix(&format!("poe-calib-{name}-"))
                .tempdir()
                .expect("temp dir"),
        }
    }

    /// A path inside the environment.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.path().join(file)
    }

    /// Runs the binary with `args`.
    pub fn run(&self, args: &[&str]) -> Output {
        Command::new(env!("CARGO_BIN_EXE_poe-calib"))
            .args(args)
            .current_dir(self.dir.path())
            .env_remove("POE_CALIB_LOG")
            .env_remove("RUST_LOG")
            .output()
            .expect("spawn poe-calib")
    }

    /// Runs the binary and requires success; returns stdout.
    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(
            out.status.success(),
            "poe-calib {args:?} failed ({}):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).expect("utf-8 stdout")
    }

    /// Runs the binary and requires failure; returns stderr.
    pub fn fails(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(!out.status.success(), "poe-calib {args:?} should fail");
        String::from_utf8(out.stderr).expect("utf-8 stderr")
    }

    /// Prepares the environment for a shell script of the repository's documentation: links
    /// the repository's `examples/` and `tests/` into it, and returns a `PATH` whose first
    /// entry holds the `poe-calib` under test.
    pub fn for_scripts(&self) -> String {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        for d in ["examples", "tests"] {
            std::os::unix::fs::symlink(root.join(d), self.path(d)).unwrap();
        }
        let bin = Path::new(env!("CARGO_BIN_EXE_poe-calib")).parent().unwrap();
        format!(
            "{}:{}",
            bin.display(),
            std::env::var("PATH").unwrap_or_default()
        )
    }

    /// Writes a file into the environment and returns its path as a string.
    pub fn write(&self, file: &str, text: &str) -> String {
        let p = self.path(file);
        std::fs::write(&p, text).expect("write");
        p.display().to_string()
    }
}

impl TestEnv {
    /// `poe-calib simulate --truth TRUTH --poses N EXTRA.. --out FILE` in the environment;
    /// returns the file's path.
    pub fn simulate(&self, file: &str, truth: &str, poses: usize, extra: &[&str]) -> String {
        let out = self.path(file).display().to_string();
        let poses = poses.to_string();
        let mut args = vec![
            "simulate", "--truth", truth, "--poses", &poses, "--out", &out,
        ];
        args.extend_from_slice(extra);
        self.ok(&args);
        out
    }

    /// `poe-calib solve --model MODEL --data DATA --out calibrated.json --json EXTRA..`;
    /// returns the report (with `zero_pose_distance` when EXTRA has `--truth`).
    pub fn solve_json(&self, model: &str, data: &str, extra: &[&str]) -> serde_json::Value {
        let out = self.path("calibrated.json").display().to_string();
        let mut args = vec![
            "solve", "--model", model, "--data", data, "--out", &out, "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(&self.ok(&args)).expect("solve --json prints JSON")
    }
}

/// Reads a JSON file.
pub fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

use poe_calib_proto::wire::Namespace;
use std::process::{Child, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};

static NAMESPACES: AtomicUsize = AtomicUsize::new(0);

/// A unique iceoryx2 namespace for one test; its shm files and root directory are removed when
/// it drops (after every process using it is gone).
pub struct TestNs {
    /// The namespace.
    pub ns: Namespace,
}

impl TestNs {
    /// A fresh namespace `t<pid>x<n>`.
    pub fn new() -> Self {
        let n = NAMESPACES.fetch_add(1, Ordering::Relaxed);
        let ns = Namespace::new(&format!("t{}x{n}", std::process::id())).expect("namespace");
        ns.remove_leftovers();
        TestNs { ns }
    }

    /// The namespace's name, for `--namespace`.
    pub fn name(&self) -> &str {
        self.ns.name()
    }

    /// A node of the namespace, as another process of the same user would make (without its
    /// own signal handling, as the client library's).
    pub fn node(&self) -> iceoryx2::prelude::Node<ipc::Service> {
        use iceoryx2::prelude::*;
        NodeBuilder::new()
            .config(&self.ns.config().unwrap())
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .unwrap()
    }
}

impl Drop for TestNs {
    fn drop(&mut self) {
        self.ns.remove_leftovers();
    }
}

/// A `poe-calib serve` child process; killed (and reaped) when it drops.
pub struct Daemon {
    child: Option<Child>,
    ns: String,
    data_dir: PathBuf,
    log: PathBuf,
    /// The `serve` flags it was started with (a restart keeps them).
    extra: Vec<String>,
}

impl Daemon {
    /// Starts a daemon on `ns` with its data in `data_dir`; `extra` are more `serve` flags.
    pub fn start(ns: &TestNs, data_dir: &Path, extra: &[&str]) -> Daemon {
        let mut d = Daemon {
            child: None,
            ns: ns.name().to_string(),
            data_dir: data_dir.to_path_buf(),
            log: data_dir.with_extension("log"),
            extra: extra.iter().map(|s| s.to_string()).collect(),
        };
        d.spawn();
        d
    }

    fn spawn(&mut self) {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .expect("daemon log");
        let child = Command::new(env!("CARGO_BIN_EXE_poe-calib"))
            .args(["serve", "--namespace", &self.ns, "--data-dir"])
            .arg(&self.data_dir)
            .args(&self.extra)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn poe-calib serve");
        self.child = Some(child);
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("running").id()
    }

    /// `kill -9`, reaped.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then waits for the exit; returns whether it exited with status 0.
    pub fn terminate(&mut self) -> bool {
        let Some(mut c) = self.child.take() else {
            return false;
        };
        let _ = Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        loop {
            if let Ok(Some(st)) = c.try_wait() {
                return st.success();
            }
            if std::time::Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    /// A power loss: `kill -9`, then every log cut back to the length its last sync made
    /// durable, as `ledger` (the daemon's `--fault-power-loss-ledger`) noted it, since the page
    /// cache that a plain `kill -9` leaves in place is gone; then the daemon starts again.
    /// Returns the bytes cut (written, never synced).
    pub fn power_loss(&mut self, ledger: &Path) -> u64 {
        self.kill9();
        let mut durable = std::collections::HashMap::new();
        for line in std::fs::read_to_string(ledger).unwrap_or_default().lines() {
            if let Some((file, len)) = line.rsplit_once(' ') {
                durable.insert(file.to_string(), len.parse::<u64>().expect("a length"));
            }
        }
        let mut cut = 0;
        for (file, len) in durable {
            let path = self.data_dir.join(&file);
            let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
            let now = f.metadata().unwrap().len();
            if now > len {
                f.set_len(len).unwrap();
                cut += now - len;
            }
        }
        self.spawn();
        cut
    }

    /// Starts the daemon again on the same namespace, data directory and flags.
    pub fn restart(&mut self) {
        self.kill9();
        self.spawn();
    }

    /// The daemon's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The log line of the latest start's recovery (robots, samples, `cut_bytes`, ...).
    pub fn last_recovery(&self) -> String {
        let log = self.log();
        log.lines()
            .rev()
            .find(|l| l.contains("store recovered"))
            .expect("the daemon logged its recovery")
            .to_string()
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// A client made by hand from the protocol's services (as another language's client would be,
/// docs/PROTOCOL.md): for sending what the client library never sends.
pub struct RawClient {
    /// Its own iceoryx2 node ([`RawClient::new`], [`RawClient::impostor`]); `None` when it was
    /// made on another's ([`RawClient::on`]).
    pub node: Option<iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>>,
    pub id: u64,
    /// On the shared control service (where only `Hello` belongs).
    pub control: Publisher<ipc::Service, [u8], ()>,
    /// On the client's own request service (every request but `Hello`).
    pub requests: Publisher<ipc::Service, [u8], ()>,
    pub wake: iceoryx2::port::notifier::Notifier<ipc::Service>,
    pub batch: Publisher<ipc::Service, [SampleRecord], BatchHeader>,
    pub replies: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
    /// The daemon's key and this client's session, from its `Welcome` (zero for an impostor,
    /// which gets none).
    pub key: wire::PublicKey,
    pub session: wire::SessionId,
    _services: (
        services::BytesService,
        services::EventService,
        services::BatchService,
        services::BytesService,
        services::EventService,
        services::BytesService,
    ),
}

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::ipc;
use poe_calib_proto::services;
use poe_calib_proto::wire::{self, BatchHeader, Credential, Envelope, Reply, SampleRecord};

impl RawClient {
    /// On a node of its own: opens the control service and this client's own services, says
    /// `Hello` (request 0, as a re-attaching client does) and waits for the `Welcome` that a
    /// client id new to the daemon gets, with the daemon's key and the client's session.
    pub fn new(ns: &TestNs, id: u64) -> RawClient {
        let mut raw = RawClient::impostor(ns, id);
        raw.welcome();
        raw
    }

    /// [`RawClient::new`] on another's node (which then speaks for this client id too).
    pub fn on(node: &iceoryx2::prelude::Node<ipc::Service>, id: u64) -> RawClient {
        let mut raw = RawClient::ports(node, id);
        raw.hello();
        raw.welcome();
        raw
    }

    /// [`RawClient::new`] without waiting for a `Welcome`: for a port that speaks for another
    /// process's client id, which gets none.
    pub fn impostor(ns: &TestNs, id: u64) -> RawClient {
        let node = ns.node();
        let mut raw = RawClient::ports(&node, id);
        raw.node = Some(node);
        raw.hello();
        raw
    }

    /// The control service's ports and this client's own services on `node`, saying nothing.
    pub fn ports(node: &iceoryx2::prelude::Node<ipc::Service>, id: u64) -> RawClient {
        use iceoryx2::prelude::*;
        let name = |s: &str| services::name(s).unwrap();
        let control_svc = services::open_control(node, &name(wire::CONTROL_SERVICE)).unwrap();
        let wake_svc = services::open_wake(node, &name(wire::CONTROL_SERVICE)).unwrap();
        let batch_svc = services::open_batch_service(
            node,
            &name(&wire::batch_service(id)),
            services::Opener::Client,
        )
        .unwrap();
        let reply_name = name(&wire::reply_service(id));
        let reply_svc =
            services::open_reply_service(node, &reply_name, services::Opener::Client).unwrap();
        let reply_ev =
            services::open_reply_event(node, &reply_name, services::Opener::Client).unwrap();
        let request_svc = services::open_request_service(
            node,
            &name(&wire::request_service(id)),
            services::Opener::Client,
        )
        .unwrap();
        let bytes_publisher = |svc: &services::BytesService| {
            svc.publisher_builder()
                .initial_max_slice_len(1 << 16)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
                .unwrap()
        };
        RawClient {
            node: None,
            id,
            control: bytes_publisher(&control_svc),
            requests: bytes_publisher(&request_svc),
            wake: wake_svc.notifier_builder().create().unwrap(),
            batch: batch_svc
                .publisher_builder()
                .initial_max_slice_len(64)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
                .unwrap(),
            replies: reply_svc
                .subscriber_builder()
                .buffer_size(wire::REPLY_BUFFER)
                .create()
                .unwrap(),
            key: Default::default(),
            session: Default::default(),
            _services: (
                control_svc,
                wake_svc,
                batch_svc,
                reply_svc,
                reply_ev,
                request_svc,
            ),
        }
    }

    /// Waits for the `Welcome`, saying `Hello` again every 200 ms (the daemon may not listen
    /// yet).
    fn welcome(&mut self) {
        let t = std::time::Instant::now();
        let mut last = t;
        loop {
            if let Ok(Some(s)) = self.replies.receive() {
                match wire::codec::decode::<wire::ReplyEnvelope>(s.payload())
                    .unwrap()
                    .body
                {
                    Reply::Welcome { key, session, .. } => {
                        (self.key, self.session) = (key, session);
                        return;
                    }
                    other => panic!("before the Welcome: {other:?}"),
                }
            }
            assert!(t.elapsed().as_secs() < 10, "no Welcome in 10 s");
            if last.elapsed().as_millis() > 200 {
                self.hello();
                last = std::time::Instant::now();
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    }

    fn hello(&self) {
        let hello = wire::Request::Hello {
            pid: std::process::id(),
        };
        self.send(&wire::codec::encode(&self.envelope(0, hello)).unwrap());
    }

    pub fn envelope(&self, request: u64, body: wire::Request) -> Envelope {
        Envelope {
            version: wire::PROTOCOL_VERSION,
            client: self.id,
            request,
            body,
        }
    }

    /// A change request, tagged with `credential`'s key as the client library tags it (left
    /// untagged for a credential that gives none).
    pub fn signed(&self, request: u64, body: wire::Request, credential: Credential) -> Envelope {
        let mut env = self.envelope(request, body);
        if let Some(k) = credential.mac_key(&self.key) {
            env.sign(&k, &self.session);
        }
        env
    }

    /// Sends bytes on the shared control service (where only `Hello` belongs) and wakes the
    /// daemon.
    pub fn send(&self, bytes: &[u8]) {
        let s = self.control.loan_slice_uninit(bytes.len()).unwrap();
        s.write_from_slice(bytes).send().unwrap();
        let _ = self.wake.notify();
    }

    /// Sends bytes on the client's own request service and wakes the daemon; returns the number
    /// of receivers (0: the daemon's queue for this client was full, or it is not listening).
    pub fn send_request(&self, bytes: &[u8]) -> usize {
        let s = self.requests.loan_slice_uninit(bytes.len()).unwrap();
        let n = s.write_from_slice(bytes).send().unwrap();
        let _ = self.wake.notify();
        n
    }

    /// Sends an envelope on the client's own request service, which the daemon must receive.
    pub fn send_env(&self, env: &Envelope) {
        let n = self.send_request(&wire::codec::encode(env).unwrap());
        assert_eq!(n, 1, "the daemon listens");
    }

    /// A batch of `samples` (6 joints) for `robot` with any sequence number, tagged with
    /// `credential`'s key for this client and session (untagged for a credential that gives
    /// none); change it afterwards to send what was not signed.
    pub fn signed_batch(
        &self,
        robot: &str,
        credential: Credential,
        sequence: u64,
        samples: &[poe_calib_proto::Sample],
    ) -> (BatchHeader, Vec<SampleRecord>) {
        let records: Vec<SampleRecord> = samples.iter().map(SampleRecord::from_sample).collect();
        let mut h = BatchHeader::new(robot, 6, sequence, records.len());
        if let Some(k) = credential.mac_key(&self.key) {
            h.sign(&k, &self.session, self.id, &records);
        }
        (h, records)
    }

    /// Sends a batch as given, byte for byte; returns the number of receivers.
    pub fn send_batch_as_is(&self, h: &BatchHeader, records: &[SampleRecord]) -> usize {
        let loan = self.batch.loan_slice_uninit(records.len()).unwrap();
        let mut s = loan.write_from_fn(|i| records[i]);
        *s.user_header_mut() = *h;
        let n = s.send().unwrap();
        let _ = self.wake.notify();
        n
    }

    /// Sends a signed batch with any sequence number, as a client that breaks the protocol
    /// would.
    pub fn send_batch(
        &self,
        robot: &str,
        credential: Credential,
        sequence: u64,
        samples: &[poe_calib_proto::Sample],
    ) {
        let (h, records) = self.signed_batch(robot, credential, sequence, samples);
        self.send_batch_as_is(&h, &records);
    }

    /// The next reply with its request id, waiting up to 10 s. A `Welcome` the daemon sends
    /// again ahead of a refusal (to a client that may have missed it) is skipped: the daemon
    /// did not restart, so it carries the session this client has.
    pub fn reply_envelope(&self) -> wire::ReplyEnvelope {
        let t = std::time::Instant::now();
        while t.elapsed() < std::time::Duration::from_secs(10) {
            if let Ok(Some(s)) = self.replies.receive() {
                let r: wire::ReplyEnvelope = wire::codec::decode(s.payload()).unwrap();
                if let Reply::Welcome { session, .. } = &r.body {
                    assert_eq!(*session, self.session, "a Welcome of another session");
                    continue;
                }
                return r;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        panic!("no reply in 10 s");
    }

    /// The next reply, waiting up to 10 s.
    pub fn reply(&self) -> Reply {
        self.reply_envelope().body
    }
}

/// The `import-data` arguments that read the CMM export `tests/data/csv/cmm_matrix.csv` (joint
/// values in rad, positions in mm, rotation matrices with 6 decimals) into `out`.
pub fn cmm_import_args(out: &str) -> Vec<String> {
    let csv = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/csv/cmm_matrix.csv");
    matrix_import_args(csv, out)
}

/// The `import-data` arguments that read `csv`, shaped as `cmm_matrix.csv` is, into `out`.
pub fn matrix_import_args(csv: &str, out: &str) -> Vec<String> {
    [
        "import-data",
        "--csv",
        csv,
        "--joints",
        "q1,q2,q3,q4,q5,q6",
        "--position",
        "x,y,z",
        "--matrix",
        "r11,r12,r13,r21,r22,r23,r31,r32,r33",
        "--length-unit",
        "mm",
        "--out",
        out,
    ]
    .map(String::from)
    .to_vec()
}
