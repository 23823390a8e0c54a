//! `poe-calib import` and `poe-calib export`: robot descriptions (URDF, DH tables) in, corrected
//! URDF out. The conversions live in `poe_calib_proto::urdf` and `poe_calib_proto::dh`.

use anyhow::{bail, Context, Result};
use poe_calib_proto::urdf::{self, UrdfOptions};
use poe_calib_proto::{dh, formats};
use std::path::PathBuf;

/// Which chain of a URDF, and in which length unit.
#[derive(clap::Args, Debug, Clone)]
pub struct ChainArgs {
    /// The chain's base link (default: the URDF's root link).
    #[arg(long)]
    base: Option<String>,
    /// The chain's tip link (default: the only leaf below the base).
    #[arg(long)]
    tip: Option<String>,
    /// Length unit of the POE model: URDF lengths (metres) are scaled to it (m, cm, mm).
    #[arg(long, default_value = "m")]
    length_unit: String,
}

impl ChainArgs {
    fn options(&self) -> UrdfOptions {
        UrdfOptions {
            base: self.base.clone(),
            tip: self.tip.clone(),
            length_unit: Some(self.length_unit.clone()),
        }
    }
}

/// Arguments of `import`.
#[derive(clap::Args, Debug)]
pub struct ImportArgs {
    /// A URDF file: the serial chain from --base to --tip becomes the POE model (revolute,
    /// continuous and prismatic joints; fixed joints folded in; joint limits kept).
    #[arg(long, conflicts_with = "dh", required_unless_present = "dh")]
    urdf: Option<PathBuf>,
    /// A poe-dh/1 DH table (standard or modified convention).
    #[arg(long)]
    dh: Option<PathBuf>,
    #[command(flatten)]
    chain: ChainArgs,
    /// A poe-urdf-overlay/1 file (written by `export`): its joint gains and offsets, and the
    /// robot's base in the instrument's frame if it has one, are put back on the imported model,
    /// so that a corrected URDF and its overlay import to the calibrated model.
    #[arg(long, requires = "urdf")]
    overlay: Option<PathBuf>,
    /// The poe-model/1 file to write.
    #[arg(long)]
    out: PathBuf,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    json: bool,
}

pub fn import(a: ImportArgs) -> Result<()> {
    let (model, source, chain) = match (&a.urdf, &a.dh) {
        (Some(p), _) => {
            let (mut m, c) = urdf::load_urdf(p, &a.chain.options())?;
            if let Some(op) = &a.overlay {
                let ov = urdf::load_overlay(op)?;
                urdf::apply_overlay(&mut m, &ov)
                    .with_context(|| format!("{}: applying it to {}", op.display(), p.display()))?;
            }
            (m, p.display().to_string(), Some(c))
        }
        (None, Some(p)) => (dh::load_dh(p)?, p.display().to_string(), None),
        (None, None) => bail!("pass --urdf FILE or --dh FILE"),
    };
    super::write_file(&a.out, &formats::model_to_json(&model))?;
    let joints: Vec<serde_json::Value> = model
        .joints
        .iter()
        .enumerate()
        .map(|(i, j)| {
            serde_json::json!({"name": model.joint_label(i), "kind": j.kind, "limits": j.limits})
        })
        .collect();
    if a.json {
        let summary = serde_json::json!({
            "format": "poe-calib-import/1",
            "source": source, "out": a.out, "name": model.name, "length_unit": model.length_unit,
            "base": chain.as_ref().map(|c| c.base.clone()), "tip": chain.as_ref().map(|c| c.tip.clone()),
            "fixed_joints_folded": chain.as_ref().map(|c| c.joints.iter().filter(|j| j.kind == "fixed").count()),
            "joints": joints,
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        match &chain {
            Some(c) => println!(
                "{source}: chain {} -> {}: {} joints ({} fixed joints folded in), lengths in {}",
                c.base,
                c.tip,
                model.dof(),
                c.joints.iter().filter(|j| j.kind == "fixed").count(),
                model.length_unit
            ),
            None => println!(
                "{source}: {} joints, lengths in {}",
                model.dof(),
                model.length_unit
            ),
        }
        for j in &joints {
            println!(
                "  {:<16} {:<10} limits [{}, {}]",
                j["name"].as_str().unwrap_or(""),
                j["kind"].as_str().unwrap_or(""),
                j["limits"][0],
                j["limits"][1]
            );
        }
        println!("wrote {}", a.out.display());
    }
    Ok(())
}

/// Arguments of `export`.
#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// The (calibrated) model: a poe-model/1 file or a built-in name.
    #[arg(long, conflicts_with = "robot", required_unless_present = "robot")]
    model: Option<String>,
    /// Instead of --model: this robot's model from the daemon (its current version, or
    /// --version).
    #[arg(long)]
    robot: Option<String>,
    /// With --robot: the model version (0 is the nominal).
    #[arg(long, requires = "robot")]
    version: Option<u32>,
    #[command(flatten)]
    ns: super::remote::Ns,
    /// The nominal URDF the model was imported from: its joint origins are corrected in place
    /// and everything else is kept. Without it, a plain URDF is generated for the model.
    #[arg(long)]
    urdf: Option<PathBuf>,
    #[command(flatten)]
    chain: ChainArgs,
    /// The URDF to write.
    #[arg(long)]
    out: PathBuf,
    /// Where to write the joint gains and offsets URDF cannot hold, and the robot's base in the
    /// instrument's frame (poe-urdf-overlay/1; default: OUT with the extension .overlay.json).
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// With --urdf: how far (model length unit) the model's tool at zero, and each joint's axis
    /// line, may be from the nominal URDF's before the model is refused as not a calibration of
    /// this chain (a wrong --tip, or another robot's model). Default: 5 % of the chain's length,
    /// at least 20 mm.
    #[arg(long, value_name = "LENGTH", requires = "urdf")]
    max_deviation: Option<f64>,
    /// With --urdf: how far (degrees) each joint's axis direction, and the tool's orientation at
    /// zero, may be from the nominal URDF's. Default: 10.
    #[arg(long, value_name = "DEGREES", requires = "urdf")]
    max_angle: Option<f64>,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    json: bool,
}

pub fn export(a: ExportArgs) -> Result<()> {
    let (model, what) = match (&a.model, &a.robot) {
        (Some(m), _) => (super::load_model(m).context("--model")?, m.clone()),
        (None, Some(r)) => {
            let c = super::remote::connect(&a.ns)?;
            let (v, m) = c.robot(r)?.model(a.version)?;
            (m, format!("robot {r} version {v}"))
        }
        (None, None) => bail!("pass --model MODEL or --robot NAME"),
    };
    let Some(nominal) = &a.urdf else {
        let text = urdf::model_to_urdf(&model)?;
        super::write_file(&a.out, &text)?;
        if a.json {
            super::print_json(
                "poe-calib-export/1",
                &serde_json::json!({"out": a.out, "generated": true}),
            )?;
        } else {
            println!(
                "wrote {} (generated from the model; gains and offsets are not in a plain URDF: export into it again with --urdf to get the overlay)",
                a.out.display()
            );
        }
        return Ok(());
    };
    let mut opts = a.chain.options();
    if a.chain.length_unit == "m" && model.length_unit != "m" {
        // The model says its unit; read the URDF in it unless told otherwise.
        opts.length_unit = Some(model.length_unit.clone());
    }
    let text = std::fs::read_to_string(nominal)
        .with_context(|| format!("reading {}", nominal.display()))?;
    let (_, chain) = urdf::parse_urdf(&text, &nominal.display().to_string(), &opts)?;
    for (flag, v) in [
        ("--max-deviation", a.max_deviation),
        ("--max-angle", a.max_angle),
    ] {
        if let Some(x) = v {
            if x.is_nan() || x <= 0.0 {
                bail!("{flag} {x}: must be a positive number");
            }
        }
    }
    let bounds = urdf::ExportOptions {
        max_deviation: a.max_deviation,
        max_angle: a.max_angle.map(f64::to_radians),
    };
    let out = match urdf::export_urdf(&text, &chain, &model, &bounds) {
        Ok(out) => out,
        Err(e @ urdf::ExportError::NotACalibration { .. }) => bail!(
            "writing {what} into {}: {e} (if it is one, allow more with --max-deviation or --max-angle)",
            nominal.display()
        ),
        Err(e) => {
            return Err(e).with_context(|| format!("writing {what} into {}", nominal.display()))
        }
    };
    let overlay_path = a
        .overlay
        .clone()
        .unwrap_or_else(|| a.out.with_extension("overlay.json"));
    super::write_file(&a.out, &out.urdf)?;
    super::write_file(
        &overlay_path,
        &(serde_json::to_string_pretty(&out.overlay)? + "\n"),
    )?;
    let d = &out.deviation;
    let unit = &model.length_unit;
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "format": "poe-calib-export/1", "generated": false,
                "out": a.out, "overlay": overlay_path, "tool_link": out.overlay.tool_link,
                "joints": out.overlay.joints, "base": out.overlay.base,
                "error_without_overlay": out.error_without_overlay, "length_unit": unit,
                "deviation": {
                    "tool_position": d.tool_position, "tool_angle_deg": d.tool_angle.to_degrees(),
                    "axis_angle_deg": d.axis_angle.to_degrees(), "axis_distance": d.axis_distance,
                    "max_deviation": d.max_deviation, "max_angle_deg": d.max_angle.to_degrees(),
                },
            }))?
        );
    } else {
        println!(
            "wrote {} (joint origins corrected, tool frame on link {}) and {}",
            a.out.display(),
            out.overlay.tool_link,
            overlay_path.display()
        );
        for j in &out.overlay.joints {
            println!(
                "  {:<16} gain {:.6}  offset {:+.3e}",
                j.name, j.gain, j.offset
            );
        }
        if out.overlay.base.is_some() {
            println!("  the robot's base in the instrument's frame is in the overlay (base)");
        }
        println!(
            "against the nominal URDF: tool {:.4} {unit} and {:.3} deg off, axes within {:.3} deg and {:.4} {unit} (bounds {:.4} {unit}, {:.1} deg)",
            d.tool_position,
            d.tool_angle.to_degrees(),
            d.axis_angle.to_degrees(),
            d.axis_distance,
            d.max_deviation,
            d.max_angle.to_degrees()
        );
        println!(
            "without the overlay (unit gains, no offsets) the corrected URDF is off by up to {:.4} {} in tool position",
            out.error_without_overlay, unit
        );
    }
    Ok(())
}
