//! The calibration engine: identification Jacobian, residuals, constrained GN/LM and diagnostics.
//! A library module: the CLI calls it directly and the daemon runs it on worker threads.
//!
//! ```
//! use poe_calib_proto::builtin;
//! use poe_calib_client::{simulate, Noise, SimConfig};
//! use poe_calib_server::engine::{calibrate, SolveOptions, Termination};
//!
//! let truth = builtin::puma560_actual();
//! let data = simulate(&truth, &SimConfig { poses: 20, noise: Noise::None, ..Default::default() });
//! let cal = calibrate(&builtin::puma560_nominal(), &data, &SolveOptions::default()).unwrap();
//! assert_eq!(cal.report.termination, Termination::Converged);
//! assert!(cal.model.zero_pose_distance(&truth) < 1e-9);
//! ```

// Numeric kernels index several arrays in step; iterator chains would hide that.
#![allow(clippy::needless_range_loop)]

mod batch;
mod jacobian;
mod linalg;
mod params;
mod plan;
mod report;
mod solve;
#[cfg(test)]
mod tests;

pub use jacobian::ResidualKind;
pub use plan::{plan, Plan, PlanOptions};
pub use report::{
    ErrorStats, Identifiability, IterationRecord, Method, Outlier, ParameterEstimate, ProblemSize,
    SolveReport, Termination, Validation, VarianceFactors, WeightsUsed,
};
pub use solve::{
    calibrate, calibrate_with_progress, error_stats, validate, Calibration, SolveError,
    SolveOptions,
};
