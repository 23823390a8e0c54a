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

#[test]
fn one_robots_process_cannot_change_another_robot() {
    use poe_calib_client::{paper_dataset, ClientError, Credential};
    use poe_calib_proto::builtin;
    use poe_calib_proto::wire::{CalibrateOptions, ErrorCode};
    let srv = Served::start("credentials", &[]);
    let owner = srv.client();
    let nominal = builtin::puma560_nominal();
    let r1 = owner.register_robot("r1", &nominal).unwrap();
    r1.push(&paper_dataset(20, 1).samples).unwrap();
    r1.calibrate(&CalibrateOptions::default(), |_, _| {})
        .unwrap();

    // Another process (its own client), without r1's credential, and with one of its own.
    let other = srv.client();
    let own = other.register_robot("r2", &nominal).unwrap();
    let unauthorised = |what: &str, r: Result<(), ClientError>| match r {
        Err(ClientError::Daemon { code, message })
        | Err(ClientError::Rejected { code, message, .. }) => {
            assert_eq!(code, ErrorCode::Unauthorized, "{what}: {message}");
            assert!(
                message.contains("r1") && message.contains("nothing was changed"),
                "{what}: {message}"
            );
        }
        other => panic!("{what}: expected Unauthorized, got {other:?}"),
    };
    for (label, cred) in [
        ("no credential", Credential::NONE),
        ("r2's credential", own.credential()),
    ] {
        let h = other.robot("r1").unwrap().with_credential(cred);
        // Reads need no credential.
        assert_eq!(h.model(None).unwrap().0, 1, "{label}");
        unauthorised(label, h.push(&paper_dataset(5, 9).samples).map(|_| ()));
        unauthorised(
            label,
            h.calibrate(&CalibrateOptions::default(), |_, _| {})
                .map(|_| ()),
        );
        unauthorised(label, h.rollback(0));
        unauthorised(label, h.remove());
    }
    match other.register_robot("r1", &nominal) {
        Err(ClientError::Daemon { code, message }) => {
            assert_eq!(code, ErrorCode::Unauthorized, "{message}")
        }
        r => panic!(
            "re-registering r1 under another credential: {:?}",
            r.map(|_| ())
        ),
    }
    // Nothing of r1 changed; its owner still works, and re-registering with its credential is
    // idempotent.
    let st = r1.status().unwrap();
    assert_eq!((st.samples, st.model_version), (20, 1));
    assert_eq!(r1.history().unwrap().len(), 2);
    assert!(
        st.rejected >= 2,
        "refused batches are counted: {}",
        st.rejected
    );
    owner
        .register_robot_with("r1", &nominal, r1.credential())
        .unwrap();
    r1.rollback(0).unwrap();
    assert_eq!(r1.status().unwrap().model_version, 0);
    own.push(&paper_dataset(3, 4).samples).unwrap();
}
