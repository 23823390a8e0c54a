//! `poe-calib reproduce fig4`: the paper's Fig. 4 learning curve, for its own residual and for the
//! tool-frame residual, as a table and an SVG.
//!
//! Protocol (paper section 4, details in docs/METHOD.md): the Puma's actual
//! model (Fig. 3, v3x corrected) generates 1000 poses per seed, joints uniform in [-pi, pi], noise
//! uniform +-1 mm per position component and +-0.01 rad per component of log R. The nominal model
//! is calibrated from the first m of them, and the error is the zero-pose distance (eq. 4.2).
//! The curves are the median over seeds of:
//! - `paper`: the base-frame residual `log(T_meas T^-1)`, mm and rad unweighted (sigma 1 and 1);
//! - `tool, unweighted`: the tool-frame residual, mm and rad unweighted;
//! - `tool, weighted`: the tool-frame residual weighted by the noise (sigma 1 mm, 0.01 rad), the
//!   product's default.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use plotters::prelude::*;
use poe_calib_client::paper_dataset;
use poe_calib_proto::{builtin, Sigma};
use poe_calib_server::engine::{calibrate, ResidualKind, SolveOptions};
use serde::Serialize;
use std::path::PathBuf;

/// Arguments of `reproduce`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The experiment (only `fig4`).
    #[arg(value_parser = ["fig4"])]
    experiment: String,
    /// Number of seeds (independent data sets) to take medians over.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    seeds: u64,
    /// First seed (seeds run from here on): another range is an independent data stream.
    #[arg(long, default_value_t = 1)]
    first_seed: u64,
    /// Write the curves as an SVG here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Largest m to include (the table goes 1..20, 50, 100, 1000).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    max_m: u64,
    /// Print the table as JSON.
    #[arg(long)]
    json: bool,
}

/// One row of the Fig. 4 table: medians of the zero-pose distance.
#[derive(Serialize, Debug, Clone)]
struct Row {
    m: usize,
    uncalibrated: f64,
    paper: f64,
    tool_unweighted: f64,
    tool_weighted: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn run(a: Args) -> Result<()> {
    let truth = builtin::puma560_actual();
    let nominal = builtin::puma560_nominal();
    let ms: Vec<usize> = (1..=20)
        .chain([50, 100, 1000])
        .filter(|&m| m as u64 <= a.max_m)
        .collect();
    let unweighted = Some(Sigma {
        position: 1.0,
        rotation: 1.0,
    });
    let variants = [
        SolveOptions {
            residual: ResidualKind::Spatial,
            sigma: unweighted,
            ..Default::default()
        },
        SolveOptions {
            residual: ResidualKind::Tool,
            sigma: unweighted,
            ..Default::default()
        },
        SolveOptions::default(),
    ];
    let uncal = nominal.zero_pose_distance(&truth);
    let mut dist = vec![vec![Vec::new(); variants.len()]; ms.len()];
    // Solves that met no convergence criterion (iteration limit, divergence, stall), per variant.
    let mut unconverged = [0usize; 3];
    let bar = ProgressBar::new(a.seeds * (ms.len() * variants.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} {bar:40} {pos}/{len} solves {elapsed} (eta {eta})")
            .expect("valid template"),
    );
    bar.set_prefix("fig4");
    let max_m = *ms.last().unwrap_or(&1);
    let Some(end) = a.first_seed.checked_add(a.seeds) else {
        anyhow::bail!(
            "--first-seed {} + --seeds {} overflows",
            a.first_seed,
            a.seeds
        );
    };
    for seed in a.first_seed..end {
        let all = paper_dataset(max_m, seed);
        for (i, &m) in ms.iter().enumerate() {
            let data = all.prefix(m);
            for (k, opts) in variants.iter().enumerate() {
                let cal = calibrate(&nominal, &data, opts).context("fig4 solve")?;
                if cal.report.criterion.is_none() {
                    unconverged[k] += 1;
                }
                dist[i][k].push(cal.model.zero_pose_distance(&truth));
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    let rows: Vec<Row> = ms
        .iter()
        .zip(dist)
        .map(|(&m, d)| {
            let mut it = d.into_iter().map(median);
            Row {
                m,
                uncalibrated: uncal,
                paper: it.next().unwrap_or(f64::NAN),
                tool_unweighted: it.next().unwrap_or(f64::NAN),
                tool_weighted: it.next().unwrap_or(f64::NAN),
            }
        })
        .collect();
    if a.json {
        super::print_json(
            "poe-calib-fig4/1",
            &serde_json::json!({
                "experiment": "fig4",
                "seeds": a.seeds,
                "rows": rows,
                "unconverged": {
                    "paper": unconverged[0],
                    "tool_unweighted": unconverged[1],
                    "tool_weighted": unconverged[2],
                },
                "solves_per_column": a.seeds as usize * ms.len(),
            }),
        )?;
    } else {
        println!(
            "Fig. 4: median zero-pose distance (eq. 4.2) over {} seeds, Puma 560, paper noise",
            a.seeds
        );
        println!(
            "{:>5} {:>13} {:>13} {:>17} {:>15}",
            "m", "uncalibrated", "paper", "tool unweighted", "tool weighted"
        );
        for r in &rows {
            println!(
                "{:>5} {:>13.3} {:>13.3} {:>17.3} {:>15.3}",
                r.m, r.uncalibrated, r.paper, r.tool_unweighted, r.tool_weighted
            );
        }
        println!(
            "solves that met no convergence criterion (of {} per column): paper {}, tool unweighted {}, tool weighted {}",
            a.seeds as usize * ms.len(),
            unconverged[0],
            unconverged[1],
            unconverged[2]
        );
    }
    if let Some(p) = &a.out {
        draw(p, &rows, a.seeds)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn draw(path: &std::path::Path, rows: &[Row], seeds: u64) -> Result<()> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (820, 520)).into_drawing_area();
        root.fill(&WHITE)?;
        let max_m = rows.last().map_or(1, |r| r.m) as f64;
        let ymin = rows
            .iter()
            .flat_map(|r| [r.paper, r.tool_unweighted, r.tool_weighted])
            .filter(|x| x.is_finite() && *x > 0.0)
            .fold(f64::INFINITY, f64::min)
            .max(1e-3)
            * 0.7;
        // No finite point at all (cannot happen with m >= 1 and seeds >= 1): draw an empty axis.
        let ymin = if ymin.is_finite() { ymin } else { 1e-3 };
        let ymax = rows
            .iter()
            .flat_map(|r| [r.paper, r.tool_unweighted, r.tool_weighted, r.uncalibrated])
            .filter(|x| x.is_finite())
            .fold(1.0, f64::max)
            * 1.5;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("POE calibration of the Puma 560 (paper Fig. 4), median of {seeds} seeds"),
                ("sans-serif", 18),
            )
            .margin(12)
            .margin_right(28)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((1f64..max_m.max(2.0)).log_scale(), (ymin..ymax).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("number of measurements m")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y}"))
            .y_desc("zero-pose distance (mm, rad)")
            .draw()?;
        let series = [
            (
                "uncalibrated",
                RGBColor(128, 128, 128),
                Box::new(|r: &Row| r.uncalibrated) as Box<dyn Fn(&Row) -> f64>,
            ),
            (
                "paper residual log(T_meas T^-1), unweighted",
                RED,
                Box::new(|r: &Row| r.paper),
            ),
            (
                "tool-frame residual, unweighted",
                BLUE,
                Box::new(|r: &Row| r.tool_unweighted),
            ),
            (
                "tool-frame residual, noise-weighted (default)",
                RGBColor(0, 140, 0),
                Box::new(|r: &Row| r.tool_weighted),
            ),
        ];
        for (name, color, f) in series {
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .map(|r| (r.m as f64, f(r)))
                .filter(|(_, y)| y.is_finite() && *y > 0.0)
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
        root.present()?;
    }
    super::write_file(path, &svg)
}
