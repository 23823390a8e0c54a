//! Hardening end to end: a real daemon against bad input on every channel, faults, stalls and
//! other robots' processes.

use crate::daemon::Served;
use crate::util::TestNs;
use std::process::Command;

#[test]
fn a_second_daemon_on_the_same_data_directory_is_refused() {
    let srv = Served::start("lock", &[]);
    srv.client().status().expect("the first daemon serves");
    let other = TestNs::new();
    let out = Command::new(env!("CARGO_BIN_EXE_poe-calib"))
        .args(["serve", "--namespace", other.name(), "--data-dir"])
        .arg(srv.env.path("data"))
        .output()
        .expect("spawn");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second daemon started: {err}");
    assert!(
        err.contains(&format!("in use by process {}", srv.d.pid())) && err.contains("daemon.lock"),
        "{err}"
    );
    // The first keeps serving.
    srv.client()
        .status()
        .expect("the first daemon still serves");
}
