//! The verdict on a solve: is the model fit for use, why, and what to do next.
//!
//! Not usable when the solve did not converge, when some directions cannot be identified
//! (rank deficient: the model is exact only in what the data showed), when samples beyond the
//! outlier threshold stayed in a least-squares fit, when held-out samples are predicted worse
//! than by the initial model, or when cross-validation shows the nominal (registered the same
//! way) predicting better. A sigma the variance factors show to be wrong is reported with its
//! factor (the intervals are off by it) without making the model unusable: the estimate is the
//! same, only its stated uncertainty is not.

use poe_calib_proto::{MeasurementSet, Target};

use super::report::{SolveReport, Termination, Verdict};
use super::steer::mm_per_unit;

/// The commands the next steps are phrased with.
#[derive(Clone, Debug)]
pub struct Commands {
    /// A plan command for this robot and its samples, to which `--count K` is appended (e.g.
    /// `poe-calib plan --model nominal.json --samples data.json --out more.json`).
    pub plan: String,
    /// The command that produced the report, to which flags are appended.
    pub rerun: String,
    /// The model's length unit.
    pub unit: String,
}

/// A length in the model's `unit`, printed in mm or um (or m past a metre).
pub fn length(x: f64, unit: &str) -> String {
    let mm = x * mm_per_unit(unit);
    let a = mm.abs();
    if !mm.is_finite() {
        format!("{x}")
    } else if a >= 1000.0 {
        format!("{:.3} m", mm / 1000.0)
    } else if a >= 1.0 {
        format!("{mm:.3} mm")
    } else {
        format!("{:.1} um", mm * 1000.0)
    }
}

/// An angle in rad, printed in urad, mrad or degrees.
pub fn angle(rad: f64) -> String {
    let a = rad.abs();
    if !rad.is_finite() {
        format!("{rad}")
    } else if a >= 0.1 {
        format!("{:.3} deg", rad.to_degrees())
    } else if a >= 1e-3 {
        format!("{:.3} mrad", rad * 1e3)
    } else {
        format!("{:.1} urad", rad * 1e6)
    }
}

/// `command` without the flags `drop` and their values (as `--flag value` or `--flag=value`).
fn without(command: &str, drop: &[&str]) -> String {
    let mut out = Vec::new();
    let mut words = command.split(' ');
    while let Some(w) = words.next() {
        if drop.contains(&w) {
            words.next();
        } else if !drop.iter().any(|d| w.starts_with(&format!("{d}="))) {
            out.push(w);
        }
    }
    out.join(" ")
}

/// How many distinct points on the tool the samples measure (0 when every sample is a full
/// pose).
fn tool_points(data: &MeasurementSet) -> usize {
    let mut points: Vec<[f64; 3]> = Vec::new();
    let mut named = std::collections::BTreeSet::new();
    for s in &data.samples {
        match &s.target {
            Target::Pose(_) => {}
            Target::Position { point, .. } => {
                let p = [point.x, point.y, point.z];
                if !points.contains(&p) {
                    points.push(p);
                }
            }
            Target::Named { target, .. } => {
                named.insert(*target);
            }
        }
    }
    points.len() + named.len()
}

/// The solve's own end: converged, or why not (rank deficiency with what to measure next).
fn termination(v: &mut Verdict, report: &SolveReport, data: &MeasurementSet, cmd: &Commands) {
    let p = &report.problem;
    match report.termination {
        Termination::Converged => {}
        Termination::RankDeficient => {
            v.usable = false;
            let missing = p.free.saturating_sub(p.rank);
            v.reasons.push(format!(
                "{missing} of {} free directions cannot be identified from {} samples; \
                 they were left at their initial values",
                p.free, p.samples
            ));
            let one_point = p.pose_samples == 0 && tool_points(data) <= 1;
            let orientation = report
                .unidentifiable
                .iter()
                .any(|d| d.contains("home.w") || d.contains("home.v"));
            if one_point && orientation {
                v.reasons.push(format!(
                    "one point on the tool cannot show the tool's orientation: the measured \
                     point's positions are predicted (fit {} RMS), the orientation of the tool \
                     frame is not",
                    length(report.after.position_rms, &cmd.unit)
                ));
                v.next_steps.push(format!(
                    "measure three or more points on the tool at each configuration (tool \
                     points or named targets), or full poses; plan them with `{} --tool-points \
                     \"x,y,z;x,y,z;x,y,z\"`",
                    cmd.plan
                ));
                // Only the orientation is missing: more configurations of the same point, or
                // fewer parameters, cannot show it.
                if missing <= 3 {
                    return;
                }
            }
            let rows = if p.samples > 0 {
                (p.rows as f64 / p.samples as f64).max(1.0)
            } else {
                6.0
            };
            let more = ((missing as f64 / rows).ceil() as usize * 2).max(5);
            v.next_steps.push(format!(
                "measure {more} more configurations chosen to fill what is missing: `{} --count {more}`",
                cmd.plan
            ));
            v.next_steps.push(format!(
                "or fit fewer parameters: `{} --level offsets` (joint offsets and the base and \
                 tool frames), or pull toward the nominal with `{} --prior`",
                cmd.rerun, cmd.rerun
            ));
        }
        Termination::MaxIterations => {
            v.usable = false;
            v.reasons.push(format!(
                "the solve stopped at its iteration limit after {} iterations without converging",
                report.iterations
            ));
            v.next_steps.push(
                "check that the data and the model share a length unit and a frame (see the \
                 frame check), then solve again"
                    .into(),
            );
        }
        Termination::Diverged | Termination::Stalled => {
            v.usable = false;
            v.reasons.push(format!("the solve {}", report.message));
            v.next_steps.push(format!(
                "check the data's unit and frame; if the data are in an instrument's frame, \
                 `{} --base estimate`",
                cmd.rerun
            ));
        }
    }
}

/// A stated sigma the residuals contradict; returns whether one does.
fn sigma(v: &mut Verdict, report: &SolveReport, cmd: &Commands) -> bool {
    let (p, unit) = (&report.problem, cmd.unit.as_str());
    let mut sigma_off = false;
    // A stated sigma the residuals contradict. A few gross errors inflate the variance factors
    // as much as a wrong sigma does; they are told apart by how many samples stand out (a
    // wrong sigma makes most of them outliers), and a few are dealt with first.
    let few_outliers = !report.outliers.is_empty() && 4 * report.outliers.len() <= p.samples;
    if !(report.variance_factors.applied || few_outliers && report.robust.is_none()) {
        let vf = &report.variance_factors;
        let w = &report.weights;
        let ratio = |f: Option<f64>| f.map(|f| f.max(0.0).sqrt());
        let (rp, rr) = (ratio(vf.position), ratio(vf.rotation));
        let off = |r: Option<f64>| r.is_some_and(|r| !(0.5..=2.0).contains(&r));
        for (what, r, shown) in [
            ("position", rp, length(w.sigma_position, unit)),
            ("rotation", rr, angle(w.sigma_rotation)),
        ] {
            if let (true, Some(r)) = (off(r), r) {
                v.reasons.push(format!(
                    "the {what} residuals are {r:.2}x the stated sigma ({shown}): the intervals \
                     are {r:.2}x too {}",
                    if r > 1.0 { "narrow" } else { "wide" }
                ));
            }
        }
        sigma_off = off(rp) || off(rr);
        if sigma_off {
            let sp = w.sigma_position * rp.filter(|_| off(rp)).unwrap_or(1.0);
            let sr = w.sigma_rotation * rr.filter(|_| off(rr)).unwrap_or(1.0);
            v.next_steps.push(format!(
                "state the sigmas the residuals show (position {}, rotation {}): `{} --sigma-pos \
                 {sp:.4} --sigma-rot {sr:.6}`, or leave them out to have them estimated",
                length(sp, unit),
                angle(sr),
                without(&cmd.rerun, &["--sigma-pos", "--sigma-rot"])
            ));
        }
    }
    sigma_off
}

/// Outliers left in a least-squares fit, and samples excluded as outliers.
fn outliers(v: &mut Verdict, report: &SolveReport, cmd: &Commands, sigma_off: bool) {
    let p = &report.problem;
    if !report.outliers.is_empty() && report.robust.is_none() && sigma_off {
        v.reasons.push(format!(
            "{} samples lie beyond {} sigmas, but of a sigma the residuals contradict: state \
             the right sigma before judging them",
            report.outliers.len(),
            report.outlier_threshold
        ));
    } else if !report.outliers.is_empty() && report.robust.is_none() {
        v.usable = false;
        let list: Vec<String> = report
            .outliers
            .iter()
            .take(8)
            .map(|o| o.sample.to_string())
            .collect();
        v.reasons.push(format!(
            "{} samples lie beyond {} sigmas (samples {}{}) and pull the least-squares fit",
            report.outliers.len(),
            report.outlier_threshold,
            list.join(", "),
            if report.outliers.len() > 8 {
                ", ..."
            } else {
                ""
            }
        ));
        v.next_steps.push(format!(
            "solve again without them: `{} --exclude-outliers`, or down-weight them with `{} --loss huber`",
            cmd.rerun, cmd.rerun
        ));
    }
    if !report.excluded.is_empty() {
        v.reasons.push(format!(
            "{} samples were excluded as outliers; every figure is of the other {}",
            report.excluded.len(),
            p.samples
        ));
    }
}

/// Held-out samples, when validated.
fn validation(v: &mut Verdict, report: &SolveReport, cmd: &Commands) {
    let unit = cmd.unit.as_str();
    if let Some(val) = &report.validation {
        let (c, i) = (val.calibrated.position_rms, val.initial.position_rms);
        if c > i {
            v.usable = false;
            v.reasons.push(format!(
                "held-out samples are predicted worse than by the initial model ({} against {})",
                length(c, unit),
                length(i, unit)
            ));
        } else if c > 2.0 * report.after.position_rms.max(f64::MIN_POSITIVE) && c > 0.0 {
            v.reasons.push(format!(
                "the held-out error ({}) is {:.1}x the fit's ({}): the model fits its own samples \
                 better than it predicts others",
                length(c, unit),
                c / report.after.position_rms.max(f64::MIN_POSITIVE),
                length(report.after.position_rms, unit)
            ));
        }
    }
}

/// Cross-validation against the nominal, and what predicted best.
fn cross_validation(v: &mut Verdict, report: &SolveReport, cmd: &Commands) {
    let unit = cmd.unit.as_str();
    if let Some(cv) = &report.cross_validation {
        let find = |n: &str| cv.candidates.iter().find(|c| c.name == n);
        if let (Some(chosen), Some(nominal)) = (find("chosen"), find("nominal")) {
            if chosen.position_rms > nominal.position_rms {
                v.usable = false;
                v.reasons.push(format!(
                    "in {}-fold cross-validation this model predicts held-out samples worse than \
                     the nominal does ({} against {} RMS)",
                    cv.folds,
                    length(chosen.position_rms, unit),
                    length(nominal.position_rms, unit)
                ));
            }
            if let Some(best) = find(&cv.best) {
                if best.name == "nominal" {
                    v.next_steps.push(
                        "keep the nominal model (registered into the measurement frame): no \
                         calibration tried predicts better from these samples; measure more \
                         configurations"
                            .into(),
                    );
                } else if best.name != "chosen" && best.position_rms < 0.95 * chosen.position_rms {
                    v.next_steps.push(format!(
                        "{} predicts best ({} held-out RMS against {}): `{} {}`",
                        best.name,
                        length(best.position_rms, unit),
                        length(chosen.position_rms, unit),
                        cmd.rerun,
                        best.flags
                    ));
                }
            }
        }
    }
}

/// The verdict on `report`, a solve of `data`.
pub fn verdict(report: &SolveReport, data: &MeasurementSet, cmd: &Commands) -> Verdict {
    let mut v = Verdict {
        usable: true,
        reasons: Vec::new(),
        next_steps: Vec::new(),
    };
    termination(&mut v, report, data, cmd);
    let sigma_off = sigma(&mut v, report, cmd);
    outliers(&mut v, report, cmd, sigma_off);
    validation(&mut v, report, cmd);
    cross_validation(&mut v, report, cmd);
    let unit = cmd.unit.as_str();
    if v.usable {
        v.reasons.insert(
            0,
            format!(
                "converged with every free direction identified; fit {} RMS{}",
                length(report.after.position_rms, unit),
                report
                    .after
                    .rotation_rms
                    .map_or(String::new(), |r| format!(", {} RMS", angle(r)))
            ),
        );
        if report.validation.is_none() && report.cross_validation.is_none() {
            v.next_steps.push(format!(
                "confirm on samples it was not fitted to: `{} --cv 5`",
                cmd.rerun
            ));
        }
    }
    v
}
