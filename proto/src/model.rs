//! The product-of-exponentials robot model and its forward kinematics.
//! Owns the validated in-memory model that simulator, solver and daemon share.
//!
//! `f(x) = e^[A1](x1 + o1) ... e^[An](xn + on) M` (paper eq. 3.2, with optional joint offsets
//! `o_i`), every screw `A_i = (w_i, v_i)` in the base frame. `|w_i|` is not normalised: it is
//! the joint's gain.

use crate::lie::{self, Se3, Twist};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Most joints a model may have; fixed so that wire records have a fixed size.
pub const MAX_JOINTS: usize = 16;

/// Largest joint travel accepted, in rad for rotating joints: a thousand turns is already
/// absurd, and beyond ~1e150 the exponentials overflow.
pub const MAX_ROTATION_LIMIT: f64 = 2000.0 * std::f64::consts::PI;
/// Largest joint travel accepted for prismatic joints (length unit).
pub const MAX_TRANSLATION_LIMIT: f64 = 1e9;
/// Largest joint gain `|w|` accepted.
pub const MAX_GAIN: f64 = 1e3;
/// Largest `|v|` of a screw and length of the home translation accepted (length unit): with the
/// limits' bounds, forward kinematics stays finite for every configuration within the limits.
pub const MAX_LENGTH: f64 = 1e9;

/// Tolerance on the revolute constraint: `|w . v| <= REVOLUTE_TOLERANCE * |w| * max(|v|, 1)`.
/// Within it a loaded screw is projected onto the constraint exactly; beyond it loading fails.
pub const REVOLUTE_TOLERANCE: f64 = 1e-6;

/// What a joint's screw may be.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointKind {
    /// Pure rotation: `w != 0` and `w . v = 0` (5 free parameters).
    Revolute,
    /// Pure translation: `w = 0`, `v` the direction of motion times the gain (3 free parameters).
    Prismatic,
    /// A general screw `(w, v)` with pitch `w . v / |w|^2` (6 free parameters).
    Helical,
}

/// One joint: its kind, its screw in the base frame, an additive offset, its travel limits and
/// optionally its name (the URDF's, so that reports and exports speak of `shoulder_pan_joint`).
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    /// The constraint class of the screw.
    pub kind: JointKind,
    /// The screw `(w, v)` in the base frame, at the model's length unit.
    pub screw: Twist,
    /// Joint zero offset added to the commanded value (rad or length unit). Usually 0: with every
    /// screw and `M` free, offsets are redundant (absorbed by the screws).
    pub offset: f64,
    /// Travel limits `[lo, hi]` (rad or length unit); the simulator samples within them.
    pub limits: [f64; 2],
    /// The joint's name in the robot's own description, if it has one.
    pub name: Option<String>,
}

impl Joint {
    /// A revolute joint with unit gain about `axis` through `point`: `v = -w x q`.
    pub fn revolute(axis: Vector3<f64>, point: Vector3<f64>) -> Self {
        let w = axis;
        let v = -w.cross(&point);
        Joint {
            kind: JointKind::Revolute,
            screw: lie::twist(&w, &v),
            offset: 0.0,
            limits: [-std::f64::consts::PI, std::f64::consts::PI],
            name: None,
        }
    }

    /// A revolute joint from raw screw coordinates.
    pub fn revolute_screw(w: [f64; 3], v: [f64; 3]) -> Self {
        Joint {
            kind: JointKind::Revolute,
            screw: lie::twist(&Vector3::from(w), &Vector3::from(v)),
            offset: 0.0,
            limits: [-std::f64::consts::PI, std::f64::consts::PI],
            name: None,
        }
    }

    /// A prismatic joint moving along `v` (its norm is the gain) within `limits`.
    pub fn prismatic(v: [f64; 3], limits: [f64; 2]) -> Self {
        Joint {
            kind: JointKind::Prismatic,
            screw: lie::twist(&Vector3::zeros(), &Vector3::from(v)),
            offset: 0.0,
            limits,
            name: None,
        }
    }

    /// Angular part `w`.
    pub fn w(&self) -> Vector3<f64> {
        lie::angular(&self.screw)
    }

    /// Linear part `v`.
    pub fn v(&self) -> Vector3<f64> {
        lie::linear(&self.screw)
    }

    /// The joint's gain: `|w|` (`|v|` for a prismatic joint), 1 for a unit screw.
    pub fn gain(&self) -> f64 {
        match self.kind {
            JointKind::Prismatic => self.v().norm(),
            _ => self.w().norm(),
        }
    }

    /// Scales the screw to `gain`, keeping its axis (line and pitch): the whole screw is scaled,
    /// as `v = -w x q` scales with `w`.
    pub fn set_gain(&mut self, gain: f64) {
        let g = self.gain();
        if g > 0.0 && gain.is_finite() {
            self.screw *= gain / g;
        }
    }

    /// Re-imposes the kind's constraint exactly: revolute `v <- v - (w.v / w.w) w`, prismatic
    /// `w <- 0`. Called after every solver step (paper eq. 3.21, linearised).
    pub fn project(&mut self) {
        match self.kind {
            JointKind::Revolute => {
                let w = self.w();
                let ww = w.norm_squared();
                if ww > 0.0 {
                    let v = self.v() - w * (w.dot(&self.v()) / ww);
                    self.screw = lie::twist(&w, &v);
                }
            }
            JointKind::Prismatic => {
                let v = self.v();
                self.screw = lie::twist(&Vector3::zeros(), &v);
            }
            JointKind::Helical => {}
        }
    }

    /// Checks the kind's constraint; returns a description of the violation.
    pub fn check(&self) -> Result<(), String> {
        if !self.screw.iter().all(|x| x.is_finite()) {
            return Err("screw has a non-finite component".into());
        }
        if !self.offset.is_finite() {
            return Err("offset is not finite".into());
        }
        let [lo, hi] = self.limits;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!(
                "limits [{lo}, {hi}] are not a finite interval lo < hi"
            ));
        }
        let bound = match self.kind {
            JointKind::Prismatic => MAX_TRANSLATION_LIMIT,
            _ => MAX_ROTATION_LIMIT,
        };
        if lo.abs() > bound || hi.abs() > bound {
            return Err(format!("limits [{lo}, {hi}] exceed +-{bound:e}"));
        }
        let (w, v) = (self.w(), self.v());
        // Bounded so that forward kinematics stays finite everywhere within the limits.
        if w.norm() > MAX_GAIN || v.norm() > MAX_LENGTH || self.offset.abs() > bound {
            return Err(format!(
                "|w| = {:e}, |v| = {:e} or offset {:e} out of range (|w| <= {MAX_GAIN:e}, |v| <= {MAX_LENGTH:e}, |offset| <= {bound:e})",
                w.norm(),
                v.norm(),
                self.offset
            ));
        }
        match self.kind {
            JointKind::Revolute => {
                if w.norm() < 1e-9 {
                    return Err("revolute joint has w = 0 (no rotation axis)".into());
                }
                let dot = w.dot(&v);
                if dot.abs() > REVOLUTE_TOLERANCE * w.norm() * v.norm().max(1.0) {
                    return Err(format!(
                        "revolute joint violates w . v = 0 (w . v = {dot:e}); use kind \"helical\" for a screw with pitch"
                    ));
                }
            }
            JointKind::Prismatic => {
                if w.norm() != 0.0 {
                    return Err(format!(
                        "prismatic joint must have w = 0, got |w| = {:e}",
                        w.norm()
                    ));
                }
                if v.norm() < 1e-12 {
                    return Err("prismatic joint has v = 0 (no direction of motion)".into());
                }
            }
            JointKind::Helical => {
                if w.norm() < 1e-9 {
                    return Err("helical joint has w = 0; use kind \"prismatic\"".into());
                }
            }
        }
        Ok(())
    }
}

/// Errors that make a model unusable.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ModelError {
    /// Zero joints or more than [`MAX_JOINTS`].
    #[error("model has {0} joints; between 1 and {MAX_JOINTS} are supported")]
    JointCount(usize),
    /// A joint's screw breaks its kind's constraint.
    #[error("joints[{index}]: {message}")]
    Joint {
        /// Index of the joint.
        index: usize,
        /// What is wrong.
        message: String,
    },
    /// The home pose is not a rigid transform.
    #[error("home: {0}")]
    Home(String),
    /// The base pose is not a rigid transform.
    #[error("base: {0}")]
    Base(String),
    /// The named targets are invalid.
    #[error("targets: {0}")]
    Targets(String),
}

/// A named measurement target on the tool (a laser tracker's SMR nest, a marker), at `offset` in
/// the tool frame. Calibration can estimate the offset of a target whose place is not known.
#[derive(Clone, Debug, PartialEq)]
pub struct ToolTarget {
    /// The name samples refer to it by (`"smr1"`).
    pub name: String,
    /// Its coordinates in the tool frame (length unit).
    pub offset: Vector3<f64>,
}

/// Most named targets a measurement set or model may have.
pub const MAX_TARGETS: usize = 8;

/// A robot's POE model: joints and the tool pose at zero, `M = base_from_tool(0)`, optionally
/// placed in a measurement frame by `base`:
/// `measurement_from_tool(q) = base e^[A1](q1+o1) ... e^[An](qn+on) M`.
/// The screws and `M` are always in the robot's own base frame; `base` is where that frame
/// stands in the instrument's (identity when the data are taken in the robot's base frame).
#[derive(Clone, Debug, PartialEq)]
pub struct PoeModel {
    /// Human-readable robot or model name.
    pub name: String,
    /// The length unit of every translation (`"mm"` by convention).
    pub length_unit: String,
    /// The joints, base to tip.
    pub joints: Vec<Joint>,
    /// `M`: the tool pose at zero joint values.
    pub home: Se3,
    /// The robot base in the measurement frame (`measurement_from_base`), identity by default.
    pub base: Se3,
    /// Named targets on the tool, with their offsets in the tool frame.
    pub targets: Vec<ToolTarget>,
}

impl PoeModel {
    /// Builds and validates a model.
    pub fn new(
        name: impl Into<String>,
        length_unit: impl Into<String>,
        joints: Vec<Joint>,
        home: Se3,
    ) -> Result<Self, ModelError> {
        let m = PoeModel {
            name: name.into(),
            length_unit: length_unit.into(),
            joints,
            home,
            base: Se3::IDENTITY,
            targets: Vec::new(),
        };
        m.validate()?;
        Ok(m)
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Checks joint count, every joint's constraint, and that `M` is rigid.
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.joints.is_empty() || self.joints.len() > MAX_JOINTS {
            return Err(ModelError::JointCount(self.joints.len()));
        }
        for (index, j) in self.joints.iter().enumerate() {
            j.check()
                .map_err(|message| ModelError::Joint { index, message })?;
        }
        if !(self.home.rot.iter().chain(self.home.trans.iter())).all(|x| x.is_finite()) {
            return Err(ModelError::Home("non-finite entry".into()));
        }
        if self.home.trans.norm() > MAX_LENGTH {
            return Err(ModelError::Home(format!(
                "translation of length {:e} exceeds {MAX_LENGTH:e}",
                self.home.trans.norm()
            )));
        }
        let e = Se3::orthonormality_error(&self.home.rot);
        if e > 1e-6 || self.home.rot.determinant() < 0.0 {
            return Err(ModelError::Home(format!(
                "rotation is not orthonormal with det +1 (|R^T R - I| = {e:e})"
            )));
        }
        let b = &self.base;
        let e = Se3::orthonormality_error(&b.rot);
        if !(b.rot.iter().chain(b.trans.iter())).all(|x| x.is_finite())
            || b.trans.norm() > MAX_LENGTH
            || e > 1e-6
            || b.rot.determinant() < 0.0
        {
            return Err(ModelError::Base(format!(
                "not a rigid transform within range (|R^T R - I| = {e:e}, |t| = {:e})",
                b.trans.norm()
            )));
        }
        if self.targets.len() > MAX_TARGETS {
            return Err(ModelError::Targets(format!(
                "{} targets; at most {MAX_TARGETS} are supported",
                self.targets.len()
            )));
        }
        for (i, t) in self.targets.iter().enumerate() {
            if !t
                .offset
                .iter()
                .all(|x| x.is_finite() && x.abs() <= MAX_LENGTH)
            {
                return Err(ModelError::Targets(format!(
                    "targets[{i}] ({:?}): offset out of range",
                    t.name
                )));
            }
            if self.targets[..i].iter().any(|o| o.name == t.name) {
                return Err(ModelError::Targets(format!(
                    "targets[{i}]: the name {:?} appears twice",
                    t.name
                )));
            }
        }
        Ok(())
    }

    /// Projects every joint onto its constraint (see [`Joint::project`]).
    pub fn project(&mut self) {
        for j in &mut self.joints {
            j.project();
        }
    }

    /// Forward kinematics in the measurement frame,
    /// `measurement_from_tool(q) = base e^[A1](q1+o1) ... e^[An](qn+on) M`
    /// (`base` is the identity unless the model was placed in an instrument's frame).
    ///
    /// # Panics
    /// If `q` is shorter than the number of joints.
    pub fn forward(&self, q: &[f64]) -> Se3 {
        self.base.compose(&self.forward_robot(q))
    }

    /// Forward kinematics in the robot's own base frame,
    /// `base_from_tool(q) = e^[A1](q1+o1) ... e^[An](qn+on) M`.
    ///
    /// # Panics
    /// If `q` is shorter than the number of joints.
    pub fn forward_robot(&self, q: &[f64]) -> Se3 {
        assert!(q.len() >= self.joints.len(), "q has too few joint values");
        let mut tf = Se3::IDENTITY;
        for (j, &x) in self.joints.iter().zip(q) {
            tf = tf.compose(&lie::se3_exp(&(j.screw * (x + j.offset))));
        }
        tf.compose(&self.home)
    }

    /// The offset in the tool frame of the target named `name`, if the model has it.
    pub fn target_offset(&self, name: &str) -> Option<Vector3<f64>> {
        self.targets
            .iter()
            .find(|t| t.name == name)
            .map(|t| t.offset)
    }

    /// The joints' names, `joint1..jointN` where a joint has none.
    pub fn joint_label(&self, i: usize) -> String {
        self.joints[i]
            .name
            .clone()
            .unwrap_or_else(|| format!("joint{}", i + 1))
    }

    /// `Gamma = log(M)`, the paper's exponential coordinates of the home pose.
    pub fn home_twist(&self) -> Twist {
        lie::se3_log(&self.home)
    }

    /// The paper's zero-pose distance (eq. 4.2) between this model and another.
    pub fn zero_pose_distance(&self, other: &PoeModel) -> f64 {
        let zeros = [0.0; MAX_JOINTS];
        lie::pose_distance(&other.forward(&zeros), &self.forward(&zeros))
    }

    /// `true` when every number in the model is finite.
    pub fn is_finite(&self) -> bool {
        self.targets
            .iter()
            .all(|t| t.offset.iter().all(|x| x.is_finite()))
            && self.is_finite_robot()
    }

    fn is_finite_robot(&self) -> bool {
        self.joints
            .iter()
            .all(|j| j.screw.iter().all(|x| x.is_finite()) && j.offset.is_finite())
            && self.home.rot.iter().all(|x| x.is_finite())
            && self.home.trans.iter().all(|x| x.is_finite())
    }
}
