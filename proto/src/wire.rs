//! The daemon's wire protocol: service names, the zero-copy batch payloads of the hot path, and
//! the bincode-encoded control messages. `docs/PROTOCOL.md` documents the same for other languages.
//!
//! Hot path: a client writes measurement batches straight into a loaned slice of
//! [`SampleRecord`]s with a [`BatchHeader`] user header on its own batch service. Control path:
//! [`Envelope`]s of [`Request`]s on the shared control service, and [`ReplyEnvelope`]s on the
//! client's reply service, encoded by [`codec`] (the only module that knows bincode).

use crate::lie::Se3;
use crate::measurement::{Sample, Sigma, Target};
use crate::model::{MAX_JOINTS, MAX_LENGTH};
use iceoryx2::prelude::*;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Protocol version, in every batch header and control envelope. Bumped on any layout change.
pub const PROTOCOL_VERSION: u32 = 3;

/// Most samples in one batch (the batch service's largest slice).
pub const MAX_BATCH_SAMPLES: usize = 4096;
/// Longest robot name, in bytes (ASCII letters, digits, `-`, `_`).
pub const MAX_ROBOT_NAME: usize = 63;
/// Largest encoded control message accepted by either side, in bytes.
pub const MAX_CONTROL_BYTES: usize = 4 << 20;
/// Most clients connected to one daemon at a time (publishers on the control service).
pub const MAX_CLIENTS: usize = 512;

/// The shared control service (client -> daemon, `[u8]`), and the name of the daemon's wake-up
/// event service, which every client notifies after publishing on any daemon-bound service.
pub const CONTROL_SERVICE: &str = "poe-calib/v1/control";

/// The per-client batch service (client -> daemon, `[SampleRecord]` with a [`BatchHeader`]).
pub fn batch_service(client: u64) -> String {
    format!("poe-calib/v1/client/{client:016x}/batch")
}

/// The per-client reply service (daemon -> client, `[u8]`) and its paired event service.
pub fn reply_service(client: u64) -> String {
    format!("poe-calib/v1/client/{client:016x}/reply")
}

/// Queue depth of the per-client batch service: batches in flight before the client must wait
/// for the daemon to drain.
pub const BATCH_BUFFER: usize = 16;
/// Queue depth of the per-client reply service. It overflows safely (the oldest reply is
/// dropped), so a client that stops reading can never block the daemon.
pub const REPLY_BUFFER: usize = 64;
/// Queue depth of each client's publisher on the shared control service.
pub const CONTROL_BUFFER: usize = 64;

/// The namespace every service, shm file and node lives in.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Namespace {
    name: String,
}

/// Environment variable naming the namespace when `--namespace` is not given.
pub const NAMESPACE_ENV: &str = "POE_CALIB_NAMESPACE";

impl Namespace {
    /// A namespace by name: 1-40 ASCII letters, digits, `-` or `_`.
    pub fn new(name: &str) -> Result<Self, String> {
        if !is_plain_name(name, 40) {
            return Err(format!(
                "namespace {name:?}: use 1-40 ASCII letters, digits, '-' or '_'"
            ));
        }
        Ok(Namespace {
            name: name.to_string(),
        })
    }

    /// `explicit`, else `$POE_CALIB_NAMESPACE`, else `default`.
    pub fn resolve(explicit: Option<&str>) -> Result<Self, String> {
        match explicit {
            Some(n) => Self::new(n),
            None => match std::env::var(NAMESPACE_ENV) {
                Ok(n) if !n.is_empty() => Self::new(&n),
                _ => Self::new("default"),
            },
        }
    }

    /// The namespace's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Where iceoryx2 keeps this namespace's regular files: `$POE_CALIB_RUNTIME_DIR`, else
    /// `$XDG_RUNTIME_DIR/poe-calib`, else `/tmp/poe-calib-$USER`, then `/<namespace>/`.
    pub fn root_path(&self) -> std::path::PathBuf {
        let base = std::env::var_os("POE_CALIB_RUNTIME_DIR")
            .map(std::path::PathBuf::from)
            .or_else(|| {
                std::env::var_os("XDG_RUNTIME_DIR")
                    .map(|d| std::path::PathBuf::from(d).join("poe-calib"))
            })
            .unwrap_or_else(|| {
                let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
                std::path::PathBuf::from(format!("/tmp/poe-calib-{user}"))
            });
        base.join(&self.name)
    }

    /// The shm file prefix: `poe_<namespace>_`.
    pub fn prefix(&self) -> String {
        format!("poe_{}_", self.name)
    }

    /// The iceoryx2 configuration of this namespace (prefix and root path).
    pub fn config(&self) -> Result<Config, String> {
        let mut c = Config::default();
        c.global.prefix = FileName::new(self.prefix().as_bytes())
            .map_err(|e| format!("namespace prefix: {e:?}"))?;
        let mut root = self.root_path().display().to_string();
        root.push('/');
        c.global
            .set_root_path(&Path::new(root.as_bytes()).map_err(|e| format!("root path: {e:?}"))?);
        Ok(c)
    }

    /// The live process a lock file of this namespace's runtime directory names (the daemon's
    /// `daemon.lock`): its first number is a pid, checked in `/proc` where there is one. `None`
    /// when there is no such file or its process is gone.
    pub fn holder(&self, lock: &str) -> Option<u32> {
        let text = std::fs::read_to_string(self.root_path().join(lock)).ok()?;
        let pid: u32 = text
            .split(|c: char| !c.is_ascii_digit())
            .find(|t| !t.is_empty())?
            .parse()
            .ok()?;
        let proc = std::path::Path::new("/proc");
        (!proc.exists() || proc.join(pid.to_string()).exists()).then_some(pid)
    }

    /// Whether a `poe-calib link` runs for this namespace on this machine: it holds a shared
    /// lock on `link.lock` while it runs (the probe takes the lock exclusively for an instant,
    /// which a starting link waits out).
    pub fn link_running(&self) -> bool {
        let Ok(f) = std::fs::File::open(self.root_path().join("link.lock")) else {
            return false;
        };
        match f.try_lock() {
            Ok(()) => {
                let _ = f.unlock();
                false
            }
            Err(std::fs::TryLockError::WouldBlock) => true,
            Err(std::fs::TryLockError::Error(_)) => true,
        }
    }

    /// Removes what iceoryx2 leaves behind for this namespace (its `/dev/shm` files and root
    /// directory). Only for namespaces no process uses any more (tests, the demo).
    pub fn remove_leftovers(&self) {
        let prefix = self.prefix();
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        let _ = std::fs::remove_dir_all(self.root_path());
    }
}

/// Whether `name` is 1..=`max` ASCII letters, digits, `-` or `_` (namespaces, robots).
fn is_plain_name(name: &str, max: usize) -> bool {
    !name.is_empty()
        && name.len() <= max
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// Checks a robot name: 1-63 ASCII letters, digits, `-` or `_`.
pub fn check_robot_name(name: &str) -> Result<(), String> {
    if !is_plain_name(name, MAX_ROBOT_NAME) {
        return Err(format!(
            "robot name {name:?}: use 1-{MAX_ROBOT_NAME} ASCII letters, digits, '-' or '_'"
        ));
    }
    Ok(())
}

/// A robot's credential: 128 random bits chosen by the process that registers the robot. Every
/// request that changes a robot (its batches, calibrations, rollbacks, its removal) must carry
/// it, so one robot's process cannot change another robot's data or model, by mistake or by
/// design. Reading (models, history, status) needs none. It is a capability, not a password
/// hash: whoever holds it may write the robot; keep it as you keep the robot's configuration.
/// The all-zero value is "none" and never authorises anything.
#[derive(Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Credential(pub [u8; 16]);

impl Credential {
    /// The empty credential (authorises nothing).
    pub const NONE: Credential = Credential([0; 16]);

    /// A fresh credential from the operating system's random source.
    pub fn random() -> Credential {
        let mut b = [0u8; 16];
        getrandom::fill(&mut b).expect("the operating system's random source");
        Credential(b)
    }

    /// Whether this is [`Credential::NONE`].
    pub fn is_none(&self) -> bool {
        self.0 == [0; 16]
    }

    /// Whether `other` is this credential, compared in constant time (and never for NONE).
    pub fn authorises(&self, other: &Credential) -> bool {
        let diff = self
            .0
            .iter()
            .zip(&other.0)
            .fold(0u8, |d, (a, b)| d | (a ^ b));
        diff == 0 && !self.is_none()
    }
}

impl std::fmt::Display for Credential {
    /// 32 lower-case hexadecimal digits.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.iter().try_for_each(|b| write!(f, "{b:02x}"))
    }
}

impl std::fmt::Debug for Credential {
    /// Never prints the secret (logs and panics show `Credential(..)`).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.is_none() {
            "Credential(none)"
        } else {
            "Credential(..)"
        })
    }
}

impl std::str::FromStr for Credential {
    type Err = String;
    /// 32 hexadecimal digits.
    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.len() != 32 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err("a credential is 32 hexadecimal digits".into());
        }
        let mut b = [0u8; 16];
        for (i, x) in b.iter_mut().enumerate() {
            *x = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).expect("hex digits");
        }
        Ok(Credential(b))
    }
}

/// The user header of every batch: which robot, which batch, how many samples.
#[derive(Debug, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("poe_calib::BatchHeader")]
pub struct BatchHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// Joint count of every sample in the batch.
    pub n_joints: u32,
    /// The client's batch sequence number: 1, 2, 3, ... per client, never reused. The daemon
    /// stores a batch at most once per (client, sequence).
    pub sequence: u64,
    /// Samples in the payload (equal to the slice length).
    pub count: u32,
    /// Bit set of [`FLAG_REPEAT`]; other bits zero.
    pub flags: u32,
    /// Length of the robot's name in `robot`.
    pub robot_len: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The robot's [`Credential`], as given at registration.
    pub credential: [u8; 16],
    /// The robot's name, ASCII, `robot_len` bytes, zero-padded.
    pub robot: [u8; 64],
}

impl Default for BatchHeader {
    fn default() -> Self {
        BatchHeader {
            version: PROTOCOL_VERSION,
            n_joints: 0,
            sequence: 0,
            count: 0,
            flags: 0,
            robot_len: 0,
            reserved: 0,
            credential: [0; 16],
            robot: [0; 64],
        }
    }
}

impl BatchHeader {
    /// A header for `count` samples of `robot` (the name must pass [`check_robot_name`]),
    /// carrying the robot's credential.
    pub fn new(
        robot: &str,
        credential: Credential,
        n_joints: usize,
        sequence: u64,
        count: usize,
    ) -> Self {
        let mut h = BatchHeader {
            n_joints: n_joints as u32,
            sequence,
            count: count as u32,
            robot_len: robot.len().min(64) as u32,
            credential: credential.0,
            ..Default::default()
        };
        h.robot[..h.robot_len as usize].copy_from_slice(&robot.as_bytes()[..h.robot_len as usize]);
        h
    }

    /// The robot name, if the header's bytes form one.
    pub fn robot(&self) -> Result<&str, String> {
        let len = self.robot_len as usize;
        if len > MAX_ROBOT_NAME {
            return Err(format!("header: robot_len {len} exceeds {MAX_ROBOT_NAME}"));
        }
        let name = std::str::from_utf8(&self.robot[..len])
            .map_err(|_| "header: robot name is not UTF-8".to_string())?;
        check_robot_name(name)?;
        Ok(name)
    }
}

/// `BatchHeader::flags` bit: store the batch even when a batch of the same samples is stored
/// already (a real repeat). Without it the daemon answers such a batch as a duplicate, whoever
/// sends it, so that a retried push stores nothing twice.
pub const FLAG_REPEAT: u32 = 1;

/// `SampleRecord::kind` of a full-pose measurement.
pub const KIND_POSE: u32 = 1;
/// `SampleRecord::kind` of a position measurement.
pub const KIND_POSITION: u32 = 2;
/// `SampleRecord::kind` a named-target sample encodes to (`point[0]` its index). The daemon
/// does not take named targets yet and refuses the kind; the client library refuses such a
/// sample before sending it.
pub const KIND_NAMED: u32 = 3;
/// `SampleRecord::flags` bit: `sigma` holds this sample's own sigma.
pub const FLAG_SIGMA: u32 = 1;

/// One measurement on the wire, fixed size (272 bytes, no padding), in the host's byte order
/// (little-endian IEEE 754 on every platform iceoryx2 shares memory on).
#[derive(Debug, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("poe_calib::SampleRecord")]
pub struct SampleRecord {
    /// Joint values; entries at and past the header's `n_joints` are ignored (write 0).
    pub q: [f64; MAX_JOINTS],
    /// [`KIND_POSE`] or [`KIND_POSITION`].
    pub kind: u32,
    /// Bit set of [`FLAG_SIGMA`].
    pub flags: u32,
    /// Pose: the rotation `base_from_tool`, row-major. Position: ignored.
    pub rotation: [f64; 9],
    /// Pose: the translation. Position: the measured position in the base frame.
    pub translation: [f64; 3],
    /// Position: the target's coordinates in the tool frame. Pose: ignored.
    pub point: [f64; 3],
    /// With [`FLAG_SIGMA`]: `[position, rotation]` standard deviations.
    pub sigma: [f64; 2],
}

impl Default for SampleRecord {
    fn default() -> Self {
        SampleRecord {
            q: [0.0; MAX_JOINTS],
            kind: 0,
            flags: 0,
            rotation: [0.0; 9],
            translation: [0.0; 3],
            point: [0.0; 3],
            sigma: [0.0; 2],
        }
    }
}

/// Why a [`SampleRecord`] does not decode to a [`Sample`]; `field` names the record field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("sample {index}: {field}: {reason}")]
pub struct RecordError {
    /// Index of the sample in its batch.
    pub index: usize,
    /// The offending field, e.g. `q[2]` or `rotation`.
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

impl SampleRecord {
    /// The record of a sample.
    pub fn from_sample(s: &Sample) -> Self {
        let mut r = SampleRecord {
            q: s.q,
            ..Default::default()
        };
        match &s.target {
            Target::Pose(t) => {
                r.kind = KIND_POSE;
                for i in 0..3 {
                    for j in 0..3 {
                        r.rotation[3 * i + j] = t.rot[(i, j)];
                    }
                    r.translation[i] = t.trans[i];
                }
            }
            Target::Position { position, point } => {
                r.kind = KIND_POSITION;
                for i in 0..3 {
                    r.translation[i] = position[i];
                    r.point[i] = point[i];
                }
            }
            Target::Named { position, target } => {
                r.kind = KIND_NAMED;
                for i in 0..3 {
                    r.translation[i] = position[i];
                }
                r.point[0] = *target as f64;
            }
        }
        if let Some(sg) = s.sigma {
            r.flags |= FLAG_SIGMA;
            r.sigma = [sg.position, sg.rotation];
        }
        r
    }

    /// Decodes and validates sample `index` of a batch with `n_joints` joints: finite values,
    /// a known kind, an orthonormal rotation (to 1e-6), positive sigmas.
    pub fn to_sample(&self, index: usize, n_joints: usize) -> Result<Sample, RecordError> {
        let err = |field: String, reason: &str| RecordError {
            index,
            field,
            reason: reason.to_string(),
        };
        // Finite, and within the file formats' range (|x| <= 1e9, see `model::MAX_LENGTH`).
        let finite = |name: &str, xs: &[f64]| -> Result<(), RecordError> {
            match xs
                .iter()
                .position(|x| !(x.is_finite() && x.abs() <= MAX_LENGTH))
            {
                Some(k) if xs[k].is_finite() => Err(err(
                    format!("{name}[{k}]"),
                    &format!("{:e} is out of range (|x| <= {MAX_LENGTH:e})", xs[k]),
                )),
                Some(k) => Err(err(format!("{name}[{k}]"), "not a finite number")),
                None => Ok(()),
            }
        };
        if n_joints > MAX_JOINTS {
            return Err(err("n_joints".into(), "more than 16 joints"));
        }
        finite("q", &self.q[..n_joints])?;
        let mut q = [0.0; MAX_JOINTS];
        q[..n_joints].copy_from_slice(&self.q[..n_joints]);
        if self.flags & !FLAG_SIGMA != 0 {
            return Err(err("flags".into(), "unknown flag bits"));
        }
        let sigma = if self.flags & FLAG_SIGMA != 0 {
            finite("sigma", &self.sigma)?;
            let s = Sigma {
                position: self.sigma[0],
                rotation: self.sigma[1],
            };
            s.check().map_err(|e| err("sigma".into(), &e))?;
            Some(s)
        } else {
            None
        };
        let target = match self.kind {
            KIND_POSE => {
                finite("rotation", &self.rotation)?;
                finite("translation", &self.translation)?;
                let rot = Matrix3::from_row_slice(&self.rotation);
                let dev = Se3::orthonormality_error(&rot);
                if dev > crate::formats::ORTHONORMAL_TOLERANCE || rot.determinant() < 0.0 {
                    return Err(err(
                        "rotation".into(),
                        &format!("not a rotation (|R^T R - I| = {dev:.1e} or det < 0)"),
                    ));
                }
                Target::Pose(Se3 {
                    rot: crate::formats::as_rotation(&rot),
                    trans: Vector3::from_column_slice(&self.translation),
                })
            }
            KIND_POSITION => {
                finite("translation", &self.translation)?;
                finite("point", &self.point)?;
                Target::Position {
                    position: Vector3::from_column_slice(&self.translation),
                    point: Vector3::from_column_slice(&self.point),
                }
            }
            KIND_NAMED => return Err(err(
                "kind".into(),
                "a named target (kind 3) is not accepted by the daemon; give the target's point",
            )),
            k => {
                return Err(err(
                    "kind".into(),
                    &format!("unknown kind {k} (1 pose, 2 position)"),
                ))
            }
        };
        Ok(Sample { q, target, sigma })
    }
}

/// Solver options a calibration request may set; `None` keeps the daemon's default.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CalibrateOptions {
    /// `"lm"` (default) or `"gn"`.
    pub method: Option<String>,
    /// `"tool"` (default) or `"spatial"`.
    pub residual: Option<String>,
    /// Sigma for samples without their own.
    pub sigma: Option<Sigma>,
    /// Also estimate joint offsets.
    pub estimate_offsets: bool,
    /// Iteration limit.
    pub max_iterations: Option<u32>,
    /// `"given"` (default: the samples are in the frame the nominal assumes) or `"estimate"`
    /// (they are in an instrument's frame: the robot base's pose in it is estimated).
    pub base: Option<String>,
}

/// A control request (client -> daemon).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// Announces the client; the daemon opens its batch and reply services. Sent on connect and
    /// again whenever the client retransmits (the daemon may have restarted).
    Hello {
        /// The client's process id (liveness).
        pid: u32,
    },
    /// The client is leaving; the daemon drops its ports.
    Goodbye,
    /// Registers a robot with its nominal model (`poe-model/1` JSON). Registering an existing
    /// robot with the same nominal model succeeds; with another, it fails.
    Register {
        /// Robot name.
        robot: String,
        /// Nominal model, `poe-model/1` JSON.
        model: String,
        /// The robot's credential from now on (not [`Credential::NONE`]). Registering again
        /// with the same model and credential succeeds; with another credential it fails.
        credential: Credential,
    },
    /// Calibrates the robot from its stored samples, starting from its nominal model.
    Calibrate {
        /// Robot name.
        robot: String,
        /// Solver options.
        options: CalibrateOptions,
        /// The robot's credential.
        credential: Credential,
    },
    /// Asks for a model: the current one, or a given version (0 is the nominal).
    GetModel {
        /// Robot name.
        robot: String,
        /// Version; `None` for the current.
        version: Option<u32>,
    },
    /// Asks for the robot's model versions.
    History {
        /// Robot name.
        robot: String,
    },
    /// Makes an earlier version current.
    Rollback {
        /// Robot name.
        robot: String,
        /// Version to make current (0 is the nominal).
        version: u32,
        /// The robot's credential.
        credential: Credential,
    },
    /// Removes the robot, its models and its samples.
    Remove {
        /// Robot name.
        robot: String,
        /// The robot's credential.
        credential: Credential,
    },
    /// Asks for the daemon's status.
    Status,
}

/// A control message as sent: version, sender and request id around the request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The sending client's id (names its services).
    pub client: u64,
    /// The client's request id, echoed in every reply to it.
    pub request: u64,
    /// The request.
    pub body: Request,
}

/// Declares [`ErrorCode`] and its conversion from the wire number from one list.
macro_rules! error_codes {
    ($($(#[$doc:meta])* $name:ident = $value:literal,)+) => {
        /// Error codes of [`Reply::Error`] and [`Reply::BatchRejected`]. On the wire each is its
        /// number (a `u32`), not its declaration index, so codes stay stable as variants are
        /// added.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
        #[serde(into = "u32", try_from = "u32")]
        #[repr(u32)]
        pub enum ErrorCode {
            $($(#[$doc])* $name = $value,)+
        }

        impl TryFrom<u32> for ErrorCode {
            type Error = String;
            fn try_from(v: u32) -> Result<Self, String> {
                match v {
                    $($value => Ok(ErrorCode::$name),)+
                    _ => Err(format!("unknown error code {v}")),
                }
            }
        }
    };
}

error_codes! {
    /// The message could not be decoded or is too large.
    Malformed = 1,
    /// The protocol version is not this daemon's.
    UnsupportedVersion = 2,
    /// No robot of that name.
    UnknownRobot = 3,
    /// A sample of a batch is invalid (the message names sample and field); nothing was stored.
    InvalidSample = 4,
    /// The batch's joint count is not the robot's.
    JointCount = 5,
    /// The robot's sample store is at its bound; nothing was stored.
    StoreFull = 6,
    /// The model is invalid, or differs from the registered one.
    InvalidModel = 7,
    /// No such model version.
    UnknownVersion = 8,
    /// The calibration failed (no samples, non-finite result).
    CalibrationFailed = 9,
    /// Writing to the data directory failed; nothing was acknowledged.
    Storage = 10,
    /// The daemon is shutting down.
    ShuttingDown = 11,
    /// A bound was hit (robots, clients, queued solves).
    Limit = 12,
    /// Invalid request arguments (robot name, options).
    InvalidArgument = 13,
    /// The request or batch does not carry the robot's credential; nothing was changed.
    Unauthorized = 14,
    /// A batch's sequence is 0 (they start at 1), or so far below the client's highest that the
    /// daemon cannot tell a retransmission from a new batch; nothing was stored.
    InvalidSequence = 15,
}

impl From<ErrorCode> for u32 {
    fn from(c: ErrorCode) -> u32 {
        c as u32
    }
}

/// One model version in a robot's history.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VersionInfo {
    /// Version number (0 is the nominal, calibrations count up from 1).
    pub version: u32,
    /// Unix time of creation, seconds.
    pub created_unix: u64,
    /// Samples the calibration used (0 for the nominal).
    pub samples: u64,
    /// Final RMS position error of the calibration (length unit), if calibrated.
    pub rms_position: Option<f64>,
    /// Whether this is the current version.
    pub current: bool,
}

/// One robot in [`Reply::Status`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotStatus {
    /// Robot name.
    pub name: String,
    /// Stored samples.
    pub samples: u64,
    /// The store's bound on samples.
    pub max_samples: u64,
    /// Current model version.
    pub model_version: u32,
    /// Whether a calibration is running.
    pub solving: bool,
    /// Batches stored.
    pub batches: u64,
    /// Batches rejected.
    pub rejected: u64,
}

/// The daemon's status.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// The daemon's protocol version.
    pub protocol: u32,
    /// Connected clients.
    pub clients: u32,
    /// Robots, by name.
    pub robots: Vec<RobotStatus>,
    /// What the daemon's recovery found in its data directory at start.
    pub storage: StorageStatus,
}

/// What recovery found in the data directory.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StorageStatus {
    /// Damaged records in the middle of a log, quarantined (the records after them kept).
    pub corrupt_records: u64,
    /// Their bytes, kept in the data directory's `quarantine/`.
    pub quarantined_bytes: u64,
    /// Bytes of torn tail cut (a crash during a write; nothing acknowledged).
    pub cut_bytes: u64,
    /// Why `registry.json` was damaged, when its previous generation stood in for it.
    pub registry_fallback: Option<String>,
}

/// A reply (daemon -> client).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Reply {
    /// The client's Hello was taken.
    Welcome {
        /// The daemon's process id.
        pid: u32,
    },
    /// A batch is durable (or was already stored: `duplicate`).
    BatchAck {
        /// The batch's sequence number.
        sequence: u64,
        /// Samples in the batch.
        stored: u32,
        /// The robot's stored samples after it.
        total: u64,
        /// The batch had been stored before (a retransmission); nothing was added.
        duplicate: bool,
    },
    /// A batch was rejected; nothing of it was stored.
    BatchRejected {
        /// The batch's sequence number.
        sequence: u64,
        /// Why.
        code: ErrorCode,
        /// The reason, naming the sample and field.
        message: String,
    },
    /// A request failed.
    Error {
        /// Why.
        code: ErrorCode,
        /// The reason.
        message: String,
    },
    /// A request succeeded with nothing to return.
    Done,
    /// Calibration progress: one per solver iteration.
    Progress {
        /// Iteration (1-based).
        iteration: u32,
        /// Cost after it.
        cost: f64,
    },
    /// A calibration's result.
    Calibrated {
        /// The new model version (now current).
        version: u32,
        /// The calibrated model, `poe-model/1` JSON.
        model: String,
        /// The full solve report, JSON.
        report: String,
    },
    /// A model.
    Model {
        /// Its version.
        version: u32,
        /// The model, `poe-model/1` JSON.
        model: String,
    },
    /// A robot's versions, oldest first.
    History {
        /// The versions.
        versions: Vec<VersionInfo>,
    },
    /// The daemon's status.
    Status(Status),
}

/// A reply as sent: version and the request id it answers (0 for batch replies).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplyEnvelope {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The request answered; 0 for batch acknowledgements and rejections.
    pub request: u64,
    /// The reply.
    pub body: Reply,
}

/// The control codec: bincode 2, standard configuration (little-endian, variable-length
/// integers), every decode bounded by [`MAX_CONTROL_BYTES`]. The only place that knows bincode.
pub mod codec {
    use super::MAX_CONTROL_BYTES;
    use serde::{de::DeserializeOwned, Serialize};

    fn config() -> impl bincode::config::Config {
        bincode::config::standard().with_limit::<MAX_CONTROL_BYTES>()
    }

    /// Encodes a message, and refuses one the other side could not decode. The decode limit
    /// counts each integer and length at its in-memory size (up to 8 bytes for a one-byte
    /// varint), so a message of more than an eighth of the limit is decoded once here to be
    /// sure it fits.
    pub fn encode<T: Serialize + DeserializeOwned>(msg: &T) -> Result<Vec<u8>, String> {
        let v = bincode::serde::encode_to_vec(msg, config()).map_err(|e| e.to_string())?;
        if v.len() > MAX_CONTROL_BYTES {
            return Err(format!(
                "message of {} bytes exceeds the {MAX_CONTROL_BYTES}-byte limit",
                v.len()
            ));
        }
        if v.len() > MAX_CONTROL_BYTES / 8 {
            decode::<T>(&v).map_err(|e| {
                format!(
                    "message of {} bytes does not decode within the {MAX_CONTROL_BYTES}-byte limit: {e}",
                    v.len()
                )
            })?;
        }
        Ok(v)
    }

    /// Decodes a message; trailing bytes, oversize input and bad encodings are errors.
    pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
        if bytes.len() > MAX_CONTROL_BYTES {
            return Err(format!(
                "message of {} bytes exceeds the {MAX_CONTROL_BYTES}-byte limit",
                bytes.len()
            ));
        }
        let (v, used) =
            bincode::serde::decode_from_slice(bytes, config()).map_err(|e| e.to_string())?;
        if used != bytes.len() {
            return Err(format!("{} trailing bytes", bytes.len() - used));
        }
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_reject_bad_fields() {
        let s = Sample::new(
            &[0.1, 0.2, 0.3],
            Target::Pose(Se3::IDENTITY),
            Some(Sigma::default()),
        );
        let r = SampleRecord::from_sample(&s);
        assert_eq!(r.to_sample(0, 3).unwrap(), s);
        let mut bad = r;
        bad.q[2] = f64::NAN;
        let e = bad.to_sample(7, 3).unwrap_err();
        assert_eq!((e.index, e.field.as_str()), (7, "q[2]"));
        let mut bad = r;
        bad.rotation[0] = 2.0;
        assert_eq!(bad.to_sample(0, 3).unwrap_err().field, "rotation");
        let mut bad = r;
        bad.kind = 9;
        assert_eq!(bad.to_sample(0, 3).unwrap_err().field, "kind");
    }

    #[test]
    fn codec_round_trips_and_bounds() {
        let m = Envelope {
            version: PROTOCOL_VERSION,
            client: 42,
            request: 7,
            body: Request::GetModel {
                robot: "r1".into(),
                version: Some(3),
            },
        };
        let bytes = codec::encode(&m).unwrap();
        assert_eq!(codec::decode::<Envelope>(&bytes).unwrap(), m);
        assert!(codec::decode::<Envelope>(&bytes[..bytes.len() - 1]).is_err());
        let mut long = bytes.clone();
        long.push(0);
        assert!(codec::decode::<Envelope>(&long).is_err());
        // A length prefix claiming more than the limit is refused without allocating it.
        let huge = [0x01, 0x2a, 0x07, 0x02, 0xfc, 0xff, 0xff, 0xff, 0x7f];
        assert!(codec::decode::<Envelope>(&huge).is_err());
    }

    #[test]
    fn control_encoding_is_the_documented_one() {
        // docs/PROTOCOL.md spells these bytes out; a change here is a protocol change.
        let env = Envelope {
            version: PROTOCOL_VERSION,
            client: 0x0102_0304_0506_0708,
            request: 7,
            body: Request::GetModel {
                robot: "r1".into(),
                version: Some(300),
            },
        };
        assert_eq!(
            codec::encode(&env).unwrap(),
            [
                3, // version
                253, 8, 7, 6, 5, 4, 3, 2, 1, // client: u64 marker + little-endian
                7, // request
                4, // variant GetModel
                2, b'r', b'1', // robot
                1, 251, 44, 1, // Some(300): u16 marker + little-endian
            ]
        );
        let reply = ReplyEnvelope {
            version: PROTOCOL_VERSION,
            request: 0,
            body: Reply::BatchRejected {
                sequence: 3,
                code: ErrorCode::JointCount,
                message: "x".into(),
            },
        };
        assert_eq!(codec::encode(&reply).unwrap(), [3, 0, 2, 3, 5, 1, b'x']);
        assert!(codec::decode::<ReplyEnvelope>(&[3, 0, 2, 3, 99, 1, b'x'])
            .unwrap_err()
            .contains("unknown error code 99"));
    }

    #[test]
    fn header_names_and_layout_are_stable() {
        assert_eq!(std::mem::size_of::<SampleRecord>(), 272);
        assert_eq!(std::mem::size_of::<BatchHeader>(), 112);
        let c = Credential::random();
        let h = BatchHeader::new("robot-1", c, 6, 5, 20);
        assert_eq!(Credential(h.credential), c);
        assert_eq!(h.robot().unwrap(), "robot-1");
        assert!(Namespace::new("a/b").is_err());
        assert!(check_robot_name("").is_err());
    }

    #[test]
    fn credentials_print_parse_and_authorise_only_themselves() {
        let a = Credential::random();
        let b = Credential::random();
        assert_ne!(a, b);
        let text = a.to_string();
        assert_eq!(text.len(), 32);
        assert_eq!(text.parse::<Credential>().unwrap(), a);
        assert!("xyz".parse::<Credential>().is_err());
        assert!(format!("{:032}", 0)
            .parse::<Credential>()
            .unwrap()
            .is_none());
        assert!(a.authorises(&a) && !a.authorises(&b));
        assert!(!Credential::NONE.authorises(&Credential::NONE));
        assert_eq!(format!("{a:?}"), "Credential(..)");
        // The secret is 16 raw bytes on the wire.
        let env = Envelope {
            version: PROTOCOL_VERSION,
            client: 1,
            request: 1,
            body: Request::Remove {
                robot: "r".into(),
                credential: a,
            },
        };
        let bytes = codec::encode(&env).unwrap();
        assert_eq!(&bytes[bytes.len() - 16..], &a.0);
        assert_eq!(codec::decode::<Envelope>(&bytes).unwrap(), env);
    }
}
