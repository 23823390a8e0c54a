//! `poe-calib simulate`: simulated measurements of a truth model, at random configurations or
//! at those of a measurement plan (`poe-calib plan --out`, a `poe-poses/1` file).

use anyhow::{bail, Context, Result};
use poe_calib_client::sim::simulate_at;
use poe_calib_client::{simulate, Noise, SimConfig};
use poe_calib_proto::{formats, PoeModel};
use std::path::{Path, PathBuf};

/// Format tag of the configuration lists `plan --out` writes and `simulate --poses` reads.
pub(crate) const POSES_FORMAT: &str = "poe-poses/1";

/// Arguments of `simulate`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "With --poses FILE (a poe-poses/1 file, as `poe-calib plan --out` writes it) the \
                  file's configurations are measured instead of random ones, in its order: \
                  plan, simulate the plan, solve."
)]
pub struct Args {
    /// The truth model (file or built-in name), e.g. puma560-actual.
    #[arg(long)]
    truth: String,
    /// Number of poses to draw, uniform within the joint limits; or a poe-poses/1 file (as
    /// `poe-calib plan --out` writes it) whose configurations are measured instead, exactly
    /// and in its order (with the noise, targets and sigma options as usual).
    #[arg(long, value_name = "N|FILE", value_parser = parse_poses)]
    poses: PosesArg,
    /// Noise: none, paper (uniform +-1 length unit, +-0.01 rad on log R), paper:POS,ROT or
    /// gauss:POS,ROT (standard deviations).
    #[arg(long, default_value = "paper")]
    noise: Noise,
    /// RNG seed of the poses and the noise (ChaCha8: the same seed gives the same data on every
    /// platform).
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

/// `--poses`: a count to draw, or a plan's file.
#[derive(Clone, Debug)]
pub(crate) enum PosesArg {
    /// Draw this many configurations.
    Count(usize),
    /// Measure the configurations of this `poe-poses/1` file.
    File(PathBuf),
}

fn parse_poses(s: &str) -> Result<PosesArg, String> {
    if let Ok(n) = s.parse::<usize>() {
        return Ok(PosesArg::Count(n));
    }
    if s.trim().is_empty() || (s.parse::<f64>().is_ok() && !Path::new(s).exists()) {
        return Err(format!(
            "{s:?} is neither a whole number of poses nor a poe-poses/1 file"
        ));
    }
    Ok(PosesArg::File(PathBuf::from(s)))
}

/// Reads a `poe-poses/1` file for `model`: `{"format": "poe-poses/1", "robot": ..., "q":
/// [[...], ...]}`, one configuration of the model's joint count per entry, every value finite.
/// Errors name the file and the field.
pub(crate) fn load_poses(path: &Path, model: &PoeModel) -> Result<Vec<Vec<f64>>> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {file}"))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{file}: not JSON: {e}"))?;
    let Some(obj) = doc.as_object() else {
        bail!("{file}: document: expected a {POSES_FORMAT} object");
    };
    match obj.get("format") {
        Some(serde_json::Value::String(f)) if f == POSES_FORMAT => {}
        Some(other) => bail!(
            "{file}: format: unsupported format {}; this version reads {POSES_FORMAT:?}",
            match other {
                serde_json::Value::String(s) => format!("{s:?}"),
                v => v.to_string(),
            }
        ),
        None => bail!("{file}: format: missing; expected {POSES_FORMAT:?}"),
    }
    let Some(list) = obj.get("q") else {
        bail!("{file}: q: missing; expected a list of joint configurations");
    };
    let Some(list) = list.as_array() else {
        bail!("{file}: q: expected a list of joint configurations, found {list}");
    };
    if list.is_empty() {
        bail!("{file}: q: no configurations");
    }
    let n = model.dof();
    let bound = poe_calib_proto::model::MAX_LENGTH;
    list.iter()
        .enumerate()
        .map(|(i, q)| {
            let Some(q) = q.as_array() else {
                bail!("{file}: q[{i}]: expected a list of joint values, found {q}");
            };
            if q.len() != n {
                bail!(
                    "{file}: q[{i}]: {} joint values, but the model {} has {n} joints",
                    q.len(),
                    model.name
                );
            }
            q.iter()
                .enumerate()
                .map(|(j, x)| match x.as_f64() {
                    Some(v) if v.is_finite() && v.abs() <= bound => Ok(v),
                    Some(v) => {
                        bail!("{file}: q[{i}][{j}]: {v:e} is out of range (|x| <= {bound:e})")
                    }
                    // serde_json writes a non-finite number as null.
                    None if x.is_null() => {
                        bail!("{file}: q[{i}][{j}]: null is not a finite number")
                    }
                    None => bail!("{file}: q[{i}][{j}]: {x} is not a number"),
                })
                .collect()
        })
        .collect()
}

/// Warns when configurations of `file` lie outside `model`'s joint limits (a plan drawn with
/// `--limits` may mean it; the measurements are taken anyway).
fn warn_outside_limits(file: &Path, model: &PoeModel, qs: &[Vec<f64>]) {
    let outside: Vec<(usize, usize)> = qs
        .iter()
        .enumerate()
        .filter_map(|(i, q)| {
            q.iter()
                .zip(&model.joints)
                .position(|(x, j)| !(j.limits[0]..=j.limits[1]).contains(x))
                .map(|k| (i, k))
        })
        .collect();
    if let Some(&(i, k)) = outside.first() {
        let [lo, hi] = model.joints[k].limits;
        eprintln!(
            "warning: {}: {} of {} configurations lie outside the joint limits of {} (first: q[{i}][{k}] = {} not in [{lo}, {hi}])",
            file.display(),
            outside.len(),
            qs.len(),
            model.name,
            qs[i][k]
        );
    }
}

pub fn run(a: Args) -> Result<()> {
    let truth = super::load_model(&a.truth)?;
    let mut cfg = SimConfig {
        poses: 0,
        noise: a.noise,
        seed: a.seed,
        position_only: a.position_only,
        record_sigma: a.record_sigma,
        tool_points: a.tool_points.map(|p| p.0).unwrap_or_default(),
        named_targets: a.named_targets,
    };
    let (set, at) = match &a.poses {
        PosesArg::Count(n) => {
            cfg.poses = *n;
            (simulate(&truth, &cfg), String::new())
        }
        PosesArg::File(path) => {
            let qs = load_poses(path, &truth)?;
            warn_outside_limits(path, &truth, &qs);
            let set = simulate_at(&truth, &qs, &cfg)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            (
                set,
                format!(" at the {} configurations of {}", qs.len(), path.display()),
            )
        }
    };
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
        "wrote {} {} samples of {}{at} (noise {}, seed {}) to {}",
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
