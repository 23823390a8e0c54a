//! The daemon's durable state in its data directory: the robot registry (atomic replace) and
//! one shared, append-only, checksummed journal of everything else (measurement batches, model
//! versions, rollbacks), so that one `fdatasync` makes a whole group of changes of every robot
//! durable at once.
//!
//! Layout: `registry.json` (robots, their nominal models and incarnation numbers),
//! `journal.log` (batches) and `models.log` (versions and rollbacks: a small file of its own, so
//! that a new version is durable after one short fsync even while batches stream in). A journal record is `magic u32 | payload length u32 | crc32 u32 | payload`,
//! little-endian; the payload starts with its kind (u8) and the robot's incarnation (u64):
//! - kind 1, a batch: `client u64 | sequence u64 | n_joints u32 | count u32 | count compact
//!   sample records` (only the fields the sample's kind uses, see `encode_compact`);
//! - kind 2, a model version: `version u32 | created_unix u64 | samples u64 | rms f64 (NaN: none)
//!   | model length u32 | model (poe-model/1 JSON) | report length u32 | report (JSON)`;
//! - kind 3, the current version: `version u32`.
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

use poe_calib_proto::formats::{model_to_json, parse_model};
use poe_calib_proto::wire::{Credential, SampleRecord, VersionInfo};
use poe_calib_proto::{PoeModel, Sample};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

const MAGIC: u32 = 0x314a_4350; // "PCJ1"
const REGISTRY_FORMAT: &str = "poe-calib-registry/4";
/// The format before the registry carried its checksum: still read, rewritten as the current one
/// at the next change.
const REGISTRY_FORMAT_UNCHECKED: &str = "poe-calib-registry/3";
const KIND_BATCH: u8 = 1;
const KIND_VERSION: u8 = 2;
const KIND_CURRENT: u8 = 3;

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
#[derive(Debug, Default, Clone)]
#[allow(clippy::len_without_is_empty)]
pub struct Samples {
    bytes: Vec<u8>,
    len: usize,
    n_joints: usize,
}

impl Samples {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.len
    }

    fn extend(&mut self, compact: &[u8], count: usize) {
        self.bytes.extend_from_slice(compact);
        self.len += count;
    }

    /// Every sample, decoded (they were validated on the way in).
    pub fn decode(&self) -> Vec<Sample> {
        let mut out = Vec::with_capacity(self.len);
        let mut at = 0;
        while at < self.bytes.len() {
            let (r, n) =
                decode_compact(&self.bytes[at..], self.n_joints).expect("stored records decode");
            out.push(
                r.to_sample(out.len(), self.n_joints)
                    .expect("stored records are valid"),
            );
            at += n;
        }
        out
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
}

#[derive(Clone, Serialize, Deserialize)]
struct RegistryEntry {
    name: String,
    incarnation: u64,
    registered_unix: u64,
    nominal: String,
    /// The robot's credential, 32 hex digits (the file is the owner's only, mode 0600).
    credential: String,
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
            REGISTRY_FORMAT => {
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
    /// The credential every change to the robot must carry.
    pub credential: Credential,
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
    /// Content digests of the last [`DIGEST_MEMORY`] stored batches, whoever sent them, so that
    /// a batch pushed again (a retried push from a new process, the same file twice) is known.
    digests: std::collections::HashSet<u64>,
    digest_order: std::collections::VecDeque<u64>,
    /// Digests of pending batches, with their commit's generation.
    pending_digests: HashMap<u64, u64>,
}

/// Batches whose content digest a robot remembers (8 bytes each, twice): a retried push comes
/// within seconds, far inside it.
pub const DIGEST_MEMORY: usize = 4096;

/// The content digest of a batch: 64-bit xxh3 of its compact records, seeded with its joint
/// count; the same bytes live and at replay, never persisted (so its algorithm may change). At
/// 4096 remembered digests a new batch is taken for another by chance with odds of 2e-16.
fn batch_digest(n_joints: usize, compact: &[u8]) -> u64 {
    xxhash_rust::xxh3::xxh3_64_with_seed(compact, n_joints as u64)
}

/// [`batch_digest`] of a staged batch record (frame 12, kind and incarnation 9, then
/// `client | sequence | n_joints | count` and the compact records).
fn record_digest(rec: &[u8]) -> u64 {
    let n_joints = u32::from_le_bytes(rec[12 + 9 + 16..12 + 9 + 20].try_into().expect("4 bytes"));
    batch_digest(n_joints as usize, &rec[12 + 9 + 24..])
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

fn frame(kind: u8, incarnation: u64, body_len: usize, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let len = 9 + body_len;
    let mut rec = Vec::with_capacity(12 + len);
    rec.extend_from_slice(&MAGIC.to_le_bytes());
    rec.extend_from_slice(&(len as u32).to_le_bytes());
    rec.extend_from_slice(&[0; 4]); // the checksum, below
    rec.push(kind);
    rec.extend_from_slice(&incarnation.to_le_bytes());
    body(&mut rec);
    debug_assert_eq!(rec.len(), 12 + len);
    let crc = crc32fast::hash(&rec[12..]);
    rec[8..12].copy_from_slice(&crc.to_le_bytes());
    rec
}

/// Bytes of a sample record in the journal: only what its kind uses (a 6-joint pose takes 152
/// bytes instead of the wire record's 272), since the disk's bandwidth bounds ingest.
fn compact_len(r: &SampleRecord, n_joints: usize) -> usize {
    let target = if r.kind == poe_calib_proto::wire::KIND_POSE {
        12
    } else {
        6
    };
    let sigma = if r.flags & poe_calib_proto::wire::FLAG_SIGMA != 0 {
        2
    } else {
        0
    };
    8 + 8 * (n_joints + target + sigma)
}

/// `kind u32 | flags u32 | q[n_joints] | pose: rotation[9] translation[3], else translation[3]
/// point[3] | with FLAG_SIGMA: sigma[2]`, f64 little-endian. The record was validated first,
/// so its kind is one of the two.
fn encode_compact(r: &SampleRecord, n_joints: usize, out: &mut Vec<u8>) {
    out.extend_from_slice(&r.kind.to_le_bytes());
    out.extend_from_slice(&r.flags.to_le_bytes());
    out.extend_from_slice(bytemuck::cast_slice(&r.q[..n_joints]));
    if r.kind == poe_calib_proto::wire::KIND_POSE {
        out.extend_from_slice(bytemuck::cast_slice(&r.rotation));
        out.extend_from_slice(bytemuck::cast_slice(&r.translation));
    } else {
        out.extend_from_slice(bytemuck::cast_slice(&r.translation));
        out.extend_from_slice(bytemuck::cast_slice(&r.point));
    }
    if r.flags & poe_calib_proto::wire::FLAG_SIGMA != 0 {
        out.extend_from_slice(bytemuck::cast_slice(&r.sigma));
    }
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

fn now_unix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

impl RobotStore {
    fn new(
        e: &RegistryEntry,
        credential: Credential,
        nominal: PoeModel,
        max_versions: usize,
    ) -> Self {
        let n_joints = nominal.dof();
        RobotStore {
            name: e.name.clone(),
            credential,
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
        }
    }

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
        let rec = self.stage(client, sequence, n_joints, records, gen)?;
        let d = record_digest(&rec);
        if !allow_repeat {
            let held = if self.digests.contains(&d) {
                Some(None)
            } else {
                self.pending_digests.get(&d).map(|&g| Some(g))
            };
            if let Some(g) = held {
                self.abandon_batch(client, sequence, records.len());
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
        if self.is_duplicate(client, sequence) || self.pending.contains_key(&(client, sequence)) {
            return None;
        }
        let n = n_joints.min(poe_calib_proto::MAX_JOINTS);
        let body: usize = records.iter().map(|r| compact_len(r, n)).sum();
        let rec = frame(KIND_BATCH, self.incarnation, 24 + body, |b| {
            b.extend_from_slice(&client.to_le_bytes());
            b.extend_from_slice(&sequence.to_le_bytes());
            b.extend_from_slice(&(n_joints as u32).to_le_bytes());
            b.extend_from_slice(&(records.len() as u32).to_le_bytes());
            for r in records {
                encode_compact(r, n, b);
            }
        });
        self.pending.insert((client, sequence), gen);
        self.pending_samples += records.len();
        Some(rec)
    }

    /// A staged batch's record is durable: its samples join the robot's.
    pub fn commit_batch(&mut self, client: u64, sequence: u64, rec: &[u8], count: usize) {
        if self.pending.remove(&(client, sequence)).is_some() {
            self.pending_samples -= count;
        }
        self.pending_digests.remove(&record_digest(rec));
        if !self.is_duplicate(client, sequence) {
            // The compact records follow the frame (12), kind and incarnation (9) and the
            // batch header (24).
            self.apply_batch(client, sequence, &rec[12 + 9 + 24..], count);
        }
    }

    /// A staged batch's record could not be made durable: it is dropped, and a retransmission
    /// of it is a new batch.
    pub fn abandon_batch(&mut self, client: u64, sequence: u64, count: usize) {
        if self.pending.remove(&(client, sequence)).is_some() {
            self.pending_samples -= count;
        }
    }

    /// A staged batch's write failed: forget its digest too (a retry is new).
    pub fn abandon_digest(&mut self, rec: &[u8]) {
        self.pending_digests.remove(&record_digest(rec));
    }

    fn apply_batch(&mut self, client: u64, sequence: u64, compact: &[u8], count: usize) {
        self.remember_digest(batch_digest(self.nominal.dof(), compact));
        self.samples.extend(compact, count);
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
    ) -> (StoredVersion, Vec<u8>) {
        let v = StoredVersion {
            version: self.next_version,
            created_unix: now_unix(),
            samples,
            rms_position,
            model: model_to_json(model),
        };
        let rec = frame(
            KIND_VERSION,
            self.incarnation,
            4 + 8 + 8 + 8 + 4 + v.model.len() + 4 + report.len(),
            |b| {
                b.extend_from_slice(&v.version.to_le_bytes());
                b.extend_from_slice(&v.created_unix.to_le_bytes());
                b.extend_from_slice(&v.samples.to_le_bytes());
                b.extend_from_slice(&v.rms_position.unwrap_or(f64::NAN).to_le_bytes());
                b.extend_from_slice(&(v.model.len() as u32).to_le_bytes());
                b.extend_from_slice(v.model.as_bytes());
                b.extend_from_slice(&(report.len() as u32).to_le_bytes());
                b.extend_from_slice(report.as_bytes());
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
        }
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
    /// Bytes of torn tail cut from the journal.
    pub cut_bytes: u64,
    /// Damaged records in the middle of a log, quarantined.
    pub corrupt_records: usize,
    /// Their bytes, kept in `quarantine/`.
    pub quarantined_bytes: u64,
    /// The quarantine files written by this recovery.
    pub quarantine_files: Vec<PathBuf>,
    /// Why `registry.json` was not usable, when the previous generation stood in for it.
    pub registry_fallback: Option<String>,
}

impl Store {
    /// Opens (creating if needed) the data directory and recovers every robot, keeping at most
    /// `max_versions` model versions per robot.
    pub fn open(dir: &Path, max_versions: usize) -> Result<(Store, Recovery), StoreError> {
        let lock = lock_data_dir(dir)?;
        let reg_path = dir.join("registry.json");
        let corrupt = |file: &Path, reason: String| StoreError::Corrupt {
            file: file.display().to_string(),
            reason,
        };
        let prev_path = dir.join("registry.prev.json");
        let mut registry_fallback = None;
        let reg = match std::fs::read(&reg_path) {
            Ok(b) => {
                if let Ok(f) = File::open(&reg_path) {
                    restrict(&f, &reg_path)?;
                }
                match RegistryFile::decode(&b) {
                    Ok(r) => r,
                    Err(why) => {
                        // The previous generation, kept by every write, is the fallback; the
                        // damaged file is kept aside for inspection.
                        let prev = std::fs::read(&prev_path)
                            .map_err(|e| e.to_string())
                            .and_then(|p| RegistryFile::decode(&p));
                        let Ok(prev) = prev else {
                            return Err(corrupt(
                                &reg_path,
                                format!("{why}; and registry.prev.json cannot stand in for it"),
                            ));
                        };
                        let qdir = dir.join("quarantine");
                        std::fs::create_dir_all(&qdir).map_err(io(&qdir))?;
                        let q = qdir.join(format!("registry.json.{}.bin", now_unix()));
                        write_atomic(&q, &b)?;
                        tracing::error!(
                            file = %reg_path.display(),
                            error = %why,
                            quarantine = %q.display(),
                            "registry.json is damaged: using the previous generation (registry.prev.json); \
                             a registration or removal made just before may be lost"
                        );
                        registry_fallback = Some(why);
                        // Sound again from here on; the damaged bytes are in quarantine.
                        write_atomic(
                            &reg_path,
                            &std::fs::read(&prev_path).map_err(io(&prev_path))?,
                        )?;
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
            Err(e) => return Err(io(&reg_path)(e)),
        };
        let mut robots = HashMap::new();
        for e in &reg.robots {
            let nominal = parse_model(
                &e.nominal,
                &format!("{} (robot {})", reg_path.display(), e.name),
            )
            .map_err(|err| corrupt(&reg_path, err.to_string()))?;
            let credential: Credential = e.credential.parse().map_err(|err| {
                corrupt(&reg_path, format!("robot {}: credential: {err}", e.name))
            })?;
            robots.insert(
                e.name.clone(),
                RobotStore::new(e, credential, nominal, max_versions),
            );
        }
        let mut rec = Recovery::default();
        let mut open_log = |name: &str| -> Result<(File, PathBuf), StoreError> {
            let path = dir.join(name);
            let mut f = private(OpenOptions::new().read(true).append(true).create(true))
                .open(&path)
                .map_err(io(&path))?;
            restrict(&f, &path)?;
            let mut data = Vec::new();
            f.read_to_end(&mut data).map_err(io(&path))?;
            let scan = {
                let mut by_incarnation: HashMap<u64, &mut RobotStore> =
                    robots.values_mut().map(|r| (r.incarnation, r)).collect();
                replay(&data, &mut by_incarnation, &mut rec)
            };
            if !scan.corrupt.is_empty() {
                let qdir = dir.join("quarantine");
                std::fs::create_dir_all(&qdir).map_err(io(&qdir))?;
                for &(a, b) in &scan.corrupt {
                    let q = qdir.join(format!("{name}.{a}.bin"));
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
            let cut = data.len() as u64 - good as u64;
            if cut > 0 {
                tracing::warn!(
                    file = %path.display(),
                    offset = good,
                    bytes = cut,
                    "cutting a torn tail"
                );
                f.set_len(good as u64).map_err(io(&path))?;
                f.sync_all().map_err(io(&path))?;
            }
            rec.cut_bytes += cut;
            Ok((f, path))
        };
        // Model changes first: a batch never depends on them, and versions replay in order.
        let (models, models_path) = open_log("models.log")?;
        let (journal, journal_path) = open_log("journal.log")?;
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
        self.journal.sync_data().map_err(io(&self.journal_path))?;
        self.models.sync_data().map_err(io(&self.models_path))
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
                credential: r.credential.to_string(),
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
        // The generation being replaced becomes the fallback, if it is sound.
        let path = self.dir.join("registry.json");
        if let Ok(old) = std::fs::read(&path) {
            if RegistryFile::decode(&old).is_ok() {
                write_atomic(&self.dir.join("registry.prev.json"), &old)?;
            }
        }
        write_atomic(&path, &text)
    }

    /// Registers a robot with its nominal model; durable on return.
    pub fn register(
        &mut self,
        name: &str,
        nominal: &PoeModel,
        credential: Credential,
    ) -> Result<(), StoreError> {
        let e = RegistryEntry {
            name: name.to_string(),
            incarnation: self.next_incarnation,
            registered_unix: now_unix(),
            nominal: model_to_json(nominal),
            credential: credential.to_string(),
        };
        self.robots.insert(
            name.to_string(),
            RobotStore::new(&e, credential, nominal.clone(), self.max_versions),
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

/// What [`verify`] found in a data directory.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Verification {
    /// `registry.json`: `"ok"`, `"missing"` or why it is damaged.
    pub registry: String,
    /// Whether `registry.prev.json` is there and sound.
    pub registry_previous_ok: bool,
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
        registry_previous_ok: std::fs::read(dir.join("registry.prev.json"))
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
        l.torn_tail = (data.len() - good) as u64;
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
    if at + 12 > data.len() || u32_at(at) != MAGIC {
        return None;
    }
    let len = u32_at(at + 4) as usize;
    let body = at + 12;
    (len >= 9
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

/// Replays log records into the robots, stepping over damaged ones (module doc).
fn replay(data: &[u8], robots: &mut HashMap<u64, &mut RobotStore>, rec: &mut Recovery) -> Scan {
    let mut scan = Scan {
        good: 0,
        corrupt: Vec::new(),
    };
    let mut at = 0;
    while at < data.len() {
        match replay_one(data, at, robots, rec) {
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
    let body = at + 12;
    if data.len() < body + 13
        || data[at..at + 4] != MAGIC.to_le_bytes()
        || data[body] != KIND_VERSION
    {
        return;
    }
    let incarnation = u64::from_le_bytes(data[body + 1..body + 9].try_into().expect("8 bytes"));
    let version = u32::from_le_bytes(data[body + 9..body + 13].try_into().expect("4 bytes"));
    if let Some(r) = robots.get_mut(&incarnation) {
        r.next_version = r.next_version.max(version.saturating_add(1));
    }
}

/// Replays the record at `at`; returns its end, or `None` when it is damaged (nothing of it is
/// applied).
fn replay_one(
    data: &[u8],
    at: usize,
    robots: &mut HashMap<u64, &mut RobotStore>,
    rec: &mut Recovery,
) -> Option<usize> {
    let u32_at = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
    let u64_at = |at: usize| u64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"));
    {
        let end = framed(data, at)?;
        let body = at + 12;
        let (kind, incarnation) = (data[body], u64_at(body + 1));
        let p = body + 9;
        let Some(robot) = robots.get_mut(&incarnation) else {
            rec.skipped += 1;
            return Some(end);
        };
        let ok = match kind {
            KIND_BATCH if end - p >= 24 => {
                let (client, sequence) = (u64_at(p), u64_at(p + 8));
                let (n_joints, count) = (u32_at(p + 16) as usize, u32_at(p + 20) as usize);
                let mut off = p + 24;
                let mut ok = n_joints == robot.nominal.dof();
                for k in 0..count {
                    if !ok {
                        break;
                    }
                    match decode_compact(&data[off..end], n_joints) {
                        Some((r, len)) => match r.to_sample(k, n_joints) {
                            Ok(_) => off += len,
                            Err(e) => {
                                tracing::warn!(robot = %robot.name, error = %e, "invalid record in the journal");
                                ok = false;
                            }
                        },
                        None => ok = false,
                    }
                }
                if ok && off == end {
                    if !robot.is_duplicate(client, sequence) {
                        robot.apply_batch(client, sequence, &data[p + 24..end], count);
                    }
                    true
                } else {
                    false
                }
            }
            KIND_VERSION if end - p >= 36 => {
                let ml = u32_at(p + 28) as usize;
                let model = data
                    .get(p + 32..p + 32 + ml)
                    .and_then(|b| std::str::from_utf8(b).ok());
                match model {
                    Some(m) => {
                        let rms =
                            f64::from_le_bytes(data[p + 20..p + 28].try_into().expect("8 bytes"));
                        robot.apply_version(StoredVersion {
                            version: u32_at(p),
                            created_unix: u64_at(p + 4),
                            samples: u64_at(p + 12),
                            rms_position: (!rms.is_nan()).then_some(rms),
                            model: m.to_string(),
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
            st.robots["r1"].credential, credential,
            "the credential is durable"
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
                let (v, rec) = r.prepare_version(&actual, "{}", 6, None);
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
        assert_eq!(r.prepare_version(&actual, "{}", 6, None).0.version, 4);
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
                let (v, rec) = r.prepare_version(&actual, "{}", 6, None);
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
        assert_eq!(r.prepare_version(&actual, "{}", 6, None).0.version, 4);
    }

    #[test]
    fn a_damaged_registry_falls_back_to_its_previous_generation() {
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
        // One flipped digit of a credential: caught by the checksum, not believed.
        let text = String::from_utf8(sound.clone()).unwrap();
        let at = text.find("\"credential\": \"").unwrap() + 15;
        let mut bytes = sound.clone();
        bytes[at] = if bytes[at] == b'0' { b'1' } else { b'0' };
        std::fs::write(&reg, &bytes).unwrap();
        let (st, rec) = Store::open(dir.path(), 10).unwrap();
        let why = rec.registry_fallback.expect("the fallback is reported");
        assert!(why.contains("checksum"), "{why}");
        // The previous generation held r1 alone, with its own credential.
        assert_eq!(st.robots.len(), 1);
        assert_eq!(st.robots["r1"].credential, c1);
        assert_eq!(
            std::fs::read_dir(dir.path().join("quarantine"))
                .unwrap()
                .count(),
            1
        );
        drop(st);
        // Without a sound previous generation the store refuses to start, naming the file.
        std::fs::write(&reg, &bytes).unwrap();
        std::fs::remove_file(dir.path().join("registry.prev.json")).unwrap();
        let err = Store::open(dir.path(), 10).err().unwrap().to_string();
        assert!(
            err.contains("registry.json") && err.contains("checksum"),
            "{err}"
        );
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
                let (v, rec) = r.prepare_version(&actual, "{}", 3, Some(0.1));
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
            let (v, rec) = g.prepare_version(&actual, "{}", 1, None);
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
