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
