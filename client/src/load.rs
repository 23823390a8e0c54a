//! The load generator's robot: registers, streams batches (paced or as fast as the daemon
//! acknowledges), asks for a calibration every K batches, and at the end checks the daemon's own
//! count of its samples, so that loss is measured rather than assumed.
//!
//! Calibrations are asked for by a second thread with its own connection, as a robot process
//! whose control software calibrates while its logger streams would: the streaming thread never
//! waits for a solve, so the ingest rate measured beside the solves is the daemon's, not the
//! robots' own pauses. A calibration asked for while the previous one is still running is
//! skipped (and counted in `calibrations_skipped`).

use crate::client::{Client, ClientError, ClientOptions};
use crate::sim::{perturb, simulate, Noise, SimConfig};
use poe_calib_proto::builtin;
use poe_calib_proto::wire::Credential;
use poe_calib_proto::wire::{CalibrateOptions, Namespace};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// One simulated robot's load.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoadConfig {
    /// Robot name (registered with the nominal Puma 560).
    pub robot: String,
    /// Samples per batch.
    pub batch: usize,
    /// Batches per second; 0 sends as fast as acknowledgements allow.
    pub rate: f64,
    /// A calibration after every this many batches; 0 never.
    pub calibrate_every: u64,
    /// How long to stream, in seconds.
    pub duration_s: f64,
    /// Most batches in flight (at most the protocol's 16).
    pub window: usize,
    /// Seed of the hidden truth and the noise.
    pub seed: u64,
    /// The robot's credential (hex), so that whoever ran the load can remove the robot; a
    /// fresh one when absent.
    #[serde(default)]
    pub credential: Option<String>,
}

/// Set by [`stop_all`]: every robot of this process stops streaming, drains what it sent and
/// reports, as at the end of its duration.
static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Ends every running [`run_robot`] of this process early (Ctrl-C on a load).
pub fn stop_all() {
    STOP.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// What one robot did, in the units its names say.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RobotStats {
    /// Robot name.
    pub robot: String,
    /// Samples sent (first transmissions).
    pub samples_sent: u64,
    /// Samples acknowledged durable.
    pub samples_acked: u64,
    /// Batches sent.
    pub batches: u64,
    /// Batches rejected.
    pub rejected: u64,
    /// Calibrations completed.
    pub calibrations: u64,
    /// Calibrations not asked for because the previous one was still running.
    #[serde(default)]
    pub calibrations_skipped: u64,
    /// Calls that failed (the last reason is in `last_error`).
    pub errors: u64,
    /// The last error, if any.
    pub last_error: Option<String>,
    /// The daemon's count of this robot's samples at the start and at the end.
    pub daemon_samples: (u64, u64),
    /// Samples sent but never acknowledged, plus acknowledged ones missing from the daemon's count.
    pub lost: u64,
    /// Send-to-acknowledgement latency of each batch, microseconds.
    pub ack_latency_us: Vec<u32>,
    /// Request-to-result latency of each calibration, microseconds.
    pub calibrate_latency_us: Vec<u32>,
    /// Seconds spent streaming.
    pub elapsed_s: f64,
}

/// Runs one robot against the daemon of `ns`; `progress` sees the running totals about four
/// times a second.
pub fn run_robot(
    ns: &Namespace,
    cfg: &LoadConfig,
    mut progress: impl FnMut(&RobotStats),
) -> Result<RobotStats, ClientError> {
    let client = Client::connect_with(
        ns,
        ClientOptions {
            timeout: Duration::from_secs(60),
            retransmit_after: Duration::from_millis(1000),
        },
    )?;
    let nominal = builtin::puma560_nominal();
    // A pool of distinct measurements, cycled: the generator's cost stays out of the figures.
    // Cycled batches repeat on purpose, so they are pushed as repeats (stored every time).
    let credential = match &cfg.credential {
        Some(hex) => hex
            .parse::<Credential>()
            .map_err(|e| ClientError::Invalid(format!("credential: {e}")))?,
        None => Credential::random(),
    };
    let robot = client
        .register_robot_with(&cfg.robot, &nominal, credential)?
        .with_repeats(true);
    let truth = perturb(&builtin::puma560_actual(), 2e-3, 0.5, cfg.seed);
    let batch = cfg.batch.clamp(1, poe_calib_proto::wire::MAX_BATCH_SAMPLES);
    let pool = simulate(
        &truth,
        &SimConfig {
            poses: batch * 512usize.div_ceil(batch),
            noise: Noise::Paper {
                pos: 1.0,
                rot: 0.01,
            },
            seed: cfg.seed,
            ..Default::default()
        },
    )
    .samples;
    let mut st = RobotStats {
        robot: cfg.robot.clone(),
        ..Default::default()
    };
    let start_count = robot.status()?.samples;
    let window = cfg.window.clamp(1, poe_calib_proto::wire::BATCH_BUFFER);
    let mut sent_at: HashMap<u64, (Instant, usize)> = HashMap::new();
    let mut next = 0usize;
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(cfg.duration_s.max(0.0));
    let mut last_progress = start;
    let mut since_calibration = 0u64;
    let calibrator =
        (cfg.calibrate_every > 0).then(|| Calibrator::start(ns, &cfg.robot, robot.credential()));
    let settle = |st: &mut RobotStats,
                  sent_at: &mut HashMap<u64, (Instant, usize)>|
     -> Result<(), ClientError> {
        for (seq, r) in client.poll()? {
            let Some((t, n)) = sent_at.remove(&seq) else {
                continue;
            };
            match r {
                Ok(_) => {
                    st.samples_acked += n as u64;
                    st.ack_latency_us
                        .push(t.elapsed().as_micros().min(u32::MAX as u128) as u32);
                }
                Err(e) => {
                    st.rejected += 1;
                    st.errors += 1;
                    st.last_error = Some(e.to_string());
                }
            }
        }
        Ok(())
    };
    while Instant::now() < end && !STOP.load(std::sync::atomic::Ordering::Relaxed) {
        settle(&mut st, &mut sent_at)?;
        let due = cfg.rate <= 0.0 || (st.batches as f64) < cfg.rate * start.elapsed().as_secs_f64();
        if due && client.in_flight() < window {
            // The pool holds a whole number of batches, so a batch is a slice of it.
            let chunk = &pool[next..next + batch];
            next = (next + batch) % pool.len();
            let t = Instant::now();
            for seq in robot.push_pipelined(chunk)? {
                sent_at.insert(seq, (t, chunk.len()));
            }
            st.batches += 1;
            st.samples_sent += chunk.len() as u64;
            since_calibration += 1;
            if cfg.calibrate_every > 0 && since_calibration >= cfg.calibrate_every {
                since_calibration = 0;
                if let Some(c) = &calibrator {
                    if c.ask.try_send(()).is_err() {
                        st.calibrations_skipped += 1;
                    }
                }
            }
        } else {
            client.wait(Duration::from_millis(if cfg.rate > 0.0 { 1 } else { 5 }));
        }
        if last_progress.elapsed() > Duration::from_millis(250) {
            last_progress = Instant::now();
            st.elapsed_s = start.elapsed().as_secs_f64();
            progress(&st);
        }
    }
    st.elapsed_s = start.elapsed().as_secs_f64();
    // Drain: every batch sent must be answered (retransmitted as needed, e.g. across a restart).
    let drain_end = Instant::now() + Duration::from_secs(60);
    while !sent_at.is_empty() && Instant::now() < drain_end {
        settle(&mut st, &mut sent_at)?;
        client.wait(Duration::from_millis(10));
    }
    if let Some(c) = calibrator {
        let (done, latency, errors, last_error) = c.finish();
        st.calibrations += done;
        st.calibrate_latency_us.extend(latency);
        st.errors += errors;
        if last_error.is_some() {
            st.last_error = last_error;
        }
    }
    let end_count = robot.status()?.samples;
    st.daemon_samples = (start_count, end_count);
    let unacked: u64 = sent_at.values().map(|&(_, n)| n as u64).sum();
    let counted = end_count.saturating_sub(start_count);
    st.lost = unacked + st.samples_acked.saturating_sub(counted);
    progress(&st);
    Ok(st)
}

/// A robot's calibrating thread: its own connection, asked through a one-slot channel.
struct Calibrator {
    ask: std::sync::mpsc::SyncSender<()>,
    thread: std::thread::JoinHandle<(u64, Vec<u32>, u64, Option<String>)>,
}

impl Calibrator {
    fn start(ns: &Namespace, robot: &str, credential: Credential) -> Calibrator {
        let (ask, asked) = std::sync::mpsc::sync_channel::<()>(0);
        let (ns, robot) = (ns.clone(), robot.to_string());
        let thread = std::thread::spawn(move || {
            let (mut done, mut latency, mut errors, mut last) = (0, Vec::new(), 0, None);
            let client = match Client::connect_with(
                &ns,
                ClientOptions {
                    timeout: Duration::from_secs(120),
                    retransmit_after: Duration::from_millis(1000),
                },
            ) {
                Ok(c) => c,
                Err(e) => return (0, latency, 1, Some(e.to_string())),
            };
            let robot = match client.robot(&robot) {
                Ok(r) => r.with_credential(credential),
                Err(e) => return (0, latency, 1, Some(e.to_string())),
            };
            while asked.recv().is_ok() {
                let t = Instant::now();
                match robot.calibrate(&CalibrateOptions::default(), |_, _| {}) {
                    Ok(_) => {
                        done += 1;
                        latency.push(t.elapsed().as_micros().min(u32::MAX as u128) as u32);
                    }
                    Err(e) => {
                        errors += 1;
                        last = Some(e.to_string());
                    }
                }
            }
            (done, latency, errors, last)
        });
        Calibrator { ask, thread }
    }

    /// Waits for the calibration running, if any: completed, their latencies, errors, the last
    /// error.
    fn finish(self) -> (u64, Vec<u32>, u64, Option<String>) {
        drop(self.ask);
        self.thread
            .join()
            .unwrap_or((0, Vec::new(), 1, Some("calibrating thread panicked".into())))
    }
}

/// Percentiles of latencies, microseconds.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Percentiles {
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th percentile.
    pub p99: u64,
    /// Largest.
    pub max: u64,
}

impl Percentiles {
    /// Percentiles of `xs` (nearest rank); zeros when empty.
    pub fn of(xs: &mut [u32]) -> Percentiles {
        if xs.is_empty() {
            return Percentiles::default();
        }
        xs.sort_unstable();
        let at = |q: f64| xs[((q * xs.len() as f64).ceil() as usize).clamp(1, xs.len()) - 1] as u64;
        Percentiles {
            p50: at(0.5),
            p90: at(0.9),
            p99: at(0.99),
            max: *xs.last().expect("non-empty") as u64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let mut xs: Vec<u32> = (1..=100).rev().collect();
        let p = Percentiles::of(&mut xs);
        assert_eq!((p.p50, p.p90, p.p99, p.max), (50, 90, 99, 100));
        assert_eq!(Percentiles::of(&mut []), Percentiles::default());
    }
}
