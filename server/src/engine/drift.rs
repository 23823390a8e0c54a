//! Drift watch: scores small check batches of a calibrated robot against its current model and
//! decides, by a sequential test that needs evidence rather than one noisy batch, whether the
//! robot's accuracy still holds. Owns the scores, the test's parameters and its state; the daemon
//! persists the `Detector` and calls `Detector::update` once per batch.
//!
//! The test is a one-sided Page CUSUM for an increase of the position-error variance, on each
//! batch's log-likelihood ratio `LLR = (3n/2) [ (MS/3)(1/s0^2 - 1/s1^2) - ln(s1^2/s0^2) ]`
//! (errors `N(0, s^2 I3)`, `s0^2 = expected^2 / 3` while ok, `s1^2 = threshold^2 / 3` drifting,
//! `MS = rms^2`). By Ville's inequality each start of the test crosses `h = 12` under "ok" with
//! probability at most `e^-12`: at most 0.12 % for any false alarm in 200 batches. A fit's own
//! RMS underestimates what a check sees, which `DriftParams::from_fit` allows for. See
//! `docs/DRIFT.md`.

use super::sample_errors;
use poe_calib_proto::{PoeModel, Sample, Target};

/// The CUSUM decision boundary `h` (nats): designed for a false-alarm rate of at most
/// `e^-12 = 6.1e-6` per batch (average run length at least 1.6e5 batches), at most 0.12 % over
/// 200 batches, while one batch at the threshold (`LLR = 18.6` for 20 samples) still suffices.
pub const CUSUM_H: f64 = 12.0;
/// Expected check RMS over the fit's RMS in [`DriftParams::from_fit`]. A fit's RMS is biased low
/// (mean square by about `1 - p/rows`) and a check's high (`1 + p/rows`, the model's estimation
/// error): checks of the Puma calibrated on 60 poses measure 1.18 times the fit's RMS, on 60
/// positions 1.29 times. With 1.25 both stay below the 1.24 x expected at which the test's
/// log-likelihood ratio turns positive.
pub const FIT_INFLATION: f64 = 1.25;
/// The drifting threshold over the fit's RMS in [`DriftParams::from_fit`]: the check RMS about
/// doubled (1.6 times the inflated expectation).
pub const THRESHOLD_FACTOR: f64 = 2.0;
/// Smallest fit RMS [`DriftParams::from_fit`] uses (length unit): keeps `1/s0^2` finite for a
/// noise-free fit; 1 nm in metres, 1 pm in mm, far below any instrument's resolution.
pub const MIN_FIT_RMS: f64 = 1e-9;

/// Accuracy of one check batch against a model.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CheckScore {
    /// Samples scored (named-target samples are skipped: their place on the tool is unknown).
    pub count: u32,
    /// RMS of the 3-D position error, model's length unit.
    pub rms: f64,
    /// Largest 3-D position error.
    pub max: f64,
    /// Mean 3-D position error (ISO 9283's distance accuracy, each pose attained once).
    pub mean: f64,
    /// RMS rotation error (rad) over pose samples, None when no sample measures rotation.
    pub rotation_rms: Option<f64>,
}

/// Scores `samples` against `model`: per sample the error the calibration report uses
/// ([`sample_errors`]: `|p_meas - p_model|`, `|log(R_model^T R_meas)|`). An empty batch (or one
/// of named targets only) gives `count` 0 and zeros, which [`Detector::update`] ignores.
pub fn score_checks(model: &PoeModel, samples: &[Sample]) -> CheckScore {
    let n = model.dof();
    let (mut count, mut p2, mut sum, mut max) = (0u32, 0.0, 0.0, 0.0f64);
    let (mut r2, mut rotations) = (0.0, 0u32);
    for s in samples {
        if matches!(s.target, Target::Named { .. }) {
            continue;
        }
        let (ep, er) = sample_errors(model, &s.q[..n], s, &[]);
        count += 1;
        p2 += ep * ep;
        sum += ep;
        max = max.max(ep);
        if let Some(er) = er {
            r2 += er * er;
            rotations += 1;
        }
    }
    let c = f64::from(count.max(1));
    CheckScore {
        count,
        rms: (p2 / c).sqrt(),
        max,
        mean: sum / c,
        rotation_rms: (rotations > 0).then(|| (r2 / f64::from(rotations)).sqrt()),
    }
}

/// What the test compares against.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriftParams {
    /// Expected 3-D position RMS of a check while the calibration holds (the fit's own RMS, >0).
    pub expected_rms: f64,
    /// 3-D position RMS beyond which the robot counts as drifting (> expected_rms).
    pub threshold: f64,
}

impl DriftParams {
    /// The default from a fit's position RMS `f` (`max(f, MIN_FIT_RMS)`): checks expected at
    /// `FIT_INFLATION * f = 1.25 f` (the out-of-sample error), drifting at
    /// `THRESHOLD_FACTOR * f = 2 f`.
    pub fn from_fit(fit_rms: f64) -> DriftParams {
        let f = fit_rms.max(MIN_FIT_RMS);
        DriftParams::with_threshold(FIT_INFLATION * f, THRESHOLD_FACTOR * f)
    }

    /// Explicit levels. `expected_rms` is raised to at least [`MIN_FIT_RMS`] and `threshold` to
    /// at least 1.01 times it, so that the test stays defined.
    pub fn with_threshold(expected_rms: f64, threshold: f64) -> DriftParams {
        let expected_rms = expected_rms.max(MIN_FIT_RMS);
        DriftParams {
            expected_rms,
            threshold: threshold.max(1.01 * expected_rms),
        }
    }

    /// The batch's log-likelihood ratio, drifting against ok (nats; 0 for an empty batch).
    pub fn llr(&self, score: &CheckScore) -> f64 {
        let (e2, t2) = (self.expected_rms.powi(2), self.threshold.powi(2));
        let ms = score.rms * score.rms;
        // (MS/3)(1/s0^2 - 1/s1^2) with s^2 = rms^2 / 3, and ln(s1^2/s0^2) = ln(t^2/e^2).
        1.5 * f64::from(score.count) * (ms * (1.0 / e2 - 1.0 / t2) - (t2 / e2).ln())
    }
}

/// The robot's accuracy as the test sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HealthState {
    /// No calibration is current: nothing to check against.
    Uncalibrated,
    /// The checks agree with the calibration.
    Ok,
    /// The checks show the accuracy no longer holds.
    Drifting,
}

/// The sequential test's state (small, Copy, serialisable: the daemon persists it with every point).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Detector {
    /// Current state.
    pub state: HealthState,
    /// CUSUM of the evidence for drifting (nats, within `[0, 2h]`).
    pub up: f64,
    /// CUSUM of the evidence for ok (nats, within `[0, 2h]`).
    pub down: f64,
}

impl Detector {
    /// `Ok` for a calibrated robot, `Uncalibrated` otherwise; both statistics zero.
    pub fn new(calibrated: bool) -> Detector {
        let state = if calibrated {
            HealthState::Ok
        } else {
            HealthState::Uncalibrated
        };
        Detector {
            state,
            up: 0.0,
            down: 0.0,
        }
    }

    /// Feeds one check batch; returns Some(new_state) when the state changes. `Uncalibrated`
    /// never changes here, and a batch without samples or with a non-finite score is ignored.
    pub fn update(&mut self, params: &DriftParams, score: &CheckScore) -> Option<HealthState> {
        let llr = params.llr(score);
        if self.state == HealthState::Uncalibrated || score.count == 0 || !llr.is_finite() {
            return None;
        }
        self.step(llr, CUSUM_H)
    }

    /// One CUSUM step with boundary `h`. Both statistics run in either state, each kept within
    /// `[0, 2h]` (one absurd batch counts as at most `2h`, so that recovery stays possible); a
    /// change resets the other one, so that the way back needs fresh evidence.
    fn step(&mut self, llr: f64, h: f64) -> Option<HealthState> {
        self.up = (self.up + llr).clamp(0.0, 2.0 * h);
        self.down = (self.down - llr).clamp(0.0, 2.0 * h);
        let next = match self.state {
            HealthState::Ok if self.up > h => {
                self.down = 0.0;
                HealthState::Drifting
            }
            HealthState::Drifting if self.down > h => {
                self.up = 0.0;
                HealthState::Ok
            }
            _ => return None,
        };
        self.state = next;
        Some(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{calibrate, SolveOptions};
    use nalgebra::Vector3;
    use poe_calib_client::{simulate, Noise, SimConfig};
    use poe_calib_proto::{builtin, Joint};
    use std::ops::Range;

    /// The paper's noise scaled by `s`: uniform `+-s` mm per axis (the Puma is in mm), so `s` mm
    /// 3-D RMS; `s = 1` is the paper's, `s = 0.1` a laser tracker's.
    fn paper(s: f64) -> Noise {
        let (pos, rot) = (s, s / 100.0);
        Noise::Paper { pos, rot }
    }

    fn cfg(poses: usize, noise: Noise, seed: u64, po: bool) -> SimConfig {
        let mut c = SimConfig::default();
        (c.poses, c.noise, c.seed, c.position_only) = (poses, noise, seed, po);
        c
    }

    fn sim(truth: &PoeModel, poses: usize, noise: Noise, seed: u64, po: bool) -> Vec<Sample> {
        simulate(truth, &cfg(poses, noise, seed, po)).samples
    }

    /// The actual Puma with joint `j`'s axis turned by `angle` about `about` (made perpendicular
    /// to the axis) around a point on it, the screw kept revolute (`v = -w x point`).
    fn tilted(j: usize, about: Vector3<f64>, angle: f64) -> PoeModel {
        let mut m = builtin::puma560_actual();
        let (w, v, limits) = (m.joints[j].w(), m.joints[j].v(), m.joints[j].limits);
        let point = w.cross(&v) / w.norm_squared();
        let u = (about - w * (about.dot(&w) / w.norm_squared())).normalize();
        m.joints[j] = Joint::revolute(poe_calib_proto::lie::so3_exp(&(u * angle)) * w, point);
        m.joints[j].limits = limits;
        m.validate().unwrap();
        m
    }

    /// A current model, its drift parameters, and the noise of its checks and whether they are
    /// position-only.
    struct Rig(PoeModel, DriftParams, Noise, bool);

    impl Rig {
        /// The nominal Puma calibrated on 60 samples of the actual one; default parameters.
        fn calibrated(noise: Noise, po: bool) -> Rig {
            let data = simulate(&builtin::puma560_actual(), &cfg(60, noise, 7, po));
            let cal = calibrate(&builtin::puma560_nominal(), &data, &SolveOptions::default());
            let cal = cal.unwrap();
            let p = DriftParams::from_fit(cal.report.after.position_rms);
            Rig(cal.model, p, noise, po)
        }

        /// Feeds batches of 20 samples of `truth` (seeds `seeds`) scored against the model; the
        /// 1-based batch at which the state first changed.
        fn watch(&self, det: &mut Detector, truth: &PoeModel, seeds: Range<u64>) -> Option<usize> {
            let mut first = None;
            for (i, seed) in seeds.enumerate() {
                let score = score_checks(&self.0, &sim(truth, 20, self.2, seed, self.3));
                if det.update(&self.1, &score).is_some() && first.is_none() {
                    first = Some(i + 1);
                }
            }
            first
        }
    }

    /// A batch of 20 at `rms`.
    fn at(rms: f64) -> CheckScore {
        CheckScore {
            count: 20,
            rms,
            max: rms,
            mean: rms,
            rotation_rms: None,
        }
    }

    /// SplitMix64 with Box-Muller: Gaussian batches without kinematics.
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        /// The score of 20 errors `N(0, rms^2/3 I3)`.
        fn batch(&mut self, rms: f64) -> CheckScore {
            let mut z2 = 0.0;
            for _ in 0..60 {
                let (a, b) = (1.0 - self.uniform(), self.uniform());
                z2 += -2.0 * a.ln() * (std::f64::consts::TAU * b).cos().powi(2);
            }
            at(rms * (z2 / 60.0).sqrt())
        }
    }

    /// Position errors computed directly from forward kinematics, and their RMS.
    fn direct(model: &PoeModel, samples: &[Sample]) -> (Vec<f64>, f64) {
        let d: Vec<f64> = samples
            .iter()
            .map(|s| match s.target {
                Target::Pose(t) => (model.forward(&s.q[..6]).trans - t.trans).norm(),
                Target::Position { position, point } => {
                    (model.forward(&s.q[..6]).transform_point(&point) - position).norm()
                }
                Target::Named { .. } => unreachable!(),
            })
            .collect();
        let rms = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
        (d, rms)
    }

    /// `a` equals the (non-trivial) `b` to rounding.
    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12 * b && b > 1.0
    }

    #[test]
    fn scores_checks_exactly_and_against_the_nominal() {
        let (actual, nominal) = (builtin::puma560_actual(), builtin::puma560_nominal());
        let poses = sim(&actual, 20, Noise::None, 3, false);
        let exact = score_checks(&actual, &poses);
        assert_eq!(exact.count, 20);
        assert!(exact.rms < 1e-9 && exact.max < 1e-9, "{exact:?}");
        assert!(exact.rotation_rms.unwrap() < 1e-9);
        let (d, rms) = direct(&nominal, &poses);
        let s = score_checks(&nominal, &poses);
        assert!(
            close(s.rms, rms) && close(s.mean, d.iter().sum::<f64>() / 20.0),
            "{s:?}"
        );
        assert_eq!(s.max, d.iter().cloned().fold(0.0, f64::max));
        assert!(s.mean <= s.rms && s.rms <= s.max && s.rotation_rms.unwrap() > 1e-3);
        // Position-only, at a point off the tool origin; a named target is skipped.
        let mut c = cfg(10, Noise::None, 4, true);
        c.tool_points = vec![Vector3::new(30.0, -10.0, 50.0)];
        let mut points = simulate(&actual, &c).samples;
        assert!(score_checks(&actual, &points).rms < 1e-9);
        let (_, rms) = direct(&nominal, &points);
        let named = Target::Named {
            position: Vector3::zeros(),
            target: 0,
        };
        points.push(Sample::new(&[0.0; 6], named, None));
        let s = score_checks(&nominal, &points);
        assert_eq!((s.count, s.rotation_rms), (10, None));
        assert!(close(s.rms, rms), "{s:?} vs {rms}");
        let empty = score_checks(&nominal, &[]);
        assert_eq!((empty.count, empty.rms), (0, 0.0));
        let mut det = Detector::new(true);
        assert_eq!(det.update(&DriftParams::from_fit(1.0), &empty), None);
        assert_eq!(det, Detector::new(true));
    }

    #[test]
    fn llr_is_negative_at_expected_and_positive_at_threshold() {
        let p = DriftParams::from_fit(0.8);
        assert!(p.llr(&at(p.expected_rms)) < 0.0);
        assert!(p.llr(&at(p.threshold)) > CUSUM_H, "one batch suffices");
        // Hand-computed: e = 1, t = 2, MS = 4, n = 20: 30 * (4 * 3/4 - ln 4) = 48.41.
        let q = DriftParams::with_threshold(1.0, 2.0);
        assert!((q.llr(&at(2.0)) - 30.0 * (3.0 - 4f64.ln())).abs() < 1e-12);
        let floor = DriftParams::from_fit(0.0);
        assert_eq!(floor.expected_rms, FIT_INFLATION * MIN_FIT_RMS);
        assert!(DriftParams::with_threshold(1.0, 0.5).threshold > 1.0);
    }

    #[test]
    fn no_false_alarm_in_200_batches() {
        let truth = builtin::puma560_actual();
        // The true model, expected at the noise's own 3-D RMS (sigma sqrt 3 = 1 mm).
        let p = DriftParams::with_threshold(1.0, 2.0);
        let exact = Rig(truth.clone(), p, paper(1.0), false);
        let mut det = Detector::new(true);
        assert_eq!(exact.watch(&mut det, &truth, 1000..1200), None);
        let c = score_checks(&truth, &sim(&truth, 4000, paper(1.0), 9, false)).rms;
        println!("true model: checks {c:.3}");
        for (noise, po) in [(paper(1.0), false), (paper(1.0), true), (paper(0.1), false)] {
            let rig = Rig::calibrated(noise, po);
            let mut det = Detector::new(true);
            let changed = rig.watch(&mut det, &truth, 1000..1200);
            assert_eq!(changed, None, "{noise} {po}: {det:?} {:?}", rig.1);
            let c = score_checks(&rig.0, &sim(&truth, 4000, noise, 9, po)).rms;
            let f = rig.1.expected_rms / FIT_INFLATION;
            println!(
                "{noise} {po}: fit {f:.3}, checks {c:.3} = {:.2} fit, {:?}",
                c / f,
                rig.1
            );
            assert_eq!(det.state, HealthState::Ok);
        }
    }

    /// Alarms (restarting after each) over `batches` Gaussian batches at `rms`, boundary `h`.
    fn alarms(p: &DriftParams, rms: f64, h: f64, batches: usize, seed: u64) -> usize {
        let (mut rng, mut det, mut count) = (Rng(seed), Detector::new(true), 0);
        for _ in 0..batches {
            if det.step(p.llr(&rng.batch(rms)), h).is_some() {
                count += 1;
                det = Detector::new(true);
            }
        }
        count
    }

    #[test]
    fn false_alarm_rate_is_below_the_design_bound() {
        let p = DriftParams::from_fit(1.0);
        assert_eq!(alarms(&p, p.expected_rms, CUSUM_H, 20_000, 1), 0);
        // With small boundaries alarms are frequent enough to count: the rate stays below e^-h.
        for h in [2.0, 3.0, 4.0] {
            let rate = alarms(&p, p.expected_rms, h, 200_000, 2) as f64 / 200_000.0;
            println!("h {h}: alarm rate {rate:.2e}, bound {:.2e}", (-h).exp());
            assert!(rate > 0.0 && rate < (-h).exp(), "h {h}: rate {rate}");
        }
    }

    #[test]
    fn drift_at_the_threshold_is_detected_in_one_batch() {
        let (p, mut rng) = (DriftParams::from_fit(1.0), Rng(3));
        let delays: Vec<usize> = (0..1000)
            .map(|_| {
                let mut det = Detector::new(true);
                let mut drifted = || det.update(&p, &rng.batch(p.threshold)).is_some();
                (1..).find(|_| drifted()).unwrap()
            })
            .collect();
        let ones = delays.iter().filter(|&&d| d == 1).count();
        println!(
            "at threshold: {ones}/1000 in 1, max {:?}",
            delays.iter().max()
        );
        assert!(ones > 700 && delays.iter().all(|&d| d <= 3), "{ones}");
    }

    #[test]
    fn axis_tilt_of_2_mrad_is_detected_within_three_batches() {
        let rig = Rig::calibrated(paper(0.1), false);
        for (j, about) in [(1, Vector3::z()), (1, Vector3::x()), (2, Vector3::z())] {
            let (mut det, truth) = (Detector::new(true), tilted(j, about, 2e-3));
            let at = rig.watch(&mut det, &truth, 2000..2003);
            let rms = score_checks(&rig.0, &sim(&truth, 4000, rig.2, 9, false)).rms;
            println!(
                "tracker, joint {} 2 mrad: checks {rms:.3}, at {at:?}",
                j + 1
            );
            assert!(at.is_some(), "joint {}: {det:?}", j + 1);
        }
        // At the paper's noise (1 mm) 2 mrad adds 10 % to the check RMS, far below the 2x
        // threshold: not drift by this definition; about 6 mrad brings the check to it. 20 runs
        // of up to 100 batches each; the slowest run's delay at most `bound` (0: no run alarms,
        // MAX: not asserted).
        let rig = Rig::calibrated(paper(1.0), false);
        let bounds = [0, 0, usize::MAX, 50, 10, 5, 3];
        for (mrad, bound) in [0, 2, 3, 4, 5, 6, 8].into_iter().zip(bounds) {
            let truth = tilted(1, Vector3::z(), f64::from(mrad) * 1e-3);
            let mut d: Vec<usize> = (0..20)
                .filter_map(|r| rig.watch(&mut Detector::new(true), &truth, 100 * r..100 * r + 100))
                .collect();
            d.sort();
            let rms = score_checks(&rig.0, &sim(&truth, 4000, paper(1.0), 9, false)).rms;
            println!("paper, joint 2, {mrad} mrad: checks {rms:.3}, alarms {d:?}");
            let ok = match bound {
                0 => d.is_empty(),
                usize::MAX => true,
                w => d.len() == 20 && d[19] <= w,
            };
            assert!(ok, "{mrad} mrad: {d:?}");
        }
    }

    #[test]
    fn recovers_after_repair_and_uncalibrated_stays() {
        let rig = Rig::calibrated(paper(0.1), false);
        let (truth, drifted) = (builtin::puma560_actual(), tilted(1, Vector3::z(), 2e-3));
        let mut det = Detector::new(true);
        assert!(rig.watch(&mut det, &drifted, 3000..3010).is_some());
        assert_eq!((det.state, det.down), (HealthState::Drifting, 0.0));
        let back = rig.watch(&mut det, &truth, 3010..3013);
        println!("repaired: ok again at batch {back:?}");
        assert_eq!((det.state, det.up), (HealthState::Ok, 0.0));
        let json = serde_json::to_string(&det).unwrap();
        assert!(json.contains("\"ok\""), "{json}");
        assert_eq!(serde_json::from_str::<Detector>(&json).unwrap(), det);
        let mut un = Detector::new(false);
        assert_eq!(rig.watch(&mut un, &drifted, 3000..3010), None);
        assert_eq!(un, Detector::new(false));
    }
}
