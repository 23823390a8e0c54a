//! Residuals and the exact identification Jacobian of one sample, and the normal-equation
//! accumulator the solver feeds them into.
//!
//! For `T = e^[A1]x1 ... e^[An]xn M` with `P_k = e^[A1]x1 ... e^[Ak]xk` (paper eq. 3.7, errata
//! fixed), a spatial perturbation of the pose is
//! `dT T^-1 = sum_i Ad(P_{i-1}) (x_i J_l(x_i A_i) dA_i + A_i dx_i) + Ad(P_n) J_l(Gamma) dGamma`,
//! where `J_l` is the closed-form SE(3) left Jacobian (the paper's `int_0^1 Ad(e^{As}) ds`) and the
//! adjoint in front of the `M` term is the product of all n joint exponentials.
//! The residuals and their exact derivatives with respect to that perturbation `d`:
//! - tool frame: `r = log(T^-1 T_meas)`, `dr = -J_l(r)^-1 Ad(T^-1) d`;
//! - spatial (the paper's): `r = log(T_meas T^-1)`, `dr = -J_l(-r)^-1 d`;
//! - position only: `r = p_meas - p`, `dr = -[-[p], I] d`.
//!
//! Rows are weighted by `1 / sigma` (rotation rows by the rotation sigma, translation rows by the
//! position sigma) and mapped to reduced coordinates through each block's basis.

use super::params::{Block, Layout};
use nalgebra::{Matrix6, Vector6};
use poe_calib_proto::lie::{self, Se3, Twist};
use poe_calib_proto::{PoeModel, Sample, Target, MAX_JOINTS};

/// Largest reduced dimension: 16 joints x (6 screw + 1 offset) + 6 home.
pub(crate) const MAX_DIM: usize = MAX_JOINTS * 7 + 6;

/// Which pose residual a full-pose sample contributes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResidualKind {
    /// `log(T_model^-1 T_meas)`, in the tool frame (the default; see the paper notes).
    Tool,
    /// `log(T_meas T_model^-1)`, in the base frame (the paper's eq. 3.15).
    Spatial,
}

/// Row weights of one sample: `1 / sigma_rotation` and `1 / sigma_position`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Weights {
    pub rot: f64,
    pub pos: f64,
}

/// Row groups, for the variance factors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Group {
    Rotation,
    Position,
}

/// The group of row `k` of a sample with `rows` rows.
#[inline]
pub(crate) fn row_group(rows: usize, k: usize) -> Group {
    if rows == 6 && k < 3 {
        Group::Rotation
    } else {
        Group::Position
    }
}

/// The model in the form the per-sample loop wants, rebuilt once per evaluation.
pub(crate) struct ModelCache {
    n: usize,
    screws: [Twist; MAX_JOINTS],
    offsets: [f64; MAX_JOINTS],
    home: Se3,
    home_jl: Matrix6<f64>,
}

impl ModelCache {
    pub fn new(model: &PoeModel) -> Self {
        let mut screws = [Twist::zeros(); MAX_JOINTS];
        let mut offsets = [0.0; MAX_JOINTS];
        for (i, j) in model.joints.iter().enumerate() {
            screws[i] = j.screw;
            offsets[i] = j.offset;
        }
        ModelCache {
            n: model.dof(),
            screws,
            offsets,
            home: model.home,
            home_jl: lie::se3_left_jacobian(&model.home_twist()),
        }
    }
}

/// One sample's weighted rows: up to 6 rows of `dim` Jacobian entries plus the weighted residual
/// in column `dim`. Lives on the stack; nothing is allocated per sample.
pub(crate) type Rows = [[f64; MAX_DIM + 1]; 6];

/// Evaluates one sample at the cached model. Writes the weighted residual into column
/// `layout.dim` of `out` and, with `jacobian`, the reduced Jacobian rows into columns
/// `0..layout.dim`. Returns the number of rows (6 for a pose, 3 for a position).
pub(crate) fn eval_sample(
    cache: &ModelCache,
    layout: &Layout,
    sample: &Sample,
    w: Weights,
    kind: ResidualKind,
    jacobian: bool,
    out: &mut Rows,
) -> usize {
    let n = cache.n;
    let mut ads = [Matrix6::<f64>::zeros(); MAX_JOINTS + 1];
    let mut ks = [Matrix6::<f64>::zeros(); MAX_JOINTS];
    let mut p = Se3::IDENTITY;
    for i in 0..n {
        let x = sample.q[i] + cache.offsets[i];
        let xi = cache.screws[i] * x;
        if jacobian {
            let (e, jl) = lie::se3_exp_with_left_jacobian(&xi);
            ads[i] = p.adjoint();
            ks[i] = jl * x;
            p = p.compose(&e);
        } else {
            p = p.compose(&lie::se3_exp(&xi));
        }
    }
    if jacobian {
        ads[n] = p.adjoint();
    }
    let t = p.compose(&cache.home);

    // Residual r and the row map l with dr = l d (d the spatial perturbation), both weighted.
    let mut r = Vector6::zeros();
    let mut l = Matrix6::zeros();
    let rows = match &sample.target {
        Target::Pose(tm) => {
            let wv = Vector6::new(w.rot, w.rot, w.rot, w.pos, w.pos, w.pos);
            let (res, map) = match kind {
                ResidualKind::Tool => {
                    let tinv = t.inverse();
                    let res = lie::se3_log(&tinv.compose(tm));
                    let map = if jacobian {
                        -(lie::se3_left_jacobian_inv(&res) * tinv.adjoint())
                    } else {
                        Matrix6::zeros()
                    };
                    (res, map)
                }
                ResidualKind::Spatial => {
                    let res = lie::se3_log(&tm.compose(&t.inverse()));
                    let map = if jacobian {
                        -lie::se3_right_jacobian_inv(&res)
                    } else {
                        Matrix6::zeros()
                    };
                    (res, map)
                }
            };
            r = res.component_mul(&wv);
            if jacobian {
                for k in 0..6 {
                    for c in 0..6 {
                        l[(k, c)] = map[(k, c)] * wv[k];
                    }
                }
            }
            6
        }
        Target::Position(pm) => {
            let d = pm - t.trans;
            for k in 0..3 {
                r[k] = d[k] * w.pos;
            }
            if jacobian {
                // dp = w x p + v = [-[p], I] d; dr = -dp.
                let ph = lie::hat(&t.trans);
                for k in 0..3 {
                    for c in 0..3 {
                        l[(k, c)] = ph[(k, c)] * w.pos;
                    }
                    l[(k, 3 + k)] = -w.pos;
                }
            }
            3
        }
    };
    let dim = layout.dim;
    for k in 0..rows {
        out[k][dim] = r[k];
    }
    if !jacobian {
        return rows;
    }
    let mut gs = [Matrix6::<f64>::zeros(); MAX_JOINTS + 1];
    for i in 0..=n {
        gs[i] = l * ads[i];
    }
    for (b, &s) in layout.blocks.iter().zip(&layout.starts) {
        match b {
            Block::Screw { joint, dim, basis } => {
                let c = gs[*joint] * ks[*joint] * basis;
                for k in 0..rows {
                    for col in 0..*dim {
                        out[k][s + col] = c[(k, col)];
                    }
                }
            }
            Block::Home => {
                let c = gs[n] * cache.home_jl;
                for k in 0..rows {
                    for col in 0..6 {
                        out[k][s + col] = c[(k, col)];
                    }
                }
            }
            Block::Offset { joint } => {
                let c = gs[*joint] * cache.screws[*joint];
                for k in 0..rows {
                    out[k][s] = c[k];
                }
            }
        }
    }
    rows
}

/// Rows per accumulation chunk (64 full-pose samples).
const CHUNK_ROWS: usize = 384;

/// Accumulates `[J r]^T [J r]` over samples: a chunk of rows is gathered, then folded in with one
/// matrix product (`matrixmultiply::dgemm`), which runs near the machine's peak where per-row
/// rank-1 updates would not. Allocated once per solve.
pub(crate) struct Accumulator {
    cols: usize,
    chunk: Vec<f64>,
    used: usize,
    /// Column-major `(dim+1) x (dim+1)`: `[[J^T J, J^T r], [r^T J, r^T r]]`.
    pub gram: Vec<f64>,
}

impl Accumulator {
    pub fn new(dim: usize) -> Self {
        let cols = dim + 1;
        Accumulator {
            cols,
            chunk: vec![0.0; CHUNK_ROWS * cols],
            used: 0,
            gram: vec![0.0; cols * cols],
        }
    }

    pub fn reset(&mut self) {
        self.used = 0;
        self.gram.iter_mut().for_each(|x| *x = 0.0);
    }

    #[inline]
    pub fn push(&mut self, row: &[f64]) {
        if self.used == CHUNK_ROWS {
            self.flush();
        }
        let u = self.used;
        for (c, &x) in row[..self.cols].iter().enumerate() {
            self.chunk[c * CHUNK_ROWS + u] = x;
        }
        self.used += 1;
    }

    pub fn flush(&mut self) {
        if self.used == 0 {
            return;
        }
        let c = self.cols;
        // gram += X^T X, X = chunk[..used, ..] (column-major, leading dimension CHUNK_ROWS).
        unsafe {
            matrixmultiply::dgemm(
                c,
                self.used,
                c,
                1.0,
                self.chunk.as_ptr(),
                CHUNK_ROWS as isize,
                1,
                self.chunk.as_ptr(),
                1,
                CHUNK_ROWS as isize,
                1.0,
                self.gram.as_mut_ptr(),
                1,
                c as isize,
            );
        }
        self.used = 0;
    }

    /// `J^T J` entry.
    #[inline]
    pub fn a(&self, i: usize, j: usize) -> f64 {
        self.gram[j * self.cols + i]
    }

    /// `J^T r` entry.
    #[inline]
    pub fn g(&self, i: usize) -> f64 {
        self.gram[(self.cols - 1) * self.cols + i]
    }

    /// `r^T r`.
    pub fn cost(&self) -> f64 {
        self.gram[self.cols * self.cols - 1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;
    use poe_calib_proto::builtin;

    /// The dense weighted residual and reduced Jacobian of one sample.
    fn dense(
        model: &PoeModel,
        layout: &Layout,
        s: &Sample,
        w: Weights,
        kind: ResidualKind,
    ) -> (Vec<f64>, DMatrix<f64>) {
        let cache = ModelCache::new(model);
        let mut rows = [[0.0; MAX_DIM + 1]; 6];
        let nr = eval_sample(&cache, layout, s, w, kind, true, &mut rows);
        let j = DMatrix::from_fn(nr, layout.dim, |r, c| rows[r][c]);
        ((0..nr).map(|r| rows[r][layout.dim]).collect(), j)
    }

    /// Central differences of the residual along each reduced coordinate (steps applied exactly
    /// as the solver applies them).
    fn finite_difference(
        model: &PoeModel,
        layout: &Layout,
        s: &Sample,
        w: Weights,
        kind: ResidualKind,
    ) -> DMatrix<f64> {
        let (r0, _) = dense(model, layout, s, w, kind);
        let mut fd = DMatrix::zeros(r0.len(), layout.dim);
        for c in 0..layout.dim {
            let h = 1e-6;
            let mut step = vec![0.0; layout.dim];
            step[c] = h;
            let mut plus = model.clone();
            layout.apply(&mut plus, &step);
            step[c] = -h;
            let mut minus = model.clone();
            layout.apply(&mut minus, &step);
            let (rp, _) = dense(&plus, layout, s, w, kind);
            let (rm, _) = dense(&minus, layout, s, w, kind);
            for r in 0..r0.len() {
                fd[(r, c)] = (rp[r] - rm[r]) / (2.0 * h);
            }
        }
        fd
    }

    fn check(
        model: &PoeModel,
        offsets: bool,
        target_of: impl Fn(&Se3) -> Target,
        kind: ResidualKind,
    ) {
        let layout = Layout::new(model, offsets);
        let truth = builtin::puma560_actual();
        let w = Weights {
            rot: 100.0,
            pos: 1.0,
        };
        for k in 0..5 {
            let q: Vec<f64> = (0..model.dof())
                .map(|i| ((k * 7 + i * 3) as f64 * 0.37).sin() * 2.5)
                .collect();
            let meas = if model.dof() == truth.dof() {
                truth.forward(&q)
            } else {
                model.forward(&q)
            };
            // Perturb the measurement so that the residual is not zero (exercises J_l(r)^-1).
            let meas = meas.compose(&lie::se3_exp(&Twist::new(
                0.01, -0.02, 0.015, 0.5, -0.3, 0.8,
            )));
            let s = Sample::new(&q, target_of(&meas), None);
            let (_, j) = dense(model, &layout, &s, w, kind);
            let fd = finite_difference(model, &layout, &s, w, kind);
            let rel = (&j - &fd).norm() / fd.norm();
            assert!(
                rel < 1e-6,
                "{} sample {k} {kind:?} offsets={offsets}: relative error {rel:e}",
                model.name
            );
            for c in 0..layout.dim {
                let cn = fd.column(c).norm();
                let e = (j.column(c) - fd.column(c)).norm();
                assert!(
                    e <= 1e-6 * cn.max(1e-3 * fd.norm()),
                    "column {c}: {e:e} vs {cn:e}"
                );
            }
        }
    }

    #[test]
    fn tool_frame_jacobian_matches_central_differences() {
        for (name, _) in builtin::BUILTINS {
            let m = builtin::builtin(name).unwrap();
            check(&m, false, |t| Target::Pose(*t), ResidualKind::Tool);
        }
    }

    #[test]
    fn spatial_jacobian_matches_central_differences() {
        for (name, _) in builtin::BUILTINS {
            let m = builtin::builtin(name).unwrap();
            check(&m, false, |t| Target::Pose(*t), ResidualKind::Spatial);
        }
    }

    #[test]
    fn position_jacobian_matches_central_differences() {
        for (name, _) in builtin::BUILTINS {
            let m = builtin::builtin(name).unwrap();
            check(&m, false, |t| Target::Position(t.trans), ResidualKind::Tool);
        }
    }

    #[test]
    fn offset_columns_match_central_differences() {
        let mut m = builtin::puma560_nominal();
        for (i, j) in m.joints.iter_mut().enumerate() {
            j.offset = 0.01 * i as f64;
        }
        check(&m, true, |t| Target::Pose(*t), ResidualKind::Tool);
        check(
            &m,
            true,
            |t| Target::Position(t.trans),
            ResidualKind::Spatial,
        );
    }

    #[test]
    fn helical_joint_jacobian_matches_central_differences() {
        let mut m = builtin::elbow3r_nominal();
        m.joints[1].kind = poe_calib_proto::JointKind::Helical;
        m.joints[1].screw[4] = 2.0; // pitch along the axis
        check(&m, false, |t| Target::Pose(*t), ResidualKind::Tool);
    }

    #[test]
    fn accumulator_equals_dense_normal_equations() {
        let m = builtin::puma560_nominal();
        let layout = Layout::new(&m, false);
        let cache = ModelCache::new(&m);
        let truth = builtin::puma560_actual();
        let mut acc = Accumulator::new(layout.dim);
        let mut all = Vec::new();
        let mut rows = [[0.0; MAX_DIM + 1]; 6];
        // 150 samples: crosses the chunk boundary twice, mixing pose and position samples.
        for k in 0..150 {
            let q: Vec<f64> = (0..6).map(|i| ((k * 13 + i) as f64).sin() * 3.0).collect();
            let t = truth.forward(&q);
            let target = if k % 3 == 0 {
                Target::Position(t.trans)
            } else {
                Target::Pose(t)
            };
            let s = Sample::new(&q, target, None);
            let nr = eval_sample(
                &cache,
                &layout,
                &s,
                Weights {
                    rot: 100.0,
                    pos: 1.0,
                },
                ResidualKind::Tool,
                true,
                &mut rows,
            );
            for row in rows.iter().take(nr) {
                acc.push(row);
                all.push(row[..=layout.dim].to_vec());
            }
        }
        acc.flush();
        let x = DMatrix::from_fn(all.len(), layout.dim + 1, |r, c| all[r][c]);
        let g = x.transpose() * &x;
        for i in 0..=layout.dim {
            for j in 0..=layout.dim {
                let e = (g[(i, j)] - acc.gram[j * (layout.dim + 1) + i]).abs();
                assert!(e <= 1e-9 * g[(i, j)].abs().max(1.0), "({i},{j})");
            }
        }
    }
}
