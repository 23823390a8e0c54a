//! The README's commands, run in order as a new user would type them: every ```sh block, one
//! after the other, in one fresh directory, each with `bash -euo pipefail`, the environment a
//! block exports carried into the next (as in one terminal). Two kinds of block are left out: the
//! build commands (every command `cargo ...`: `cargo test` is how this test itself runs), and the
//! tracker walk-through, which `instrument::the_readme_tracker_walkthrough_runs_as_written` runs
//! and checks. A block that starts the daemon (`poe-calib serve ... &`) gets a real daemon that
//! the test starts instead, on a namespace of its own and a fresh data directory; the README's
//! namespace is replaced by the test's.

use crate::util::{Daemon, TestEnv, TestNs};
use std::path::Path;
use std::process::Command;

/// The heading of the walk-through that `instrument.rs` runs.
const TRACKER: &str = "## From a vendor URDF and a tracker export to a corrected URDF";

/// One ```sh block: the `## ` heading it sits under and its text.
struct Block {
    heading: String,
    text: String,
}

/// Every ```sh block of `readme`, in order (fences of other languages are skipped whole, so a
/// `## ` line inside one is not taken for a heading).
fn sh_blocks(readme: &str) -> Vec<Block> {
    let mut blocks = Vec::new();
    let mut heading = String::new();
    let mut lines = readme.lines();
    while let Some(line) = lines.next() {
        if let Some(lang) = line.strip_prefix("```") {
            let mut text = String::new();
            for l in lines.by_ref() {
                if l.starts_with("```") {
                    break;
                }
                text.push_str(l);
                text.push('\n');
            }
            if lang.trim() == "sh" {
                blocks.push(Block {
                    heading: heading.clone(),
                    text,
                });
            }
        } else if line.starts_with("## ") {
            heading = line.to_string();
        }
    }
    blocks
}

/// The block's command lines (no blank lines, no comment lines).
fn commands(text: &str) -> impl Iterator<Item = &str> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
}

/// `text` with the namespace after every `--namespace ` and `POE_CALIB_NAMESPACE=` replaced by
/// `ns`.
fn with_namespace(text: &str, ns: &str) -> String {
    let mut out = text.to_string();
    for key in ["--namespace ", "POE_CALIB_NAMESPACE="] {
        let mut from = 0;
        while let Some(at) = out[from..].find(key) {
            let start = from + at + key.len();
            let end = out[start..]
                .find(|c: char| c.is_whitespace() || c == ';' || c == '&' || c == ')')
                .map_or(out.len(), |e| start + e);
            out.replace_range(start..end, ns);
            from = start + ns.len();
        }
    }
    out
}

#[test]
fn the_readme_commands_run_in_order_on_a_fresh_data_directory() {
    let env = TestEnv::new("readme");
    let ns = TestNs::new();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let path = env.for_scripts();
    // What one block exports, the next one sees: `export -p` at its end, sourced by the next.
    let exported = env.path("exported.sh");
    let mut daemon: Option<Daemon> = None;
    let (mut ran, mut skipped_tracker, mut two_commands) = (0, 0, false);

    for (n, block) in sh_blocks(&readme).iter().enumerate() {
        let n = n + 1;
        if commands(&block.text).all(|c| c.starts_with("cargo ")) {
            two_commands |= block.text.contains("cargo test --workspace");
            continue;
        }
        if block.heading == TRACKER {
            skipped_tracker += 1;
            continue;
        }
        // The daemon: started here, not by the block, so that it runs on the test's namespace
        // and data directory and is killed when the test ends, whatever happens.
        let mut script = String::new();
        for line in block.text.lines() {
            if line.trim_start().starts_with("poe-calib serve") {
                let command = line.split('#').next().unwrap().trim_end();
                assert!(
                    command.ends_with('&'),
                    "sh block {n} under {:?}: `{line}` must run the daemon in the background",
                    block.heading
                );
                if daemon.is_none() {
                    daemon = Some(Daemon::start(&ns, &env.path("data"), &[]));
                }
                script.push_str("# poe-calib serve: the test's daemon runs instead\n");
            } else {
                script.push_str(line);
                script.push('\n');
            }
        }
        let script = format!(
            "if [ -f '{e}' ]; then source '{e}'; fi\n{}\nexport -p > '{e}'\n",
            with_namespace(&script, ns.name()),
            e = exported.display()
        );
        let out = Command::new("timeout")
            .args(["120", "bash", "-euo", "pipefail", "-c", &script])
            .current_dir(env.path(""))
            .env("PATH", &path)
            .env("POE_CALIB_NAMESPACE", ns.name())
            .env("XDG_DATA_HOME", env.path("xdg"))
            .env_remove("POE_CALIB_CREDENTIAL")
            .env_remove("POE_CALIB_LOG")
            .env_remove("RUST_LOG")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "the README's sh block {n} under {:?} failed ({}):\n{}\n--- stdout\n{}\n--- stderr\n{}{}",
            block.heading,
            out.status,
            block.text,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
            daemon
                .as_ref()
                .map(|d| format!("\n--- daemon log\n{}", d.log()))
                .unwrap_or_default()
        );
        ran += 1;
    }

    assert!(two_commands, "the README shows `cargo test --workspace`");
    assert_eq!(skipped_tracker, 1, "the tracker walk-through ({TRACKER})");
    eprintln!("ran {ran} README blocks");
    assert!(ran >= 3, "only {ran} blocks ran");
    assert!(daemon.is_some(), "no README block starts the daemon");
    // The daemon blocks did what they say: a robot registered, calibrated and checked.
    let status: serde_json::Value =
        serde_json::from_str(&env.ok(&["status", "--namespace", ns.name(), "--json"])).unwrap();
    let robots = status["robots"].as_array().unwrap();
    assert!(!robots.is_empty(), "{status}");
    for r in robots {
        assert!(r["samples"].as_u64().unwrap() > 0, "{r}");
        assert!(r["model_version"].as_u64().unwrap() >= 1, "{r}");
        assert!(r["health"]["checks"].as_u64().unwrap() >= 1, "{r}");
    }
}
