//! Robots on another host, through `poe-calib link` (the iceoryx2 Zenoh link), on one machine:
//! two Linux network namespaces joined by a veth pair play the daemon's host and a robot's host,
//! each with its own iceoryx2 namespace. Traffic stays on the veth. Where network namespaces
//! cannot be made (no `ip`, not root, no CAP_NET_ADMIN), the tests say they skipped, except under
//! CI, where they fail; scripts/link-netns.sh runs the same scenario by hand.

use crate::util::TestEnv;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_poe-calib");

/// Skips a test that this machine cannot run (a tool or a privilege is missing), saying why on
/// stderr. Under CI (`CI` set and not empty; `.ci/run` sets it and installs the tools) it fails
/// the test instead: a CI run that passes by skipping would hide exactly the missing tool.
pub(crate) fn skip_or_fail_under_ci(why: &str) {
    match std::env::var("CI") {
        Ok(v) if !v.is_empty() => {
            panic!("{why}; CI={v:?} is set, and under CI a test must not skip")
        }
        _ => eprintln!("skipped: {why}"),
    }
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Two hosts: `a` (the daemon's) and `b` (a robot's), a veth between them, a daemon and a link
/// on `a`, a link on `b`. Everything is torn down on drop.
struct Lab {
    env: TestEnv,
    a: String,
    b: String,
    veth_b: String,
    addr_a: String,
    ns_a: String,
    ns_b: String,
    children: Vec<Child>,
}

impl Lab {
    /// `None` (and a note on stderr) where network namespaces cannot be made here.
    fn start(tag: &str) -> Option<Lab> {
        Self::start_with(tag, &[])
    }

    /// As [`Lab::start`], with `link_args` added to both links' command lines.
    fn start_with(tag: &str, link_args: &[&str]) -> Option<Lab> {
        let id = std::process::id() % 100_000;
        let (a, b) = (format!("poe{tag}{id}a"), format!("poe{tag}{id}b"));
        if !ip(&["netns", "add", &a]) {
            // Catches: CI passing the link tests without running them (no iproute2 installed,
            // or a runner without the privilege), which the old unconditional skip allowed.
            skip_or_fail_under_ci(
                "cannot create network namespaces here (needs `ip` from Debian's iproute2, and \
                 root or CAP_NET_ADMIN); scripts/link-netns.sh runs this scenario by hand",
            );
            return None;
        }
        assert!(ip(&["netns", "add", &b]));
        let (va, vb) = (format!("pv{tag}{id}a"), format!("pv{tag}{id}b"));
        // A /30 of its own per test process, so parallel tests never share addresses.
        let net = format!("10.{}.{}", 100 + (id % 100), (id / 100) % 250);
        let (addr_a, addr_b) = (format!("{net}.1"), format!("{net}.2"));
        assert!(ip(&[
            "link", "add", &va, "type", "veth", "peer", "name", &vb
        ]));
        assert!(ip(&["link", "set", &va, "netns", &a]));
        assert!(ip(&["link", "set", &vb, "netns", &b]));
        assert!(ip(&[
            "-n",
            &a,
            "addr",
            "add",
            &format!("{addr_a}/24"),
            "dev",
            &va
        ]));
        assert!(ip(&[
            "-n",
            &b,
            "addr",
            "add",
            &format!("{addr_b}/24"),
            "dev",
            &vb
        ]));
        for (n, v) in [(&a, &va), (&b, &vb)] {
            assert!(ip(&["-n", n, "link", "set", "lo", "up"]));
            assert!(ip(&["-n", n, "link", "set", v, "up"]));
        }
        let env = TestEnv::new(&format!("link-{tag}"));
        let mut lab = Lab {
            ns_a: format!("lk{tag}{id}a"),
            ns_b: format!("lk{tag}{id}b"),
            env,
            a,
            b,
            veth_b: vb,
            addr_a,
            children: Vec::new(),
        };
        let data = lab.env.path("data").display().to_string();
        let (na, nb) = (lab.ns_a.clone(), lab.ns_b.clone());
        let (ha, hb) = (lab.a.clone(), lab.b.clone());
        lab.spawn(
            &ha,
            &["serve", "--namespace", &na, "--data-dir", &data],
            "serve.log",
        );
        let listen = format!("tcp/{}:7447", lab.addr_a);
        let link_a = [
            &["link", "--namespace", &na, "--listen", &listen][..],
            link_args,
        ]
        .concat();
        lab.spawn(&ha, &link_a, "link-a.log");
        let link_b = [
            &["link", "--namespace", &nb, "--connect", &listen][..],
            link_args,
        ]
        .concat();
        lab.spawn(&hb, &link_b, "link-b.log");
        Some(lab)
    }

    fn cmd(&self, host: &str, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", host, BIN])
            .args(args)
            .env("POE_CALIB_RUNTIME_DIR", self.env.path("runtime"))
            .env_remove("RUST_LOG")
            .current_dir(self.env.path(""));
        c
    }

    fn spawn(&mut self, host: &str, args: &[&str], log: &str) {
        let f = std::fs::File::create(self.env.path(log)).unwrap();
        let child = self
            .cmd(host, args)
            .stdout(Stdio::null())
            .stderr(f)
            .spawn()
            .expect("spawn");
        self.children.push(child);
    }

    /// Runs a verb on host `b` (the robot's) and requires success; returns stdout.
    fn on_b(&self, args: &[&str]) -> String {
        let mut a = args.to_vec();
        a.splice(1..1, ["--namespace", self.ns_b.as_str()]);
        let out = self.cmd(&self.b, &a).output().unwrap();
        assert!(
            out.status.success(),
            "{args:?} on the robot's host failed: {}\nlink logs: {}",
            String::from_utf8_lossy(&out.stderr),
            self.logs()
        );
        String::from_utf8(out.stdout).unwrap()
    }

    /// `status --json` on host `a`, the daemon's own view.
    fn status_a(&self) -> serde_json::Value {
        let out = self
            .cmd(&self.a, &["status", "--namespace", &self.ns_a, "--json"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    }

    /// Waits until the robot's host sees the daemon through the links.
    fn wait_linked(&self) {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let out = self
                .cmd(&self.b, &["status", "--namespace", &self.ns_b])
                .output()
                .unwrap();
            if out.status.success() {
                return;
            }
            assert!(Instant::now() < deadline, "never linked: {}", self.logs());
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Sends SIGINT to `child` and requires it to exit 0 within 10 s.
    fn stop(&self, mut child: Child) {
        // SAFETY: kill only reads its arguments; the pid is our own child's, not yet reaped.
        assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(st) = child.try_wait().unwrap() {
                assert!(st.success(), "stopped with {st}\n{}", self.logs());
                return;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                panic!("did not stop on SIGINT\n{}", self.logs());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn logs(&self) -> String {
        ["serve.log", "link-a.log", "link-b.log"]
            .iter()
            .map(|f| {
                let t = std::fs::read_to_string(self.env.path(f)).unwrap_or_default();
                format!("--- {f}\n{}", &t[t.len().saturating_sub(2000)..])
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        ip(&["netns", "del", &self.a]);
        ip(&["netns", "del", &self.b]);
        for ns in [&self.ns_a, &self.ns_b] {
            let prefix = format!("poe_{ns}.");
            if let Ok(rd) = std::fs::read_dir("/dev/shm") {
                for e in rd.flatten() {
                    if e.file_name().to_string_lossy().starts_with(&prefix) {
                        let _ = std::fs::remove_file(e.path());
                    }
                }
            }
        }
    }
}

impl Lab {
    /// Registers robot `arm` (the nominal Puma) from the robot's host; returns its credential.
    fn register_arm(&self) -> String {
        let reg = self.on_b(&[
            "register",
            "--robot",
            "arm",
            "--model",
            "puma560-nominal",
            "--json",
        ]);
        let v: serde_json::Value = serde_json::from_str(&reg).unwrap();
        v["credential"].as_str().unwrap().to_string()
    }
}

#[test]
fn a_robot_on_another_host_registers_pushes_calibrates_and_reads_back() {
    let Some(lab) = Lab::start("e") else { return };
    lab.wait_linked();
    let data = lab
        .env
        .simulate("d.json", "puma560-actual", 40, &["--seed", "7"]);
    // A new client on the robot's host is welcomed without waiting for the client's 5 s resend
    // (its first Hello can come before the links have mirrored its services).
    let t = Instant::now();
    let cred = lab.register_arm();
    assert!(
        t.elapsed() < Duration::from_millis(2500),
        "a remote register took {:?}\n{}",
        t.elapsed(),
        lab.logs()
    );
    let pushed: serde_json::Value = serde_json::from_str(&lab.on_b(&[
        "push",
        "--robot",
        "arm",
        "--credential",
        &cred,
        "--data",
        &data,
        "--json",
    ]))
    .unwrap();
    assert_eq!(pushed["total"], 40, "{pushed}");
    let cal = lab.env.path("cal.json").display().to_string();
    let report: serde_json::Value = serde_json::from_str(&lab.on_b(&[
        "calibrate",
        "--robot",
        "arm",
        "--credential",
        &cred,
        "--out",
        &cal,
        "--json",
    ]))
    .unwrap();
    assert_eq!(report["version"], 1, "{report}");
    // Read back from the remote side: the same model the daemon keeps.
    let back = lab.env.path("back.json").display().to_string();
    lab.on_b(&["model", "--robot", "arm", "--out", &back]);
    let (c, b) = (
        poe_calib_proto::formats::load_model(std::path::Path::new(&cal)).unwrap(),
        poe_calib_proto::formats::load_model(std::path::Path::new(&back)).unwrap(),
    );
    assert_eq!(
        poe_calib_proto::formats::model_to_json(&c),
        poe_calib_proto::formats::model_to_json(&b)
    );
    assert!(c.zero_pose_distance(&poe_calib_proto::builtin::puma560_actual()) < 2.0);
    let st = lab.status_a();
    assert_eq!(st["robots"][0]["samples"], 40, "{st}");
    assert_eq!(st["robots"][0]["model_version"], 1, "{st}");
    // SIGINT stops a link cleanly (an interrupted wait is no error).
    let mut lab = lab;
    let link_b = lab.children.pop().unwrap();
    lab.stop(link_b);
}

#[test]
fn a_link_that_drops_during_a_push_loses_nothing_acknowledged() {
    // With the settings docs/LINK.md gives for flaky networks.
    let zenoh = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/link-flaky-network.json5");
    let Some(lab) = Lab::start_with("d", &["--zenoh-config", zenoh]) else {
        return;
    };
    lab.wait_linked();
    let cred = lab.register_arm();
    // Four files pushed back to back while the veth goes down for 2 s and comes back.
    let files: Vec<String> = (0..4)
        .map(|k| {
            let seed = (10 + k).to_string();
            lab.env.simulate(
                &format!("d{k}.json"),
                "puma560-actual",
                1500,
                &["--seed", &seed],
            )
        })
        .collect();
    let pusher = {
        let ns_b = lab.ns_b.clone();
        let cmds: Vec<Command> = files
            .iter()
            .map(|f| {
                let mut c = lab.cmd(
                    &lab.b,
                    &[
                        "push",
                        "--namespace",
                        &ns_b,
                        "--robot",
                        "arm",
                        "--credential",
                        &cred,
                        "--data",
                        f,
                        "--json",
                    ],
                );
                // Room for a loaded machine: the timing asserted is the one below.
                c.env("POE_CALIB_TIMEOUT", "60")
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped());
                c
            })
            .collect();
        std::thread::spawn(move || {
            cmds.into_iter()
                .map(|mut c| c.output().unwrap())
                .collect::<Vec<_>>()
        })
    };
    std::thread::sleep(Duration::from_millis(300));
    assert!(ip(&["-n", &lab.b, "link", "set", &lab.veth_b, "down"]));
    std::thread::sleep(Duration::from_secs(2));
    // The pushes must still be waiting for acknowledgements: the outage hit them.
    assert!(!pusher.is_finished(), "the pushes ended before the outage");
    assert!(ip(&["-n", &lab.b, "link", "set", &lab.veth_b, "up"]));
    let back_up = Instant::now();
    let outs = pusher.join().unwrap();
    let recovered = back_up.elapsed();
    eprintln!(
        "pushes completed {:.1} s after the link came back",
        recovered.as_secs_f64()
    );
    let mut acknowledged = 0u64;
    for o in &outs {
        assert!(
            o.status.success(),
            "a push failed across the outage: {}\n{}",
            String::from_utf8_lossy(&o.stderr),
            lab.logs()
        );
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        acknowledged += v["pushed"].as_u64().unwrap();
    }
    assert_eq!(acknowledged, 6_000);
    // The session outlives a 2 s outage (the file's lease is 30 s), the pushes' resends go
    // out within a second of it, and each later push's new client is welcomed at once.
    assert!(
        recovered < Duration::from_secs(3),
        "the pushes took {recovered:?} after the link came back\n{}",
        lab.logs()
    );
    // Every acknowledged sample is stored exactly once (retransmissions deduplicated).
    let st = lab.status_a();
    assert_eq!(st["robots"][0]["samples"], 6_000, "{st}");
}

/// The ids of the clients whose per-client services namespace `ns` holds, read from the
/// services' static files (which name the service).
fn client_ids(lab: &Lab, ns: &str) -> std::collections::BTreeSet<String> {
    let prefix = b"poe-calib/v1/client/";
    let mut ids = std::collections::BTreeSet::new();
    let Ok(dir) = std::fs::read_dir(lab.env.path("runtime").join(ns).join("services")) else {
        return ids;
    };
    for e in dir.flatten() {
        let bytes = std::fs::read(e.path()).unwrap_or_default();
        if let Some(at) = bytes.windows(prefix.len()).position(|w| w == prefix) {
            let id = &bytes[at + prefix.len()..(at + prefix.len() + 16).min(bytes.len())];
            ids.insert(String::from_utf8_lossy(id).into_owned());
        }
    }
    ids
}

#[test]
fn only_remote_clients_services_cross_the_link() {
    let Some(lab) = Lab::start("l") else { return };
    lab.wait_linked();
    // Robots streaming to the daemon on its own host: their clients' services stay there.
    let before_b = client_ids(&lab, &lab.ns_b);
    let before_a = client_ids(&lab, &lab.ns_a);
    // Killed if the test fails first, so that it leaves nothing behind in /dev/shm.
    struct KillOnDrop(Child);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut load = KillOnDrop(
        lab.cmd(
            &lab.a,
            &[
                "load",
                "--namespace",
                &lab.ns_a,
                "--robots",
                "2",
                "--duration",
                "3",
            ],
        )
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap(),
    );
    let mut local = std::collections::BTreeSet::new();
    while load.0.try_wait().unwrap().is_none() {
        local.extend(client_ids(&lab, &lab.ns_a).difference(&before_a).cloned());
        let copied: Vec<_> = client_ids(&lab, &lab.ns_b)
            .difference(&before_b)
            .cloned()
            .collect();
        assert!(
            copied.is_empty(),
            "local clients' services were copied to the robot's host: {copied:?}\n{}",
            lab.logs()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(load.0.wait().unwrap().success());
    assert!(
        local.len() >= 2,
        "the load's clients never appeared: {local:?}"
    );
    // A client on the robot's host is carried to the daemon, and answered.
    lab.register_arm();
}
