//! `poe-calib report --robot R`: a robot's accuracy record over time, from a running daemon, as a
//! self-contained HTML page: every check batch's position RMS and largest error, the versions
//! they were scored against (a new version is marked where it starts), the points scored while
//! the robot was drifting, and the drift threshold in force; then the history with each
//! version's reason and a table of the points.

use super::report::{esc, pe, svg};
use anyhow::Result;
use plotters::prelude::*;
use poe_calib_proto::wire::{iso_utc, AccuracyPoint, VersionInfo};
use std::fmt::Write as _;
use std::path::Path;

/// The chart: check RMS and max against the check's index (time runs left to right; the
/// table below gives each point's time), versions marked.
fn chart(points: &[AccuracyPoint], threshold: Option<f64>, unit: &str) -> Result<String> {
    let ymax = points
        .iter()
        .map(|p| p.max)
        .chain(threshold)
        .fold(0.0f64, f64::max)
        .max(1e-12)
        * 1.1;
    let n = points.len().max(1) as f64;
    svg((900, 340), |root| {
        let mut c = ChartBuilder::on(root)
            .caption(
                "Check batches against the model then current",
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..n, 0f64..ymax)
            .map_err(pe)?;
        c.configure_mesh()
            .x_desc("check batch (oldest first)")
            .y_desc(format!("position error ({unit})"))
            .draw()
            .map_err(pe)?;
        // A new version starts where the version scored against changes.
        for (i, w) in points.windows(2).enumerate() {
            if w[0].version != w[1].version {
                let x = i as f64 + 1.5;
                c.draw_series(LineSeries::new([(x, 0.0), (x, ymax)], BLACK.mix(0.4)))
                    .map_err(pe)?;
            }
        }
        if let Some(t) = threshold {
            c.draw_series(LineSeries::new([(0.0, t), (n, t)], RED.mix(0.6)))
                .map_err(pe)?
                .label("threshold (current version)")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 12, y)], RED.mix(0.6)));
        }
        c.draw_series(
            points
                .iter()
                .enumerate()
                .map(|(i, p)| Cross::new((i as f64 + 0.5, p.max), 3, RGBColor(150, 150, 150))),
        )
        .map_err(pe)?
        .label("largest error")
        .legend(|(x, y)| Cross::new((x + 6, y), 3, RGBColor(150, 150, 150)));
        c.draw_series(points.iter().enumerate().map(|(i, p)| {
            let color = if p.state == "drifting" { RED } else { BLUE };
            Circle::new((i as f64 + 0.5, p.rms), 3, color.filled())
        }))
        .map_err(pe)?
        .label("RMS (red: drifting)")
        .legend(|(x, y)| Circle::new((x + 6, y), 3, BLUE.filled()));
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(pe)?;
        Ok(())
    })
}

/// The page.
fn page(
    robot: &str,
    points: &[AccuracyPoint],
    history: &[VersionInfo],
    health: &poe_calib_proto::wire::Health,
    unit: &str,
) -> Result<String> {
    let mut h = String::new();
    writeln!(h, "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>poe-calib accuracy record: {r}</title>\n<style>body{{font-family:sans-serif;max-width:960px;margin:2em auto;color:#222}}table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}th{{background:#eee}}td:first-child{{text-align:left}}h2{{border-bottom:1px solid #ccc;margin-top:1.6em}}.note{{color:#555;font-size:90%}}</style></head><body>\n<h1>Accuracy record: {r}</h1>\n<p>Health <b>{state}</b>; {n} check batch(es) kept; threshold {t}. Written by poe-calib {ver}.</p>",
        r = esc(robot),
        state = esc(&health.state),
        n = points.len(),
        t = health.threshold.map_or("none (uncalibrated)".into(), |t| format!("{t:.4} {unit}")),
        ver = env!("CARGO_PKG_VERSION"),
    )?;
    if points.is_empty() {
        writeln!(
            h,
            "<p>No check batches yet: push some with <code>poe-calib push --check</code>.</p>"
        )?;
    } else {
        writeln!(h, "{}", chart(points, health.threshold, unit)?)?;
    }
    writeln!(h, "<h2>Versions</h2>\n<table><tr><th>version</th><th>reason</th><th>created (UTC)</th><th>samples</th><th>fit RMS</th><th>latest check RMS</th><th>current</th></tr>")?;
    let f = |x: Option<f64>| x.map_or("-".into(), super::sig4);
    for v in history {
        writeln!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            v.version,
            esc(&v.reason),
            iso_utc(v.created_unix),
            v.samples,
            f(v.rms_position),
            f(v.check_rms),
            if v.current { "*" } else { "" }
        )?;
    }
    writeln!(h, "</table>\n<h2>Check batches</h2>\n<table><tr><th>time (UTC)</th><th>version</th><th>samples</th><th>RMS</th><th>mean</th><th>max</th><th>rotation RMS (mrad)</th><th>state after</th></tr>")?;
    for p in points {
        writeln!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.4}</td><td>{:.4}</td><td>{:.4}</td><td>{}</td><td>{}</td></tr>",
            iso_utc(p.unix),
            p.version,
            p.count,
            p.rms,
            p.mean,
            p.max,
            p.rotation_rms.map_or("-".into(), |r| format!("{:.3}", r * 1e3)),
            esc(&p.state)
        )?;
    }
    writeln!(h, "</table>\n<p class=\"note\">Mean is ISO 9283's distance accuracy with each pose attained once; repeatability needs repeated poses and is not computed from checks.</p></body></html>")?;
    Ok(h)
}

/// Runs `report --robot`.
pub fn run(robot: &str, ns: &super::remote::Ns, out: &Path, json: bool) -> Result<()> {
    let c = super::remote::connect(ns)?;
    let r = c.robot(robot)?;
    let points = r.accuracy()?;
    let history = r.history()?;
    let status = r.status()?;
    let (_, model) = r.model(None)?;
    let unit = model.length_unit.clone();
    super::write_file(out, &page(robot, &points, &history, &status.health, &unit)?)?;
    let drifting = points.iter().filter(|p| p.state == "drifting").count();
    if json {
        super::print_json(
            "poe-calib-accuracy-report/1",
            &serde_json::json!({
                "out": out, "robot": robot, "health": status.health, "points": points.len(),
                "drifting_points": drifting, "versions": history.len(),
            }),
        )?;
    } else {
        println!(
            "wrote {} ({} check batches, {drifting} while drifting, {} versions; health {})",
            out.display(),
            points.len(),
            history.len(),
            status.health.state
        );
    }
    Ok(())
}
