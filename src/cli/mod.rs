//! The command line: one module per verb, each owning its arguments and its handler.

mod bench;
mod bench_ipc;
mod builtin;
mod demo;
mod import_data;
mod link;
mod load;
mod plan;
mod remote;
mod report;
mod report_drift;
mod reproduce;
mod serve;
mod simulate;
mod solve;
mod steer;
mod urdf;
mod verify;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use poe_calib_proto::{builtin as models, formats, PoeModel};
use std::path::Path;

/// Kinematic calibration of robot arms with the product-of-exponentials (POE) model.
///
/// MODEL arguments take a poe-model/1 JSON file or a built-in name (see `poe-calib builtin`).
#[derive(Parser, Debug)]
// `--version` is the program's only at the top level: on `model`, `rollback` and `export` it
// names a model version, and one flag name has one meaning.
#[command(name = "poe-calib", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the built-in robot models, or write one as a poe-model/1 file.
    Builtin(builtin::Args),
    /// Simulate measurements of a truth model (random poses within the joint limits, noise).
    Simulate(simulate::Args),
    /// Calibrate a model against measurements and report the fit, rank and uncertainties.
    Solve(solve::Args),
    /// Reproduce an experiment of the paper (`fig4`).
    Reproduce(reproduce::Args),
    /// Benchmarks: the solver, round trips against the raw iceoryx2 floor, ingest, memory, scaling.
    Bench(bench::Args),
    /// Run the calibration daemon in a namespace until SIGINT/SIGTERM.
    Serve(serve::Args),
    /// Run the iceoryx2 Zenoh link for a namespace: robots on other hosts reach the daemon.
    Link(link::Args),
    /// Register a robot with its nominal model.
    Register(remote::RegisterArgs),
    /// Push a measurement file; exits 0 only once every sample is acknowledged durable.
    Push(remote::PushArgs),
    /// Calibrate a robot from its stored samples (shows progress) and store the new version.
    Calibrate(remote::CalibrateArgs),
    /// Print or write a robot's model (current, or a version).
    Model(remote::ModelArgs),
    /// List a robot's model versions.
    History(remote::HistoryArgs),
    /// Make an earlier model version current.
    Rollback(remote::RollbackArgs),
    /// Remove a robot with its models and samples.
    Remove(remote::RemoveArgs),
    /// Show the daemon's robots (with their health) and clients.
    Status(remote::StatusArgs),
    /// Show or change a robot's drift-watch policy (threshold, retention, automatic
    /// recalibration).
    Policy(remote::PolicyArgs),
    /// Forget a robot's fitting samples; its model versions, checks and accuracy record stay.
    ClearSamples(remote::ClearSamplesArgs),
    /// Print the daemon's events as they come: health changes, new versions, rollbacks.
    Watch(remote::WatchArgs),
    /// Import a robot description (URDF chain or DH table) as a poe-model/1 file.
    Import(urdf::ImportArgs),
    /// Convert a tracker's or CMM's CSV/TSV export into a poe-measurements/1 file.
    ImportData(import_data::Args),
    /// Write a (calibrated) model as URDF: corrected joint origins in the nominal URDF, plus an
    /// overlay of the joint gains and offsets URDF cannot hold.
    Export(urdf::ExportArgs),
    /// Write a self-contained HTML report of a calibration (residuals, parameters, correlations,
    /// rank, held-out ISO 9283 accuracy).
    Report(report::Args),
    /// Choose the configurations to measure (greedy D-optimal) and compare them with random ones.
    Plan(plan::Args),
    /// Check a daemon's data directory offline: registry checksum, each log's records; exits
    /// non-zero on damage.
    Verify(verify::Args),
    /// Run an embedded daemon with simulated robots and print their before/after accuracy.
    Demo(demo::Args),
    /// Load-test a daemon with simulated robots (processes or threads); report rates, latencies, loss.
    Load(load::Args),
    /// One robot of a `load` run (started by `load`).
    #[command(hide = true)]
    LoadRobot(load::RobotArgs),
    /// The raw iceoryx2 peer of `bench` (started by `bench`).
    #[command(hide = true)]
    BenchPeer(bench_ipc::PeerArgs),
    /// A client that floods the daemon and never reads its replies (started by `bench`).
    #[command(hide = true)]
    BenchFlood(bench_ipc::FloodArgs),
}

impl Cli {
    /// Whether the verb only prints and ends (everything but the daemon, the link, the load and
    /// benchmark drivers and their helpers, which run sockets of their own).
    pub fn ends_quietly_on_a_closed_pipe(&self) -> bool {
        !matches!(
            self.command,
            Command::Serve(_)
                | Command::Link(_)
                | Command::Demo(_)
                | Command::Load(_)
                | Command::LoadRobot(_)
                | Command::Bench(_)
                | Command::BenchPeer(_)
                | Command::BenchFlood(_)
                | Command::Watch(_)
        )
    }
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Builtin(a) => builtin::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Solve(a) => solve::run(a),
        Command::Reproduce(a) => reproduce::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Link(a) => link::run(a),
        Command::Register(a) => remote::register(a),
        Command::Push(a) => remote::push(a),
        Command::Calibrate(a) => remote::calibrate(a),
        Command::Model(a) => remote::model(a),
        Command::History(a) => remote::history(a),
        Command::Rollback(a) => remote::rollback(a),
        Command::Remove(a) => remote::remove(a),
        Command::Status(a) => remote::status(a),
        Command::Policy(a) => remote::policy(a),
        Command::ClearSamples(a) => remote::clear_samples(a),
        Command::Watch(a) => remote::watch(a),
        Command::Import(a) => urdf::import(a),
        Command::ImportData(a) => import_data::run(a),
        Command::Export(a) => urdf::export(a),
        Command::Report(a) => report::run(a),
        Command::Plan(a) => plan::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Verify(a) => verify::run(a),
        Command::Load(a) => load::run(a),
        Command::LoadRobot(a) => load::robot(a),
        Command::BenchPeer(a) => bench_ipc::peer(a),
        Command::BenchFlood(a) => bench_ipc::flood(a),
    }
}

/// Resolves a MODEL argument: an existing file (a `poe-model/1` model, a `poe-dh/1` DH table or a
/// URDF)
/// is loaded, otherwise a built-in name is looked up.
pub fn load_model(arg: &str) -> Result<PoeModel> {
    let path = Path::new(arg);
    if path.exists() {
        // A DH table (`poe-dh/1`) is converted on load; anything else is read as a model.
        let head =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        if head.contains(poe_calib_proto::dh::DH_FORMAT) {
            return Ok(poe_calib_proto::dh::load_dh(path)?);
        }
        // A URDF: its root-to-leaf chain in metres (`poe-calib import` chooses base, tip, unit).
        if head.trim_start().starts_with('<') {
            let opts = poe_calib_proto::urdf::UrdfOptions::default();
            return Ok(poe_calib_proto::urdf::load_urdf(path, &opts)?.0);
        }
        return Ok(formats::load_model(path)?);
    }
    if let Some(m) = models::builtin(arg) {
        return Ok(m);
    }
    let names: Vec<&str> = models::BUILTINS.iter().map(|(n, _)| *n).collect();
    bail!(
        "{arg}: no such file, and not a built-in model (built-ins: {})",
        names.join(", ")
    )
}

/// A spinner with `msg` on stderr when it is a terminal (hidden otherwise).
pub fn spinner(msg: &str) -> indicatif::ProgressBar {
    if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        let b = indicatif::ProgressBar::new_spinner();
        b.set_style(indicatif::ProgressStyle::with_template("{spinner} {msg}").expect("template"));
        b.set_message(msg.to_string());
        b.enable_steady_tick(std::time::Duration::from_millis(100));
        b
    } else {
        indicatif::ProgressBar::hidden()
    }
}

/// Writes `text` to `path` atomically, with the path in any error.
pub fn write_file(path: &Path, text: &str) -> Result<()> {
    formats::write_atomic(path, text).with_context(|| format!("writing {}", path.display()))
}

/// A number with four significant digits (`0.001000`, `0.01235`, `1.235`, `123.5`): a length in
/// metres keeps its precision where a fixed four decimals would print `0.0010`.
pub fn sig4(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let decimals = (3 - x.abs().log10().floor() as i32).clamp(0, 12) as usize;
    format!("{x:.decimals$}")
}

/// Prints a `--json` output: `{"format": FORMAT, ...}` with the fields of `v` (an object) in
/// the order they were written. `docs/OUTPUTS.md` documents every format and its units.
pub fn print_json(format: &str, v: &impl serde::Serialize) -> Result<()> {
    println!(
        "{}",
        serde_json::to_string_pretty(&with_format(format, v)?)?
    );
    Ok(())
}

/// [`print_json`]'s object, for outputs printed one per line.
pub fn with_format(format: &str, v: &impl serde::Serialize) -> Result<serde_json::Value> {
    let mut out = serde_json::Map::new();
    out.insert("format".into(), format.into());
    match serde_json::to_value(v)? {
        serde_json::Value::Object(o) => {
            out.extend(o.into_iter().filter(|(k, _)| k != "format"));
        }
        other => bail!("a --json output is an object, not {other}"),
    }
    Ok(serde_json::Value::Object(out))
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    #[test]
    fn numbers_keep_four_significant_digits() {
        assert_eq!(super::sig4(0.001), "0.001000");
        assert_eq!(super::sig4(0.0123456), "0.01235");
        assert_eq!(super::sig4(1.23456), "1.235");
        assert_eq!(super::sig4(123.456), "123.5");
        assert_eq!(super::sig4(98765.4), "98765");
        assert_eq!(super::sig4(-0.5), "-0.5000");
        assert_eq!(super::sig4(0.0), "0");
    }

    /// Every option of every verb has help of its own: present, and not another option's (a
    /// doc comment that slid onto the next field gives two options one text, or one none).
    #[test]
    fn every_option_of_every_verb_has_its_own_help() {
        let cli = Cli::command();
        let mut checked = 0;
        for verb in cli.get_subcommands().filter(|v| !v.is_hide_set()) {
            assert!(
                verb.get_about().is_some(),
                "{} has no about",
                verb.get_name()
            );
            let mut seen: Vec<(String, String)> = Vec::new();
            for arg in verb.get_arguments().filter(|a| !a.is_hide_set()) {
                let name = arg.get_id().to_string();
                if name == "help" {
                    continue;
                }
                let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
                assert!(
                    !help.trim().is_empty(),
                    "{} --{name} has no help",
                    verb.get_name()
                );
                if let Some((other, _)) = seen.iter().find(|(_, h)| *h == help) {
                    panic!(
                        "{} --{name} has the help of --{other}: {help:?}",
                        verb.get_name()
                    );
                }
                // A text that speaks of another option as its subject belongs to that option
                // ("--out writes ..." under --limits).
                for other in verb.get_arguments().filter_map(|a| a.get_long()) {
                    let flag = format!("--{other}");
                    assert!(
                        arg.get_long() == Some(other) || !help.starts_with(&flag),
                        "{} --{name}'s help starts with {flag}: {help:?}",
                        verb.get_name()
                    );
                }
                seen.push((name, help));
                checked += 1;
            }
        }
        assert!(checked > 150, "only {checked} options checked");
    }
}
