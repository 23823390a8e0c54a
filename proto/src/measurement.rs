//! Validated measurement samples: joint values and a measured tool pose or tool position.
//! Past the loaders nothing re-checks these: values are finite and rotations orthonormal.

use crate::lie::Se3;
use crate::model::MAX_JOINTS;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Default position sigma (model length unit) when none is given: the paper's noise scale.
pub const DEFAULT_SIGMA_POSITION: f64 = 1.0;
/// Default rotation sigma (rad) when none is given: the paper's noise scale.
pub const DEFAULT_SIGMA_ROTATION: f64 = 0.01;

/// Measurement standard deviations: per position component (length unit) and per rotation-vector
/// component (rad).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sigma {
    /// Standard deviation of each position component, in the model's length unit.
    pub position: f64,
    /// Standard deviation of each rotation-vector component, in rad.
    pub rotation: f64,
}

impl Default for Sigma {
    fn default() -> Self {
        Sigma {
            position: DEFAULT_SIGMA_POSITION,
            rotation: DEFAULT_SIGMA_ROTATION,
        }
    }
}

impl Sigma {
    /// Checks that both sigmas are finite and positive.
    pub fn check(&self) -> Result<(), String> {
        // Bounded away from 0 and infinity, so that the weight 1 / sigma (and its square) is a
        // finite, normal number.
        for (name, x) in [("position", self.position), ("rotation", self.rotation)] {
            if !(x.is_finite() && (SIGMA_MIN..=SIGMA_MAX).contains(&x)) {
                return Err(format!(
                    "sigma.{name} must be between {SIGMA_MIN:e} and {SIGMA_MAX:e}, got {x}"
                ));
            }
        }
        Ok(())
    }
}

/// Smallest sigma accepted (position: length unit; rotation: rad).
pub const SIGMA_MIN: f64 = 1e-9;
/// Largest sigma accepted.
pub const SIGMA_MAX: f64 = 1e9;

/// What was measured at a configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    /// The full tool pose `base_from_tool` (optical CMM, 6 rows in the solver).
    Pose(Se3),
    /// A point's position only (laser tracker, 3 rows in the solver): `position` is measured in
    /// the base frame, `point` is where the target (e.g. a retro-reflector nest) sits in the tool
    /// frame. A single point cannot reveal the tool's orientation; three non-collinear ones can.
    Position {
        /// Measured position in the base frame (length unit).
        position: Vector3<f64>,
        /// The target's coordinates in the tool frame (zero: the tool origin).
        point: Vector3<f64>,
    },
    /// A named target's position (3 rows): the target's place on the tool is not known exactly
    /// and is estimated with the model. `target` indexes [`MeasurementSet::targets`].
    Named {
        /// Measured position in the measurement frame (length unit).
        position: Vector3<f64>,
        /// Index of the target in the set's list.
        target: usize,
    },
}

impl Target {
    /// The measured position of a position-only target, `None` for a full pose.
    pub fn position(&self) -> Option<Vector3<f64>> {
        match self {
            Target::Pose(_) => None,
            Target::Position { position, .. } | Target::Named { position, .. } => Some(*position),
        }
    }
}

/// A named target of a measurement set, with the nominal offset on the tool (tool frame,
/// length unit) that seeds its estimate, when the file gives one.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetSpec {
    /// The name samples use.
    pub name: String,
    /// Where it is believed to be on the tool.
    pub nominal: Option<Vector3<f64>>,
}

/// One measurement: joint values and the measured target, with an optional own sigma.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Joint values (rad for revolute, length unit for prismatic); entries past the model's
    /// joint count are zero.
    pub q: [f64; MAX_JOINTS],
    /// The measurement.
    pub target: Target,
    /// This sample's own sigma, overriding the set's.
    pub sigma: Option<Sigma>,
}

impl Sample {
    /// Builds a sample from a joint slice (at most [`MAX_JOINTS`] values).
    pub fn new(q: &[f64], target: Target, sigma: Option<Sigma>) -> Self {
        let mut arr = [0.0; MAX_JOINTS];
        arr[..q.len()].copy_from_slice(q);
        Sample {
            q: arr,
            target,
            sigma,
        }
    }

    /// Number of residual rows this sample contributes (6 for a pose, 3 for a position).
    pub fn rows(&self) -> usize {
        match self.target {
            Target::Pose(_) => 6,
            Target::Position { .. } | Target::Named { .. } => 3,
        }
    }
}

/// A set of samples of one robot, all with the same joint count.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct MeasurementSet {
    /// The robot the samples were taken on (informational).
    pub robot: String,
    /// Joint count of every sample.
    pub n_joints: usize,
    /// The set-wide sigma, if the file gave one.
    pub sigma: Option<Sigma>,
    /// The length unit of positions and prismatic joint values, if the file stated one (the
    /// loaders convert to the model's and record it here).
    pub length_unit: Option<String>,
    /// The named targets samples refer to.
    pub targets: Vec<TargetSpec>,
    /// The samples.
    pub samples: Vec<Sample>,
}

impl MeasurementSet {
    /// Joint values of sample `i`, trimmed to the joint count.
    pub fn q(&self, i: usize) -> &[f64] {
        &self.samples[i].q[..self.n_joints]
    }

    /// The first `m` samples as a new set (for learning curves).
    pub fn prefix(&self, m: usize) -> MeasurementSet {
        MeasurementSet {
            samples: self.samples[..m.min(self.samples.len())].to_vec(),
            ..self.without_samples()
        }
    }

    /// The set's header (robot, joints, sigma, unit, targets) with no samples.
    pub fn without_samples(&self) -> MeasurementSet {
        MeasurementSet {
            robot: self.robot.clone(),
            n_joints: self.n_joints,
            sigma: self.sigma,
            length_unit: self.length_unit.clone(),
            targets: self.targets.clone(),
            samples: Vec::new(),
        }
    }

    /// Each named target's offset on the tool as `model` places it: the model's own offset for
    /// that name, else the set's nominal, else the tool origin. Calibration seeds its estimates
    /// the same way.
    pub fn target_points(&self, model: &crate::PoeModel) -> Vec<Vector3<f64>> {
        self.targets
            .iter()
            .map(|t| {
                model
                    .target_offset(&t.name)
                    .or(t.nominal)
                    .unwrap_or_else(Vector3::zeros)
            })
            .collect()
    }

    /// The point sample `i` measured, as `model` predicts it in the measurement frame (the tool
    /// origin for a pose; `points` from [`Self::target_points`]).
    pub fn predicted_point(
        &self,
        model: &crate::PoeModel,
        i: usize,
        points: &[Vector3<f64>],
    ) -> Vector3<f64> {
        let t = model.forward(self.q(i));
        match &self.samples[i].target {
            Target::Pose(_) => t.trans,
            Target::Position { point, .. } => t.transform_point(point),
            Target::Named { target, .. } => t.transform_point(&points[*target]),
        }
    }

    /// Multiplies every length (positions, pose translations, prismatic joint values, target
    /// offsets, position sigmas) by `factor`: converts the set to another length unit.
    /// `prismatic[i]` tells which joint values are lengths.
    pub fn scale_lengths(&mut self, factor: f64, prismatic: &[bool]) {
        let scale_sigma = |s: &mut Option<Sigma>| {
            if let Some(s) = s {
                s.position *= factor;
            }
        };
        scale_sigma(&mut self.sigma);
        for t in &mut self.targets {
            if let Some(p) = &mut t.nominal {
                *p *= factor;
            }
        }
        for s in &mut self.samples {
            for (q, &p) in s.q.iter_mut().zip(prismatic) {
                if p {
                    *q *= factor;
                }
            }
            match &mut s.target {
                Target::Pose(t) => t.trans *= factor,
                Target::Position { position, point } => {
                    *position *= factor;
                    *point *= factor;
                }
                Target::Named { position, .. } => *position *= factor,
            }
            scale_sigma(&mut s.sigma);
        }
    }

    /// Expresses every measurement in another frame: `frame_from_measurement` applied to each
    /// pose and position (the instrument's data moved into the robot's base frame, say).
    pub fn transform(&mut self, frame_from_measurement: &Se3) {
        for s in &mut self.samples {
            match &mut s.target {
                Target::Pose(t) => *t = frame_from_measurement.compose(t),
                Target::Position { position, .. } | Target::Named { position, .. } => {
                    *position = frame_from_measurement.transform_point(position)
                }
            }
        }
    }
}
