//! Shared test environment: a private temporary directory per test and a handle on the binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A per-test environment; its directory is removed when it drops.
pub struct TestEnv {
    dir: tempfile::TempDir,
}

impl TestEnv {
    /// A fresh environment; `name` prefixes the directory for debugging.
    pub fn new(name: &str) -> Self {
        TestEnv {
            dir: tempfile::Builder::new()
                .prefix(&format!("poe-calib-{name}-"))
                .tempdir()
                .expect("temp dir"),
        }
    }

    /// A path inside the environment.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.path().join(file)
    }

    /// Runs the binary with `args`.
    pub fn run(&self, args: &[&str]) -> Output {
        Command::new(env!("CARGO_BIN_EXE_poe-calib"))
            .args(args)
            .current_dir(self.dir.path())
            .env_remove("POE_CALIB_LOG")
            .env_remove("RUST_LOG")
            .output()
            .expect("spawn poe-calib")
    }

    /// Runs the binary and requires success; returns stdout.
    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(
            out.status.success(),
            "poe-calib {args:?} failed ({}):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).expect("utf-8 stdout")
    }

    /// Runs the binary and requires failure; returns stderr.
    pub fn fails(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(!out.status.success(), "poe-calib {args:?} should fail");
        String::from_utf8(out.stderr).expect("utf-8 stderr")
    }

    /// Writes a file into the environment and returns its path as a string.
    pub fn write(&self, file: &str, text: &str) -> String {
        let p = self.path(file);
        std::fs::write(&p, text).expect("write");
        p.display().to_string()
    }
}

impl TestEnv {
    /// `poe-calib simulate --truth TRUTH --poses N EXTRA.. --out FILE` in the environment;
    /// returns the file's path.
    pub fn simulate(&self, file: &str, truth: &str, poses: usize, extra: &[&str]) -> String {
        let out = self.path(file).display().to_string();
        let poses = poses.to_string();
        let mut args = vec![
            "simulate", "--truth", truth, "--poses", &poses, "--out", &out,
        ];
        args.extend_from_slice(extra);
        self.ok(&args);
        out
    }

    /// `poe-calib solve --model MODEL --data DATA --out calibrated.json --json EXTRA..`;
    /// returns the report (with `zero_pose_distance` when EXTRA has `--truth`).
    pub fn solve_json(&self, model: &str, data: &str, extra: &[&str]) -> serde_json::Value {
        let out = self.path("calibrated.json").display().to_string();
        let mut args = vec![
            "solve", "--model", model, "--data", data, "--out", &out, "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(&self.ok(&args)).expect("solve --json prints JSON")
    }
}

/// Reads a JSON file.
pub fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

use poe_calib_proto::wire::Namespace;
use std::process::{Child, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};

static NAMESPACES: AtomicUsize = AtomicUsize::new(0);

/// A unique iceoryx2 namespace for one test; its shm files and root directory are removed when
/// it drops (after every process using it is gone).
pub struct TestNs {
    /// The namespace.
    pub ns: Namespace,
}

impl TestNs {
    /// A fresh namespace `t<pid>x<n>`.
    pub fn new() -> Self {
        let n = NAMESPACES.fetch_add(1, Ordering::Relaxed);
        let ns = Namespace::new(&format!("t{}x{n}", std::process::id())).expect("namespace");
        ns.remove_leftovers();
        TestNs { ns }
    }

    /// The namespace's name, for `--namespace`.
    pub fn name(&self) -> &str {
        self.ns.name()
    }
}

impl Drop for TestNs {
    fn drop(&mut self) {
        self.ns.remove_leftovers();
    }
}

/// A `poe-calib serve` child process; killed (and reaped) when it drops.
pub struct Daemon {
    child: Option<Child>,
    ns: String,
    data_dir: PathBuf,
    log: PathBuf,
    /// The `serve` flags it was started with (a restart keeps them).
    extra: Vec<String>,
}

impl Daemon {
    /// Starts a daemon on `ns` with its data in `data_dir`; `extra` are more `serve` flags.
    pub fn start(ns: &TestNs, data_dir: &Path, extra: &[&str]) -> Daemon {
        let mut d = Daemon {
            child: None,
            ns: ns.name().to_string(),
            data_dir: data_dir.to_path_buf(),
            log: data_dir.with_extension("log"),
            extra: extra.iter().map(|s| s.to_string()).collect(),
        };
        d.spawn();
        d
    }

    fn spawn(&mut self) {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .expect("daemon log");
        let child = Command::new(env!("CARGO_BIN_EXE_poe-calib"))
            .args(["serve", "--namespace", &self.ns, "--data-dir"])
            .arg(&self.data_dir)
            .args(&self.extra)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn poe-calib serve");
        self.child = Some(child);
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("running").id()
    }

    /// `kill -9`, reaped.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then waits for the exit; returns whether it exited with status 0.
    pub fn terminate(&mut self) -> bool {
        let Some(mut c) = self.child.take() else {
            return false;
        };
        let _ = Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        loop {
            if let Ok(Some(st)) = c.try_wait() {
                return st.success();
            }
            if std::time::Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    /// A power loss: `kill -9`, then every log cut back to the length its last sync made
    /// durable, as `ledger` (the daemon's `--fault-power-loss-ledger`) noted it, since the page
    /// cache that a plain `kill -9` leaves in place is gone; then the daemon starts again.
    /// Returns the bytes cut (written, never synced).
    pub fn power_loss(&mut self, ledger: &Path) -> u64 {
        self.kill9();
        let mut durable = std::collections::HashMap::new();
        for line in std::fs::read_to_string(ledger).unwrap_or_default().lines() {
            if let Some((file, len)) = line.rsplit_once(' ') {
                durable.insert(file.to_string(), len.parse::<u64>().expect("a length"));
            }
        }
        let mut cut = 0;
        for (file, len) in durable {
            let path = self.data_dir.join(&file);
            let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
            let now = f.metadata().unwrap().len();
            if now > len {
                f.set_len(len).unwrap();
                cut += now - len;
            }
        }
        self.spawn();
        cut
    }

    /// Starts the daemon again on the same namespace, data directory and flags.
    pub fn restart(&mut self) {
        self.kill9();
        self.spawn();
    }

    /// The daemon's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The log line of the latest start's recovery (robots, samples, `cut_bytes`, ...).
    pub fn last_recovery(&self) -> String {
        let log = self.log();
        log.lines()
            .rev()
            .find(|l| l.contains("store recovered"))
            .expect("the daemon logged its recovery")
            .to_string()
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.kill9();
    }
}
