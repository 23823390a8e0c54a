//! `poe-calib load`: a scripted load test. N simulated robots, each its own process by default
//! (`--threads` for threads), stream batches into a daemon, calibrate now and then, and at the
//! end compare what was acknowledged with the daemon's own counts (also for a robot whose run
//! failed, so that a daemon that lost a robot's samples cannot hide the loss behind the failure).
//!
//! The robots it registered are removed at the end (with their samples) unless `--keep`: a load
//! test should leave the daemon it tested as it found it. Ctrl-C ends the streaming early: every
//! robot drains what it sent, and the summary is printed as at the end of the duration.

use super::serve::namespace;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use poe_calib_client::load::{run_robot, LoadConfig, Percentiles, RobotStats};
use poe_calib_client::{Client, ClientOptions};
use poe_calib_proto::wire::Namespace;
use std::io::{BufRead, IsTerminal, Write};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Arguments of `load`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Namespace of the daemon to load (ignored with --embedded).
    #[arg(long)]
    namespace: Option<String>,
    /// Start a daemon in this process, in a temporary namespace and data directory.
    #[arg(long)]
    embedded: bool,
    /// Simulated robots.
    #[arg(long, default_value_t = 8)]
    robots: usize,
    /// Run the robots as threads of this process instead of one process each.
    #[arg(long)]
    threads: bool,
    /// Samples per batch.
    #[arg(long, default_value_t = 500)]
    batch: usize,
    /// Batches per second per robot; 0: as fast as acknowledgements allow.
    #[arg(long, default_value_t = 0.0)]
    rate: f64,
    /// A calibration every K batches per robot; 0: never.
    #[arg(long, default_value_t = 0)]
    calibrate_every: u64,
    /// Seconds to stream.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Batches in flight per robot (1-16).
    #[arg(long, default_value_t = 8)]
    window: usize,
    /// Robot names are PREFIX-1..N (default: load-<pid>).
    #[arg(long)]
    prefix: Option<String>,
    /// Keep the robots the load registered, with their samples (default: removed at the end).
    #[arg(long)]
    keep: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

impl Args {
    /// A load of `robots` processes streaming `batch`-sample batches as fast as acknowledged.
    pub fn for_bench(robots: usize, duration: f64, batch: usize, prefix: &str) -> Args {
        Args {
            namespace: None,
            embedded: false,
            robots,
            threads: false,
            batch,
            rate: 0.0,
            calibrate_every: 0,
            duration,
            window: 8,
            prefix: Some(format!("{prefix}-{}", std::process::id())),
            keep: true,
            json: false,
        }
    }
}

/// Arguments of the hidden `load-robot` verb: one robot of a `load` run, in its own process.
#[derive(clap::Args, Debug)]
pub struct RobotArgs {
    /// Namespace of the daemon.
    #[arg(long)]
    namespace: String,
    /// The robot's load, as JSON.
    #[arg(long)]
    config: String,
}

/// Runs `load-robot`: progress lines `P sent acked errors`, then `R <stats JSON>`.
pub fn robot(a: RobotArgs) -> Result<()> {
    // Hundreds of these start and stop together; iceoryx2's warnings about cleaning up after
    // each other (dead nodes without a readable config) are noise here.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let ns = Namespace::new(&a.namespace).map_err(anyhow::Error::msg)?;
    let cfg: LoadConfig = serde_json::from_str(&a.config).context("--config")?;
    // Ctrl-C reaches the whole process group: the parent tells its robots to stop (a `stop`
    // line on their stdin), so that each drains and reports instead of dying mid-batch.
    #[cfg(unix)]
    // SAFETY: ignoring a signal has no preconditions; no handler runs.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_IGN);
    }
    std::thread::spawn(|| {
        for line in std::io::stdin().lock().lines() {
            if line.is_ok_and(|l| l.trim() == "stop") {
                poe_calib_client::load::stop_all();
                return;
            }
        }
    });
    let out = std::io::stdout();
    let stats = run_robot(&ns, &cfg, |s| {
        let mut o = out.lock();
        let _ = writeln!(o, "P {} {} {}", s.samples_sent, s.samples_acked, s.errors);
        let _ = o.flush();
    })?;
    let mut o = out.lock();
    writeln!(o, "R {}", serde_json::to_string(&stats)?)?;
    o.flush()?;
    Ok(())
}

#[derive(Default)]
struct Live {
    sent: AtomicU64,
    acked: AtomicU64,
    errors: AtomicU64,
}

/// Per-robot live totals (each robot reports its own running totals; the display sums them).
struct Board {
    per_robot: Vec<Live>,
}

impl Board {
    fn set(&self, k: usize, sent: u64, acked: u64, errors: u64) {
        let l = &self.per_robot[k];
        l.sent.store(sent, Ordering::Relaxed);
        l.acked.store(acked, Ordering::Relaxed);
        l.errors.store(errors, Ordering::Relaxed);
    }
    fn totals(&self) -> (u64, u64, u64) {
        self.per_robot.iter().fold((0, 0, 0), |t, l| {
            (
                t.0 + l.sent.load(Ordering::Relaxed),
                t.1 + l.acked.load(Ordering::Relaxed),
                t.2 + l.errors.load(Ordering::Relaxed),
            )
        })
    }
}

fn run_process(
    ns: &Namespace,
    k: usize,
    cfg: &LoadConfig,
    board: &Board,
    stdins: &std::sync::Mutex<Vec<std::process::ChildStdin>>,
) -> Result<RobotStats> {
    let mut child = Command::new(std::env::current_exe()?)
        .args(["load-robot", "--namespace", ns.name(), "--config"])
        .arg(serde_json::to_string(cfg)?)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("spawning a load-robot process")?;
    if let (Some(stdin), Ok(mut all)) = (child.stdin.take(), stdins.lock()) {
        all.push(stdin);
    }
    let mut result = None;
    let reader = std::io::BufReader::new(child.stdout.take().expect("piped"));
    for line in reader.lines() {
        let line = line?;
        if let Some(p) = line.strip_prefix("P ") {
            let v: Vec<u64> = p.split(' ').filter_map(|x| x.parse().ok()).collect();
            if v.len() == 3 {
                board.set(k, v[0], v[1], v[2]);
            }
        } else if let Some(r) = line.strip_prefix("R ") {
            result = Some(serde_json::from_str::<RobotStats>(r)?);
        }
    }
    let status = child.wait()?;
    match result {
        Some(r) if status.success() => Ok(r),
        _ => bail!("robot {} ({}) failed: {status}", k + 1, cfg.robot),
    }
}

/// The summary `load --json` prints.
#[derive(serde::Serialize)]
pub struct Summary {
    robots: usize,
    processes: bool,
    batch: usize,
    duration_s: f64,
    samples_sent: u64,
    samples_acked: u64,
    lost: u64,
    /// Robots whose run failed (their loss is counted from their last progress report).
    failed_robots: u64,
    ingest_per_s: f64,
    ingest_mb_per_s: f64,
    batches: u64,
    rejected: u64,
    calibrations: u64,
    /// Calibrations not asked for because the robot's previous one was still running.
    calibrations_skipped: u64,
    errors: u64,
    ack_latency_us: Percentiles,
    calibrate_latency_us: Percentiles,
    last_error: Option<String>,
}

impl Summary {
    /// Samples acknowledged per second.
    pub fn ingest_per_s(&self) -> f64 {
        self.ingest_per_s
    }
    /// Samples lost.
    pub fn lost(&self) -> u64 {
        self.lost
    }
    /// Acknowledgement latency.
    pub fn ack_latency(&self) -> Percentiles {
        self.ack_latency_us
    }
}

/// Runs a load and returns its summary (also used by `bench`); fails if a robot's run failed.
pub fn measure(a: &Args, ns: &Namespace, show: bool) -> Result<Summary> {
    let (summary, failures) = account(a, &configs(a), ns, show)?;
    match failures.into_iter().next() {
        Some(e) => Err(e),
        None => Ok(summary),
    }
}

/// Each robot's stored samples as the daemon counts them (0 for a robot it does not hold), or
/// `None` when no daemon answers.
fn daemon_counts(ns: &Namespace, robots: &[LoadConfig]) -> Option<Vec<u64>> {
    let opts = ClientOptions {
        timeout: Duration::from_secs(10),
        ..ClientOptions::default()
    };
    let status = Client::connect_with(ns, opts).ok()?.status().ok()?;
    let count = |name: &str| {
        status
            .robots
            .iter()
            .find(|r| r.name == name)
            .map_or(0, |r| r.samples)
    };
    Some(robots.iter().map(|c| count(&c.robot)).collect())
}

/// Runs a load and returns its summary with the robots' failures. A failed robot's process
/// never made its final count, so its loss is counted here: the samples it reported
/// acknowledged less those the daemon gained for it (nothing when the daemon does not answer).
/// The robots of a load, each with a fresh credential of its own.
fn configs(a: &Args) -> Vec<LoadConfig> {
    let prefix = a
        .prefix
        .clone()
        .unwrap_or_else(|| format!("load-{}", std::process::id()));
    (0..a.robots)
        .map(|k| LoadConfig {
            robot: format!("{prefix}-{}", k + 1),
            batch: a.batch,
            rate: a.rate,
            calibrate_every: a.calibrate_every,
            duration_s: a.duration,
            window: a.window,
            seed: k as u64 + 1,
            credential: Some(poe_calib_client::Credential::random().to_string()),
        })
        .collect()
}

/// Set on SIGINT while `load` runs.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::Relaxed);
}

fn account(
    a: &Args,
    cfgs: &[LoadConfig],
    ns: &Namespace,
    show: bool,
) -> Result<(Summary, Vec<anyhow::Error>)> {
    let stdins = std::sync::Mutex::new(Vec::<std::process::ChildStdin>::new());
    let board = Board {
        per_robot: (0..a.robots).map(|_| Live::default()).collect(),
    };
    let before = daemon_counts(ns, cfgs);
    let done = AtomicBool::new(false);
    let started = Instant::now();
    let results: Vec<Result<RobotStats>> = std::thread::scope(|s| {
        // Ctrl-C: the robots stop streaming, drain and report.
        s.spawn(|| {
            while !done.load(Ordering::Relaxed) {
                if INTERRUPTED.load(Ordering::Relaxed) {
                    poe_calib_client::load::stop_all();
                    if let Ok(mut all) = stdins.lock() {
                        for stdin in all.iter_mut() {
                            let _ = writeln!(stdin, "stop");
                        }
                    }
                    if show {
                        eprintln!("interrupted: the robots drain what they sent, then the summary");
                    }
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        let display = s.spawn(|| {
            if !show {
                return;
            }
            let bar = ProgressBar::new_spinner();
            bar.set_style(ProgressStyle::with_template("{spinner} {msg}").expect("template"));
            let mut last = (Instant::now(), 0u64);
            while !done.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(250));
                let (sent, acked, errors) = board.totals();
                let dt = last.0.elapsed().as_secs_f64().max(1e-3);
                let rate = (acked.saturating_sub(last.1)) as f64 / dt;
                last = (Instant::now(), acked);
                bar.set_message(format!(
                    "{:>5.1} s  sent {sent}  acked {acked}  ({:.0} samples/s)  errors {errors}",
                    started.elapsed().as_secs_f64(),
                    rate
                ));
                bar.tick();
            }
            bar.finish_and_clear();
        });
        let hs: Vec<_> = cfgs
            .iter()
            .enumerate()
            .map(|(k, cfg)| {
                let (board, stdins) = (&board, &stdins);
                let threads = a.threads;
                s.spawn(move || -> Result<RobotStats> {
                    if threads {
                        Ok(run_robot(ns, cfg, |st| {
                            board.set(k, st.samples_sent, st.samples_acked, st.errors)
                        })?)
                    } else {
                        run_process(ns, k, cfg, board, stdins)
                    }
                })
            })
            .collect();
        let r = hs
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("robot thread panicked")))
            })
            .collect();
        done.store(true, Ordering::Relaxed);
        let _ = display.join();
        r
    });
    let mut failures = Vec::new();
    let mut stats: Vec<RobotStats> = Vec::with_capacity(results.len());
    let mut failed = Vec::new();
    for (k, r) in results.into_iter().enumerate() {
        match r {
            Ok(s) => stats.push(s),
            Err(e) => {
                let l = &board.per_robot[k];
                failed.push(k);
                stats.push(RobotStats {
                    robot: cfgs[k].robot.clone(),
                    samples_sent: l.sent.load(Ordering::Relaxed),
                    samples_acked: l.acked.load(Ordering::Relaxed),
                    errors: l.errors.load(Ordering::Relaxed) + 1,
                    last_error: Some(format!("{e:#}")),
                    elapsed_s: started.elapsed().as_secs_f64(),
                    ..Default::default()
                });
                failures.push(e);
            }
        }
    }
    if !failed.is_empty() {
        let after = daemon_counts(ns, cfgs);
        for k in failed {
            let counted = match (&before, &after) {
                (Some(start), Some(end)) => end[k].saturating_sub(start[k]),
                _ => 0,
            };
            stats[k].daemon_samples = (
                before.as_ref().map_or(0, |b| b[k]),
                after.as_ref().map_or(0, |e| e[k]),
            );
            stats[k].lost = stats[k].samples_acked.saturating_sub(counted);
        }
    }
    let mut acks: Vec<u32> = stats
        .iter()
        .flat_map(|s| s.ack_latency_us.iter().copied())
        .collect();
    let mut cals: Vec<u32> = stats
        .iter()
        .flat_map(|s| s.calibrate_latency_us.iter().copied())
        .collect();
    let sum = |f: fn(&RobotStats) -> u64| stats.iter().map(f).sum::<u64>();
    let elapsed = stats
        .iter()
        .map(|s| s.elapsed_s)
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let acked = sum(|s| s.samples_acked);
    let summary = Summary {
        robots: a.robots,
        processes: !a.threads,
        batch: a.batch,
        duration_s: a.duration,
        samples_sent: sum(|s| s.samples_sent),
        samples_acked: acked,
        lost: sum(|s| s.lost),
        failed_robots: failures.len() as u64,
        ingest_per_s: acked as f64 / elapsed,
        ingest_mb_per_s: acked as f64 * 272.0 / elapsed / 1e6,
        batches: sum(|s| s.batches),
        rejected: sum(|s| s.rejected),
        calibrations: sum(|s| s.calibrations),
        calibrations_skipped: sum(|s| s.calibrations_skipped),
        errors: sum(|s| s.errors),
        ack_latency_us: Percentiles::of(&mut acks),
        calibrate_latency_us: Percentiles::of(&mut cals),
        last_error: stats.iter().rev().find_map(|s| s.last_error.clone()),
    };
    Ok((summary, failures))
}

/// Removes the load's robots (those it registered: each with its credential); how many.
fn remove_robots(ns: &Namespace, cfgs: &[LoadConfig]) -> Result<usize> {
    let client = Client::connect(ns)?;
    let mut n = 0;
    for cfg in cfgs {
        let Some(credential) = cfg.credential.as_deref().and_then(|c| c.parse().ok()) else {
            continue;
        };
        match client.robot(&cfg.robot) {
            Ok(r) => {
                r.with_credential(credential).remove()?;
                n += 1;
            }
            // Never registered (its process failed first).
            Err(poe_calib_client::ClientError::Daemon { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(n)
}

/// Runs `load`.
pub fn run(a: Args) -> Result<()> {
    let embedded = if a.embedded {
        Some(super::serve::Embedded::start("load")?)
    } else {
        None
    };
    let ns = match &embedded {
        Some(e) => e.ns.clone(),
        None => namespace(&a.namespace)?,
    };
    let show = std::io::stderr().is_terminal();
    #[cfg(unix)]
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
    }
    let cfgs = configs(&a);
    let (summary, failures) = account(&a, &cfgs, &ns, show)?;
    let removed = if a.keep || embedded.is_some() {
        None
    } else {
        Some(remove_robots(&ns, &cfgs))
    };
    if let Some(e) = embedded {
        e.finish()?;
    }
    if a.json {
        let mut v = serde_json::to_value(&summary)?;
        v["removed_robots"] = match &removed {
            Some(Ok(n)) => (*n).into(),
            _ => serde_json::Value::Null,
        };
        super::print_json("poe-calib-load/1", &v)?;
    } else {
        let s = &summary;
        println!(
            "{} robots ({}), {} s, batches of {}:",
            s.robots,
            if s.processes { "processes" } else { "threads" },
            s.duration_s,
            s.batch
        );
        println!(
            "  samples sent {}  acknowledged {}  lost {}  rejected batches {}  errors {}",
            s.samples_sent, s.samples_acked, s.lost, s.rejected, s.errors
        );
        println!(
            "  ingest {:.0} samples/s ({:.1} MB/s), {} batches, {} calibrations ({} skipped: \
             the robot's previous one still ran)",
            s.ingest_per_s, s.ingest_mb_per_s, s.batches, s.calibrations, s.calibrations_skipped
        );
        let p =
            |x: &Percentiles| format!("p50 {} p90 {} p99 {} max {}", x.p50, x.p90, x.p99, x.max);
        println!("  ack latency us:       {}", p(&s.ack_latency_us));
        println!("  calibrate latency us: {}", p(&s.calibrate_latency_us));
        if s.failed_robots > 0 {
            println!("  failed robots: {}", s.failed_robots);
        }
        if let Some(e) = &s.last_error {
            println!("  last error: {e}");
        }
        match &removed {
            Some(Ok(n)) => println!("  removed the {n} robots it registered (--keep keeps them)"),
            Some(Err(e)) => println!("  could not remove the robots it registered: {e:#}"),
            None => {}
        }
    }
    if let Some(e) = failures.into_iter().next() {
        bail!(
            "{} acknowledged or sent samples were lost, and {} of {} robots failed: {e:#}",
            summary.lost,
            summary.failed_robots,
            summary.robots
        );
    }
    if summary.lost > 0 {
        bail!("{} acknowledged or sent samples were lost", summary.lost);
    }
    Ok(())
}
