//! `poe-calib serve`: run the calibration daemon in a namespace until SIGINT/SIGTERM.

use anyhow::{Context, Result};
use poe_calib_proto::wire::Namespace;
use poe_calib_server::{run as run_daemon, DaemonConfig};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// Arguments of `serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Namespace (iceoryx2 prefix and root path); default $POE_CALIB_NAMESPACE, else "default".
    #[arg(long)]
    namespace: Option<String>,
    /// Data directory; default $XDG_DATA_HOME/poe-calib/NS, else ~/.local/share/poe-calib/NS.
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Most stored samples per robot (a batch that would pass it is rejected whole).
    #[arg(long, default_value_t = 1_000_000)]
    max_samples: usize,
    /// Most model versions kept per robot.
    #[arg(long, default_value_t = 100)]
    max_versions: usize,
    /// Solver threads (default: one per core).
    #[arg(long)]
    solver_threads: Option<usize>,
    /// Control requests a client may send per second (bursts of a tenth); past it they are
    /// dropped and the client is told.
    #[arg(long, default_value_t = 50_000.0)]
    max_requests_per_second: f64,
    /// Fault injection for tests: while FILE exists, journal writes fail as on a full disk.
    #[arg(long, value_name = "FILE", hide = true)]
    fault_disk_full_file: Option<PathBuf>,
    /// Fault injection for tests: note every log's durable length in FILE (power-loss tests).
    #[arg(long, value_name = "FILE", hide = true)]
    fault_power_loss_ledger: Option<PathBuf>,
}

/// The namespace of a verb's `--namespace`.
pub fn namespace(arg: &Option<String>) -> Result<Namespace> {
    Namespace::resolve(arg.as_deref()).map_err(anyhow::Error::msg)
}

fn default_data_dir(ns: &Namespace) -> PathBuf {
    let base = std::env::var_os("XDG_DATA_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/share")))
        .unwrap_or_else(|| PathBuf::from("."));
    base.join("poe-calib").join(ns.name())
}

/// Runs `serve`.
pub fn run(a: Args) -> Result<()> {
    let ns = namespace(&a.namespace)?;
    let data_dir = a.data_dir.unwrap_or_else(|| default_data_dir(&ns));
    let mut cfg = DaemonConfig::new(ns.clone(), data_dir.clone());
    cfg.max_samples_per_robot = a.max_samples;
    cfg.max_versions = a.max_versions;
    cfg.fault_disk_full = a.fault_disk_full_file;
    cfg.fault_power_loss_ledger = a.fault_power_loss_ledger;
    anyhow::ensure!(
        a.max_requests_per_second.is_finite() && a.max_requests_per_second >= 1.0,
        "--max-requests-per-second must be at least 1"
    );
    cfg.max_requests_per_s = a.max_requests_per_second;
    if let Some(t) = a.solver_threads {
        cfg.solver_threads = t.max(1);
    }
    eprintln!(
        "poe-calib: starting the daemon of namespace {:?}, data in {} (Ctrl-C to stop)",
        ns.name(),
        data_dir.display()
    );
    // SIGINT/SIGTERM reach the daemon through its iceoryx2 node; the flag is for embedders.
    run_daemon(cfg, Arc::new(AtomicBool::new(false)))
        .with_context(|| format!("daemon in namespace {:?}", ns.name()))
}

/// A daemon in this process (the demo, `load --embedded`), in a temporary namespace and data
/// directory: [`Embedded::finish`] stops it and reports how it ended; dropping it stops it too.
pub struct Embedded {
    /// Its namespace.
    pub ns: Namespace,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<(), poe_calib_server::DaemonError>>>,
    _dir: tempfile::TempDir,
}

impl Embedded {
    /// Starts one; `tag` and this process's id name its namespace.
    pub fn start(tag: &str) -> Result<Embedded> {
        let ns =
            Namespace::new(&format!("{tag}-{}", std::process::id())).map_err(anyhow::Error::msg)?;
        ns.remove_leftovers();
        let dir = tempfile::Builder::new()
            .prefix(&format!("poe-calib-{tag}-"))
            .tempdir()?;
        let stop = Arc::new(AtomicBool::new(false));
        let cfg = DaemonConfig::new(ns.clone(), dir.path().to_path_buf());
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("daemon".into())
            .spawn(move || run_daemon(cfg, s))?;
        Ok(Embedded {
            ns,
            stop,
            thread: Some(thread),
            _dir: dir,
        })
    }

    /// Stops the daemon, waits for it and removes the namespace's leftovers.
    pub fn finish(mut self) -> Result<()> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> Result<()> {
        poe_calib_server::stop(&self.ns, &self.stop);
        let r = match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r.context("embedded daemon"),
            Some(Err(_)) => Err(anyhow::anyhow!("embedded daemon panicked")),
            None => Ok(()),
        };
        self.ns.remove_leftovers();
        r
    }
}

impl Drop for Embedded {
    fn drop(&mut self) {
        if let Err(e) = self.stop_and_join() {
            eprintln!("poe-calib: {e:#}");
        }
    }
}
