//! The daemon's durable state in its data directory: the robot registry and each robot's model
//! history (atomic replace), and each robot's measurements (an append-only, checksummed log).
//!
//! Layout: `registry.json`, `robots/<name>/state.json`, `robots/<name>/samples.log`.
//! A log record is `magic u32 | payload length u32 | crc32 u32 | payload`, the payload being
//! `client u64 | sequence u64 | n_joints u32 | count u32 | count x 272-byte sample records`, all
//! little-endian. A record is acknowledged only after it was written and `fdatasync`ed. Recovery
//! (cold start and crash alike) replays the log and cuts it at the first record that is short or
//! fails its checksum: a torn tail is removed, never half-read.

use poe_calib_proto::formats::{model_to_json, parse_model};
use poe_calib_proto::wire::{SampleRecord, VersionInfo};
use poe_calib_proto::{PoeModel, Sample};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

const LOG_MAGIC: u32 = 0x3153_4350; // "PCS1"
const RECORD_BYTES: usize = std::mem::size_of::<SampleRecord>();
const REGISTRY_FORMAT: &str = "poe-calib-registry/1";
const ROBOT_FORMAT: &str = "poe-calib-robot/1";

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

/// Writes `bytes` to `path` by atomic replace: temporary file, fsync, rename, directory fsync.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    let tmp = path.with_extension("tmp");
    let mut f = File::create(&tmp).map_err(io(&tmp))?;
    f.write_all(bytes).map_err(io(&tmp))?;
    f.sync_all().map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(io(dir))
}

/// Appends one encoded record to a log; a failed write is cut back so that no partial record
/// is left for the next one to follow.
pub fn write_record(log: &File, path: &Path, rec: &[u8]) -> Result<(), StoreError> {
    let mut log = log;
    let start = log.seek(SeekFrom::End(0)).map_err(io(path))?;
    if let Err(e) = log.write_all(rec) {
        let _ = log.set_len(start);
        return Err(io(path)(e));
    }
    Ok(())
}

/// One model version as stored.
#[derive(Clone, Debug, Serialize, Deserialize)]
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
    /// The solve report, JSON (none for the nominal).
    pub report: Option<String>,
}

#[derive(Serialize, Deserialize)]
struct RobotFile {
    format: String,
    name: String,
    current: u32,
    next_version: u32,
    versions: Vec<StoredVersion>,
}

#[derive(Serialize, Deserialize)]
struct RegistryFile {
    format: String,
    robots: Vec<String>,
}

/// One robot's durable state, kept in memory and mirrored to disk.
pub struct RobotStore {
    dir: PathBuf,
    /// Robot name.
    pub name: String,
    /// The nominal model (version 0).
    pub nominal: PoeModel,
    /// Versions, oldest first (always holds version 0).
    pub versions: Vec<StoredVersion>,
    /// The current version.
    pub current: u32,
    next_version: u32,
    /// Stored samples, in arrival order.
    pub samples: Vec<Sample>,
    /// Batches stored.
    pub batches: u64,
    /// Highest sequence stored per client (deduplication of retransmissions).
    last_sequence: HashMap<u64, u64>,
    log: std::sync::Arc<File>,
    log_path: PathBuf,
}

/// Outcome of [`RobotStore::append`].
#[cfg(test)]
#[derive(Debug, PartialEq, Eq)]
pub enum Appended {
    /// Written (not yet synced).
    New,
    /// Already stored earlier (a retransmission); nothing written.
    Duplicate,
}

impl RobotStore {
    /// Whether `(client, sequence)` is already stored.
    pub fn is_duplicate(&self, client: u64, sequence: u64) -> bool {
        self.last_sequence
            .get(&client)
            .is_some_and(|&s| sequence <= s)
    }

    /// Appends a batch to the log (call [`RobotStore::sync`] before acknowledging it).
    #[cfg(test)]
    pub fn append(
        &mut self,
        client: u64,
        sequence: u64,
        n_joints: usize,
        records: &[SampleRecord],
        samples: &[Sample],
    ) -> Result<Appended, StoreError> {
        match self.stage(client, sequence, n_joints, records, samples) {
            Some(rec) => {
                write_record(&self.log, &self.log_path, &rec)?;
                Ok(Appended::New)
            }
            None => Ok(Appended::Duplicate),
        }
    }

    /// Takes a batch into the in-memory state and returns its encoded log record, which the
    /// caller writes with [`write_record`] (on the daemon's writer thread) and syncs before
    /// acknowledging; `None` for a retransmission already stored.
    pub fn stage(
        &mut self,
        client: u64,
        sequence: u64,
        n_joints: usize,
        records: &[SampleRecord],
        samples: &[Sample],
    ) -> Option<Vec<u8>> {
        if self.is_duplicate(client, sequence) {
            return None;
        }
        let len = 24 + records.len() * RECORD_BYTES;
        let mut rec = Vec::with_capacity(12 + len);
        rec.extend_from_slice(&LOG_MAGIC.to_le_bytes());
        rec.extend_from_slice(&(len as u32).to_le_bytes());
        rec.extend_from_slice(&[0; 4]); // the checksum, below
        rec.extend_from_slice(&client.to_le_bytes());
        rec.extend_from_slice(&sequence.to_le_bytes());
        rec.extend_from_slice(&(n_joints as u32).to_le_bytes());
        rec.extend_from_slice(&(records.len() as u32).to_le_bytes());
        encode_records(records, &mut rec);
        let crc = crc32fast::hash(&rec[12..]);
        rec[8..12].copy_from_slice(&crc.to_le_bytes());
        self.samples.extend_from_slice(samples);
        self.batches += 1;
        self.last_sequence.insert(client, sequence);
        Some(rec)
    }

    /// Makes every appended batch durable.
    pub fn sync(&mut self) -> Result<(), StoreError> {
        self.log.sync_data().map_err(io(&self.log_path))
    }

    /// The log file, for syncing it on another thread (see the daemon's syncer).
    pub fn log_handle(&self) -> (std::sync::Arc<File>, PathBuf) {
        (self.log.clone(), self.log_path.clone())
    }

    /// The model of `version`, if kept.
    pub fn version(&self, version: u32) -> Option<&StoredVersion> {
        self.versions.iter().find(|v| v.version == version)
    }

    /// Adds a calibrated version, makes it current and persists; keeps at most `max_versions`
    /// (dropping the oldest calibrated versions that are not current; version 0 always stays).
    pub fn add_version(
        &mut self,
        model: &PoeModel,
        report: String,
        samples: u64,
        rms_position: Option<f64>,
        max_versions: usize,
    ) -> Result<u32, StoreError> {
        let version = self.next_version;
        self.next_version += 1;
        self.versions.push(StoredVersion {
            version,
            created_unix: now_unix(),
            samples,
            rms_position,
            model: model_to_json(model),
            report: Some(report),
        });
        self.current = version;
        while self.versions.len() > max_versions.max(2) {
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
        self.persist()?;
        Ok(version)
    }

    /// Makes `version` current and persists.
    pub fn rollback(&mut self, version: u32) -> bool {
        if self.version(version).is_none() {
            return false;
        }
        self.current = version;
        true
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

    /// Writes `state.json` by atomic replace.
    pub fn persist(&self) -> Result<(), StoreError> {
        let file = RobotFile {
            format: ROBOT_FORMAT.into(),
            name: self.name.clone(),
            current: self.current,
            next_version: self.next_version,
            versions: self.versions.clone(),
        };
        let text = serde_json::to_vec_pretty(&file).expect("state serialises");
        write_atomic(&self.dir.join("state.json"), &text)
    }
}

fn now_unix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

// The log stores records in their in-memory layout, which is little-endian only on
// little-endian hosts; the format is documented as little-endian.
#[cfg(not(target_endian = "little"))]
compile_error!("the sample log format assumes a little-endian host");

fn encode_records(records: &[SampleRecord], out: &mut Vec<u8>) {
    out.extend_from_slice(bytemuck::cast_slice(records));
}

fn decode_record(b: &[u8]) -> SampleRecord {
    bytemuck::pod_read_unaligned(&b[..RECORD_BYTES])
}

/// The data directory: the registry and every robot's store.
pub struct Store {
    dir: PathBuf,
    /// Robots by name.
    pub robots: HashMap<String, RobotStore>,
}

/// What recovery found, for the log.
#[derive(Debug, Default)]
pub struct Recovery {
    /// Robots loaded.
    pub robots: usize,
    /// Samples replayed.
    pub samples: usize,
    /// Bytes of torn tail cut from logs.
    pub cut_bytes: u64,
}

impl Store {
    /// Opens (creating if needed) the data directory and recovers every robot.
    pub fn open(dir: &Path) -> Result<(Store, Recovery), StoreError> {
        std::fs::create_dir_all(dir.join("robots")).map_err(io(dir))?;
        let reg_path = dir.join("registry.json");
        let names = match std::fs::read(&reg_path) {
            Ok(b) => {
                let r: RegistryFile =
                    serde_json::from_slice(&b).map_err(|e| StoreError::Corrupt {
                        file: reg_path.display().to_string(),
                        reason: e.to_string(),
                    })?;
                if r.format != REGISTRY_FORMAT {
                    return Err(StoreError::Corrupt {
                        file: reg_path.display().to_string(),
                        reason: format!("format {:?}, expected {REGISTRY_FORMAT:?}", r.format),
                    });
                }
                r.robots
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(io(&reg_path)(e)),
        };
        let mut store = Store {
            dir: dir.to_path_buf(),
            robots: HashMap::new(),
        };
        let mut rec = Recovery::default();
        for name in names {
            let (robot, cut) = store.load_robot(&name)?;
            rec.robots += 1;
            rec.samples += robot.samples.len();
            rec.cut_bytes += cut;
            store.robots.insert(name, robot);
        }
        Ok((store, rec))
    }

    fn robot_dir(&self, name: &str) -> PathBuf {
        self.dir.join("robots").join(name)
    }

    fn load_robot(&self, name: &str) -> Result<(RobotStore, u64), StoreError> {
        let dir = self.robot_dir(name);
        let state_path = dir.join("state.json");
        let corrupt = |reason: String| StoreError::Corrupt {
            file: state_path.display().to_string(),
            reason,
        };
        let bytes = std::fs::read(&state_path).map_err(io(&state_path))?;
        let file: RobotFile = serde_json::from_slice(&bytes).map_err(|e| corrupt(e.to_string()))?;
        if file.format != ROBOT_FORMAT {
            return Err(corrupt(format!("format {:?}", file.format)));
        }
        let nominal_text = file
            .versions
            .iter()
            .find(|v| v.version == 0)
            .ok_or_else(|| corrupt("no version 0 (nominal)".into()))?
            .model
            .clone();
        let nominal = parse_model(&nominal_text, &state_path.display().to_string())
            .map_err(|e| corrupt(e.to_string()))?;
        let log_path = dir.join("samples.log");
        let mut log = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&log_path)
            .map_err(io(&log_path))?;
        let mut data = Vec::new();
        log.read_to_end(&mut data).map_err(io(&log_path))?;
        let mut robot = RobotStore {
            dir,
            name: name.to_string(),
            nominal,
            versions: file.versions,
            current: file.current,
            next_version: file.next_version,
            samples: Vec::new(),
            batches: 0,
            last_sequence: HashMap::new(),
            log: std::sync::Arc::new(log),
            log_path: log_path.clone(),
        };
        let good = replay(&data, &mut robot);
        let cut = data.len() as u64 - good as u64;
        if cut > 0 {
            tracing::warn!(
                file = %log_path.display(),
                offset = good,
                bytes = cut,
                "cutting a torn or corrupt tail from the sample log"
            );
            robot.log.set_len(good as u64).map_err(io(&log_path))?;
            robot.log.sync_all().map_err(io(&log_path))?;
        }
        Ok((robot, cut))
    }

    fn persist_registry(&self) -> Result<(), StoreError> {
        let mut robots: Vec<String> = self.robots.keys().cloned().collect();
        robots.sort();
        let text = serde_json::to_vec_pretty(&RegistryFile {
            format: REGISTRY_FORMAT.into(),
            robots,
        })
        .expect("registry serialises");
        write_atomic(&self.dir.join("registry.json"), &text)
    }

    /// Registers a robot with its nominal model; durable on return.
    pub fn register(&mut self, name: &str, nominal: &PoeModel) -> Result<(), StoreError> {
        let dir = self.robot_dir(name);
        // A leftover directory of a robot removed before a crash is stale: start afresh.
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let log_path = dir.join("samples.log");
        let log = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&log_path)
            .map_err(io(&log_path))?;
        let robot = RobotStore {
            dir: dir.clone(),
            name: name.to_string(),
            nominal: nominal.clone(),
            versions: vec![StoredVersion {
                version: 0,
                created_unix: now_unix(),
                samples: 0,
                rms_position: None,
                model: model_to_json(nominal),
                report: None,
            }],
            current: 0,
            next_version: 1,
            samples: Vec::new(),
            batches: 0,
            last_sequence: HashMap::new(),
            log: std::sync::Arc::new(log),
            log_path,
        };
        robot.persist()?;
        sync_dir(&self.dir.join("robots"))?;
        self.robots.insert(name.to_string(), robot);
        if let Err(e) = self.persist_registry() {
            self.robots.remove(name);
            return Err(e);
        }
        Ok(())
    }

    /// Removes a robot: first from the registry (durably), then its files.
    pub fn remove(&mut self, name: &str) -> Result<bool, StoreError> {
        let Some(robot) = self.robots.remove(name) else {
            return Ok(false);
        };
        if let Err(e) = self.persist_registry() {
            self.robots.insert(name.to_string(), robot);
            return Err(e);
        }
        let _ = std::fs::remove_dir_all(&robot.dir);
        Ok(true)
    }
}

/// Replays log records into `robot`; returns the length of the good prefix.
fn replay(data: &[u8], robot: &mut RobotStore) -> usize {
    let mut at = 0;
    let u32_at = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
    let u64_at = |at: usize| u64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"));
    while at + 12 <= data.len() {
        if u32_at(at) != LOG_MAGIC {
            break;
        }
        let len = u32_at(at + 4) as usize;
        let crc = u32_at(at + 8);
        let body = at + 12;
        if len < 24 || body + len > data.len() || crc32fast::hash(&data[body..body + len]) != crc {
            break;
        }
        let client = u64_at(body);
        let sequence = u64_at(body + 8);
        let n_joints = u32_at(body + 16) as usize;
        let count = u32_at(body + 20) as usize;
        if len != 24 + count * RECORD_BYTES {
            break;
        }
        let mut samples = Vec::with_capacity(count);
        let mut ok = true;
        for k in 0..count {
            let off = body + 24 + k * RECORD_BYTES;
            match decode_record(&data[off..off + RECORD_BYTES]).to_sample(k, n_joints) {
                Ok(s) => samples.push(s),
                Err(e) => {
                    tracing::warn!(robot = %robot.name, error = %e, "invalid record in the sample log");
                    ok = false;
                    break;
                }
            }
        }
        if !ok {
            break;
        }
        robot.samples.extend(samples);
        robot.batches += 1;
        let last = robot.last_sequence.entry(client).or_insert(0);
        *last = (*last).max(sequence);
        at = body + len;
    }
    at
}

#[cfg(test)]
mod tests {
    use super::*;
    use poe_calib_proto::builtin;

    fn records(n: usize) -> (Vec<SampleRecord>, Vec<Sample>) {
        let data = poe_calib_client_free_samples(n);
        (data.iter().map(SampleRecord::from_sample).collect(), data)
    }

    fn poe_calib_client_free_samples(n: usize) -> Vec<Sample> {
        let m = builtin::puma560_actual();
        (0..n)
            .map(|i| {
                let q: Vec<f64> = (0..6).map(|j| ((i * 7 + j) as f64).sin()).collect();
                Sample::new(&q, poe_calib_proto::Target::Pose(m.forward(&q)), None)
            })
            .collect()
    }

    #[test]
    fn log_survives_reopen_dedups_and_cuts_a_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        {
            let (mut st, _) = Store::open(dir.path()).unwrap();
            st.register("r1", &nominal).unwrap();
            let r = st.robots.get_mut("r1").unwrap();
            let (recs, samples) = records(5);
            assert_eq!(r.append(9, 1, 6, &recs, &samples).unwrap(), Appended::New);
            assert_eq!(
                r.append(9, 1, 6, &recs, &samples).unwrap(),
                Appended::Duplicate
            );
            assert_eq!(
                r.append(9, 2, 6, &recs[..2], &samples[..2]).unwrap(),
                Appended::New
            );
            r.sync().unwrap();
        }
        let log = dir.path().join("robots/r1/samples.log");
        let full = std::fs::metadata(&log).unwrap().len();
        // Tear the last record in half.
        let f = OpenOptions::new().write(true).open(&log).unwrap();
        f.set_len(full - 100).unwrap();
        let (st, rec) = Store::open(dir.path()).unwrap();
        let r = &st.robots["r1"];
        assert_eq!(r.samples.len(), 5);
        assert!(rec.cut_bytes > 0);
        assert!(
            !r.is_duplicate(9, 2),
            "the torn batch is not stored, so not a duplicate"
        );
        assert!(r.is_duplicate(9, 1));
        // Replay decodes exactly what ingest decoded from the same records.
        let expected: Vec<Sample> = records(5)
            .0
            .iter()
            .enumerate()
            .map(|(i, rec)| rec.to_sample(i, 6).unwrap())
            .collect();
        assert_eq!(r.samples, expected);
    }

    #[test]
    fn versions_persist_and_are_bounded() {
        let dir = tempfile::tempdir().unwrap();
        let nominal = builtin::puma560_nominal();
        let (mut st, _) = Store::open(dir.path()).unwrap();
        st.register("r1", &nominal).unwrap();
        let r = st.robots.get_mut("r1").unwrap();
        for _ in 0..5 {
            r.add_version(&nominal, "{}".into(), 3, Some(0.1), 3)
                .unwrap();
        }
        assert_eq!(
            r.versions.iter().map(|v| v.version).collect::<Vec<_>>(),
            vec![0, 4, 5]
        );
        drop(st);
        let (st, _) = Store::open(dir.path()).unwrap();
        assert_eq!(st.robots["r1"].current, 5);
        assert_eq!(st.robots["r1"].history().len(), 3);
    }
}
