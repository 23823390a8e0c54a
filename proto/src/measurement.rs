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
            Target::Position { .. } => 3,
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
            robot: self.robot.clone(),
            n_joints: self.n_joints,
            sigma: self.sigma,
            samples: self.samples[..m.min(self.samples.len())].to_vec(),
        }
    }
}
