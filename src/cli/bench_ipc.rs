//! The daemon's half of `poe-calib bench`: the raw iceoryx2 floor beside the daemon's own figures,
//! measured in one run on one machine with one wait strategy (block on an iceoryx2 listener; no
//! spinning anywhere): request and calibrate round trips, ingest against raw throughput, memory,
//! and how ingest scales with the number of robot processes.
//!
//! Every measurement runs against real processes: a `bench-peer` child for the raw figures, a
//! `poe-calib serve` child for the daemon's, and `load-robot` children for ingest.

use super::load::{measure, Args as LoadArgs};
use anyhow::{bail, Context, Result};
use iceoryx2::prelude::*;
use poe_calib_client::load::Percentiles;
use poe_calib_client::{paper_dataset, Client};
use poe_calib_proto::builtin;
use poe_calib_proto::wire::{CalibrateOptions, Namespace};
use serde::Serialize;
use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const PING: &str = "poe-bench/ping";
const PONG: &str = "poe-bench/pong";
const BULK: &str = "poe-bench/bulk";

/// Arguments of the hidden `bench-peer` verb: the raw iceoryx2 peer of `bench`.
#[derive(clap::Args, Debug)]
pub struct PeerArgs {
    /// Namespace of the run.
    #[arg(long)]
    namespace: String,
}

type Bytes =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;
type Ev = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

fn node(ns: &Namespace) -> Result<Node<ipc::Service>> {
    let cfg = ns.config().map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(ns.root_path())?;
    ns.check_segments(Duration::from_millis(500))
        .map_err(anyhow::Error::msg)?;
    let node = NodeBuilder::new()
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("node: {e:?}"))?;
    ns.close_segments();
    Ok(node)
}

/// The same QoS the daemon's batch services use: no overflow, a 16-deep queue.
fn bytes_service(n: &Node<ipc::Service>, name: &str) -> Result<Bytes> {
    n.service_builder(&ServiceName::new(name).map_err(|e| anyhow::anyhow!("{e:?}"))?)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(16)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("{name}: {e:?}"))
}

fn event_service(n: &Node<ipc::Service>, name: &str) -> Result<Ev> {
    n.service_builder(&ServiceName::new(name).map_err(|e| anyhow::anyhow!("{e:?}"))?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("{name} event: {e:?}"))
}

fn ipc<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("{e:?}")
}

/// Arguments of the hidden `bench-flood` verb: the misbehaving client of `bench`.
#[derive(clap::Args, Debug)]
pub struct FloodArgs {
    /// Namespace of the daemon.
    #[arg(long)]
    namespace: String,
    /// How long to flood, in seconds.
    #[arg(long)]
    seconds: f64,
}

/// Runs `bench-flood`: a client (its own batch and reply services, a `Hello`) that sends
/// `Status` requests and rejected batches as fast as it can and never reads a reply. Prints
/// `requests batches` sent.
pub fn flood(a: FloodArgs) -> Result<()> {
    use poe_calib_proto::services;
    use poe_calib_proto::wire::{self, codec, BatchHeader, Envelope, Request};
    let ns = Namespace::new(&a.namespace).map_err(anyhow::Error::msg)?;
    let n = node(&ns)?;
    let id: u64 = 0xf100_d000_0000_0001 | u64::from(std::process::id()) << 8;
    let name = |s: &str| services::name(s).map_err(anyhow::Error::msg);
    let control_name = name(wire::CONTROL_SERVICE)?;
    let control_svc = services::open_control(&n, &control_name).map_err(anyhow::Error::msg)?;
    let wake_svc = services::open_wake(&n, &control_name).map_err(anyhow::Error::msg)?;
    let (batch_name, reply_name) = (
        name(&wire::batch_service(id))?,
        name(&wire::reply_service(id))?,
    );
    let batch_svc = services::open_batch_service(&n, &batch_name, services::Opener::Client)
        .map_err(anyhow::Error::msg)?;
    let reply_svc = services::open_reply_service(&n, &reply_name, services::Opener::Client)
        .map_err(anyhow::Error::msg)?;
    let _reply_ev = services::open_reply_event(&n, &reply_name, services::Opener::Client)
        .map_err(anyhow::Error::msg)?;
    let request_svc = services::open_request_service(
        &n,
        &name(&wire::request_service(id))?,
        services::Opener::Client,
    )
    .map_err(anyhow::Error::msg)?;
    // Hello on the shared service, the flood on its own.
    let requests = request_svc
        .publisher_builder()
        .initial_max_slice_len(256)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(ipc)?;
    // Subscribed (so the daemon has somewhere to answer) but never read.
    let _replies = reply_svc.subscriber_builder().create().map_err(ipc)?;
    let control = control_svc
        .publisher_builder()
        .initial_max_slice_len(256)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(ipc)?;
    let batch = batch_svc
        .publisher_builder()
        .initial_max_slice_len(64)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(ipc)?;
    let wake = wake_svc.notifier_builder().create().map_err(ipc)?;
    let envelope = |request: u64, body: Request| {
        codec::encode(&Envelope {
            version: wire::PROTOCOL_VERSION,
            client: id,
            request,
            body,
        })
        .map_err(anyhow::Error::msg)
    };
    let send_on = |port: &iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>,
                   bytes: &[u8]|
     -> Result<()> {
        port.loan_slice_uninit(bytes.len())
            .map_err(ipc)?
            .write_from_slice(bytes)
            .send()
            .map_err(ipc)?;
        let _ = wake.notify();
        Ok(())
    };
    send_on(
        &control,
        &envelope(
            0,
            Request::Hello {
                pid: std::process::id(),
            },
        )?,
    )?;
    println!("ready");
    let status = envelope(1, Request::Status)?;
    let (mut sent, mut batches) = (0u64, 0u64);
    let end = Instant::now() + Duration::from_secs_f64(a.seconds);
    while Instant::now() < end {
        for _ in 0..16 {
            send_on(&requests, &status)?;
            sent += 1;
        }
        // A batch for a robot it has no credential of: rejected, never stored.
        let mut loan = batch.loan_slice_uninit(4).map_err(ipc)?;
        *loan.user_header_mut() = BatchHeader::new("bench-m20", 6, batches + 1, 4);
        loan.write_from_fn(|_| Default::default())
            .send()
            .map_err(ipc)?;
        let _ = wake.notify();
        batches += 1;
    }
    println!("{sent} {batches}");
    Ok(())
}

/// Runs `bench-peer`: echoes every ping as a pong and drains the bulk service, reading every
/// byte; an empty bulk message ends it, and it prints `messages bytes checksum`.
pub fn peer(a: PeerArgs) -> Result<()> {
    let ns = Namespace::new(&a.namespace).map_err(anyhow::Error::msg)?;
    // The daemon's loop answers with a short slice; the floor it is compared with does too.
    poe_calib_proto::sched::short_slice_for_this_thread();
    let n = node(&ns)?;
    let (ping, pong, bulk) = (
        bytes_service(&n, PING)?,
        bytes_service(&n, PONG)?,
        bytes_service(&n, BULK)?,
    );
    let (ping_ev, pong_ev) = (event_service(&n, PING)?, event_service(&n, PONG)?);
    let listener = ping_ev.listener_builder().create().map_err(ipc)?;
    let notifier = pong_ev.notifier_builder().create().map_err(ipc)?;
    let sub = ping.subscriber_builder().create().map_err(ipc)?;
    let bulk_sub = bulk.subscriber_builder().create().map_err(ipc)?;
    let publ = pong
        .publisher_builder()
        .initial_max_slice_len(64)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(ipc)?;
    println!("ready");
    let (mut msgs, mut bytes, mut sum) = (0u64, 0u64, 0u64);
    let mut idle = Instant::now();
    loop {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        let mut any = false;
        while let Some(s) = sub.receive().map_err(ipc)? {
            any = true;
            publ.loan_slice_uninit(s.payload().len())
                .map_err(ipc)?
                .write_from_slice(s.payload())
                .send()
                .map_err(ipc)?;
            notifier.notify().map_err(ipc)?;
        }
        while let Some(s) = bulk_sub.receive().map_err(ipc)? {
            any = true;
            let p = s.payload();
            if p.is_empty() {
                println!("{msgs} {bytes} {sum}");
                return Ok(());
            }
            // Read every byte, as the daemon reads every record.
            sum = sum.wrapping_add(p.chunks(8).map(|c| c[0] as u64).sum::<u64>());
            msgs += 1;
            bytes += p.len() as u64;
        }
        if any {
            idle = Instant::now();
        } else if idle.elapsed() > Duration::from_secs(60) {
            bail!("bench-peer: no traffic for 60 s");
        }
    }
}

struct Peer {
    child: Child,
    out: std::io::Lines<std::io::BufReader<std::process::ChildStdout>>,
}

impl Peer {
    fn start(ns: &Namespace) -> Result<Peer> {
        let mut child = Command::new(std::env::current_exe()?)
            .args(["bench-peer", "--namespace", ns.name()])
            .stdout(Stdio::piped())
            .stdin(Stdio::null())
            .spawn()?;
        let mut out = std::io::BufReader::new(child.stdout.take().expect("piped")).lines();
        match out.next() {
            Some(Ok(l)) if l == "ready" => Ok(Peer { child, out }),
            other => bail!("bench-peer did not start: {other:?}"),
        }
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The raw floor: a 64-byte round trip to a `bench-peer` process, blocking on listeners both
/// ways, exactly as the client library and the daemon wait.
struct RawPinger {
    _peer: Peer,
    _node: Node<ipc::Service>,
    _services: (Bytes, Bytes, Ev, Ev),
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    sub: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
    publ: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>,
}

impl RawPinger {
    fn new(ns: &Namespace) -> Result<RawPinger> {
        let nd = node(ns)?;
        let peer = Peer::start(ns)?;
        let (ping, pong) = (bytes_service(&nd, PING)?, bytes_service(&nd, PONG)?);
        let (ping_ev, pong_ev) = (event_service(&nd, PING)?, event_service(&nd, PONG)?);
        let listener = pong_ev.listener_builder().create().map_err(ipc)?;
        let notifier = ping_ev.notifier_builder().create().map_err(ipc)?;
        let sub = pong.subscriber_builder().create().map_err(ipc)?;
        let publ = ping
            .publisher_builder()
            .initial_max_slice_len(64)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc)?;
        Ok(RawPinger {
            _peer: peer,
            _node: nd,
            _services: (ping, pong, ping_ev, pong_ev),
            listener,
            notifier,
            sub,
            publ,
        })
    }

    /// One round trip, microseconds.
    fn ping(&self) -> Result<u32> {
        let payload = [7u8; 64];
        // As the client library does while a call waits.
        let _slice = poe_calib_proto::sched::ShortSlice::new();
        let t = Instant::now();
        let mut delivered = 0;
        while delivered == 0 {
            delivered = self
                .publ
                .loan_slice_uninit(64)
                .map_err(ipc)?
                .write_from_slice(&payload)
                .send()
                .map_err(ipc)?;
            if delivered == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        self.notifier.notify().map_err(ipc)?;
        loop {
            if self.sub.receive().map_err(ipc)?.is_some() {
                break;
            }
            self.listener
                .timed_wait(|_| {}, Duration::from_millis(100))
                .map_err(ipc)?;
        }
        let _ = self.listener.try_wait(|_| {});
        Ok(t.elapsed().as_micros() as u32)
    }
}

/// Raw throughput of `payload`-byte messages to another process (no loss: the publisher waits
/// while the peer's queue is full), for `secs` seconds.
fn raw_throughput(ns: &Namespace, payload: usize, secs: f64) -> Result<(f64, f64)> {
    let nd = node(ns)?;
    let mut peer = Peer::start(ns)?;
    let bulk = bytes_service(&nd, BULK)?;
    let ev = event_service(&nd, PING)?;
    let notifier = ev.notifier_builder().create().map_err(ipc)?;
    let publ = bulk
        .publisher_builder()
        .initial_max_slice_len(payload)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(ipc)?;
    let data: Vec<u8> = (0..payload).map(|i| (i % 251) as u8).collect();
    let start = Instant::now();
    let mut sent = 0u64;
    while start.elapsed().as_secs_f64() < secs {
        let n = publ
            .loan_slice_uninit(payload)
            .map_err(ipc)?
            .write_from_slice(&data)
            .send()
            .map_err(ipc)?;
        if n > 0 {
            sent += 1;
        }
        notifier.notify().map_err(ipc)?;
    }
    publ.loan_slice_uninit(0)
        .map_err(ipc)?
        .write_from_slice(&[])
        .send()
        .map_err(ipc)?;
    notifier.notify().map_err(ipc)?;
    let line = peer.out.next().context("bench-peer result")??;
    let elapsed = start.elapsed().as_secs_f64();
    let got: u64 = line.split(' ').next().unwrap_or("0").parse()?;
    if got != sent {
        bail!("raw throughput: sent {sent} messages, the peer read {got}");
    }
    Ok((
        got as f64 / elapsed,
        got as f64 * payload as f64 / elapsed / 1e6,
    ))
}

/// A `poe-calib serve` child in its own namespace and data directory.
struct ServeChild {
    child: Child,
    ns: Namespace,
    _dir: tempfile::TempDir,
}

impl ServeChild {
    fn start(tag: &str) -> Result<ServeChild> {
        let ns =
            Namespace::new(&format!("{tag}-{}", std::process::id())).map_err(anyhow::Error::msg)?;
        ns.remove_leftovers();
        let dir = tempfile::Builder::new()
            .prefix("poe-calib-bench-")
            .tempdir()?;
        let child = Self::spawn(&ns, dir.path())?;
        Ok(ServeChild {
            child,
            ns,
            _dir: dir,
        })
    }

    fn spawn(ns: &Namespace, dir: &std::path::Path) -> Result<Child> {
        // The daemon's log, for what it says of its recovery.
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("serve.log"))?;
        Ok(Command::new(std::env::current_exe()?)
            .args(["serve", "--namespace", ns.name(), "--data-dir"])
            .arg(dir.join("data"))
            .args(["--max-samples", "100000000"])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()?)
    }

    /// The milliseconds the latest start's store recovery took, as the daemon logged it.
    fn last_recovery_ms(&self) -> Option<u64> {
        let log = std::fs::read_to_string(self._dir.path().join("serve.log")).ok()?;
        let line = log.lines().rev().find(|l| l.contains("store recovered"))?;
        line.split_whitespace()
            .find_map(|w| w.strip_prefix("ms="))?
            .parse()
            .ok()
    }

    /// Stops the daemon (SIGTERM, as an operator would) and waits for it to exit.
    fn stop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Stops the daemon and starts it again on the same data directory; returns the seconds
    /// from the new process's start until it answers `status`.
    fn restart(&mut self) -> Result<f64> {
        self.stop();
        let t = Instant::now();
        self.child = Self::spawn(&self.ns, self._dir.path())?;
        let deadline = t + Duration::from_secs(120);
        loop {
            let opts = poe_calib_client::ClientOptions {
                timeout: Duration::from_millis(500),
                ..Default::default()
            };
            if let Ok(c) = Client::connect_with(&self.ns, opts) {
                if c.status().is_ok() {
                    return Ok(t.elapsed().as_secs_f64());
                }
            }
            if Instant::now() > deadline {
                bail!("the restarted daemon did not answer within 120 s");
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                bail!("the restarted daemon exited: {st}");
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn data_file_len(&self, name: &str) -> u64 {
        std::fs::metadata(self._dir.path().join("data").join(name)).map_or(0, |m| m.len())
    }

    fn rss_kib(&self) -> Result<u64> {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))?;
        s.lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .context("VmRSS")
    }
}

impl Drop for ServeChild {
    fn drop(&mut self) {
        self.stop();
        self.ns.remove_leftovers();
    }
}

/// Round trips: raw iceoryx2 beside the daemon's `status` and `calibrate` (m = 20).
#[derive(Serialize, Debug)]
pub struct RoundTrips {
    raw_iceoryx2_us: Percentiles,
    daemon_status_us: Percentiles,
    daemon_overhead_p50: f64,
    daemon_overhead_p99: f64,
    daemon_status_beside_a_flooder_us: Percentiles,
    flooder_requests_per_s: f64,
    flooder_batches_per_s: f64,
    calibrate_m20_us: Percentiles,
    calibrate_m20_under_load_us: Percentiles,
    /// Status round trips in the same loaded run, between the calibrations.
    daemon_status_under_load_us: Percentiles,
    /// Raw iceoryx2 round trips in the same loaded run: the transport's floor under that load.
    raw_iceoryx2_under_load_us: Percentiles,
    load_during_calibrations_per_s: f64,
    /// Samples sent but never acknowledged in that run (0: nothing lost).
    load_during_calibrations_lost: u64,
}

/// Ingest against the raw transport for the same payload.
#[derive(Serialize, Debug)]
pub struct Ingest {
    batch: usize,
    payload_bytes: usize,
    raw_iceoryx2_msgs_per_s: f64,
    raw_iceoryx2_samples_per_s: f64,
    raw_iceoryx2_mb_per_s: f64,
    one_robot_samples_per_s: f64,
    one_robot_mb_per_s: f64,
    n_robots: usize,
    n_robots_samples_per_s: f64,
    n_robots_mb_per_s: f64,
    n_robots_lost: u64,
    n_robots_ack_latency_us: Percentiles,
    /// A batch's authentication (docs/PROTOCOL.md §5), in-process, median of 200, in
    /// microseconds: the client's signing of one `batch`-sample batch (compact encoding, its
    /// digest, the HMAC) and the daemon's check (the HMAC: the digest is the one it computes for
    /// storing the batch anyway).
    tag_sign_us: f64,
    tag_verify_us: f64,
    /// The daemon's time share spent checking tags at the one-robot rate measured above:
    /// `tag_verify_us` times that rate's batches a second (the signing runs in the robots'
    /// processes). What authentication costs ingest.
    tag_share_of_one_robot_ingest: f64,
}

/// The median microseconds to sign and to check one batch of `batch` samples.
fn tag_cost(batch: usize) -> (f64, f64) {
    use poe_calib_proto::wire::{BatchHeader, Credential, DaemonSecret, SampleRecord};
    let records: Vec<SampleRecord> = paper_dataset(batch, 1)
        .samples
        .iter()
        .map(SampleRecord::from_sample)
        .collect();
    let (cred, daemon) = (Credential::random(), DaemonSecret::random());
    let sign_key = cred.mac_key(&daemon.public()).expect("a key");
    let check_key = daemon.mac_key(&cred.verifier()).expect("a key");
    let session = [7u8; 16];
    let mut h = BatchHeader::new("bench", 6, 1, records.len());
    let median = |f: &mut dyn FnMut()| {
        let mut t: Vec<f64> = (0..200)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(f64::total_cmp);
        t[t.len() / 2]
    };
    let sign = median(&mut || {
        h.sign(&sign_key, &session, 9, &records);
        std::hint::black_box(&h);
    });
    let digest = poe_calib_proto::wire::batch_digest(&h, &records);
    let mut ok = true;
    let verify = median(&mut || {
        ok &= check_key.verify_batch_digest(&session, 9, std::hint::black_box(&h), digest);
    });
    assert!(ok, "the bench's own tags check");
    (sign, verify)
}

/// Daemon memory.
#[derive(Serialize, Debug)]
pub struct Memory {
    rss_kib_1_robot: u64,
    rss_kib_100_robots: u64,
    rss_kib_1000_robots: u64,
    kib_per_robot: f64,
    stored_samples: u64,
    bytes_per_stored_sample: f64,
}

/// One point of the scaling curve.
#[derive(Serialize, Debug, Clone)]
pub struct ScalePoint {
    robots: usize,
    samples_per_s: f64,
    ack_p50_us: u64,
    ack_p99_us: u64,
    lost: u64,
}

fn load_args(robots: usize, secs: f64, batch: usize, prefix: &str) -> LoadArgs {
    LoadArgs::for_bench(robots, secs, batch, prefix)
}

/// Flushes the page cache's dirty data (`sync`), so that a run starts on a quiet disk.
fn settle_disk() {
    let _ = Command::new("sync").status();
}

/// Section 2: round trips.
pub fn round_trips(n: usize, load_robots: usize, load_secs: f64) -> Result<RoundTrips> {
    let raw_ns =
        Namespace::new(&format!("bench-raw-{}", std::process::id())).map_err(anyhow::Error::msg)?;
    raw_ns.remove_leftovers();
    let d = ServeChild::start("bench-rt")?;
    let client = Client::connect(&d.ns)?;
    // Raw and daemon round trips alternate, so that both see the same machine.
    let (raw, status, pinger) = {
        let pinger = RawPinger::new(&raw_ns)?;
        let (mut raw, mut status) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for k in 0..n + n / 10 {
            let r = pinger.ping()?;
            let t = Instant::now();
            client.status()?;
            let s = t.elapsed().as_micros() as u32;
            if k >= n / 10 {
                raw.push(r);
                status.push(s);
            }
        }
        (
            Percentiles::of(&mut raw),
            Percentiles::of(&mut status),
            pinger,
        )
    };
    let robot = client.register_robot("bench-m20", &builtin::puma560_nominal())?;
    robot.push(&paper_dataset(20, 1).samples)?;
    // The same status round trips beside a client that floods requests and rejected batches
    // and never reads its replies.
    let flood_secs = 3.0;
    let mut flooder = Command::new(std::env::current_exe()?)
        .args(["bench-flood", "--namespace", d.ns.name(), "--seconds"])
        .arg(flood_secs.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let mut out = std::io::BufReader::new(flooder.stdout.take().context("flooder stdout")?).lines();
    match out.next() {
        Some(Ok(l)) if l == "ready" => {}
        other => bail!("bench-flood did not start: {other:?}"),
    }
    let (flooded, flood_counts) = {
        let mut lat = Vec::new();
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs_f64(flood_secs - 0.5) {
            let t = Instant::now();
            client.status()?;
            lat.push(t.elapsed().as_micros() as u32);
        }
        let line = out.next().context("bench-flood result")??;
        let _ = flooder.wait();
        let counts: Vec<f64> = line.split(' ').filter_map(|x| x.parse().ok()).collect();
        (Percentiles::of(&mut lat), counts)
    };
    let calib = |reps: usize| -> Result<Percentiles> {
        let mut lat = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            robot.calibrate(&CalibrateOptions::default(), |_, _| {})?;
            lat.push(t.elapsed().as_micros() as u32);
        }
        Ok(Percentiles::of(&mut lat))
    };
    let idle_cal = calib(n.min(200))?;
    // The same calibrations while robot processes stream batches as fast as they can.
    let args = load_args(load_robots, load_secs, 500, "bench-bg");
    // The raw round trip joins them, so that the daemon's figures under load stand beside the
    // transport's own on the same loaded machine.
    let (loaded_cal, loaded_status, loaded_raw, load) = std::thread::scope(|s| {
        let h = s.spawn(|| measure(&args, &d.ns, false));
        std::thread::sleep(Duration::from_millis(800));
        let (mut lat, mut st, mut rw) = (Vec::new(), Vec::new(), Vec::new());
        let end = Instant::now() + Duration::from_secs_f64((load_secs - 1.5).max(0.5));
        while Instant::now() < end {
            let t = Instant::now();
            if robot
                .calibrate(&CalibrateOptions::default(), |_, _| {})
                .is_ok()
            {
                lat.push(t.elapsed().as_micros() as u32);
            }
            std::thread::sleep(Duration::from_millis(10));
            let t = Instant::now();
            if client.status().is_ok() {
                st.push(t.elapsed().as_micros() as u32);
            }
            std::thread::sleep(Duration::from_millis(10));
            if let Ok(r) = pinger.ping() {
                rw.push(r);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        (
            Percentiles::of(&mut lat),
            Percentiles::of(&mut st),
            Percentiles::of(&mut rw),
            h.join().expect("load thread"),
        )
    });
    drop(pinger);
    raw_ns.remove_leftovers();
    let load = load?;
    Ok(RoundTrips {
        daemon_overhead_p50: status.p50 as f64 / raw.p50.max(1) as f64,
        daemon_overhead_p99: status.p99 as f64 / raw.p99.max(1) as f64,
        raw_iceoryx2_us: raw,
        daemon_status_us: status,
        daemon_status_beside_a_flooder_us: flooded,
        flooder_requests_per_s: flood_counts.first().copied().unwrap_or(0.0) / flood_secs,
        flooder_batches_per_s: flood_counts.get(1).copied().unwrap_or(0.0) / flood_secs,
        calibrate_m20_us: idle_cal,
        calibrate_m20_under_load_us: loaded_cal,
        daemon_status_under_load_us: loaded_status,
        raw_iceoryx2_under_load_us: loaded_raw,
        load_during_calibrations_per_s: load.ingest_per_s(),
        load_during_calibrations_lost: load.lost(),
    })
}

/// Section 3: ingest.
pub fn ingest(batch: usize, n_robots: usize, secs: f64) -> Result<Ingest> {
    let payload = batch * std::mem::size_of::<poe_calib_proto::wire::SampleRecord>();
    let raw_ns =
        Namespace::new(&format!("bench-tp-{}", std::process::id())).map_err(anyhow::Error::msg)?;
    raw_ns.remove_leftovers();
    let raw = raw_throughput(&raw_ns, payload, secs.min(3.0));
    raw_ns.remove_leftovers();
    let (raw_msgs, raw_mb) = raw?;
    // Each run gets a fresh daemon on a settled disk, so that one run's write-back does not
    // fall into the next.
    let run = |n: usize, tag: &str| -> Result<super::load::Summary> {
        settle_disk();
        let d = ServeChild::start(tag)?;
        measure(&load_args(n, secs, batch, tag), &d.ns, false)
    };
    let one = run(1, "bench-one")?;
    let many = run(n_robots, "bench-many")?;
    let (tag_sign_us, tag_verify_us) = tag_cost(batch);
    Ok(Ingest {
        tag_sign_us,
        tag_verify_us,
        tag_share_of_one_robot_ingest: tag_verify_us * 1e-6 * one.ingest_per_s() / batch as f64,
        batch,
        payload_bytes: payload,
        raw_iceoryx2_msgs_per_s: raw_msgs,
        raw_iceoryx2_samples_per_s: raw_msgs * batch as f64,
        raw_iceoryx2_mb_per_s: raw_mb,
        one_robot_samples_per_s: one.ingest_per_s(),
        one_robot_mb_per_s: one.ingest_per_s() * 272.0 / 1e6,
        n_robots,
        n_robots_samples_per_s: many.ingest_per_s(),
        n_robots_mb_per_s: many.ingest_per_s() * 272.0 / 1e6,
        n_robots_lost: many.lost(),
        n_robots_ack_latency_us: many.ack_latency(),
    })
}

/// Section 4: memory.
pub fn memory() -> Result<Memory> {
    let d = ServeChild::start("bench-mem")?;
    let client = Client::connect(&d.ns)?;
    let nominal = builtin::puma560_nominal();
    let mut rss = Vec::new();
    let mut registered = 0;
    let mut first = None;
    for target in [1usize, 100, 1000] {
        while registered < target {
            let r = client.register_robot(&format!("mem-{registered}"), &nominal)?;
            first.get_or_insert(r.credential());
            registered += 1;
        }
        std::thread::sleep(Duration::from_millis(200));
        rss.push(d.rss_kib()?);
    }
    // Per stored sample: the growth from 100000 to 1100000 samples, so that the transport's
    // shared memory (mapped once the first batches flow) is not counted as storage.
    // The same 4000 samples pushed again and again: repeats, stored every time.
    let robot = client
        .robot("mem-0")?
        .with_credential(first.expect("a robot is registered"))
        .with_repeats(true);
    let samples = paper_dataset(4000, 3).samples;
    let push = |n: usize| -> Result<()> {
        for _ in 0..n / samples.len() {
            robot.push_pipelined(&samples)?;
        }
        client.flush()?;
        Ok(())
    };
    push(100_000)?;
    std::thread::sleep(Duration::from_millis(200));
    let before = d.rss_kib()?;
    let stored = 1_000_000u64;
    push(stored as usize)?;
    std::thread::sleep(Duration::from_millis(200));
    let after = d.rss_kib()?;
    Ok(Memory {
        rss_kib_1_robot: rss[0],
        rss_kib_100_robots: rss[1],
        rss_kib_1000_robots: rss[2],
        kib_per_robot: (rss[2] as f64 - rss[0] as f64) / 999.0,
        stored_samples: stored,
        bytes_per_stored_sample: (after as f64 - before as f64) * 1024.0 / stored as f64,
    })
}

/// Restart: how long a daemon takes from its start to its first answer over a data directory of
/// `samples` stored samples (four robots, 500-sample batches, the worst case for per-record
/// work), with a fifth robot's samples removed beside them; then once more after the first
/// restart has compacted the journal.
/// Restart over many stored samples: SIGTERM, start, until `status` answers.
#[derive(Serialize, Debug)]
pub struct Restart {
    /// Samples stored (in 4 robots), and those of a fifth robot removed (dead journal bytes).
    stored_samples: u64,
    removed_samples: u64,
    journal_bytes: u64,
    /// Two restarts over them (no compaction: the dead bytes are under a quarter), each from
    /// the new process's start until it answers `status`, and of that the store's recovery as
    /// the daemon logged it.
    restart_s: [f64; 2],
    recovery_ms: [Option<u64>; 2],
    /// Then one more robot removed, so that the dead bytes pass a quarter: the next restart
    /// compacts (writes and syncs the live bytes), the one after reads the compacted file.
    compacting_restart_s: f64,
    compacting_recovery_ms: Option<u64>,
    journal_bytes_after_compaction: u64,
    restart_after_compaction_s: f64,
    samples_after_compaction: u64,
}

/// Section 5: restart over `samples` stored samples.
pub fn restart(samples: u64) -> Result<Restart> {
    let mut d = ServeChild::start("bench-restart")?;
    let nominal = builtin::puma560_nominal();
    let batch = paper_dataset(500, 5).samples;
    let robots = 4u64;
    let per_robot = samples / robots / 500 * 500;
    let removed = (samples / 10 / 500 * 500).max(500);
    let credentials = {
        let client = Client::connect(&d.ns)?;
        let push = |name: &str, n: u64| -> Result<poe_calib_client::Robot<'_>> {
            let r = client.register_robot(name, &nominal)?.with_repeats(true);
            for _ in 0..n / 500 {
                r.push_pipelined(&batch)?;
            }
            client.flush()?;
            Ok(r)
        };
        let gone = push("restart-removed", removed)?;
        let mut credentials = Vec::new();
        for k in 0..robots {
            credentials.push(push(&format!("restart-{k}"), per_robot)?.credential());
            eprintln!("bench: restart: robot {k} stored");
        }
        gone.remove()?;
        credentials
    };
    let stored_samples = per_robot * robots;
    let count = |d: &ServeChild| -> Result<u64> {
        Ok(Client::connect(&d.ns)?
            .status()?
            .robots
            .iter()
            .map(|r| r.samples)
            .sum())
    };
    let journal_bytes = d.data_file_len("journal.log");
    let mut restart_s = [0.0; 2];
    let mut recovery_ms = [None; 2];
    for k in 0..2 {
        settle_disk();
        restart_s[k] = d.restart()?;
        recovery_ms[k] = d.last_recovery_ms();
    }
    let after = count(&d)?;
    if after != stored_samples {
        bail!("restart: {after} samples after the restarts, {stored_samples} stored");
    }
    Client::connect(&d.ns)?
        .robot("restart-3")?
        .with_credential(credentials[3])
        .remove()?;
    settle_disk();
    let compacting_restart_s = d.restart()?;
    let compacting_recovery_ms = d.last_recovery_ms();
    let journal_bytes_after_compaction = d.data_file_len("journal.log");
    settle_disk();
    let restart_after_compaction_s = d.restart()?;
    let samples_after_compaction = count(&d)?;
    if samples_after_compaction != stored_samples - per_robot {
        bail!(
            "restart: {samples_after_compaction} samples after the compaction, {} stored",
            stored_samples - per_robot
        );
    }
    Ok(Restart {
        stored_samples,
        removed_samples: removed,
        journal_bytes,
        restart_s,
        recovery_ms,
        compacting_restart_s,
        compacting_recovery_ms,
        journal_bytes_after_compaction,
        restart_after_compaction_s,
        samples_after_compaction,
    })
}

/// Scaling: ingest with 1 .. 256 robot processes against one daemon.
pub fn scaling(counts: &[usize], secs: f64, batch: usize) -> Result<Vec<ScalePoint>> {
    let mut out = Vec::new();
    for &n in counts {
        settle_disk();
        let d = ServeChild::start(&format!("bench-sc{n}"))?;
        let s = measure(&load_args(n, secs, batch, "sc"), &d.ns, false)?;
        let lat = s.ack_latency();
        eprintln!(
            "bench: scaling {n} robots: {:.0} samples/s",
            s.ingest_per_s()
        );
        out.push(ScalePoint {
            robots: n,
            samples_per_s: s.ingest_per_s(),
            ack_p50_us: lat.p50,
            ack_p99_us: lat.p99,
            lost: s.lost(),
        });
    }
    Ok(out)
}

/// Draws the scaling curve: ingest rate and p99 acknowledgement latency against robots.
pub fn draw_scaling(points: &[ScalePoint], path: &std::path::Path) -> Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (960, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(480);
    let x = |p: &ScalePoint| (p.robots as f64).log2();
    let xmax = points.iter().map(x).fold(1.0, f64::max);
    let ymax = points.iter().map(|p| p.samples_per_s).fold(0.0, f64::max) * 1.15 / 1e6;
    let mut c = scaling_panel(
        &left,
        "ingest, acknowledged durable",
        xmax,
        ymax,
        "million samples / s",
    )?;
    c.draw_series(LineSeries::new(
        points.iter().map(|p| (x(p), p.samples_per_s / 1e6)),
        &BLUE,
    ))?;
    c.draw_series(
        points
            .iter()
            .map(|p| Circle::new((x(p), p.samples_per_s / 1e6), 4, BLUE.filled())),
    )?;
    let lmax = points.iter().map(|p| p.ack_p99_us).max().unwrap_or(1) as f64 * 1.15 / 1e3;
    let mut c = scaling_panel(&right, "acknowledgement latency", xmax, lmax, "ms")?;
    type Series = (&'static str, RGBColor, fn(&ScalePoint) -> u64);
    let series: [Series; 2] = [
        ("p99", RED, |p| p.ack_p99_us),
        ("p50", BLACK, |p| p.ack_p50_us),
    ];
    for (label, color, f) in series {
        c.draw_series(LineSeries::new(
            points.iter().map(|p| (x(p), f(p) as f64 / 1e3)),
            &color,
        ))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    c.configure_series_labels().border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

/// One panel of the scaling figure: robots on a log2 axis, `ymax` on a linear one.
fn scaling_panel<'a, 'b>(
    area: &'a plotters::prelude::DrawingArea<
        plotters::prelude::SVGBackend<'b>,
        plotters::coord::Shift,
    >,
    caption: &str,
    xmax: f64,
    ymax: f64,
    y_desc: &str,
) -> Result<
    plotters::prelude::ChartContext<
        'a,
        plotters::prelude::SVGBackend<'b>,
        plotters::prelude::Cartesian2d<
            plotters::coord::types::RangedCoordf64,
            plotters::coord::types::RangedCoordf64,
        >,
    >,
> {
    use plotters::prelude::*;
    let mut c = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..xmax, 0.0..ymax.max(0.1))?;
    c.configure_mesh()
        .x_desc("robot processes (log2)")
        .y_desc(y_desc)
        .x_max_light_lines(0)
        .y_max_light_lines(0)
        .x_label_formatter(&|v| format!("{}", 2f64.powf(*v).round()))
        .draw()?;
    Ok(c)
}

/// Section `link`: the daemon reached through `poe-calib link` (two iceoryx2 namespaces, a link
/// in each, Zenoh over loopback TCP) beside the same daemon reached locally.
#[derive(Debug, Serialize)]
pub struct LinkBench {
    /// Status round trips, alternating local and through the link (us).
    pub local_status_us: Percentiles,
    pub link_status_us: Percentiles,
    /// Samples pushed per robot, in batches of the client's size, acknowledged durable.
    pub samples: usize,
    pub local_ingest_samples_per_s: f64,
    pub link_ingest_samples_per_s: f64,
    /// A `poe-calib register`, then a `push` of 100 samples, each a new process on the far side
    /// of the link (as a robot's script runs them), wall time of each (us), over `CLI_RUNS`.
    pub remote_register_us: Percentiles,
    pub remote_push_100_us: Percentiles,
}

/// Runs of each remote command in section `link`.
const CLI_RUNS: usize = 5;

/// Child processes killed on drop.
struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub fn link(n: usize, samples: usize) -> Result<LinkBench> {
    let d = ServeChild::start("bench-lka")?;
    let remote_ns =
        Namespace::new(&format!("bench-lkb-{}", std::process::id())).map_err(anyhow::Error::msg)?;
    remote_ns.remove_leftovers();
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let spawn = |ns: &str, flag: &str| -> Result<Child> {
        Ok(Command::new(std::env::current_exe()?)
            .args(["link", "--namespace", ns, flag, &ep])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()?)
    };
    let links = Children(vec![
        spawn(d.ns.name(), "--listen")?,
        spawn(remote_ns.name(), "--connect")?,
    ]);
    let local = Client::connect(&d.ns)?;
    let deadline = Instant::now() + Duration::from_secs(30);
    let remote = loop {
        match Client::connect(&remote_ns).and_then(|c| c.status().map(|_| c)) {
            Ok(c) => break c,
            Err(e) if Instant::now() > deadline => bail!("the link never came up: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    };
    let (mut l, mut r) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for k in 0..n + n / 10 {
        let t = Instant::now();
        local.status()?;
        let a = t.elapsed().as_micros() as u32;
        let t = Instant::now();
        remote.status()?;
        let b = t.elapsed().as_micros() as u32;
        if k >= n / 10 {
            l.push(a);
            r.push(b);
        }
    }
    let data = paper_dataset(samples, 3).samples;
    let ingest = |c: &Client, robot: &str| -> Result<f64> {
        let robot = c.register_robot(robot, &builtin::puma560_nominal())?;
        let t = Instant::now();
        robot.push(&data)?;
        Ok(samples as f64 / t.elapsed().as_secs_f64())
    };
    let local_rate = ingest(&local, "bench-link-local")?;
    let link_rate = ingest(&remote, "bench-link-remote")?;
    let (register, push) = remote_cli(&remote_ns)?;
    drop(remote);
    // The links first: a live link keeps its namespace's segments.
    drop(links);
    remote_ns.remove_leftovers();
    Ok(LinkBench {
        local_status_us: Percentiles::of(&mut l),
        link_status_us: Percentiles::of(&mut r),
        samples,
        local_ingest_samples_per_s: local_rate,
        link_ingest_samples_per_s: link_rate,
        remote_register_us: register,
        remote_push_100_us: push,
    })
}

/// Times `register` and `push` (100 samples) as new processes in namespace `ns`, the far side of
/// a link: each connects, waits to be welcomed, does its work and exits.
fn remote_cli(ns: &Namespace) -> Result<(Percentiles, Percentiles)> {
    let dir = tempfile::tempdir()?;
    let data = dir.path().join("100.json");
    std::fs::write(
        &data,
        poe_calib_proto::formats::measurements_to_json(&paper_dataset(100, 5)),
    )?;
    let run = |args: &[&str]| -> Result<(u32, String)> {
        let t = Instant::now();
        let out = Command::new(std::env::current_exe()?)
            .args(args)
            .args(["--namespace", ns.name(), "--json"])
            .stdin(Stdio::null())
            .output()?;
        let us = t.elapsed().as_micros() as u32;
        if !out.status.success() {
            bail!(
                "remote {args:?}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok((us, String::from_utf8_lossy(&out.stdout).into_owned()))
    };
    let (mut reg, mut push) = (Vec::new(), Vec::new());
    for k in 0..CLI_RUNS {
        let robot = format!("bench-link-cli-{k}");
        let (us, out) = run(&["register", "--robot", &robot, "--model", "puma560-nominal"])?;
        reg.push(us);
        let v: serde_json::Value = serde_json::from_str(&out)?;
        let cred = v["credential"]
            .as_str()
            .context("register --json gave no credential")?
            .to_string();
        let data = data.display().to_string();
        let (us, _) = run(&[
            "push",
            "--robot",
            &robot,
            "--credential",
            &cred,
            "--data",
            &data,
        ])?;
        push.push(us);
    }
    Ok((Percentiles::of(&mut reg), Percentiles::of(&mut push)))
}
