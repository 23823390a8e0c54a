//! Denavit-Hartenberg tables in, POE models out (the paper's eq. 2.15-2.18: every joint's screw
//! is its axis in the base frame at the zero configuration, and `M` is the tool pose there).
//!
//! The file, `poe-dh/1` (angles in radians, lengths in the length unit):
//! ```json
//! {"format": "poe-dh/1", "name": "puma560-dh", "length_unit": "mm", "convention": "standard",
//!  "joints": [{"kind": "revolute", "theta": 0, "d": 0, "a": 0, "alpha": 1.5707963267948966,
//!              "limits": [-3.14159, 3.14159]}, "..."],
//!  "base": [[1, 0, 0, 0], "..."], "tool": [[1, 0, 0, 0], "..."]}
//! ```
//! - `standard` (Denavit-Hartenberg): link `i` is `Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`, and
//!   joint `i` turns about (or slides along) the z axis of the frame before it.
//! - `modified` (Craig): link `i` is `Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)`, the row
//!   holding `alpha_{i-1}, a_{i-1}`, and joint `i` moves about the z axis after `Rx Tx`.
//! - A revolute joint's variable adds to `theta`, a prismatic one's to `d`; `theta` and `d` in
//!   the file are the values at the zero configuration.
//! - `base` and `tool` (optional, identity by default) are fixed transforms before the first
//!   link and after the last; the POE model's `M` includes the tool.

use crate::formats::{check_finite, check_format, parse_pose, syntax, LoadError};
use crate::lie::{self, Se3};
use crate::model::{Joint, JointKind, PoeModel, MAX_JOINTS};
use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

/// The format tag of DH files.
pub const DH_FORMAT: &str = "poe-dh/1";

/// Which DH convention a table uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Convention {
    /// Classic Denavit-Hartenberg.
    Standard,
    /// Craig's modified DH.
    Modified,
}

/// One row of a DH table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DhJoint {
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// `theta` at the zero configuration (rad).
    pub theta: f64,
    /// `d` at the zero configuration.
    pub d: f64,
    /// `a`.
    pub a: f64,
    /// `alpha` (rad).
    pub alpha: f64,
    /// Travel limits.
    pub limits: [f64; 2],
}

/// A DH table with its base and tool transforms.
#[derive(Clone, Debug, PartialEq)]
pub struct DhTable {
    /// Robot name.
    pub name: String,
    /// Length unit.
    pub length_unit: String,
    /// The convention of the rows.
    pub convention: Convention,
    /// The rows, base to tip.
    pub joints: Vec<DhJoint>,
    /// Fixed transform before the first link.
    pub base: Se3,
    /// Fixed transform after the last link.
    pub tool: Se3,
}

fn rot_x(a: f64) -> Se3 {
    Se3::new(lie::so3_exp(&(Vector3::x() * a)), Vector3::zeros())
}

fn rot_z(a: f64) -> Se3 {
    Se3::new(lie::so3_exp(&(Vector3::z() * a)), Vector3::zeros())
}

fn trans(x: f64, y: f64, z: f64) -> Se3 {
    Se3::new(Matrix3::identity(), Vector3::new(x, y, z))
}

impl DhTable {
    /// The row's link transform with joint variable `q`, split at the joint's own frame:
    /// `(before, after)` with the joint moving about the z axis between them.
    fn link(&self, j: &DhJoint, q: f64) -> (Se3, Se3) {
        let (theta, d) = match j.kind {
            JointKind::Prismatic => (j.theta, j.d + q),
            _ => (j.theta + q, j.d),
        };
        match self.convention {
            Convention::Standard => (
                Se3::IDENTITY,
                rot_z(theta)
                    .compose(&trans(0.0, 0.0, d))
                    .compose(&trans(j.a, 0.0, 0.0))
                    .compose(&rot_x(j.alpha)),
            ),
            Convention::Modified => (
                rot_x(j.alpha).compose(&trans(j.a, 0.0, 0.0)),
                rot_z(theta).compose(&trans(0.0, 0.0, d)),
            ),
        }
    }

    /// Forward kinematics `base * A_1(q_1) ... A_n(q_n) * tool`.
    pub fn forward(&self, q: &[f64]) -> Se3 {
        let mut t = self.base;
        for (j, &x) in self.joints.iter().zip(q) {
            let (before, after) = self.link(j, x);
            t = t.compose(&before).compose(&after);
        }
        t.compose(&self.tool)
    }

    /// The POE model with the same forward kinematics: each joint's axis and a point on it at
    /// the zero configuration give its screw, and the zero configuration's tool pose is `M`.
    pub fn to_poe(&self) -> Result<PoeModel, crate::model::ModelError> {
        let mut t = self.base;
        let mut joints = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let (before, after) = self.link(j, 0.0);
            let frame = t.compose(&before);
            let axis = frame.rot * Vector3::z();
            let mut joint = match j.kind {
                JointKind::Prismatic => Joint::prismatic(axis.into(), j.limits),
                _ => Joint::revolute(axis, frame.trans),
            };
            joint.limits = j.limits;
            joints.push(joint);
            t = frame.compose(&after);
        }
        PoeModel::new(
            self.name.clone(),
            self.length_unit.clone(),
            joints,
            t.compose(&self.tool),
        )
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DhFile {
    #[allow(dead_code)]
    format: String,
    name: String,
    #[serde(default = "default_unit")]
    length_unit: String,
    convention: Convention,
    joints: Vec<DhJointFile>,
    base: Option<[[f64; 4]; 4]>,
    tool: Option<[[f64; 4]; 4]>,
}

fn default_unit() -> String {
    "mm".into()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DhJointFile {
    kind: JointKind,
    theta: f64,
    d: f64,
    a: f64,
    alpha: f64,
    limits: Option<[f64; 2]>,
}

/// Parses a `poe-dh/1` document; errors name `file` and the field.
pub fn parse_dh(text: &str, file: &str) -> Result<DhTable, LoadError> {
    check_format(text, file, DH_FORMAT)?;
    let raw: DhFile = serde_json::from_str(text).map_err(|e| syntax(file, e))?;
    if raw.joints.is_empty() || raw.joints.len() > MAX_JOINTS {
        return Err(LoadError::Invalid {
            file: file.into(),
            field: "joints".into(),
            message: format!(
                "{} joints; between 1 and {MAX_JOINTS} are supported",
                raw.joints.len()
            ),
        });
    }
    let mut joints = Vec::new();
    for (i, j) in raw.joints.iter().enumerate() {
        let field = format!("joints[{i}]");
        check_finite(file, &field, &[j.theta, j.d, j.a, j.alpha])?;
        let limits = match (j.kind, j.limits) {
            (_, Some(l)) => l,
            (JointKind::Prismatic, None) => {
                return Err(LoadError::Invalid {
                    file: file.into(),
                    field: format!("{field}.limits"),
                    message: "a prismatic joint needs its travel limits [lo, hi]".into(),
                })
            }
            (_, None) => [-std::f64::consts::PI, std::f64::consts::PI],
        };
        if j.kind == JointKind::Helical {
            return Err(LoadError::Invalid {
                file: file.into(),
                field: format!("{field}.kind"),
                message: "a DH row is revolute or prismatic".into(),
            });
        }
        joints.push(DhJoint {
            kind: j.kind,
            theta: j.theta,
            d: j.d,
            a: j.a,
            alpha: j.alpha,
            limits,
        });
    }
    let pose = |field: &str, m: Option<[[f64; 4]; 4]>| match m {
        Some(rows) => parse_pose(file, field, &rows),
        None => Ok(Se3::IDENTITY),
    };
    Ok(DhTable {
        name: raw.name,
        length_unit: raw.length_unit,
        convention: raw.convention,
        joints,
        base: pose("base", raw.base)?,
        tool: pose("tool", raw.tool)?,
    })
}

/// Reads a `poe-dh/1` file and converts it to a POE model (errors name the file).
pub fn load_dh(path: &std::path::Path) -> Result<PoeModel, LoadError> {
    let file = path.display().to_string();
    let table = parse_dh(&crate::formats::read(path)?, &file)?;
    table.to_poe().map_err(|e| LoadError::Invalid {
        file,
        field: "joints".into(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const PUMA: &str = include_str!("../../examples/puma560-dh.json");

    #[test]
    fn the_puma_dh_table_imports_to_the_builtin_model() {
        let table = parse_dh(PUMA, "puma560-dh.json").unwrap();
        let m = table.to_poe().unwrap();
        let b = crate::builtin::puma560_nominal();
        for (x, y) in m.joints.iter().zip(&b.joints) {
            assert!(
                (x.screw - y.screw).abs().max() < 1e-9,
                "{:?} vs {:?}",
                x.screw,
                y.screw
            );
        }
        assert!((m.home.to_matrix() - b.home.to_matrix()).abs().max() < 1e-9);
    }

    #[test]
    fn dh_and_poe_forward_kinematics_agree_at_random_configurations() {
        let table = parse_dh(PUMA, "p.json").unwrap();
        // A generic table too: nonzero offsets, a prismatic row, base and tool.
        let generic = DhTable {
            name: "generic".into(),
            length_unit: "mm".into(),
            convention: Convention::Standard,
            joints: vec![
                DhJoint {
                    kind: JointKind::Revolute,
                    theta: 0.3,
                    d: 120.0,
                    a: 40.0,
                    alpha: -0.7,
                    limits: [-3.0, 3.0],
                },
                DhJoint {
                    kind: JointKind::Prismatic,
                    theta: -0.4,
                    d: 10.0,
                    a: 25.0,
                    alpha: 1.1,
                    limits: [0.0, 200.0],
                },
                DhJoint {
                    kind: JointKind::Revolute,
                    theta: 1.2,
                    d: -30.0,
                    a: 310.0,
                    alpha: 0.2,
                    limits: [-3.0, 3.0],
                },
                DhJoint {
                    kind: JointKind::Revolute,
                    theta: 0.0,
                    d: 55.0,
                    a: 0.0,
                    alpha: 1.5,
                    limits: [-3.0, 3.0],
                },
            ],
            base: Se3::new(
                lie::so3_exp(&Vector3::new(0.1, -0.2, 0.3)),
                Vector3::new(5.0, -7.0, 2.0),
            ),
            tool: Se3::new(
                lie::so3_exp(&Vector3::new(-0.3, 0.2, 0.1)),
                Vector3::new(0.0, 10.0, 80.0),
            ),
        };
        for convention in [Convention::Standard, Convention::Modified] {
            for t in [&mut table.clone(), &mut generic.clone()] {
                t.convention = convention;
                let m = t.to_poe().unwrap();
                for k in 0..200 {
                    let q: Vec<f64> = (0..t.joints.len())
                        .map(|i| {
                            ((k * 7 + i * 13) as f64 * 0.618).sin() * 2.5
                                + if t.joints[i].kind == JointKind::Prismatic {
                                    100.0
                                } else {
                                    0.0
                                }
                        })
                        .collect();
                    let (a, b) = (t.forward(&q), m.forward(&q));
                    let e = (a.to_matrix() - b.to_matrix()).abs().max();
                    assert!(e < 1e-9, "{convention:?} {}: {e:e} at {q:?}", t.name);
                }
            }
        }
    }

    #[test]
    fn bad_dh_files_name_the_file_and_field() {
        let e = parse_dh(&PUMA.replacen("\"d\": 0.0", "\"d\": 1e300", 1), "x.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("x.json: joints[0]") && e.contains("out of range"),
            "{e}"
        );
        let e = parse_dh(&PUMA.replace("poe-dh/1", "poe-dh/9"), "x.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unsupported format"), "{e}");
        let e = parse_dh(&PUMA.replacen("\"standard\"", "\"sideways\"", 1), "x.json")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.json"), "{e}");
    }
}
