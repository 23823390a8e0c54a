//! poe-calib's client side: the simulated-measurement generator (and, with the daemon, the
//! client library robot processes link).
#![warn(missing_docs)]

pub mod sim;

pub use sim::{paper_dataset, simulate, Noise, SimConfig, Simulator};
