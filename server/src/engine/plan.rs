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

use super::jacobian::{eval_sample, ModelCache, ResidualKind, Rows, Scratch, Weights, MAX_DIM};
use super::params::Layout;
use nalgebra::{DMatrix, Vector3};
use poe_calib_proto::{PoeModel, Sample, Sigma, Target};

/// What the planner optimises for.
#[derive(Clone, Debug)]
pub struct PlanOptions {
    /// How many configurations to choose.
    pub count: usize,
    /// The measurement noise (weights the rows; position against rotation matters).
    pub sigma: Sigma,
    /// Position-only measurements (a laser tracker) of these targets in the tool frame; empty
    /// for full poses.
    pub tool_points: Vec<Vector3<f64>>,
}

/// The chosen configurations.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Indices into the candidates, in the order chosen.
    pub chosen: Vec<usize>,
    /// `log det F` of the chosen set after each pick (regularised while rank deficient).
    pub log_det: Vec<f64>,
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
    let mut m = model.clone();
    m.project();
    let layout = Layout::new(&m, false);
    let n = layout.dim;
    let cache = ModelCache::new(&m);
    let mut scratch = Scratch::new();
    let mut rows: Rows = [[0.0; MAX_DIM + 1]; 6];
    let w = Weights {
        pos: 1.0 / opts.sigma.position,
        rot: 1.0 / opts.sigma.rotation,
    };
    // Each candidate's weighted rows (every target of a position-only candidate stacked).
    let jac: Vec<DMatrix<f64>> = candidates
        .iter()
        .map(|q| {
            let pose = m.forward(q);
            let targets: Vec<Target> = if opts.tool_points.is_empty() {
                vec![Target::Pose(pose)]
            } else {
                opts.tool_points
                    .iter()
                    .map(|p| Target::Position {
                        position: pose.transform_point(p),
                        point: *p,
                    })
                    .collect()
            };
            let blocks: Vec<Vec<f64>> = targets
                .into_iter()
                .flat_map(|t| {
                    let s = Sample::new(q, t, None);
                    let nr = eval_sample(
                        &cache,
                        &layout,
                        &s,
                        w,
                        ResidualKind::Tool,
                        true,
                        &mut scratch,
                        &mut rows,
                    )
                    .rows;
                    (0..nr).map(|r| rows[r][..n].to_vec()).collect::<Vec<_>>()
                })
                .collect();
            DMatrix::from_fn(blocks.len(), n, |r, c| blocks[r][c])
        })
        .collect();
    let count = opts.count.min(candidates.len());
    // The regularisation: a millionth of the average information per parameter and candidate.
    let scale = jac.iter().map(|j| j.norm_squared()).sum::<f64>() / (jac.len().max(1) * n) as f64;
    let eps = 1e-6 * scale.max(f64::MIN_POSITIVE);
    let mut f = DMatrix::<f64>::identity(n, n) * eps;
    let mut chosen = Vec::with_capacity(count);
    let mut taken = vec![false; candidates.len()];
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
        let ld = f.clone().cholesky().map_or(f64::NEG_INFINITY, |c| {
            2.0 * c.l().diagonal().iter().map(|x| x.ln()).sum::<f64>()
        });
        log_det.push(ld);
    }
    Ok(Plan { chosen, log_det })
}
