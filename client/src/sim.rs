//! The simulated-measurement generator: a truth model, random configurations within the joint
//! limits, and a noise model, all driven by one seedable RNG.
//!
//! The RNG is ChaCha8 (`rand_chacha`), whose stream is specified independently of platform and
//! word size, and every draw happens in a fixed order (per sample: the n joint values, then three
//! position and three rotation noise components), so a seed names one data set everywhere.

use poe_calib_proto::lie::{self, Se3};
use poe_calib_proto::measurement::TargetSpec;
use poe_calib_proto::{MeasurementSet, PoeModel, Sample, Sigma, Target};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::fmt;
use std::str::FromStr;

/// How measurements are corrupted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Noise {
    /// Exact measurements.
    None,
    /// The paper's noise: uniform in `[-pos, pos]` on each position component and uniform in
    /// `[-rot, rot]` added to each component of `log R` (defaults 1 and 0.01).
    Paper {
        /// Half-width of the position noise (length unit).
        pos: f64,
        /// Half-width of the noise on each component of `log R` (rad).
        rot: f64,
    },
    /// Zero-mean Gaussian noise: `p + N(0, pos^2 I)`, `R exp([N(0, rot^2 I)])` (tool frame).
    Gauss {
        /// Standard deviation of each position component (length unit).
        pos: f64,
        /// Standard deviation of each rotation-vector component (rad).
        rot: f64,
    },
}

impl Noise {
    /// The standard deviation of each position and rotation component this noise produces.
    pub fn sigma(&self) -> Option<Sigma> {
        match *self {
            Noise::None => None,
            Noise::Paper { pos, rot } => Some(Sigma {
                position: pos / 3f64.sqrt(),
                rotation: rot / 3f64.sqrt(),
            }),
            Noise::Gauss { pos, rot } => Some(Sigma {
                position: pos,
                rotation: rot,
            }),
        }
    }
}

impl fmt::Display for Noise {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Noise::None => write!(f, "none"),
            Noise::Paper { pos, rot } if *pos == 1.0 && *rot == 0.01 => write!(f, "paper"),
            Noise::Paper { pos, rot } => write!(f, "paper:{pos},{rot}"),
            Noise::Gauss { pos, rot } => write!(f, "gauss:{pos},{rot}"),
        }
    }
}

/// A `--noise` value that could not be parsed.
#[derive(Debug, thiserror::Error)]
#[error("invalid noise {0:?}: expected none, paper, paper:POS,ROT or gauss:POS,ROT with finite values >= 0")]
pub struct NoiseParseError(String);

impl FromStr for Noise {
    type Err = NoiseParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || NoiseParseError(s.to_string());
        let pair = |rest: &str| -> Result<(f64, f64), NoiseParseError> {
            let (a, b) = rest.split_once(',').ok_or_else(err)?;
            let a: f64 = a.trim().parse().map_err(|_| err())?;
            let b: f64 = b.trim().parse().map_err(|_| err())?;
            if a.is_finite() && b.is_finite() && a >= 0.0 && b >= 0.0 {
                Ok((a, b))
            } else {
                Err(err())
            }
        };
        match s {
            "none" => Ok(Noise::None),
            "paper" => Ok(Noise::Paper {
                pos: 1.0,
                rot: 0.01,
            }),
            _ => {
                if let Some(rest) = s.strip_prefix("paper:") {
                    let (pos, rot) = pair(rest)?;
                    Ok(Noise::Paper { pos, rot })
                } else if let Some(rest) = s.strip_prefix("gauss:") {
                    let (pos, rot) = pair(rest)?;
                    Ok(Noise::Gauss { pos, rot })
                } else {
                    Err(err())
                }
            }
        }
    }
}

/// What to simulate.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Number of samples.
    pub poses: usize,
    /// Noise model.
    pub noise: Noise,
    /// RNG seed.
    pub seed: u64,
    /// Measure only the tool position (laser tracker) instead of the full pose.
    pub position_only: bool,
    /// Record the noise model's standard deviations as the set's sigma.
    pub record_sigma: bool,
    /// With `position_only`: the targets measured at every configuration, in the tool frame
    /// (one sample each). Empty means the tool origin only. Three non-collinear points make the
    /// tool's orientation identifiable.
    pub tool_points: Vec<nalgebra::Vector3<f64>>,
    /// With `tool_points`: write the samples as named targets `t1`, `t2`, ... (their places on
    /// the tool left for the calibration to estimate) instead of known points.
    pub named_targets: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            poses: 20,
            noise: Noise::Paper {
                pos: 1.0,
                rot: 0.01,
            },
            seed: 1,
            position_only: false,
            record_sigma: false,
            tool_points: Vec::new(),
            named_targets: false,
        }
    }
}

/// A deterministic measurement generator for one truth model.
pub struct Simulator<'a> {
    truth: &'a PoeModel,
    rng: ChaCha8Rng,
    noise: Noise,
    position_only: bool,
}

impl<'a> Simulator<'a> {
    /// A generator seeded with `seed`.
    pub fn new(truth: &'a PoeModel, noise: Noise, seed: u64, position_only: bool) -> Self {
        Simulator {
            truth,
            rng: ChaCha8Rng::seed_from_u64(seed),
            noise,
            position_only,
        }
    }

    /// Draws one joint configuration uniformly within the limits.
    pub fn configuration(&mut self, q: &mut [f64]) {
        for (x, j) in q.iter_mut().zip(&self.truth.joints) {
            let [lo, hi] = j.limits;
            *x = self.rng.random_range(lo..=hi);
        }
    }

    /// The (noisy) measurement of the truth model at `q`; in position mode, of the target at
    /// `point` in the tool frame.
    pub fn measure(&mut self, q: &[f64], point: &nalgebra::Vector3<f64>) -> Target {
        let exact = self.truth.forward(q);
        let mut draw = |kind: Noise| -> [f64; 6] {
            std::array::from_fn(|_| match kind {
                Noise::None => 0.0,
                Noise::Paper { .. } => self.rng.random_range(-1.0..=1.0),
                Noise::Gauss { .. } => StandardNormal.sample(&mut self.rng),
            })
        };
        let n = draw(self.noise);
        let (pos, rot) = match self.noise {
            Noise::None => (0.0, 0.0),
            Noise::Paper { pos, rot } | Noise::Gauss { pos, rot } => (pos, rot),
        };
        let dp = nalgebra::Vector3::new(n[0], n[1], n[2]) * pos;
        let dr = nalgebra::Vector3::new(n[3], n[4], n[5]) * rot;
        if self.position_only {
            return Target::Position {
                position: exact.transform_point(point) + dp,
                point: *point,
            };
        }
        let trans = exact.trans + dp;
        let rot_m = match self.noise {
            Noise::None => exact.rot,
            // The paper adds the noise to the components of log R.
            Noise::Paper { .. } => lie::so3_exp(&(lie::so3_log(&exact.rot) + dr)),
            Noise::Gauss { .. } => exact.rot * lie::so3_exp(&dr),
        };
        Target::Pose(Se3::new(rot_m, trans))
    }
}

/// Simulates a whole measurement set.
pub fn simulate(truth: &PoeModel, cfg: &SimConfig) -> MeasurementSet {
    measure_set(truth, cfg, cfg.poses, |sim, _, q| sim.configuration(q))
}

/// Simulates measurements of `truth` at the given joint configurations (`cfg.poses` is
/// ignored), in their order, with `cfg`'s noise, targets and sigma: a measurement plan (as
/// `poe-calib plan` writes it) carried out. The noise stream is the one of [`simulate`] without
/// the joint draws, so a seed names one data set here too. Fails, naming the configuration, when
/// one does not have the model's joint count or holds a non-finite value.
pub fn simulate_at(
    truth: &PoeModel,
    configurations: &[Vec<f64>],
    cfg: &SimConfig,
) -> Result<MeasurementSet, String> {
    let n = truth.dof();
    for (i, q) in configurations.iter().enumerate() {
        if q.len() != n {
            return Err(format!(
                "configuration {i} has {} joint values; the model {} has {n} joints",
                q.len(),
                truth.name
            ));
        }
        if let Some(j) = q.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "configuration {i}: joint {j} is not finite ({})",
                q[j]
            ));
        }
    }
    Ok(measure_set(truth, cfg, configurations.len(), |_, i, q| {
        q.copy_from_slice(&configurations[i])
    }))
}

/// Measures `count` configurations, the `i`-th written into its slice by `configuration`.
fn measure_set(
    truth: &PoeModel,
    cfg: &SimConfig,
    count: usize,
    mut configuration: impl FnMut(&mut Simulator<'_>, usize, &mut [f64]),
) -> MeasurementSet {
    let mut sim = Simulator::new(truth, cfg.noise, cfg.seed, cfg.position_only);
    let points = if cfg.position_only && !cfg.tool_points.is_empty() {
        cfg.tool_points.clone()
    } else {
        vec![nalgebra::Vector3::zeros()]
    };
    let named = cfg.named_targets && cfg.position_only && !cfg.tool_points.is_empty();
    let n = truth.dof();
    let mut samples = Vec::with_capacity(count * points.len());
    let mut q = [0.0; poe_calib_proto::MAX_JOINTS];
    for i in 0..count {
        configuration(&mut sim, i, &mut q[..n]);
        for (k, p) in points.iter().enumerate() {
            let mut target = sim.measure(&q[..n], p);
            if let (true, Target::Position { position, .. }) = (named, target) {
                target = Target::Named {
                    position,
                    target: k,
                };
            }
            samples.push(Sample::new(&q[..n], target, None));
        }
    }
    MeasurementSet {
        robot: truth.name.clone(),
        n_joints: truth.dof(),
        sigma: if cfg.record_sigma {
            cfg.noise.sigma()
        } else {
            None
        },
        length_unit: Some(truth.length_unit.clone()),
        targets: if named {
            (1..=points.len())
                .map(|k| TargetSpec {
                    name: format!("t{k}"),
                    nominal: None,
                })
                .collect()
        } else {
            Vec::new()
        },
        samples,
    }
}

/// The paper's experiment (section 4): the Puma 560 as built (Fig. 3) measured at `poses`
/// configurations uniform in [-pi, pi] with the paper's noise. The workload of `reproduce fig4`,
/// `bench` and the criterion benchmark.
pub fn paper_dataset(poses: usize, seed: u64) -> MeasurementSet {
    let cfg = SimConfig {
        poses,
        noise: Noise::Paper {
            pos: 1.0,
            rot: 0.01,
        },
        seed,
        ..Default::default()
    };
    simulate(&poe_calib_proto::builtin::puma560_actual(), &cfg)
}

/// A copy of `model` whose revolute joint `joint` (0-based) has its axis tilted by `angle` rad
/// through the same point, about the direction perpendicular to the axis and to the base's z
/// (x when the axis is z): the drift a bent link, a worn bearing or a collision leaves. `None`
/// for a prismatic joint or an index past the chain.
pub fn tilt_axis(model: &PoeModel, joint: usize, angle: f64) -> Option<PoeModel> {
    let j = model.joints.get(joint)?;
    if j.kind != poe_calib_proto::JointKind::Revolute {
        return None;
    }
    let (w, v) = (j.w(), j.v());
    let point = w.cross(&v) / w.norm_squared();
    let perp = w
        .cross(&nalgebra::Vector3::z())
        .try_normalize(1e-9)
        .unwrap_or_else(|| w.cross(&nalgebra::Vector3::x()).normalize());
    let w2 = lie::so3_exp(&(perp * angle)) * w;
    let mut tilted = poe_calib_proto::model::Joint::revolute(w2, point);
    tilted.limits = j.limits;
    tilted.offset = j.offset;
    tilted.name = j.name.clone();
    let mut out = model.clone();
    out.joints[joint] = tilted;
    Some(out)
}

/// A copy of `model` with every screw and the home pose moved at random, for hidden truths:
/// axis directions by `N(0, rot_sigma)` rad per component, axis points and the home position
/// by `N(0, pos_sigma)` per component (length unit); a prismatic direction like an axis.
/// Constraints are restored (`w . v = 0` for revolute joints). Deterministic in `seed`.
pub fn perturb(model: &PoeModel, rot_sigma: f64, pos_sigma: f64, seed: u64) -> PoeModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let rot = rand_distr::Normal::new(0.0, rot_sigma.max(0.0)).expect("finite sigma");
    let pos = rand_distr::Normal::new(0.0, pos_sigma.max(0.0)).expect("finite sigma");
    let mut m = model.clone();
    for j in &mut m.joints {
        let prismatic = j.kind == poe_calib_proto::JointKind::Prismatic;
        for k in 0..3 {
            if prismatic {
                // A direction (and gain): perturbed like an axis, not like a point.
                j.screw[3 + k] += rng.sample(rot);
            } else {
                j.screw[k] += rng.sample(rot);
                j.screw[3 + k] += rng.sample(pos);
            }
        }
    }
    m.project();
    let twist = poe_calib_proto::Twist::from_fn(|k, _| {
        if k < 3 {
            rng.sample(rot)
        } else {
            rng.sample(pos)
        }
    });
    m.home = m.home.compose(&poe_calib_proto::lie::se3_exp(&twist));
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use poe_calib_proto::builtin;

    #[test]
    fn noise_parses_and_prints() {
        for s in ["none", "paper", "paper:2,0.1", "gauss:0.05,0.001"] {
            assert_eq!(s.parse::<Noise>().unwrap().to_string(), s);
        }
        for s in [
            "",
            "gauss",
            "gauss:1",
            "gauss:-1,2",
            "gauss:nan,1",
            "uniform:1,2",
        ] {
            assert!(s.parse::<Noise>().is_err(), "{s}");
        }
    }

    #[test]
    fn same_seed_same_data_other_seed_other_data() {
        let m = builtin::puma560_actual();
        let cfg = SimConfig::default();
        let a = simulate(&m, &cfg);
        assert_eq!(a, simulate(&m, &cfg));
        let b = simulate(&m, &SimConfig { seed: 2, ..cfg });
        assert_ne!(a, b);
    }

    #[test]
    fn the_stream_is_pinned() {
        // Guards determinism across platforms and dependency upgrades: the first joint value of
        // seed 1 is fixed forever (a change here changes every published data set).
        let m = builtin::puma560_actual();
        let s = simulate(
            &m,
            &SimConfig {
                poses: 1,
                noise: Noise::None,
                ..Default::default()
            },
        );
        let q0 = s.samples[0].q[0];
        assert!(q0.abs() <= std::f64::consts::PI);
        assert_eq!(format!("{q0:.12}"), format!("{:.12}", PINNED_Q0));
    }
    const PINNED_Q0: f64 = -0.612700645300;

    #[test]
    fn simulate_at_measures_exactly_the_given_configurations() {
        let m = builtin::puma560_actual();
        let qs = [
            vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
            vec![1.0, 0.5, -0.5, 0.2, 0.1, 0.0],
        ];
        let cfg = SimConfig {
            noise: Noise::None,
            position_only: true,
            tool_points: vec![
                nalgebra::Vector3::zeros(),
                nalgebra::Vector3::new(100.0, 0.0, 0.0),
            ],
            ..Default::default()
        };
        let s = simulate_at(&m, &qs, &cfg).unwrap();
        assert_eq!(s.samples.len(), 4);
        for (k, smp) in s.samples.iter().enumerate() {
            let q = &qs[k / 2];
            assert_eq!(&smp.q[..6], &q[..]);
            let Target::Position { position, point } = smp.target else {
                panic!("position only")
            };
            assert_eq!(position, m.forward(q).transform_point(&point));
        }
        assert!(simulate_at(&m, &[vec![0.0; 5]], &cfg)
            .unwrap_err()
            .contains("configuration 0 has 5"));
        assert!(
            simulate_at(&m, &[vec![0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0]], &cfg)
                .unwrap_err()
                .contains("joint 1")
        );
    }

    #[test]
    fn noise_free_samples_are_exact_and_within_limits() {
        let m = builtin::scara_actual();
        let s = simulate(
            &m,
            &SimConfig {
                poses: 200,
                noise: Noise::None,
                ..Default::default()
            },
        );
        for smp in &s.samples {
            for (x, j) in smp.q.iter().zip(&m.joints) {
                assert!(*x >= j.limits[0] && *x <= j.limits[1]);
            }
            let Target::Pose(p) = smp.target else {
                panic!()
            };
            assert_eq!(p, m.forward(&smp.q));
        }
    }

    #[test]
    fn paper_noise_is_bounded_and_has_the_right_spread() {
        let m = builtin::puma560_actual();
        let s = simulate(
            &m,
            &SimConfig {
                poses: 4000,
                ..Default::default()
            },
        );
        let mut sum2 = 0.0;
        for smp in &s.samples {
            let Target::Pose(p) = smp.target else {
                panic!()
            };
            let d = p.trans - m.forward(&smp.q).trans;
            assert!(d.amax() <= 1.0);
            sum2 += d.norm_squared();
        }
        let std = (sum2 / (3.0 * s.samples.len() as f64)).sqrt();
        assert!((std - 1.0 / 3f64.sqrt()).abs() < 0.02, "std {std}");
    }

    #[test]
    fn gauss_noise_has_the_requested_std_and_position_only_has_no_rotation() {
        let m = builtin::elbow3r_actual();
        let cfg = SimConfig {
            poses: 4000,
            noise: Noise::Gauss { pos: 0.2, rot: 0.0 },
            position_only: true,
            ..Default::default()
        };
        let s = simulate(&m, &cfg);
        let mut sum2 = 0.0;
        for smp in &s.samples {
            let Target::Position { position: p, .. } = smp.target else {
                panic!("position only")
            };
            sum2 += (p - m.forward(&smp.q).trans).norm_squared();
        }
        let std = (sum2 / (3.0 * 4000.0)).sqrt();
        assert!((std - 0.2).abs() < 0.01, "std {std}");
    }
}
