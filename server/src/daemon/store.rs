//! The daemon's durable state in its data directory: the robot registry (atomic replace) and
//! one shared, append-only, checksummed journal of everything else (measurement batches, model
//! versions, rollbacks), so that one `fdatasync` makes a whole group of changes of every robot
//! durable at once.
//!
//! Layout: `registry.json` (robots, their nominal models and incarnation numbers, with a CRC-32)
//! and `registry.backup.json` (the same generation, written after it), `journal.log` (batches)
//! and `models.log` (versions and rollbacks: a small file of its own, so that a new version is
//! durable after one short fsync even while batches stream in). A journal record is
//! `magic u32 | payload length u32 | crc32 u32 | payload`, little-endian; the payload starts with
//! its kind (u8) and the robot's incarnation (u64):
//! - kind 1, a batch: `client u64 | sequence u64 | n_joints u32 | count u32 | count compact
//!   sample records` (only the fields the sample's kind uses, see `encode_compact`);
//! - kind 2, a model version: `version u32 | created_unix u64 | samples u64 | rms f64 (NaN: none)
//!   | model length u32 | model (poe-model/1 JSON) | report length u32 | report (JSON)`;
//! - kind 3, the current version: `version u32`;
//! - kind 4, samples (written by compaction): `n_joints u32 | count u32 | count compact sample
//!   records`;
//! - kind 5, a robot's deduplication state (written by compaction after its samples):
//!   `batches u64 | clients u32 | per client: client u64, exact u64, settled u64, touched u64,
//!   above u32, above × u64 | digest algorithm u32 | digests u32 | digests × u64`, oldest first.
//!
//! - kind 6, a check batch: laid out as a batch (kind 1); its samples are the robot's checks,
//!   never fitted;
//! - kind 7, an accuracy point (in `models.log`): `unix u64 | version u32 | count u32 | rms f64 |
//!   max f64 | mean f64 | rotation rms f64 (NaN: none) | state u8 | up f64 | down f64` (the
//!   drift test's state after the point);
//! - kind 8, a robot's drift-watch policy (in `models.log`): its `Policy` as JSON;
//! - kind 9, a trim: `count u64`, the robot's oldest `count` fitting samples are dropped
//!   (retention, `clear-samples`).
//!
//! A version record may end with why it was made (`u8`: 0 requested, 1 drift) and the robot's
//! count of fitting samples ever stored when its solve started (`u64`, for `--since-version`);
//! older records without them read as requested, with no count. A deduplication record may end
//! with that count (`u64`) too.
//!
//! **Reading back.** Both logs are mapped read-only and replayed in place; the samples a robot
//! holds stay in the journal's mapping ([`Samples`]), so a restart costs about one pass over the
//! file's bytes (checksums and framing), not a copy of them: 0.25 s for 10 M samples (1.5 GB)
//! on this kind of machine (`poe-calib bench --sections restart`).
//!
//! **Compaction.** At start, once both logs are replayed, a journal of which removed robots'
//! records take a quarter (and at least 64 MiB), or which holds over a million batch records,
//! is rewritten (a new file, fsynced, renamed over the old one) as each robot's samples in large
//! kind-4 records followed by its kind-5 state, so that the disk holds about the live samples'
//! own bytes and the next start does per-record work for a few hundred records. That start
//! writes and syncs the live bytes once (4 s for 1.5 GB here), so it runs only when it frees a
//! quarter of the file. Everything a client was told
//! survives it: the samples in their order, and the sequences and digests that make a
//! retransmission or a repeated push a duplicate. A journal holding records of a robot that the
//! registry does not know (a registry that fell back to an older generation) is never
//! compacted: those records are the only trace of that robot.
//!
//! An incarnation names one registration of a robot: records of a robot that was removed (and
//! perhaps registered again under the same name) carry an old incarnation and are skipped.
//! Recovery (cold start and crash alike) replays each log record by record. A record that is
//! short, fails its checksum or does not decode is never half-read:
//! - in the middle of a log (a valid record follows it), it is **quarantined**: its bytes are
//!   copied, byte for byte, to `quarantine/<log>.<offset>.bin`, the log is rewritten without them
//!   (atomic replace), reading resumes at the next valid record, and the daemon logs an ERROR
//!   with the offsets. One flipped byte loses one record, never the records after it.
//! - at the end of a log (nothing valid follows), it is a **torn tail**, what a crash during a
//!   write leaves, and is cut. A write is acknowledged only after its fsync, so a torn tail holds
//!   nothing acknowledged, unless the disk itself damaged the last record, which a log cannot
//!   tell from a tear.

use crate::engine::drift::{Detector, HealthState};
use poe_calib_proto::formats::{model_to_json, parse_model};
use poe_calib_proto::wire::{AccuracyPoint, Credential, PublicKey, SampleRecord, VersionInfo};
use poe_calib_proto::{PoeModel, Sample};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

const MAGIC: u32 = 0x314a_4350; // "PCJ1"
/// A record's frame: magic, body length and the body's CRC-32, 4 bytes each.
const FRAME: usize = 12;
/// A record's body starts with its kind (1 byte) and its robot's incarnation (8): the kind's
/// own fields follow at `FRAME + PREFIX`.
const PREFIX: usize = 9;
/// A batch record's fields before its samples: client, sequence (8 bytes each), joint count and
/// record count (4 each).
const BATCH_FIELDS: usize = 24;
/// A samples record's fields before its samples: joint count and record count.
const SAMPLES_FIELDS: usize = 8;
const REGISTRY_FORMAT: &str = "poe-calib-registry/5";
/// The format whose entries held the robots' credentials instead of their verifiers: still read
/// (each credential turned into its verifier), rewritten as the current one when the daemon
/// starts ([`Store::migrate_registry`]).
const REGISTRY_FORMAT_CREDENTIALS: &str = "poe-calib-registry/4";
/// The format before the registry carried its checksum: still read, rewritten as the current one
/// at the next change.
const REGISTRY_FORMAT_UNCHECKED: &str = "poe-calib-registry/3";
/// The second copy of `registry.json` (the same generation).
const REGISTRY_BACKUP: &str = "registry.backup.json";
/// The previous generation, which earlier versions kept instead of [`REGISTRY_BACKUP`]: a last
/// resort when both copies are damaged.
const REGISTRY_PREVIOUS: &str = "registry.prev.json";
const KIND_BATCH: u8 = 1;
const KIND_VERSION: u8 = 2;
const KIND_CURRENT: u8 = 3;
/// Written by compaction: a run of a robot's samples, without the bookkeeping of the batches
/// they came in.
const KIND_SAMPLES: u8 = 4;
/// Written by compaction after a robot's samples: its deduplication state (the sequences per
/// client and the recent batch digests) as it was.
const KIND_DEDUP: u8 = 5;
/// A check batch: a batch's layout, its samples kept as checks.
const KIND_CHECK: u8 = 6;
/// An accuracy point, in the models' log.
const KIND_POINT: u8 = 7;
/// A drift-watch policy, in the models' log.
const KIND_POLICY: u8 = 8;
/// A trim of a robot's oldest fitting samples, in the journal.
const KIND_TRIM: u8 = 9;
/// Check batches a robot keeps in memory (the recent checks an automatic recalibration is
/// judged on); older ones stay in the journal until compaction.
pub const MAX_CHECK_BATCHES: usize = 64;
/// Points of a robot's accuracy record kept (the oldest are dropped).
pub const MAX_POINTS: usize = 4096;
/// A check batch's digest differs from the same samples' as a fitting batch, so that pushing a
/// file as checks after pushing it for fitting is not taken for a repeat.
const CHECK_DIGEST_SALT: u64 = 0x6368_6563_6b5f_7631;
/// The algorithm of the digests in a [`KIND_DEDUP`] record: [`batch_digest`]. A snapshot made with
/// another algorithm restores the sequences and forgets the digests.
const DIGEST_XXH3_SEEDED: u32 = 1;
/// At most this many bytes of samples per [`KIND_SAMPLES`] record.
const CHUNK_BYTES: usize = 16 << 20;
/// Compaction runs at start when removed robots' records take this many bytes and at least a
/// quarter of the journal, or when the journal holds [`COMPACT_RECORDS`] batch records.
const COMPACT_DEAD_BYTES: u64 = 64 << 20;
/// See [`COMPACT_DEAD_BYTES`].
const COMPACT_RECORDS: u64 = 1 << 20;

// Sample records are journalled in their in-memory layout, which is the documented
// little-endian layout only on little-endian hosts.
#[cfg(not(target_endian = "little"))]
compile_error!("the journal format assumes a little-endian host");

/// A storage failure, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// An I/O error on a file.
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The data directory is held by another daemon.
    #[error("data directory {dir} is in use by {holder} (another poe-calib daemon?); its daemon.lock is held. Stop that daemon or give another --data-dir")]
    Locked {
        /// The directory.
        dir: String,
        /// Who holds it, as far as the lock file says.
        holder: String,
    },
    /// A directory that is not this user's own.
    #[error("{dir}: {reason}")]
    NotOwn {
        /// The directory.
        dir: String,
        /// Why it is refused.
        reason: String,
    },
    /// A state file that does not parse.
    #[error("{file}: {reason}")]
    Corrupt {
        /// The file.
        file: String,
        /// What is wrong.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        file: path.display().to_string(),
        source,
    }
}

/// [`poe_calib_proto::formats::write_atomic_private`], with the store's error type.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    poe_calib_proto::formats::write_atomic_private(path, bytes).map_err(|e| match e {
        poe_calib_proto::formats::LoadError::Io { file, source } => StoreError::Io { file, source },
        other => StoreError::Corrupt {
            file: path.display().to_string(),
            reason: other.to_string(),
        },
    })
}

/// A log file mapped read-only at start (the page cache's pages, populated at once, instead
/// of a copy of the whole file in fresh memory); the samples it holds are read from it for as
/// long as the daemon runs ([`Samples`]). The daemon only ever appends to the file or cuts a
/// failed write's tail beyond what was mapped, and a compaction or quarantine replaces it by
/// rename, so the mapped bytes never change; only a process that truncates the journal under a
/// running daemon (the data directory is the daemon's alone) would make reading them fail.
#[derive(Debug)]
pub struct MappedLog {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is read-only and never changed through `ptr`; sharing its address
// between threads (solver jobs read samples) is as safe as sharing a `&[u8]`.
unsafe impl Send for MappedLog {}
// SAFETY: as above: only reads.
unsafe impl Sync for MappedLog {}

impl MappedLog {
    fn map(f: &File) -> std::io::Result<MappedLog> {
        use std::os::fd::AsRawFd;
        let len = usize::try_from(f.metadata()?.len()).map_err(std::io::Error::other)?;
        if len == 0 {
            return Ok(MappedLog {
                ptr: std::ptr::null_mut(),
                len: 0,
            });
        }
        // SAFETY: a private read-only mapping of an open file; the store holds the data
        // directory's lock, so no other poe-calib process changes the file while it is mapped,
        // and the mapping is dropped before this process changes it.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_PRIVATE | libc::MAP_POPULATE,
                f.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(MappedLog { ptr, len })
    }

    fn bytes(&self) -> &[u8] {
        if self.len == 0 {
            return &[];
        }
        // SAFETY: `ptr` maps `len` readable bytes for as long as `self` lives.
        unsafe { std::slice::from_raw_parts(self.ptr as *const u8, self.len) }
    }

    /// Whether `part` lies within the mapping.
    fn contains(&self, part: &[u8]) -> bool {
        let (all, p) = (self.bytes().as_ptr() as usize, part.as_ptr() as usize);
        self.len > 0 && p >= all && p + part.len() <= all + self.len
    }
}

impl Drop for MappedLog {
    fn drop(&mut self) {
        if self.len > 0 {
            // SAFETY: unmaps exactly the mapping `map` made.
            unsafe {
                libc::munmap(self.ptr, self.len);
            }
        }
    }
}

/// Where [`sync_durable`] notes what it made durable, when set ([`set_power_loss_ledger`]).
static POWER_LOSS_LEDGER: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

/// Fault injection for power-loss tests (`serve --fault-power-loss-ledger FILE`): from now on
/// every [`sync_durable`] appends `<file name> <length>` to `ledger` (itself synced), so that a
/// test can kill the daemon and cut each log back to what was durable, as a power loss would
/// (the page cache holds more than the disk does).
pub fn set_power_loss_ledger(ledger: PathBuf) {
    let _ = POWER_LOSS_LEDGER.set(ledger);
}

/// Makes a log's writes durable (`fdatasync`). Every sync of `journal.log` and `models.log`
/// goes through here, so that the power-loss ledger knows what a power loss would keep.
pub fn sync_durable(file: &File, path: &Path) -> std::io::Result<()> {
    sync_durable_to(file, path, None)
}

/// [`sync_durable`] of a log whose records end at `end` (`None`: at the file's end).
fn sync_durable_to(file: &File, path: &Path, end: Option<u64>) -> std::io::Result<()> {
    file.sync_data()?;
    if let Some(ledger) = POWER_LOSS_LEDGER.get() {
        let len = match end {
            Some(e) => e,
            None => file.metadata()?.len(),
        };
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        // One write of one whole line (both writer threads note here, with O_APPEND).
        let mut l = OpenOptions::new().create(true).append(true).open(ledger)?;
        l.write_all(format!("{name} {len}\n").as_bytes())?;
        l.sync_data()?;
    }
    Ok(())
}

/// Bytes of zeroed space a [`LogFile::InPlace`] log is extended by at a time.
const PREALLOCATE: u64 = 4 << 20;

/// A log as its writer thread writes it.
///
/// - `Append`: at the file's end (the batch journal). Each `fdatasync` after an append changes
///   the file's size, so on ext4 it commits the file system's journal.
/// - `InPlace`: into space that was zeroed and synced ahead, [`PREALLOCATE`] bytes at a time
///   (`models.log`). Its `fdatasync` then changes no metadata and needs no journal commit, so
///   a version's sync does not wait for the batch journal: in ext4's default ordered mode every
///   commit first writes out the data of every file appended to since the last one, and that is
///   what made a version's sync take up to 9 ms while batches streamed. Zeros after the last
///   record are free space, not a torn tail ([`zero_tail`]); a restart cuts them off.
pub enum LogFile {
    /// Written at the file's end.
    Append {
        /// The log.
        file: Arc<File>,
        /// Its path, for errors.
        path: PathBuf,
    },
    /// Written in place into preallocated zeros.
    InPlace {
        /// The log, opened without `O_APPEND`.
        file: File,
        /// Its path, for errors.
        path: PathBuf,
        /// Where the records end.
        end: u64,
        /// Bytes zeroed and synced (the file's length).
        allocated: u64,
    },
}

impl LogFile {
    /// `path`, written in place from its current end on.
    pub fn in_place(path: &Path) -> std::io::Result<LogFile> {
        let file = OpenOptions::new().read(true).write(true).open(path)?;
        let len = file.metadata()?.len();
        Ok(LogFile::InPlace {
            file,
            path: path.to_path_buf(),
            end: len,
            allocated: len,
        })
    }

    /// The log's path.
    pub fn path(&self) -> &Path {
        match self {
            LogFile::Append { path, .. } | LogFile::InPlace { path, .. } => path,
        }
    }

    /// Where the records end (where the next write goes).
    pub fn end(&self) -> std::io::Result<u64> {
        match self {
            LogFile::Append { file, .. } => Ok(file.metadata()?.len()),
            LogFile::InPlace { end, .. } => Ok(*end),
        }
    }

    /// Writes `records` after the last; a failed write leaves nothing of them behind.
    pub fn write<'a>(
        &mut self,
        records: impl IntoIterator<Item = &'a [u8]> + Clone,
    ) -> Result<(), StoreError> {
        let (file, path, end, allocated) = match self {
            LogFile::Append { file, path } => return append(file, path, records),
            LogFile::InPlace {
                file,
                path,
                end,
                allocated,
            } => (file, path, end, allocated),
        };
        use std::os::unix::fs::FileExt;
        let n: u64 = records.clone().into_iter().map(|r| r.len() as u64).sum();
        if *end + n > *allocated {
            // Zeros written (not `fallocate`d: writing into an unwritten extent is a metadata
            // change again) and synced once, with the size change.
            let to = (*end + n).div_ceil(PREALLOCATE) * PREALLOCATE;
            let zeros = vec![0u8; 64 << 10];
            let mut at = *allocated;
            while at < to {
                let k = (to - at).min(zeros.len() as u64) as usize;
                file.write_all_at(&zeros[..k], at).map_err(io(path))?;
                at += k as u64;
            }
            sync_durable_to(file, path, Some(*end)).map_err(io(path))?;
            *allocated = to;
        }
        let mut at = *end;
        for r in records {
            if let Err(e) = file.write_all_at(r, at) {
                let _ = zero_range(file, *end, at + r.len() as u64);
                return Err(io(path)(e));
            }
            at += r.len() as u64;
        }
        *end = at;
        Ok(())
    }

    /// Makes what was written durable.
    pub fn sync(&self) -> std::io::Result<()> {
        match self {
            LogFile::Append { file, path } => sync_durable(file, path),
            LogFile::InPlace {
                file, path, end, ..
            } => sync_durable_to(file, path, Some(*end)),
        }
    }

    /// Cuts the log back to `len` (a failed group of records), durably.
    pub fn cut_to(&mut self, len: u64) -> std::io::Result<()> {
        match self {
            LogFile::Append { file, path } => {
                file.set_len(len)?;
                sync_durable(file, path)
            }
            LogFile::InPlace {
                file, path, end, ..
            } => {
                zero_range(file, len, *end)?;
                *end = len.min(*end);
                sync_durable_to(file, path, Some(*end))
            }
        }
    }
}

/// Overwrites `[from, to)` of `file` with zeros.
fn zero_range(file: &File, from: u64, to: u64) -> std::io::Result<()> {
    use std::os::unix::fs::FileExt;
    if to > from {
        file.write_all_at(&vec![0u8; (to - from) as usize], from)?;
    }
    Ok(())
}

/// Whether everything after the last good record is zeros: an [`LogFile::InPlace`] log's free
/// space, not a torn tail. (A record starts with its magic, so a torn one is never all zeros.)
fn zero_tail(data: &[u8], good: usize) -> bool {
    data[good..].iter().all(|&b| b == 0)
}

/// Appends encoded records to the journal; a failed write is cut back so that no partial
/// record is left for the next one to follow.
pub fn append<'a>(
    journal: &File,
    path: &Path,
    records: impl IntoIterator<Item = &'a [u8]>,
) -> Result<(), StoreError> {
    let mut f = journal;
    let start = f.seek(SeekFrom::End(0)).map_err(io(path))?;
    for r in records {
        if let Err(e) = f.write_all(r) {
            let _ = f.set_len(start);
            return Err(io(path)(e));
        }
    }
    Ok(())
}

/// A robot's stored samples, kept in the journal's compact encoding (152 bytes for a 6-joint
/// pose rather than 256 for a decoded [`Sample`]): memory per stored sample is about the
/// sample's own size, and a calibration decodes them once.
///
/// What a restart read back stays where it is: stretches of the journal's read-only mapping
/// (the page cache's own pages, shared), so that a restart over millions of samples copies
/// none of them into fresh memory (on this kind of VM, first-touching memory runs at about
/// 1 GB/s and made a 17 M-sample restart take 5-9 s). Samples stored since are in `bytes`.
#[derive(Debug, Default, Clone)]
#[allow(clippy::len_without_is_empty)]
pub struct Samples {
    mapped: Vec<(Arc<MappedLog>, usize, usize)>,
    /// Full chunks of samples stored since the log was read, shared with solve jobs (a job's
    /// copy of a robot's samples is a few reference counts, not a copy of its bytes).
    sealed: Vec<Arc<Vec<u8>>>,
    /// The chunk being filled, allocated once at [`SAMPLE_CHUNK`]: a growing robot's bytes are
    /// never reallocated and copied on the loop (a doubling `Vec` of a busy robot copied tens
    /// of megabytes at a time, stalling every request behind it).
    open: Vec<u8>,
    len: usize,
    n_joints: usize,
}

/// Bytes of one chunk of [`Samples`] (whole batches; a batch is at most 64 KiB compact).
const SAMPLE_CHUNK: usize = 1 << 20;

impl Samples {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.len
    }

    fn extend(&mut self, compact: &[u8], count: usize) {
        if self.open.len() + compact.len() > self.open.capacity() {
            if !self.open.is_empty() {
                self.sealed.push(Arc::new(std::mem::take(&mut self.open)));
            }
            self.open = Vec::with_capacity(SAMPLE_CHUNK.max(compact.len()));
        }
        self.open.extend_from_slice(compact);
        self.len += count;
    }

    /// Adds `compact`, which lies in `map` (the log being replayed), by reference; adjoining
    /// stretches are merged. Without a map, copied.
    fn extend_from(&mut self, map: Option<&Arc<MappedLog>>, compact: &[u8], count: usize) {
        let Some(map) = map.filter(|m| m.contains(compact)) else {
            return self.extend(compact, count);
        };
        let start = compact.as_ptr() as usize - map.bytes().as_ptr() as usize;
        let end = start + compact.len();
        match self.mapped.last_mut() {
            Some((m, _, e)) if Arc::ptr_eq(m, map) && *e == start => *e = end,
            _ => self.mapped.push((map.clone(), start, end)),
        }
        self.len += count;
    }

    /// The samples' compact bytes, in order: whole records in each chunk.
    fn chunks(&self) -> impl Iterator<Item = &[u8]> {
        self.mapped
            .iter()
            .map(|(m, a, b)| &m.bytes()[*a..*b])
            .chain(self.sealed.iter().map(|c| &c[..]))
            .chain(std::iter::once(&self.open[..]))
            .filter(|c| !c.is_empty())
    }

    /// Drops the oldest `k` samples (all, when there are fewer). The bytes of chunks made
    /// here are freed now; stretches of the journal's mapping are released at the next
    /// compaction.
    fn drop_front(&mut self, k: usize) {
        let mut k = k.min(self.len);
        self.len -= k;
        let n = self.n_joints;
        while k > 0 {
            if let Some((m, a, b)) = self.mapped.first_mut() {
                let (used, count) = walk_front(&m.bytes()[*a..*b], n, k);
                k -= count;
                if *a + used == *b {
                    self.mapped.remove(0);
                } else {
                    *a += used;
                }
            } else if let Some(c) = self.sealed.first() {
                let (used, count) = walk_front(c, n, k);
                k -= count;
                if used == c.len() {
                    self.sealed.remove(0);
                } else {
                    self.sealed[0] = Arc::new(c[used..].to_vec());
                }
            } else {
                let (used, count) = walk_front(&self.open, n, k);
                k -= count;
                self.open.drain(..used);
                if count == 0 {
                    break;
                }
            }
        }
    }

    /// Every sample, decoded (they were validated on the way in).
    pub fn decode(&self) -> Vec<Sample> {
        let mut out = Vec::with_capacity(self.len);
        for chunk in self.chunks() {
            decode_into(chunk, self.n_joints, &mut out);
        }
        out
    }
}

/// The bytes and count of up to `k` whole compact records at the front of `b`.
fn walk_front(b: &[u8], n_joints: usize, k: usize) -> (usize, usize) {
    let (mut at, mut count) = (0, 0);
    while count < k && at + 8 <= b.len() {
        let kind = u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"));
        let flags = u32::from_le_bytes(b[at + 4..at + 8].try_into().expect("4 bytes"));
        at += compact_len_of(kind, flags, n_joints);
        count += 1;
    }
    (at.min(b.len()), count)
}

/// Appends every compact record of `b`, decoded (they were validated on the way in), to `out`.
fn decode_into(b: &[u8], n_joints: usize, out: &mut Vec<Sample>) {
    let mut at = 0;
    while at < b.len() {
        let (r, n) = decode_compact(&b[at..], n_joints).expect("stored records decode");
        out.push(
            r.to_sample(out.len(), n_joints)
                .expect("stored records are valid"),
        );
        at += n;
    }
}

/// A health state's byte in an accuracy point record.
fn state_code(s: HealthState) -> u8 {
    match s {
        HealthState::Uncalibrated => 0,
        HealthState::Ok => 1,
        HealthState::Drifting => 2,
    }
}

/// The health state of a robot whose current version is `current`, its test in `detector`.
pub fn health_state(current: u32, detector: &Detector) -> HealthState {
    if current == 0 {
        HealthState::Uncalibrated
    } else {
        detector.state
    }
}

/// A health state as the protocol names it.
pub fn state_name(s: HealthState) -> &'static str {
    match s {
        HealthState::Uncalibrated => "uncalibrated",
        HealthState::Ok => "ok",
        HealthState::Drifting => "drifting",
    }
}

fn state_of(code: u8) -> Option<HealthState> {
    match code {
        0 => Some(HealthState::Uncalibrated),
        1 => Some(HealthState::Ok),
        2 => Some(HealthState::Drifting),
        _ => None,
    }
}

/// One model version, in memory (its report lives in the journal only).
#[derive(Clone, Debug)]
pub struct StoredVersion {
    /// Version number (0: the nominal).
    pub version: u32,
    /// Unix time, seconds.
    pub created_unix: u64,
    /// Samples used.
    pub samples: u64,
    /// Final RMS position error.
    pub rms_position: Option<f64>,
    /// The model, `poe-model/1` JSON.
    pub model: String,
    /// Why it was made.
    pub reason: Reason,
    /// The robot's [`RobotStore::ever`] when its solve started (`None`: not recorded).
    pub ever: Option<u64>,
}

/// Why a version was made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reason {
    /// The nominal model (version 0).
    Nominal,
    /// A calibrate request.
    Requested,
    /// An automatic recalibration after the robot turned drifting.
    Drift,
}

impl Reason {
    /// As the protocol names it.
    pub fn name(self) -> &'static str {
        match self {
            Reason::Nominal => "nominal",
            Reason::Requested => "requested",
            Reason::Drift => "drift",
        }
    }
}

/// A drift-watch policy with every field resolved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotPolicy {
    /// Drift threshold (position RMS); `None`: twice the current fit's RMS.
    pub threshold: Option<f64>,
    /// Fitting samples kept; `None`: all.
    pub keep: Option<u64>,
    /// Recalibrate automatically when drifting.
    pub auto_recalibrate: bool,
    /// Samples an automatic recalibration fits.
    pub window: u64,
    /// Fewest samples for an automatic recalibration.
    pub min_samples: u64,
}

impl Default for RobotPolicy {
    fn default() -> Self {
        RobotPolicy {
            threshold: None,
            keep: None,
            auto_recalibrate: false,
            window: 1000,
            min_samples: 20,
        }
    }
}

impl RobotPolicy {
    /// This policy with the `Some` fields of `change` applied (a threshold or keep of 0 goes
    /// back to the default); why not, when a value is out of range.
    pub fn changed(&self, change: &poe_calib_proto::wire::Policy) -> Result<RobotPolicy, String> {
        let mut p = self.clone();
        if let Some(t) = change.threshold {
            if !(t.is_finite() && t >= 0.0) {
                return Err(format!("policy.threshold: {t} is not a length >= 0"));
            }
            p.threshold = (t > 0.0).then_some(t);
        }
        if let Some(k) = change.keep {
            p.keep = (k > 0).then_some(k);
        }
        if let Some(a) = change.auto_recalibrate {
            p.auto_recalibrate = a;
        }
        if let Some(w) = change.window {
            if w == 0 {
                return Err("policy.window: 0 samples; give at least 1".into());
            }
            p.window = w;
        }
        if let Some(m) = change.min_samples {
            p.min_samples = m;
        }
        Ok(p)
    }

    /// As the protocol reports it.
    pub fn to_wire(&self) -> poe_calib_proto::wire::Policy {
        poe_calib_proto::wire::Policy {
            threshold: self.threshold,
            keep: self.keep,
            auto_recalibrate: Some(self.auto_recalibrate),
            window: Some(self.window),
            min_samples: Some(self.min_samples),
        }
    }
}

#[derive(Clone, Serialize, Deserialize)]
struct RegistryEntry {
    name: String,
    incarnation: u64,
    registered_unix: u64,
    nominal: String,
    /// The robot's credential, 32 hex digits: only in files of formats 3 and 4, read to
    /// derive the verifier and never written again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    credential: Option<String>,
    /// The robot's verifier ([`Credential::verifier`]), 64 hex digits: all the daemon keeps of a
    /// credential, from which nobody can compute one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    verifier: Option<String>,
}

impl RegistryEntry {
    /// The entry's verifier: the one it holds, or the one of the credential an older file held.
    fn verifier(&self) -> Result<PublicKey, String> {
        match (&self.verifier, &self.credential) {
            (Some(v), _) => v.parse().map_err(|e| format!("verifier: {e}")),
            (None, Some(c)) => c
                .parse::<Credential>()
                .map(|c| c.verifier())
                .map_err(|e| format!("credential: {e}")),
            (None, None) => Err("neither a verifier nor a credential".into()),
        }
    }
}

#[derive(Serialize, Deserialize)]
struct RegistryFile {
    format: String,
    next_incarnation: u64,
    robots: Vec<RegistryEntry>,
    /// CRC-32 of the file's canonical encoding (this struct pretty-printed with `crc32` 0): a
    /// flipped digit anywhere (a credential, a model) is caught, not believed.
    #[serde(default)]
    crc32: u32,
}

impl RegistryFile {
    fn checksum(&self) -> u32 {
        let canonical = RegistryFile {
            format: self.format.clone(),
            next_incarnation: self.next_incarnation,
            robots: self.robots.clone(),
            crc32: 0,
        };
        crc32fast::hash(&serde_json::to_vec_pretty(&canonical).expect("registry serialises"))
    }

    /// Decodes and checks a registry file: its format, and its checksum when the format has one.
    fn decode(bytes: &[u8]) -> Result<RegistryFile, String> {
        let r: RegistryFile = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
        match r.format.as_str() {
            REGISTRY_FORMAT | REGISTRY_FORMAT_CREDENTIALS => {
                let want = r.checksum();
                if r.crc32 != want {
                    return Err(format!(
                        "checksum {:08x} does not match its contents ({want:08x}): the file was damaged",
                        r.crc32
                    ));
                }
            }
            REGISTRY_FORMAT_UNCHECKED => {}
            f => return Err(format!("format {f:?}, expected {REGISTRY_FORMAT:?}")),
        }
        Ok(r)
    }
}

/// One robot's state, rebuilt from the registry and the journal.
pub struct RobotStore {
    /// Robot name.
    pub name: String,
    /// The robot's verifier: every change to the robot must carry a tag under the key it gives
    /// with the daemon's key.
    pub verifier: PublicKey,
    incarnation: u64,
    registered_unix: u64,
    /// The nominal model (version 0).
    pub nominal: PoeModel,
    nominal_text: String,
    /// Versions, oldest first (always holds version 0).
    pub versions: Vec<StoredVersion>,
    /// The current version.
    pub current: u32,
    next_version: u32,
    /// Stored samples, in arrival order.
    pub samples: Samples,
    /// Batches stored.
    pub batches: u64,
    /// The sequences stored per client (deduplication of retransmissions).
    stored_sequences: HashMap<u64, Sequences>,
    /// Batches staged but not yet durable, by (client, sequence): the generation of the commit
    /// that carries them. They join `samples` only once durable ([`RobotStore::commit_batch`]).
    pending: HashMap<(u64, u64), u64>,
    /// Samples of the pending batches (counted against the robot's bound).
    pub pending_samples: usize,
    max_versions: usize,
    /// Damaged records of this robot kept in `quarantine/` (samples or versions the store could
    /// not recover): the robot is marked damaged while they are there.
    pub damaged_records: u64,
    /// Content digests of the last [`DIGEST_MEMORY`] stored batches, whoever sent them, so that
    /// a batch pushed again (a retried push from a new process, the same file twice) is known.
    digests: std::collections::HashSet<u64>,
    digest_order: std::collections::VecDeque<u64>,
    /// Digests of pending batches, with their commit's generation.
    pending_digests: HashMap<u64, u64>,
    /// The recent check batches, oldest first (at most [`MAX_CHECK_BATCHES`]).
    pub checks: std::collections::VecDeque<Arc<Vec<Sample>>>,
    /// Check batches stored.
    pub check_batches: u64,
    /// The accuracy record, oldest first (at most [`MAX_POINTS`]).
    pub accuracy: std::collections::VecDeque<AccuracyPoint>,
    /// The drift test's state against the current version.
    pub detector: Detector,
    /// Check points scored against the current version.
    pub checks_of_current: u64,
    /// The drift-watch policy.
    pub policy: RobotPolicy,
    /// Fitting samples ever stored (trims do not lower it): where each version's samples
    /// began, for fits of the samples since a version.
    pub ever: u64,
}

/// Batches whose content digest a robot remembers (8 bytes each, twice): a retried push comes
/// within seconds, far inside it.
pub const DIGEST_MEMORY: usize = 4096;

/// The content digest of a batch: 64-bit xxh3 of its compact records, seeded with its joint
/// count; the same bytes live and at replay, never persisted (so its algorithm may change). At
/// 4096 remembered digests a new batch is taken for another by chance with odds of 2e-16.
fn batch_digest(n_joints: usize, compact: &[u8]) -> u64 {
    poe_calib_proto::wire::compact_digest(n_joints, compact)
}

/// The journal record of a batch of robot registration `incarnation` (module doc, kind 1).
pub fn batch_record(
    incarnation: u64,
    client: u64,
    sequence: u64,
    n_joints: usize,
    records: &[SampleRecord],
) -> Vec<u8> {
    batch_record_of(KIND_BATCH, incarnation, client, sequence, n_joints, records)
}

/// The journal record of a check batch (module doc, kind 6): a batch's layout.
pub fn check_record(
    incarnation: u64,
    client: u64,
    sequence: u64,
    n_joints: usize,
    records: &[SampleRecord],
) -> Vec<u8> {
    batch_record_of(KIND_CHECK, incarnation, client, sequence, n_joints, records)
}

/// Whether a staged batch record holds checks.
pub fn is_check_record(rec: &[u8]) -> bool {
    rec.get(FRAME) == Some(&KIND_CHECK)
}

/// The digest a batch record is deduplicated by: [`record_digest`], salted for checks.
pub fn dedup_digest(rec: &[u8], digest: u64) -> u64 {
    if is_check_record(rec) {
        digest ^ CHECK_DIGEST_SALT
    } else {
        digest
    }
}

fn batch_record_of(
    kind: u8,
    incarnation: u64,
    client: u64,
    sequence: u64,
    n_joints: usize,
    records: &[SampleRecord],
) -> Vec<u8> {
    let n = n_joints.min(poe_calib_proto::MAX_JOINTS);
    let body: usize = records.iter().map(|r| compact_len(r, n)).sum();
    frame(kind, incarnation, BATCH_FIELDS + body, |b| {
        b.extend_from_slice(&client.to_le_bytes());
        b.extend_from_slice(&sequence.to_le_bytes());
        b.extend_from_slice(&(n_joints as u32).to_le_bytes());
        b.extend_from_slice(&(records.len() as u32).to_le_bytes());
        for r in records {
            encode_compact(r, n, b);
        }
    })
}

/// [`batch_digest`] of a staged batch record (frame 12, kind and incarnation 9, then
/// `client | sequence | n_joints | count` and the compact records): the digest a batch's tag
/// covers too (`wire::batch_digest`).
pub fn record_digest(rec: &[u8]) -> u64 {
    let (n_joints, compact) = batch_samples(rec);
    batch_digest(n_joints, compact)
}

/// A batch record's joint count and compact samples.
fn batch_samples(rec: &[u8]) -> (usize, &[u8]) {
    let at = FRAME + PREFIX + 16;
    let n_joints = u32::from_le_bytes(rec[at..at + 4].try_into().expect("4 bytes"));
    (n_joints as usize, &rec[FRAME + PREFIX + BATCH_FIELDS..])
}

/// What [`RobotStore::stage_unique`] did.
pub enum Staged {
    /// A new batch: its journal record.
    New(Vec<u8>),
    /// Its samples are stored already (from any client): `Some(generation)` while that copy is
    /// still being written.
    Held(Option<u64>),
}

/// The set of sequence numbers stored for one client: every number up to `exact`, plus the
/// ones above it in `above`. Exact, so that a batch that arrives after a later one (a client
/// that does not keep the protocol's order) is still stored rather than taken for a
/// retransmission. To stay bounded, numbers further than [`Sequences::WINDOW`] below the highest
/// are forgotten: at or below `settled` a number that is not in `exact` is *unknown* (it may have
/// been stored or not), and the daemon refuses such a batch rather than acknowledge what it
/// cannot vouch for. A client has at most 16 batches outstanding, so only a client that breaks
/// the protocol gets there.
#[derive(Debug, Default, Clone)]
struct Sequences {
    exact: u64,
    above: std::collections::BTreeSet<u64>,
    settled: u64,
    /// When this client last stored a batch of the robot (the robot's own counter).
    touched: u64,
}

/// What the store knows of a (client, sequence).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Seen {
    /// Stored: a retransmission.
    Stored,
    /// Never stored.
    New,
    /// Too old to tell (below the window).
    Unknown,
}

/// Clients whose sequences a robot remembers: the ones that stored a batch most recently. A
/// client is forgotten only after this many others have written the same robot since its last
/// batch; its retransmissions (which come within seconds) are long over by then, so the bound
/// costs no exactness in practice and keeps a long-running daemon's memory flat however many
/// client processes come and go.
pub const MAX_DEDUP_CLIENTS: usize = 1024;

/// How far below a client's highest stored sequence the store still knows exactly which
/// sequences it holds (see [`Sequences`]).
pub const DEDUP_WINDOW: u64 = 4096;

impl Sequences {
    const WINDOW: u64 = DEDUP_WINDOW;

    fn seen(&self, s: u64) -> Seen {
        if s <= self.exact || self.above.contains(&s) {
            Seen::Stored
        } else if s <= self.settled {
            Seen::Unknown
        } else {
            Seen::New
        }
    }

    fn contains(&self, s: u64) -> bool {
        self.seen(s) == Seen::Stored
    }

    fn insert(&mut self, s: u64) {
        if self.contains(s) {
            return;
        }
        self.above.insert(s);
        while self.above.remove(&(self.exact + 1)) {
            self.exact += 1;
        }
        let max = self.above.last().copied().unwrap_or(self.exact);
        if max > self.exact + Self::WINDOW {
            // Forget what lies further below the highest than the window: unknown from now on.
            let floor = max - Self::WINDOW;
            self.settled = self.settled.max(floor);
            self.above.retain(|&x| x > floor);
        }
    }
}

/// A record: the frame, then kind and incarnation, then what `body` writes (`body_len` bytes);
/// the only encoder of the frame, as [`framed`] is its only reader.
fn frame(kind: u8, incarnation: u64, body_len: usize, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let len = PREFIX + body_len;
    let mut rec = Vec::with_capacity(FRAME + len);
    rec.extend_from_slice(&MAGIC.to_le_bytes());
    rec.extend_from_slice(&(len as u32).to_le_bytes());
    rec.extend_from_slice(&[0; 4]); // the checksum, below
    rec.push(kind);
    rec.extend_from_slice(&incarnation.to_le_bytes());
    body(&mut rec);
    debug_assert_eq!(rec.len(), FRAME + len);
    let crc = crc32fast::hash(&rec[FRAME..]);
    rec[8..12].copy_from_slice(&crc.to_le_bytes());
    rec
}

/// Bytes of a sample record in the journal: only what its kind uses (a 6-joint pose takes 152
/// bytes instead of the wire record's 272), since the disk's bandwidth bounds ingest.
fn compact_len(r: &SampleRecord, n_joints: usize) -> usize {
    compact_len_of(r.kind, r.flags, n_joints)
}

/// [`compact_len`] of a record's kind and flags.
fn compact_len_of(kind: u32, flags: u32, n_joints: usize) -> usize {
    poe_calib_proto::wire::compact_len_of(kind, flags, n_joints)
}

/// The compact encoding (`wire::encode_compact`): the record was validated first, so its kind
/// is one of the two.
fn encode_compact(r: &SampleRecord, n_joints: usize, out: &mut Vec<u8>) {
    poe_calib_proto::wire::encode_compact(r, n_joints, out)
}

/// The number of whole compact records that `b` holds exactly, by their kinds and flags alone;
/// `None` when a record has an unknown kind or flag, or the last one is cut short.
fn compact_walk(b: &[u8], n_joints: usize) -> Option<usize> {
    use poe_calib_proto::wire::{FLAG_SIGMA, KIND_NAMED, KIND_POSE, KIND_POSITION};
    let (mut at, mut n) = (0, 0);
    while at < b.len() {
        let head = b.get(at..at + 8)?;
        let kind = u32::from_le_bytes(head[..4].try_into().expect("4 bytes"));
        let flags = u32::from_le_bytes(head[4..].try_into().expect("4 bytes"));
        if ![KIND_POSE, KIND_POSITION, KIND_NAMED].contains(&kind) || flags & !FLAG_SIGMA != 0 {
            return None;
        }
        at += compact_len_of(kind, flags, n_joints);
        n += 1;
    }
    (at == b.len()).then_some(n)
}

/// Decodes one compact record at the start of `b`; returns it and its length.
fn decode_compact(b: &[u8], n_joints: usize) -> Option<(SampleRecord, usize)> {
    let u = |at: usize| Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?));
    let mut r = SampleRecord {
        kind: u(0)?,
        flags: u(4)?,
        ..Default::default()
    };
    let len = compact_len(&r, n_joints);
    let body = b.get(8..len)?;
    let mut at = 0;
    let mut take = |out: &mut [f64]| {
        let bytes = 8 * out.len();
        for (x, c) in out.iter_mut().zip(body[at..at + bytes].chunks_exact(8)) {
            *x = f64::from_le_bytes(c.try_into().expect("8 bytes"));
        }
        at += bytes;
    };
    take(&mut r.q[..n_joints]);
    if r.kind == poe_calib_proto::wire::KIND_POSE {
        take(&mut r.rotation);
        take(&mut r.translation);
    } else {
        take(&mut r.translation);
        take(&mut r.point);
    }
    if r.flags & poe_calib_proto::wire::FLAG_SIGMA != 0 {
        take(&mut r.sigma);
    }
    Some((r, len))
}

/// Unix time now, seconds.
pub(super) fn now_unix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

impl RobotStore {
    fn new(e: &RegistryEntry, verifier: PublicKey, nominal: PoeModel, max_versions: usize) -> Self {
        let n_joints = nominal.dof();
        RobotStore {
            name: e.name.clone(),
            verifier,
            incarnation: e.incarnation,
            registered_unix: e.registered_unix,
            nominal,
            nominal_text: e.nominal.clone(),
            versions: vec![StoredVersion {
                version: 0,
                created_unix: e.registered_unix,
                samples: 0,
                rms_position: None,
                model: e.nominal.clone(),
                reason: Reason::Nominal,
                ever: Some(0),
            }],
            current: 0,
            next_version: 1,
            samples: Samples {
                n_joints,
                ..Default::default()
            },
            batches: 0,
            stored_sequences: HashMap::new(),
            pending: HashMap::new(),
            pending_samples: 0,
            max_versions,
            digests: Default::default(),
            digest_order: Default::default(),
            pending_digests: HashMap::new(),
            damaged_records: 0,
            checks: Default::default(),
            check_batches: 0,
            accuracy: Default::default(),
            detector: Detector::new(false),
            checks_of_current: 0,
            policy: RobotPolicy::default(),
            ever: 0,
        }
    }

    /// The [`KIND_DEDUP`] record of this robot's deduplication state.
    fn dedup_record(&self) -> Vec<u8> {
        let mut clients: Vec<_> = self.stored_sequences.iter().collect();
        clients.sort_by_key(|(c, _)| **c);
        let len = 8
            + 4
            + clients
                .iter()
                .map(|(_, q)| 36 + 8 * q.above.len())
                .sum::<usize>()
            + 8
            + 8 * self.digest_order.len()
            + 8;
        frame(KIND_DEDUP, self.incarnation, len, |b| {
            b.extend_from_slice(&self.batches.to_le_bytes());
            b.extend_from_slice(&(clients.len() as u32).to_le_bytes());
            for (c, q) in clients {
                for x in [*c, q.exact, q.settled, q.touched] {
                    b.extend_from_slice(&x.to_le_bytes());
                }
                b.extend_from_slice(&(q.above.len() as u32).to_le_bytes());
                for x in &q.above {
                    b.extend_from_slice(&x.to_le_bytes());
                }
            }
            b.extend_from_slice(&DIGEST_XXH3_SEEDED.to_le_bytes());
            b.extend_from_slice(&(self.digest_order.len() as u32).to_le_bytes());
            for d in &self.digest_order {
                b.extend_from_slice(&d.to_le_bytes());
            }
            b.extend_from_slice(&self.ever.to_le_bytes());
        })
    }

    /// Restores the state of a [`KIND_DEDUP`] body (after kind and incarnation); `None`, and
    /// nothing changed, when it does not decode.
    fn restore_dedup(&mut self, b: &[u8]) -> Option<()> {
        let mut at = 0;
        let u32_at = |at: &mut usize| -> Option<u32> {
            let v = u32::from_le_bytes(b.get(*at..*at + 4)?.try_into().ok()?);
            *at += 4;
            Some(v)
        };
        let u64_at = |at: &mut usize| -> Option<u64> {
            let v = u64::from_le_bytes(b.get(*at..*at + 8)?.try_into().ok()?);
            *at += 8;
            Some(v)
        };
        let batches = u64_at(&mut at)?;
        let n_clients = u32_at(&mut at)? as usize;
        let mut seqs = HashMap::with_capacity(n_clients.min(MAX_DEDUP_CLIENTS));
        for _ in 0..n_clients {
            let client = u64_at(&mut at)?;
            let mut q = Sequences {
                exact: u64_at(&mut at)?,
                settled: u64_at(&mut at)?,
                touched: u64_at(&mut at)?,
                ..Default::default()
            };
            for _ in 0..u32_at(&mut at)? {
                q.above.insert(u64_at(&mut at)?);
            }
            seqs.insert(client, q);
        }
        let algorithm = u32_at(&mut at)?;
        let n_digests = u32_at(&mut at)? as usize;
        let mut order = std::collections::VecDeque::with_capacity(n_digests.min(DIGEST_MEMORY));
        for _ in 0..n_digests {
            order.push_back(u64_at(&mut at)?);
        }
        let ever = if b.len() == at + 8 {
            u64_at(&mut at)
        } else {
            None
        };
        if at != b.len() {
            return None;
        }
        if let Some(e) = ever {
            self.ever = e;
        }
        self.batches = batches;
        self.stored_sequences = seqs;
        if algorithm == DIGEST_XXH3_SEEDED {
            self.digests = order.iter().copied().collect();
            self.digest_order = order;
        } else {
            self.digests.clear();
            self.digest_order.clear();
        }
        Some(())
    }

    #[cfg(test)]
    /// [`RobotStore::stage`], unless a batch of the same content is stored or being stored
    /// already (whoever sent it) and `allow_repeat` is false.
    pub fn stage_unique(
        &mut self,
        client: u64,
        sequence: u64,
        n_joints: usize,
        records: &[SampleRecord],
        gen: u64,
        allow_repeat: bool,
    ) -> Option<Staged> {
        let rec = batch_record(self.incarnation, client, sequence, n_joints, records);
        let d = record_digest(&rec);
        self.stage_unique_record(client, sequence, rec, d, records.len(), gen, allow_repeat)
    }

    /// [`RobotStore::stage_unique`] of a record made by [`batch_record`] for this robot, whose
    /// [`record_digest`] is `d` (computed once: the daemon checks the batch's tag with it).
    #[allow(clippy::too_many_arguments)]
    pub fn stage_unique_record(
        &mut self,
        client: u64,
        sequence: u64,
        rec: Vec<u8>,
        d: u64,
        count: usize,
        gen: u64,
        allow_repeat: bool,
    ) -> Option<Staged> {
        let rec = self.stage_record(client, sequence, rec, count, gen)?;
        if !allow_repeat {
            let held = if self.digests.contains(&d) {
                Some(None)
            } else {
                self.pending_digests.get(&d).map(|&g| Some(g))
            };
            if let Some(g) = held {
                self.abandon_batch(client, sequence, count);
                return Some(Staged::Held(g));
            }
        }
        self.pending_digests.insert(d, gen);
        Some(Staged::New(rec))
    }

    fn remember_digest(&mut self, d: u64) {
        if self.digests.insert(d) {
            self.digest_order.push_back(d);
            if self.digest_order.len() > DIGEST_MEMORY {
                if let Some(old) = self.digest_order.pop_front() {
                    self.digests.remove(&old);
                }
            }
        }
    }

    /// Whether `(client, sequence)` is already stored.
    pub fn is_duplicate(&self, client: u64, sequence: u64) -> bool {
        self.seen(client, sequence) == Seen::Stored
    }

    /// What the store knows of `(client, sequence)`.
    pub fn seen(&self, client: u64, sequence: u64) -> Seen {
        self.stored_sequences
            .get(&client)
            .map_or(Seen::New, |q| q.seen(sequence))
    }

    /// The generation of the commit carrying `(client, sequence)`, if it is staged and not yet
    /// durable.
    pub fn pending_gen(&self, client: u64, sequence: u64) -> Option<u64> {
        self.pending.get(&(client, sequence)).copied()
    }

    /// This registration's incarnation number.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    #[cfg(test)]
    /// Stages a batch for the commit of generation `gen` and returns its journal record; the
    /// batch joins the robot's samples only when [`RobotStore::commit_batch`] says the record
    /// is durable, and never if [`RobotStore::abandon_batch`] says it failed. `None` for a
    /// batch already stored or staged.
    pub fn stage(
        &mut self,
        client: u64,
        sequence: u64,
        n_joints: usize,
        records: &[SampleRecord],
        gen: u64,
    ) -> Option<Vec<u8>> {
        let rec = batch_record(self.incarnation, client, sequence, n_joints, records);
        self.stage_record(client, sequence, rec, records.len(), gen)
    }

    /// [`RobotStore::stage`] of a record made by [`batch_record`] for this robot.
    fn stage_record(
        &mut self,
        client: u64,
        sequence: u64,
        rec: Vec<u8>,
        count: usize,
        gen: u64,
    ) -> Option<Vec<u8>> {
        if self.is_duplicate(client, sequence) || self.pending.contains_key(&(client, sequence)) {
            return None;
        }
        self.pending.insert((client, sequence), gen);
        self.pending_samples += count;
        Some(rec)
    }

    #[cfg(test)]
    /// A staged batch's record is durable: its samples join the robot's.
    pub fn commit_batch(&mut self, client: u64, sequence: u64, rec: &[u8], count: usize) {
        let d = dedup_digest(rec, record_digest(rec));
        self.commit_batch_digest(client, sequence, rec, count, d);
    }

    /// [`RobotStore::commit_batch`] with the record's [`record_digest`] known.
    /// The decoded samples of a check batch, to be scored; `None` for a fitting batch (or a
    /// duplicate).
    pub fn commit_batch_digest(
        &mut self,
        client: u64,
        sequence: u64,
        rec: &[u8],
        count: usize,
        d: u64,
    ) -> Option<Arc<Vec<Sample>>> {
        if self.pending.remove(&(client, sequence)).is_some() {
            self.pending_samples -= count;
        }
        self.pending_digests.remove(&d);
        if !self.is_duplicate(client, sequence) {
            let (_, compact) = batch_samples(rec);
            if is_check_record(rec) {
                return Some(self.apply_check(client, sequence, compact, d));
            }
            self.apply_batch_digest(client, sequence, compact, count, None, d);
        }
        None
    }

    /// A check batch's compact samples: kept among the recent checks (decoded) and its
    /// sequence and digest remembered; the decoded samples, to be scored.
    fn apply_check(
        &mut self,
        client: u64,
        sequence: u64,
        compact: &[u8],
        d: u64,
    ) -> Arc<Vec<Sample>> {
        self.remember_digest(d);
        let mut decoded = Vec::new();
        decode_into(compact, self.nominal.dof(), &mut decoded);
        let samples = Arc::new(decoded);
        self.checks.push_back(samples.clone());
        while self.checks.len() > MAX_CHECK_BATCHES {
            self.checks.pop_front();
        }
        self.check_batches += 1;
        self.note_sequence(client, sequence);
        samples
    }

    /// The journal record that drops the robot's oldest `count` fitting samples; it takes
    /// effect with [`RobotStore::apply_trim`] once durable.
    pub fn trim_record(&self, count: u64) -> Vec<u8> {
        frame(KIND_TRIM, self.incarnation, 8, |b| {
            b.extend_from_slice(&count.to_le_bytes())
        })
    }

    /// Drops the robot's oldest `count` fitting samples.
    pub fn apply_trim(&mut self, count: u64) {
        self.samples
            .drop_front(count.min(usize::MAX as u64) as usize);
    }

    /// The models' log record of an accuracy point with the drift test's state after it.
    pub fn point_record(&self, p: &AccuracyPoint, d: &Detector) -> Vec<u8> {
        frame(KIND_POINT, self.incarnation, 65, |b| {
            b.extend_from_slice(&p.unix.to_le_bytes());
            b.extend_from_slice(&p.version.to_le_bytes());
            b.extend_from_slice(&p.count.to_le_bytes());
            for x in [p.rms, p.max, p.mean, p.rotation_rms.unwrap_or(f64::NAN)] {
                b.extend_from_slice(&x.to_le_bytes());
            }
            b.push(state_code(d.state));
            b.extend_from_slice(&d.up.to_le_bytes());
            b.extend_from_slice(&d.down.to_le_bytes());
        })
    }

    /// Adds a point to the accuracy record (the oldest dropped past [`MAX_POINTS`]) and takes
    /// the drift test's state after it.
    pub fn apply_point(&mut self, p: AccuracyPoint, d: Detector) {
        if p.version == self.current {
            self.checks_of_current += 1;
        }
        self.accuracy.push_back(p);
        while self.accuracy.len() > MAX_POINTS {
            self.accuracy.pop_front();
        }
        self.detector = d;
    }

    /// The models' log record of a policy.
    pub fn policy_record(&self, p: &RobotPolicy) -> Vec<u8> {
        let json = serde_json::to_vec(p).expect("a policy serialises");
        frame(KIND_POLICY, self.incarnation, json.len(), |b| {
            b.extend_from_slice(&json)
        })
    }

    /// The check accuracy of `version`: the RMS of the latest point scored against it.
    pub fn check_rms_of(&self, version: u32) -> Option<f64> {
        self.accuracy
            .iter()
            .rev()
            .find(|p| p.version == version)
            .map(|p| p.rms)
    }

    /// A staged batch's record could not be made durable: it is dropped, and a retransmission
    /// of it is a new batch.
    pub fn abandon_batch(&mut self, client: u64, sequence: u64, count: usize) {
        if self.pending.remove(&(client, sequence)).is_some() {
            self.pending_samples -= count;
        }
    }

    /// A staged batch's write failed: forget its digest too (a retry is new).
    pub fn abandon_digest(&mut self, d: u64) {
        self.pending_digests.remove(&d);
    }

    /// Applies a batch's compact samples (in `map` when replayed from the journal's mapping).
    fn apply_batch(
        &mut self,
        client: u64,
        sequence: u64,
        compact: &[u8],
        count: usize,
        map: Option<&Arc<MappedLog>>,
    ) {
        let d = batch_digest(self.nominal.dof(), compact);
        self.apply_batch_digest(client, sequence, compact, count, map, d);
    }

    /// [`RobotStore::apply_batch`] with the samples' digest known.
    fn apply_batch_digest(
        &mut self,
        client: u64,
        sequence: u64,
        compact: &[u8],
        count: usize,
        map: Option<&Arc<MappedLog>>,
        d: u64,
    ) {
        self.remember_digest(d);
        self.samples.extend_from(map, compact, count);
        self.ever += count as u64;
        self.note_sequence(client, sequence);
    }

    /// A batch (of samples or checks) of `(client, sequence)` is stored.
    fn note_sequence(&mut self, client: u64, sequence: u64) {
        self.batches += 1;
        let seqs = self.stored_sequences.entry(client).or_default();
        seqs.insert(sequence);
        seqs.touched = self.batches;
        if self.stored_sequences.len() > MAX_DEDUP_CLIENTS {
            let oldest = self
                .stored_sequences
                .iter()
                .min_by_key(|(_, s)| s.touched)
                .map(|(&c, _)| c)
                .expect("not empty");
            self.stored_sequences.remove(&oldest);
        }
    }

    /// Clients whose sequences are remembered (at most [`MAX_DEDUP_CLIENTS`]).
    #[cfg(test)]
    pub fn dedup_clients(&self) -> usize {
        self.stored_sequences.len()
    }

    /// The model of `version`, if kept.
    pub fn version(&self, version: u32) -> Option<&StoredVersion> {
        self.versions.iter().find(|v| v.version == version)
    }

    /// Numbers a calibrated version and returns it with its journal record; it joins the
    /// history (as the current version) when [`RobotStore::commit_version`] says the record is
    /// durable. A number is never reused, even if its record fails.
    pub fn prepare_version(
        &mut self,
        model: &PoeModel,
        report: &str,
        samples: u64,
        rms_position: Option<f64>,
        reason: Reason,
        ever: u64,
    ) -> (StoredVersion, Vec<u8>) {
        let v = StoredVersion {
            version: self.next_version,
            created_unix: now_unix(),
            samples,
            rms_position,
            model: model_to_json(model),
            reason,
            ever: Some(ever),
        };
        let rec = frame(
            KIND_VERSION,
            self.incarnation,
            4 + 8 + 8 + 8 + 4 + v.model.len() + 4 + report.len() + 1 + 8,
            |b| {
                b.extend_from_slice(&v.version.to_le_bytes());
                b.extend_from_slice(&v.created_unix.to_le_bytes());
                b.extend_from_slice(&v.samples.to_le_bytes());
                b.extend_from_slice(&v.rms_position.unwrap_or(f64::NAN).to_le_bytes());
                b.extend_from_slice(&(v.model.len() as u32).to_le_bytes());
                b.extend_from_slice(v.model.as_bytes());
                b.extend_from_slice(&(report.len() as u32).to_le_bytes());
                b.extend_from_slice(report.as_bytes());
                b.push(u8::from(reason == Reason::Drift));
                b.extend_from_slice(&ever.to_le_bytes());
            },
        );
        self.next_version = v.version + 1;
        (v, rec)
    }

    /// A prepared version is durable: it becomes current. At most `max_versions` are kept (the
    /// oldest calibrated versions that are not current are dropped; version 0 always stays).
    pub fn commit_version(&mut self, v: StoredVersion) {
        self.apply_version(v)
    }

    /// A prepared version could not be made durable: its number is given back if no later
    /// one was taken meanwhile.
    pub fn abandon_version(&mut self, v: &StoredVersion) {
        if self.next_version == v.version + 1 {
            self.next_version = v.version;
        }
    }

    fn apply_version(&mut self, v: StoredVersion) {
        self.next_version = self.next_version.max(v.version + 1);
        self.current = v.version;
        // Checks are judged against the current version: a new one starts the test afresh.
        self.detector = Detector::new(true);
        self.checks_of_current = 0;
        self.versions.push(v);
        while self.versions.len() > self.max_versions.max(2) {
            let current = self.current;
            match self
                .versions
                .iter()
                .position(|v| v.version != 0 && v.version != current)
            {
                Some(i) => {
                    self.versions.remove(i);
                }
                None => break,
            }
        }
    }

    /// The journal record that makes `version` current, or `None` if it is not kept; it takes
    /// effect with [`RobotStore::commit_current`] once durable.
    pub fn prepare_rollback(&self, version: u32) -> Option<Vec<u8>> {
        self.version(version)?;
        Some(frame(KIND_CURRENT, self.incarnation, 4, |b| {
            b.extend_from_slice(&version.to_le_bytes())
        }))
    }

    /// A rollback's record is durable: `version` is current (if it is still kept).
    pub fn commit_current(&mut self, version: u32) {
        if self.version(version).is_some() {
            self.current = version;
            self.detector = Detector::new(version != 0);
            self.checks_of_current = 0;
        }
    }

    /// The robot's health state: its drift test's, `uncalibrated` while the nominal is current.
    pub fn health_state(&self) -> HealthState {
        health_state(self.current, &self.detector)
    }

    /// The history as the protocol reports it.
    pub fn history(&self) -> Vec<VersionInfo> {
        self.versions
            .iter()
            .map(|v| VersionInfo {
                version: v.version,
                created_unix: v.created_unix,
                samples: v.samples,
                rms_position: v.rms_position,
                current: v.version == self.current,
                reason: v.reason.name().to_string(),
                check_rms: self.check_rms_of(v.version),
            })
            .collect()
    }
}

/// The data directory: the registry, the journal, and every robot rebuilt from them.
pub struct Store {
    dir: PathBuf,
    journal: Arc<File>,
    journal_path: PathBuf,
    models: Arc<File>,
    models_path: PathBuf,
    next_incarnation: u64,
    max_versions: usize,
    /// Robots by name.
    pub robots: HashMap<String, RobotStore>,
    /// `daemon.lock`, held (an exclusive `flock`) for the store's life: the kernel releases it
    /// when the process ends, however it ends.
    _lock: File,
}

/// What recovery found, for the log.
#[derive(Debug, Default)]
pub struct Recovery {
    /// Robots loaded.
    pub robots: usize,
    /// Samples replayed.
    pub samples: usize,
    /// Journal records skipped because their robot was removed.
    pub skipped: usize,
    /// Their bytes.
    pub skipped_bytes: u64,
    /// The highest incarnation among them: one the registry never handed out means the
    /// registry lost a robot (see [`Recovery::orphaned`]).
    pub max_skipped_incarnation: u64,
    /// Records of a robot the registry does not know although their incarnation is not older
    /// than the registry's next one: a registration the registry lost (kept, never compacted).
    pub orphaned: bool,
    /// Batch records replayed.
    pub batch_records: u64,
    /// Journal bytes before and after compaction, when it ran.
    pub compacted: Option<[u64; 2]>,
    /// Robots with damaged records in `quarantine/`, and how many each.
    pub damaged_robots: Vec<(String, u64)>,
    /// Bytes of torn tail cut from the journal.
    pub cut_bytes: u64,
    /// Damaged records in the middle of a log, quarantined.
    pub corrupt_records: usize,
    /// Their bytes, kept in `quarantine/`.
    pub quarantined_bytes: u64,
    /// The quarantine files written by this recovery.
    pub quarantine_files: Vec<PathBuf>,
    /// Why `registry.json` was not usable, when a copy stood in for it (and which).
    pub registry_fallback: Option<String>,
}

/// When [`Store::open`] compacts the journal (module doc).
#[derive(Clone, Copy, Debug)]
pub struct Compaction {
    /// Bytes of removed robots' records that make it worth it (if also a sixteenth of the file).
    pub dead_bytes: u64,
    /// Batch records that make it worth it.
    pub records: u64,
}

impl Default for Compaction {
    fn default() -> Self {
        Compaction {
            dead_bytes: COMPACT_DEAD_BYTES,
            records: COMPACT_RECORDS,
        }
    }
}

impl Store {
    /// Opens (creating if needed) the data directory and recovers every robot, keeping at most
    /// `max_versions` model versions per robot.
    pub fn open(dir: &Path, max_versions: usize) -> Result<(Store, Recovery), StoreError> {
        Self::open_with(dir, max_versions, Compaction::default())
    }

    /// [`Store::open`], compacting by `compaction`: the registry (or a copy standing in), the
    /// robots it names, both logs replayed (models first: a batch never depends on them, and
    /// versions replay in order), the journal compacted when due, and what was read back made
    /// durable before anything is answered from it.
    pub fn open_with(
        dir: &Path,
        max_versions: usize,
        compaction: Compaction,
    ) -> Result<(Store, Recovery), StoreError> {
        let lock = lock_data_dir(dir)?;
        let reg_path = dir.join("registry.json");
        let (reg, registry_fallback) = read_registry(dir, &reg_path)?;
        heal_registry_backup(dir, &reg_path)?;
        let mut robots = robots_of(&reg, &reg_path, max_versions)?;
        let mut rec = Recovery::default();
        let (models, models_path) = open_log(dir, "models.log", &mut robots, &mut rec)?;
        let (journal, journal_path) = open_log(dir, "journal.log", &mut robots, &mut rec)?;
        rec.orphaned = rec.skipped > 0 && rec.max_skipped_incarnation >= reg.next_incarnation;
        if rec.orphaned {
            tracing::error!(
                file = %journal_path.display(),
                "the journal holds records of a robot the registry does not know (its registration \
                 was lost with the registry's damaged generation); they are kept, and the journal \
                 is not compacted"
            );
        }
        let journal = compact_if_due(
            journal,
            &journal_path,
            &mut robots,
            &mut rec,
            &compaction,
            registry_fallback.is_none(),
        )?;
        // What was read back may have reached only the page cache (a killed daemon's last
        // writes): made durable before anything is answered from it, so that a retransmission
        // answered "duplicate" from it never rests on bytes a power loss would take.
        sync_durable(&models, &models_path).map_err(io(&models_path))?;
        sync_durable(&journal, &journal_path).map_err(io(&journal_path))?;
        rec.damaged_robots = mark_damaged(&dir.join("quarantine"), &mut robots);
        rec.robots = robots.len();
        rec.registry_fallback = registry_fallback;
        rec.samples = robots.values().map(|r| r.samples.len()).sum();
        Ok((
            Store {
                dir: dir.to_path_buf(),
                journal: Arc::new(journal),
                journal_path,
                models: Arc::new(models),
                models_path,
                next_incarnation: reg.next_incarnation,
                max_versions,
                robots,
                _lock: lock,
            },
            rec,
        ))
    }

    /// The batch journal, for its writer thread.
    pub fn journal(&self) -> (Arc<File>, PathBuf) {
        (self.journal.clone(), self.journal_path.clone())
    }

    /// The model journal (versions, rollbacks), for its writer thread: a small file of its own,
    /// so that making a new version durable does not wait for the batches' megabytes.
    pub fn models(&self) -> (Arc<File>, PathBuf) {
        (self.models.clone(), self.models_path.clone())
    }

    /// Makes everything appended durable (used at shutdown and in tests).
    pub fn sync(&self) -> Result<(), StoreError> {
        sync_durable(&self.journal, &self.journal_path).map_err(io(&self.journal_path))?;
        sync_durable(&self.models, &self.models_path).map_err(io(&self.models_path))
    }

    fn persist_registry(&self, next_incarnation: u64) -> Result<(), StoreError> {
        let mut robots: Vec<RegistryEntry> = self
            .robots
            .values()
            .map(|r| RegistryEntry {
                name: r.name.clone(),
                incarnation: r.incarnation,
                registered_unix: r.registered_unix,
                nominal: r.nominal_text.clone(),
                credential: None,
                verifier: Some(r.verifier.to_string()),
            })
            .collect();
        robots.sort_by(|a, b| a.name.cmp(&b.name));
        let mut file = RegistryFile {
            format: REGISTRY_FORMAT.into(),
            next_incarnation,
            robots,
            crc32: 0,
        };
        file.crc32 = file.checksum();
        let text = serde_json::to_vec_pretty(&file).expect("registry serialises");
        // Two copies of the same generation, one after the other, each replaced atomically: a
        // damaged copy falls back to the other with nothing lost, and a crash between the two
        // writes leaves registry.json whole and newer (it is read first).
        write_atomic(&self.dir.join("registry.json"), &text)?;
        write_atomic(&self.dir.join(REGISTRY_BACKUP), &text)
    }

    /// Rewrites every registry file (both copies, and the previous generation an older version
    /// kept) whose entries still hold credentials with their verifiers only, so that no
    /// credential stays on disk; `Ok(true)` if it rewrote any. A damaged file is left to
    /// recovery (its bytes, if quarantined, are kept as they were).
    pub fn migrate_registry(&self) -> Result<bool, StoreError> {
        let mut any = false;
        for name in ["registry.json", REGISTRY_BACKUP, REGISTRY_PREVIOUS] {
            let path = self.dir.join(name);
            let Ok(bytes) = std::fs::read(&path) else {
                continue;
            };
            let Ok(mut r) = RegistryFile::decode(&bytes) else {
                continue;
            };
            if !r.robots.iter().any(|e| e.credential.is_some()) {
                continue;
            }
            for e in &mut r.robots {
                let v = e.verifier().map_err(|why| StoreError::Corrupt {
                    file: path.display().to_string(),
                    reason: format!("robot {}: {why}", e.name),
                })?;
                (e.verifier, e.credential) = (Some(v.to_string()), None);
            }
            r.format = REGISTRY_FORMAT.into();
            r.crc32 = r.checksum();
            write_atomic(
                &path,
                &serde_json::to_vec_pretty(&r).expect("registry serialises"),
            )?;
            any = true;
        }
        Ok(any)
    }

    /// Registers a robot with its nominal model and verifier (a [`Credential`] gives its own);
    /// durable on return.
    pub fn register(
        &mut self,
        name: &str,
        nominal: &PoeModel,
        verifier: impl Into<PublicKey>,
    ) -> Result<(), StoreError> {
        let verifier = verifier.into();
        let e = RegistryEntry {
            name: name.to_string(),
            incarnation: self.next_incarnation,
            registered_unix: now_unix(),
            nominal: model_to_json(nominal),
            credential: None,
            verifier: Some(verifier.to_string()),
        };
        self.robots.insert(
            name.to_string(),
            RobotStore::new(&e, verifier, nominal.clone(), self.max_versions),
        );
        if let Err(err) = self.persist_registry(self.next_incarnation + 1) {
            self.robots.remove(name);
            return Err(err);
        }
        self.next_incarnation += 1;
        Ok(())
    }

    /// Removes a robot (durably, from the registry); its journal records are skipped from then
    /// on.
    pub fn remove(&mut self, name: &str) -> Result<bool, StoreError> {
        let Some(robot) = self.robots.remove(name) else {
            return Ok(false);
        };
        if let Err(e) = self.persist_registry(self.next_incarnation) {
            self.robots.insert(name.to_string(), robot);
            return Err(e);
        }
        Ok(true)
    }
}

/// Creates the data directory (mode 0700) if needed, tightens an existing one to its owner, and
/// takes `daemon.lock` (an exclusive, non-blocking `flock`), writing this process's id into it.
/// A second daemon on the same directory gets a clear error naming the holder.
/// Refuses a directory that is not this user's own (so that another user cannot have planted
/// it, nor read or change what is in it): it must be owned by the effective user, and is made
/// writable by nobody else. `what` names it in the message.
#[cfg(unix)]
pub fn check_own_dir(dir: &Path, what: &str) -> Result<(), StoreError> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(dir).map_err(io(dir))?;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if m.uid() != me {
        return Err(StoreError::NotOwn {
            dir: dir.display().to_string(),
            reason: format!(
                "the {what} is owned by user {} but this daemon runs as user {me}; another user could read or change it",
                m.uid()
            ),
        });
    }
    if m.mode() & 0o022 != 0 {
        // Ours, but others may write into it: close it (as the data directory is closed).
        use std::os::unix::fs::PermissionsExt;
        tracing::warn!(
            dir = %dir.display(),
            mode = format!("{:o}", m.mode() & 0o777),
            "the {what} was writable by other users; made 0700"
        );
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700)).map_err(io(dir))?;
    }
    Ok(())
}

/// Non-Unix: nothing to check.
#[cfg(not(unix))]
pub fn check_own_dir(_dir: &Path, _what: &str) -> Result<(), StoreError> {
    Ok(())
}

fn lock_data_dir(dir: &Path) -> Result<File, StoreError> {
    let mut builder = std::fs::DirBuilder::new();
    builder.recursive(true);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
    builder.create(dir).map_err(io(dir))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(dir).map_err(io(dir))?;
        // SAFETY: geteuid has no preconditions and cannot fail.
        if m.uid() != unsafe { libc::geteuid() } {
            return Err(StoreError::NotOwn {
                dir: dir.display().to_string(),
                reason: format!(
                    "the data directory is owned by user {}, not this daemon's; another user could read or change it",
                    m.uid()
                ),
            });
        }
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700)).map_err(io(dir))?;
    }
    let path = dir.join("daemon.lock");
    match hold_lock(&path, &std::process::id().to_string()).map_err(io(&path))? {
        Ok(f) => Ok(f),
        Err(holder) => Err(StoreError::Locked {
            dir: dir.display().to_string(),
            holder: holder.map_or("another process".into(), |h| format!("process {h}")),
        }),
    }
}

/// Takes an exclusive `flock` on `path` (created 0600 if missing; the kernel releases it however
/// the holder ends) and writes `note` into it. `Ok(Err(holder))` when another process holds it,
/// with what that one wrote, if anything.
pub(crate) fn hold_lock(path: &Path, note: &str) -> std::io::Result<Result<File, Option<String>>> {
    let mut f = private(OpenOptions::new().read(true).write(true).create(true)).open(path)?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = f.read_to_string(&mut holder);
            let holder = holder.trim();
            return Ok(Err((!holder.is_empty()).then(|| holder.to_string())));
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(e),
    }
    f.set_len(0)?;
    writeln!(f, "{note}")?;
    Ok(Ok(f))
}

/// `options` creating files with mode 0600 on Unix.
fn private(options: &mut OpenOptions) -> &mut OpenOptions {
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(options, 0o600);
    options
}

/// Tightens an existing state file to mode 0600 (files of an older daemon may be wider).
fn restrict(f: &File, path: &Path) -> Result<(), StoreError> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        f.set_permissions(std::fs::Permissions::from_mode(0o600))
            .map_err(io(path))?;
    }
    #[cfg(not(unix))]
    let _ = (f, path);
    Ok(())
}

/// Rewrites the journal as each robot's samples in [`KIND_SAMPLES`] records followed by its
/// [`KIND_DEDUP`] state (module doc); returns the new length. The old journal stays in place
/// until the new one is complete and durable. Also returns where each robot's sample bytes lie
/// in the new file, so that its samples can be read from there (and the old file freed).
#[allow(clippy::type_complexity)]
fn compact_journal(
    path: &Path,
    robots: &HashMap<String, RobotStore>,
) -> Result<(u64, HashMap<String, Vec<(usize, usize)>>), StoreError> {
    let mut placed: HashMap<String, Vec<(usize, usize)>> = HashMap::new();
    let mut pos = 0usize;
    let tmp = path.with_extension("log.compacting");
    let f = private(OpenOptions::new().write(true).create(true).truncate(true))
        .open(&tmp)
        .map_err(io(&tmp))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, &f);
    let mut names: Vec<&String> = robots.keys().collect();
    names.sort();
    for name in names {
        let r = &robots[name];
        let n = r.samples.n_joints;
        for bytes in r.samples.chunks() {
            let mut at = 0;
            while at < bytes.len() {
                // Whole records, up to CHUNK_BYTES.
                let (mut end, mut count) = (at, 0u32);
                while end < bytes.len() && (end == at || end - at < CHUNK_BYTES) {
                    let kind = u32::from_le_bytes(bytes[end..end + 4].try_into().expect("4 bytes"));
                    let flags =
                        u32::from_le_bytes(bytes[end + 4..end + 8].try_into().expect("4 bytes"));
                    end += compact_len_of(kind, flags, n);
                    count += 1;
                }
                let rec = frame(
                    KIND_SAMPLES,
                    r.incarnation,
                    SAMPLES_FIELDS + end - at,
                    |b| {
                        b.extend_from_slice(&(n as u32).to_le_bytes());
                        b.extend_from_slice(&count.to_le_bytes());
                        b.extend_from_slice(&bytes[at..end]);
                    },
                );
                w.write_all(&rec).map_err(io(&tmp))?;
                // After the frame's 12 bytes, kind and incarnation (9), joints and count (8).
                placed
                    .entry(name.clone())
                    .or_default()
                    .push((pos + 29, pos + rec.len()));
                pos += rec.len();
                at = end;
            }
        }
        // The recent checks, under a client id no client has (the deduplication state that
        // follows replaces their sequences).
        for (i, batch) in r.checks.iter().enumerate() {
            let recs: Vec<SampleRecord> = batch.iter().map(SampleRecord::from_sample).collect();
            let rec = check_record(r.incarnation, u64::MAX, i as u64 + 1, n, &recs);
            w.write_all(&rec).map_err(io(&tmp))?;
            pos += rec.len();
        }
        let dedup = r.dedup_record();
        w.write_all(&dedup).map_err(io(&tmp))?;
        pos += dedup.len();
    }
    w.flush().map_err(io(&tmp))?;
    drop(w);
    f.sync_all().map_err(io(&tmp))?;
    let len = f.metadata().map_err(io(&tmp))?.len();
    std::fs::rename(&tmp, path).map_err(io(path))?;
    if let Some(dir) = path.parent() {
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io(dir))?;
    }
    debug_assert_eq!(len as usize, pos);
    Ok((len, placed))
}

/// `quarantine/<stem>.bin`, or `<stem>.<k>.bin` with the first free k: a quarantined file is
/// never overwritten (a later record at the same offset may be damaged too).
fn quarantine_path(qdir: &Path, stem: &str) -> PathBuf {
    let first = qdir.join(format!("{stem}.bin"));
    if !first.exists() {
        return first;
    }
    (1u32..)
        .map(|k| qdir.join(format!("{stem}.{k}.bin")))
        .find(|p| !p.exists())
        .expect("a free name")
}

/// Marks the robots that have damaged records in `quarantine/` (by the incarnation in each
/// quarantined record's header, where it is still readable) and logs each; returns them.
fn mark_damaged(qdir: &Path, robots: &mut HashMap<String, RobotStore>) -> Vec<(String, u64)> {
    let Ok(entries) = std::fs::read_dir(qdir) else {
        return Vec::new();
    };
    let by_incarnation: HashMap<u64, String> = robots
        .values()
        .map(|r| (r.incarnation, r.name.clone()))
        .collect();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !(name.starts_with("journal.log.") || name.starts_with("models.log.")) {
            continue;
        }
        // The magic is not required: a flip may have hit it (the record is quarantined for a
        // reason), and the incarnation after it still names the robot. A flip in the
        // incarnation itself names nobody, or (rarely) another robot, marked for review.
        let mut head = [0u8; 21];
        let readable = File::open(e.path()).and_then(|mut f| f.read_exact(&mut head));
        if readable.is_err() {
            continue;
        }
        let incarnation = u64::from_le_bytes(head[13..21].try_into().expect("8 bytes"));
        if let Some(r) = by_incarnation
            .get(&incarnation)
            .and_then(|n| robots.get_mut(n))
        {
            r.damaged_records += 1;
        }
    }
    let mut damaged: Vec<(String, u64)> = robots
        .values()
        .filter(|r| r.damaged_records > 0)
        .map(|r| (r.name.clone(), r.damaged_records))
        .collect();
    damaged.sort();
    for (robot, records) in &damaged {
        tracing::error!(
            robot = %robot,
            records,
            quarantine = %qdir.display(),
            "robot marked damaged: some of its samples or versions are in quarantine, not in its store"
        );
    }
    damaged
}

/// What [`verify`] found in a data directory.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Verification {
    /// `registry.json`: `"ok"`, `"missing"` or why it is damaged.
    pub registry: String,
    /// Whether `registry.backup.json` (the second copy) is there and sound.
    pub registry_backup_ok: bool,
    /// Per log (`journal.log`, `models.log`).
    pub logs: Vec<LogVerification>,
}

/// One log's records, as [`verify`] read them.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct LogVerification {
    /// The file's name.
    pub file: String,
    /// Bytes in it.
    pub bytes: u64,
    /// Records whose framing and checksum hold.
    pub records: u64,
    /// Damaged stretches followed by valid records: `[offset, length]` each.
    pub corrupt: Vec<[u64; 2]>,
    /// Bytes after the last valid record (a torn write).
    pub torn_tail: u64,
}

impl Verification {
    /// `true` when anything acknowledged was damaged: the registry, or a record with valid
    /// records after it. (A torn tail alone is what a crash during a write leaves.)
    pub fn damaged(&self) -> bool {
        !(self.registry == "ok" || self.registry == "missing")
            || self.logs.iter().any(|l| !l.corrupt.is_empty())
    }
}

/// Checks a data directory without changing it (a running daemon may hold it): the registry's
/// checksum and each log's framing and checksums, resynchronising after damage as recovery does.
pub fn verify(dir: &Path) -> Result<Verification, StoreError> {
    let mut v = Verification {
        registry: match std::fs::read(dir.join("registry.json")) {
            Ok(b) => match RegistryFile::decode(&b) {
                Ok(_) => "ok".into(),
                Err(why) => why,
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => "missing".into(),
            Err(e) => return Err(io(&dir.join("registry.json"))(e)),
        },
        registry_backup_ok: std::fs::read(dir.join(REGISTRY_BACKUP))
            .is_ok_and(|b| RegistryFile::decode(&b).is_ok()),
        logs: Vec::new(),
    };
    for name in ["journal.log", "models.log"] {
        let path = dir.join(name);
        let data = match std::fs::read(&path) {
            Ok(d) => d,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(io(&path)(e)),
        };
        let mut l = LogVerification {
            file: name.into(),
            bytes: data.len() as u64,
            ..Default::default()
        };
        let (mut at, mut good) = (0, 0);
        while at < data.len() {
            match framed(&data, at) {
                Some(end) => {
                    l.records += 1;
                    at = end;
                    good = end;
                }
                None => match resync(&data, at) {
                    Some(next) => {
                        l.corrupt.push([at as u64, (next - at) as u64]);
                        at = next;
                    }
                    None => break,
                },
            }
        }
        // Zeros after the last record are an in-place writer's free space.
        l.torn_tail = if zero_tail(&data, good) {
            0
        } else {
            (data.len() - good) as u64
        };
        v.logs.push(l);
    }
    Ok(v)
}

/// What [`replay`] found in a log.
struct Scan {
    /// End of the last valid record: what follows is a torn tail.
    good: usize,
    /// Damaged stretches before `good`, as `[start, end)` byte ranges.
    corrupt: Vec<(usize, usize)>,
}

/// The end of the record at `at` when it is framed right and its checksum holds.
fn framed(data: &[u8], at: usize) -> Option<usize> {
    let u32_at = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
    if at + FRAME > data.len() || u32_at(at) != MAGIC {
        return None;
    }
    let len = u32_at(at + 4) as usize;
    let body = at + FRAME;
    (len >= PREFIX
        && body + len <= data.len()
        && crc32fast::hash(&data[body..body + len]) == u32_at(at + 8))
    .then_some(body + len)
}

/// The next offset after `from` where a valid record starts, if any.
fn resync(data: &[u8], from: usize) -> Option<usize> {
    let magic = MAGIC.to_le_bytes();
    (from + 1..data.len().saturating_sub(11))
        .filter(|&p| data[p..p + 4] == magic)
        .find(|&p| framed(data, p).is_some())
}

/// A damaged file's error.
fn corrupt(file: &Path, reason: String) -> StoreError {
    StoreError::Corrupt {
        file: file.display().to_string(),
        reason,
    }
}

/// The registry, or its backup copy (or the previous generation's) when it is damaged, which
/// is then quarantined; with what stood in, for `status`.
fn read_registry(
    dir: &Path,
    reg_path: &Path,
) -> Result<(RegistryFile, Option<String>), StoreError> {
    let mut registry_fallback = None;
    let reg = match std::fs::read(reg_path) {
        Ok(b) => {
            if let Ok(f) = File::open(reg_path) {
                restrict(&f, reg_path)?;
            }
            match RegistryFile::decode(&b) {
                Ok(r) => r,
                Err(why) => {
                    // The backup copy (the same generation) stands in, or else the previous
                    // generation an older version kept; the damaged file is kept aside.
                    let mut tried = Vec::new();
                    let mut found = None;
                    for name in [REGISTRY_BACKUP, REGISTRY_PREVIOUS] {
                        match std::fs::read(dir.join(name))
                            .map_err(|e| e.to_string())
                            .and_then(|p| RegistryFile::decode(&p).map(|r| (r, p)))
                        {
                            Ok(ok) => {
                                found = Some((name, ok));
                                break;
                            }
                            Err(e) => tried.push(format!("{name}: {e}")),
                        }
                    }
                    let Some((used, (prev, prev_bytes))) = found else {
                        return Err(corrupt(
                            reg_path,
                            format!(
                                "{why}; and no copy can stand in for it ({})",
                                tried.join("; ")
                            ),
                        ));
                    };
                    let qdir = dir.join("quarantine");
                    std::fs::create_dir_all(&qdir).map_err(io(&qdir))?;
                    let q = quarantine_path(&qdir, &format!("registry.json.{}", now_unix()));
                    write_atomic(&q, &b)?;
                    tracing::error!(
                        file = %reg_path.display(),
                        error = %why,
                        used,
                        quarantine = %q.display(),
                        "registry.json is damaged: using its copy{}",
                        if used == REGISTRY_PREVIOUS {
                            " of the previous generation: a registration or removal made just before may be lost"
                        } else {
                            " (the same generation: nothing lost)"
                        }
                    );
                    registry_fallback = Some(format!("{why}; {used} used"));
                    // Sound again from here on; the damaged bytes are in quarantine.
                    write_atomic(reg_path, &prev_bytes)?;
                    prev
                }
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => RegistryFile {
            format: REGISTRY_FORMAT.into(),
            next_incarnation: 1,
            robots: Vec::new(),
            crc32: 0,
        },
        Err(e) => return Err(io(reg_path)(e)),
    };
    Ok((reg, registry_fallback))
}

/// Heals the registry's backup copy when it is missing (an older data directory, a crash
/// between the two writes), damaged or stale.
fn heal_registry_backup(dir: &Path, reg_path: &Path) -> Result<(), StoreError> {
    if let Ok(current) = std::fs::read(reg_path) {
        let backup = dir.join(REGISTRY_BACKUP);
        if std::fs::read(&backup).ok().as_deref() != Some(&current[..]) {
            write_atomic(&backup, &current)?;
        }
    }
    Ok(())
}

/// The registered robots, each with its nominal model and verifier, before any log is read.
fn robots_of(
    reg: &RegistryFile,
    reg_path: &Path,
    max_versions: usize,
) -> Result<HashMap<String, RobotStore>, StoreError> {
    let mut robots = HashMap::new();
    for e in &reg.robots {
        let nominal = parse_model(
            &e.nominal,
            &format!("{} (robot {})", reg_path.display(), e.name),
        )
        .map_err(|err| corrupt(reg_path, err.to_string()))?;
        let verifier = e
            .verifier()
            .map_err(|err| corrupt(reg_path, format!("robot {}: {err}", e.name)))?;
        robots.insert(
            e.name.clone(),
            RobotStore::new(e, verifier, nominal, max_versions),
        );
    }
    Ok(robots)
}

/// Opens log `name`, replays it into `robots`, quarantines damaged records in its middle and
/// cuts a torn tail.
fn open_log(
    dir: &Path,
    name: &str,
    robots: &mut HashMap<String, RobotStore>,
    rec: &mut Recovery,
) -> Result<(File, PathBuf), StoreError> {
    let path = dir.join(name);
    let mut f = private(OpenOptions::new().read(true).append(true).create(true))
        .open(&path)
        .map_err(io(&path))?;
    restrict(&f, &path)?;
    let mapped = Arc::new(MappedLog::map(&f).map_err(io(&path))?);
    let data = mapped.bytes();
    let scan = {
        let mut by_incarnation: HashMap<u64, &mut RobotStore> =
            robots.values_mut().map(|r| (r.incarnation, r)).collect();
        replay(data, Some(&mapped), &mut by_incarnation, rec)
    };
    if !scan.corrupt.is_empty() {
        let qdir = dir.join("quarantine");
        std::fs::create_dir_all(&qdir).map_err(io(&qdir))?;
        for &(a, b) in &scan.corrupt {
            let q = quarantine_path(&qdir, &format!("{name}.{a}"));
            write_atomic(&q, &data[a..b])?;
            tracing::error!(
                file = %path.display(),
                offset = a,
                bytes = b - a,
                quarantine = %q.display(),
                "a damaged record in the middle of the log: quarantined, the records after it kept"
            );
            rec.corrupt_records += 1;
            rec.quarantined_bytes += (b - a) as u64;
            rec.quarantine_files.push(q);
        }
        // The log without the damaged records (and without a torn tail).
        let mut kept = Vec::with_capacity(scan.good);
        let mut at = 0;
        for &(a, b) in &scan.corrupt {
            kept.extend_from_slice(&data[at..a]);
            at = b;
        }
        kept.extend_from_slice(&data[at..scan.good]);
        write_atomic(&path, &kept)?;
        f = private(OpenOptions::new().read(true).append(true))
            .open(&path)
            .map_err(io(&path))?;
        rec.cut_bytes += (data.len() - scan.good) as u64;
        return Ok((f, path));
    }
    let good = scan.good;
    let mut cut = data.len() as u64 - good as u64;
    if cut > 0 {
        if zero_tail(data, good) {
            // Free space an in-place writer zeroed ahead: cut off, and nothing was lost.
            tracing::debug!(file = %path.display(), bytes = cut, "preallocated space released");
            cut = 0;
        } else {
            tracing::warn!(
                file = %path.display(),
                offset = good,
                bytes = cut,
                "cutting a torn tail"
            );
        }
        f.set_len(good as u64).map_err(io(&path))?;
        sync_durable(&f, &path).map_err(io(&path))?;
    }
    rec.cut_bytes += cut;
    Ok((f, path))
}

/// Compacts the journal when it holds many batch records or much dead space and its registry
/// is sound; the journal to go on with.
fn compact_if_due(
    mut journal: File,
    journal_path: &Path,
    robots: &mut HashMap<String, RobotStore>,
    rec: &mut Recovery,
    compaction: &Compaction,
    registry_sound: bool,
) -> Result<File, StoreError> {
    let journal_len = journal.metadata().map_err(io(journal_path))?.len();
    let dead = rec.skipped_bytes >= compaction.dead_bytes && rec.skipped_bytes * 4 >= journal_len;
    if !rec.orphaned && registry_sound && (dead || rec.batch_records >= compaction.records) {
        drop(journal);
        // Compaction only saves space and time: when it fails (a full disk, say), the
        // daemon starts on the journal as it is, and says so.
        let compacted = compact_journal(journal_path, robots);
        if let Err(e) = &compacted {
            let _ = std::fs::remove_file(journal_path.with_extension("log.compacting"));
            tracing::error!(
                file = %journal_path.display(),
                error = %e,
                "journal compaction failed; starting on the journal as it is"
            );
        }
        journal = private(OpenOptions::new().read(true).append(true))
            .open(journal_path)
            .map_err(io(journal_path))?;
        if let Ok((after, mut placed)) = compacted {
            tracing::info!(
                file = %journal_path.display(),
                before = journal_len,
                after,
                "journal compacted"
            );
            rec.compacted = Some([journal_len, after]);
            // The samples are read from the new file from now on, so that the old one (its
            // removed robots' bytes among them) is freed now, not at the next start.
            let map = Arc::new(MappedLog::map(&journal).map_err(io(journal_path))?);
            for (name, r) in robots.iter_mut() {
                let ranges = placed.remove(name).unwrap_or_default();
                let n: usize = ranges
                    .iter()
                    .map(|&(a, b)| {
                        compact_walk(&map.bytes()[a..b], r.samples.n_joints).unwrap_or(0)
                    })
                    .sum();
                if n != r.samples.len() {
                    return Err(corrupt(
                        journal_path,
                        format!(
                            "the compacted journal holds {n} samples of robot {name}, not {}",
                            r.samples.len()
                        ),
                    ));
                }
                r.samples.mapped = ranges
                    .into_iter()
                    .map(|(a, b)| (map.clone(), a, b))
                    .collect();
                r.samples.sealed = Vec::new();
                r.samples.open = Vec::new();
            }
        }
    }
    Ok(journal)
}

/// Replays log records into the robots, stepping over damaged ones (module doc).
fn replay(
    data: &[u8],
    map: Option<&Arc<MappedLog>>,
    robots: &mut HashMap<u64, &mut RobotStore>,
    rec: &mut Recovery,
) -> Scan {
    let mut scan = Scan {
        good: 0,
        corrupt: Vec::new(),
    };
    let mut at = 0;
    while at < data.len() {
        match replay_one(data, map, at, robots, rec) {
            Some(end) => {
                at = end;
                scan.good = end;
            }
            None => {
                reserve_version(data, at, robots);
                match resync(data, at) {
                    Some(next) => {
                        scan.corrupt.push((at, next));
                        at = next;
                    }
                    None => break,
                }
            }
        }
    }
    scan
}

/// A damaged record that still reads as a model version of a known robot (its header is intact;
/// the damage is elsewhere) keeps its version number from being handed out again: a version a
/// client was answered must never name another model.
fn reserve_version(data: &[u8], at: usize, robots: &mut HashMap<u64, &mut RobotStore>) {
    let body = at + FRAME;
    if data.len() < body + PREFIX + 4
        || data[at..at + 4] != MAGIC.to_le_bytes()
        || data[body] != KIND_VERSION
    {
        return;
    }
    let incarnation = u64::from_le_bytes(data[body + 1..body + 9].try_into().expect("8 bytes"));
    let version = u32::from_le_bytes(
        data[body + PREFIX..body + PREFIX + 4]
            .try_into()
            .expect("4 bytes"),
    );
    if let Some(r) = robots.get_mut(&incarnation) {
        r.next_version = r.next_version.max(version.saturating_add(1));
    }
}

/// Replays the record at `at`; returns its end, or `None` when it is damaged (nothing of it is
/// applied).
fn replay_one(
    data: &[u8],
    map: Option<&Arc<MappedLog>>,
    at: usize,
    robots: &mut HashMap<u64, &mut RobotStore>,
    rec: &mut Recovery,
) -> Option<usize> {
    let u32_at = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
    let u64_at = |at: usize| u64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"));
    {
        let end = framed(data, at)?;
        let body = at + FRAME;
        let (kind, incarnation) = (data[body], u64_at(body + 1));
        let p = body + PREFIX;
        let Some(robot) = robots.get_mut(&incarnation) else {
            rec.skipped += 1;
            rec.skipped_bytes += (end - at) as u64;
            rec.max_skipped_incarnation = rec.max_skipped_incarnation.max(incarnation);
            return Some(end);
        };
        let ok = match kind {
            KIND_BATCH if end - p >= BATCH_FIELDS => {
                let (client, sequence) = (u64_at(p), u64_at(p + 8));
                let (n_joints, count) = (u32_at(p + 16) as usize, u32_at(p + 20) as usize);
                // The checksum vouches for the bytes and every record was validated before it
                // was written, so replay only walks the records' framing (a full decode and
                // validation of every sample made a restart cost seconds per million).
                let ok = n_joints == robot.nominal.dof()
                    && compact_walk(&data[p + BATCH_FIELDS..end], n_joints) == Some(count);
                if ok {
                    rec.batch_records += 1;
                    if !robot.is_duplicate(client, sequence) {
                        let compact = &data[p + BATCH_FIELDS..end];
                        robot.apply_batch(client, sequence, compact, count, map);
                    }
                }
                ok
            }
            KIND_CHECK if end - p >= BATCH_FIELDS => {
                let (client, sequence) = (u64_at(p), u64_at(p + 8));
                let (n_joints, count) = (u32_at(p + 16) as usize, u32_at(p + 20) as usize);
                let compact = &data[p + BATCH_FIELDS..end];
                let ok = n_joints == robot.nominal.dof()
                    && compact_walk(compact, n_joints) == Some(count);
                if ok && !robot.is_duplicate(client, sequence) {
                    let d = batch_digest(n_joints, compact) ^ CHECK_DIGEST_SALT;
                    robot.apply_check(client, sequence, compact, d);
                }
                ok
            }
            KIND_TRIM if end - p == 8 => {
                robot.apply_trim(u64_at(p));
                true
            }
            KIND_POINT if end - p == 65 => {
                let f =
                    |at: usize| f64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"));
                match state_of(data[p + 48]) {
                    Some(state) => {
                        let rot = f(p + 40);
                        let point = AccuracyPoint {
                            unix: u64_at(p),
                            version: u32_at(p + 8),
                            count: u32_at(p + 12),
                            rms: f(p + 16),
                            max: f(p + 24),
                            mean: f(p + 32),
                            rotation_rms: (!rot.is_nan()).then_some(rot),
                            state: state_name(state).to_string(),
                        };
                        let d = Detector {
                            state,
                            up: f(p + 49),
                            down: f(p + 57),
                        };
                        robot.apply_point(point, d);
                        true
                    }
                    None => false,
                }
            }
            KIND_POLICY => match serde_json::from_slice::<RobotPolicy>(&data[p..end]) {
                Ok(policy) => {
                    robot.policy = policy;
                    true
                }
                Err(_) => false,
            },
            KIND_SAMPLES if end - p >= SAMPLES_FIELDS => {
                let (n_joints, count) = (u32_at(p) as usize, u32_at(p + 4) as usize);
                let ok = n_joints == robot.nominal.dof()
                    && compact_walk(&data[p + SAMPLES_FIELDS..end], n_joints) == Some(count);
                if ok {
                    let compact = &data[p + SAMPLES_FIELDS..end];
                    robot.samples.extend_from(map, compact, count);
                    robot.ever += count as u64;
                }
                ok
            }
            KIND_DEDUP => robot.restore_dedup(&data[p..end]).is_some(),
            KIND_VERSION if end - p >= 36 => {
                let ml = u32_at(p + 28) as usize;
                let model = data
                    .get(p + 32..p + 32 + ml)
                    .and_then(|b| std::str::from_utf8(b).ok());
                match model {
                    Some(m) => {
                        let rms =
                            f64::from_le_bytes(data[p + 20..p + 28].try_into().expect("8 bytes"));
                        // The reason byte follows the report (absent in older records).
                        let report_end = data.get(p + 32 + ml..p + 36 + ml).map(|b| {
                            p + 36 + ml + u32::from_le_bytes(b.try_into().expect("4")) as usize
                        });
                        let reason = match report_end.and_then(|e| (e < end).then(|| data[e])) {
                            Some(1) => Reason::Drift,
                            _ => Reason::Requested,
                        };
                        let ever = report_end.filter(|e| e + 9 <= end).map(|e| u64_at(e + 1));
                        robot.apply_version(StoredVersion {
                            version: u32_at(p),
                            created_unix: u64_at(p + 4),
                            samples: u64_at(p + 12),
                            rms_position: (!rms.is_nan()).then_some(rms),
                            model: m.to_string(),
                            reason,
                            ever,
                        });
                        true
                    }
                    None => false,
                }
            }
            KIND_CURRENT if end - p == 4 => {
                let v = u32_at(p);
                if robot.version(v).is_some() {
                    robot.current = v;
                }
                true
            }
            _ => false,
        };
        ok.then_some(end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use poe_calib_proto::builtin;

    #[test]
    fn remembered_clients_are_bounded_and_the_recent_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let (mut st, _) = Store::open(dir.path(), 10).unwrap();
        st.register("r1", &builtin::puma560_nominal(), Credential::random())
            .unwrap();
        let recs = records(1);
        let n = MAX_DEDUP_CLIENTS as u64 + 100;
        for client in 1..=n {
            assert!(push(&mut st, "r1", client, 1, &recs));
        }
        let r = &st.robots["r1"];
        assert_eq!(r.dedup_clients(), MAX_DEDUP_CLIENTS);
        assert_eq!(r.samples.len() as u64, n);
        assert!(r.is_duplicate(n, 1), "the latest client is remembered");
        assert!(!r.is_duplicate(1, 1), "the oldest was forgotten");
    }

    #[test]
    fn the_data_directory_is_locked_and_private() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let (mut st, _) = Store::open(&data, 10).unwrap();
        let credential = Credential::random();
        st.register("r1", &builtin::puma560_nominal(), credential)
            .unwrap();
        let second = Store::open(&data, 10)
            .err()
            .expect("a second open must fail");
        let msg = second.to_string();
        assert!(
            matches!(second, StoreError::Locked { .. })
                && msg.contains(&format!("process {}", std::process::id()))
                && msg.contains("daemon.lock"),
            "{msg}"
        );
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&data), 0o700);
        for f in ["registry.json", "journal.log", "models.log", "daemon.lock"] {
            assert_eq!(mode(&data.join(f)), 0o600, "{f}");
        }
        drop(st);
        // The lock goes with its holder; an older, wider directory is tightened on open.
        std::fs::set_permissions(&data, std::fs::Permissions::from_mode(0o755)).unwrap();
        std::fs::set_permissions(
            data.join("journal.log"),
            std::fs::Permissions::from_mode(0o644),
        )
        .unwrap();
        let (st, _) = Store::open(&data, 10).unwrap();
        assert_eq!(
            st.robots["r1"].verifier,
            credential.verifier(),
            "the verifier is durable"
        );
        assert_eq!(mode(&data), 0o700);
        assert_eq!(mode(&data.join("journal.log")), 0o600);
    }

    /// Poses, and every third a position with its own sigma: both compact layouts.
    fn records(n: usize) -> Vec<SampleRecord> {
        let m = builtin::puma560_actual();
        (0..n)
            .map(|i| {
                let q: Vec<f64> = (0..6).map(|j| ((i * 7 + j) as f64).sin()).collect();
                if i % 3 == 2 {
                    return SampleRecord::from_sample(&Sample::new(
                        &q,
                        poe_calib_proto::Target::Position {
                            position: m.forward(&q).trans,
                            point: nalgebra::Vector3::new(1.0, -2.0, 3.5),
                        },
                        Some(poe_calib_proto::Sigma::default()),
                    ));
                }
                SampleRecord::from_sample(&Sample::new(
                    &q,
                    poe_calib_proto::Target::Pose(m.forward(&q)),
                    None,
                ))
            })
            .collect()
    }

    fn decoded(recs: &[SampleRecord]) -> Vec<Sample> {
        recs.iter()
            .enumerate()
            .map(|(i, r)| r.to_sample(i, 6).unwrap())
            .collect()
    }

    fn push(st: &mut Store, robot: &str, client: u64, seq: u64, recs: &[SampleRecord]) -> bool {
        let r = st.robots.get_mut(robot).unwrap();
        match r.stage(client, seq, 6, recs, 0) {
            Some(rec) => {
                assert_eq!(r.pending_gen(client, seq), Some(0));
                let (j, p) = st.journal();
                append(&j, &p, [&rec[..]]).unwrap();
                st.robots
                    .get_mut(robot)
                    .unwrap()
                    .commit_batch(client, seq, &rec, recs.len());
                true
            }
            None => false,
        }
    }

    #[test]
    fn versions_written_in_place_change_no_file_size_and_read_back_without_a_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let models = dir.path().join("models.log");
        let mut versions = Vec::new();
        {
            let (mut st, _) = Store::open(dir.path(), 100).unwrap();
            st.register("r1", &nominal, Credential::random()).unwrap();
            let mut log = LogFile::in_place(&models).unwrap();
            let size = || std::fs::metadata(&models).unwrap().len();
            let mut sizes = Vec::new();
            for k in 0..5u64 {
                let r = st.robots.get_mut("r1").unwrap();
                let (v, rec) = r.prepare_version(&nominal, "{}", k, None, Reason::Requested, 0);
                versions.push(v.version);
                r.commit_version(v);
                log.write([&rec[..]]).unwrap();
                log.sync().unwrap();
                sizes.push(size());
            }
            // The first write zeroed space ahead; the others wrote into it.
            assert_eq!(sizes[0], PREALLOCATE, "{sizes:?}");
            assert!(sizes.iter().all(|&s| s == sizes[0]), "{sizes:?}");
            // A group that failed is zeroed again: the log ends where it did.
            let end = log.end().unwrap();
            log.write([&b"half a record"[..]]).unwrap();
            log.cut_to(end).unwrap();
            assert_eq!(log.end().unwrap(), end);
        }
        let v = verify(dir.path()).unwrap();
        let m = v.logs.iter().find(|l| l.file == "models.log").unwrap();
        assert_eq!(
            (m.records, m.torn_tail),
            (5, 0),
            "zeros are free space, not damage"
        );
        let (st, rec) = Store::open(dir.path(), 100).unwrap();
        assert_eq!(rec.cut_bytes, 0, "nothing was torn");
        let kept: Vec<u32> = st.robots["r1"]
            .history()
            .iter()
            .map(|h| h.version)
            .collect();
        for v in &versions {
            assert!(kept.contains(v), "version {v} read back: {kept:?}");
        }
        assert!(
            std::fs::metadata(&models).unwrap().len() < PREALLOCATE,
            "a restart releases the free space"
        );
    }

    #[test]
    fn journal_survives_reopen_dedups_and_cuts_a_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("r1", &nominal, Credential::random()).unwrap();
            st.register("r2", &nominal, Credential::random()).unwrap();
            let recs = records(5);
            assert!(push(&mut st, "r1", 9, 1, &recs));
            assert!(
                !push(&mut st, "r1", 9, 1, &recs),
                "a retransmission is not stored again"
            );
            assert!(push(&mut st, "r2", 9, 1, &recs[..1]));
            assert!(push(&mut st, "r1", 9, 2, &recs[..2]));
            st.sync().unwrap();
        }
        let journal = dir.path().join("journal.log");
        let full = std::fs::metadata(&journal).unwrap().len();
        // Tear the last record (r1's second batch) in half.
        OpenOptions::new()
            .write(true)
            .open(&journal)
            .unwrap()
            .set_len(full - 100)
            .unwrap();
        let (st, rec) = Store::open(dir.path(), 10).unwrap();
        assert!(rec.cut_bytes > 0);
        let r = &st.robots["r1"];
        assert_eq!(
            r.samples.decode(),
            decoded(&records(5)),
            "replay decodes what ingest decoded"
        );
        assert!(r.is_duplicate(9, 1));
        assert!(
            !r.is_duplicate(9, 2),
            "the torn batch is not stored, so not a duplicate"
        );
        assert_eq!(st.robots["r2"].samples.len(), 1);
        assert!(
            std::fs::metadata(&journal).unwrap().len() < full - 100,
            "the torn tail was cut"
        );
    }

    fn compact_now() -> Compaction {
        Compaction {
            dead_bytes: 1,
            records: 1,
        }
    }

    #[test]
    fn compaction_keeps_samples_order_and_deduplication_and_drops_removed_robots() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let recs = records(40);
        let journal = dir.path().join("journal.log");
        let before = {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            for r in ["r1", "r2", "gone"] {
                st.register(r, &nominal, Credential::random()).unwrap();
            }
            for k in 0..20u64 {
                let part = &recs[(k as usize * 2)..(k as usize * 2 + 2)];
                assert!(push(&mut st, "r1", 9 + k % 2, 1 + k / 2, part));
                assert!(push(&mut st, "gone", 5, 1 + k, &recs));
            }
            assert!(push(&mut st, "r2", 7, 3, &recs[..3]));
            assert!(st.remove("gone").unwrap());
            st.sync().unwrap();
            std::fs::metadata(&journal).unwrap().len()
        };
        let (st, rec) = Store::open_with(dir.path(), 10, compact_now()).unwrap();
        let [was, now] = rec.compacted.expect("compacted");
        assert_eq!(was, before);
        assert!(
            now < before / 10,
            "removed robot dropped: {now} of {before} bytes"
        );
        assert_eq!(std::fs::metadata(&journal).unwrap().len(), now);
        let check = |st: &Store| {
            let r1 = &st.robots["r1"];
            assert_eq!(
                r1.samples.decode(),
                decoded(&recs),
                "every sample, in order"
            );
            assert_eq!(r1.batches, 20);
            for k in 0..20u64 {
                assert_eq!(r1.seen(9 + k % 2, 1 + k / 2), Seen::Stored, "batch {k}");
            }
            assert_eq!(r1.seen(9, 11), Seen::New);
            assert_eq!(r1.seen(11, 1), Seen::New);
            assert!(st.robots["r2"].is_duplicate(7, 3));
            assert!(!st.robots.contains_key("gone"));
        };
        check(&st);
        assert_eq!(st.robots["r2"].samples.decode(), decoded(&recs[..3]));
        // A batch whose content r1 holds is a repeat, whoever sends it (the digests survived).
        let mut st = st;
        let r1 = st.robots.get_mut("r1").unwrap();
        assert!(matches!(
            r1.stage_unique(77, 1, 6, &recs[38..40], 0, false),
            Some(Staged::Held(None))
        ));
        // New batches after the compaction append as usual; the next start does not compact
        // again (the policy's own thresholds are far off) and replays no batch record twice.
        assert!(push(&mut st, "r2", 7, 4, &recs[3..5]));
        st.sync().unwrap();
        drop(st);
        let (st, rec) = Store::open(dir.path(), 10).unwrap();
        assert_eq!(rec.compacted, None);
        assert_eq!(
            rec.batch_records, 1,
            "only the batch written after the compaction"
        );
        check(&st);
        assert_eq!(st.robots["r2"].samples.decode(), decoded(&recs[..5]));
        assert!(st.robots["r2"].is_duplicate(7, 4));
    }

    /// Check batches, accuracy points, a policy, a trim and a version's reason and sample
    /// count replay as they were, and compaction keeps what replay would give.
    #[test]
    fn drift_records_replay_and_survive_compaction() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let recs = records(30);
        let point = |version: u32, rms: f64, state: &str| AccuracyPoint {
            unix: 1_800_000_000,
            version,
            count: 5,
            rms,
            max: 2.0 * rms,
            mean: 0.9 * rms,
            rotation_rms: (version > 0).then_some(1e-3),
            state: state.into(),
        };
        let drifting = Detector {
            state: HealthState::Drifting,
            up: 3.5,
            down: 0.25,
        };
        {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("r", &nominal, Credential::random()).unwrap();
            assert!(push(&mut st, "r", 1, 1, &recs[..20]));
            let (j, jp) = st.journal();
            let (m, mp) = st.models();
            let r = st.robots.get_mut("r").unwrap();
            // A check batch: its samples are checks, not fitting samples.
            let rec = check_record(r.incarnation, 1, 2, 6, &recs[20..25]);
            append(&j, &jp, [&rec[..]]).unwrap();
            r.commit_batch(1, 2, &rec, 5);
            assert_eq!(r.samples.len(), 20);
            assert_eq!(r.checks.len(), 1);
            // A version from a drift, with the count of samples stored when it started.
            let (v, vrec) = r.prepare_version(&nominal, "{}", 20, Some(0.5), Reason::Drift, 20);
            append(&m, &mp, [&vrec[..]]).unwrap();
            r.commit_version(v);
            let prec = r.point_record(&point(1, 0.7, "drifting"), &drifting);
            append(&m, &mp, [&prec[..]]).unwrap();
            r.apply_point(point(1, 0.7, "drifting"), drifting);
            let policy = RobotPolicy {
                keep: Some(12),
                ..Default::default()
            };
            let pol = r.policy_record(&policy);
            append(&m, &mp, [&pol[..]]).unwrap();
            r.policy = policy;
            // The oldest 8 samples are trimmed; 5 more arrive after.
            let trim = r.trim_record(8);
            append(&j, &jp, [&trim[..]]).unwrap();
            r.apply_trim(8);
            assert!(push(&mut st, "r", 1, 3, &recs[25..30]));
            st.sync().unwrap();
        }
        let expect = |st: &Store, what: &str| {
            let r = &st.robots["r"];
            let mut want = decoded(&recs[8..20]);
            want.extend(decoded(&recs[25..30]));
            assert_eq!(
                r.samples.decode(),
                want,
                "{what}: the samples after the trim"
            );
            assert_eq!(r.ever, 25, "{what}: samples ever stored");
            assert_eq!(r.checks.len(), 1, "{what}");
            assert_eq!(*r.checks[0], decoded(&recs[20..25]), "{what}: the checks");
            assert_eq!(r.current, 1, "{what}");
            let v = r.version(1).unwrap();
            assert_eq!((v.reason, v.ever), (Reason::Drift, Some(20)), "{what}");
            assert_eq!(r.history()[1].reason, "drift", "{what}");
            assert_eq!(r.history()[1].check_rms, Some(0.7), "{what}");
            assert_eq!(r.accuracy.len(), 1, "{what}");
            assert_eq!(r.accuracy[0], point(1, 0.7, "drifting"), "{what}");
            assert_eq!(r.detector, drifting, "{what}: the test's state");
            assert_eq!(r.health_state(), HealthState::Drifting, "{what}");
            assert_eq!(r.policy.keep, Some(12), "{what}");
            assert!(r.is_duplicate(1, 2), "{what}: the check batch's sequence");
        };
        let (st, _) = Store::open(dir.path(), 10).unwrap();
        expect(&st, "replayed");
        drop(st);
        let (st, rec) = Store::open_with(dir.path(), 10, compact_now()).unwrap();
        assert!(rec.compacted.is_some());
        expect(&st, "compacted");
        drop(st);
        let (st, _) = Store::open(dir.path(), 10).unwrap();
        expect(&st, "replayed after the compaction");
    }

    #[test]
    fn a_robot_the_registry_lost_keeps_its_records_and_stops_compaction() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let recs = records(6);
        let reg = dir.path().join("registry.json");
        let (saved, r3_registry) = {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("r1", &nominal, Credential::random()).unwrap();
            assert!(push(&mut st, "r1", 1, 1, &recs));
            let saved = std::fs::read(&reg).unwrap();
            st.register("r3", &nominal, Credential::random()).unwrap();
            assert!(push(&mut st, "r3", 1, 1, &recs));
            st.sync().unwrap();
            (saved, std::fs::read(&reg).unwrap())
        };
        // A registry from before r3's registration (a sound file that does not know r3).
        std::fs::write(&reg, &saved).unwrap();
        let len = std::fs::metadata(dir.path().join("journal.log"))
            .unwrap()
            .len();
        {
            let (st, rec) = Store::open_with(dir.path(), 10, compact_now()).unwrap();
            assert!(rec.orphaned, "{rec:?}");
            assert_eq!(rec.compacted, None, "never compacted with orphaned records");
            assert!(!st.robots.contains_key("r3"));
        }
        assert_eq!(
            std::fs::metadata(dir.path().join("journal.log"))
                .unwrap()
                .len(),
            len
        );
        std::fs::write(&reg, &r3_registry).unwrap();
        let (st, _) = Store::open(dir.path(), 10).unwrap();
        assert_eq!(
            st.robots["r3"].samples.decode(),
            decoded(&recs),
            "r3's samples were kept"
        );
    }

    #[test]
    fn a_robot_with_quarantined_records_is_marked_damaged_until_they_are_dealt_with() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let recs = records(4);
        {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("hurt", &nominal, Credential::random()).unwrap();
            st.register("fine", &nominal, Credential::random()).unwrap();
            assert!(push(&mut st, "hurt", 1, 1, &recs));
            assert!(push(&mut st, "fine", 1, 1, &recs));
            assert!(push(&mut st, "hurt", 1, 2, &recs));
            st.sync().unwrap();
        }
        // A flipped byte inside the samples of hurt's first batch (its header stays readable).
        let journal = dir.path().join("journal.log");
        let mut bytes = std::fs::read(&journal).unwrap();
        bytes[FRAME + PREFIX + BATCH_FIELDS + 40] ^= 0x10;
        std::fs::write(&journal, &bytes).unwrap();
        for start in 0..2 {
            let (st, rec) = Store::open(dir.path(), 10).unwrap();
            assert_eq!(
                rec.damaged_robots,
                vec![("hurt".to_string(), 1)],
                "start {start}"
            );
            assert_eq!(st.robots["hurt"].damaged_records, 1);
            assert_eq!(
                st.robots["hurt"].samples.len(),
                4,
                "the batch after it kept"
            );
            assert_eq!(st.robots["fine"].damaged_records, 0);
        }
        // The operator deals with the quarantined record (here: deletes it): no longer marked.
        std::fs::remove_dir_all(dir.path().join("quarantine")).unwrap();
        let (st, rec) = Store::open(dir.path(), 10).unwrap();
        assert!(rec.damaged_robots.is_empty());
        assert_eq!(st.robots["hurt"].damaged_records, 0);
    }

    /// One flipped byte at 10 %, 50 % and 90 % of each log: exactly the record it lands in is
    /// lost (quarantined and reported, its robot marked), every other acknowledged record is
    /// kept exactly, and no version number is handed out twice.
    #[test]
    fn a_flipped_byte_anywhere_in_a_log_loses_only_its_own_record() {
        let nominal = builtin::puma560_nominal();
        let actual = builtin::puma560_actual();
        for log in ["journal.log", "models.log"] {
            for frac in [0.1, 0.5, 0.9] {
                let dir = tempfile::tempdir().unwrap();
                let path = dir.path().join(log);
                // (robot, start, end, batch) of every record written, in order.
                let mut spans = Vec::new();
                let len = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
                let batch = |k: usize| {
                    records(8)[..]
                        .iter()
                        .map(|r| {
                            let mut r = *r;
                            r.q[0] += k as f64;
                            r
                        })
                        .collect::<Vec<_>>()
                };
                {
                    let (mut st, _) = Store::open(dir.path(), 100).unwrap();
                    st.register("a", &nominal, Credential::random()).unwrap();
                    st.register("b", &nominal, Credential::random()).unwrap();
                    for k in 0..12 {
                        let robot = ["a", "b"][k % 2];
                        if log == "journal.log" {
                            let at = len(&path);
                            assert!(push(&mut st, robot, 1, 1 + k as u64, &batch(k)));
                            spans.push((robot, at, len(&path), k));
                        } else {
                            let r = st.robots.get_mut(robot).unwrap();
                            let (v, rec) = r.prepare_version(
                                &actual,
                                "{}",
                                k as u64,
                                None,
                                Reason::Requested,
                                0,
                            );
                            r.commit_version(v);
                            let (j, p) = st.models();
                            let at = len(&path);
                            append(&j, &p, [&rec[..]]).unwrap();
                            spans.push((robot, at, len(&path), k));
                        }
                    }
                    st.sync().unwrap();
                }
                let mut bytes = std::fs::read(&path).unwrap();
                let at = (bytes.len() as f64 * frac) as u64;
                bytes[at as usize] ^= 0x08;
                std::fs::write(&path, &bytes).unwrap();
                let hit = *spans.iter().find(|s| s.1 <= at && at < s.2).unwrap();
                assert!(
                    hit.3 < 11,
                    "{log} {frac}: the flip is not in the last record"
                );
                let (mut st, rec) = Store::open(dir.path(), 100).unwrap();
                let case = format!("{log} at {frac}: hit record {}", hit.3);
                assert_eq!(rec.corrupt_records, 1, "{case}");
                assert_eq!(rec.quarantined_bytes, hit.2 - hit.1, "{case}");
                assert_eq!(rec.cut_bytes, 0, "{case}");
                assert_eq!(rec.damaged_robots, vec![(hit.0.to_string(), 1)], "{case}");
                for robot in ["a", "b"] {
                    let kept: Vec<usize> = spans
                        .iter()
                        .filter(|s| s.0 == robot && s.3 != hit.3)
                        .map(|s| s.3)
                        .collect();
                    let r = st.robots.get_mut(robot).unwrap();
                    if log == "journal.log" {
                        let want: Vec<SampleRecord> = kept.iter().flat_map(|&k| batch(k)).collect();
                        assert_eq!(r.samples.decode(), decoded(&want), "{case}: {robot}");
                    } else {
                        let have: Vec<u64> = r.versions[1..].iter().map(|v| v.samples).collect();
                        let want: Vec<u64> = kept.iter().map(|&k| k as u64).collect();
                        assert_eq!(have, want, "{case}: {robot}'s versions");
                        // Numbers run 1..=6 per robot; the next is 7, the damaged one's kept.
                        let (v, _) =
                            r.prepare_version(&actual, "{}", 0, None, Reason::Requested, 0);
                        assert_eq!(v.version, 7, "{case}: {robot}: no number reused");
                    }
                }
            }
        }
    }

    #[test]
    fn a_damaged_record_is_quarantined_and_the_records_after_it_are_kept() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let actual = builtin::puma560_actual();
        let recs = records(6);
        let mut second = Vec::new();
        {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("r1", &nominal, Credential::random()).unwrap();
            for (seq, part) in [(1, &recs[..2]), (2, &recs[2..4]), (3, &recs[4..])] {
                let before = std::fs::metadata(dir.path().join("journal.log"))
                    .unwrap()
                    .len();
                assert!(push(&mut st, "r1", 9, seq, part));
                if seq == 2 {
                    second = vec![
                        before,
                        std::fs::metadata(dir.path().join("journal.log"))
                            .unwrap()
                            .len(),
                    ];
                }
            }
            let r = st.robots.get_mut("r1").unwrap();
            let mut vrecs = Vec::new();
            for _ in 0..3 {
                let (v, rec) = r.prepare_version(&actual, "{}", 6, None, Reason::Requested, 0);
                r.commit_version(v);
                vrecs.push(rec);
            }
            let (j, p) = st.models();
            append(&j, &p, vrecs.iter().map(Vec::as_slice)).unwrap();
            st.sync().unwrap();
        }
        // One flipped byte in the middle of the second batch, and one in version 2's record.
        let journal = dir.path().join("journal.log");
        let mut bytes = std::fs::read(&journal).unwrap();
        let original = bytes[second[0] as usize..second[1] as usize].to_vec();
        bytes[(second[0] + second[1]) as usize / 2] ^= 0x10;
        std::fs::write(&journal, &bytes).unwrap();
        let models = dir.path().join("models.log");
        let mut m = std::fs::read(&models).unwrap();
        let v2 = m.len() / 2;
        m[v2] ^= 0x01;
        std::fs::write(&models, &m).unwrap();

        let (mut st, rec) = Store::open(dir.path(), 10).unwrap();
        assert_eq!(rec.corrupt_records, 2, "{rec:?}");
        assert_eq!(rec.cut_bytes, 0);
        let r = &st.robots["r1"];
        let mut want = decoded(&recs[..2]);
        want.extend(decoded(&recs[4..]));
        assert_eq!(
            r.samples.decode(),
            want,
            "batches 1 and 3 survive batch 2's damage"
        );
        assert!(r.is_duplicate(9, 3) && !r.is_duplicate(9, 2));
        assert_eq!(
            r.versions.iter().map(|v| v.version).collect::<Vec<_>>(),
            vec![0, 1, 3],
            "version 3 survives version 2's damage"
        );
        // The damaged batch is kept aside byte for byte (with its flip).
        let q = rec
            .quarantine_files
            .iter()
            .find(|f| {
                f.file_name()
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .starts_with("journal.log.")
            })
            .unwrap();
        let kept = std::fs::read(q).unwrap();
        assert_eq!(kept.len(), original.len());
        assert_eq!(
            kept.iter().zip(&original).filter(|(a, b)| a != b).count(),
            1
        );
        // The next version is 4: a version number is not handed out twice.
        let r = st.robots.get_mut("r1").unwrap();
        assert_eq!(
            r.prepare_version(&actual, "{}", 6, None, Reason::Requested, 0)
                .0
                .version,
            4
        );
        drop(st);
        // The logs were rewritten without the damage: the next start finds none.
        let (st, rec) = Store::open(dir.path(), 10).unwrap();
        assert_eq!((rec.corrupt_records, rec.cut_bytes), (0, 0));
        assert_eq!(st.robots["r1"].samples.decode(), want);
    }

    #[test]
    fn directories_of_other_users_are_refused_and_our_open_ones_closed() {
        use std::os::unix::fs::PermissionsExt;
        let base = tempfile::tempdir().unwrap();
        // Ours but 0777 (a umask, or a careless mkdir): closed to 0700.
        let open = base.path().join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        check_own_dir(&open, "runtime directory").unwrap();
        let mode = std::fs::metadata(&open).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        // Another user's: refused, for the runtime directory and the data directory alike.
        let theirs = base.path().join("theirs");
        std::fs::create_dir(&theirs).unwrap();
        let c = std::ffi::CString::new(theirs.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path; chown has no other preconditions.
        if unsafe { libc::chown(c.as_ptr(), 65534, 65534) } != 0 {
            eprintln!("skipped the other-user half: chown needs root");
            return;
        }
        let e = check_own_dir(&theirs, "runtime directory")
            .unwrap_err()
            .to_string();
        assert!(e.contains("owned by user 65534"), "{e}");
        let e = Store::open(&theirs, 10).err().unwrap().to_string();
        assert!(e.contains("data directory is owned by user 65534"), "{e}");
    }

    #[test]
    fn a_damaged_last_version_keeps_its_number() {
        let dir = tempfile::tempdir().unwrap();
        let actual = builtin::puma560_actual();
        {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("r1", &builtin::puma560_nominal(), Credential::random())
                .unwrap();
            let r = st.robots.get_mut("r1").unwrap();
            let mut recs = Vec::new();
            for _ in 0..3 {
                let (v, rec) = r.prepare_version(&actual, "{}", 6, None, Reason::Requested, 0);
                r.commit_version(v);
                recs.push(rec);
            }
            let (j, p) = st.models();
            append(&j, &p, recs.iter().map(Vec::as_slice)).unwrap();
            st.sync().unwrap();
        }
        // A flip in version 3's model text: nothing valid follows, so it is cut like a torn
        // write, but its number stays taken.
        let models = dir.path().join("models.log");
        let mut m = std::fs::read(&models).unwrap();
        let n = m.len();
        m[n - 20] ^= 0x01;
        std::fs::write(&models, &m).unwrap();
        let (mut st, rec) = Store::open(dir.path(), 10).unwrap();
        assert!(rec.cut_bytes > 0);
        let r = st.robots.get_mut("r1").unwrap();
        assert_eq!(
            r.versions.iter().map(|v| v.version).collect::<Vec<_>>(),
            vec![0, 1, 2]
        );
        assert_eq!(
            r.prepare_version(&actual, "{}", 6, None, Reason::Requested, 0)
                .0
                .version,
            4
        );
    }

    #[test]
    fn a_damaged_registry_falls_back_to_its_copy_and_loses_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let c1 = Credential::random();
        {
            let (mut st, _) = Store::open(dir.path(), 10).unwrap();
            st.register("r1", &nominal, c1).unwrap();
            st.register("r2", &nominal, Credential::random()).unwrap();
        }
        let reg = dir.path().join("registry.json");
        let sound = std::fs::read(&reg).unwrap();
        let (_, rec) = Store::open(dir.path(), 10).unwrap();
        assert_eq!(rec.registry_fallback, None);
        // One flipped digit at 10 %, 50 % and 90 % of the file (a credential, a model, ...):
        // caught by the checksum, not believed, and the copy has the same generation.
        for frac in [0.1, 0.5, 0.9] {
            let mut bytes = sound.clone();
            let at = (bytes.len() as f64 * frac) as usize;
            bytes[at] ^= 0x01;
            std::fs::write(&reg, &bytes).unwrap();
            let (st, rec) = Store::open(dir.path(), 10).unwrap();
            let why = rec.registry_fallback.expect("the fallback is reported");
            assert!(why.contains(REGISTRY_BACKUP), "{frac}: {why}");
            assert_eq!(st.robots.len(), 2, "{frac}: the last registration is kept");
            assert_eq!(st.robots["r1"].verifier, c1.verifier());
            assert_eq!(std::fs::read(&reg).unwrap(), sound, "{frac}: healed");
        }
        assert_eq!(
            std::fs::read_dir(dir.path().join("quarantine"))
                .unwrap()
                .count(),
            3,
            "each damaged copy is kept aside"
        );
        // A damaged backup is healed from a sound registry.json.
        let backup = dir.path().join(REGISTRY_BACKUP);
        std::fs::write(&backup, b"{").unwrap();
        drop(Store::open(dir.path(), 10).unwrap());
        assert_eq!(std::fs::read(&backup).unwrap(), sound);
        // With both copies damaged (and no previous generation) the store refuses to start,
        // naming the files.
        let mut bytes = sound.clone();
        bytes[sound.len() / 2] ^= 0x01;
        std::fs::write(&reg, &bytes).unwrap();
        std::fs::write(&backup, &bytes).unwrap();
        let err = Store::open(dir.path(), 10).err().unwrap().to_string();
        assert!(
            err.contains("registry.json")
                && err.contains("checksum")
                && err.contains(REGISTRY_BACKUP),
            "{err}"
        );
    }

    #[test]
    fn a_registry_that_held_credentials_keeps_only_their_verifiers() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let cred = Credential::random();
        // What a daemon of protocol 3 wrote: format 4, each entry holding the credential itself
        // (in both copies, and in the previous generation an even older one kept).
        let mut old = RegistryFile {
            format: REGISTRY_FORMAT_CREDENTIALS.into(),
            next_incarnation: 2,
            robots: vec![RegistryEntry {
                name: "r1".into(),
                incarnation: 1,
                registered_unix: 1,
                nominal: model_to_json(&nominal),
                credential: Some(cred.to_string()),
                verifier: None,
            }],
            crc32: 0,
        };
        old.crc32 = old.checksum();
        let text = serde_json::to_vec_pretty(&old).unwrap();
        assert!(String::from_utf8_lossy(&text).contains(&format!("\"credential\": \"{cred}\"")));
        let files = ["registry.json", REGISTRY_BACKUP, REGISTRY_PREVIOUS];
        for name in files {
            std::fs::write(dir.path().join(name), &text).unwrap();
        }
        {
            let (st, rec) = Store::open(dir.path(), 10).unwrap();
            assert_eq!(
                rec.registry_fallback, None,
                "the old format's checksum holds"
            );
            assert_eq!(st.robots["r1"].verifier, cred.verifier());
            assert!(st.migrate_registry().unwrap());
            assert!(!st.migrate_registry().unwrap(), "nothing left to migrate");
        }
        for name in files {
            let t = std::fs::read_to_string(dir.path().join(name)).unwrap();
            assert!(
                !t.contains(&cred.to_string()),
                "{name} still holds the credential: {t}"
            );
            assert!(!t.contains("\"credential\""), "{name}: {t}");
            assert!(t.contains(&cred.verifier().to_string()), "{name}: {t}");
            assert!(t.contains(REGISTRY_FORMAT), "{name}: {t}");
        }
        let (mut st, rec) = Store::open(dir.path(), 10).unwrap();
        assert_eq!(rec.registry_fallback, None);
        assert_eq!(st.robots["r1"].verifier, cred.verifier());
        // Later writes keep verifiers only.
        st.register("r2", &nominal, Credential::random()).unwrap();
        let t = std::fs::read_to_string(dir.path().join("registry.json")).unwrap();
        assert!(!t.contains("\"credential\"") && t.contains(&cred.verifier().to_string()));
    }

    #[test]
    fn sequences_are_exact_with_gaps_and_bounded() {
        let mut q = Sequences::default();
        for s in [1, 2, 4, 5] {
            q.insert(s);
        }
        assert!(q.contains(2) && q.contains(5));
        assert!(
            !q.contains(3),
            "3 arrived after 4 and 5 and must still be stored"
        );
        q.insert(3);
        assert_eq!((q.exact, q.above.len()), (5, 0));
        // A number that never comes (a rejected batch) stops `exact`; far above, what lies below
        // the window is forgotten: unknown, never claimed as stored.
        for s in 7..7 + Sequences::WINDOW + 10 {
            q.insert(s);
        }
        assert!(q.above.len() as u64 <= Sequences::WINDOW);
        assert_eq!(
            q.seen(6),
            Seen::Unknown,
            "never stored, and too old to tell"
        );
        assert_eq!(q.seen(8), Seen::Unknown, "stored, but too old to tell");
        assert_eq!(q.seen(5), Seen::Stored);
        assert_eq!(q.seen(7 + Sequences::WINDOW + 9), Seen::Stored);
        assert_eq!(q.seen(7 + Sequences::WINDOW + 10), Seen::New);
    }

    #[test]
    fn a_late_batch_behind_a_later_one_is_stored() {
        let dir = tempfile::tempdir().unwrap();
        let (mut st, _) = Store::open(dir.path(), 10).unwrap();
        st.register("r1", &builtin::puma560_nominal(), Credential::random())
            .unwrap();
        let recs = records(3);
        assert!(push(&mut st, "r1", 9, 2, &recs[..1]));
        assert!(
            push(&mut st, "r1", 9, 1, &recs[1..]),
            "sequence 1 after 2 is new"
        );
        st.sync().unwrap();
        drop(st);
        let (st, _) = Store::open(dir.path(), 10).unwrap();
        assert_eq!(st.robots["r1"].samples.len(), 3);
        assert!(st.robots["r1"].is_duplicate(9, 1) && st.robots["r1"].is_duplicate(9, 2));
    }

    #[test]
    fn versions_rollbacks_and_removal_replay() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let actual = builtin::puma560_actual();
        {
            let (mut st, _) = Store::open(dir.path(), 3).unwrap();
            st.register("r1", &nominal, Credential::random()).unwrap();
            st.register("gone", &nominal, Credential::random()).unwrap();
            let mut recs = Vec::new();
            let r = st.robots.get_mut("r1").unwrap();
            for _ in 0..5 {
                let (v, rec) = r.prepare_version(&actual, "{}", 3, Some(0.1), Reason::Requested, 0);
                assert!(
                    r.version(v.version).is_none(),
                    "not in the history before durable"
                );
                r.commit_version(v);
                recs.push(rec);
            }
            recs.push(r.prepare_rollback(4).unwrap());
            assert_eq!(r.current, 5, "a rollback takes effect once durable");
            r.commit_current(4);
            assert!(r.prepare_rollback(2).is_none(), "version 2 was pruned");
            let g = st.robots.get_mut("gone").unwrap();
            let (v, rec) = g.prepare_version(&actual, "{}", 1, None, Reason::Requested, 0);
            g.commit_version(v);
            recs.push(rec);
            let (j, p) = st.models();
            append(&j, &p, recs.iter().map(Vec::as_slice)).unwrap();
            st.sync().unwrap();
            assert!(st.remove("gone").unwrap());
            // Registered again: a new incarnation that does not inherit the old records.
            st.register("gone", &actual, Credential::random()).unwrap();
        }
        let (st, rec) = Store::open(dir.path(), 3).unwrap();
        let r = &st.robots["r1"];
        assert_eq!(
            r.versions.iter().map(|v| v.version).collect::<Vec<_>>(),
            vec![0, 4, 5]
        );
        assert_eq!(r.current, 4);
        assert_eq!(r.version(5).unwrap().model, model_to_json(&actual));
        assert_eq!(st.robots["gone"].versions.len(), 1);
        assert_eq!(st.robots["gone"].versions[0].model, model_to_json(&actual));
        assert_eq!(rec.skipped, 1);
    }
}
