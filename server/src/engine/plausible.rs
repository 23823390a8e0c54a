//! Plausibility of measurements for a model: the scale of the positions against the arm's, and
//! joint values against the joint limits. Catches data in another unit than the model's (metres
//! against millimetres, degrees against radians) before a solve "converges" to a robot a thousand
//! times too small.

use poe_calib_proto::{JointKind, MeasurementSet, PoeModel};

/// Measured positions whose spread differs from the model's predicted spread by more than this
/// factor (either way) are implausible: a wrong unit is a factor of 10 or more, while a nominal
/// model's errors change the spread by a few per cent.
pub const SCALE_FACTOR_LIMIT: f64 = 3.0;

/// Joint values beyond a joint's limits by more than this fraction of its range are
/// implausible (controllers log a little past their soft limits; a unit error is far beyond).
pub const LIMIT_MARGIN: f64 = 0.1;

/// One reason the data do not look like measurements of this model, with its likely cause.
#[derive(Clone, Debug, PartialEq)]
pub struct Implausible {
    /// The quantity (`positions`, `samples[12].q[3]`).
    pub field: String,
    /// What is wrong and what probably caused it.
    pub message: String,
}

/// Checks `data` (already in the model's unit, if the file stated one) against `model`.
pub fn plausibility(model: &PoeModel, data: &MeasurementSet) -> Vec<Implausible> {
    let mut out = Vec::new();
    let u = &model.length_unit;
    // Position scale: the RMS distance from the centroid, measured against predicted at the same
    // joint values (frame-independent, so data in an instrument's frame are judged alike).
    let points = data.target_points(model);
    let mut robot = model.clone();
    robot.base = poe_calib_proto::Se3::IDENTITY;
    let pred: Vec<_> = (0..data.samples.len())
        .map(|i| data.predicted_point(&robot, i, &points))
        .collect();
    let meas: Vec<_> = data
        .samples
        .iter()
        .map(|s| match &s.target {
            poe_calib_proto::Target::Pose(t) => t.trans,
            t => t.position().unwrap_or_default(),
        })
        .collect();
    let spread = |v: &[nalgebra::Vector3<f64>]| {
        let c = v.iter().sum::<nalgebra::Vector3<f64>>() / v.len().max(1) as f64;
        (v.iter().map(|p| (p - c).norm_squared()).sum::<f64>() / v.len().max(1) as f64).sqrt()
    };
    let (sp, sm) = (spread(&pred), spread(&meas));
    if data.samples.len() >= 3 && sp > 0.0 {
        let f = sm / sp;
        if !(1.0 / SCALE_FACTOR_LIMIT..=SCALE_FACTOR_LIMIT).contains(&f) {
            let guess = unit_guess(f, u);
            out.push(Implausible {
                field: "positions".into(),
                message: format!(
                    "the measured positions spread {sm:.4} {u} about their centre, but the model predicts \
                     {sp:.1} {u} at the same joint values: {f:.3e} times the arm's scale{guess}"
                ),
            });
        }
    }
    // Joint values against the limits.
    for (k, j) in model.joints.iter().enumerate() {
        let [lo, hi] = j.limits;
        let margin = LIMIT_MARGIN * (hi - lo);
        let Some((i, x)) = (0..data.samples.len())
            .map(|i| (i, data.q(i)[k]))
            .filter(|(_, x)| *x < lo - margin || *x > hi + margin)
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        else {
            continue;
        };
        let outside = (0..data.samples.len())
            .filter(|&i| {
                let x = data.q(i)[k];
                x < lo - margin || x > hi + margin
            })
            .count();
        let name = model.joint_label(k);
        let unit = if j.kind == JointKind::Prismatic {
            u.as_str()
        } else {
            "rad"
        };
        let hint = if j.kind != JointKind::Prismatic && x.abs() > std::f64::consts::TAU {
            "; the values look like degrees: convert them to radians (import-data --angle-unit deg)"
                .to_string()
        } else if j.kind == JointKind::Prismatic {
            format!("; are they in another length unit than {u}? state it as the file's \"length_unit\"")
        } else {
            String::new()
        };
        out.push(Implausible {
            field: format!("samples[{i}].q[{k}]"),
            message: format!(
                "joint {name} is at {x} {unit}, far outside its limits [{lo}, {hi}] ({outside} of {} samples are){hint}",
                data.samples.len()
            ),
        });
    }
    out
}

/// A likely unit mix-up for a scale factor `f` (data over model), as advice.
fn unit_guess(f: f64, model_unit: &str) -> String {
    let per = |u: &str| poe_calib_proto::formats::unit_metres(u);
    let Some(m) = per(model_unit) else {
        return String::new();
    };
    for u in poe_calib_proto::formats::LENGTH_UNITS {
        let ratio = m / per(u).unwrap();
        if u != &model_unit && (f / ratio).ln().abs() < 3.0f64.ln() {
            return format!(
                "; the data look like {u}: state \"length_unit\": \"{u}\" in the file (or import-data --length-unit {u}) and they are converted"
            );
        }
    }
    "; are they in the model's length unit?".into()
}

#[cfg(test)]
mod tests {
    use super::*;
    use poe_calib_client::{simulate, SimConfig};
    use poe_calib_proto::builtin;

    #[test]
    fn metres_and_degrees_against_a_millimetre_model_are_named() {
        let model = builtin::puma560_nominal();
        let data = simulate(
            &builtin::puma560_actual(),
            &SimConfig {
                poses: 20,
                ..Default::default()
            },
        );
        assert!(plausibility(&model, &data).is_empty());
        let mut metres = data.clone();
        metres.scale_lengths(1e-3, &[false; 6]);
        let p = plausibility(&model, &metres);
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(p[0].message.contains("look like m:"), "{}", p[0].message);
        let mut degrees = data.clone();
        for s in &mut degrees.samples {
            for q in &mut s.q[..6] {
                *q = q.to_degrees();
            }
        }
        let p = plausibility(&model, &degrees);
        assert!(
            !p.is_empty() && p.iter().all(|x| x.message.contains("look like degrees")),
            "{p:?}"
        );
        assert!(p[0].field.starts_with("samples["));
    }
}
