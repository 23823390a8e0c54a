//! poe-calib's server side: the calibration engine, usable as a library without the daemon.
#![warn(missing_docs)]

pub mod daemon;
pub mod engine;

pub use daemon::{run, stop, DaemonConfig, DaemonError};
