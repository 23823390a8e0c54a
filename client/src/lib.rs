//! poe-calib's client side: the client library robot processes link to reach the daemon, and
//! the simulated-measurement generator that drives tests, the demo and load tests.
#![warn(missing_docs)]

mod client;
pub mod load;
pub mod sim;
mod watch;

pub use client::{BatchAck, Calibrated, Client, ClientError, ClientOptions, Robot, SolveProgress};
pub use poe_calib_proto::wire::Credential;
pub use sim::{paper_dataset, perturb, simulate, tilt_axis, Noise, SimConfig, Simulator};
pub use watch::Watcher;
