//! URDF robot descriptions in and out: the serial chain of a URDF as a POE model, and a calibrated
//! model written back into the URDF it came from (plus the overlay of what URDF cannot hold).
//!
//! **In** ([`parse_urdf`], [`load_urdf`]). Only the `<link name>` and `<joint>` children of
//! `<robot>` are read, and of a joint only its `name` and `type` and its `<parent>`, `<child>`,
//! `<origin>`, `<axis>`, `<limit>` and `<mimic>`. Everything else a URDF carries as ROS and the
//! community ship it (visuals, meshes and their `package://` or `file://` URIs, `<transmission>`,
//! `<ros2_control>`, `<gazebo>`, top-level `<sensor>` and `<frame>`, Drake and other namespaced
//! extensions, empty elements like `<texture/>`) is skipped unread: it has to be well-formed XML,
//! nothing more. URDF's defaults hold: no `<origin>` (or no `xyz`, no `rpy`) is zero, no `<axis>`
//! is `1 0 0`, a missing `lower`/`upper` is 0. Errors name the file and line, the element and the
//! attribute (`ur5.urdf:97: joint "elbow_joint": origin rpy: ...`). A xacro document (a `.xacro`
//! file, or one with `xacro:` elements) is refused with the command that expands it.
//!
//! The serial chain from a base link to a tip link (by default the URDF's root and its only
//! leaf) becomes a POE model. Walking the chain at zero joint values, each joint's frame in the
//! base is the product of the `<origin>`s so far; a revolute or continuous joint about the unit
//! `axis` (in its frame) through the frame's origin `p` is the screw `(w, -w x p)` with
//! `w = R axis`, a prismatic joint is `(0, R axis)`, fixed joints only move the frames, and `M` is
//! the tip link's frame. Each movable joint keeps its URDF name ([`Joint::name`]) and its limits
//! (continuous joints get `[-pi, pi]`); lengths are scaled from metres to the model's length unit
//! (`m`, `cm` or `mm`). The model's forward kinematics then equals the URDF's exactly. A movable
//! joint on the chain that `<mimic>`s another is refused by name: its value is a function of
//! another joint's, which a POE model (one independent value per joint) cannot express, and
//! freeing it silently would calibrate a robot that does not exist. Mimic joints off the chain
//! (grippers, casters) are fine.
//!
//! **Out** ([`export_urdf`]): a calibrated model written back into the nominal URDF. First the
//! model must be a calibration of this chain: its joint names (when it has them) and kinds equal
//! the chain's movable joints', and its tool at zero and every joint axis are within the bounds of
//! [`ExportOptions`] of the URDF's own (by default 5 % of the chain's length, at least 20 mm, and
//! 10 degrees): a wrong `--tip` or another robot's URDF is refused with the size of the mismatch.
//! Then each movable joint's frame is moved as little as possible onto the calibrated screw: its
//! origin is projected onto the calibrated axis line (revolute) and its orientation turned by the
//! smallest rotation that carries the nominal axis onto the calibrated one, so the joint's
//! `<axis>` stays as written. The `<origin>` of each movable joint, and of the last fixed joint
//! before the tip (which takes the calibrated tool pose `M`), are rewritten in the original text;
//! everything else (links, meshes, transmissions, comments, formatting) is kept byte for byte.
//! When the tip link is the child of the last movable joint, a fixed joint and a link
//! `<tip>_calibrated` carry `M`. The corrected URDF is in the robot's own base frame, as the
//! model's screws and `M` are.
//!
//! URDF cannot hold a joint's gain (`|w|` of a revolute screw, `|v|` of a prismatic one, which
//! calibration estimates) nor a zero offset, nor where the robot stands in the instrument's frame
//! (the model's `base`), so these go to an overlay ([`UrdfOverlay`], `poe-urdf-overlay/1`): the
//! corrected URDF reproduces the calibrated model exactly when each joint is driven at
//! `gain * q + offset`, `q` the joint value the controller reads, and placed at the overlay's
//! `base` (`measurement_from_base`, a 4x4 row-major matrix with its translation in metres like
//! URDF's, omitted when it is the identity). Without the overlay the URDF is off by the gains and
//! offsets, and [`export_urdf`] reports by how much. [`apply_overlay`] puts the overlay back on a
//! model read from the corrected URDF.

use crate::formats::LoadError;
use crate::lie::{self, Se3};
use crate::model::{Joint, JointKind, ModelError, PoeModel, MAX_JOINTS};
use nalgebra::{Matrix3, Matrix4, Rotation3, Unit, UnitQuaternion, Vector3};
use quick_xml::events::{BytesStart, Event};
use quick_xml::Reader;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// Format tag of the overlay file.
pub const OVERLAY_FORMAT: &str = "poe-urdf-overlay/1";

/// Default bound of [`export_urdf`]'s position checks, as a fraction of the chain's length (the
/// sum of the lengths of its joints' `<origin>` offsets, which bounds how far the tool can be from
/// the base): 5 %. Calibration corrects millimetres on an arm of a metre; the next link along
/// (a wrong `--tip`) or another robot is off by decimetres.
pub const MAX_DEVIATION_FRACTION: f64 = 0.05;

/// Floor of the default position bound, in metres: 20 mm, so that a small arm still accepts a
/// tool frame a couple of centimetres from the URDF's (say a tracker's ball on the flange).
pub const MIN_MAX_DEVIATION_M: f64 = 0.020;

/// Default bound of [`export_urdf`]'s angle checks (each joint axis direction, and the tool
/// orientation at zero), in degrees: 10. Calibrated axes are within a degree or so of nominal; a
/// joint matched to another one is off by tens of degrees, typically 90.
pub const MAX_ANGLE_DEVIATION_DEG: f64 = 10.0;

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

/// Model units per metre for a length unit name (`m`, `cm`, `mm`).
pub fn unit_scale(unit: &str) -> Option<f64> {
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
    /// The base link.
    pub base: String,
    /// The tip link.
    pub tip: String,
    /// Every joint from base to tip.
    pub joints: Vec<ChainJoint>,
    /// The model's length unit.
    pub length_unit: String,
    /// Model units per metre.
    pub scale: f64,
}

impl UrdfChain {
    /// The names of the movable joints, base to tip.
    pub fn movable_names(&self) -> Vec<&str> {
        self.joints
            .iter()
            .filter(|j| j.kind != "fixed")
            .map(|j| j.name.as_str())
            .collect()
    }

    /// The chain's length: the sum of the lengths of its `<origin>` offsets (model unit), an
    /// upper bound of the tool's distance from the base at zero.
    pub fn length(&self) -> f64 {
        self.joints.iter().map(|j| j.origin.trans.norm()).sum()
    }
}

// ---------------------------------------------------------------------------------------------
// The document: the `<link>` and `<joint>` children of `<robot>`, nothing else.

/// An element read from a joint: its attributes, line and byte span in the text.
#[derive(Clone, Debug)]
struct Element {
    attrs: Vec<(String, String)>,
    line: usize,
    /// From `<` of the opening tag to after `>` of the closing one (or of `/>`).
    span: (usize, usize),
}

impl Element {
    fn get(&self, key: &str) -> Option<&str> {
        self.attrs
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// The children of a `<joint>` the chain needs; any others are skipped.
const JOINT_CHILDREN: [&str; 6] = ["parent", "child", "origin", "axis", "limit", "mimic"];

/// A `<joint>` child of `<robot>`.
#[derive(Debug, Default)]
struct RawJoint {
    name: String,
    kind: Option<String>,
    line: usize,
    /// End of the opening `<joint ...>` tag.
    open_end: usize,
    /// Indexed like [`JOINT_CHILDREN`].
    children: [Option<Element>; 6],
}

impl RawJoint {
    fn child(&self, tag: &str) -> Option<&Element> {
        let i = JOINT_CHILDREN.iter().position(|t| *t == tag)?;
        self.children[i].as_ref()
    }

    /// The link named by `<parent link>` or `<child link>`.
    fn link(&self, tag: &str) -> Option<&str> {
        self.child(tag).and_then(|e| e.get("link"))
    }
}

/// A `<link>` child of `<robot>`.
#[derive(Debug)]
struct RawLink {
    name: String,
    line: usize,
}

/// What of a URDF document its chains are made of.
#[derive(Debug)]
struct Document {
    robot: String,
    links: Vec<RawLink>,
    joints: Vec<RawJoint>,
    /// Where the closing `</robot>` starts (`None` for an empty `<robot/>`).
    root_close: Option<usize>,
}

/// A problem at a place in a document.
#[derive(Debug)]
struct Located {
    line: Option<usize>,
    field: String,
    message: String,
}

impl Located {
    fn new(line: usize, field: impl Into<String>, message: impl Into<String>) -> Self {
        Located {
            line: Some(line),
            field: field.into(),
            message: message.into(),
        }
    }

    fn into_load_error(self, file: &str) -> LoadError {
        LoadError::Invalid {
            file: at(file, self.line),
            field: self.field,
            message: self.message,
        }
    }
}

/// `file:line`, the place compilers and editors understand.
fn at(file: &str, line: Option<usize>) -> String {
    match line {
        Some(l) => format!("{file}:{l}"),
        None => file.to_string(),
    }
}

/// The byte offsets where lines start, to turn a byte offset into a line number.
struct Lines(Vec<usize>);

impl Lines {
    fn new(text: &str) -> Self {
        let starts = std::iter::once(0)
            .chain(text.match_indices('\n').map(|(i, _)| i + 1))
            .collect();
        Lines(starts)
    }

    /// The 1-based line of a byte offset.
    fn line(&self, offset: usize) -> usize {
        self.0.partition_point(|&s| s <= offset)
    }
}

fn attributes(e: &BytesStart) -> Result<Vec<(String, String)>, String> {
    e.attributes()
        .map(|a| {
            let a = a.map_err(|e| e.to_string())?;
            let key = String::from_utf8_lossy(a.key.as_ref()).into_owned();
            let value = a
                .unescape_value()
                .map_err(|e| format!("attribute {key}: {e}"))?
                .into_owned();
            Ok((key, value))
        })
        .collect()
}

fn attr<'a>(attrs: &'a [(String, String)], key: &str) -> Option<&'a str> {
    attrs
        .iter()
        .find(|(k, _)| k == key)
        .map(|(_, v)| v.as_str())
}

/// The message for a xacro document: what it is and the command that expands it.
fn xacro_message(file: &str, why: &str) -> String {
    let name = Path::new(file)
        .file_name()
        .map_or_else(|| file.to_string(), |n| n.to_string_lossy().into_owned());
    let out = match name.strip_suffix(".xacro") {
        Some(s) if s.ends_with(".urdf") => s.to_string(),
        Some(s) => format!("{s}.urdf"),
        None => format!("{name}.expanded.urdf"),
    };
    format!(
        "this is a xacro file ({why}), not a URDF: expand it first, e.g. \
         `xacro {name} > {out}` (ROS 2: `ros2 run xacro xacro {name} -o {out}`), and read {out}"
    )
}

/// Reads the `<link>` and `<joint>` children of the root `<robot>` (and of each joint the
/// children in [`JOINT_CHILDREN`]), skipping everything else. Refuses a document that is not
/// well-formed, whose root is not `<robot>`, or that uses `xacro:` elements.
fn scan(text: &str, file: &str, lines: &Lines) -> Result<Document, Located> {
    let mut reader = Reader::from_str(text);
    let mut doc = Document {
        robot: String::new(),
        links: Vec::new(),
        joints: Vec::new(),
        root_close: None,
    };
    let mut depth = 0usize;
    let mut root_seen = false;
    // The `<joint>` being read, and which of its children has content still open.
    let mut joint: Option<RawJoint> = None;
    let mut open_child: Option<usize> = None;
    let mut xacro_prefixes = vec!["xacro".to_string()];
    loop {
        let start = reader.buffer_position() as usize;
        let event = reader.read_event().map_err(|e| {
            Located::new(
                lines.line(reader.error_position() as usize),
                "document",
                format!("not well-formed XML: {e}"),
            )
        })?;
        let end = reader.buffer_position() as usize;
        let line = lines.line(start);
        match event {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let empty = matches!(event, Event::Empty(_));
                let tag = String::from_utf8_lossy(e.name().as_ref()).into_owned();
                let read_attrs =
                    || attributes(e).map_err(|m| Located::new(line, format!("<{tag}>"), m));
                if depth == 0 {
                    let attrs = read_attrs()?;
                    // xacro's namespace may be bound to another prefix than `xacro`.
                    for (k, v) in &attrs {
                        if let Some(p) = k.strip_prefix("xmlns:") {
                            if v.contains("xacro") && p != "xacro" {
                                xacro_prefixes.push(p.to_string());
                            }
                        }
                    }
                    if root_seen {
                        return Err(Located::new(
                            line,
                            "document",
                            format!("a second root element <{tag}> after </robot>"),
                        ));
                    }
                    root_seen = true;
                    if tag != "robot" {
                        return Err(Located::new(
                            line,
                            "document",
                            format!("the root element is <{tag}>, not <robot>: this is not a URDF"),
                        ));
                    }
                    doc.robot = attr(&attrs, "name").unwrap_or_default().to_string();
                }
                if let Some((prefix, _)) = tag.split_once(':') {
                    if xacro_prefixes.iter().any(|p| p == prefix) {
                        return Err(Located::new(
                            line,
                            "document",
                            xacro_message(file, &format!("it has <{tag}> elements")),
                        ));
                    }
                }
                match (depth, tag.as_str()) {
                    (1, "link") => {
                        let attrs = read_attrs()?;
                        let Some(name) = attr(&attrs, "name") else {
                            return Err(Located::new(line, "link", "a <link> without a name"));
                        };
                        doc.links.push(RawLink {
                            name: name.to_string(),
                            line,
                        });
                    }
                    (1, "joint") => {
                        let attrs = read_attrs()?;
                        let Some(name) = attr(&attrs, "name") else {
                            return Err(Located::new(line, "joint", "a <joint> without a name"));
                        };
                        let j = RawJoint {
                            name: name.to_string(),
                            kind: attr(&attrs, "type").map(str::to_string),
                            line,
                            open_end: end,
                            children: Default::default(),
                        };
                        if empty {
                            doc.joints.push(j);
                        } else {
                            joint = Some(j);
                        }
                    }
                    (2, _) => {
                        if let Some(j) = &mut joint {
                            if let Some(i) = JOINT_CHILDREN.iter().position(|t| *t == tag) {
                                if let Some(first) = &j.children[i] {
                                    return Err(Located::new(
                                        line,
                                        format!("joint {:?}", j.name),
                                        format!(
                                            "a second <{tag}> (the first is on line {})",
                                            first.line
                                        ),
                                    ));
                                }
                                j.children[i] = Some(Element {
                                    attrs: read_attrs()?,
                                    line,
                                    span: (start, end),
                                });
                                if !empty {
                                    open_child = Some(i);
                                }
                            }
                        }
                    }
                    _ => {}
                }
                if !empty {
                    depth += 1;
                }
            }
            Event::End(_) => {
                // quick-xml refuses unmatched and mismatched end tags, so this never underflows.
                depth = depth.saturating_sub(1);
                match depth {
                    0 => doc.root_close = Some(start),
                    1 => {
                        if let Some(j) = joint.take() {
                            doc.joints.push(j);
                        }
                    }
                    2 => {
                        if let (Some(j), Some(i)) = (&mut joint, open_child.take()) {
                            if let Some(e) = &mut j.children[i] {
                                e.span.1 = end;
                            }
                        }
                    }
                    _ => {}
                }
            }
            Event::Eof => {
                if depth > 0 {
                    return Err(Located::new(
                        lines.line(text.len()),
                        "document",
                        format!("the document ends inside {depth} unclosed element(s)"),
                    ));
                }
                if !root_seen {
                    return Err(Located {
                        line: None,
                        field: "document".into(),
                        message: "no <robot> element: this is not a URDF".into(),
                    });
                }
                return Ok(doc);
            }
            _ => {}
        }
    }
}

// ---------------------------------------------------------------------------------------------
// In: the chain as a POE model.

/// Why a number did not parse, with a hint when it looks like an unexpanded xacro expression.
fn not_numbers(text: &str, what: &str) -> String {
    let hint = if text.contains("${") || text.contains("$(") {
        " (an unexpanded xacro expression: expand the file with xacro first)"
    } else {
        ""
    };
    format!("{text:?} is not {what}{hint}")
}

/// `attr` of `el` as three numbers (lengths in metres or angles), `default` when either is
/// missing.
fn vec3(
    file: &str,
    el: Option<&Element>,
    attr: &str,
    default: [f64; 3],
    field: String,
) -> Result<[f64; 3], LoadError> {
    let Some(el) = el else { return Ok(default) };
    let Some(text) = el.get(attr) else {
        return Ok(default);
    };
    let err = |m: String| Located::new(el.line, field.clone(), m).into_load_error(file);
    let v: Option<Vec<f64>> = text
        .split_whitespace()
        .map(|p| p.parse::<f64>().ok())
        .collect();
    match v.as_deref() {
        Some(&[a, b, c]) => {
            let v = [a, b, c];
            if v.iter()
                .all(|x| x.is_finite() && x.abs() <= crate::model::MAX_LENGTH)
            {
                Ok(v)
            } else {
                Err(err(format!("{v:?} is not a finite length or angle")))
            }
        }
        _ => Err(err(not_numbers(text, "three numbers"))),
    }
}

/// `attr` of `el` as one finite number, `default` when either is missing.
fn scalar(
    file: &str,
    el: Option<&Element>,
    attr: &str,
    default: f64,
    field: String,
) -> Result<f64, LoadError> {
    let Some(el) = el else { return Ok(default) };
    let Some(text) = el.get(attr) else {
        return Ok(default);
    };
    match text.trim().parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        _ => Err(
            Located::new(el.line, field, not_numbers(text, "a finite number"))
                .into_load_error(file),
        ),
    }
}

/// `R = Rz(yaw) Ry(pitch) Rx(roll)`, the URDF convention.
fn rpy_rotation(rpy: [f64; 3]) -> Matrix3<f64> {
    *Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).matrix()
}

/// Roll, pitch and yaw of `R = Rz(yaw) Ry(pitch) Rx(roll)`, accurate to rounding everywhere,
/// gimbal lock included: roll is read first, and pitch and yaw then from `R Rx(roll)^T =
/// Rz(yaw) Ry(pitch)`, whose entries are all of order 1 (reading each angle from its own entries
/// of `R` loses half the digits near pitch = +-pi/2, which URDFs use a lot).
fn rpy_of(r: &Matrix3<f64>) -> [f64; 3] {
    let roll = r[(2, 1)].atan2(r[(2, 2)]);
    let s = r * Rotation3::from_axis_angle(&Vector3::x_axis(), -roll).matrix();
    // s = [[cy cp, -sy, cy sp], [sy cp, cy, sy sp], [-sp, 0, cp]]
    let yaw = (-s[(0, 1)]).atan2(s[(1, 1)]);
    let pitch = (-s[(2, 0)]).atan2(s[(2, 2)]);
    [roll, pitch, yaw]
}

/// Reads the chain from `base` to `tip` of a URDF document as a POE model. `file` names the
/// document in errors.
pub fn parse_urdf(
    text: &str,
    file: &str,
    opts: &UrdfOptions,
) -> Result<(PoeModel, UrdfChain), LoadError> {
    let lines = Lines::new(text);
    let doc = scan(text, file, &lines).map_err(|e| e.into_load_error(file))?;
    if file.ends_with(".xacro") {
        return Err(LoadError::Invalid {
            file: file.to_string(),
            field: "document".into(),
            message: xacro_message(file, "by its name"),
        });
    }
    let unit = opts.length_unit.clone().unwrap_or_else(|| "m".into());
    let scale = unit_scale(&unit).ok_or_else(|| LoadError::Invalid {
        file: file.to_string(),
        field: "length unit".into(),
        message: format!("{unit:?} is not one of m, cm, mm"),
    })?;
    let fail = |line: usize, field: String, message: String| {
        Located::new(line, field, message).into_load_error(file)
    };
    let plain = |field: &str, message: String| LoadError::Invalid {
        file: file.to_string(),
        field: field.to_string(),
        message,
    };

    // The tree: unique names, every joint between two declared links, one parent per link.
    let mut link_line: HashMap<&str, usize> = HashMap::new();
    for l in &doc.links {
        if let Some(first) = link_line.insert(&l.name, l.line) {
            return Err(fail(
                l.line,
                format!("link {:?}", l.name),
                format!("a second link of this name (the first is on line {first})"),
            ));
        }
    }
    let mut joint_line: HashMap<&str, usize> = HashMap::new();
    // The joint whose child each link is.
    let mut parent_of: HashMap<&str, &RawJoint> = HashMap::new();
    for j in &doc.joints {
        if let Some(first) = joint_line.insert(&j.name, j.line) {
            return Err(fail(
                j.line,
                format!("joint {:?}", j.name),
                format!("a second joint of this name (the first is on line {first})"),
            ));
        }
        for tag in ["parent", "child"] {
            let Some(link) = j.link(tag) else {
                let line = j.child(tag).map_or(j.line, |e| e.line);
                return Err(fail(
                    line,
                    format!("joint {:?}: {tag}", j.name),
                    format!("no <{tag} link=\"...\"/>"),
                ));
            };
            if !link_line.contains_key(link) {
                return Err(fail(
                    j.child(tag).map_or(j.line, |e| e.line),
                    format!("joint {:?}: {tag}", j.name),
                    format!("no link named {link:?}"),
                ));
            }
        }
        let child = j.link("child").unwrap_or_default();
        if let Some(other) = parent_of.insert(child, j) {
            return Err(fail(
                j.line,
                format!("joint {:?}: child", j.name),
                format!(
                    "link {child:?} is already the child of joint {:?} (line {}): a URDF is a tree",
                    other.name, other.line
                ),
            ));
        }
    }
    let links: Vec<&str> = doc.links.iter().map(|l| l.name.as_str()).collect();
    let base = match &opts.base {
        Some(b) => b.clone(),
        None => {
            let roots: Vec<&str> = links
                .iter()
                .copied()
                .filter(|l| !parent_of.contains_key(l))
                .collect();
            match roots.as_slice() {
                [r] => r.to_string(),
                _ => {
                    return Err(plain(
                        "base",
                        format!("no single root link ({roots:?}); pass --base LINK"),
                    ))
                }
            }
        }
    };
    if !link_line.contains_key(base.as_str()) {
        return Err(plain(
            "base",
            format!("no link named {base:?} (links: {})", links.join(", ")),
        ));
    }
    // The path from a link up to `base`, tip first; `None` when the link is not below it.
    let path_up = |link: &str| -> Option<Vec<&RawJoint>> {
        let mut path = Vec::new();
        let mut cur = link;
        while cur != base {
            let j = parent_of.get(cur)?;
            if path.len() > doc.joints.len() {
                return None; // a cycle
            }
            path.push(*j);
            cur = j.link("parent").unwrap_or_default();
        }
        Some(path)
    };
    let tip = match &opts.tip {
        Some(t) => t.clone(),
        None => {
            let parents: Vec<&str> = doc.joints.iter().filter_map(|j| j.link("parent")).collect();
            let leaves: Vec<&str> = links
                .iter()
                .copied()
                .filter(|l| *l != base.as_str() && !parents.contains(l))
                .filter(|l| path_up(l).is_some())
                .collect();
            match leaves.as_slice() {
                [t] => t.to_string(),
                _ => {
                    return Err(plain(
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
    if !link_line.contains_key(tip.as_str()) {
        return Err(plain(
            "tip",
            format!("no link named {tip:?} (links: {})", links.join(", ")),
        ));
    }
    let Some(mut path) = path_up(&tip) else {
        return Err(plain(
            "tip",
            format!("link {tip:?} is not below link {base:?}"),
        ));
    };
    path.reverse();

    let mut chain = Vec::with_capacity(path.len());
    let mut joints = Vec::new();
    let mut frame = Se3::IDENTITY;
    for j in path {
        let field = |what: &str| format!("joint {:?}: {what}", j.name);
        let kind = match j.kind.as_deref() {
            Some(k @ ("revolute" | "continuous" | "prismatic" | "fixed")) => k,
            Some(other @ ("floating" | "planar")) => {
                return Err(fail(
                    j.line,
                    field("type"),
                    format!(
                        "{other} joints are not serial-chain joints (revolute, continuous, prismatic, fixed)"
                    ),
                ))
            }
            Some(other) => {
                return Err(fail(
                    j.line,
                    field("type"),
                    format!("unknown joint type {other:?}"),
                ))
            }
            None => return Err(fail(j.line, field("type"), "no type attribute".into())),
        };
        let origin_el = j.child("origin");
        let xyz = vec3(file, origin_el, "xyz", [0.0; 3], field("origin xyz"))?;
        let rpy = vec3(file, origin_el, "rpy", [0.0; 3], field("origin rpy"))?;
        let origin = Se3 {
            rot: rpy_rotation(rpy),
            trans: Vector3::from(xyz) * scale,
        };
        let movable = kind != "fixed";
        let axis_el = j.child("axis");
        let axis = Vector3::from(vec3(
            file,
            axis_el,
            "xyz",
            [1.0, 0.0, 0.0],
            field("axis xyz"),
        )?);
        if movable && axis.norm() < 1e-9 {
            let line = axis_el.map_or(j.line, |e| e.line);
            return Err(fail(line, field("axis xyz"), "the axis is zero".into()));
        }
        let axis = if movable { axis.normalize() } else { axis };
        frame = frame.compose(&origin);
        if movable {
            if let Some(m) = j.child("mimic") {
                let of = m.get("joint").unwrap_or("?");
                let mult = scalar(file, Some(m), "multiplier", 1.0, field("mimic multiplier"))?;
                let off = scalar(file, Some(m), "offset", 0.0, field("mimic offset"))?;
                return Err(fail(
                    m.line,
                    "mimic".into(),
                    format!(
                        "joint {:?} mimics {of:?} (q = {mult} * q_{of} + {off}): a coupled joint \
                         cannot be calibrated as an independent one; choose a chain without it \
                         (--base, --tip)",
                        j.name
                    ),
                ));
            }
            if joints.len() == MAX_JOINTS {
                return Err(plain(
                    "joints",
                    format!("more than {MAX_JOINTS} movable joints between {base:?} and {tip:?}"),
                ));
            }
            let u = frame.rot * axis;
            let mut joint = if kind == "prismatic" {
                Joint::prismatic(u.into(), [-1.0, 1.0])
            } else {
                Joint::revolute(u, frame.trans)
            };
            if kind != "continuous" {
                let limit = j.child("limit");
                let lo = scalar(file, limit, "lower", 0.0, field("limit lower"))?;
                let hi = scalar(file, limit, "upper", 0.0, field("limit upper"))?;
                if lo >= hi {
                    let missing = if limit.is_none() {
                        " (there is no <limit>)"
                    } else {
                        ""
                    };
                    return Err(fail(
                        limit.map_or(j.line, |e| e.line),
                        field("limit"),
                        format!("lower {lo} and upper {hi} are not a range{missing}"),
                    ));
                }
                let s = if kind == "prismatic" { scale } else { 1.0 };
                joint.limits = [lo * s, hi * s];
            }
            joint.name = Some(j.name.clone());
            joints.push(joint);
        }
        chain.push(ChainJoint {
            name: j.name.clone(),
            kind: kind.to_string(),
            child: j.link("child").unwrap_or_default().to_string(),
            origin,
            axis,
        });
    }
    if joints.is_empty() {
        return Err(plain(
            "joints",
            format!("no movable joint between {base:?} and {tip:?}"),
        ));
    }
    let name = if doc.robot.is_empty() {
        "urdf".to_string()
    } else {
        doc.robot.clone()
    };
    let model = PoeModel::new(name, unit.clone(), joints, frame)
        .map_err(|e| plain("model", e.to_string()))?;
    Ok((
        model,
        UrdfChain {
            robot: doc.robot,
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

// ---------------------------------------------------------------------------------------------
// The overlay: what URDF cannot hold.

/// The joint-value corrections URDF cannot hold, one entry per movable joint, and the robot's
/// place in the instrument's frame.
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
    /// The robot's base in the instrument's frame (`measurement_from_base`): a 4x4 row-major
    /// homogeneous matrix, translation in metres like URDF's. Omitted when it is the identity
    /// (the model's data were taken in the robot's base frame); overlays written before it
    /// existed load as the identity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base: Option<[[f64; 4]; 4]>,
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

/// Parses and validates a `poe-urdf-overlay/1` document; `file` names it in errors.
pub fn parse_overlay(text: &str, file: &str) -> Result<UrdfOverlay, LoadError> {
    let invalid = |field: String, message: String| LoadError::Invalid {
        file: file.to_string(),
        field,
        message,
    };
    crate::formats::check_format(text, file, OVERLAY_FORMAT)?;
    let ov: UrdfOverlay = serde_json::from_str(text).map_err(|e| LoadError::Syntax {
        file: file.to_string(),
        field: "document".into(),
        message: e.to_string(),
    })?;
    if ov.format != OVERLAY_FORMAT {
        return Err(LoadError::Format {
            file: file.to_string(),
            found: ov.format,
            expected: OVERLAY_FORMAT,
        });
    }
    for (i, j) in ov.joints.iter().enumerate() {
        if !(j.gain.is_finite() && j.gain > 0.0 && j.gain <= crate::model::MAX_GAIN) {
            return Err(invalid(
                format!("joints[{i}].gain"),
                format!("{} is not a positive finite gain", j.gain),
            ));
        }
        if !j.offset.is_finite() {
            return Err(invalid(
                format!("joints[{i}].offset"),
                format!("{} is not finite", j.offset),
            ));
        }
    }
    if let Some(rows) = &ov.base {
        rigid_from_rows(rows).map_err(|m| invalid("base".into(), m))?;
    }
    Ok(ov)
}

/// [`parse_overlay`] of a file.
pub fn load_overlay(path: &Path) -> Result<UrdfOverlay, LoadError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Io {
        file: file.clone(),
        source,
    })?;
    parse_overlay(&text, &file)
}

fn rows_of(tf: &Se3) -> [[f64; 4]; 4] {
    let m = tf.to_matrix();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)] + 0.0))
}

/// A rigid transform from 4x4 rows (units as given), or what is wrong with them.
fn rigid_from_rows(rows: &[[f64; 4]; 4]) -> Result<Se3, String> {
    if !rows.iter().flatten().all(|x| x.is_finite()) {
        return Err("a non-finite entry".into());
    }
    if rows[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("the last row is {:?}, not [0, 0, 0, 1]", rows[3]));
    }
    let tf = Se3::from_matrix(&Matrix4::from_fn(|r, c| rows[r][c]));
    let e = Se3::orthonormality_error(&tf.rot);
    if e > 1e-6 || tf.rot.determinant() < 0.0 {
        return Err(format!(
            "the rotation is not orthonormal with det +1 (|R^T R - I| = {e:e})"
        ));
    }
    Ok(tf)
}

/// Why an overlay does not fit a model.
#[derive(Debug, thiserror::Error)]
pub enum OverlayError {
    /// Joint counts differ.
    #[error("the overlay has {overlay} joints but the model has {model}")]
    JointCount {
        /// The overlay's.
        overlay: usize,
        /// The model's.
        model: usize,
    },
    /// A joint's name differs (the overlay is another chain's).
    #[error("overlay joint {index} is {overlay:?} but the model's is {model:?}")]
    JointName {
        /// 1-based.
        index: usize,
        /// The overlay's name.
        overlay: String,
        /// The model's name.
        model: String,
    },
    /// The model's length unit is none of `m`, `cm`, `mm`.
    #[error("the model's length unit {0:?} is not one of m, cm, mm")]
    Unit(String),
    /// The overlay's base is not a rigid transform.
    #[error("base: {0}")]
    Base(String),
    /// The result is not a valid model.
    #[error("the overlay gives an invalid model: {0}")]
    Model(#[from] ModelError),
}

/// Puts an overlay back on a model read from the corrected URDF (its gains, offsets and base),
/// so that it equals the calibrated model. The joints must match by count and, where the model
/// has names, by name.
pub fn apply_overlay(model: &mut PoeModel, overlay: &UrdfOverlay) -> Result<(), OverlayError> {
    if overlay.joints.len() != model.dof() {
        return Err(OverlayError::JointCount {
            overlay: overlay.joints.len(),
            model: model.dof(),
        });
    }
    for (i, (j, ov)) in model.joints.iter().zip(&overlay.joints).enumerate() {
        if let Some(name) = &j.name {
            if *name != ov.name {
                return Err(OverlayError::JointName {
                    index: i + 1,
                    overlay: ov.name.clone(),
                    model: name.clone(),
                });
            }
        }
    }
    let scale = unit_scale(&model.length_unit)
        .ok_or_else(|| OverlayError::Unit(model.length_unit.clone()))?;
    let base = match &overlay.base {
        Some(rows) => {
            let b = rigid_from_rows(rows).map_err(OverlayError::Base)?;
            Se3 {
                rot: b.rot,
                trans: b.trans * scale,
            }
        }
        None => Se3::IDENTITY,
    };
    let mut m = model.clone();
    for (j, ov) in m.joints.iter_mut().zip(&overlay.joints) {
        j.screw *= ov.gain;
        let unit = if j.kind == JointKind::Prismatic {
            scale
        } else {
            1.0
        };
        j.offset = ov.offset * unit / ov.gain;
    }
    m.base = base;
    m.validate()?;
    *model = m;
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Out: the calibrated model written into the nominal URDF.

/// The bounds of [`export_urdf`]'s check that the model is a calibration of the URDF's chain.
/// Pass `f64::INFINITY` to skip a check.
#[derive(Clone, Copy, Debug, Default)]
pub struct ExportOptions {
    /// Largest distance (model length unit) of the model's tool at zero from the URDF's, and of
    /// each revolute joint's axis line from the URDF joint's origin. `None`: [`default_max_deviation`].
    pub max_deviation: Option<f64>,
    /// Largest angle (rad) between each joint's axis direction and the URDF's, and between the
    /// tool orientations at zero. `None`: [`MAX_ANGLE_DEVIATION_DEG`].
    pub max_angle: Option<f64>,
}

/// The default position bound for a chain: [`MAX_DEVIATION_FRACTION`] of its length, at least
/// [`MIN_MAX_DEVIATION_M`] (model length unit).
pub fn default_max_deviation(chain: &UrdfChain) -> f64 {
    (MAX_DEVIATION_FRACTION * chain.length()).max(MIN_MAX_DEVIATION_M * chain.scale)
}

/// How far a model is from the URDF chain's nominal, and the bounds it was held to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Deviation {
    /// Distance of the model's tool at zero from the URDF's (model length unit).
    pub tool_position: f64,
    /// Angle between the tool orientations at zero (rad).
    pub tool_angle: f64,
    /// Largest angle between a joint's axis direction and the URDF's (rad).
    pub axis_angle: f64,
    /// Largest distance of a revolute joint's axis line from the URDF joint's origin (model
    /// length unit).
    pub axis_distance: f64,
    /// The position bound applied (model length unit).
    pub max_deviation: f64,
    /// The angle bound applied (rad).
    pub max_angle: f64,
}

/// What [`export_urdf`] produces.
#[derive(Clone, Debug)]
pub struct UrdfExport {
    /// The corrected URDF text.
    pub urdf: String,
    /// The gains, offsets and base.
    pub overlay: UrdfOverlay,
    /// Largest tool position error of the corrected URDF alone (no overlay) against the
    /// calibrated model, over 1000 configurations within the limits (model units).
    pub error_without_overlay: f64,
    /// How far the model is from the nominal URDF.
    pub deviation: Deviation,
}

/// Why a model cannot be written into a URDF.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The model and the URDF chain disagree (joint count, names, kinds, unit).
    #[error("{0}")]
    Mismatch(String),
    /// The model is too far from the URDF's chain to be a calibration of it.
    #[error(
        "the model is not a calibration of this URDF's chain ({base} -> {tip}): {what}; wrong --tip or another robot?"
    )]
    NotACalibration {
        /// The chain's base link.
        base: String,
        /// The chain's tip link.
        tip: String,
        /// What is too far, by how much, and the bound.
        what: String,
    },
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

/// The angle between two vectors, accurate for small and large angles alike.
fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// Shortest round-trip decimal of each component.
fn fmt3(v: [f64; 3]) -> String {
    // `+ 0.0` writes a negative zero as 0.
    format!("{} {} {}", v[0] + 0.0, v[1] + 0.0, v[2] + 0.0)
}

fn origin_element(o: &Se3, scale: f64) -> String {
    let xyz = o.trans / scale;
    format!(
        "<origin xyz=\"{}\" rpy=\"{}\"/>",
        fmt3([xyz.x, xyz.y, xyz.z]),
        fmt3(rpy_of(&o.rot))
    )
}

/// A length for a message, to a sensible number of decimals for its unit.
fn fmt_len(x: f64, unit: &str) -> String {
    match unit {
        "mm" => format!("{x:.1} mm"),
        "cm" => format!("{x:.2} cm"),
        _ => format!("{x:.4} {unit}"),
    }
}

/// The model's joint names (where it has them) and kinds against the chain's movable joints.
fn check_joints(
    chain: &UrdfChain,
    movable: &[&ChainJoint],
    model: &PoeModel,
) -> Result<(), ExportError> {
    if movable.len() != model.dof() {
        return Err(ExportError::Mismatch(format!(
            "the model has {} joints but the URDF chain from {:?} to {:?} has {} movable ones",
            model.dof(),
            chain.base,
            chain.tip,
            movable.len()
        )));
    }
    if model.length_unit != chain.length_unit {
        return Err(ExportError::Mismatch(format!(
            "the model is in {:?} but the URDF was read in {:?} (pass the same --length-unit)",
            model.length_unit, chain.length_unit
        )));
    }
    for (i, (cj, mj)) in movable.iter().zip(&model.joints).enumerate() {
        if let Some(name) = &mj.name {
            if *name != cj.name {
                return Err(ExportError::Mismatch(format!(
                    "model joint {} is {name:?} but the URDF chain's is {:?} (the chain {:?} -> {:?} has {}); wrong --base/--tip or another robot's URDF?",
                    i + 1,
                    cj.name,
                    chain.base,
                    chain.tip,
                    chain.movable_names().join(", ")
                )));
            }
        }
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
    Ok(())
}

/// `x <= bound`, false for a NaN `x` (a model with a NaN is not within any bound).
fn within(x: f64, bound: f64) -> bool {
    x <= bound
}

/// How far the model's tool at zero and joint axes are from the chain's, refused beyond the
/// bounds. Both are in the robot's base frame (the model's `base` is not involved).
fn check_deviation(
    chain: &UrdfChain,
    model: &PoeModel,
    opts: &ExportOptions,
) -> Result<Deviation, ExportError> {
    let max_deviation = opts
        .max_deviation
        .unwrap_or_else(|| default_max_deviation(chain));
    let max_angle = opts
        .max_angle
        .unwrap_or(MAX_ANGLE_DEVIATION_DEG.to_radians());
    let unit = &chain.length_unit;
    let refuse = |what: String| ExportError::NotACalibration {
        base: chain.base.clone(),
        tip: chain.tip.clone(),
        what,
    };
    let deg = |a: f64| a.to_degrees();
    let mut frame = Se3::IDENTITY;
    let mut axes = Vec::new();
    let mut k = 0;
    for cj in &chain.joints {
        frame = frame.compose(&cj.origin);
        if cj.kind == "fixed" {
            continue;
        }
        let mj = &model.joints[k];
        k += 1;
        let (w, v) = (mj.w(), mj.v());
        let nominal = frame.rot * cj.axis;
        let (u, distance) = match mj.kind {
            JointKind::Prismatic => (v.normalize(), 0.0),
            _ => {
                let g2 = w.norm_squared();
                let p0 = w.cross(&v) / g2;
                let u = w / g2.sqrt();
                let d = frame.trans - p0;
                (u, (d - u * u.dot(&d)).norm())
            }
        };
        axes.push((cj.name.as_str(), angle_between(&nominal, &u), distance));
    }
    let dev = Deviation {
        tool_position: (model.home.trans - frame.trans).norm(),
        tool_angle: lie::so3_log(&(frame.rot.transpose() * model.home.rot)).norm(),
        axis_angle: axes.iter().map(|a| a.1).fold(0.0, f64::max),
        axis_distance: axes.iter().map(|a| a.2).fold(0.0, f64::max),
        max_deviation,
        max_angle,
    };
    if !within(dev.tool_position, max_deviation) {
        return Err(refuse(format!(
            "its tool at zero is {} from the URDF's (bound {})",
            fmt_len(dev.tool_position, unit),
            fmt_len(max_deviation, unit)
        )));
    }
    if !within(dev.tool_angle, max_angle) {
        return Err(refuse(format!(
            "its tool at zero is turned {:.1} deg from the URDF's (bound {:.1} deg)",
            deg(dev.tool_angle),
            deg(max_angle)
        )));
    }
    for (name, angle, distance) in axes {
        if !within(angle, max_angle) {
            return Err(refuse(format!(
                "joint {name:?}'s axis is {:.1} deg from the URDF's (bound {:.1} deg)",
                deg(angle),
                deg(max_angle)
            )));
        }
        if !within(distance, max_deviation) {
            return Err(refuse(format!(
                "joint {name:?}'s axis passes {} from the URDF joint's origin (bound {})",
                fmt_len(distance, unit),
                fmt_len(max_deviation, unit)
            )));
        }
    }
    Ok(dev)
}

/// Writes `calibrated` into `nominal` (the URDF text `chain` was read from). See the module doc.
pub fn export_urdf(
    nominal: &str,
    chain: &UrdfChain,
    calibrated: &PoeModel,
    opts: &ExportOptions,
) -> Result<UrdfExport, ExportError> {
    let movable: Vec<&ChainJoint> = chain.joints.iter().filter(|j| j.kind != "fixed").collect();
    check_joints(chain, &movable, calibrated)?;
    let deviation = check_deviation(chain, calibrated, opts)?;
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
                // The axis line: the points p with -w x p = v; p0 = (w x v) / |w|^2 is on it.
                let p0 = w.cross(&v) / (gain * gain);
                p0 + u * u.dot(&(nominal_frame.trans - p0))
            }
        };
        frames.push(Se3 { rot, trans });
        // The model turns the joint by gain * (q + offset); the URDF's unit-gain joint by
        // gain * q + gain * offset (in metres for a prismatic one).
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
        .expect("check_joints: the model has a joint, so the chain has a movable one");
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
    let lines = Lines::new(nominal);
    let doc = scan(nominal, "the nominal URDF", &lines).map_err(|e| {
        let line = e.line.map_or(String::new(), |l| format!("line {l}: "));
        ExportError::Xml(format!("{line}{}: {}", e.field, e.message))
    })?;
    let mut edits: Vec<(usize, usize, String)> = Vec::new();
    for (name, o) in &new_origins {
        // Only `<joint>` children of `<robot>`: transmissions and ros2_control name joints too.
        let matches: Vec<&RawJoint> = doc.joints.iter().filter(|j| &j.name == name).collect();
        let [j] = matches.as_slice() else {
            return Err(ExportError::Xml(format!(
                "{} <joint name={name:?}> elements under <robot>, expected one",
                matches.len()
            )));
        };
        let elem = origin_element(o, chain.scale);
        match j.child("origin") {
            Some(e) => edits.push((e.span.0, e.span.1, elem)),
            None => edits.push((j.open_end, j.open_end, format!("\n    {elem}"))),
        }
    }
    let mut tool_link = chain.tip.clone();
    if tool_joint.is_none() {
        // The tip is the last movable joint's child: add a fixed joint for M.
        tool_link = format!("{}_calibrated", chain.tip);
        if doc.links.iter().any(|l| l.name == tool_link) {
            return Err(ExportError::Mismatch(format!(
                "the URDF already has a link {tool_link:?} (a corrected URDF?): export into the \
                 nominal one, or pass --tip {tool_link}"
            )));
        }
        let o = cur.inverse().compose(&calibrated.home);
        let close = doc
            .root_close
            .ok_or_else(|| ExportError::Xml("an empty <robot/>".into()))?;
        edits.push((
            close,
            close,
            format!(
                "  <!-- poe-calib: the calibrated tool frame -->\n  <link name=\"{}\"/>\n  <joint name=\"{}\" type=\"fixed\">\n    <parent link=\"{}\"/>\n    <child link=\"{}\"/>\n    {}\n  </joint>\n",
                escape(&tool_link),
                escape(&format!("{tool_link}_joint")),
                escape(&chain.tip),
                escape(&tool_link),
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
    let base = calibrated.base;
    Ok(UrdfExport {
        urdf,
        overlay: UrdfOverlay {
            format: OVERLAY_FORMAT.into(),
            robot: chain.robot.clone(),
            note: "drive each joint of the corrected URDF at gain * q + offset, q the joint \
                   value the controller reads (offset in rad, or metres for a prismatic joint); \
                   base, when present, places the URDF's base link in the instrument's frame \
                   (translation in metres)"
                .into(),
            joints: overlay,
            tool_link,
            base: (base != Se3::IDENTITY).then(|| {
                rows_of(&Se3 {
                    rot: base.rot,
                    trans: base.trans / chain.scale,
                })
            }),
        },
        error_without_overlay,
        deviation,
    })
}

fn escape(s: &str) -> std::borrow::Cow<'_, str> {
    quick_xml::escape::escape(s)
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
/// definition, independent of the POE model), in the chain's base frame: for tests and checks.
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

/// A URDF for a POE model with no nominal description: links `base_link`, `link1`..`linkN` and
/// `tool0`, joints named as the model's (`joint1`..`jointN` where it has no names), each joint's
/// frame on its axis (the point nearest the previous frame) turned by the smallest rotation from
/// `z` onto the axis, lengths in metres. Gains, offsets and the base are dropped (write the
/// model with [`export_urdf`] into this text to keep them).
pub fn model_to_urdf(model: &PoeModel) -> Result<String, ExportError> {
    let scale = unit_scale(&model.length_unit).ok_or_else(|| {
        ExportError::Mismatch(format!(
            "length unit {:?} is not one of m, cm, mm",
            model.length_unit
        ))
    })?;
    let mut out = format!(
        "<?xml version=\"1.0\"?>\n<!-- written by poe-calib from the POE model {:?} -->\n<robot name=\"{}\">\n  <link name=\"base_link\"/>\n",
        // `--` may not appear in an XML comment.
        model.name.replace("--", "- -"),
        escape(&model.name)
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
                    "joint {} ({}) is helical, which URDF cannot describe",
                    i + 1,
                    model.joint_label(i)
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
            "  <link name=\"link{n}\"/>\n  <joint name=\"{}\" type=\"{kind}\">\n    <parent link=\"{parent}\"/>\n    <child link=\"link{n}\"/>\n    {}\n    <axis xyz=\"0 0 1\"/>\n    <limit lower=\"{lo}\" upper=\"{hi}\" effort=\"0\" velocity=\"0\"/>\n  </joint>\n",
            escape(&model.joint_label(i)),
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

    fn line_of(text: &str, needle: &str) -> usize {
        text[..text.find(needle).unwrap()].matches('\n').count() + 1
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

    /// SAMPLE as ROS ships URDFs: transmissions and ros2_control naming the joints, gazebo and
    /// Drake extensions, empty elements, mesh URIs, top-level sensors and frames, a joint with no
    /// origin and no axis (URDF's defaults), and a mimic joint off the chain.
    fn ros_sample() -> String {
        SAMPLE
            .replace(
                r#"<link name="b"/>"#,
                r#"<link name="b">
    <visual>
      <geometry><mesh filename="package://sample_description/meshes/b.dae" scale="1 1 1"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.5 1"/><texture/></material>
    </visual>
    <collision><geometry><mesh filename="file:///opt/meshes/b.stl"/></geometry></collision>
  </link>
  <link name="finger"/>
  <link name="finger2"/>
  <joint name="finger_joint" type="prismatic">
    <parent link="flange"/><child link="finger"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/>
  </joint>
  <joint name="finger_joint2" type="prismatic">
    <parent link="flange"/><child link="finger2"/>
    <axis xyz="0 -1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/>
    <mimic joint="finger_joint" multiplier="1" offset="0"/>
  </joint>"#,
            )
            .replace(
                r#"<origin xyz="0 0 0.1"/>"#,
                r#"<drake:rotor_inertia value="0.1"/>"#,
            )
            .replace(
                r#"<robot name="sample">"#,
                r#"<robot name="sample" xmlns:xacro="http://www.ros.org/wiki/xacro" xmlns:drake="http://drake.mit.edu">
  <gazebo><plugin filename="libgazebo_ros2_control.so" name="gazebo_ros2_control"><parameters/></plugin></gazebo>
  <ros2_control name="sample" type="system">
    <hardware><plugin>mock_components/GenericSystem</plugin></hardware>
    <joint name="j1"><command_interface name="position"/><state_interface name="position"/></joint>
    <joint name="j2"><command_interface name="position"/></joint>
  </ros2_control>
  <sensor name="cam" update="30"><parent link="a"/><origin xyz="0 0 0" rpy="0 0 0"/></sensor>
  <frame link="c" name="c_frame" rpy="0 0 0" xyz="0.1 0 0"/>
  <drake:collision_filter_group name="g"><drake:member link="a"/></drake:collision_filter_group>"#,
            )
            .replace(
                r#"<transmission name="t1"><type>SimpleTransmission</type></transmission>"#,
                r#"<transmission name="t1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>hardware_interface/PositionJointInterface</hardwareInterface></joint>
    <actuator name="m1"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="t3" type="pr2_mechanism_model/SimpleTransmission">
    <joint name="j3"/><actuator name="m3"/><mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <gazebo reference="j2"><implicitSpringDamper>1</implicitSpringDamper><hasPID/></gazebo>"#,
            )
    }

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
            let names: Vec<_> = model.joints.iter().map(|j| j.name.as_deref()).collect();
            assert_eq!(names, [Some("j1"), Some("j2"), Some("j3")]);
            for q in configs(&model, 200) {
                let gap = pose_gap(&model.forward(&q), &chain_forward(&chain, &q));
                assert!(gap < 1e-9 * s, "{unit} {q:?}: {gap:e}");
            }
        }
    }

    #[test]
    fn urdfs_as_ros_ships_them_are_read_from_their_links_and_joints_alone() {
        let text = ros_sample();
        let opts = UrdfOptions {
            tip: Some("tool".into()),
            ..Default::default()
        };
        let (model, chain) = parse_urdf(&text, "ros.urdf", &opts).unwrap();
        assert_eq!(chain.movable_names(), ["j1", "j2", "j3"]);
        // The wrist joint lost its origin: URDF's default, the identity.
        let wrist = chain.joints.iter().find(|j| j.name == "wrist").unwrap();
        assert_eq!(wrist.origin, Se3::IDENTITY);
        for q in configs(&model, 100) {
            assert!(pose_gap(&model.forward(&q), &chain_forward(&chain, &q)) < 1e-12);
        }
        // The finger chain has no <origin> (identity) and its mimic partner is off the chain.
        let finger = UrdfOptions {
            tip: Some("finger".into()),
            ..Default::default()
        };
        let (m, c) = parse_urdf(&text, "ros.urdf", &finger).unwrap();
        assert_eq!(c.movable_names(), ["j1", "j2", "j3", "finger_joint"]);
        assert_eq!(c.joints.last().unwrap().origin, Se3::IDENTITY);
        assert_eq!(m.joints[3].limits, [0.0, 0.04]);
        // No <axis>: 1 0 0.
        let no_axis = text.replace(r#"<axis xyz="0 1 1"/>"#, "");
        let (_, c) = parse_urdf(&no_axis, "ros.urdf", &opts).unwrap();
        assert_eq!(c.joints[2].axis, Vector3::x());
        // Export finds the one <joint name="j1"> under <robot>, not those in ros2_control and
        // transmissions.
        let out = export_urdf(&text, &chain, &model, &ExportOptions::default()).unwrap();
        assert!(out.urdf.contains("<texture/>"));
        assert!(out.urdf.contains(r#"<joint name="j1"><command_interface"#));
    }

    #[test]
    fn bad_urdfs_are_refused_with_the_file_line_and_element() {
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
        let l = line_of(SAMPLE, r#"<joint name="j2""#);
        let planar = SAMPLE.replace("type=\"continuous\"", "type=\"planar\"");
        let e = err(&planar, &opts);
        assert!(
            e.starts_with(&format!("bad.urdf:{l}: joint \"j2\": type: planar")),
            "{e}"
        );
        let zero = SAMPLE.replace("<axis xyz=\"0 1 1\"/>", "<axis xyz=\"0 0 0\"/>");
        let e = err(&zero, &opts);
        let l = line_of(SAMPLE, "<axis xyz=\"0 1 1\"/>");
        assert!(
            e.starts_with(&format!(
                "bad.urdf:{l}: joint \"j2\": axis xyz: the axis is zero"
            )),
            "{e}"
        );
        let limits = SAMPLE.replace("lower=\"-2\" upper=\"2\"", "lower=\"2\" upper=\"-2\"");
        let l = line_of(SAMPLE, "lower=\"-2\"");
        assert!(err(&limits, &opts).starts_with(&format!("bad.urdf:{l}: joint \"j1\": limit:")));
        let no_limit = SAMPLE.replace(
            "<limit lower=\"-2\" upper=\"2\" effort=\"1\" velocity=\"1\"/>",
            "",
        );
        assert!(err(&no_limit, &opts).contains("there is no <limit>"));
        let unit = UrdfOptions {
            length_unit: Some("inch".into()),
            ..Default::default()
        };
        assert!(err(SAMPLE, &unit).contains("length unit"));
        // The line of a value that is not numbers, in a joint, in an attribute.
        let rpy = SAMPLE.replace("rpy=\"0 0.4 0\"", "rpy=\"0 x 0\"");
        let l = line_of(SAMPLE, "rpy=\"0 0.4 0\"");
        let e = err(&rpy, &opts);
        assert_eq!(
            e,
            format!("bad.urdf:{l}: joint \"j3\": origin rpy: \"0 x 0\" is not three numbers")
        );
        let xyz = SAMPLE.replace("xyz=\"0.3 0.02 0\"", "xyz=\"0.3 0.02\"");
        assert!(err(&xyz, &opts).contains("joint \"j2\": origin xyz: \"0.3 0.02\" is not three"));
        let nan = SAMPLE.replace("xyz=\"0.3 0.02 0\"", "xyz=\"0.3 NaN 0\"");
        assert!(err(&nan, &opts).contains("is not a finite length or angle"));
        // Not well-formed: the line of the fault.
        let e = err("<robot", &opts);
        assert!(
            e.starts_with("bad.urdf:1: document: not well-formed XML"),
            "{e}"
        );
        let mismatched = SAMPLE.replace(
            "</joint>\n  <joint name=\"j3\"",
            "</jointx>\n  <joint name=\"j3\"",
        );
        let e = err(&mismatched, &opts);
        let l = line_of(&mismatched, "</jointx>");
        assert!(
            e.starts_with(&format!("bad.urdf:{l}: document: not well-formed")),
            "{e}"
        );
        let e = err(&SAMPLE.replace("</robot>", ""), &opts);
        assert!(e.contains("unclosed"), "{e}");
        assert!(err("<sdf version=\"1.6\"/>", &opts).contains("the root element is <sdf>"));
        // The tree: duplicate names, undeclared links, two parents.
        let dup = SAMPLE.replace("<link name=\"c\"/>", "<link name=\"c\"/><link name=\"b\"/>");
        let e = err(&dup, &opts);
        assert!(
            e.contains("link \"b\": a second link of this name (the first is on line 7)"),
            "{e}"
        );
        let undeclared = SAMPLE.replace("<child link=\"b\"/>", "<child link=\"bb\"/>");
        assert!(err(&undeclared, &opts).contains("joint \"j2\": child: no link named \"bb\""));
        let two_parents = SAMPLE.replace("<child link=\"c\"/>", "<child link=\"b\"/>");
        assert!(err(&two_parents, &opts).contains("is already the child of joint \"j2\""));
        let two_origins = SAMPLE.replace(
            "<origin xyz=\"0 0 0.4\" rpy=\"0.1 0 0\"/>",
            "<origin xyz=\"0 0 0.4\"/><origin xyz=\"0 0 0.4\"/>",
        );
        assert!(err(&two_origins, &opts).contains("joint \"j1\": a second <origin>"));
    }

    #[test]
    fn a_byte_order_mark_and_crlf_line_ends_are_read_and_lines_still_counted() {
        let crlf = format!("\u{feff}{}", SAMPLE.replace('\n', "\r\n"));
        let (model, chain) = parse_urdf(&crlf, "win.urdf", &UrdfOptions::default()).unwrap();
        let (want, _) = parse_urdf(SAMPLE, "unix.urdf", &UrdfOptions::default()).unwrap();
        assert_eq!(model.joints, want.joints);
        let out = export_urdf(&crlf, &chain, &model, &ExportOptions::default()).unwrap();
        assert!(out.urdf.starts_with('\u{feff}') && out.urdf.contains("survive export -->\r\n"));
        let bad = crlf.replace("rpy=\"0 0.4 0\"", "rpy=\"0 0.4\"");
        let e = parse_urdf(&bad, "win.urdf", &UrdfOptions::default()).unwrap_err();
        let l = line_of(SAMPLE, "rpy=\"0 0.4 0\"");
        assert!(
            e.to_string()
                .starts_with(&format!("win.urdf:{l}: joint \"j3\"")),
            "{e}"
        );
    }

    #[test]
    fn a_xacro_file_is_refused_with_the_command_that_expands_it() {
        let opts = UrdfOptions::default();
        let xacro = SAMPLE.replace(
            "<link name=\"world\"/>",
            "<xacro:property name=\"pi\" value=\"3.14159\"/>\n  <link name=\"world\"/>",
        );
        let e = parse_urdf(&xacro, "arm.urdf", &opts)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("arm.urdf:4: document: this is a xacro file (it has <xacro:property> elements), not a URDF"),
            "{e}"
        );
        assert!(
            e.contains("`xacro arm.urdf > arm.urdf.expanded.urdf`"),
            "{e}"
        );
        // Another prefix bound to xacro's namespace.
        let xx = SAMPLE
            .replace(
                "<robot name=\"sample\">",
                "<robot name=\"sample\" xmlns:x=\"http://www.ros.org/wiki/xacro\">",
            )
            .replace(
                "<link name=\"world\"/>",
                "<x:include filename=\"a.xacro\"/>\n  <link name=\"world\"/>",
            );
        let e = parse_urdf(&xx, "robot.urdf.xacro", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("<x:include>"), "{e}");
        assert!(e.contains("`xacro robot.urdf.xacro > robot.urdf`"), "{e}");
        assert!(
            e.contains("ros2 run xacro xacro robot.urdf.xacro -o robot.urdf"),
            "{e}"
        );
        // By its name alone.
        let e = parse_urdf(SAMPLE, "/x/arm.xacro", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("this is a xacro file (by its name)"), "{e}");
        assert!(e.contains("`xacro arm.xacro > arm.urdf`"), "{e}");
        // An unexpanded expression where a number should be.
        let expr = SAMPLE.replace("rpy=\"0.1 0 0\"", "rpy=\"${pi/2} 0 0\"");
        let e = parse_urdf(&expr, "arm.urdf", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("an unexpanded xacro expression"), "{e}");
    }

    #[test]
    fn a_mimic_joint_on_the_chain_is_refused_by_name() {
        let text = ros_sample();
        let opts = UrdfOptions {
            tip: Some("finger2".into()),
            ..Default::default()
        };
        let e = parse_urdf(&text, "ros.urdf", &opts)
            .unwrap_err()
            .to_string();
        let l = line_of(&text, "<mimic");
        assert!(
            e.starts_with(&format!(
                "ros.urdf:{l}: mimic: joint \"finger_joint2\" mimics \"finger_joint\" (q = 1 * q_finger_joint + 0): a coupled joint cannot be calibrated as an independent one"
            )),
            "{e}"
        );
        let scaled = text.replace("multiplier=\"1\" offset=\"0\"", "multiplier=\"-0.5\"");
        let e = parse_urdf(&scaled, "ros.urdf", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("(q = -0.5 * q_finger_joint + 0)"), "{e}");
    }

    /// A calibrated-looking model: every screw and M moved a little, gains off 1, non-zero
    /// joint offsets, and a base far from the identity.
    fn perturbed(model: &PoeModel) -> PoeModel {
        let s = unit_scale(&model.length_unit).unwrap();
        let mut m = model.clone();
        for (i, j) in m.joints.iter_mut().enumerate() {
            let f = 1e-3 * (i as f64 + 1.0);
            let prismatic = j.kind == JointKind::Prismatic;
            let mut x = j.screw;
            for k in 0..6 {
                // 1e-3 rad on w, 1 mm on v (a revolute v is a moment, a prismatic one a
                // direction).
                let size = if k < 3 || prismatic { 1.0 } else { s };
                x[k] += f * ((k * 7 + i * 3) as f64).sin() * size;
            }
            if prismatic {
                for k in 0..3 {
                    x[k] = 0.0;
                }
                j.offset = 2e-3 * s * (i as f64 - 1.5);
            } else {
                j.offset = 0.02 * (i as f64 - 1.5);
            }
            j.screw = x * (1.0 + 2.0 * f);
            j.project();
        }
        m.home = m.home.compose(&lie::se3_exp(&crate::lie::twist(
            &Vector3::new(0.01, -0.02, 0.005),
            &(Vector3::new(1.0, 2.0, -3.0) * (s * 1e-3)),
        )));
        m.base = lie::se3_exp(&crate::lie::twist(
            &Vector3::new(0.3, -1.2, 2.0),
            &(Vector3::new(1.5, -0.4, 0.8) * s),
        ));
        m.validate().unwrap();
        m
    }

    #[test]
    fn an_exported_urdf_reimports_to_the_calibrated_model() {
        for (text, unit, tip) in [
            (SAMPLE.to_string(), "mm", None),
            (
                model_to_urdf(&builtin::puma560_nominal()).unwrap(),
                "mm",
                None,
            ),
            // The tip right after the last movable joint (link c): a tool joint is added.
            (SAMPLE.to_string(), "m", Some("c")),
            (ros_sample(), "cm", Some("tool")),
        ] {
            let tool_added = tip == Some("c");
            let opts = UrdfOptions {
                length_unit: Some(unit.into()),
                tip: tip.map(str::to_string),
                ..Default::default()
            };
            let (nominal, chain) = parse_urdf(&text, "n.urdf", &opts).unwrap();
            let cal = perturbed(&nominal);
            let out = export_urdf(&text, &chain, &cal, &ExportOptions::default()).unwrap();
            assert_eq!(out.overlay.tool_link.ends_with("_calibrated"), tool_added);
            // Everything else is kept.
            if text.contains("a comment that must survive") {
                assert!(out.urdf.contains("a comment that must survive export"));
                assert!(out.urdf.contains("<transmission name=\"t1\">"));
                assert!(out.urdf.contains("<box size=\"0.1 0.1 0.1\"/>"));
            }
            let opts2 = UrdfOptions {
                tip: Some(out.overlay.tool_link.clone()),
                ..opts.clone()
            };
            let (mut back, _) = parse_urdf(&out.urdf, "corrected.urdf", &opts2).unwrap();
            // Through the overlay file's text, as the CLI reads it.
            let json = serde_json::to_string_pretty(&out.overlay).unwrap();
            let overlay = parse_overlay(&json, "o.json").unwrap();
            apply_overlay(&mut back, &overlay).unwrap();
            let s = unit_scale(unit).unwrap();
            assert!(pose_gap(&back.base, &cal.base) < 1e-12 * s);
            for q in configs(&cal, 200) {
                let gap = pose_gap(&back.forward(&q), &cal.forward(&q));
                assert!(gap < 1e-9 * s, "{q:?}: {gap:e}");
            }
            // Without the overlay the gains and offsets are missing, and the export says by
            // how much.
            assert!(out.error_without_overlay > 0.0);
            assert!(out.deviation.tool_position > 0.0);
            assert!(out.deviation.tool_position < out.deviation.max_deviation);
        }
    }

    #[test]
    fn the_overlay_carries_the_base_in_metres_and_old_overlays_still_load() {
        let opts = UrdfOptions {
            length_unit: Some("mm".into()),
            ..Default::default()
        };
        let (nominal, chain) = parse_urdf(SAMPLE, "n.urdf", &opts).unwrap();
        let mut cal = nominal.clone();
        cal.base = Se3 {
            rot: rpy_rotation([0.0, 0.0, std::f64::consts::FRAC_PI_2]),
            trans: Vector3::new(1500.0, -250.0, 30.0),
        };
        let out = export_urdf(SAMPLE, &chain, &cal, &ExportOptions::default()).unwrap();
        let b = out.overlay.base.unwrap();
        assert_eq!([b[0][3], b[1][3], b[2][3]], [1.5, -0.25, 0.03]);
        assert_eq!(b[3], [0.0, 0.0, 0.0, 1.0]);
        // The URDF is in the robot's frame: the base is not folded into it.
        assert_eq!(
            out.urdf,
            export_urdf(SAMPLE, &chain, &nominal, &ExportOptions::default())
                .unwrap()
                .urdf
        );
        // Identity: no base in the file; an overlay without one loads as the identity.
        let plain = export_urdf(SAMPLE, &chain, &nominal, &ExportOptions::default()).unwrap();
        let json = serde_json::to_string(&plain.overlay).unwrap();
        assert!(!json.contains("\"base\""), "{json}");
        let old = r#"{"format":"poe-urdf-overlay/1","robot":"sample","note":"",
            "joints":[{"name":"j1","gain":1.0,"offset":0.0},{"name":"j2","gain":1.0,"offset":0.0},
            {"name":"j3","gain":1.0,"offset":0.0}],"tool_link":"tool"}"#;
        let ov = parse_overlay(old, "old.json").unwrap();
        let mut m = nominal.clone();
        m.base = cal.base;
        apply_overlay(&mut m, &ov).unwrap();
        assert_eq!(m.base, Se3::IDENTITY);
        // A bad base, a bad gain, another chain's joints.
        let bad = old.replace(
            r#""tool_link":"tool""#,
            r#""tool_link":"tool","base":[[1,0,0,0],[0,1,0,0],[0,0,2,0],[0,0,0,1]]"#,
        );
        let e = parse_overlay(&bad, "bad.json").unwrap_err().to_string();
        assert!(
            e.starts_with("bad.json: base: the rotation is not orthonormal"),
            "{e}"
        );
        let e = parse_overlay(&old.replacen("\"gain\":1.0", "\"gain\":0.0", 1), "bad.json")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("bad.json: joints[0].gain:"), "{e}");
        let e = parse_overlay(
            &old.replace("poe-urdf-overlay/1", "poe-urdf-overlay/9"),
            "bad.json",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("unsupported format"), "{e}");
        let other = parse_overlay(&old.replace("\"j2\"", "\"elbow\""), "o.json").unwrap();
        let e = apply_overlay(&mut m.clone(), &other)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "overlay joint 2 is \"elbow\" but the model's is \"j2\"");
    }

    #[test]
    fn export_refuses_a_model_that_is_not_a_calibration_of_the_chain() {
        let opts = UrdfOptions {
            length_unit: Some("mm".into()),
            ..Default::default()
        };
        let (nominal, chain) = parse_urdf(SAMPLE, "n.urdf", &opts).unwrap();
        let export = |m: &PoeModel, o: &ExportOptions| export_urdf(SAMPLE, &chain, m, o);
        let none = ExportOptions::default();
        // The chain is 1.45 m long: the bound is 5 % of it, 72.6 mm.
        let bound = default_max_deviation(&chain);
        assert!(
            (bound - 0.05 * chain.length()).abs() < 1e-9 && bound > 70.0,
            "{bound}"
        );
        // Names.
        let mut renamed = nominal.clone();
        renamed.joints[1].name = Some("elbow".into());
        let e = export(&renamed, &none).unwrap_err().to_string();
        assert!(
            e.starts_with("model joint 2 is \"elbow\" but the URDF chain's is \"j2\""),
            "{e}"
        );
        // Unnamed joints are matched by kind and geometry alone.
        let mut unnamed = nominal.clone();
        for j in &mut unnamed.joints {
            j.name = None;
        }
        export(&unnamed, &none).unwrap();
        // The tool 200 mm off.
        let mut far = unnamed.clone();
        far.home.trans.x += 200.0;
        let e = export(&far, &none).unwrap_err().to_string();
        assert_eq!(
            e,
            format!("the model is not a calibration of this URDF's chain (world -> tool): its tool at zero is 200.0 mm from the URDF's (bound {bound:.1} mm); wrong --tip or another robot?")
        );
        // ... which a wider bound lets through.
        let wide = ExportOptions {
            max_deviation: Some(250.0),
            ..none
        };
        export(&far, &wide).unwrap();
        // The tool turned, an axis tilted, an axis moved.
        let mut turned = unnamed.clone();
        turned.home.rot *= rpy_rotation([0.3, 0.0, 0.0]);
        let e = export(&turned, &none).unwrap_err().to_string();
        assert!(
            e.contains("its tool at zero is turned 17.2 deg from the URDF's (bound 10.0 deg)"),
            "{e}"
        );
        let mut tilted = unnamed.clone();
        let j = &mut tilted.joints[0];
        let p = j.w().cross(&j.v()) / j.w().norm_squared();
        let tilt = Unit::new_normalize(j.w().cross(&Vector3::x()));
        let w = Rotation3::from_axis_angle(&tilt, 0.5) * j.w();
        j.screw = lie::twist(&w, &-w.cross(&p));
        let e = export(&tilted, &none).unwrap_err().to_string();
        assert!(
            e.contains("joint \"j1\"'s axis is 28.6 deg from the URDF's (bound 10.0 deg)"),
            "{e}"
        );
        let mut moved = unnamed.clone();
        let j = &mut moved.joints[0];
        let w = j.w();
        j.screw = lie::twist(&w, &-w.cross(&Vector3::new(300.0, 0.0, 0.0)));
        let e = export(&moved, &none).unwrap_err().to_string();
        assert!(e.contains("joint \"j1\"'s axis passes "), "{e}");
        assert!(e.contains("mm from the URDF joint's origin"), "{e}");
        // The tip of a shorter chain: the model has as many joints but its tool is elsewhere.
        let (_, flange) = parse_urdf(
            SAMPLE,
            "n.urdf",
            &UrdfOptions {
                tip: Some("flange".into()),
                ..opts.clone()
            },
        )
        .unwrap();
        let e = export_urdf(SAMPLE, &flange, &nominal, &none)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("(world -> flange): its tool at zero is 151.7 mm"),
            "{e}"
        );
    }

    #[test]
    fn euler_angles_round_trip_at_and_near_gimbal_lock() {
        use std::f64::consts::FRAC_PI_2;
        for rpy in [
            [0.0, 0.0, 0.0],
            [0.3, -0.2, 2.9],
            [0.1, FRAC_PI_2, 0.4],
            [-0.7, -FRAC_PI_2, 1.1],
            [0.2, FRAC_PI_2 - 1e-9, -0.3],
            [3.0, -FRAC_PI_2 + 1e-7, 3.1],
        ] {
            let r = rpy_rotation(rpy);
            let back = rpy_rotation(rpy_of(&r));
            assert!(
                (back - r).amax() < 4e-16,
                "{rpy:?}: {:e}",
                (back - r).amax()
            );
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
