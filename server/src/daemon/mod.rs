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
//!   Small solves and large ones run on separate threads (`pool.rs`): a large solve never
//!   delays a small one, and takes only the CPU that ingest leaves.
//!   Calibrations start from the robot's nominal model, so a result is reproducible offline
//!   with `poe-calib solve --model <nominal>` on the same samples.
//!
//! # The parts
//!
//! | file | owns | runs on |
//! |---|---|---|
//! | `event_loop.rs` | setup, the loop, its one wake-up listener, housekeeping, shutdown | the loop |
//! | `requests.rs` | `Hello` on control, each client's request queue, dispatch, authentication checks, the reply path | the loop |
//! | `ingest.rs` | the pass over every client's batches and the validation of one batch | the loop |
//! | `clients.rs` | a client's ports, its rate limit, the sender check, the sweep of dead clients | the loop |
//! | `durability.rs` | generations of changes, the writer threads (append + `fdatasync`), acknowledgements once durable | the loop and two writer threads |
//! | `pool.rs` | the solver pool's two classes of threads, their queues, coalescing, `Queued` places | the loop |
//! | `solver.rs` | calibration options, jobs, the solver threads, a finished solve stored as a version | the loop and the solver threads |
//! | `watch.rs` | drift watch: check batches scored, health, events, policy, retention, `clear-samples` | the loop |
//! | `store.rs` | the robots in memory, the journal and model logs, recovery, compaction | called from the above |
//! | `auth.rs` | the daemon's key and the robots' MAC keys | called from the above |
//!
//! Only the writer threads touch the disk's sync path and only the solver threads run the
//! engine; the loop itself never blocks (every receive is non-blocking, every send overflows
//! safely) and sleeps only on its listener when a pass found nothing to do.
//!
//! # The path of a measurement
//!
//! 1. A robot process calls `push` (`client/src/client.rs`): the samples are cut into batches,
//!    each tagged and published on the client's own batch service, and the daemon's wake-up
//!    event is notified.
//! 2. The loop wakes (`event_loop.rs`) and `drain_batches` (`ingest.rs`) takes each client's
//!    queue in turn, a bounded number of batches per client, answering requests and releasing
//!    acknowledgements between clients.
//! 3. `ingest` checks the batch: protocol version, that its publisher is the node that said
//!    `Hello` (`clients.rs`), its tag (`auth.rs`), robot, joint count, every record, duplicates
//!    and the robot's bound (`store.rs`); the samples are taken into memory and their log
//!    record staged.
//! 4. `commit` (`durability.rs`) hands the pass's records to the journal's writer thread as one
//!    generation; it appends them and `fdatasync`s. When it reports the generation durable,
//!    `release_acks` sends each batch's acknowledgement on its client's reply service
//!    (`requests.rs`'s reply path). Nothing is acknowledged before it is on disk.
//! 5. A `calibrate` request arrives on the client's request queue (`requests.rs`), is
//!    authenticated and checked (`solver.rs`'s options), and a job with a copy of the robot's
//!    samples goes to a solver thread, which runs the engine and sends progress back.
//! 6. The finished solve (`solver.rs`'s `handle_worker`) becomes a model version in the store,
//!    committed on the models' own writer lane (never behind the journal's writes; written in
//!    place into zeroed space, so that its `fdatasync` needs no file-system journal commit and
//!    does not wait for the batches' data), and the `Calibrated` reply is sent once that version
//!    is durable.

mod auth;
mod clients;
mod durability;
mod event_loop;
mod ingest;
mod pool;
mod requests;
mod solver;
mod store;
mod watch;

use clients::*;
use durability::*;
use event_loop::waker;
pub use event_loop::{run, stop};
use pool::*;
use requests::{unauthorised_message, unknown_robot, ClientId, Outcome};
use solver::*;
use watch::Events;

use store::Seen;
pub use store::{verify, LogVerification, StoreError, Verification};

use crate::engine::{
    calibrate_with_progress, cross_validate, verdict, BaseMode, Commands, Level, Loss, Method,
    Prior, ResidualKind, SolveOptions, Steering,
};
use iceoryx2::port::listener::Listener;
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
    self, codec, BatchHeader, CalibrateOptions, Credential, Envelope, ErrorCode, EventKind,
    Namespace, Reply, ReplyEnvelope, Request, RobotStatus, SampleRecord, Status, PROTOCOL_VERSION,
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
    /// Threads for large solves (more than 4096 samples, or cross-validated; calibrations of
    /// different robots run concurrently up to this), at nice +10 so that they take what CPU
    /// ingest leaves. Small solves have a thread of their own besides these.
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

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> DaemonError + '_ {
    move |e| DaemonError::Ipc(format!("{what}: {e:?}"))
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
    pool: Pool,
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
    /// Durable generations reported by the writers whose changes or replies are not all
    /// released yet ([`Daemon::release_acks`] works through them in slices).
    settling: [VecDeque<durability::SyncDone>; 2],
    /// What recovery found at start, for `status`.
    storage: wire::StorageStatus,
    /// Log throttles for undecodable control messages and batches with a wrong credential.
    warn_undecodable: Throttle,
    warn_credential: Throttle,
    warn_spoofed: Throttle,
    warn_spoofed_batch: Throttle,
    /// The daemon's key pair and the robots' MAC keys.
    keys: auth::Keys,
    /// The one wake-up listener (clients, solver and writer threads notify it).
    wake: Listener<ipc::Service>,
    /// A wake-up other than a request's was taken from the listener during a pass (so the
    /// loop makes another pass before it sleeps).
    woken: bool,
    /// The event publisher (drift watch), if iceoryx2 gave it.
    events: Option<Events>,
    /// Per robot, its count of samples ever stored at the last automatic recalibration
    /// attempt (not kept across restarts: a restarted daemon may try once more).
    auto_tried: HashMap<String, u64>,
    /// Clients whose `Hello` came before their services could be opened (a link still creating
    /// their mirrors): tried again each pass until [`clients::HELLO_PATIENCE`] passes.
    pending_hellos: VecDeque<clients::PendingHello>,
}

/// Raises the calling thread's scheduling priority (nice -10) and asks for a short slice
/// ([`poe_calib_proto::sched`]) so that a calibration's solve and its version's fsync are not
/// queued behind the robot processes that stream batches on the same cores. The nice value needs
/// `CAP_SYS_NICE` (or root); without it the thread keeps its priority and the daemon says so once
/// per thread at debug level. The slice needs no privilege.
fn raise_priority(what: &str) {
    let _ = poe_calib_proto::sched::short_slice_for_this_thread();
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

/// Lowers the calling thread's priority to nice +10 (any thread may): a large solve's thread
/// takes what CPU the loop and the robots leave, so ingest keeps its rate while it runs.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        unsafe extern "C" {
            fn setpriority(which: i32, who: u32, prio: i32) -> i32;
            fn gettid() -> i32;
        }
        // SAFETY: both calls only read their integer arguments; `who` is this thread's id.
        if unsafe { setpriority(0, gettid() as u32, 10) } != 0 {
            tracing::debug!("could not lower a large-solve thread's priority");
        }
    }
}

impl From<String> for DaemonError {
    fn from(e: String) -> Self {
        DaemonError::Ipc(e)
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
