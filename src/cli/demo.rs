//! `poe-calib demo`: the main job end to end on one machine. An embedded daemon serves a
//! temporary namespace and data directory; simulated robots, each on its own thread with its own
//! client, stream measurements of their hidden truth (the paper's actual Puma 560 with random
//! perturbations) and ask for a calibration; a table compares each robot before and after.

use anyhow::{Context, Result};
use poe_calib_client::{perturb, simulate, Client, Noise, SimConfig};
use poe_calib_proto::builtin;
use poe_calib_proto::wire::{CalibrateOptions, Namespace};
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
    /// Print the table as JSON.
    #[arg(long)]
    json: bool,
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
    Ok(Row {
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
    let rows: Vec<Result<Row>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..a.robots)
            .map(|k| {
                let (ns, a) = (&ns, &a);
                s.spawn(move || robot_job(ns, k, a))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("robot thread panicked")))
            })
            .collect()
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
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"robots": v, "seconds": elapsed.as_secs_f64()})
            )?
        );
        return Ok(());
    }
    println!(
        "Per-robot accuracy against each robot's hidden truth (paper noise: +-1 mm, +-0.01 rad):"
    );
    println!(
        "{:<8} {:>7} {:>7} {:>5}  {:>21}  {:>25}",
        "robot", "samples", "version", "iters", "zero-pose dist (4.2)", "RMS position, 200 poses"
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
        "done in {:.2} s (daemon, {} clients, durable acknowledgements, calibrations)",
        elapsed.as_secs_f64(),
        rows.len()
    );
    Ok(())
}
