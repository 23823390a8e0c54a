//! The calibration daemon: one event loop that owns every iceoryx2 port, a per-robot registry
//! with a durable store, and a pool of solver threads. Started by `poe-calib serve` (or in-process
//! by the demo and tests) through [`run`].
//!
//! Design choices, and why:
//! - **Per-client batch services.** Each client publishes its measurement batches on its own
//!   service (`poe-calib/v1/client/<id>/batch`). iceoryx2 gives every publisher-subscriber pair its
//!   own queue anyway, but a service per client also lets the loop drain clients round-robin
//!   with a per-client budget, size each client's shared memory on its own, and drop one client's
//!   ports without touching the others: one robot's traffic never delays another's beyond one
//!   budget of work.
//! - **One wake-up event for everything daemon-bound.** Clients notify the event service named
//!   like the control service after publishing on it or on their batch service; solver threads
//!   notify it too. The loop blocks on that single listener (no spinning at idle) and, once
//!   woken, drains every subscriber. The daemon creates the listener before it accepts anyone,
//!   so no wake-up is lost; at idle it wakes once a second for housekeeping.
//! - **No spinning before blocking.** On this kind of VM a cross-vCPU wake-up costs ~35 us while
//!   an fsync costs more than that; spinning would burn a core the solver threads need for a
//!   latency the durable acknowledgement does not reach anyway.
//! - **Replies never block.** Reply services overflow safely (the oldest reply is dropped), so
//!   a client that stops reading loses its own replies and nothing else. Clients retransmit
//!   unacknowledged batches, and the daemon deduplicates by (client, sequence).
//! - **Pipelined group commit.** The loop validates a pass's batches, takes them into memory
//!   and hands their encoded log records to one writer thread as a generation; the writer
//!   appends everything queued, `fdatasync`s each log written once, and reports the generation
//!   durable, and only then does the loop acknowledge those batches. The loop keeps draining
//!   while a write and sync are in flight, so one fsync is shared by every batch that arrived
//!   meanwhile and the kernel's copy into the page cache runs on the other core.
//! - **Coalesced calibrations.** While a robot's solve runs, further requests for it are queued
//!   in one slot and all answered by the next solve, which uses every sample stored by then.
//!   Calibrations start from the robot's nominal model, so a result is reproducible offline
//!   with `poe-calib solve --model <nominal>` on the same samples.

mod auth;
mod store;

use store::Seen;
pub use store::{verify, LogVerification, StoreError, Verification};

use crate::engine::{
    calibrate_with_progress, cross_validate, verdict, BaseMode, Commands, Level, Loss, Method,
    Prior, ResidualKind, SolveOptions, Steering,
};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::dynamic_config::publish_subscribe::PublisherDetails;
use poe_calib_proto::formats::{model_to_json, parse_model};
use poe_calib_proto::services::{
    self, open_batch_service, open_control, open_reply_event, open_reply_service,
    open_request_service, open_wake, BatchService, BytesService,
};
use poe_calib_proto::wire::{
    self, codec, BatchHeader, CalibrateOptions, Credential, Envelope, ErrorCode, Namespace, Reply,
    ReplyEnvelope, Request, RobotStatus, SampleRecord, Status, PROTOCOL_VERSION,
};
use poe_calib_proto::{MeasurementSet, PoeModel};
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};
use store::{Store, StoredVersion};

/// Daemon configuration. Every field states its unit; [`DaemonConfig::new`] gives the defaults.
#[derive(Clone, Debug)]
pub struct DaemonConfig {
    /// The iceoryx2 namespace to serve.
    pub namespace: Namespace,
    /// The data directory (created if missing).
    pub data_dir: PathBuf,
    /// Most stored samples per robot; a batch that would pass it is rejected whole.
    pub max_samples_per_robot: usize,
    /// Most model versions kept per robot (the nominal always stays).
    pub max_versions: usize,
    /// Most registered robots.
    pub max_robots: usize,
    /// Solver threads (calibrations of different robots run concurrently up to this).
    pub solver_threads: usize,
    /// Batches taken from one client per pass of the loop, before the next client's turn.
    pub batch_budget: usize,
    /// Interval of housekeeping, in milliseconds: clients whose process is gone are dropped
    /// every interval, dead iceoryx2 nodes cleaned every ten (and whenever a client died).
    pub sweep_interval_ms: u64,
    /// Fault injection, for tests of a full disk: while this file exists, every journal write
    /// fails as a full disk does (`ENOSPC`) after writing part of its first record. `None` in
    /// production.
    pub fault_disk_full: Option<PathBuf>,
    /// Fault injection, for power-loss tests: every sync of a log notes the log's durable
    /// length in this file ([`store::set_power_loss_ledger`]). `None` in production.
    pub fault_power_loss_ledger: Option<PathBuf>,
    /// Control requests a client may send per second, sustained; bursts of a tenth of it. Past
    /// it requests are dropped and the client is told (`Limit`).
    pub max_requests_per_s: f64,
}

impl DaemonConfig {
    /// Defaults for a namespace and data directory.
    pub fn new(namespace: Namespace, data_dir: PathBuf) -> Self {
        DaemonConfig {
            namespace,
            data_dir,
            max_samples_per_robot: 1_000_000,
            max_versions: 100,
            max_robots: 1024,
            solver_threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            batch_budget: 4,
            sweep_interval_ms: 1000,
            fault_disk_full: None,
            fault_power_loss_ledger: None,
            max_requests_per_s: 50_000.0,
        }
    }
}

/// Why the daemon could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The data directory failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// An iceoryx2 resource could not be created.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// Another daemon serves the namespace.
    #[error("namespace {namespace:?} already has a daemon ({holder}); stop it, or serve another --namespace")]
    NamespaceTaken {
        /// The namespace.
        namespace: String,
        /// The running daemon, as its lock file names it (pid and data directory).
        holder: String,
    },
}

/// At most one log line a second for a kind of bad input, each saying how many it stands for:
/// a flood of garbage writes a line a second, not a line a message.
#[derive(Debug, Default)]
struct Throttle {
    last: Option<Instant>,
    suppressed: u64,
}

impl Throttle {
    /// `Some(n)` when a line may be written now, `n` the events suppressed since the last one.
    fn admit(&mut self, now: Instant) -> Option<u64> {
        match self.last {
            Some(t) if now.duration_since(t) < Duration::from_secs(1) => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last = Some(now);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

/// Takes the namespace's `daemon.lock` (an exclusive `flock` in its runtime directory, released
/// by the kernel however the holder ends), writing this daemon's pid and data directory into it:
/// one daemon per namespace, whatever data directories they are given.
fn lock_namespace(cfg: &DaemonConfig) -> Result<std::fs::File, DaemonError> {
    let path = cfg.namespace.root_path().join("daemon.lock");
    let dir = std::fs::canonicalize(&cfg.data_dir).unwrap_or_else(|_| cfg.data_dir.clone());
    let note = format!(
        "process {}, data directory {}",
        std::process::id(),
        dir.display()
    );
    match store::hold_lock(&path, &note)
        .map_err(|e| DaemonError::Ipc(format!("{}: {e}", path.display())))?
    {
        Ok(f) => Ok(f),
        Err(holder) => Err(DaemonError::NamespaceTaken {
            namespace: cfg.namespace.name().to_string(),
            holder: holder.unwrap_or_else(|| "a process that holds its lock".into()),
        }),
    }
}

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> DaemonError + '_ {
    move |e| DaemonError::Ipc(format!("{what}: {e:?}"))
}

/// What solver threads send back to the loop.
enum WorkerMsg {
    Progress {
        robot: String,
        iteration: u32,
        cost: f64,
    },
    Done {
        robot: String,
        samples: u64,
        result: Box<Result<crate::engine::Calibration, String>>,
    },
}

struct Job {
    robot: String,
    nominal: PoeModel,
    /// A copy of the robot's compact samples: decoded on the solver thread, not the loop's.
    samples: store::Samples,
    options: SolveOptions,
    /// K-fold cross-validation requested with it.
    cv: Option<usize>,
}

/// Who waits for a calibration: (client, request).
type Waiters = Vec<(u64, u64)>;

#[derive(Default)]
struct Solving {
    running: Option<Waiters>,
    queued: Option<(CalibrateOptions, Waiters)>,
}

struct ClientPorts {
    pid: u32,
    /// The control publisher its `Hello` came from: only that port may act for this client id
    /// (client ids are visible in service names; publisher ids are iceoryx2's, not forgeable
    /// through its API). Behind a Zenoh link it is the link's port.
    sender: iceoryx2::identifiers::UniquePublisherId,
    /// The iceoryx2 node of `sender`: requests on the client's own request service are acted
    /// on only from a publisher of this node (`None`: not found, and none is).
    node: Option<iceoryx2::identifiers::UniqueNodeId>,
    /// The publisher on the request service found to be of `node` (looked up once).
    request_port: Option<iceoryx2::identifiers::UniquePublisherId>,
    /// Likewise on the batch service.
    batch_port: Option<iceoryx2::identifiers::UniquePublisherId>,
    batch: Subscriber<ipc::Service, [SampleRecord], BatchHeader>,
    batch_svc: BatchService,
    requests: Subscriber<ipc::Service, [u8], ()>,
    request_svc: BytesService,
    reply: Publisher<ipc::Service, [u8], ()>,
    reply_notifier: Notifier<ipc::Service>,
    limiter: RequestLimiter,
    /// The session nonce every tag of this client binds: fresh whenever the daemon takes a
    /// client id it does not know, so a tag recorded before (another daemon's, or this one's for
    /// a client that left) is worthless.
    session: wire::SessionId,
    /// The highest request id of an authentic change of this session: a change must come with
    /// a higher one, so a recorded change cannot be sent again even through the link's port.
    last_change: u64,
    /// Whether an authentic change or batch came in this session: until one does, a refused
    /// one may be a client that missed this session's `Welcome` ([`Daemon::rewelcome`]).
    authentic: bool,
    /// When the daemon last sent this client its `Welcome` again.
    rewelcomed: Option<Instant>,
}

/// Control requests a client may send: a token bucket of `burst` refilled at `rate` a second
/// ([`DaemonConfig::max_requests_per_s`], bursts of a tenth of it; by default 50,000 a second,
/// while a status round trip takes about 20 us, so a client that waits for its answers stays far
/// below). Past it requests are dropped, and the client is told so (with `Limit`, at most once a
/// second), so that a flooding client costs the daemon little and learns why it gets no answers.
struct RequestLimiter {
    rate: f64,
    burst: f64,
    tokens: f64,
    at: Instant,
    warned: Option<Instant>,
    dropped: u64,
}

impl RequestLimiter {
    fn new(rate: f64) -> Self {
        let burst = (rate / 10.0).max(1.0);
        RequestLimiter {
            rate,
            burst,
            tokens: burst,
            at: Instant::now(),
            warned: None,
            dropped: 0,
        }
    }

    /// Takes a token; `false` if there is none.
    fn take(&mut self, now: Instant) -> bool {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.at = now;
        self.tokens = (self.tokens + dt * self.rate).min(self.burst);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            self.dropped += 1;
            false
        }
    }

    /// Whether to tell the client (once a second at most).
    fn should_warn(&mut self, now: Instant) -> bool {
        let due = self
            .warned
            .is_none_or(|w| now.duration_since(w) >= Duration::from_secs(1));
        if due {
            self.warned = Some(now);
        }
        due
    }
}

struct Daemon {
    cfg: DaemonConfig,
    node: Node<ipc::Service>,
    /// The shared control service (its publishers' nodes identify the clients).
    control: BytesService,
    store: Store,
    clients: HashMap<u64, ClientPorts>,
    order: VecDeque<u64>,
    solving: HashMap<String, Solving>,
    rejected: HashMap<String, u64>,
    jobs: Option<mpsc::Sender<Job>>,
    shutting_down: bool,
    /// The writers' queues: [`Lane::Batches`] and [`Lane::Models`].
    syncs: [mpsc::Sender<SyncJob>; 2],
    synced: mpsc::Receiver<SyncDone>,
    /// Per lane, the generation the next commit belongs to.
    next_gen: [u64; 2],
    /// Per lane, replies waiting for their generation to be durable: (generation, client,
    /// request, reply).
    pending_acks: [VecDeque<(u64, u64, u64, Reply)>; 2],
    /// Per lane, changes waiting for their generation: applied to the in-memory state once
    /// durable, dropped if the write failed, so that memory never holds what the disk lacks.
    staged: [VecDeque<(u64, Change)>; 2],
    /// Replies to retransmissions of batches still being written, with that write's generation.
    late_acks: Vec<(u64, u64, u64, Reply)>,
    /// What recovery found at start, for `status`.
    storage: wire::StorageStatus,
    /// Log throttles for undecodable control messages and batches with a wrong credential.
    warn_undecodable: Throttle,
    warn_credential: Throttle,
    warn_spoofed: Throttle,
    warn_spoofed_batch: Throttle,
    /// The daemon's key pair and the robots' MAC keys.
    keys: auth::Keys,
}

/// One change to a robot that takes effect once its journal record is durable.
struct Change {
    robot: String,
    /// The registration it belongs to (a robot removed and registered again is another).
    incarnation: u64,
    record: Arc<Vec<u8>>,
    kind: ChangeKind,
}

enum ChangeKind {
    /// A batch of `count` samples, its record's digest `digest`.
    Batch {
        client: u64,
        sequence: u64,
        count: usize,
        digest: u64,
    },
    /// A calibrated version (becomes current).
    Version(StoredVersion),
    /// A rollback to a version.
    Current(u32),
}

/// Which journal (and writer thread) a commit goes to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Lane {
    /// Measurement batches: `journal.log`.
    Batches = 0,
    /// Model versions and rollbacks: `models.log`.
    Models = 1,
}

/// Journal records of one drain pass (or one model change), to be made durable together.
struct SyncJob {
    gen: u64,
    records: Vec<Arc<Vec<u8>>>,
}

/// Every generation of `lane` up to `gen` is durable, or `error` says why not.
struct SyncDone {
    lane: usize,
    gen: u64,
    error: Option<String>,
}

/// The writer: takes every job queued (group commit across passes), appends their records to
/// the journal in order, syncs it once, and reports the highest generation covered. The event
/// loop keeps draining while a write and sync are in flight, so the kernel's copy into the page
/// cache runs on another core and one fsync is shared by every batch, of every robot, that
/// arrived meanwhile instead of stalling ingest.
fn writer(
    lane: usize,
    journal: (Arc<std::fs::File>, PathBuf),
    jobs: mpsc::Receiver<SyncJob>,
    out: mpsc::Sender<SyncDone>,
    icfg: Config,
    wake_name: ServiceName,
    fault_disk_full: Option<PathBuf>,
) {
    let (file, path) = journal;
    let wake = waker(&icfg, &wake_name);
    if lane == Lane::Models as usize {
        raise_priority("model writer");
    }
    while let Ok(first) = jobs.recv() {
        let mut gen = first.gen;
        let mut error = None;
        // Where this group starts: a group that fails is cut off whole, so that the journal
        // never holds a record that was answered as not stored.
        let start = file.metadata().map(|m| m.len());
        let mut job = Some(first);
        while let Some(j) = job.take().or_else(|| jobs.try_recv().ok()) {
            gen = gen.max(j.gen);
            if error.is_none() && fault_disk_full.as_ref().is_some_and(|f| f.exists()) {
                // The injected fault: part of a record reaches the file, then the disk is full.
                let part = j.records.first().map_or(&[][..], |r| &r[..r.len() / 2]);
                let _ = store::append(&file, &path, [part]);
                let e = std::io::Error::from_raw_os_error(28);
                tracing::error!(error = %e, "journal write failed (injected fault)");
                error = Some(format!("{}: {e}", path.display()));
            }
            if error.is_none() {
                if let Err(e) = store::append(&file, &path, j.records.iter().map(|r| r.as_slice()))
                {
                    tracing::error!(error = %e, "journal write failed");
                    error = Some(e.to_string());
                }
            }
        }
        if error.is_none() {
            if let Err(e) = store::sync_durable(&file, &path) {
                tracing::error!(file = %path.display(), error = %e, "journal sync failed");
                error = Some(format!("{}: {e}", path.display()));
            }
        }
        if error.is_some() {
            let cut = start
                .and_then(|len| file.set_len(len))
                .and_then(|()| store::sync_durable(&file, &path));
            if let Err(e) = cut {
                tracing::error!(file = %path.display(), error = %e, "could not cut a failed group off the journal");
            }
        }
        if out.send(SyncDone { lane, gen, error }).is_err() {
            return;
        }
        wake();
    }
}

/// Raises the calling thread's scheduling priority (nice -10) so that a calibration's solve and
/// its version's fsync are not queued behind the robot processes that stream batches on the
/// same cores. Needs `CAP_SYS_NICE` (or root); without it the thread keeps its priority and the
/// daemon says so once per thread at debug level.
fn raise_priority(what: &str) {
    #[cfg(target_os = "linux")]
    {
        unsafe extern "C" {
            fn setpriority(which: i32, who: u32, prio: i32) -> i32;
            fn gettid() -> i32;
        }
        const PRIO_PROCESS: i32 = 0;
        // SAFETY: both calls only read their integer arguments; `who` is this thread's id.
        let ok = unsafe { setpriority(PRIO_PROCESS, gettid() as u32, -10) } == 0;
        if !ok {
            tracing::debug!(
                thread = what,
                "could not raise the thread's priority (needs CAP_SYS_NICE)"
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = what;
}

/// A closure that wakes the event loop from another thread (its own node and notifier, since
/// iceoryx2 ports are not Send).
fn waker(icfg: &Config, wake_name: &ServiceName) -> impl Fn() {
    let notifier = NodeBuilder::new()
        .config(icfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .ok()
        .and_then(|n| {
            let ev = open_wake(&n, wake_name).ok()?;
            let nt = ev.notifier_builder().create().ok()?;
            Some((n, ev, nt))
        });
    if notifier.is_none() {
        tracing::warn!(
            "a daemon thread has no wake-up notifier; its results wait for the next tick"
        );
    }
    move || {
        if let Some((_, _, n)) = &notifier {
            let _ = n.notify();
        }
    }
}

/// Runs the daemon until `shutdown` is set or the process gets SIGINT/SIGTERM. On the way out
/// it stops accepting, lets running solves finish, flushes and drops its ports.
pub fn run(cfg: DaemonConfig, shutdown: Arc<AtomicBool>) -> Result<(), DaemonError> {
    let icfg = cfg.namespace.config().map_err(DaemonError::Ipc)?;
    let root = cfg.namespace.root_path();
    {
        let mut b = std::fs::DirBuilder::new();
        b.recursive(true);
        #[cfg(unix)]
        std::os::unix::fs::DirBuilderExt::mode(&mut b, 0o700);
        b.create(&root)
            .map_err(|e| DaemonError::Ipc(format!("{}: {e}", root.display())))?;
    }
    // The namespace's runtime directory must be this user's alone: another user who could write
    // there could break or impersonate the daemon. (The directory above it may be shared, such
    // as `/tmp` given as $POE_CALIB_RUNTIME_DIR, and is left as it is.)
    store::check_own_dir(&root, "namespace's runtime directory")?;
    let _namespace_lock = lock_namespace(&cfg)?;
    // A damaged or foreign iceoryx2 segment is named, not trusted (nor waited on for ever).
    cfg.namespace
        .check_segments(Duration::from_millis(500))
        .map_err(DaemonError::Ipc)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("poe-calib-daemon").map_err(ipc("node name"))?)
        .config(&icfg)
        .create::<ipc::Service>()
        .map_err(|e| {
            DaemonError::Ipc(format!(
                "node: {e:?}; if a segment of namespace {:?} in /dev/shm was damaged, stop its \
                 processes and remove its files (/dev/shm/{}*)",
                cfg.namespace.name(),
                cfg.namespace.prefix()
            ))
        })?;
    for f in cfg.namespace.close_segments() {
        tracing::info!(file = %f.display(), "iceoryx2 segment closed to other users (0600)");
    }
    let cleaned = node.try_cleanup_dead_nodes();
    let opened = std::time::Instant::now();
    if let Some(ledger) = &cfg.fault_power_loss_ledger {
        store::set_power_loss_ledger(ledger.clone());
    }
    let (store, recovery) = Store::open(&cfg.data_dir, cfg.max_versions)?;
    // An older daemon's registry held the robots' credentials: from now on only their verifiers
    // are on disk.
    if store.migrate_registry()? {
        tracing::info!("registry migrated: the robots' credentials replaced by their verifiers");
    }
    let keys = auth::Keys::load(&cfg.data_dir)?;
    tracing::info!(
        data_dir = %cfg.data_dir.display(),
        robots = recovery.robots,
        samples = recovery.samples,
        ms = opened.elapsed().as_millis() as u64,
        skipped_records = recovery.skipped,
        compacted = ?recovery.compacted,
        cut_bytes = recovery.cut_bytes,
        corrupt_records = recovery.corrupt_records,
        quarantined_bytes = recovery.quarantined_bytes,
        dead_nodes_cleaned = cleaned.cleanups,
        "store recovered"
    );
    let storage = wire::StorageStatus {
        corrupt_records: recovery.corrupt_records as u64,
        quarantined_bytes: recovery.quarantined_bytes,
        cut_bytes: recovery.cut_bytes,
        registry_fallback: recovery.registry_fallback.clone(),
        orphaned_records: recovery.orphaned,
        compacted: recovery.compacted,
    };

    let control_name = services::name(wire::CONTROL_SERVICE)?;
    let control = open_control(&node, &control_name)?;
    let control_sub = control
        .subscriber_builder()
        .buffer_size(wire::CONTROL_BUFFER)
        .create()
        .map_err(ipc("control subscriber"))?;
    let wake = open_wake(&node, &control_name)?;
    let listener = wake
        .listener_builder()
        .create()
        .map_err(ipc("wake listener"))?;

    // Solver threads: each owns its own node and notifier (iceoryx2 ports are not Send).
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let job_rx = Arc::new(Mutex::new(job_rx));
    let (msg_tx, msg_rx) = mpsc::channel::<WorkerMsg>();
    let mut workers = Vec::new();
    for k in 0..cfg.solver_threads.max(1) {
        let (job_rx, msg_tx, icfg, name) =
            (job_rx.clone(), msg_tx.clone(), icfg.clone(), control_name);
        workers.push(
            std::thread::Builder::new()
                .name(format!("solver-{k}"))
                .spawn(move || worker(job_rx, msg_tx, icfg, name))
                .map_err(|e| DaemonError::Ipc(format!("solver thread: {e}")))?,
        );
    }
    drop(msg_tx);
    let (synced_tx, synced_rx) = mpsc::channel::<SyncDone>();
    let mut syncs = Vec::new();
    let mut sync_threads = Vec::new();
    for (lane, name, file) in [
        (Lane::Batches, "writer", store.journal()),
        (Lane::Models, "model-writer", store.models()),
    ] {
        let (tx, rx) = mpsc::channel::<SyncJob>();
        let (icfg, done) = (icfg.clone(), synced_tx.clone());
        let fault = cfg.fault_disk_full.clone();
        syncs.push(tx);
        sync_threads.push(
            std::thread::Builder::new()
                .name(name.into())
                .spawn(move || writer(lane as usize, file, rx, done, icfg, control_name, fault))
                .map_err(|e| DaemonError::Ipc(format!("{name} thread: {e}")))?,
        );
    }
    drop(synced_tx);
    let syncs: [mpsc::Sender<SyncJob>; 2] = syncs.try_into().expect("two lanes");

    let mut d = Daemon {
        cfg,
        node,
        control,
        store,
        clients: HashMap::new(),
        order: VecDeque::new(),
        solving: HashMap::new(),
        rejected: HashMap::new(),
        jobs: Some(job_tx),
        shutting_down: false,
        syncs,
        synced: synced_rx,
        next_gen: [1, 1],
        pending_acks: [VecDeque::new(), VecDeque::new()],
        staged: [VecDeque::new(), VecDeque::new()],
        late_acks: Vec::new(),
        storage,
        warn_undecodable: Throttle::default(),
        warn_credential: Throttle::default(),
        warn_spoofed: Throttle::default(),
        warn_spoofed_batch: Throttle::default(),
        keys,
    };
    tracing::info!(namespace = d.cfg.namespace.name(), "serving");
    let mut last_sweep = Instant::now();
    let mut last_full_sweep = Instant::now();
    loop {
        if shutdown.load(Ordering::Relaxed) || d.node.wait(Duration::ZERO).is_err() {
            break;
        }
        let _ = listener.try_wait(|_| {});
        let mut busy = d.drain_control(&control_sub);
        busy |= d.drain_requests();
        busy |= d.drain_batches(&control_sub, &msg_rx);
        busy |= d.drain_workers(&msg_rx);
        busy |= d.release_acks();
        if last_sweep.elapsed() >= Duration::from_millis(d.cfg.sweep_interval_ms) {
            let full =
                last_full_sweep.elapsed() >= Duration::from_millis(10 * d.cfg.sweep_interval_ms);
            d.sweep(full);
            if full {
                last_full_sweep = Instant::now();
            }
            last_sweep = Instant::now();
        }
        if !busy {
            // Idle: sleep until a wake-up, or until housekeeping is due.
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(d.cfg.sweep_interval_ms));
        }
    }

    // Shutdown: stop accepting, finish running solves, flush, drop ports.
    tracing::info!("shutting down");
    d.shutting_down = true;
    d.jobs = None;
    for (_, s) in d.solving.iter_mut() {
        s.queued = None;
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    while d.solving.values().any(|s| s.running.is_some()) && Instant::now() < deadline {
        match msg_rx.recv_timeout(Duration::from_millis(100)) {
            Ok(m) => d.handle_worker(m),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    // Answer what is already written once it is durable, then sync everything once more.
    let deadline = Instant::now() + Duration::from_secs(10);
    while (d.pending_acks.iter().any(|q| !q.is_empty()) || !d.late_acks.is_empty())
        && Instant::now() < deadline
    {
        if !d.release_acks() {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    if let Err(e) = d.store.sync() {
        tracing::error!(error = %e, "final sync failed");
    }
    drop(d);
    for t in sync_threads {
        let _ = t.join();
    }
    for w in workers {
        let _ = w.join();
    }
    tracing::info!("stopped");
    Ok(())
}

/// Asks a daemon running in this process (started with `shutdown`) to stop: sets the flag and
/// wakes its loop, which otherwise notices only at its next housekeeping tick.
pub fn stop(namespace: &Namespace, shutdown: &AtomicBool) {
    shutdown.store(true, Ordering::SeqCst);
    if let Ok(cfg) = namespace.config() {
        if let Ok(name) = services::name(wire::CONTROL_SERVICE) {
            let wake = waker(&cfg, &name);
            wake();
        }
    }
}

impl From<String> for DaemonError {
    fn from(e: String) -> Self {
        DaemonError::Ipc(e)
    }
}

fn worker(
    jobs: Arc<Mutex<mpsc::Receiver<Job>>>,
    out: mpsc::Sender<WorkerMsg>,
    icfg: Config,
    wake_name: ServiceName,
) {
    let wake = waker(&icfg, &wake_name);
    raise_priority("solver");
    loop {
        let job = match jobs.lock().map(|rx| rx.recv()) {
            Ok(Ok(job)) => job,
            _ => return,
        };
        let data = MeasurementSet {
            robot: job.robot.clone(),
            n_joints: job.nominal.dof(),
            sigma: None,
            samples: job.samples.decode(),
            ..Default::default()
        };
        let samples = data.samples.len() as u64;
        let mut last = Instant::now() - Duration::from_secs(1);
        let result = calibrate_with_progress(&job.nominal, &data, &job.options, &mut |it| {
            let _ = out.send(WorkerMsg::Progress {
                robot: job.robot.clone(),
                iteration: it.iteration as u32,
                cost: it.cost,
            });
            // Wake the loop at most every 20 ms for progress: it forwards in batches.
            if last.elapsed() > Duration::from_millis(20) {
                wake();
                last = Instant::now();
            }
        })
        .map_err(|e| e.to_string())
        .and_then(|mut cal| {
            if let Some(k) = job.cv {
                cal.report.cross_validation = Some(
                    cross_validate(&job.nominal, &data, &job.options, k)
                        .map_err(|e| format!("cross-validation: {e}"))?,
                );
            }
            let cmds = Commands {
                plan: format!(
                    "poe-calib model --robot {r} --version 0 --out nominal.json && poe-calib plan --model nominal.json --out more-poses.json",
                    r = job.robot
                ),
                rerun: format!("poe-calib calibrate --robot {}", job.robot),
                unit: job.nominal.length_unit.clone(),
            };
            cal.report.verdict = Some(verdict(&cal.report, &data, &cmds));
            Ok(cal)
        });
        let _ = out.send(WorkerMsg::Done {
            robot: job.robot,
            samples,
            result: Box::new(result),
        });
        wake();
    }
}

/// The solver options of a request for a robot with nominal `model`, and its cross-validation
/// folds.
fn solve_options(
    o: &CalibrateOptions,
    model: &PoeModel,
) -> Result<(SolveOptions, Option<usize>), String> {
    let mut s = SolveOptions::default();
    match o.method.as_deref() {
        None | Some("lm") => s.method = Method::Lm,
        Some("gn") => s.method = Method::Gn,
        Some(m) => return Err(format!("options.method: {m:?} is not \"lm\" or \"gn\"")),
    }
    match o.residual.as_deref() {
        None | Some("tool") => s.residual = ResidualKind::Tool,
        Some("spatial") => s.residual = ResidualKind::Spatial,
        Some(r) => {
            return Err(format!(
                "options.residual: {r:?} is not \"tool\" or \"spatial\""
            ))
        }
    }
    if let Some(sg) = o.sigma {
        sg.check().map_err(|e| format!("options.{e}"))?;
        s.sigma = Some(sg);
    }
    s.estimate_offsets = o.estimate_offsets;
    match o.base.as_deref() {
        None | Some("given") => s.base = BaseMode::Given,
        Some("estimate") => s.base = BaseMode::Estimate,
        Some(b) => {
            return Err(format!(
                "options.base: {b:?} is not \"given\" or \"estimate\""
            ))
        }
    }
    if let Some(m) = o.max_iterations {
        if m == 0 || m > 10_000 {
            return Err(format!("options.max_iterations: {m} is not in 1..=10000"));
        }
        s.max_iterations = m as usize;
    }
    if o.fix.len() + o.free.len() > 64 {
        return Err("options.fix/free: at most 64 groups".into());
    }
    let level = o
        .level
        .as_deref()
        .map(str::parse::<Level>)
        .transpose()
        .map_err(|e| format!("options.level: {e}"))?;
    Steering {
        level,
        fix: o.fix.clone(),
        free: o.free.clone(),
    }
    .apply(&mut s, model)
    .map_err(|e| format!("options.fix/free: {e}"))?;
    s.prior = o
        .prior
        .as_deref()
        .map(str::parse::<Prior>)
        .transpose()
        .map_err(|e| format!("options.prior: {e}"))?;
    if let Some(l) = &o.loss {
        s.loss = l
            .parse::<Loss>()
            .map_err(|e| format!("options.loss: {e}"))?;
    }
    s.exclude_outliers = o.exclude_outliers;
    let cv = match o.cv {
        None => None,
        Some(k @ 2..=20) => Some(k as usize),
        Some(k) => return Err(format!("options.cv: {k} is not in 2..=20")),
    };
    Ok((s, cv))
}

impl Daemon {
    fn reply(&mut self, client: u64, request: u64, body: Reply) {
        let Some(c) = self.clients.get(&client) else {
            return;
        };
        let msg = ReplyEnvelope {
            version: PROTOCOL_VERSION,
            request,
            body,
        };
        let bytes = match codec::encode(&msg) {
            Ok(b) => b,
            Err(e) => {
                // Too large for the protocol: the client gets an error instead of silence.
                tracing::error!(error = %e, "reply does not encode");
                let fallback = ReplyEnvelope {
                    version: PROTOCOL_VERSION,
                    request,
                    body: Reply::Error {
                        code: ErrorCode::Limit,
                        message: format!("the reply is too large for the protocol: {e}"),
                    },
                };
                match codec::encode(&fallback) {
                    Ok(b) => b,
                    Err(_) => return,
                }
            }
        };
        let sent = c
            .reply
            .loan_slice_uninit(bytes.len())
            .map(|s| s.write_from_slice(&bytes))
            .map_err(|e| format!("{e:?}"))
            .and_then(|s| s.send().map_err(|e| format!("{e:?}")));
        match sent {
            Ok(_) => {
                let _ = c.reply_notifier.notify();
            }
            Err(e) => {
                tracing::warn!(client = format!("{client:016x}"), error = %e, "reply not sent")
            }
        }
    }

    fn error(&mut self, client: u64, request: u64, code: ErrorCode, message: String) {
        tracing::debug!(?code, %message, "request failed");
        self.reply(client, request, Reply::Error { code, message });
    }

    fn drain_control(&mut self, sub: &Subscriber<ipc::Service, [u8], ()>) -> bool {
        let mut any = false;
        // Bounded per pass so that a flood of control messages cannot starve batches.
        for _ in 0..256 {
            let sample = match sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "control receive failed");
                    break;
                }
            };
            any = true;
            let sender = sample.header().publisher_id();
            let env: Envelope = match codec::decode(sample.payload()) {
                Ok(e) => e,
                Err(e) => {
                    // No trustworthy sender to answer: log (throttled) and go on.
                    if let Some(more) = self.warn_undecodable.admit(Instant::now()) {
                        tracing::warn!(
                            error = %e,
                            bytes = sample.payload().len(),
                            suppressed_since_last = more,
                            "undecodable control message dropped"
                        );
                    }
                    continue;
                }
            };
            drop(sample);
            // The shared service carries only Hello (and, from an older client, anything, which
            // the version check answers); every other request comes on the client's own
            // request service.
            if env.version == PROTOCOL_VERSION && !matches!(env.body, Request::Hello { .. }) {
                if let Some(more) = self.warn_undecodable.admit(Instant::now()) {
                    tracing::warn!(
                        client = format!("{:016x}", env.client),
                        suppressed_since_last = more,
                        "a request other than Hello on the shared control service dropped"
                    );
                }
                continue;
            }
            self.handle_request(env, sender);
        }
        any
    }

    /// One round-robin pass over the clients' own request services, at most
    /// `REQUEST_BUDGET` requests each: a flooding client fills only its own queue and gets only
    /// its share of a pass.
    fn drain_requests(&mut self) -> bool {
        const REQUEST_BUDGET: usize = 32;
        let mut any = false;
        let ids: Vec<u64> = self.order.iter().copied().collect();
        for id in ids {
            for _ in 0..REQUEST_BUDGET {
                let Some(c) = self.clients.get_mut(&id) else {
                    break;
                };
                let sample = match c.requests.receive() {
                    Ok(Some(s)) => s,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(client = format!("{id:016x}"), error = ?e, "request receive failed");
                        break;
                    }
                };
                any = true;
                let from = sample.header().publisher_id();
                let hello_port = c.sender;
                // Another process may open this service (its name holds the client id): only a
                // publisher of the node that said Hello speaks for the client.
                let theirs = of_hello_node(&mut c.request_port, c.node, from, |f| {
                    c.request_svc.dynamic_config().list_publishers(f)
                });
                let decoded = codec::decode::<Envelope>(sample.payload());
                drop(sample);
                let env = match decoded {
                    Ok(e)
                        if theirs && e.client == id && !matches!(e.body, Request::Hello { .. }) =>
                    {
                        e
                    }
                    Ok(_) if !theirs => {
                        if let Some(more) = self.warn_spoofed.admit(Instant::now()) {
                            tracing::warn!(
                                client = format!("{id:016x}"),
                                suppressed_since_last = more,
                                "a request for a client from another process dropped"
                            );
                        }
                        continue;
                    }
                    Ok(_) => {
                        tracing::debug!(
                            client = format!("{id:016x}"),
                            "a Hello, or another client's id, on a client's request service dropped"
                        );
                        continue;
                    }
                    Err(e) => {
                        if let Some(more) = self.warn_undecodable.admit(Instant::now()) {
                            tracing::warn!(
                                client = format!("{id:016x}"),
                                error = %e,
                                suppressed_since_last = more,
                                "undecodable request dropped"
                            );
                        }
                        continue;
                    }
                };
                self.handle_request(env, hello_port);
            }
        }
        any
    }

    fn handle_request(&mut self, env: Envelope, sender: iceoryx2::identifiers::UniquePublisherId) {
        let (client, request) = (env.client, env.request);
        if env.version != PROTOCOL_VERSION {
            self.error(
                client,
                request,
                ErrorCode::UnsupportedVersion,
                format!(
                    "protocol version {} is not supported (daemon speaks {PROTOCOL_VERSION})",
                    env.version
                ),
            );
            return;
        }
        if !matches!(env.body, Request::Hello { .. }) && !self.clients.contains_key(&client) {
            tracing::debug!(
                client = format!("{client:016x}"),
                "request from an unknown client dropped"
            );
            return;
        }
        // Only the port that said Hello acts for its client id: another process that writes the
        // id into an envelope (ids are in service names) is dropped, unanswered (an answer would
        // go to the real client).
        if self
            .clients
            .get(&client)
            .is_some_and(|c| c.sender != sender)
        {
            if let Some(more) = self.warn_spoofed.admit(Instant::now()) {
                tracing::warn!(
                    client = format!("{client:016x}"),
                    suppressed_since_last = more,
                    "a request for a client from another process dropped"
                );
            }
            return;
        }
        if !matches!(env.body, Request::Hello { .. }) {
            if let Some(c) = self.clients.get_mut(&client) {
                let now = Instant::now();
                if !c.limiter.take(now) {
                    if c.limiter.should_warn(now) {
                        let (dropped, rate, burst) =
                            (c.limiter.dropped, c.limiter.rate, c.limiter.burst);
                        tracing::warn!(
                            client = format!("{client:016x}"),
                            dropped,
                            "client over its request rate; dropping"
                        );
                        self.error(
                            client,
                            request,
                            ErrorCode::Limit,
                            format!(
                                "too many requests: at most {rate} a second per client (bursts of {burst}); \
                                 {dropped} dropped so far, this one among them"
                            ),
                        );
                    }
                    return;
                }
            }
        }
        if self.shutting_down {
            self.error(
                client,
                request,
                ErrorCode::ShuttingDown,
                "the daemon is shutting down".into(),
            );
            return;
        }
        // A change (calibrate, roll back, remove) must carry its tag; checked before anything
        // else about it, so a caller without the credential learns only whether the robot exists.
        if let Request::Calibrate { robot, .. }
        | Request::Rollback { robot, .. }
        | Request::Remove { robot, .. } = &env.body
        {
            if !self.authorised(client, request, robot, &env.body) {
                return;
            }
        }
        match env.body {
            Request::Hello { pid } => self.hello(client, request, pid, sender),
            Request::Goodbye => {
                self.clients.remove(&client);
                self.order.retain(|&c| c != client);
                tracing::info!(client = format!("{client:016x}"), "client left");
            }
            Request::Register {
                robot,
                model,
                verifier,
            } => self.register(client, request, robot, model, verifier),
            Request::Calibrate { robot, options, .. } => {
                self.calibrate(client, request, robot, options)
            }
            Request::GetModel { robot, version } => {
                let Some(r) = self.store.robots.get(&robot) else {
                    return self.unknown_robot(client, request, &robot);
                };
                let v = version.unwrap_or(r.current);
                match r.version(v) {
                    Some(sv) => {
                        let body = Reply::Model {
                            version: v,
                            model: sv.model.clone(),
                        };
                        self.reply(client, request, body)
                    }
                    None => self.error(
                        client,
                        request,
                        ErrorCode::UnknownVersion,
                        format!("robot {robot:?} has no version {v}"),
                    ),
                }
            }
            Request::History { robot } => match self.store.robots.get(&robot) {
                Some(r) => {
                    let versions = r.history();
                    self.reply(client, request, Reply::History { versions })
                }
                None => self.unknown_robot(client, request, &robot),
            },
            Request::Rollback { robot, version, .. } => {
                let Some(r) = self.store.robots.get_mut(&robot) else {
                    return self.unknown_robot(client, request, &robot);
                };
                let incarnation = r.incarnation();
                let Some(rec) = r.prepare_rollback(version) else {
                    return self.error(
                        client,
                        request,
                        ErrorCode::UnknownVersion,
                        format!("robot {robot:?} has no version {version}"),
                    );
                };
                // Takes effect, and is answered, once durable.
                let change = Change {
                    robot: robot.clone(),
                    incarnation,
                    record: Arc::new(rec),
                    kind: ChangeKind::Current(version),
                };
                self.commit(
                    Lane::Models,
                    vec![change],
                    vec![(client, request, Reply::Done)],
                );
            }
            Request::Remove { robot, .. } => {
                if self
                    .solving
                    .get(&robot)
                    .is_some_and(|s| s.running.is_some())
                {
                    return self.error(
                        client,
                        request,
                        ErrorCode::InvalidArgument,
                        format!("robot {robot:?} is being calibrated; remove it afterwards"),
                    );
                }
                match self.store.remove(&robot) {
                    Ok(true) => {
                        self.solving.remove(&robot);
                        self.keys.forget(&robot);
                        self.reply(client, request, Reply::Done)
                    }
                    Ok(false) => self.unknown_robot(client, request, &robot),
                    Err(e) => self.error(client, request, ErrorCode::Storage, e.to_string()),
                }
            }
            Request::Status => {
                let status = self.status();
                self.reply(client, request, Reply::Status(status))
            }
        }
    }

    /// Whether change request `body`, number `request` of `client`, carries the tag of the
    /// robot's key for this client's session, with a request id above the client's previous
    /// change's. If not, answers (unknown robot, unauthorised) and returns `false`; a change
    /// whose id is not above the last one is a replay (or a retransmission of a change already
    /// made) and is dropped unanswered, the first one's answer standing for it.
    fn authorised(&mut self, client: u64, request: u64, robot: &str, body: &Request) -> bool {
        let Some(r) = self.store.robots.get(robot) else {
            self.unknown_robot(client, request, robot);
            return false;
        };
        let Some(c) = self.clients.get_mut(&client) else {
            return false;
        };
        let authentic = self
            .keys
            .mac(robot, &r.verifier)
            .is_some_and(|k| k.verify_request(&c.session, client, request, body));
        if authentic {
            if request <= c.last_change {
                tracing::debug!(
                    client = format!("{client:016x}"),
                    robot,
                    request,
                    "a change whose request id is not above the client's last one: dropped"
                );
                return false;
            }
            c.last_change = request;
            c.authentic = true;
            return true;
        }
        tracing::warn!(
            client = format!("{client:016x}"),
            robot,
            "request refused: wrong credential"
        );
        self.rewelcome(client);
        let tag = body.tag().copied().unwrap_or_default();
        self.error(
            client,
            request,
            ErrorCode::Unauthorized,
            unauthorised_message(robot, &tag),
        );
        false
    }

    /// Sends a client that has not yet sent anything authentic in this session its `Welcome`
    /// again (at most once a second), ahead of the refusal that follows: a client whose
    /// `Welcome` from a restarted daemon was lost (its reply queue overflowed, or a link dropped
    /// it) signs with its old session, and would otherwise be refused for as long as it lives.
    /// The client library takes the new session from it and sends again what was refused.
    fn rewelcome(&mut self, client: u64) {
        let now = Instant::now();
        let Some(c) = self.clients.get_mut(&client) else {
            return;
        };
        if c.authentic
            || c.rewelcomed
                .is_some_and(|t| now - t < Duration::from_secs(1))
        {
            return;
        }
        c.rewelcomed = Some(now);
        let session = c.session;
        self.reply(
            client,
            0,
            Reply::Welcome {
                pid: std::process::id(),
                key: self.keys.public(),
                session,
            },
        );
    }

    fn unknown_robot(&mut self, client: u64, request: u64, robot: &str) {
        self.error(
            client,
            request,
            ErrorCode::UnknownRobot,
            format!("no robot named {robot:?} is registered"),
        );
    }

    fn status(&self) -> Status {
        let mut robots: Vec<RobotStatus> = self
            .store
            .robots
            .values()
            .map(|r| RobotStatus {
                name: r.name.clone(),
                samples: r.samples.len() as u64,
                max_samples: self.cfg.max_samples_per_robot as u64,
                model_version: r.current,
                solving: self
                    .solving
                    .get(&r.name)
                    .is_some_and(|s| s.running.is_some()),
                batches: r.batches,
                rejected: self.rejected.get(&r.name).copied().unwrap_or(0),
                damaged_records: r.damaged_records,
            })
            .collect();
        robots.sort_by(|a, b| a.name.cmp(&b.name));
        Status {
            protocol: PROTOCOL_VERSION,
            clients: self.clients.len() as u32,
            robots,
            storage: self.storage.clone(),
        }
    }

    fn hello(
        &mut self,
        client: u64,
        request: u64,
        pid: u32,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) {
        let fresh = !self.clients.contains_key(&client);
        if let Some(c) = self.clients.get_mut(&client) {
            c.pid = pid;
        } else {
            if self.clients.len() >= wire::MAX_CLIENTS {
                tracing::warn!(
                    client = format!("{client:016x}"),
                    "client refused: at MAX_CLIENTS"
                );
                return;
            }
            match self.open_client(client, pid, sender) {
                Ok(ports) => {
                    self.clients.insert(client, ports);
                    self.order.push_back(client);
                    tracing::info!(client = format!("{client:016x}"), pid, "client connected");
                }
                Err(e) => {
                    tracing::warn!(client = format!("{client:016x}"), error = %e, "client's services do not open");
                    return;
                }
            }
        }
        // Request 0 is a client re-attaching before a retransmission: nobody waits for an
        // answer, and answering every one would only crowd the client's reply queue. But a
        // client this daemon did not know (it restarted) gets its new session that way: its
        // tags must bind it.
        if request != 0 || fresh {
            let session = self.clients[&client].session;
            self.reply(
                client,
                request,
                Reply::Welcome {
                    pid: std::process::id(),
                    key: self.keys.public(),
                    session,
                },
            );
        }
    }

    fn open_client(
        &self,
        client: u64,
        pid: u32,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) -> Result<ClientPorts, DaemonError> {
        let batch_name = services::name(&wire::batch_service(client))?;
        let reply_name = services::name(&wire::reply_service(client))?;
        let request_name = services::name(&wire::request_service(client))?;
        let request_svc = open_request_service(&self.node, &request_name, false)?;
        let requests = request_svc
            .subscriber_builder()
            .buffer_size(wire::REQUEST_BUFFER)
            .create()
            .map_err(ipc("request subscriber"))?;
        // The node of the port that said Hello, from the control service's publishers.
        let node = node_in(|f| self.control.dynamic_config().list_publishers(f), sender);
        let batch_svc = open_batch_service(&self.node, &batch_name, false)?;
        let batch = batch_svc
            .subscriber_builder()
            .buffer_size(wire::BATCH_BUFFER)
            .create()
            .map_err(ipc("batch subscriber"))?;
        let reply_svc = open_reply_service(&self.node, &reply_name, false)?;
        let reply = reply_svc
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            // Never wait on a client (or on a link carrying its replies to another host).
            .backpressure_strategy(iceoryx2::prelude::BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc("reply publisher"))?;
        let reply_ev = open_reply_event(&self.node, &reply_name, false)?;
        let reply_notifier = reply_ev
            .notifier_builder()
            .create()
            .map_err(ipc("reply notifier"))?;
        Ok(ClientPorts {
            pid,
            sender,
            node,
            request_port: None,
            batch_port: None,
            batch,
            batch_svc,
            requests,
            request_svc,
            reply,
            reply_notifier,
            limiter: RequestLimiter::new(self.cfg.max_requests_per_s),
            session: wire::random_session(),
            last_change: 0,
            authentic: false,
            rewelcomed: None,
        })
    }

    fn register(
        &mut self,
        client: u64,
        request: u64,
        robot: String,
        model: String,
        verifier: wire::PublicKey,
    ) {
        if let Err(e) = wire::check_robot_name(&robot) {
            return self.error(client, request, ErrorCode::InvalidArgument, e);
        }
        // A low-order point (all zeros among them) would give a MAC key everyone knows.
        if verifier == Credential::NONE.verifier() || !self.keys.usable(&verifier) {
            return self.error(
                client,
                request,
                ErrorCode::InvalidArgument,
                format!(
                    "register {robot:?}: the verifier is not a usable public key (the credential must not be all zeros)"
                ),
            );
        }
        let nominal = match parse_model(&model, &format!("register {robot}: model")) {
            Ok(m) => m,
            Err(e) => return self.error(client, request, ErrorCode::InvalidModel, e.to_string()),
        };
        if let Some(r) = self.store.robots.get(&robot) {
            if r.verifier != verifier {
                // Checked before the model, so a caller without the credential learns nothing
                // of the robot but that it exists.
                return self.error(
                    client,
                    request,
                    ErrorCode::Unauthorized,
                    format!(
                        "robot {robot:?} is already registered by another process (its credential differs)"
                    ),
                );
            }
            if model_to_json(&r.nominal) == model_to_json(&nominal) {
                return self.reply(client, request, Reply::Done);
            }
            return self.error(
                client,
                request,
                ErrorCode::InvalidModel,
                format!(
                    "robot {robot:?} is registered with another nominal model; remove it first"
                ),
            );
        }
        if self.store.robots.len() >= self.cfg.max_robots {
            return self.error(
                client,
                request,
                ErrorCode::Limit,
                format!(
                    "the daemon holds its limit of {} robots",
                    self.cfg.max_robots
                ),
            );
        }
        match self.store.register(&robot, &nominal, verifier) {
            Ok(()) => {
                tracing::info!(robot = %robot, joints = nominal.dof(), "robot registered");
                self.reply(client, request, Reply::Done)
            }
            Err(e) => self.error(client, request, ErrorCode::Storage, e.to_string()),
        }
    }

    fn calibrate(&mut self, client: u64, request: u64, robot: String, options: CalibrateOptions) {
        if !self.store.robots.contains_key(&robot) {
            return self.unknown_robot(client, request, &robot);
        }
        if let Err(e) = solve_options(&options, &self.store.robots[&robot].nominal) {
            return self.error(client, request, ErrorCode::InvalidArgument, e);
        }
        let s = self.solving.entry(robot.clone()).or_default();
        if s.running.is_some() {
            // Coalesce: one queued slot per robot; later requests join it (and its options win).
            match &mut s.queued {
                Some((opts, waiters)) => {
                    *opts = options;
                    waiters.push((client, request));
                }
                None => s.queued = Some((options, vec![(client, request)])),
            }
            return;
        }
        self.start_solve(&robot, options, vec![(client, request)]);
    }

    fn start_solve(&mut self, robot: &str, options: CalibrateOptions, waiters: Waiters) {
        let r = &self.store.robots[robot];
        let (options, cv) = solve_options(&options, &r.nominal).expect("checked on arrival");
        let job = Job {
            robot: robot.to_string(),
            nominal: r.nominal.clone(),
            samples: r.samples.clone(),
            options,
            cv,
        };
        let sent = self.jobs.as_ref().is_some_and(|tx| tx.send(job).is_ok());
        if !sent {
            for (c, q) in waiters {
                self.error(
                    c,
                    q,
                    ErrorCode::ShuttingDown,
                    "the daemon is shutting down".into(),
                );
            }
            return;
        }
        tracing::info!(robot, samples = r.samples.len(), "calibration started");
        self.solving.entry(robot.to_string()).or_default().running = Some(waiters);
    }

    fn drain_workers(&mut self, rx: &mpsc::Receiver<WorkerMsg>) -> bool {
        let mut any = false;
        while let Ok(m) = rx.try_recv() {
            any = true;
            self.handle_worker(m);
        }
        any
    }

    fn handle_worker(&mut self, m: WorkerMsg) {
        match m {
            WorkerMsg::Progress {
                robot,
                iteration,
                cost,
            } => {
                let waiters = self
                    .solving
                    .get(&robot)
                    .and_then(|s| s.running.clone())
                    .unwrap_or_default();
                for (c, q) in waiters {
                    self.reply(c, q, Reply::Progress { iteration, cost });
                }
            }
            WorkerMsg::Done {
                robot,
                samples,
                result,
            } => {
                let (waiters, queued) = match self.solving.get_mut(&robot) {
                    Some(s) => (s.running.take().unwrap_or_default(), s.queued.take()),
                    None => (Vec::new(), None),
                };
                match (*result, self.store.robots.get_mut(&robot)) {
                    (Ok(mut cal), Some(r)) => {
                        // Named as `poe-calib solve` names its output.
                        if !cal.model.name.ends_with("-calibrated") {
                            cal.model.name = format!("{}-calibrated", r.nominal.name);
                        }
                        let report = serde_json::to_string(&cal.report).expect("report serialises");
                        let rms = Some(cal.report.after.position_rms);
                        let (stored, rec) = r.prepare_version(&cal.model, &report, samples, rms);
                        let version = stored.version;
                        let change = Change {
                            robot: robot.clone(),
                            incarnation: r.incarnation(),
                            record: Arc::new(rec),
                            kind: ChangeKind::Version(stored),
                        };
                        tracing::info!(robot = %robot, version, samples, "calibration done; storing it");
                        let body = Reply::Calibrated {
                            version,
                            model: model_to_json(&cal.model),
                            report,
                        };
                        // In the history, and answered, once durable (one group commit).
                        let replies = waiters
                            .into_iter()
                            .map(|(c, q)| (c, q, body.clone()))
                            .collect();
                        self.commit(Lane::Models, vec![change], replies);
                    }
                    (result, _) => {
                        let (code, msg) = match result {
                            Err(e) => (ErrorCode::CalibrationFailed, e),
                            Ok(_) => (
                                ErrorCode::UnknownRobot,
                                format!("robot {robot:?} was removed"),
                            ),
                        };
                        for (c, q) in waiters {
                            self.error(c, q, code, msg.clone());
                        }
                    }
                }
                if let Some((opts, w)) = queued {
                    if self.store.robots.contains_key(&robot) && !self.shutting_down {
                        self.start_solve(&robot, opts, w);
                    }
                }
            }
        }
    }

    /// One round-robin pass over the clients' batch services with a per-client budget; the
    /// batches taken are appended, each touched robot is synced once, then all are answered.
    fn drain_batches(
        &mut self,
        control: &Subscriber<ipc::Service, [u8], ()>,
        workers: &mpsc::Receiver<WorkerMsg>,
    ) -> bool {
        let mut answers: Vec<(u64, Reply)> = Vec::new();
        let mut touched: Vec<Change> = Vec::new();
        let mut any = false;
        let ids: Vec<u64> = self.order.iter().copied().collect();
        for (k, id) in ids.into_iter().enumerate() {
            // Requests, solver results and durable acknowledgements do not wait for a whole
            // pass over every client's batches.
            if k > 0 {
                self.drain_control(control);
                // Every client's request queue is looked at once per eight batch clients, not
                // after each (that made a pass over n clients n^2 empty receives: a tenth of
                // ingest at 32 robots).
                if k % 8 == 0 {
                    self.drain_requests();
                }
                self.drain_workers(workers);
                self.release_acks();
            }
            for _ in 0..self.cfg.batch_budget {
                let Some(c) = self.clients.get_mut(&id) else {
                    break;
                };
                let sample = match c.batch.receive() {
                    Ok(Some(s)) => s,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(client = format!("{id:016x}"), error = ?e, "batch receive failed");
                        break;
                    }
                };
                any = true;
                // Only the node that said Hello publishes the client's batches: another process
                // that opens the service (its name holds the client id) and replays a batch it
                // recorded is dropped, unanswered (its tag would hold: it is the client's).
                let from = sample.header().publisher_id();
                if !of_hello_node(&mut c.batch_port, c.node, from, |f| {
                    c.batch_svc.dynamic_config().list_publishers(f)
                }) {
                    drop(sample);
                    if let Some(more) = self.warn_spoofed_batch.admit(Instant::now()) {
                        tracing::warn!(
                            client = format!("{id:016x}"),
                            suppressed_since_last = more,
                            "a batch for a client from another process dropped"
                        );
                    }
                    continue;
                }
                let header = *sample.user_header();
                let (reply, pending) = self.ingest(id, &header, sample.payload(), &mut touched);
                drop(sample);
                match &reply {
                    Reply::BatchRejected {
                        code: ErrorCode::Unauthorized,
                        ..
                    } => self.rewelcome(id),
                    Reply::BatchAck { .. } => {
                        if let Some(c) = self.clients.get_mut(&id) {
                            c.authentic = true;
                        }
                    }
                    _ => {}
                }
                match pending {
                    // A retransmission of a batch still being written: answered with that
                    // write (acknowledged if it succeeds, rejected if it fails).
                    Some(gen) => self.late_acks.push((gen, id, 0, reply)),
                    None => answers.push((id, reply)),
                }
            }
        }
        // Durable before acknowledged: the pass's logs go to the syncer as one generation, and
        // its acknowledgements wait for it (rejections need no durability and go now).
        if !answers.is_empty() {
            let mut waiting = Vec::new();
            for (id, reply) in answers {
                if matches!(reply, Reply::BatchAck { .. }) {
                    waiting.push((id, 0, reply));
                } else {
                    self.reply(id, 0, reply);
                }
            }
            if !waiting.is_empty() {
                self.commit(Lane::Batches, touched, waiting);
            }
        }
        // Rotate so that the next pass starts with another client.
        if let Some(first) = self.order.pop_front() {
            self.order.push_back(first);
        }
        any
    }

    /// Hands journal records to a lane's writer as one generation; `replies` are sent once it
    /// is durable.
    fn commit(&mut self, lane: Lane, changes: Vec<Change>, replies: Vec<(u64, u64, Reply)>) {
        let l = lane as usize;
        let gen = self.next_gen[l];
        self.next_gen[l] += 1;
        for (c, q, r) in replies {
            self.pending_acks[l].push_back((gen, c, q, r));
        }
        let records = changes.iter().map(|c| c.record.clone()).collect();
        self.staged[l].extend(changes.into_iter().map(|c| (gen, c)));
        if self.syncs[l].send(SyncJob { gen, records }).is_err() {
            tracing::error!(?lane, "a writer is gone; nothing more can be made durable");
        }
    }

    /// Sends the replies whose generation a writer reported durable.
    fn release_acks(&mut self) -> bool {
        let mut any = false;
        while let Ok(done) = self.synced.try_recv() {
            any = true;
            // The changes first, so that every reply released below sees them.
            while self.staged[done.lane]
                .front()
                .is_some_and(|(g, _)| *g <= done.gen)
            {
                let (_, change) = self.staged[done.lane].pop_front().expect("front exists");
                self.settle(change, done.error.is_none());
            }
            let mut ready = Vec::new();
            while self.pending_acks[done.lane]
                .front()
                .is_some_and(|(g, ..)| *g <= done.gen)
            {
                ready.push(
                    self.pending_acks[done.lane]
                        .pop_front()
                        .expect("front exists"),
                );
            }
            // Retransmissions answered with an earlier write are queued out of order.
            if done.lane == Lane::Batches as usize && !self.late_acks.is_empty() {
                let (now, later) = std::mem::take(&mut self.late_acks)
                    .into_iter()
                    .partition(|(g, ..)| *g <= done.gen);
                self.late_acks = later;
                ready.extend(now);
            }
            for (_, id, request, reply) in ready {
                let reply = match (&done.error, reply) {
                    (Some(e), Reply::BatchAck { sequence, .. }) => Reply::BatchRejected {
                        sequence,
                        code: ErrorCode::Storage,
                        message: format!(
                            "batch {sequence}: not stored, the journal write failed ({e}); \
                             nothing of the batch was stored: send it again later"
                        ),
                    },
                    (Some(e), Reply::Done | Reply::Calibrated { .. }) => Reply::Error {
                        code: ErrorCode::Storage,
                        message: format!(
                            "not stored, the model journal write failed ({e}); nothing was changed"
                        ),
                    },
                    (_, r) => r,
                };
                self.reply(id, request, reply);
            }
        }
        any
    }

    /// Applies a change whose record is durable (`ok`), or drops it.
    fn settle(&mut self, change: Change, ok: bool) {
        let Some(r) = self
            .store
            .robots
            .get_mut(&change.robot)
            .filter(|r| r.incarnation() == change.incarnation)
        else {
            return; // removed meanwhile
        };
        match change.kind {
            ChangeKind::Batch {
                client,
                sequence,
                count,
                digest,
            } => {
                if ok {
                    r.commit_batch_digest(client, sequence, &change.record, count, digest);
                } else {
                    r.abandon_batch(client, sequence, count);
                    r.abandon_digest(digest);
                }
            }
            ChangeKind::Version(v) if ok => r.commit_version(v),
            ChangeKind::Version(v) => r.abandon_version(&v),
            ChangeKind::Current(v) if ok => r.commit_current(v),
            ChangeKind::Current(_) => {}
        }
    }

    fn ingest(
        &mut self,
        client: u64,
        h: &BatchHeader,
        records: &[SampleRecord],
        touched: &mut Vec<Change>,
    ) -> (Reply, Option<u64>) {
        let sequence = h.sequence;
        let reject = |code, message: String| Reply::BatchRejected {
            sequence,
            code,
            message,
        };
        let gen = self.next_gen[Lane::Batches as usize];
        if h.version != PROTOCOL_VERSION {
            return (
                reject(
                    ErrorCode::UnsupportedVersion,
                    format!(
                        "batch {sequence}: protocol version {} (daemon speaks {PROTOCOL_VERSION})",
                        h.version
                    ),
                ),
                None,
            );
        }
        if h.flags & !wire::FLAG_REPEAT != 0 || h.reserved != 0 {
            return (
                reject(
                    ErrorCode::Malformed,
                    format!(
                        "batch {sequence}: header flags {:#x} / reserved {:#x} must be 0",
                        h.flags, h.reserved
                    ),
                ),
                None,
            );
        }
        let robot = match h.robot() {
            Ok(r) => r.to_string(),
            Err(e) => {
                return (
                    reject(ErrorCode::Malformed, format!("batch {sequence}: {e}")),
                    None,
                )
            }
        };
        if h.count as usize != records.len()
            || records.is_empty()
            || records.len() > wire::MAX_BATCH_SAMPLES
        {
            return (
                reject(
                    ErrorCode::Malformed,
                    format!(
                        "batch {sequence}: header count {} but {} records (1 to {})",
                        h.count,
                        records.len(),
                        wire::MAX_BATCH_SAMPLES
                    ),
                ),
                None,
            );
        }
        let max = self.cfg.max_samples_per_robot;
        let Some(r) = self.store.robots.get_mut(&robot) else {
            return (
                reject(
                    ErrorCode::UnknownRobot,
                    format!("batch {sequence}: no robot named {robot:?} is registered"),
                ),
                None,
            );
        };
        let mut count_reject = |code, message| {
            *self.rejected.entry(robot.clone()).or_default() += 1;
            (reject(code, message), None)
        };
        // The tag, under the robot's key for this client's session, covers the whole header and
        // every record: a batch recorded for another client or session, or changed, fails it.
        // Its content digest is that of the journal record the batch would be stored as, made
        // here once and used again for deduplication and the commit.
        let record = store::batch_record(
            r.incarnation(),
            client,
            sequence,
            h.n_joints as usize,
            records,
        );
        let digest = store::record_digest(&record);
        let authentic = self.clients.get(&client).is_some_and(|c| {
            self.keys
                .mac(&robot, &r.verifier)
                .is_some_and(|k| k.verify_batch_digest(&c.session, client, h, digest))
        });
        if !authentic {
            if let Some(more) = self.warn_credential.admit(Instant::now()) {
                tracing::warn!(
                    client = format!("{client:016x}"),
                    robot = %robot,
                    suppressed_since_last = more,
                    "batch refused: wrong credential"
                );
            }
            return count_reject(
                ErrorCode::Unauthorized,
                format!("batch {sequence}: {}", unauthorised_message(&robot, &h.tag)),
            );
        }
        if h.n_joints as usize != r.nominal.dof() {
            return count_reject(
                ErrorCode::JointCount,
                format!(
                    "batch {sequence}: samples have {} joints but robot {robot:?} has {}",
                    h.n_joints,
                    r.nominal.dof()
                ),
            );
        }
        // A retransmission: stored already (acknowledged now), or still being written
        // (answered with that write).
        let total = (r.samples.len() + r.pending_samples) as u64;
        let duplicate = Reply::BatchAck {
            sequence,
            stored: h.count,
            total,
            duplicate: true,
        };
        match r.seen(client, sequence) {
            _ if sequence == 0 => {
                return count_reject(
                    ErrorCode::InvalidSequence,
                    "batch 0: sequences start at 1; nothing of the batch was stored".into(),
                )
            }
            Seen::Stored => return (duplicate, None),
            Seen::Unknown => {
                return count_reject(
                    ErrorCode::InvalidSequence,
                    format!(
                        "batch {sequence}: more than {} below the highest sequence this client stored for robot {robot:?}, \
                         so it cannot be told from a retransmission; nothing of the batch was stored",
                        store::DEDUP_WINDOW
                    ),
                )
            }
            Seen::New => {}
        }
        if let Some(g) = r.pending_gen(client, sequence) {
            return (duplicate, Some(g));
        }
        // Every record is checked before any is stored (the decoded samples are not kept: the
        // store holds the compact records).
        for (i, rec) in records.iter().enumerate() {
            match rec.to_sample(i, r.nominal.dof()) {
                Ok(_) => {}
                Err(e) => {
                    return count_reject(
                        ErrorCode::InvalidSample,
                        format!("batch {sequence}: {e}; nothing of the batch was stored"),
                    )
                }
            }
        }
        let held = r.samples.len() + r.pending_samples;
        if held + records.len() > max {
            return count_reject(
                ErrorCode::StoreFull,
                format!(
                    "batch {sequence}: robot {robot:?} holds {held} samples and its bound is {max}; nothing of the batch was stored",
                ),
            );
        }
        let incarnation = r.incarnation();
        let allow_repeat = h.flags & wire::FLAG_REPEAT != 0;
        let record = match r.stage_unique_record(
            client,
            sequence,
            record,
            digest,
            records.len(),
            gen,
            allow_repeat,
        ) {
            Some(store::Staged::New(rec)) => rec,
            // The same samples are stored already (a retried push, the same file again, from
            // any process): answered as a duplicate once that copy is durable.
            Some(store::Staged::Held(g)) => return (duplicate, g),
            None => unreachable!("stored and pending batches were answered above"),
        };
        touched.push(Change {
            robot,
            incarnation,
            record: Arc::new(record),
            kind: ChangeKind::Batch {
                client,
                sequence,
                count: records.len(),
                digest,
            },
        });
        (
            Reply::BatchAck {
                sequence,
                stored: h.count,
                total: total + records.len() as u64,
                duplicate: false,
            },
            None,
        )
    }

    /// Housekeeping: forget clients whose process is gone, and clean dead iceoryx2 nodes.
    fn sweep(&mut self, full: bool) {
        let dead: Vec<u64> = self
            .clients
            .iter()
            .filter(|(_, c)| !std::path::Path::new(&format!("/proc/{}", c.pid)).exists())
            .map(|(&id, _)| id)
            .collect();
        for &id in &dead {
            tracing::info!(
                client = format!("{id:016x}"),
                "client process is gone; dropping its ports"
            );
            self.clients.remove(&id);
            self.order.retain(|&c| c != id);
        }
        // Node cleanup reads every node's description in the namespace: do it when a client
        // died, and otherwise only on the slow period.
        if !full && dead.is_empty() {
            return;
        }
        let c = self.node.try_cleanup_dead_nodes();
        if c.cleanups > 0 || c.failed_cleanups > 0 {
            tracing::info!(
                cleaned = c.cleanups,
                failed = c.failed_cleanups,
                "dead iceoryx2 nodes"
            );
        }
    }
}

/// The callback a service's `dynamic_config().list_publishers` takes.
type PublisherVisit<'a> = &'a mut dyn FnMut(&PublisherDetails) -> CallbackProgression;

/// The iceoryx2 node of `publisher`, found by `list` (a service's `list_publishers`, from its
/// dynamic configuration), if it is one of the service's publishers.
fn node_in(
    list: impl FnOnce(PublisherVisit<'_>),
    publisher: iceoryx2::identifiers::UniquePublisherId,
) -> Option<iceoryx2::identifiers::UniqueNodeId> {
    let mut node = None;
    list(&mut |p| {
        if p.publisher_id == publisher {
            node = Some(p.node_id);
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    });
    node
}

/// Whether publisher `from` of a client's service is of the client's `node` (the one that said
/// `Hello`), found by `list` (the service's `list_publishers`) and remembered in `port`, the
/// service's publisher known to be the client's.
fn of_hello_node(
    port: &mut Option<iceoryx2::identifiers::UniquePublisherId>,
    node: Option<iceoryx2::identifiers::UniqueNodeId>,
    from: iceoryx2::identifiers::UniquePublisherId,
    list: impl FnOnce(PublisherVisit<'_>),
) -> bool {
    if *port == Some(from) {
        return true;
    }
    let found = node_in(list, from);
    let same = found.is_some() && found == node;
    if same {
        *port = Some(from);
    }
    same
}

/// Why a change to `robot` was refused, for the client.
fn unauthorised_message(robot: &str, given: &wire::Tag) -> String {
    // A client without the credential sends a zero tag.
    if *given == [0; 16] {
        format!(
            "robot {robot:?}: this change needs the robot's credential (chosen at registration; \
             `poe-calib register` prints it); nothing was changed"
        )
    } else {
        format!("robot {robot:?}: wrong credential; nothing was changed")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_throttle_admits_a_line_a_second_and_counts_the_rest() {
        let mut t = Throttle::default();
        let t0 = Instant::now();
        assert_eq!(t.admit(t0), Some(0));
        assert_eq!(t.admit(t0 + Duration::from_millis(500)), None);
        assert_eq!(t.admit(t0 + Duration::from_millis(900)), None);
        assert_eq!(t.admit(t0 + Duration::from_millis(1100)), Some(2));
        assert_eq!(t.admit(t0 + Duration::from_millis(1200)), None);
    }
}
