//! `poe-calib demo`: the main job end to end on one machine. An embedded daemon serves a
//! temporary namespace and data directory; simulated robots, each on its own thread with its own
//! client, stream measurements of their hidden truth (the paper's actual Puma 560 with random
//! perturbations) and ask for a calibration; a table compares each robot before and after.
//!
//! Then drift watch: every robot pushes check batches with automatic recalibration on, and
//! midway the first robot is knocked (one joint axis tilts by `--drift-mrad`); the daemon's
//! events, printed as a watcher receives them, show it caught and recalibrated, and a second
//! table gives each robot's health and versions. The tilt is 10 mrad by default because the
//! paper's noise (±1 mm) hides smaller drifts from 20-sample checks; a tracker's noise (0.05 mm)
//! reveals a 2 mrad one (see `docs/DRIFT.md`).

use anyhow::{Context, Result};
use poe_calib_client::{perturb, simulate, tilt_axis, Client, Noise, SimConfig, Watcher};
use poe_calib_proto::builtin;
use poe_calib_proto::wire::{CalibrateOptions, EventKind, Namespace, Policy};
use poe_calib_proto::PoeModel;
use poe_calib_server::engine::error_stats;
use std::time::Instant;

use super::serve::Embedded;

/// Arguments of `demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Simulated robots (each its own thread and client).
    #[arg(long, default_value_t = 4)]
    robots: usize,
    /// Poses each robot measures.
    #[arg(long, default_value_t = 60)]
    poses: usize,
    /// Samples per batch.
    #[arg(long, default_value_t = 10)]
    batch: usize,
    /// Seed of the hidden truths and the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Check batches (of 20 samples) each robot pushes after its calibration.
    #[arg(long, default_value_t = 8)]
    checks: usize,
    /// Tilt of the first robot's joint 2 axis midway through its checks, mrad (0: no drift).
    #[arg(long, default_value_t = 10.0)]
    drift_mrad: f64,
    /// Print the tables as JSON.
    #[arg(long)]
    json: bool,
}

/// A robot's drift watch, at the end.
struct Watched {
    health: poe_calib_proto::wire::Health,
    versions: Vec<(u32, String)>,
}

struct Row {
    name: String,
    samples: usize,
    version: u32,
    iterations: u64,
    before_zero: f64,
    after_zero: f64,
    before_rms: f64,
    after_rms: f64,
    seconds: f64,
    watched: Watched,
}

/// RMS position error of `model` against `truth` over 200 fresh noise-free poses (validation).
fn rms_against(model: &PoeModel, truth: &PoeModel, seed: u64) -> f64 {
    let cfg = SimConfig {
        poses: 200,
        noise: Noise::None,
        seed,
        ..Default::default()
    };
    error_stats(model, &simulate(truth, &cfg)).position_rms
}

fn robot_job(ns: &Namespace, k: usize, a: &Args) -> Result<Row> {
    let start = Instant::now();
    let name = format!("puma-{}", k + 1);
    let nominal = builtin::puma560_nominal();
    let seed = a.seed.wrapping_mul(1000).wrapping_add(k as u64);
    let truth = perturb(&builtin::puma560_actual(), 2e-3, 0.5, seed);
    let data = simulate(
        &truth,
        &SimConfig {
            poses: a.poses,
            noise: Noise::Paper {
                pos: 1.0,
                rot: 0.01,
            },
            seed,
            ..Default::default()
        },
    );
    let client = Client::connect(ns).with_context(|| format!("{name}: connect"))?;
    let robot = client.register_robot(&name, &nominal)?;
    for chunk in data.samples.chunks(a.batch.max(1)) {
        robot.push_pipelined(chunk)?;
    }
    client.flush()?;
    let result = robot.calibrate(&CalibrateOptions::default(), |_, _| {})?;
    let watched = drift_watch(&robot, &truth, k, seed, a)?;
    Ok(Row {
        watched,
        samples: data.samples.len(),
        version: result.version,
        iterations: result.report["iterations"].as_u64().unwrap_or(0),
        before_zero: nominal.zero_pose_distance(&truth),
        after_zero: result.model.zero_pose_distance(&truth),
        before_rms: rms_against(&nominal, &truth, seed ^ 0x5eed),
        after_rms: rms_against(&result.model, &truth, seed ^ 0x5eed),
        seconds: start.elapsed().as_secs_f64(),
        name,
    })
}

/// The robot's checks, with automatic recalibration on its last `poses` samples; the first
/// robot drifts after half of them and the cell measures it again (fresh fitting samples).
fn drift_watch(
    robot: &poe_calib_client::Robot<'_>,
    truth: &PoeModel,
    k: usize,
    seed: u64,
    a: &Args,
) -> Result<Watched> {
    robot.set_policy(&Policy {
        auto_recalibrate: Some(true),
        window: Some(a.poses as u64),
        min_samples: Some((a.poses as u64 / 2).max(1)),
        ..Default::default()
    })?;
    let mut truth = truth.clone();
    let noise = Noise::Paper {
        pos: 1.0,
        rot: 0.01,
    };
    let sim = |t: &PoeModel, poses: usize, s: u64| {
        simulate(
            t,
            &SimConfig {
                poses,
                noise,
                seed: s,
                ..Default::default()
            },
        )
        .samples
    };
    for b in 0..a.checks {
        if k == 0 && b == a.checks / 2 && a.drift_mrad != 0.0 {
            truth = tilt_axis(&truth, 1, a.drift_mrad * 1e-3).context("joint 2 is revolute")?;
            robot.push(&sim(&truth, a.poses, seed ^ 0xd71f7))?;
        }
        robot.push_checks(&sim(&truth, 20, seed.wrapping_add(7919 * (b as u64 + 1))))?;
        // The cell's pace: a recalibration has time to finish between checks.
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    Ok(Watched {
        health: robot.status()?.health,
        versions: robot
            .history()?
            .into_iter()
            .map(|v| (v.version, v.reason))
            .collect(),
    })
}

/// Prints the daemon's events as a watcher receives them, until `stop`.
fn print_events(w: &Watcher, stop: &std::sync::atomic::AtomicBool, json: bool) {
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        for e in w
            .next_events(std::time::Duration::from_millis(100))
            .unwrap_or_default()
        {
            let text = match e.kind {
                EventKind::Health {
                    from,
                    to,
                    check_rms,
                    threshold,
                } => format!(
                    "{from} -> {to}: check RMS {check_rms:.3} mm against threshold {threshold:.3} mm"
                ),
                EventKind::Version { version, reason } => {
                    format!("version {version} is current ({reason})")
                }
                EventKind::Rollback { version } => format!("rolled back to version {version}"),
                EventKind::RecalibrationKept { reason } => reason,
            };
            if !json {
                eprintln!("event: {:<8} {text}", e.robot);
            }
        }
    }
}

/// Runs `demo`.
pub fn run(a: Args) -> Result<()> {
    let started = Instant::now();
    let daemon = Embedded::start("demo")?;
    let ns = daemon.ns.clone();
    eprintln!(
        "demo: daemon in namespace {:?}, {} simulated robots x {} poses",
        ns.name(),
        a.robots,
        a.poses
    );
    let stop = std::sync::atomic::AtomicBool::new(false);
    let rows: Vec<Result<Row>> = std::thread::scope(|s| {
        // The watcher (its ports stay on the thread that made them) subscribes before any
        // robot starts.
        let (ready_tx, ready) = std::sync::mpsc::channel();
        let (ns_w, stop_w, json) = (&ns, &stop, a.json);
        let printer = s.spawn(move || match Watcher::open(ns_w) {
            Ok(w) => {
                let _ = ready_tx.send(Ok(()));
                print_events(&w, stop_w, json);
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
            }
        });
        if let Ok(Err(e)) = ready.recv() {
            eprintln!("demo: no events will be shown ({e})");
        }
        let handles: Vec<_> = (0..a.robots)
            .map(|k| {
                let (ns, a) = (&ns, &a);
                s.spawn(move || robot_job(ns, k, a))
            })
            .collect();
        let rows = handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("robot thread panicked")))
            })
            .collect();
        // The last events (a version stored just before the end) reach the watcher first.
        std::thread::sleep(std::time::Duration::from_millis(300));
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = printer.join();
        rows
    });
    daemon.finish()?;
    let rows = rows.into_iter().collect::<Result<Vec<_>>>()?;
    let elapsed = started.elapsed();
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|r| {
                serde_json::json!({
                    "robot": r.name, "samples": r.samples, "version": r.version,
                    "iterations": r.iterations,
                    "zero_pose_distance": {"before": r.before_zero, "after": r.after_zero},
                    "rms_position_mm": {"before": r.before_rms, "after": r.after_rms},
                    "seconds": r.seconds,
                    "health": r.watched.health,
                    "versions": r.watched.versions.iter().map(|(v, why)| serde_json::json!({"version": v, "reason": why})).collect::<Vec<_>>(),
                })
            })
            .collect();
        super::print_json(
            "poe-calib-demo/1",
            &serde_json::json!({"robots": v, "seconds": elapsed.as_secs_f64()}),
        )?;
        return Ok(());
    }
    println!(
        "Per-robot accuracy against each robot's hidden truth (paper noise: +-1 mm, +-0.01 rad):"
    );
    println!(
        "{:<8} {:>7} {:>7} {:>5}  {:>21}  {:>25}",
        "robot", "samples", "version", "iters", "zero-pose distance", "RMS position, 200 poses"
    );
    println!(
        "{:<8} {:>7} {:>7} {:>5}  {:>10} {:>10}  {:>12} {:>12}",
        "", "", "", "", "before", "after", "before mm", "after mm"
    );
    for r in &rows {
        println!(
            "{:<8} {:>7} {:>7} {:>5}  {:>10.3} {:>10.3}  {:>12.3} {:>12.3}",
            r.name,
            r.samples,
            r.version,
            r.iterations,
            r.before_zero,
            r.after_zero,
            r.before_rms,
            r.after_rms
        );
    }
    println!(
        "(zero-pose distance: the paper's eq. 4.2 between the home poses, sqrt(|dp|^2 + |dR|^2) in mm and rad)"
    );
    println!(
        "\nDrift watch: {} check batches of 20 per robot, automatic recalibration on; {}:",
        a.checks,
        if a.drift_mrad != 0.0 {
            format!(
                "{}'s joint 2 axis tilts by {} mrad halfway",
                rows.first().map_or("", |r| r.name.as_str()),
                a.drift_mrad
            )
        } else {
            "no robot drifts".to_string()
        }
    );
    println!(
        "{:<8} {:>9} {:>15} {:>11}  versions (reason)",
        "robot", "health", "last check RMS", "threshold"
    );
    for r in &rows {
        let h = &r.watched.health;
        let versions: Vec<String> = r
            .watched
            .versions
            .iter()
            .map(|(v, why)| format!("{v} ({why})"))
            .collect();
        println!(
            "{:<8} {:>9} {:>12.3} mm {:>8.3} mm  {}",
            r.name,
            h.state,
            h.check_rms.unwrap_or(f64::NAN),
            h.threshold.unwrap_or(f64::NAN),
            versions.join(", ")
        );
    }
    println!(
        "done in {:.2} s (daemon, {} clients, durable acknowledgements, calibrations, drift watch)",
        elapsed.as_secs_f64(),
        rows.len()
    );
    Ok(())
}
