//! The loop and its wake-ups: the daemon's setup (namespace lock, segments, node, store, keys,
//! the control service and the one wake-up listener, solver and writer threads), the loop that
//! drains every source once woken and sleeps on the listener when idle, housekeeping, and the
//! shutdown that finishes running solves and flushes what was acknowledged.
//!
//! May call: every other part; it owns the [`super::Daemon`] and runs on one thread.

use super::clients::HELLO_RETRY;
use super::*;
use poe_calib_proto::wait::Waiter;

/// Takes the namespace's `daemon.lock` (an exclusive `flock` in its runtime directory, released
/// by the kernel however the holder ends), writing this daemon's pid and data directory into it:
/// one daemon per namespace, whatever data directories they are given.
pub(super) fn lock_namespace(cfg: &DaemonConfig) -> Result<std::fs::File, DaemonError> {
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

/// A closure that wakes the event loop from another thread (its own node and notifier, since
/// iceoryx2 ports are not Send).
pub(super) fn waker(icfg: &Config, wake_name: &ServiceName) -> impl Fn() {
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

/// The threads beside the loop: solvers and the two lanes' writers, with the channels to them.
struct Threads {
    workers: Vec<std::thread::JoinHandle<()>>,
    writers: Vec<std::thread::JoinHandle<()>>,
    small_jobs: mpsc::Sender<Job>,
    large_jobs: mpsc::Sender<Job>,
    results: mpsc::Receiver<WorkerMsg>,
    syncs: [mpsc::Sender<SyncJob>; 2],
    synced: mpsc::Receiver<SyncDone>,
}

/// The namespace's runtime directory (this user's alone), its lock, its segments checked, and
/// the daemon's node.
fn open_namespace(
    cfg: &DaemonConfig,
    icfg: &Config,
) -> Result<(std::fs::File, Node<ipc::Service>), DaemonError> {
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
    let lock = lock_namespace(cfg)?;
    // A damaged or foreign iceoryx2 segment is named, not trusted (nor waited on for ever).
    cfg.namespace
        .check_segments(Duration::from_millis(500))
        .map_err(DaemonError::Ipc)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("poe-calib-daemon").map_err(ipc("node name"))?)
        .config(icfg)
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
    Ok((lock, node))
}

/// The store, recovered (and its registry migrated), the daemon's keys, and what recovery
/// found, for `status`.
fn open_store(
    cfg: &DaemonConfig,
    dead_nodes_cleaned: u64,
) -> Result<(Store, auth::Keys, wire::StorageStatus), DaemonError> {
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
        dead_nodes_cleaned,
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
    Ok((store, keys, storage))
}

impl Threads {
    /// Solver threads (each owns its own node and notifier: iceoryx2 ports are not Send) and
    /// one writer per lane.
    fn spawn(
        cfg: &DaemonConfig,
        icfg: &Config,
        control_name: ServiceName,
        store: &Store,
    ) -> Result<Self, DaemonError> {
        let (small_tx, small_rx) = mpsc::channel::<Job>();
        let (large_tx, large_rx) = mpsc::channel::<Job>();
        let (small_rx, large_rx) = (
            Arc::new(Mutex::new(small_rx)),
            Arc::new(Mutex::new(large_rx)),
        );
        let (msg_tx, msg_rx) = mpsc::channel::<WorkerMsg>();
        let mut workers = Vec::new();
        let threads = std::iter::once((Class::Small, "solver-small".to_string(), small_rx)).chain(
            (0..cfg.solver_threads.max(1))
                .map(|k| (Class::Large, format!("solver-{k}"), large_rx.clone())),
        );
        for (class, name, rx) in threads {
            let (msg_tx, icfg, wake) = (msg_tx.clone(), icfg.clone(), control_name);
            workers.push(
                std::thread::Builder::new()
                    .name(name)
                    .spawn(move || worker(class, rx, msg_tx, icfg, wake))
                    .map_err(|e| DaemonError::Ipc(format!("solver thread: {e}")))?,
            );
        }
        let (synced_tx, synced_rx) = mpsc::channel::<SyncDone>();
        let mut syncs = Vec::new();
        let mut writers = Vec::new();
        for (lane, name, file) in [
            (Lane::Batches, "writer", store.journal()),
            (Lane::Models, "model-writer", store.models()),
        ] {
            let (tx, rx) = mpsc::channel::<SyncJob>();
            let (icfg, done) = (icfg.clone(), synced_tx.clone());
            let fault = cfg.fault_disk_full.clone();
            syncs.push(tx);
            writers.push(
                std::thread::Builder::new()
                    .name(name.into())
                    .spawn(move || writer(lane as usize, file, rx, done, icfg, control_name, fault))
                    .map_err(|e| DaemonError::Ipc(format!("{name} thread: {e}")))?,
            );
        }
        Ok(Threads {
            workers,
            writers,
            small_jobs: small_tx,
            large_jobs: large_tx,
            results: msg_rx,
            syncs: syncs.try_into().expect("two lanes"),
            synced: synced_rx,
        })
    }
}

/// Runs the daemon until `shutdown` is set or the process gets SIGINT/SIGTERM. On the way out
/// it stops accepting, lets running solves finish, flushes and drops its ports.
pub fn run(cfg: DaemonConfig, shutdown: Arc<AtomicBool>) -> Result<(), DaemonError> {
    let icfg = cfg.namespace.config().map_err(DaemonError::Ipc)?;
    let (_namespace_lock, node) = open_namespace(&cfg, &icfg)?;
    let cleaned = node.try_cleanup_dead_nodes();
    let (store, keys, storage) = open_store(&cfg, cleaned.cleanups)?;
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
    let cfg_solver_threads = cfg.solver_threads.max(1);
    let Threads {
        workers,
        writers,
        small_jobs,
        large_jobs,
        results,
        syncs,
        synced,
    } = Threads::spawn(&cfg, &icfg, control_name, &store)?;
    let mut d = Daemon {
        cfg,
        node,
        control,
        store,
        clients: HashMap::new(),
        order: VecDeque::new(),
        solving: HashMap::new(),
        rejected: HashMap::new(),
        pool: Pool::new(small_jobs, large_jobs, cfg_solver_threads),
        shutting_down: false,
        syncs,
        synced,
        next_gen: [1, 1],
        pending_acks: [VecDeque::new(), VecDeque::new()],
        staged: [VecDeque::new(), VecDeque::new()],
        late_acks: Vec::new(),
        settling: [VecDeque::new(), VecDeque::new()],
        storage,
        warn_undecodable: Throttle::default(),
        warn_credential: Throttle::default(),
        warn_spoofed: Throttle::default(),
        warn_spoofed_batch: Throttle::default(),
        keys,
        wake: listener,
        woken: false,
        pending_hellos: VecDeque::new(),
        events: None,
        auto_tried: HashMap::new(),
    };
    d.events = Events::open(&d.node);
    tracing::info!(namespace = d.cfg.namespace.name(), "serving");
    d.serve(&shutdown, &control_sub, &results);
    d.shut_down(&results);
    drop(d);
    for t in writers {
        let _ = t.join();
    }
    for w in workers {
        let _ = w.join();
    }
    tracing::info!("stopped");
    Ok(())
}

impl Daemon {
    /// The loop: every source drained once woken, housekeeping when due, and a sleep on the one
    /// wake-up listener when a pass found nothing to do, until `shutdown`.
    fn serve(
        &mut self,
        shutdown: &AtomicBool,
        control_sub: &Subscriber<ipc::Service, [u8], ()>,
        results: &mpsc::Receiver<WorkerMsg>,
    ) {
        // The loop answers every request: at the robots' own priority it would wait for a core
        // behind the processes streaming batches to it, and its replies with it.
        raise_priority("loop");
        let mut last_sweep = Instant::now();
        let mut last_full_sweep = Instant::now();
        // Looks again after a wake-up only while a link runs in the namespace (checked at each
        // housekeeping): only through a link can a notification come before its sample.
        let mut waiter = Waiter::new(self.cfg.namespace.link_running());
        loop {
            if shutdown.load(Ordering::Relaxed) || self.node.wait(Duration::ZERO).is_err() {
                break;
            }
            let mut notified = false;
            let _ = self.wake.try_wait(|_| notified = true);
            if notified {
                waiter.woken();
            }
            self.woken = false;
            let mut busy = self.drain_control(control_sub);
            busy |= self.drain_requests();
            busy |= self.drain_batches(control_sub, results);
            busy |= self.drain_workers(results);
            busy |= self.release_acks();
            busy |= self.woken;
            let interval = Duration::from_millis(self.cfg.sweep_interval_ms);
            if last_sweep.elapsed() >= interval {
                let full = last_full_sweep.elapsed() >= 10 * interval;
                self.sweep(if full { Sweep::Full } else { Sweep::Quick });
                waiter.set_recheck(self.cfg.namespace.link_running());
                self.retain();
                // Calibrations waiting for a thread are told their place once a second.
                self.tell_places(None);
                if full {
                    last_full_sweep = Instant::now();
                }
                last_sweep = Instant::now();
            }
            // A Hello whose client's services are not there yet is tried again every few ms.
            let hellos = !self.pending_hellos.is_empty() && self.retry_hellos();
            if !busy {
                // Idle: sleep until a wake-up, or until housekeeping is due (looking again
                // shortly after a wake-up that found nothing: `Waiter`).
                let limit = if hellos { HELLO_RETRY } else { interval };
                waiter.idle(&self.wake, limit);
            }
        }
    }

    /// Shutdown: stop accepting, finish running solves, answer what is already written once it
    /// is durable, then sync everything once more.
    fn shut_down(&mut self, results: &mpsc::Receiver<WorkerMsg>) {
        tracing::info!("shutting down");
        self.shutting_down = true;
        self.close_pool();
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.solving.values().any(|s| s.running.is_some()) && Instant::now() < deadline {
            match results.recv_timeout(Duration::from_millis(100)) {
                Ok(m) => self.handle_worker(m),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        while (self.pending_acks.iter().any(|q| !q.is_empty())
            || !self.late_acks.is_empty()
            || self.settling.iter().any(|q| !q.is_empty()))
            && Instant::now() < deadline
        {
            if !self.release_acks() {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        if let Err(e) = self.store.sync() {
            tracing::error!(error = %e, "final sync failed");
        }
    }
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
