//! poe-calib's shared language: product-of-exponentials kinematics, the public file formats and
//! (later) the wire types of the daemon's protocol.
//!
//! Everything here is used by both the simulator (client side) and the solver (server side), so
//! that both share one implementation of forward kinematics.
#![warn(missing_docs)]

pub mod builtin;
pub mod dh;
pub mod formats;
pub mod lie;
pub mod measurement;
pub mod model;
pub mod sched;
pub mod services;
pub mod urdf;
pub mod wait;
pub mod wire;

pub use lie::{Se3, Twist};
pub use measurement::{MeasurementSet, Sample, Sigma, Target};
pub use model::{Joint, JointKind, ModelError, PoeModel, ToolTarget, MAX_JOINTS, MAX_TARGETS};
