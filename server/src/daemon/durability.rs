//! Durability and commits: the changes a loop pass makes (batches, versions, rollbacks, removals),
//! handed to one writer thread per lane as a generation; the writers append and `fdatasync`; the
//! loop answers a generation's requests only once its writer reports it durable, and settles each
//! change (kept, or undone if its write failed). Batches and model versions have separate lanes,
//! so a version never waits behind the journal's writes.
//!
//! May call: the store (to write and sync, on the writer threads) and the reply path.

use super::*;

/// One change to a robot that takes effect once its journal record is durable.
pub(super) struct Change {
    pub(super) robot: String,
    /// The registration it belongs to (a robot removed and registered again is another).
    pub(super) incarnation: u64,
    pub(super) record: Arc<Vec<u8>>,
    pub(super) kind: ChangeKind,
}

pub(super) enum ChangeKind {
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
    /// An accuracy point (applied when scored; nothing to do once durable).
    Point,
    /// A robot's new drift-watch policy.
    Policy(store::RobotPolicy),
    /// A trim of the robot's oldest samples.
    Trim(u64),
}

/// Which journal (and writer thread) a commit goes to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Lane {
    /// Measurement batches: `journal.log`.
    Batches = 0,
    /// Model versions and rollbacks: `models.log`.
    Models = 1,
}

/// Journal records of one drain pass (or one model change), to be made durable together.
pub(super) struct SyncJob {
    pub(super) gen: u64,
    pub(super) records: Vec<Arc<Vec<u8>>>,
}

/// Every generation of `lane` up to `gen` is durable, or `error` says why not.
pub(super) struct SyncDone {
    pub(super) lane: usize,
    pub(super) gen: u64,
    pub(super) error: Option<String>,
}

/// The writer: takes every job queued (group commit across passes), writes their records to
/// its log in order (appended to the batch journal; in place into preallocated space in the
/// models' log, see `store::LogFile`), syncs it once, and reports the highest generation
/// covered. The event
/// loop keeps draining while a write and sync are in flight, so the kernel's copy into the page
/// cache runs on another core and one fsync is shared by every batch, of every robot, that
/// arrived meanwhile instead of stalling ingest.
pub(super) fn writer(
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
    // The models' log is written in place, so that a version's sync never waits for the batch
    // journal's data (see `store::LogFile`); the journal is appended to.
    let mut log = if lane == Lane::Models as usize {
        raise_priority("model writer");
        match store::LogFile::in_place(&path) {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "the models' log is appended to instead of written in place");
                store::LogFile::Append { file, path }
            }
        }
    } else {
        store::LogFile::Append { file, path }
    };
    while let Ok(first) = jobs.recv() {
        let (gen, error) = write_group(&mut log, first, &jobs, fault_disk_full.as_deref());
        if out.send(SyncDone { lane, gen, error }).is_err() {
            return;
        }
        wake();
    }
}

/// One group commit: every job queued, written in order and synced once; the highest
/// generation covered, and the error if any (then the whole group is cut off again, so that
/// the log never holds a record that was answered as not stored).
fn write_group(
    log: &mut store::LogFile,
    first: SyncJob,
    jobs: &mpsc::Receiver<SyncJob>,
    fault_disk_full: Option<&std::path::Path>,
) -> (u64, Option<String>) {
    let mut gen = first.gen;
    let mut error = None;
    let path = log.path().to_path_buf();
    let start = log.end();
    let mut job = Some(first);
    while let Some(j) = job.take().or_else(|| jobs.try_recv().ok()) {
        gen = gen.max(j.gen);
        if error.is_none() && fault_disk_full.is_some_and(|f| f.exists()) {
            // The injected fault: part of a record reaches the file, then the disk is full.
            let part = j.records.first().map_or(&[][..], |r| &r[..r.len() / 2]);
            let _ = log.write([part]);
            let e = std::io::Error::from_raw_os_error(28);
            tracing::error!(error = %e, "journal write failed (injected fault)");
            error = Some(format!("{}: {e}", path.display()));
        }
        if error.is_none() {
            if let Err(e) = log.write(j.records.iter().map(|r| r.as_slice())) {
                tracing::error!(error = %e, "journal write failed");
                error = Some(e.to_string());
            }
        }
    }
    if error.is_none() {
        if let Err(e) = log.sync() {
            tracing::error!(file = %path.display(), error = %e, "journal sync failed");
            error = Some(format!("{}: {e}", path.display()));
        }
    }
    if error.is_some() {
        if let Err(e) = start.and_then(|len| log.cut_to(len)) {
            tracing::error!(file = %path.display(), error = %e, "could not cut a failed group off the journal");
        }
    }
    (gen, error)
}

impl Daemon {
    /// Hands journal records to a lane's writer as one generation; `replies` are sent once it
    /// is durable.
    pub(super) fn commit(
        &mut self,
        lane: Lane,
        changes: Vec<Change>,
        replies: Vec<(u64, u64, Reply)>,
    ) {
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

    /// Settles what the writers reported durable and sends the replies it releases, one
    /// bounded slice per call ([`SETTLE_SLICE`] changes, [`REPLY_SLICE`] replies): a writer's
    /// report can cover hundreds of batches, and applying them all at once kept a request
    /// waiting for up to 10 ms. Whether it did anything or left work for the next call (the loop
    /// does not sleep on work left).
    pub(super) fn release_acks(&mut self) -> bool {
        let mut any = false;
        while let Ok(done) = self.synced.try_recv() {
            self.settling[done.lane].push_back(done);
            any = true;
        }
        let (mut changes, mut replies) = (SETTLE_SLICE, REPLY_SLICE);
        let mut notify = Vec::new();
        // A version's lane first: its few changes answer calibrations, which must not queue
        // behind hundreds of batches.
        for l in [Lane::Models as usize, Lane::Batches as usize] {
            while let Some(done) = self.settling[l].front() {
                let (lane, gen, error) = (done.lane, done.gen, done.error.clone());
                let ok = error.is_none();
                // The changes first, so that every reply released below sees them.
                while changes > 0 && self.staged[lane].front().is_some_and(|(g, _)| *g <= gen) {
                    let (_, change) = self.staged[lane].pop_front().expect("front exists");
                    self.settle(change, ok);
                    changes -= 1;
                    any = true;
                }
                if self.staged[lane].front().is_some_and(|(g, _)| *g <= gen) {
                    break;
                }
                // Retransmissions answered with an earlier write are queued out of order.
                if lane == Lane::Batches as usize && !self.late_acks.is_empty() {
                    let (now, later) = std::mem::take(&mut self.late_acks)
                        .into_iter()
                        .partition::<Vec<_>, _>(|(g, ..)| *g <= gen);
                    self.late_acks = later;
                    for (_, id, request, reply) in now {
                        if self.send_reply(id, request, durable_reply(error.as_deref(), reply)) {
                            notify.push(id);
                        }
                    }
                }
                while replies > 0
                    && self.pending_acks[lane]
                        .front()
                        .is_some_and(|(g, ..)| *g <= gen)
                {
                    let (_, id, request, reply) =
                        self.pending_acks[lane].pop_front().expect("front exists");
                    let reply = durable_reply(error.as_deref(), reply);
                    if self.send_reply(id, request, reply) {
                        notify.push(id);
                    }
                    replies -= 1;
                    any = true;
                }
                if self.pending_acks[lane]
                    .front()
                    .is_some_and(|(g, ..)| *g <= gen)
                {
                    break;
                }
                self.settling[l].pop_front();
            }
        }
        // One wake-up per client for all of its replies in this slice.
        notify.sort_unstable();
        notify.dedup();
        for id in notify {
            self.notify_client(id);
        }
        any || self.settling.iter().any(|q| !q.is_empty())
    }

    /// Applies a change whose record is durable (`ok`), or drops it.
    pub(super) fn settle(&mut self, change: Change, ok: bool) {
        let Some(r) = self
            .store
            .robots
            .get_mut(&change.robot)
            .filter(|r| r.incarnation() == change.incarnation)
        else {
            return; // removed meanwhile
        };
        let robot = change.robot;
        match change.kind {
            ChangeKind::Batch {
                client,
                sequence,
                count,
                digest,
            } => {
                if ok {
                    let checks =
                        r.commit_batch_digest(client, sequence, &change.record, count, digest);
                    if let Some(samples) = checks {
                        self.checked(&robot, &samples);
                    }
                } else {
                    r.abandon_batch(client, sequence, count);
                    r.abandon_digest(digest);
                }
            }
            ChangeKind::Version(v) if ok => {
                let (version, reason) = (v.version, v.reason.name().to_string());
                r.commit_version(v);
                self.publish(&robot, EventKind::Version { version, reason });
            }
            ChangeKind::Version(v) => r.abandon_version(&v),
            ChangeKind::Current(v) if ok => {
                r.commit_current(v);
                self.publish(&robot, EventKind::Rollback { version: v });
            }
            ChangeKind::Current(_) => {}
            ChangeKind::Point if !ok => {
                tracing::error!(
                    robot,
                    "an accuracy point could not be written; it is lost at the next restart"
                );
            }
            ChangeKind::Point => {}
            ChangeKind::Policy(p) if ok => r.policy = p,
            ChangeKind::Policy(_) => {}
            ChangeKind::Trim(k) if ok => r.apply_trim(k),
            ChangeKind::Trim(_) => {}
        }
    }
}

/// Most staged changes one [`Daemon::release_acks`] applies (about 35 us each for a batch of
/// 500 samples).
const SETTLE_SLICE: usize = 16;

/// Most replies one [`Daemon::release_acks`] sends.
const REPLY_SLICE: usize = 64;

/// A reply held for durability, as it goes out once the write is known: a failed write turns
/// an acknowledgement into a rejection and a change's answer into an error.
fn durable_reply(error: Option<&str>, reply: Reply) -> Reply {
    match (error, reply) {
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
    }
}
