//! The public, versioned JSON file formats `poe-model/1` and `poe-measurements/1`.
//! Loading is strict: every error names the file, the sample (or joint) index and the field.
//!
//! Decoding happens in two stages (validate once, at the boundary): serde reads the raw shapes,
//! then each value is checked and turned into the validated domain types of [`crate::model`] and
//! [`crate::measurement`]. Samples are decoded one at a time so that a shape error still names
//! its sample index.

use crate::lie::Se3;
use crate::measurement::{MeasurementSet, Sample, Sigma, Target, TargetSpec};
use crate::model::{Joint, JointKind, PoeModel, ToolTarget, MAX_JOINTS, MAX_TARGETS};
use nalgebra::{Matrix3, Matrix4, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Format tag of model files.
pub const MODEL_FORMAT: &str = "poe-model/1";
/// Format tag of measurement files.
pub const MEASUREMENTS_FORMAT: &str = "poe-measurements/1";
/// Largest deviation of `R^T R` from `I` accepted in a file; within it rotations are
/// re-orthonormalised (polar decomposition), beyond it loading fails. A rotation matrix written
/// with 6 decimals is off by up to about 3e-6, so the bound sits above that.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-5;

/// Why a file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read or written.
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not JSON of the expected shape.
    #[error("{file}: {field}: {message}")]
    Syntax {
        /// The file.
        file: String,
        /// Where in the document (`document`, `samples[3]`, ...).
        field: String,
        /// The parser's message.
        message: String,
    },
    /// Unknown format or version.
    #[error("{file}: format: unsupported format {found:?}; this version reads {expected:?}")]
    Format {
        /// The file.
        file: String,
        /// The `format` value found.
        found: String,
        /// The format this loader reads.
        expected: &'static str,
    },
    /// A value is out of its domain.
    #[error("{file}: {field}: {message}")]
    Invalid {
        /// The file.
        file: String,
        /// The field path, e.g. `samples[12].pose` or `joints[2].v`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
}

impl LoadError {
    fn invalid(file: &str, field: impl Into<String>, message: impl Into<String>) -> Self {
        LoadError::Invalid {
            file: file.to_string(),
            field: field.into(),
            message: message.into(),
        }
    }
}

#[derive(Deserialize)]
struct FormatProbe {
    format: Option<serde_json::Value>,
}

pub(crate) fn check_format(
    text: &str,
    file: &str,
    expected: &'static str,
) -> Result<(), LoadError> {
    // A document that does not even parse is left to the full decoder, whose error names the
    // element (`samples[3]: ...`) the syntax error sits in.
    let Ok(probe) = serde_json::from_str::<FormatProbe>(text) else {
        return Ok(());
    };
    // What each of poe-calib's JSON documents is, for an error that says which one was given.
    let what = |format: &str| match format.split('/').next().unwrap_or("") {
        "poe-model" => Some("a robot model"),
        "poe-measurements" => Some("a measurement set"),
        "poe-poses" => Some("a list of joint configurations (from `plan`)"),
        "poe-dh" => Some("a DH table"),
        "poe-calib-solve" => Some("a solve report"),
        _ => None,
    };
    match probe.format {
        Some(serde_json::Value::String(s)) if s == expected => Ok(()),
        Some(serde_json::Value::String(s))
            if what(&s).is_some() && s.split('/').next() != expected.split('/').next() =>
        {
            Err(LoadError::invalid(
                file,
                "format",
                format!(
                    "the file holds {} ({s}), and {} ({expected}) is expected here",
                    what(&s).unwrap_or_default(),
                    what(expected).unwrap_or(expected),
                ),
            ))
        }
        Some(other) => Err(LoadError::Format {
            file: file.into(),
            found: match other {
                serde_json::Value::String(s) => s,
                v => v.to_string(),
            },
            expected,
        }),
        None => Err(LoadError::invalid(
            file,
            "format",
            "missing; expected \"poe-model/1\" or \"poe-measurements/1\"",
        )),
    }
}

pub(crate) fn read(path: &Path) -> Result<String, LoadError> {
    std::fs::read_to_string(path).map_err(|source| LoadError::Io {
        file: path.display().to_string(),
        source,
    })
}

/// Writes `bytes` to `path` by atomic replace: temporary file, fsync, rename, then an fsync of
/// the directory so that the rename itself is durable. The daemon's registry and the CLI's
/// output files both go through here.
pub fn write_atomic(path: &Path, bytes: impl AsRef<[u8]>) -> Result<(), LoadError> {
    write_atomic_mode(path, bytes.as_ref(), 0o666)
}

/// [`write_atomic`] for state only its owner may read or write (mode 0600 on Unix).
pub fn write_atomic_private(path: &Path, bytes: impl AsRef<[u8]>) -> Result<(), LoadError> {
    write_atomic_mode(path, bytes.as_ref(), 0o600)
}

/// [`write_atomic`] with the new file's permission bits (before the umask) on Unix.
fn write_atomic_mode(path: &Path, bytes: &[u8], mode: u32) -> Result<(), LoadError> {
    use std::io::Write;
    let io = |file: &Path| {
        let file = file.display().to_string();
        move |source| LoadError::Io { file, source }
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = path.with_extension(format!(
        "{}.tmp{}",
        path.extension().and_then(|e| e.to_str()).unwrap_or(""),
        std::process::id()
    ));
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, mode);
    #[cfg(not(unix))]
    let _ = mode;
    let mut f = options.open(&tmp).map_err(io(&tmp))?;
    f.write_all(bytes).map_err(io(&tmp))?;
    f.sync_all().map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))?;
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))
}

/// `r` itself when it is a rotation to rounding (so that stored numbers round-trip exactly),
/// else the nearest rotation. Callers have checked that `r` is close to one.
pub fn as_rotation(r: &Matrix3<f64>) -> Matrix3<f64> {
    if Se3::orthonormality_error(r) < 1e-14 {
        *r
    } else {
        orthonormalize(r)
    }
}

/// Every value finite and within [`crate::model::MAX_LENGTH`] in magnitude (1e9: a joint value,
/// a coordinate in mm, a screw entry beyond it is a unit or encoding error, and would overflow
/// the solver's squares).
pub(crate) fn check_finite(file: &str, field: &str, values: &[f64]) -> Result<(), LoadError> {
    let bound = crate::model::MAX_LENGTH;
    if let Some((i, x)) = values
        .iter()
        .enumerate()
        .find(|(_, x)| !(x.is_finite() && x.abs() <= bound))
    {
        let what = if x.is_finite() {
            format!("{x:e} is out of range (|x| <= {bound:e})")
        } else {
            format!("non-finite number {x}")
        };
        return Err(LoadError::invalid(file, format!("{field}[{i}]"), what));
    }
    Ok(())
}

/// Checks a 4x4 homogeneous matrix and returns it as a rigid transform.
pub(crate) fn parse_pose(file: &str, field: &str, rows: &[[f64; 4]; 4]) -> Result<Se3, LoadError> {
    for (r, row) in rows.iter().enumerate() {
        check_finite(file, &format!("{field}[{r}]"), row)?;
    }
    let last = rows[3];
    if (last[0].abs() > 1e-12)
        || last[1].abs() > 1e-12
        || last[2].abs() > 1e-12
        || (last[3] - 1.0).abs() > 1e-12
    {
        return Err(LoadError::invalid(
            file,
            format!("{field}[3]"),
            format!("last row is {last:?}, expected [0, 0, 0, 1]"),
        ));
    }
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let tf = Se3::from_matrix(&m);
    let err = Se3::orthonormality_error(&tf.rot);
    if err > ORTHONORMAL_TOLERANCE {
        return Err(LoadError::invalid(
            file,
            field,
            format!("rotation is not orthonormal: max |R^T R - I| = {err:.3e} > {ORTHONORMAL_TOLERANCE:e}"),
        ));
    }
    if tf.rot.determinant() < 0.0 {
        return Err(LoadError::invalid(
            file,
            field,
            "rotation has determinant -1 (a reflection)",
        ));
    }
    Ok(Se3::new(as_rotation(&tf.rot), tf.trans))
}

/// The nearest rotation (polar factor `U V^T` of the SVD).
pub fn orthonormalize(r: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = r.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    u * vt
}

fn pose_rows(tf: &Se3) -> [[f64; 4]; 4] {
    let m = tf.to_matrix();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// A JSON array decoded element by element, so that an error names its element
/// (`samples[12]: unknown field ...`). Decoding straight into the element type (rather than
/// through `serde_json::Value`) also rejects duplicate keys.
struct Indexed<T>(Vec<T>);

/// The array's name in error messages.
trait Named {
    const NAME: &'static str;
}

impl<'de, T: Deserialize<'de> + Named> Deserialize<'de> for Indexed<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Elements<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de> + Named> serde::de::Visitor<'de> for Elements<T> {
            type Value = Indexed<T>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "an array of {}", T::NAME)
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<Self::Value, A::Error> {
                // The hint comes from the input: cap it so that a hostile one cannot reserve much.
                let mut items = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
                loop {
                    match seq.next_element::<T>() {
                        Ok(Some(x)) => items.push(x),
                        Ok(None) => return Ok(Indexed(items)),
                        Err(e) => {
                            // serde_json appends the position again to the outer error.
                            let inner = e.to_string();
                            let inner = inner
                                .rsplit_once(" at line ")
                                .map_or(inner.as_str(), |(m, _)| m);
                            return Err(serde::de::Error::custom(format_args!(
                                "{}[{}]: {inner}",
                                T::NAME,
                                items.len()
                            )));
                        }
                    }
                }
            }
        }
        d.deserialize_seq(Elements(std::marker::PhantomData))
    }
}

/// Maps a serde error to [`LoadError::Syntax`], taking the element (`samples[3]`) out of the
/// message when [`Indexed`] put it there.
pub(crate) fn syntax(file: &str, e: serde_json::Error) -> LoadError {
    let text = e.to_string();
    let (field, message) = match text.split_once("]: ") {
        Some((head, rest)) if head.starts_with("samples[") || head.starts_with("joints[") => {
            (format!("{head}]"), rest.to_string())
        }
        _ => ("document".to_string(), text),
    };
    LoadError::Syntax {
        file: file.into(),
        field,
        message,
    }
}

// ---------------------------------------------------------------------------------------------
// poe-model/1

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFileIn {
    #[allow(dead_code)]
    format: String,
    name: String,
    #[serde(default = "default_unit")]
    length_unit: String,
    joints: Indexed<JointFile>,
    home: [[f64; 4]; 4],
    #[serde(default)]
    base: Option<[[f64; 4]; 4]>,
    #[serde(default)]
    targets: Vec<TargetFile>,
}

#[derive(Serialize)]
struct ModelFileOut {
    format: &'static str,
    name: String,
    length_unit: String,
    joints: Vec<JointFile>,
    home: [[f64; 4]; 4],
    #[serde(skip_serializing_if = "Option::is_none")]
    base: Option<[[f64; 4]; 4]>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    targets: Vec<TargetFile>,
}

/// A named target: its offset on the tool (a model's estimate, or a measurement file's nominal).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetFile {
    name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    offset: Option<[f64; 3]>,
}

/// A target's name and offset, as a file gives them.
type NamedOffset = (String, Option<Vector3<f64>>);

/// Checks a list of named targets: at most [`MAX_TARGETS`], names non-empty and distinct,
/// offsets finite.
fn parse_targets(
    file: &str,
    raw: Vec<TargetFile>,
    need_offset: bool,
) -> Result<Vec<NamedOffset>, LoadError> {
    if raw.len() > MAX_TARGETS {
        return Err(LoadError::invalid(
            file,
            "targets",
            format!("{} targets; at most {MAX_TARGETS} are supported", raw.len()),
        ));
    }
    let mut out: Vec<NamedOffset> = Vec::with_capacity(raw.len());
    for (i, t) in raw.into_iter().enumerate() {
        let field = format!("targets[{i}]");
        check_target_name(&t.name)
            .map_err(|m| LoadError::invalid(file, format!("{field}.name"), m))?;
        if out.iter().any(|(n, _)| *n == t.name) {
            return Err(LoadError::invalid(
                file,
                format!("{field}.name"),
                format!("{:?} is listed twice", t.name),
            ));
        }
        if let Some(o) = &t.offset {
            check_finite(file, &format!("{field}.offset"), o)?;
        } else if need_offset {
            return Err(LoadError::invalid(
                file,
                format!("{field}.offset"),
                "missing",
            ));
        }
        out.push((t.name, t.offset.map(Vector3::from)));
    }
    Ok(out)
}

/// A target name: 1 to 64 characters, none of them a control character.
fn check_target_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.chars().count() > 64 || name.chars().any(char::is_control) {
        return Err(format!(
            "{name:?} is not a target name (1 to 64 characters, no control characters)"
        ));
    }
    Ok(())
}

impl Named for JointFile {
    const NAME: &'static str = "joints";
}

impl Named for SampleFile {
    const NAME: &'static str = "samples";
}

fn default_unit() -> String {
    "mm".into()
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointFile {
    kind: JointKind,
    w: [f64; 3],
    v: [f64; 3],
    #[serde(default, skip_serializing_if = "is_zero")]
    offset: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    limits: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    name: Option<String>,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// Parses a `poe-model/1` document; `file` names it in errors.
pub fn parse_model(text: &str, file: &str) -> Result<PoeModel, LoadError> {
    check_format(text, file, MODEL_FORMAT)?;
    let raw: ModelFileIn = serde_json::from_str(text).map_err(|e| syntax(file, e))?;
    let raw_joints = raw.joints.0;
    if raw_joints.is_empty() || raw_joints.len() > MAX_JOINTS {
        return Err(LoadError::invalid(
            file,
            "joints",
            format!(
                "{} joints; between 1 and {MAX_JOINTS} are supported",
                raw_joints.len()
            ),
        ));
    }
    let mut joints = Vec::with_capacity(raw_joints.len());
    for (i, jf) in raw_joints.into_iter().enumerate() {
        let field = format!("joints[{i}]");
        check_finite(file, &format!("{field}.w"), &jf.w)?;
        check_finite(file, &format!("{field}.v"), &jf.v)?;
        let default_limits = match jf.kind {
            JointKind::Prismatic => None,
            _ => Some([-std::f64::consts::PI, std::f64::consts::PI]),
        };
        let limits = jf.limits.or(default_limits).ok_or_else(|| {
            LoadError::invalid(
                file,
                format!("{field}.limits"),
                "a prismatic joint needs its travel limits [lo, hi]",
            )
        })?;
        if let Some(name) = &jf.name {
            if name.is_empty() || name.len() > 256 || name.chars().any(char::is_control) {
                return Err(LoadError::invalid(
                    file,
                    format!("{field}.name"),
                    format!("{name:?} is not a joint name (1 to 256 bytes, no control characters)"),
                ));
            }
            if joints.iter().any(|j: &Joint| j.name.as_ref() == Some(name)) {
                return Err(LoadError::invalid(
                    file,
                    format!("{field}.name"),
                    format!("{name:?} names two joints"),
                ));
            }
        }
        let mut joint = Joint {
            kind: jf.kind,
            screw: crate::lie::twist(&Vector3::from(jf.w), &Vector3::from(jf.v)),
            offset: jf.offset,
            limits,
            name: jf.name,
        };
        joint
            .check()
            .map_err(|m| LoadError::invalid(file, field.clone(), m))?;
        joint.project();
        joints.push(joint);
    }
    let home = parse_pose(file, "home", &raw.home)?;
    let mut model = PoeModel::new(raw.name, raw.length_unit, joints, home)
        .map_err(|e| LoadError::invalid(file, "model", e.to_string()))?;
    if let Some(b) = &raw.base {
        model.base = parse_pose(file, "base", b)?;
    }
    model.targets = parse_targets(file, raw.targets, true)?
        .into_iter()
        .map(|(name, offset)| ToolTarget {
            name,
            offset: offset.unwrap_or_default(),
        })
        .collect();
    model
        .validate()
        .map_err(|e| LoadError::invalid(file, "model", e.to_string()))?;
    Ok(model)
}

/// Loads a `poe-model/1` file.
pub fn load_model(path: &Path) -> Result<PoeModel, LoadError> {
    parse_model(&read(path)?, &path.display().to_string())
}

/// Serialises a model as a pretty-printed `poe-model/1` document (numbers round-trip exactly).
pub fn model_to_json(m: &PoeModel) -> String {
    let default_limits = [-std::f64::consts::PI, std::f64::consts::PI];
    let joints = m
        .joints
        .iter()
        .map(|j| {
            let w = j.w();
            let v = j.v();
            JointFile {
                kind: j.kind,
                w: [w.x, w.y, w.z],
                v: [v.x, v.y, v.z],
                offset: j.offset,
                // A prismatic joint has no default travel: its limits are always written.
                limits: (j.kind == JointKind::Prismatic || j.limits != default_limits)
                    .then_some(j.limits),
                name: j.name.clone(),
            }
        })
        .collect();
    let file = ModelFileOut {
        format: MODEL_FORMAT,
        name: m.name.clone(),
        length_unit: m.length_unit.clone(),
        joints,
        home: pose_rows(&m.home),
        base: (m.base != Se3::IDENTITY).then(|| pose_rows(&m.base)),
        targets: m
            .targets
            .iter()
            .map(|t| TargetFile {
                name: t.name.clone(),
                offset: Some([t.offset.x, t.offset.y, t.offset.z]),
            })
            .collect(),
    };
    let mut s = serde_json::to_string_pretty(&file).expect("model serialises");
    s.push('\n');
    s
}

// ---------------------------------------------------------------------------------------------
// poe-measurements/1

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MeasurementsFile {
    #[allow(dead_code)]
    format: String,
    #[serde(default)]
    robot: String,
    #[serde(default)]
    sigma: Option<Sigma>,
    #[serde(default)]
    length_unit: Option<String>,
    #[serde(default)]
    targets: Vec<TargetFile>,
    samples: Indexed<SampleFile>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SampleFile {
    q: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pose: Option<[[f64; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    position: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    point: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    target: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    sigma: Option<Sigma>,
}

/// Parses a `poe-measurements/1` document. With `expected_joints`, every sample must have that
/// many joint values; otherwise all samples must agree with the first.
pub fn parse_measurements(
    text: &str,
    file: &str,
    expected_joints: Option<usize>,
) -> Result<MeasurementSet, LoadError> {
    check_format(text, file, MEASUREMENTS_FORMAT)?;
    let raw: MeasurementsFile = serde_json::from_str(text).map_err(|e| syntax(file, e))?;
    if let Some(s) = &raw.sigma {
        s.check()
            .map_err(|m| LoadError::invalid(file, "sigma", m))?;
    }
    if let Some(u) = &raw.length_unit {
        if unit_metres(u).is_none() {
            return Err(LoadError::invalid(
                file,
                "length_unit",
                format!("{u:?} is not one of {}", LENGTH_UNITS.join(", ")),
            ));
        }
    }
    let mut targets: Vec<TargetSpec> = parse_targets(file, raw.targets, false)?
        .into_iter()
        .map(|(name, nominal)| TargetSpec { name, nominal })
        .collect();
    let mut n_joints = expected_joints;
    let mut samples = Vec::with_capacity(raw.samples.0.len());
    for (i, sf) in raw.samples.0.into_iter().enumerate() {
        let field = format!("samples[{i}]");
        let n = *n_joints.get_or_insert(sf.q.len());
        if sf.q.len() != n {
            let why = if expected_joints.is_some() {
                "the model has"
            } else {
                "sample 0 has"
            };
            return Err(LoadError::invalid(
                file,
                format!("{field}.q"),
                format!("{} joint values, but {why} {n} joints", sf.q.len()),
            ));
        }
        if n == 0 || n > MAX_JOINTS {
            return Err(LoadError::invalid(
                file,
                format!("{field}.q"),
                format!("{n} joint values; between 1 and {MAX_JOINTS} are supported"),
            ));
        }
        check_finite(file, &format!("{field}.q"), &sf.q)?;
        if sf.point.is_some() && sf.position.is_none() {
            return Err(LoadError::invalid(
                file,
                format!("{field}.point"),
                "\"point\" (the target's place in the tool frame) only goes with \"position\"",
            ));
        }
        if sf.target.is_some() && sf.position.is_none() {
            return Err(LoadError::invalid(
                file,
                format!("{field}.target"),
                "\"target\" (a named target on the tool) only goes with \"position\"",
            ));
        }
        let target = match (sf.pose, sf.position) {
            (Some(p), None) => Target::Pose(parse_pose(file, &format!("{field}.pose"), &p)?),
            (None, Some(p)) if sf.target.is_some() => {
                check_finite(file, &format!("{field}.position"), &p)?;
                if sf.point.is_some() {
                    return Err(LoadError::invalid(
                        file,
                        field,
                        "has both \"point\" and \"target\"; give the known point or the target's name",
                    ));
                }
                let name = sf.target.unwrap();
                check_target_name(&name)
                    .map_err(|m| LoadError::invalid(file, format!("{field}.target"), m))?;
                let k = match targets.iter().position(|t| t.name == name) {
                    Some(k) => k,
                    None if targets.len() == MAX_TARGETS => {
                        return Err(LoadError::invalid(
                            file,
                            format!("{field}.target"),
                            format!(
                                "{name:?} would be target {}; at most {MAX_TARGETS} are supported",
                                MAX_TARGETS + 1
                            ),
                        ))
                    }
                    None => {
                        targets.push(TargetSpec {
                            name,
                            nominal: None,
                        });
                        targets.len() - 1
                    }
                };
                Target::Named {
                    position: Vector3::from(p),
                    target: k,
                }
            }
            (None, Some(p)) => {
                check_finite(file, &format!("{field}.position"), &p)?;
                let point = sf.point.unwrap_or([0.0; 3]);
                check_finite(file, &format!("{field}.point"), &point)?;
                Target::Position {
                    position: Vector3::from(p),
                    point: Vector3::from(point),
                }
            }
            (Some(_), Some(_)) => {
                return Err(LoadError::invalid(
                    file,
                    field,
                    "has both \"pose\" and \"position\"; give one",
                ))
            }
            (None, None) => {
                return Err(LoadError::invalid(
                    file,
                    field,
                    "has neither \"pose\" nor \"position\"",
                ))
            }
        };
        if let Some(s) = &sf.sigma {
            s.check()
                .map_err(|m| LoadError::invalid(file, format!("{field}.sigma"), m))?;
        }
        samples.push(Sample::new(&sf.q, target, sf.sigma));
    }
    Ok(MeasurementSet {
        robot: raw.robot,
        n_joints: n_joints.unwrap_or(0),
        sigma: raw.sigma,
        length_unit: raw.length_unit,
        targets,
        samples,
    })
}

/// Length units a file may state, and metres per unit.
pub const LENGTH_UNITS: &[&str] = &["m", "cm", "mm", "um"];

/// Metres per `unit`, for the units of [`LENGTH_UNITS`].
pub fn unit_metres(unit: &str) -> Option<f64> {
    match unit {
        "m" => Some(1.0),
        "cm" => Some(1e-2),
        "mm" => Some(1e-3),
        "um" => Some(1e-6),
        _ => None,
    }
}

/// What [`convert_units`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct UnitConversion {
    /// The data's unit as the file stated it.
    pub from: String,
    /// The model's.
    pub to: String,
    /// The factor every length was multiplied by.
    pub factor: f64,
}

/// Converts a set to `model`'s length unit when the file stated another one (positions, pose
/// translations, prismatic joint values, target offsets and position sigmas, exactly by the ratio
/// of the units). A set that states no unit is taken to be in the model's; one that states the
/// model's own is left alone. Returns the conversion made, if any.
pub fn convert_units(
    set: &mut MeasurementSet,
    model: &PoeModel,
    file: &str,
) -> Result<Option<UnitConversion>, LoadError> {
    let Some(from) = set.length_unit.clone() else {
        return Ok(None);
    };
    if from == model.length_unit {
        return Ok(None);
    }
    let (Some(a), Some(b)) = (unit_metres(&from), unit_metres(&model.length_unit)) else {
        return Err(LoadError::invalid(
            file,
            "length_unit",
            format!(
                "cannot convert {from:?} to the model's unit {:?} (known: {})",
                model.length_unit,
                LENGTH_UNITS.join(", ")
            ),
        ));
    };
    let factor = a / b;
    let prismatic: Vec<bool> = model
        .joints
        .iter()
        .map(|j| j.kind == JointKind::Prismatic)
        .collect();
    set.scale_lengths(factor, &prismatic);
    set.length_unit = Some(model.length_unit.clone());
    Ok(Some(UnitConversion {
        from,
        to: model.length_unit.clone(),
        factor,
    }))
}

/// Loads a `poe-measurements/1` file (see [`parse_measurements`]).
pub fn load_measurements(
    path: &Path,
    expected_joints: Option<usize>,
) -> Result<MeasurementSet, LoadError> {
    parse_measurements(&read(path)?, &path.display().to_string(), expected_joints)
}

/// Serialises a measurement set as `poe-measurements/1`, one sample per line.
pub fn measurements_to_json(set: &MeasurementSet) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = write!(
        out,
        "{{\"format\": \"{MEASUREMENTS_FORMAT}\", \"robot\": {}",
        serde_json::to_string(&set.robot).unwrap()
    );
    if let Some(u) = &set.length_unit {
        let _ = write!(
            out,
            ", \"length_unit\": {}",
            serde_json::to_string(u).unwrap()
        );
    }
    if let Some(s) = &set.sigma {
        let _ = write!(out, ", \"sigma\": {}", serde_json::to_string(s).unwrap());
    }
    if !set.targets.is_empty() {
        let t: Vec<TargetFile> = set
            .targets
            .iter()
            .map(|t| TargetFile {
                name: t.name.clone(),
                offset: t.nominal.map(|p| [p.x, p.y, p.z]),
            })
            .collect();
        let _ = write!(
            out,
            ",\n \"targets\": {}",
            serde_json::to_string(&t).unwrap()
        );
    }
    out.push_str(",\n \"samples\": [");
    for (i, s) in set.samples.iter().enumerate() {
        let sf = SampleFile {
            q: s.q[..set.n_joints].to_vec(),
            pose: match &s.target {
                Target::Pose(p) => Some(pose_rows(p)),
                _ => None,
            },
            position: s.target.position().map(|p| [p.x, p.y, p.z]),
            target: match &s.target {
                Target::Named { target, .. } => Some(set.targets[*target].name.clone()),
                _ => None,
            },
            point: match &s.target {
                Target::Position { point, .. } if *point != Vector3::zeros() => {
                    Some([point.x, point.y, point.z])
                }
                _ => None,
            },
            sigma: s.sigma,
        };
        out.push_str(if i == 0 { "\n  " } else { ",\n  " });
        out.push_str(&serde_json::to_string(&sf).expect("sample serialises"));
    }
    out.push_str("\n]}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::builtin;

    fn err_text(r: Result<impl std::fmt::Debug, LoadError>) -> String {
        r.expect_err("should fail").to_string()
    }

    #[test]
    fn model_roundtrips_exactly() {
        for (name, _) in builtin::BUILTINS {
            let m = builtin::builtin(name).unwrap();
            let back = parse_model(&model_to_json(&m), "x.json").unwrap();
            assert_eq!(back.joints.len(), m.joints.len());
            for (a, b) in back.joints.iter().zip(&m.joints) {
                assert_eq!(a.kind, b.kind);
                // Loading re-projects revolute screws onto w . v = 0, which may move the last digit.
                assert!((a.screw - b.screw).amax() < 1e-14, "{name}");
                assert_eq!(a.limits, b.limits);
            }
            assert_eq!(back.home, m.home, "{name}");
        }
    }

    #[test]
    fn issue_example_model_parses() {
        let text = r#"{"format": "poe-model/1", "name": "puma560-nominal", "length_unit": "mm",
            "joints": [{"kind": "revolute", "w": [0, 0, 1], "v": [0, 0, 0]}],
            "home": [[1, 0, 0, 250], [0, 1, 0, 50], [0, 0, 1, -20], [0, 0, 0, 1]]}"#;
        let m = parse_model(text, "ex.json").unwrap();
        assert_eq!(m.home.trans, Vector3::new(250.0, 50.0, -20.0));
    }

    #[test]
    fn model_errors_name_file_joint_and_field() {
        let base = |joint: &str, home: &str| {
            format!(
                r#"{{"format": "poe-model/1", "name": "r", "joints": [{joint}], "home": {home}}}"#
            )
        };
        let id = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
        let t = err_text(parse_model(
            &base(r#"{"kind":"revolute","w":[0,0,1],"v":[0,0,1]}"#, id),
            "m.json",
        ));
        assert!(
            t.contains("m.json") && t.contains("joints[0]") && t.contains("w . v"),
            "{t}"
        );
        let t = err_text(parse_model(
            &base(
                r#"{"kind":"prismatic","w":[0,1,0],"v":[0,0,1],"limits":[0,1]}"#,
                id,
            ),
            "m.json",
        ));
        assert!(t.contains("joints[0]") && t.contains("w = 0"), "{t}");
        let t = err_text(parse_model(
            &base(r#"{"kind":"revolute","w":[0,0,1],"v":[0,0,0],"wat":1}"#, id),
            "m.json",
        ));
        assert!(t.contains("joints[0]") && t.contains("wat"), "{t}");
        let t = err_text(parse_model(
            &base(
                r#"{"kind":"revolute","w":[0,0,1],"v":[0,0,0]}"#,
                "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]",
            ),
            "m.json",
        ));
        assert!(t.contains("home[3]") && t.contains("0, 0, 0, 1"), "{t}");
        let t = err_text(parse_model(
            &base(
                r#"{"kind":"revolute","w":[0,0,1],"v":[0,0,0]}"#,
                "[[1,0.1,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
            ),
            "m.json",
        ));
        assert!(t.contains("home") && t.contains("orthonormal"), "{t}");
        let t = err_text(parse_model(
            &base(
                r#"{"kind":"revolute","w":[0,0,1],"v":[0,0,0],"limits":[-1e200,1e200]}"#,
                id,
            ),
            "m.json",
        ));
        assert!(t.contains("joints[0]") && t.contains("limits"), "{t}");
        // Another of poe-calib's documents is named, not taken for a version problem.
        let t = err_text(parse_model(
            r#"{"format": "poe-measurements/1", "samples": []}"#,
            "d.json",
        ));
        assert_eq!(
            t,
            "d.json: format: the file holds a measurement set (poe-measurements/1), and a robot model (poe-model/1) is expected here"
        );
        let t = err_text(parse_model(r#"{"format": "poe-model/2"}"#, "m.json"));
        assert!(
            t.contains("unsupported format") && t.contains("poe-model/2"),
            "{t}"
        );
    }

    fn meas(samples: &str) -> String {
        format!(r#"{{"format": "poe-measurements/1", "robot": "r", "samples": [{samples}]}}"#)
    }
    const POSE: &str = "[[1,0,0,1],[0,1,0,2],[0,0,1,3],[0,0,0,1]]";

    #[test]
    fn measurement_errors_name_file_sample_and_field() {
        let ok = format!(r#"{{"q":[0.1,0.2],"pose":{POSE}}}"#);
        let text = meas(&format!(r#"{ok}, {{"q":[0.1],"position":[1,2,3]}}"#));
        let t = err_text(parse_measurements(&text, "d.json", Some(2)));
        assert!(
            t.contains("d.json") && t.contains("samples[1].q") && t.contains("2 joints"),
            "{t}"
        );
        let t = err_text(parse_measurements(&meas(&ok), "d.json", Some(3)));
        assert!(
            t.contains("samples[0].q") && t.contains("model has 3"),
            "{t}"
        );
        let bad_rot = r#"{"q":[0,0],"pose":[[1,0,0,1],[0,1.001,0,2],[0,0,1,3],[0,0,0,1]]}"#;
        let t = err_text(parse_measurements(
            &meas(&format!("{ok},{ok},{bad_rot}")),
            "d.json",
            None,
        ));
        assert!(
            t.contains("samples[2].pose") && t.contains("orthonormal"),
            "{t}"
        );
        let bad_last = r#"{"q":[0,0],"pose":[[1,0,0,1],[0,1,0,2],[0,0,1,3],[0,0,0,2]]}"#;
        let t = err_text(parse_measurements(&meas(bad_last), "d.json", None));
        assert!(t.contains("samples[0].pose[3]"), "{t}");
        let t = err_text(parse_measurements(&meas(r#"{"q":[0,0]}"#), "d.json", None));
        assert!(t.contains("samples[0]") && t.contains("neither"), "{t}");
        let t = err_text(parse_measurements(
            &meas(r#"{"q":[0,0],"position":[1,2,3],"sigma":{"position":0,"rotation":1}}"#),
            "d.json",
            None,
        ));
        assert!(
            t.contains("samples[0].sigma") && t.contains("between 1e-9"),
            "{t}"
        );
        // JSON has no NaN or infinity: an overflowing literal is caught by the parser, and the
        // message names the sample and the position in the file.
        let ok = r#"{"q":[0,0],"position":[1,2,3]}"#;
        let t = err_text(parse_measurements(
            &meas(&format!(
                r#"{ok},{ok},{{"q":[0,0],"position":[1,2,1e999]}}"#
            )),
            "d.json",
            None,
        ));
        assert!(
            t.starts_with("d.json: samples[2]: ")
                && t.contains("out of range")
                && t.contains("column"),
            "{t}"
        );
        let t = err_text(parse_measurements(
            &meas(&format!(
                r#"{ok},{{"q":[0,0],"q":[1,1],"position":[1,2,3]}}"#
            )),
            "d.json",
            None,
        ));
        assert!(
            t.starts_with("d.json: samples[1]: ") && t.contains("duplicate field `q`"),
            "{t}"
        );
        // A plain syntax error names its sample too, and a key that looks like a position does
        // not garble the message.
        let t = err_text(parse_measurements(
            &meas(&format!(r#"{ok},{{"q":[0,0],,"position":[1,2,3]}}"#)),
            "d.json",
            None,
        ));
        assert!(
            t.starts_with("d.json: samples[1]: ") && t.contains("line 1"),
            "{t}"
        );
        let t = err_text(parse_measurements(
            &meas(&format!(r#"{ok},{{"q":[0,0],"x at line 9":1}}"#)),
            "d.json",
            None,
        ));
        assert!(
            t.contains("x at line 9") && t.contains("expected one of"),
            "{t}"
        );
        let t = err_text(parse_model(
            r#"{"format":"poe-model/1","name":"r","joints":[{"kind":"revolute","w":[0,0,1],"v":[0,0,0]},{"kind":"rotary","w":[0,0,1],"v":[0,0,0]}],"home":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#,
            "m.json",
        ));
        assert!(
            t.starts_with("m.json: joints[1]: ") && t.contains("rotary"),
            "{t}"
        );
        let t = err_text(parse_measurements(
            r#"{"format":"poe-measurements/9","samples":[]}"#,
            "d.json",
            None,
        ));
        assert!(t.contains("unsupported format"), "{t}");
        let t = err_text(parse_measurements(
            &meas(r#"{"q":[0,0],"positon":[1,2,3]}"#),
            "d.json",
            None,
        ));
        assert!(t.contains("samples[0]") && t.contains("positon"), "{t}");
        let t = err_text(parse_measurements(
            &meas(&format!(r#"{{"q":[0,0],"pose":{POSE},"point":[1,2,3]}}"#)),
            "d.json",
            None,
        ));
        assert!(
            t.contains("samples[0].point") && t.contains("only goes with"),
            "{t}"
        );
    }

    #[test]
    fn measurements_roundtrip_with_mixed_targets_and_sigmas() {
        let text = meas(&format!(
            r#"{{"q":[0.1,0.2],"pose":{POSE}}}, {{"q":[0.3,0.4],"position":[4,5,6],"sigma":{{"position":0.05,"rotation":0.001}}}}, {{"q":[0.3,0.4],"position":[4,5,7],"point":[0,50,0]}}"#
        ));
        let set = parse_measurements(&text, "d.json", Some(2)).unwrap();
        assert_eq!(set.samples.len(), 3);
        assert_eq!(set.samples[0].rows(), 6);
        assert_eq!(set.samples[1].rows(), 3);
        let back = parse_measurements(&measurements_to_json(&set), "e.json", Some(2)).unwrap();
        assert_eq!(back, set);
    }

    #[test]
    fn slightly_non_orthonormal_rotation_is_repaired() {
        let s = 1e-8;
        let text = meas(&format!(
            r#"{{"q":[0,0],"pose":[[1,{s},0,1],[0,1,0,2],[0,0,1,3],[0,0,0,1]]}}"#
        ));
        let set = parse_measurements(&text, "d.json", None).unwrap();
        let Target::Pose(p) = set.samples[0].target else {
            panic!()
        };
        assert!(Se3::orthonormality_error(&p.rot) < 1e-15);
    }

    #[test]
    fn a_stated_length_unit_is_converted_exactly_prismatic_joints_included() {
        let scara = builtin::scara_nominal();
        let text = r#"{"format": "poe-measurements/1", "length_unit": "m",
            "sigma": {"position": 0.0001, "rotation": 0.001},
            "samples": [{"q": [0.1, 0.2, 0.15, 0.3], "pose": [[1,0,0,0.25],[0,1,0,-0.125],[0,0,1,0.5],[0,0,0,1]]},
                        {"q": [0.1, 0.2, 0.05, 0.3], "position": [0.5, 0.25, 1.0], "point": [0.01, 0, 0]}]}"#;
        let mut set = parse_measurements(text, "m.json", Some(4)).unwrap();
        let c = convert_units(&mut set, &scara, "m.json").unwrap().unwrap();
        assert_eq!(
            (c.from.as_str(), c.to.as_str(), c.factor),
            ("m", "mm", 1000.0)
        );
        assert_eq!(set.length_unit.as_deref(), Some("mm"));
        // The prismatic third joint's value is a length; the revolute ones are not touched.
        assert_eq!(set.samples[0].q[..4], [0.1, 0.2, 150.0, 0.3]);
        let Target::Pose(p) = set.samples[0].target else {
            panic!()
        };
        assert_eq!(p.trans, Vector3::new(250.0, -125.0, 500.0));
        let Target::Position { position, point } = set.samples[1].target else {
            panic!()
        };
        assert_eq!(
            (position, point),
            (
                Vector3::new(500.0, 250.0, 1000.0),
                Vector3::new(10.0, 0.0, 0.0)
            )
        );
        assert!((set.sigma.unwrap().position - 0.1).abs() < 1e-15);
        // The model's own unit, or none stated: nothing to do.
        assert_eq!(convert_units(&mut set, &scara, "m.json").unwrap(), None);
        let e = err_text(parse_measurements(
            &text.replace("\"m\"", "\"inch\""),
            "m.json",
            None,
        ));
        assert!(e.contains("length_unit") && e.contains("inch"), "{e}");
    }

    #[test]
    fn named_targets_parse_with_their_nominals_and_round_trip() {
        let text = meas(
            r#"{"q":[0,0],"position":[1,2,3],"target":"smr2"},
            {"q":[0,1],"position":[1,2,4],"target":"smr1"},
            {"q":[1,1],"position":[1,2,5],"target":"smr2"}"#,
        )
        .replace(
            r#""robot": "r","#,
            r#""robot": "r", "targets": [{"name": "smr1", "offset": [0, 0, 50]}],"#,
        );
        let set = parse_measurements(&text, "d.json", Some(2)).unwrap();
        assert_eq!(set.targets.len(), 2);
        assert_eq!(set.targets[0].name, "smr1");
        assert_eq!(set.targets[0].nominal, Some(Vector3::new(0.0, 0.0, 50.0)));
        assert_eq!(
            (set.targets[1].name.as_str(), set.targets[1].nominal),
            ("smr2", None)
        );
        assert!(matches!(
            set.samples[0].target,
            Target::Named { target: 1, .. }
        ));
        assert!(matches!(
            set.samples[1].target,
            Target::Named { target: 0, .. }
        ));
        let back = parse_measurements(&measurements_to_json(&set), "e.json", Some(2)).unwrap();
        assert_eq!(back, set);
        let t = err_text(parse_measurements(
            &meas(r#"{"q":[0,0],"position":[1,2,3],"target":"a","point":[0,0,1]}"#),
            "d.json",
            None,
        ));
        assert!(t.contains("samples[0]") && t.contains("both"), "{t}");
        let t = err_text(parse_measurements(
            &meas(&format!(r#"{{"q":[0,0],"pose":{POSE},"target":"a"}}"#)),
            "d.json",
            None,
        ));
        assert!(
            t.contains("samples[0].target") && t.contains("only goes with"),
            "{t}"
        );
    }

    #[test]
    fn a_model_keeps_names_base_and_targets() {
        let mut m = builtin::puma560_nominal();
        m.joints[2].name = Some("elbow_joint".into());
        m.base = Se3::new(
            crate::lie::so3_exp(&Vector3::new(0.0, 0.0, std::f64::consts::PI)),
            Vector3::new(3000.0, 0.0, 10.0),
        );
        m.targets.push(crate::model::ToolTarget {
            name: "smr1".into(),
            offset: Vector3::new(1.0, 2.0, 3.0),
        });
        let back = parse_model(&model_to_json(&m), "m.json").unwrap();
        assert_eq!(back.joints[2].name.as_deref(), Some("elbow_joint"));
        assert_eq!(back.joint_label(2), "elbow_joint");
        assert_eq!(back.joint_label(0), "joint1");
        assert!((back.base.trans - m.base.trans).norm() < 1e-12);
        assert_eq!(back.targets, m.targets);
        let q = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
        let want = m.base.compose(&m.forward_robot(&q));
        assert!((back.forward(&q).trans - want.trans).norm() < 1e-9);
        m.joints[4].name = Some("elbow_joint".into());
        let t = err_text(parse_model(&model_to_json(&m), "m.json"));
        assert!(
            t.contains("joints[4].name") && t.contains("names two joints"),
            "{t}"
        );
    }
}
