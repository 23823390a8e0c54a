//! The calibration engine: identification Jacobian, residuals, constrained GN/LM and diagnostics.

mod jacobian;
mod params;

pub use jacobian::ResidualKind;
