//! Planning the measurements: which configurations to measure, chosen by greedy D-optimal
//! selection on the identification Jacobian.
//!
//! Every candidate configuration contributes `J_i^T W J_i` to the information matrix `F` of the
//! calibration (its rows at the model, weighted by the noise, in the solver's own reduced
//! coordinates, so the constraints are respected). D-optimality maximises `log det F`, the
//! volume of the parameters' confidence ellipsoid inverted. The greedy choice adds the candidate
//! with the largest gain `log det(I + J_i F^-1 J_i^T)` (the matrix determinant lemma: a 6 x 6
//! determinant per candidate instead of a 42 x 42 one), then updates `F`. Before `F` has full
//! rank it is regularised by a small multiple of its scale, so the first picks spread over
//! the directions not yet seen. The criterion is invariant to the parameters' units, so no
//! column scaling enters the choice.
//!
//! Samples already measured ([`PlanOptions::existing`]) enter `F` before the first pick (their
//! rows at the model, each weighted by its own sigma or the plan's), so the picks complement
//! them: a data set bunched in one corner of the workspace is topped up where it is blind.

use super::jacobian::{
    eval_sample, ModelCache, ResidualKind, Rows as JacobianRows, Scratch, Weights, MAX_DIM,
};
use super::params::Layout;
use super::solve::SolveOptions;
use nalgebra::{DMatrix, Vector3};
use poe_calib_proto::{PoeModel, Sample, Sigma, Target};

/// What the planner optimises for.
#[derive(Clone, Debug)]
pub struct PlanOptions {
    /// How many configurations to choose.
    pub count: usize,
    /// What the calibration will estimate ([`SolveOptions::fixed`], `estimate_offsets`): the
    /// plan informs only those parameters.
    pub estimate: SolveOptions,
    /// The measurement noise (weights the rows; position against rotation matters).
    pub sigma: Sigma,
    /// Position-only measurements (a laser tracker) of these targets in the tool frame; empty
    /// for full poses.
    pub tool_points: Vec<Vector3<f64>>,
    /// Samples already measured: the selection starts from their information instead of none.
    /// Only their configurations, targets and sigmas matter (their rows are taken at the model,
    /// as if measured exactly); a sample without its own sigma is weighted with `sigma`.
    pub existing: Vec<Sample>,
    /// Where the named targets of `existing` sit in the tool frame, by target index (their
    /// nominal or estimated places; taken as known, so the planner does not spend information
    /// on estimating them). Empty when `existing` has no named targets.
    pub existing_targets: Vec<Vector3<f64>>,
}

/// The chosen configurations.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Indices into the candidates, in the order chosen.
    pub chosen: Vec<usize>,
    /// `log det F` of the chosen set (with the existing samples) after each pick
    /// (regularised while rank deficient).
    pub log_det: Vec<f64>,
    /// `log det F` before the first pick: the existing samples' information, regularised like
    /// [`Plan::log_det`] (the regularisation alone without existing samples).
    pub initial_log_det: f64,
}

/// Chooses `opts.count` of `candidates` (joint configurations of `model`).
pub fn plan(model: &PoeModel, candidates: &[Vec<f64>], opts: &PlanOptions) -> Result<Plan, String> {
    model.validate().map_err(|e| e.to_string())?;
    if let Some((i, q)) = candidates
        .iter()
        .enumerate()
        .find(|(_, q)| q.len() != model.dof())
    {
        return Err(format!(
            "candidate {i} has {} joint values; the model has {}",
            q.len(),
            model.dof()
        ));
    }
    opts.sigma.check()?;
    let mut rows = Rows::new(model, opts);
    let n = rows.layout.dim;
    // Each candidate's weighted rows (every target of a position-only candidate stacked).
    let targets: Vec<Option<Vector3<f64>>> = if opts.tool_points.is_empty() {
        vec![None]
    } else {
        opts.tool_points.iter().copied().map(Some).collect()
    };
    let w = weights(opts.sigma);
    let jac: Vec<DMatrix<f64>> = candidates.iter().map(|q| rows.at(q, &targets, w)).collect();
    let existing = rows.existing_information(opts)?;
    // The regularisation: a millionth of the average information per parameter and candidate.
    let scale = jac.iter().map(|j| j.norm_squared()).sum::<f64>() / (jac.len().max(1) * n) as f64;
    let eps = 1e-6 * scale.max(f64::MIN_POSITIVE);
    let f = DMatrix::<f64>::identity(n, n) * eps + existing;
    let initial_log_det = log_det_of(&f);
    let (chosen, log_det) = greedy(&jac, f, opts.count.min(candidates.len()))?;
    Ok(Plan {
        chosen,
        log_det,
        initial_log_det,
    })
}

/// Row weights of a sigma.
fn weights(sigma: Sigma) -> Weights {
    Weights {
        pos: 1.0 / sigma.position,
        rot: 1.0 / sigma.rotation,
    }
}

/// `log det F`, or minus infinity when `F` is not positive definite.
fn log_det_of(f: &DMatrix<f64>) -> f64 {
    f.clone().cholesky().map_or(f64::NEG_INFINITY, |c| {
        2.0 * c.l().diagonal().iter().map(|x| x.ln()).sum::<f64>()
    })
}

/// The greedy D-optimal choice of `count` candidates from the information `f`: each pick adds
/// the candidate with the largest `log det(I + J_i F^-1 J_i^T)`. Returns the picks and
/// `log det F` after each.
fn greedy(
    jac: &[DMatrix<f64>],
    mut f: DMatrix<f64>,
    count: usize,
) -> Result<(Vec<usize>, Vec<f64>), String> {
    let mut chosen = Vec::with_capacity(count);
    let mut taken = vec![false; jac.len()];
    let mut log_det = Vec::with_capacity(count);
    for _ in 0..count {
        let chol = f
            .clone()
            .cholesky()
            .ok_or("the information matrix is not positive definite")?;
        let finv = chol.inverse();
        let mut best = None;
        for (i, j) in jac.iter().enumerate() {
            if taken[i] {
                continue;
            }
            let g = DMatrix::<f64>::identity(j.nrows(), j.nrows()) + j * &finv * j.transpose();
            let gain = match g.cholesky() {
                Some(c) => 2.0 * c.l().diagonal().iter().map(|x| x.ln()).sum::<f64>(),
                None => continue,
            };
            if best.is_none_or(|(_, b)| gain > b) {
                best = Some((i, gain));
            }
        }
        let Some((i, _)) = best else { break };
        taken[i] = true;
        chosen.push(i);
        f += jac[i].transpose() * &jac[i];
        log_det.push(log_det_of(&f));
    }
    Ok((chosen, log_det))
}

/// The identification Jacobian's weighted rows at the model, in the solver's reduced
/// coordinates for what the calibration will estimate.
struct Rows {
    model: PoeModel,
    layout: Layout,
    cache: ModelCache,
    scratch: Box<Scratch>,
    buf: JacobianRows,
}

impl Rows {
    fn new(model: &PoeModel, opts: &PlanOptions) -> Self {
        let mut m = model.clone();
        m.project();
        let layout = Layout::with(&m, super::steer::estimated(&opts.estimate, true, 0));
        Rows {
            cache: ModelCache::new(&m),
            model: m,
            layout,
            scratch: Scratch::new(),
            buf: [[0.0; MAX_DIM + 1]; 6],
        }
    }

    /// The weighted rows of exact measurements of `targets` (in the tool frame, `None` for the
    /// full pose) at `q`, stacked.
    fn at(&mut self, q: &[f64], targets: &[Option<Vector3<f64>>], w: Weights) -> DMatrix<f64> {
        let n = self.layout.dim;
        let pose = self.model.forward(q);
        let mut blocks: Vec<Vec<f64>> = Vec::new();
        for t in targets {
            let t = match t {
                None => Target::Pose(pose),
                Some(p) => Target::Position {
                    position: pose.transform_point(p),
                    point: *p,
                },
            };
            let s = Sample::new(q, t, None);
            let nr = eval_sample(
                &self.cache,
                &self.layout,
                &s,
                w,
                ResidualKind::Tool,
                &mut self.scratch,
                &mut self.buf,
            )
            .rows;
            blocks.extend((0..nr).map(|r| self.buf[r][..n].to_vec()));
        }
        DMatrix::from_fn(blocks.len(), n, |r, c| blocks[r][c])
    }

    /// The information of the samples already measured (their rows at the model, each weighted
    /// by its own sigma or the plan's).
    fn existing_information(&mut self, opts: &PlanOptions) -> Result<DMatrix<f64>, String> {
        let n = self.layout.dim;
        let dof = self.model.dof();
        let mut existing = DMatrix::<f64>::zeros(n, n);
        for (i, s) in opts.existing.iter().enumerate() {
            let q = &s.q[..dof];
            if let Some(k) = q.iter().position(|x| !x.is_finite()) {
                return Err(format!("existing sample {i}: joint {k} is not finite"));
            }
            let target = match s.target {
                Target::Pose(_) => None,
                Target::Position { point, .. } => Some(point),
                Target::Named { target, .. } => {
                    Some(*opts.existing_targets.get(target).ok_or_else(|| {
                        format!(
                            "existing sample {i}: named target {target} has no place on the tool \
                             ({} given)",
                            opts.existing_targets.len()
                        )
                    })?)
                }
            };
            if target.is_some_and(|p| !p.iter().all(|x| x.is_finite())) {
                return Err(format!(
                    "existing sample {i}: its target point is not finite"
                ));
            }
            let sigma = s.sigma.unwrap_or(opts.sigma);
            sigma
                .check()
                .map_err(|e| format!("existing sample {i}: {e}"))?;
            let j = self.at(q, &[target], weights(sigma));
            existing += j.transpose() * &j;
        }
        Ok(existing)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use poe_calib_client::{Noise, Simulator};
    use poe_calib_proto::builtin;

    fn candidates(model: &PoeModel, count: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut draw = Simulator::new(model, Noise::None, seed, false);
        (0..count)
            .map(|_| {
                let mut q = vec![0.0; model.dof()];
                draw.configuration(&mut q);
                q
            })
            .collect()
    }

    fn opts(count: usize, tool_points: Vec<Vector3<f64>>) -> PlanOptions {
        PlanOptions {
            count,
            estimate: SolveOptions::default(),
            sigma: Sigma::default(),
            tool_points,
            existing: Vec::new(),
            existing_targets: Vec::new(),
        }
    }

    /// Samples measured at the candidates `idx` (any value: only the configuration counts).
    fn measured(c: &[Vec<f64>], idx: &[usize], target: Target) -> Vec<Sample> {
        idx.iter()
            .map(|&i| Sample::new(&c[i], target, None))
            .collect()
    }

    #[test]
    fn existing_samples_change_the_plan_and_start_its_information() {
        let model = builtin::puma560_nominal();
        let c = candidates(&model, 300, 3);
        let fresh = plan(&model, &c, &opts(5, vec![])).unwrap();
        assert_eq!(fresh.chosen.len(), 5);
        let pose = Target::Pose(model.forward(&c[0]));
        // The first pick already measured: the plan starts where the fresh one stood after it
        // and goes on as it did, instead of choosing it again.
        let with = plan(
            &model,
            &c,
            &PlanOptions {
                existing: measured(&c, &fresh.chosen[..1], pose),
                ..opts(4, vec![])
            },
        )
        .unwrap();
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1.0);
        assert!(
            rel(with.initial_log_det, fresh.log_det[0]) < 1e-9,
            "{} vs {}",
            with.initial_log_det,
            fresh.log_det[0]
        );
        assert_eq!(with.chosen, fresh.chosen[1..]);
        assert!(rel(*with.log_det.last().unwrap(), fresh.log_det[4]) < 1e-9);
        assert!(fresh.initial_log_det < with.initial_log_det);
        // A data set bunched at one configuration: the picks differ from the fresh plan's, and
        // complement the set better than the fresh picks do.
        let bunched = measured(&c, &[7; 10], pose);
        let topped = plan(
            &model,
            &c,
            &PlanOptions {
                existing: bunched.clone(),
                ..opts(5, vec![])
            },
        )
        .unwrap();
        assert_ne!(topped.chosen, fresh.chosen);
        let mut fresh_on_bunched = bunched.clone();
        for &i in &fresh.chosen {
            fresh_on_bunched.push(Sample::new(&c[i], pose, None));
        }
        let combined = plan(
            &model,
            &c,
            &PlanOptions {
                existing: fresh_on_bunched,
                ..opts(0, vec![])
            },
        )
        .unwrap();
        assert!(
            *topped.log_det.last().unwrap() > combined.initial_log_det,
            "{:?} vs {}",
            topped.log_det,
            combined.initial_log_det
        );
    }

    #[test]
    fn existing_position_samples_use_their_own_points_and_sigmas() {
        let model = builtin::puma560_nominal();
        let c = candidates(&model, 100, 5);
        let points = vec![
            Vector3::zeros(),
            Vector3::new(100.0, 0.0, 0.0),
            Vector3::new(0.0, 100.0, 0.0),
        ];
        let run = |existing: Vec<Sample>, targets: Vec<Vector3<f64>>| {
            plan(
                &model,
                &c,
                &PlanOptions {
                    existing,
                    existing_targets: targets,
                    ..opts(2, points.clone())
                },
            )
        };
        let position = |p: Vector3<f64>| Target::Position {
            position: Vector3::zeros(),
            point: p,
        };
        let named = Target::Named {
            position: Vector3::zeros(),
            target: 1,
        };
        let idx = [1, 2, 3, 4];
        let known = run(measured(&c, &idx, position(points[2])), vec![]).unwrap();
        let by_name = run(measured(&c, &idx, named), vec![points[0], points[2]]).unwrap();
        assert_eq!(known.initial_log_det, by_name.initial_log_det);
        assert_eq!(known.chosen, by_name.chosen);
        let elsewhere = run(measured(&c, &idx, position(points[1])), vec![]).unwrap();
        assert_ne!(known.initial_log_det, elsewhere.initial_log_det);
        // Four times the sigma: a sixteenth of the information per row.
        let noisy: Vec<Sample> = measured(&c, &idx, position(points[2]))
            .into_iter()
            .map(|s| Sample {
                sigma: Some(Sigma {
                    position: 4.0,
                    rotation: 0.04,
                }),
                ..s
            })
            .collect();
        let noisy = run(noisy, vec![]).unwrap();
        assert!(noisy.initial_log_det < known.initial_log_det);
        let err = run(measured(&c, &idx, named), vec![points[0]]).unwrap_err();
        assert!(err.contains("existing sample 0: named target 1"), "{err}");
    }
}
