//! End-to-end tests of the `poe-calib` binary: one test binary, a module per area.

mod cli;
mod daemon;
mod hardening;
mod link;
mod util;
