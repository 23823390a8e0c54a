//! `poe-calib simulate`: simulated measurements of a truth model.

use anyhow::Result;
use poe_calib_client::{simulate, Noise, SimConfig};
use poe_calib_proto::formats;
use std::path::PathBuf;

/// Arguments of `simulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The truth model (file or built-in name), e.g. puma560-actual.
    #[arg(long)]
    truth: String,
    /// Number of poses to draw, uniform within the joint limits.
    #[arg(long)]
    poses: usize,
    /// Noise: none, paper (uniform +-1 length unit, +-0.01 rad on log R), paper:POS,ROT or
    /// gauss:POS,ROT (standard deviations).
    #[arg(long, default_value = "paper")]
    noise: Noise,
    /// RNG seed (ChaCha8: the same seed gives the same data on every platform).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Measure the tool position only (laser tracker) instead of the full pose.
    #[arg(long)]
    position_only: bool,
    /// With --position-only: targets on the tool, in the tool frame, measured at every pose
    /// (one sample each), as "x,y,z;x,y,z;...". Three non-collinear targets make the tool's
    /// orientation identifiable. Default: the tool origin.
    #[arg(long, requires = "position_only", value_parser = parse_points)]
    tool_points: Option<Points>,
    /// With --tool-points: write the samples as named targets t1, t2, ... whose places on the
    /// tool the calibration estimates (as a tracker's SMR nests), instead of known points.
    #[arg(long, requires = "tool_points")]
    named_targets: bool,
    /// Record the noise's standard deviations as the file's sigma.
    #[arg(long)]
    record_sigma: bool,
    /// Output poe-measurements/1 file.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    let truth = super::load_model(&a.truth)?;
    let cfg = SimConfig {
        poses: a.poses,
        noise: a.noise,
        seed: a.seed,
        position_only: a.position_only,
        record_sigma: a.record_sigma,
        tool_points: a.tool_points.map(|p| p.0).unwrap_or_default(),
        named_targets: a.named_targets,
    };
    let set = simulate(&truth, &cfg);
    // Valid models keep every pose finite; check anyway rather than write a file the loader
    // would reject.
    if let Some(i) = set.samples.iter().position(|s| match &s.target {
        poe_calib_proto::Target::Pose(p) => {
            !(p.rot.iter().chain(p.trans.iter())).all(|x| x.is_finite())
        }
        poe_calib_proto::Target::Position { position, .. }
        | poe_calib_proto::Target::Named { position, .. } => {
            !position.iter().all(|x| x.is_finite())
        }
    }) {
        anyhow::bail!("{}: sample {i} is not finite; nothing written", truth.name);
    }
    super::write_file(&a.out, &formats::measurements_to_json(&set))?;
    eprintln!(
        "wrote {} {} samples of {} (noise {}, seed {}) to {}",
        set.samples.len(),
        if a.position_only {
            "position-only"
        } else {
            "full-pose"
        },
        truth.name,
        a.noise,
        a.seed,
        a.out.display()
    );
    Ok(())
}

/// Parsed `--tool-points`.
#[derive(Clone, Debug)]
pub(crate) struct Points(pub Vec<nalgebra::Vector3<f64>>);

pub(crate) fn parse_points(s: &str) -> Result<Points, String> {
    let points = s
        .split(';')
        .filter(|p| !p.trim().is_empty())
        .map(|p| {
            let v: Vec<f64> = p
                .split(',')
                .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
                .collect::<Result<_, _>>()?;
            match v.as_slice() {
                [x, y, z] if v.iter().all(|c| c.is_finite()) => {
                    Ok(nalgebra::Vector3::new(*x, *y, *z))
                }
                _ => Err(format!("{p:?}: expected three finite numbers x,y,z")),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    if points.is_empty() {
        return Err("no points given".into());
    }
    Ok(Points(points))
}
