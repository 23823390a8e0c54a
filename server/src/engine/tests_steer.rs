//! Steering and trusting the estimate: held parameter groups, levels and priors, robust
//! losses, the minimum-norm step of an under-determined solve, cross-validation and the
//! verdict.

use super::*;
use poe_calib_client::{simulate, Noise, SimConfig};
use poe_calib_proto::builtin;
use poe_calib_proto::{MeasurementSet, PoeModel};

fn sim(truth: &PoeModel, poses: usize, noise: Noise, seed: u64) -> MeasurementSet {
    simulate(
        truth,
        &SimConfig {
            poses,
            noise,
            seed,
            ..Default::default()
        },
    )
}

fn paper() -> Noise {
    SimConfig::default().noise
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn gains_fixed() -> SolveOptions {
    SolveOptions {
        fixed: Fixed {
            gains: true,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// The Puma's truth with every gain set back to the nominal's (axes still tilted and offset).
fn truth_with_nominal_gains() -> PoeModel {
    let nominal = builtin::puma560_nominal();
    let mut t = builtin::puma560_actual();
    for (j, n) in t.joints.iter_mut().zip(&nominal.joints) {
        j.set_gain(n.gain());
    }
    t
}

#[test]
fn holding_the_gains_wins_when_they_are_nominal_and_loses_when_they_are_not() {
    let nominal = builtin::puma560_nominal();
    let median_distance = |truth: &PoeModel, opts: &SolveOptions| {
        median(
            (0..30)
                .map(|seed| {
                    let data = sim(truth, 20, paper(), 500 + seed);
                    calibrate(&nominal, &data, opts)
                        .unwrap()
                        .model
                        .zero_pose_distance(truth)
                })
                .collect(),
        )
    };
    let free = SolveOptions::default();
    let same = truth_with_nominal_gains();
    let (held, freed) = (
        median_distance(&same, &gains_fixed()),
        median_distance(&same, &free),
    );
    assert!(held < freed, "true gains nominal: held {held} vs free {freed}");
    let actual = builtin::puma560_actual();
    let (held, freed) = (
        median_distance(&actual, &gains_fixed()),
        median_distance(&actual, &free),
    );
    assert!(freed < held, "true gains off nominal: free {freed} vs held {held}");
}

#[test]
fn held_parameters_leave_the_estimate_exactly() {
    let nominal = builtin::puma560_nominal();
    let truth = builtin::puma560_actual();
    let data = sim(&truth, 20, Noise::None, 3);
    let cal = calibrate(&nominal, &data, &gains_fixed()).unwrap();
    for (j, n) in cal.model.joints.iter().zip(&nominal.joints) {
        assert!((j.gain() - n.gain()).abs() <= 1e-14, "{} vs {}", j.gain(), n.gain());
    }
    // 36 free directions less one gain per joint.
    assert_eq!(cal.report.problem.free, 30);
    assert_eq!(cal.report.problem.rank, 30);
    assert_eq!(cal.report.held, vec!["gains".to_string()]);

    // A joint's whole screw and half of M.
    let opts = SolveOptions {
        fixed: Fixed {
            joints: vec![1],
            home_rotation: true,
            ..Default::default()
        },
        ..Default::default()
    };
    let cal = calibrate(&nominal, &data, &opts).unwrap();
    assert_eq!(cal.model.joints[1].screw, nominal.joints[1].screw);
    assert_eq!(cal.model.home.rot, nominal.home.rot);
    assert_ne!(cal.model.home.trans, nominal.home.trans);
    assert!(cal
        .report
        .parameters
        .iter()
        .all(|p| !p.name.starts_with("joint2.")));
    assert_eq!(cal.report.problem.free, 36 - 5 - 3);
    let opts = SolveOptions {
        fixed: Fixed {
            home_position: true,
            ..Default::default()
        },
        ..Default::default()
    };
    let cal = calibrate(&nominal, &data, &opts).unwrap();
    assert_eq!(cal.model.home.trans, nominal.home.trans);
    assert_ne!(cal.model.home.rot, nominal.home.rot);
    // Noise-free data of a truth whose M differs: the held half costs fit, so the fit is not
    // exact, but every iteration kept M's translation.
    assert!(cal.report.after.position_rms > 0.0);
}

#[test]
fn an_under_determined_solve_never_moves_the_model_where_the_data_say_nothing() {
    let nominal = builtin::puma560_nominal();
    let truth = builtin::puma560_actual();
    let d0 = nominal.zero_pose_distance(&truth);
    // Five full poses give 30 rows for 36 free directions: the fit interpolates the noise
    // (10 mrad half-width on each rotation component) through the identifiable directions, so
    // the unmeasured pose at zero can end a little further from the truth than the nominal's
    // (measured: 13 of 200 seeds, at most 1.55x; two among these 30, at 1.12x and 1.14x);
    // every held-out error is lower than the nominal's (200 of 200).
    let mut worse = Vec::new();
    for seed in 0..30 {
        let data = sim(&truth, 5, paper(), 900 + seed);
        let held_out = sim(&truth, 50, Noise::None, 20_000 + seed);
        let cal = calibrate(&nominal, &data, &SolveOptions::default()).unwrap();
        assert_eq!(cal.report.termination, Termination::RankDeficient);
        assert!(!cal.report.unidentifiable.is_empty());
        let d = cal.model.zero_pose_distance(&truth);
        if d > d0 {
            worse.push(d / d0);
        }
        let (e, e0) = (
            error_stats(&cal.model, &held_out).position_rms,
            error_stats(&nominal, &held_out).position_rms,
        );
        assert!(e <= e0, "seed {seed}: held-out rms {e} > nominal's {e0}");
    }
    assert!(
        worse.len() <= 2 && worse.iter().all(|&r| r < 1.25),
        "zero-pose distance worse than the nominal's in {worse:?}"
    );
}
