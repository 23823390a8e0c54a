//! URDF robot descriptions in and out.
//!
//! **In** ([`parse_urdf`], [`load_urdf`]): the serial chain from a base link to a tip link (by
//! default the URDF's root and its only leaf) becomes a POE model. Walking the chain at zero
//! joint values, each joint's frame in the base is the product of the `<origin>`s so far; a
//! revolute or continuous joint about the unit `axis` (in its frame) through the frame's origin
//! `p` is the screw `(w, -w x p)` with `w = R axis`, a prismatic joint is `(0, R axis)`, fixed
//! joints only move the frames, and `M` is the tip link's frame. Joint limits come along
//! (continuous joints get `[-pi, pi]`), lengths are scaled from metres to the model's length
//! unit (`m`, `cm` or `mm`). The model's forward kinematics then equals the URDF's exactly.
//!
//! **Out** ([`export_urdf`]): a calibrated model written back into the nominal URDF. Each
//! movable joint's frame is moved as little as possible onto the calibrated screw: its origin is
//! projected onto the calibrated axis line (revolute) and its orientation turned by the smallest
//! rotation that carries the nominal axis onto the calibrated one, so the joint's `<axis>` stays
//! as written. The `<origin>` of each movable joint, and of the last fixed joint before the tip
//! (which takes the calibrated tool pose `M`), are rewritten in the original text; everything
//! else (links, meshes, transmissions, comments, formatting) is kept byte for byte. When the tip
//! link is the child of the last movable joint, a fixed joint and a link `<tip>_calibrated`
//! carry `M`.
//!
//! URDF cannot hold a joint's gain (`|w|` of a revolute screw, `|v|` of a prismatic one, which
//! calibration estimates) nor a zero offset, so these go to an overlay ([`UrdfOverlay`],
//! `poe-urdf-overlay/1`): the corrected URDF reproduces the calibrated model exactly when each
//! joint is driven at `gain * q + offset`, `q` the joint value the controller reads. Without the
//! overlay it is off by the gains alone, and [`export_urdf`] reports by how much.

use crate::formats::LoadError;
use crate::lie::{self, Se3};
use crate::model::{Joint, JointKind, PoeModel, MAX_JOINTS};
use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};
use quick_xml::events::Event;
use quick_xml::Reader;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Format tag of the overlay file.
pub const OVERLAY_FORMAT: &str = "poe-urdf-overlay/1";

/// How to read a URDF.
#[derive(Clone, Debug, Default)]
pub struct UrdfOptions {
    /// The chain's base link (default: the URDF's root link).
    pub base: Option<String>,
    /// The chain's tip link (default: the only leaf below the base).
    pub tip: Option<String>,
    /// The model's length unit: `m` (default), `cm` or `mm`.
    pub length_unit: Option<String>,
}

/// Metres per URDF length unit times this gives the model's unit.
fn unit_scale(unit: &str) -> Option<f64> {
    match unit {
        "m" => Some(1.0),
        "cm" => Some(100.0),
        "mm" => Some(1000.0),
        _ => None,
    }
}

/// One URDF joint on the chain, base to tip.
#[derive(Clone, Debug)]
pub struct ChainJoint {
    /// The joint's name in the URDF.
    pub name: String,
    /// `revolute`, `continuous`, `prismatic` or `fixed`.
    pub kind: String,
    /// Its child link.
    pub child: String,
    /// The `<origin>`, lengths in the model's unit.
    pub origin: Se3,
    /// The unit `<axis>` in the joint's frame (movable joints).
    pub axis: Vector3<f64>,
}

/// The chain a model was read from: what [`export_urdf`] writes back into.
#[derive(Clone, Debug)]
pub struct UrdfChain {
    /// The `<robot name>`.
    pub robot: String,
    /// Base and tip links.
    pub base: String,
    /// The tip link.
    pub tip: String,
    /// Every joint from base to tip.
    pub joints: Vec<ChainJoint>,
    /// The model's length unit and its scale from metres.
    pub length_unit: String,
    /// Model units per metre.
    pub scale: f64,
}

fn invalid(file: &str, field: impl Into<String>, message: impl Into<String>) -> LoadError {
    LoadError::Invalid {
        file: file.to_string(),
        field: field.into(),
        message: message.into(),
    }
}

/// `R = Rz(yaw) Ry(pitch) Rx(roll)`, the URDF convention.
fn rpy_rotation(rpy: [f64; 3]) -> Matrix3<f64> {
    *Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).matrix()
}

fn finite3(file: &str, field: String, v: [f64; 3]) -> Result<[f64; 3], LoadError> {
    if v.iter()
        .all(|x| x.is_finite() && x.abs() <= crate::model::MAX_LENGTH)
    {
        Ok(v)
    } else {
        Err(invalid(
            file,
            field,
            format!("{v:?} is not a finite length or angle"),
        ))
    }
}

/// Reads the chain from `base` to `tip` of a URDF document as a POE model.
pub fn parse_urdf(
    text: &str,
    file: &str,
    opts: &UrdfOptions,
) -> Result<(PoeModel, UrdfChain), LoadError> {
    let robot = urdf_rs::read_from_string(text).map_err(|e| LoadError::Syntax {
        file: file.to_string(),
        field: "document".into(),
        message: e.to_string(),
    })?;
    let unit = opts.length_unit.clone().unwrap_or_else(|| "m".into());
    let scale = unit_scale(&unit).ok_or_else(|| {
        invalid(
            file,
            "length unit",
            format!("{unit:?} is not one of m, cm, mm"),
        )
    })?;
    let links: Vec<&str> = robot.links.iter().map(|l| l.name.as_str()).collect();
    let has_link = |name: &str| links.contains(&name);
    // The joint whose child is each link (a tree has at most one).
    let parent_joint = |link: &str| robot.joints.iter().find(|j| j.child.link == link);
    let base = match &opts.base {
        Some(b) => b.clone(),
        None => {
            let roots: Vec<&str> = links
                .iter()
                .copied()
                .filter(|l| parent_joint(l).is_none())
                .collect();
            match roots.as_slice() {
                [r] => r.to_string(),
                _ => {
                    return Err(invalid(
                        file,
                        "base",
                        format!("no single root link ({roots:?}); pass --base LINK"),
                    ))
                }
            }
        }
    };
    if !has_link(&base) {
        return Err(invalid(
            file,
            "base",
            format!("no link named {base:?} (links: {})", links.join(", ")),
        ));
    }
    let tip = match &opts.tip {
        Some(t) => t.clone(),
        None => {
            // Leaves below the base: links that are no joint's parent, whose chain reaches base.
            let below = |l: &str| {
                let mut cur = l.to_string();
                for _ in 0..=robot.joints.len() {
                    if cur == base {
                        return true;
                    }
                    match parent_joint(&cur) {
                        Some(j) => cur = j.parent.link.clone(),
                        None => return false,
                    }
                }
                false
            };
            let leaves: Vec<&str> = links
                .iter()
                .copied()
                .filter(|l| *l != base.as_str())
                .filter(|l| !robot.joints.iter().any(|j| j.parent.link == *l))
                .filter(|l| below(l))
                .collect();
            match leaves.as_slice() {
                [t] => t.to_string(),
                _ => {
                    return Err(invalid(
                        file,
                        "tip",
                        format!(
                            "{} leaf links below {base:?} ({}); pass --tip LINK",
                            leaves.len(),
                            leaves.join(", ")
                        ),
                    ))
                }
            }
        }
    };
    if !has_link(&tip) {
        return Err(invalid(
            file,
            "tip",
            format!("no link named {tip:?} (links: {})", links.join(", ")),
        ));
    }
    // Walk up from the tip to the base.
    let mut path = Vec::new();
    let mut cur = tip.clone();
    while cur != base {
        let Some(j) = parent_joint(&cur) else {
            return Err(invalid(
                file,
                "tip",
                format!("link {tip:?} is not below link {base:?}"),
            ));
        };
        if path.len() > robot.joints.len() {
            return Err(invalid(file, "joints", "the joints form a cycle"));
        }
        path.push(j);
        cur = j.parent.link.clone();
    }
    path.reverse();

    let mut chain = Vec::with_capacity(path.len());
    let mut joints = Vec::new();
    let mut frame = Se3::IDENTITY;
    for j in path {
        let field = |what: &str| format!("joint {:?}: {what}", j.name);
        let xyz = finite3(file, field("origin xyz"), j.origin.xyz.0)?;
        let rpy = finite3(file, field("origin rpy"), j.origin.rpy.0)?;
        let origin = Se3 {
            rot: rpy_rotation(rpy),
            trans: Vector3::from(xyz) * scale,
        };
        let kind = match j.joint_type {
            urdf_rs::JointType::Revolute => "revolute",
            urdf_rs::JointType::Continuous => "continuous",
            urdf_rs::JointType::Prismatic => "prismatic",
            urdf_rs::JointType::Fixed => "fixed",
            ref other => {
                return Err(invalid(
                    file,
                    field("type"),
                    format!(
                        "{other:?} joints are not serial-chain joints (revolute, continuous, prismatic, fixed)"
                    ),
                ))
            }
        };
        let axis = Vector3::from(finite3(file, field("axis xyz"), j.axis.xyz.0)?);
        let movable = kind != "fixed";
        if movable && axis.norm() < 1e-9 {
            return Err(invalid(file, field("axis xyz"), "the axis is zero"));
        }
        let axis = if movable { axis.normalize() } else { axis };
        frame = frame.compose(&origin);
        if movable {
            if joints.len() == MAX_JOINTS {
                return Err(invalid(
                    file,
                    "joints",
                    format!("more than {MAX_JOINTS} movable joints between {base:?} and {tip:?}"),
                ));
            }
            let u = frame.rot * axis;
            let mut joint = if kind == "prismatic" {
                let l = [j.limit.lower * scale, j.limit.upper * scale];
                Joint::prismatic(u.into(), l)
            } else {
                Joint::revolute(u, frame.trans)
            };
            if kind == "revolute" || kind == "prismatic" {
                let l = [j.limit.lower, j.limit.upper].map(|x| {
                    if kind == "prismatic" {
                        x * scale
                    } else {
                        x
                    }
                });
                if !(l[0].is_finite() && l[1].is_finite() && l[0] < l[1]) {
                    return Err(invalid(
                        file,
                        field("limit"),
                        format!(
                            "lower {} and upper {} are not a range",
                            j.limit.lower, j.limit.upper
                        ),
                    ));
                }
                joint.limits = l;
            }
            joints.push(joint);
        }
        chain.push(ChainJoint {
            name: j.name.clone(),
            kind: kind.to_string(),
            child: j.child.link.clone(),
            origin,
            axis,
        });
    }
    if joints.is_empty() {
        return Err(invalid(
            file,
            "joints",
            format!("no movable joint between {base:?} and {tip:?}"),
        ));
    }
    let name = if robot.name.is_empty() {
        "urdf".to_string()
    } else {
        robot.name.clone()
    };
    let model = PoeModel::new(name, unit.clone(), joints, frame)
        .map_err(|e| invalid(file, "model", e.to_string()))?;
    Ok((
        model,
        UrdfChain {
            robot: robot.name,
            base,
            tip,
            joints: chain,
            length_unit: unit,
            scale,
        },
    ))
}

/// [`parse_urdf`] of a file.
pub fn load_urdf(path: &Path, opts: &UrdfOptions) -> Result<(PoeModel, UrdfChain), LoadError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Io {
        file: file.clone(),
        source,
    })?;
    parse_urdf(&text, &file, opts)
}

/// The joint-value corrections URDF cannot hold, one entry per movable joint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UrdfOverlay {
    /// Always [`OVERLAY_FORMAT`].
    pub format: String,
    /// The `<robot name>`.
    pub robot: String,
    /// What the entries mean.
    pub note: String,
    /// One entry per movable joint, base to tip.
    pub joints: Vec<OverlayJoint>,
    /// The link that carries the calibrated tool pose (the tip, or `<tip>_calibrated` when one
    /// was added).
    pub tool_link: String,
}

/// One joint's correction: drive the corrected URDF at `gain * q + offset`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OverlayJoint {
    /// The URDF joint's name.
    pub name: String,
    /// The calibrated gain (1 for a joint exactly as nominal).
    pub gain: f64,
    /// In the URDF's joint unit (rad, or metres for a prismatic joint).
    pub offset: f64,
}

/// What [`export_urdf`] produces.
#[derive(Clone, Debug)]
pub struct UrdfExport {
    /// The corrected URDF text.
    pub urdf: String,
    /// The gains and offsets.
    pub overlay: UrdfOverlay,
    /// Largest tool position error of the corrected URDF alone (no overlay) against the
    /// calibrated model, over 1000 random configurations within the limits (model units).
    pub error_without_overlay: f64,
}

/// Why a model cannot be written into a URDF.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The model and the URDF chain disagree.
    #[error("{0}")]
    Mismatch(String),
    /// The nominal URDF text could not be scanned.
    #[error("the nominal URDF: {0}")]
    Xml(String),
}

/// The smallest rotation taking the unit `a` onto the unit `b`.
fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    match UnitQuaternion::rotation_between(a, b) {
        Some(q) => *q.to_rotation_matrix().matrix(),
        // Opposite: half a turn about any axis perpendicular to a.
        None => {
            let p = if a.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            let axis = Unit::new_normalize(a.cross(&p));
            *Rotation3::from_axis_angle(&axis, std::f64::consts::PI).matrix()
        }
    }
}

/// Shortest round-trip decimal of each component.
fn fmt3(v: [f64; 3]) -> String {
    // `+ 0.0` writes a negative zero as 0.
    format!("{} {} {}", v[0] + 0.0, v[1] + 0.0, v[2] + 0.0)
}

fn origin_element(o: &Se3, scale: f64) -> String {
    let (r, p, y) = Rotation3::from_matrix_unchecked(o.rot).euler_angles();
    let xyz = o.trans / scale;
    format!(
        "<origin xyz=\"{}\" rpy=\"{}\"/>",
        fmt3([xyz.x, xyz.y, xyz.z]),
        fmt3([r, p, y])
    )
}

/// Byte spans in the URDF text of each joint element and of its `<origin>` child.
struct JointSpans {
    name: String,
    /// End of the opening `<joint ...>` tag.
    open_end: usize,
    /// The `<origin .../>` child, if any.
    origin: Option<(usize, usize)>,
}

fn scan_joints(text: &str) -> Result<Vec<JointSpans>, ExportError> {
    let mut reader = Reader::from_str(text);
    let mut out = Vec::new();
    let mut depth = 0usize;
    let mut current: Option<(JointSpans, usize)> = None;
    loop {
        let start = reader.buffer_position() as usize;
        let ev = reader
            .read_event()
            .map_err(|e| ExportError::Xml(format!("at byte {start}: {e}")))?;
        let end = reader.buffer_position() as usize;
        match ev {
            Event::Start(e) => {
                depth += 1;
                if e.local_name().as_ref() == b"joint" && current.is_none() {
                    let name = e
                        .try_get_attribute("name")
                        .ok()
                        .flatten()
                        .and_then(|a| a.unescape_value().ok().map(|v| v.into_owned()))
                        .unwrap_or_default();
                    current = Some((
                        JointSpans {
                            name,
                            open_end: end,
                            origin: None,
                        },
                        depth,
                    ));
                } else if e.local_name().as_ref() == b"origin" {
                    // An <origin>...</origin> with content: not URDF, refuse to guess.
                    if let Some((_, d)) = &current {
                        if depth == d + 1 {
                            return Err(ExportError::Xml(format!(
                                "at byte {start}: an <origin> element with content"
                            )));
                        }
                    }
                }
            }
            Event::Empty(e) => {
                if let Some((j, d)) = &mut current {
                    if depth == *d && e.local_name().as_ref() == b"origin" {
                        j.origin = Some((start, end));
                    }
                }
            }
            Event::End(e) => {
                if let Some((_, d)) = &current {
                    if depth == *d && e.local_name().as_ref() == b"joint" {
                        out.push(current.take().unwrap().0);
                    }
                }
                depth = depth.saturating_sub(1);
            }
            Event::Eof => break,
            _ => {}
        }
    }
    Ok(out)
}

/// Writes `calibrated` into `nominal` (the URDF text `chain` was read from). See the module doc.
pub fn export_urdf(
    nominal: &str,
    chain: &UrdfChain,
    calibrated: &PoeModel,
) -> Result<UrdfExport, ExportError> {
    let movable: Vec<&ChainJoint> = chain.joints.iter().filter(|j| j.kind != "fixed").collect();
    if movable.len() != calibrated.dof() {
        return Err(ExportError::Mismatch(format!(
            "the model has {} joints but the URDF chain from {:?} to {:?} has {} movable ones",
            calibrated.dof(),
            chain.base,
            chain.tip,
            movable.len()
        )));
    }
    if calibrated.length_unit != chain.length_unit {
        return Err(ExportError::Mismatch(format!(
            "the model is in {:?} but the URDF was read in {:?} (pass the same --length-unit)",
            calibrated.length_unit, chain.length_unit
        )));
    }
    for (cj, mj) in movable.iter().zip(&calibrated.joints) {
        let ok = match mj.kind {
            JointKind::Revolute => cj.kind == "revolute" || cj.kind == "continuous",
            JointKind::Prismatic => cj.kind == "prismatic",
            JointKind::Helical => false,
        };
        if !ok {
            return Err(ExportError::Mismatch(format!(
                "joint {:?} is {} in the URDF but {:?} in the model",
                cj.name, cj.kind, mj.kind
            )));
        }
    }
    // New joint frames (base frame, at zero) and the overlay.
    let mut frames = Vec::with_capacity(movable.len());
    let mut overlay = Vec::with_capacity(movable.len());
    let mut nominal_frame = Se3::IDENTITY;
    let mut k = 0;
    for cj in &chain.joints {
        nominal_frame = nominal_frame.compose(&cj.origin);
        if cj.kind == "fixed" {
            continue;
        }
        let mj = &calibrated.joints[k];
        let (w, v) = (mj.w(), mj.v());
        let (gain, u) = match mj.kind {
            JointKind::Prismatic => (v.norm(), v.normalize()),
            _ => (w.norm(), w.normalize()),
        };
        let r_nom = nominal_frame.rot;
        let rot = rotation_between(&(r_nom * cj.axis), &u) * r_nom;
        let trans = match mj.kind {
            JointKind::Prismatic => nominal_frame.trans,
            _ => {
                // The axis line: points p with w x p = -v... p0 = (w x v) / |w|^2 is on it.
                let p0 = w.cross(&v) / (gain * gain);
                p0 + u * u.dot(&(nominal_frame.trans - p0))
            }
        };
        frames.push(Se3 { rot, trans });
        let offset = gain * mj.offset
            / if mj.kind == JointKind::Prismatic {
                chain.scale
            } else {
                1.0
            };
        overlay.push(OverlayJoint {
            name: cj.name.clone(),
            gain,
            offset,
        });
        k += 1;
    }
    // New origins: movable joints land on their new frames; the last fixed joint after the
    // last movable one takes M; other fixed joints are kept.
    let last_movable = chain
        .joints
        .iter()
        .rposition(|j| j.kind != "fixed")
        .unwrap();
    let tool_joint = (last_movable + 1 < chain.joints.len()).then_some(chain.joints.len() - 1);
    let mut new_origins: Vec<(String, Se3)> = Vec::new();
    let mut cur = Se3::IDENTITY;
    let mut k = 0;
    for (i, cj) in chain.joints.iter().enumerate() {
        let o = if cj.kind != "fixed" {
            let f = frames[k];
            k += 1;
            cur.inverse().compose(&f)
        } else if Some(i) == tool_joint {
            cur.inverse().compose(&calibrated.home)
        } else {
            cj.origin
        };
        if cj.kind != "fixed" || Some(i) == tool_joint {
            new_origins.push((cj.name.clone(), o));
        }
        cur = cur.compose(&o);
    }
    let spans = scan_joints(nominal)?;
    let mut edits: Vec<(usize, usize, String)> = Vec::new();
    for (name, o) in &new_origins {
        let matches: Vec<&JointSpans> = spans.iter().filter(|s| &s.name == name).collect();
        let [s] = matches.as_slice() else {
            return Err(ExportError::Xml(format!(
                "{} <joint name={name:?}> elements",
                matches.len()
            )));
        };
        let elem = origin_element(o, chain.scale);
        match s.origin {
            Some((a, b)) => edits.push((a, b, elem)),
            None => edits.push((s.open_end, s.open_end, format!("\n    {elem}"))),
        }
    }
    let mut tool_link = chain.tip.clone();
    if tool_joint.is_none() {
        // The tip is the last movable joint's child: add a fixed joint for M.
        tool_link = format!("{}_calibrated", chain.tip);
        let o = cur.inverse().compose(&calibrated.home);
        let close = nominal
            .rfind("</robot>")
            .ok_or_else(|| ExportError::Xml("no closing </robot> tag".into()))?;
        edits.push((
            close,
            close,
            format!(
                "  <!-- poe-calib: the calibrated tool frame -->\n  <link name=\"{tool_link}\"/>\n  <joint name=\"{tool_link}_joint\" type=\"fixed\">\n    <parent link=\"{}\"/>\n    <child link=\"{tool_link}\"/>\n    {}\n  </joint>\n",
                chain.tip,
                origin_element(&o, chain.scale)
            ),
        ));
    }
    edits.sort_by_key(|e| std::cmp::Reverse(e.0));
    let mut urdf = nominal.to_string();
    for (a, b, t) in edits {
        urdf.replace_range(a..b, &t);
    }
    // How far the URDF alone is from the model: FK with unit gains and no offsets.
    let mut plain = calibrated.clone();
    for (j, ov) in plain.joints.iter_mut().zip(&overlay) {
        j.screw /= ov.gain;
        j.offset = 0.0;
    }
    let error_without_overlay = max_position_error(calibrated, &plain, 1000);
    Ok(UrdfExport {
        urdf,
        overlay: UrdfOverlay {
            format: OVERLAY_FORMAT.into(),
            robot: chain.robot.clone(),
            note: "drive each joint of the corrected URDF at gain * q + offset, q the joint \
                   value the controller reads (offset in rad, or metres for a prismatic joint)"
                .into(),
            joints: overlay,
            tool_link,
        },
        error_without_overlay,
    })
}

/// Largest tool position distance between two models over `n` deterministic pseudo-random
/// configurations within `a`'s limits.
pub fn max_position_error(a: &PoeModel, b: &PoeModel, n: usize) -> f64 {
    // A fixed low-discrepancy walk (no RNG dependency in proto): golden-ratio fractions.
    let phi = 0.618_033_988_749_894_9;
    let mut x = 0.5f64;
    let mut worst = 0.0f64;
    let mut q = vec![0.0; a.dof()];
    for _ in 0..n {
        for (qi, j) in q.iter_mut().zip(&a.joints) {
            x = (x + phi).fract();
            *qi = j.limits[0] + x * (j.limits[1] - j.limits[0]);
        }
        let d = (a.forward(&q).trans - b.forward(&q).trans).norm();
        worst = worst.max(d);
    }
    worst
}

/// Forward kinematics of a URDF chain directly from its `<origin>`s and axes (the URDF's own
/// definition, independent of the POE model): for tests and checks.
pub fn chain_forward(chain: &UrdfChain, q: &[f64]) -> Se3 {
    let mut t = Se3::IDENTITY;
    let mut k = 0;
    for j in &chain.joints {
        t = t.compose(&j.origin);
        if j.kind == "fixed" {
            continue;
        }
        let x = q[k];
        k += 1;
        let motion = if j.kind == "prismatic" {
            Se3 {
                rot: Matrix3::identity(),
                trans: j.axis * x,
            }
        } else {
            Se3 {
                rot: lie::so3_exp(&(j.axis * x)),
                trans: Vector3::zeros(),
            }
        };
        t = t.compose(&motion);
    }
    t
}

/// Applies an overlay to a model read from the corrected URDF: gains and offsets back on its
/// joints, so that it equals the calibrated model.
pub fn apply_overlay(model: &mut PoeModel, overlay: &UrdfOverlay, scale: f64) {
    for (j, ov) in model.joints.iter_mut().zip(&overlay.joints) {
        j.screw *= ov.gain;
        let unit = if j.kind == JointKind::Prismatic {
            scale
        } else {
            1.0
        };
        j.offset = ov.offset * unit / ov.gain;
    }
}

/// A URDF for a POE model with no nominal description: links `base_link`, `link1`..`linkN` and
/// `tool0`, each joint's frame on its axis (the point nearest the previous frame) turned by the
/// smallest rotation from `z` onto the axis, lengths in metres. Gains and offsets are dropped
/// (write them with [`export_urdf`] into this text to keep them).
pub fn model_to_urdf(model: &PoeModel) -> Result<String, ExportError> {
    let scale = unit_scale(&model.length_unit).ok_or_else(|| {
        ExportError::Mismatch(format!(
            "length unit {:?} is not one of m, cm, mm",
            model.length_unit
        ))
    })?;
    let mut out = format!(
        "<?xml version=\"1.0\"?>\n<!-- written by poe-calib from the POE model {:?} -->\n<robot name=\"{}\">\n  <link name=\"base_link\"/>\n",
        model.name, model.name
    );
    let mut prev = Se3::IDENTITY;
    for (i, j) in model.joints.iter().enumerate() {
        let (w, v) = (j.w(), j.v());
        let (kind, u, pos) = match j.kind {
            JointKind::Prismatic => ("prismatic", v.normalize(), prev.trans),
            JointKind::Revolute => {
                let g = w.norm();
                let u = w / g;
                let p0 = w.cross(&v) / (g * g);
                ("revolute", u, p0 + u * u.dot(&(prev.trans - p0)))
            }
            JointKind::Helical => {
                return Err(ExportError::Mismatch(format!(
                    "joint {} is helical, which URDF cannot describe",
                    i + 1
                )))
            }
        };
        let frame = Se3 {
            rot: rotation_between(&Vector3::z(), &u),
            trans: pos,
        };
        let o = prev.inverse().compose(&frame);
        let parent = if i == 0 {
            "base_link".to_string()
        } else {
            format!("link{i}")
        };
        let (lo, hi) = match j.kind {
            JointKind::Prismatic => (j.limits[0] / scale, j.limits[1] / scale),
            _ => (j.limits[0], j.limits[1]),
        };
        out += &format!(
            "  <link name=\"link{n}\"/>\n  <joint name=\"joint{n}\" type=\"{kind}\">\n    <parent link=\"{parent}\"/>\n    <child link=\"link{n}\"/>\n    {}\n    <axis xyz=\"0 0 1\"/>\n    <limit lower=\"{lo}\" upper=\"{hi}\" effort=\"0\" velocity=\"0\"/>\n  </joint>\n",
            origin_element(&o, scale),
            n = i + 1
        );
        prev = frame;
    }
    let o = prev.inverse().compose(&model.home);
    out += &format!(
        "  <link name=\"tool0\"/>\n  <joint name=\"tool0_joint\" type=\"fixed\">\n    <parent link=\"link{}\"/>\n    <child link=\"tool0\"/>\n    {}\n  </joint>\n</robot>\n",
        model.dof(),
        origin_element(&o, scale)
    );
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::builtin;

    fn configs(model: &PoeModel, n: usize) -> Vec<Vec<f64>> {
        let mut x = 0.25f64;
        (0..n)
            .map(|_| {
                model
                    .joints
                    .iter()
                    .map(|j| {
                        x = (x + 0.754_877_666_246_692_7).fract();
                        j.limits[0] + x * (j.limits[1] - j.limits[0])
                    })
                    .collect()
            })
            .collect()
    }

    fn pose_gap(a: &Se3, b: &Se3) -> f64 {
        (a.trans - b.trans).norm() + (a.rot - b.rot).abs().max()
    }

    const SAMPLE: &str = r#"<?xml version="1.0"?>
<robot name="sample">
  <!-- a comment that must survive export -->
  <link name="world"/>
  <link name="base"/>
  <link name="a"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
  <link name="b"/>
  <link name="c"/>
  <link name="flange"/>
  <link name="tool"/>
  <joint name="mount" type="fixed">
    <parent link="world"/><child link="base"/>
    <origin xyz="0.1 -0.2 0.05" rpy="0 0 0.3"/>
  </joint>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.4" rpy="0.1 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="continuous">
    <parent link="a"/><child link="b"/>
    <origin xyz="0.3 0.02 0" rpy="-1.5707963267948966 0 0.2"/>
    <axis xyz="0 1 1"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="b"/><child link="c"/>
    <origin xyz="0.1 0 0.25" rpy="0 0.4 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.1" upper="0.2" effort="1" velocity="1"/>
  </joint>
  <joint name="wrist" type="fixed">
    <parent link="c"/><child link="flange"/>
    <origin xyz="0 0 0.1"/>
  </joint>
  <joint name="tcp" type="fixed">
    <parent link="flange"/><child link="tool"/>
    <origin xyz="0.01 0.02 0.15" rpy="0.2 -0.1 0.3"/>
  </joint>
  <transmission name="t1"><type>SimpleTransmission</type></transmission>
</robot>
"#;

    #[test]
    fn the_poe_model_of_a_urdf_has_the_urdfs_kinematics() {
        for unit in ["m", "mm"] {
            let opts = UrdfOptions {
                length_unit: Some(unit.into()),
                ..Default::default()
            };
            let (model, chain) = parse_urdf(SAMPLE, "sample.urdf", &opts).unwrap();
            assert_eq!((chain.base.as_str(), chain.tip.as_str()), ("world", "tool"));
            assert_eq!(model.dof(), 3);
            assert_eq!(model.joints[2].kind, JointKind::Prismatic);
            assert_eq!(model.joints[0].limits, [-2.0, 2.0]);
            let s = unit_scale(unit).unwrap();
            assert_eq!(model.joints[2].limits, [-0.1 * s, 0.2 * s]);
            for q in configs(&model, 200) {
                let gap = pose_gap(&model.forward(&q), &chain_forward(&chain, &q));
                assert!(gap < 1e-9 * s, "{unit} {q:?}: {gap:e}");
            }
        }
    }

    #[test]
    fn bad_urdfs_are_refused_with_the_file_and_the_field() {
        let opts = UrdfOptions::default();
        let err =
            |text: &str, o: &UrdfOptions| parse_urdf(text, "bad.urdf", o).unwrap_err().to_string();
        let e = err(
            SAMPLE,
            &UrdfOptions {
                tip: Some("nope".into()),
                ..Default::default()
            },
        );
        assert!(
            e.starts_with("bad.urdf: tip: no link named \"nope\""),
            "{e}"
        );
        let e = err(
            SAMPLE,
            &UrdfOptions {
                base: Some("tool".into()),
                tip: Some("a".into()),
                ..Default::default()
            },
        );
        assert!(e.contains("is not below link \"tool\""), "{e}");
        let planar = SAMPLE.replace("type=\"continuous\"", "type=\"planar\"");
        let e = err(&planar, &opts);
        assert!(e.contains("joint \"j2\": type"), "{e}");
        let zero = SAMPLE.replace("<axis xyz=\"0 1 1\"/>", "<axis xyz=\"0 0 0\"/>");
        assert!(err(&zero, &opts).contains("joint \"j2\": axis xyz: the axis is zero"));
        let limits = SAMPLE.replace("lower=\"-2\" upper=\"2\"", "lower=\"2\" upper=\"-2\"");
        assert!(err(&limits, &opts).contains("joint \"j1\": limit"));
        let unit = UrdfOptions {
            length_unit: Some("inch".into()),
            ..Default::default()
        };
        assert!(err(SAMPLE, &unit).contains("length unit"));
        assert!(err("<robot", &opts).starts_with("bad.urdf: document:"));
    }

    /// A calibrated-looking model: every screw and M moved a little, gains off 1.
    fn perturbed(model: &PoeModel) -> PoeModel {
        let mut m = model.clone();
        for (i, j) in m.joints.iter_mut().enumerate() {
            let f = 1e-3 * (i as f64 + 1.0);
            let mut s = j.screw;
            for k in 0..6 {
                s[k] += f * ((k * 7 + i * 3) as f64).sin();
            }
            if j.kind == JointKind::Prismatic {
                for k in 0..3 {
                    s[k] = 0.0;
                }
            }
            j.screw = s * (1.0 + 2.0 * f);
            j.project();
        }
        m.home = m.home.compose(&lie::se3_exp(&crate::lie::twist(
            &Vector3::new(0.01, -0.02, 0.005),
            &(Vector3::new(1.0, 2.0, -3.0) * (m.home.trans.norm() * 1e-3)),
        )));
        m.validate().unwrap();
        m
    }

    #[test]
    fn an_exported_urdf_reimports_to_the_calibrated_model() {
        for (text, unit, tool_added) in [
            (SAMPLE.to_string(), "mm", false),
            (
                model_to_urdf(&builtin::puma560_nominal()).unwrap(),
                "mm",
                false,
            ),
            // The tip right after the last movable joint (link c): a tool joint is added.
            (SAMPLE.to_string(), "m", true),
        ] {
            let opts = UrdfOptions {
                length_unit: Some(unit.into()),
                tip: tool_added.then(|| "c".to_string()),
                ..Default::default()
            };
            let (nominal, chain) = parse_urdf(&text, "n.urdf", &opts).unwrap();
            let cal = perturbed(&nominal);
            let out = export_urdf(&text, &chain, &cal).unwrap();
            assert_eq!(out.overlay.tool_link.ends_with("_calibrated"), tool_added);
            // Everything else is kept.
            if text.contains("a comment that must survive") {
                assert!(out.urdf.contains("a comment that must survive export"));
                assert!(out.urdf.contains("<transmission name=\"t1\">"));
                assert!(out.urdf.contains("<box size=\"0.1 0.1 0.1\"/>"));
            }
            let opts2 = UrdfOptions {
                length_unit: Some(unit.into()),
                tip: Some(out.overlay.tool_link.clone()),
                ..opts.clone()
            };
            let (mut back, _) = parse_urdf(&out.urdf, "corrected.urdf", &opts2).unwrap();
            apply_overlay(&mut back, &out.overlay, unit_scale(unit).unwrap());
            let s = unit_scale(unit).unwrap();
            for q in configs(&cal, 200) {
                let gap = pose_gap(&back.forward(&q), &cal.forward(&q));
                assert!(gap < 1e-9 * s, "{q:?}: {gap:e}");
            }
            // Without the overlay the gains are missing, and the export says by how much.
            assert!(out.error_without_overlay > 0.0);
        }
    }

    #[test]
    fn the_puma_example_urdf_imports_to_the_built_in_model() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/puma560.urdf");
        let opts = UrdfOptions {
            length_unit: Some("mm".into()),
            ..Default::default()
        };
        let (model, _) = load_urdf(Path::new(path), &opts).unwrap();
        let want = builtin::puma560_nominal();
        for (a, b) in model.joints.iter().zip(&want.joints) {
            assert!((a.screw - b.screw).amax() < 1e-9, "{a:?} vs {b:?}");
        }
        assert!(pose_gap(&model.home, &want.home) < 1e-9);
        assert_eq!(model.dof(), want.dof());
    }
}
