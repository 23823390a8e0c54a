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
use nalgebra::Vector3;
use nalgebra::{Matrix6, Vector6};
use poe_calib_proto::lie::{self, Se3, Twist};
use poe_calib_proto::{PoeModel, Sample, Target, MAX_JOINTS, MAX_TARGETS};

/// Largest reduced dimension: 16 joints x (6 screw + 1 offset) + 6 home + 3 per named target.
pub(crate) const MAX_DIM: usize = MAX_JOINTS * 7 + 6 + 3 * MAX_TARGETS;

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
    pub n: usize,
    pub screws: [Twist; MAX_JOINTS],
    pub offsets: [f64; MAX_JOINTS],
    pub home: Se3,
    pub home_jl: Matrix6<f64>,
    /// `model.base^-1`: with a base block, measurements are moved into the robot's frame by it.
    pub base_inv: Se3,
    /// Named targets' offsets in the tool frame (`model.targets`, in the data's order).
    pub targets: [Vector3<f64>; MAX_TARGETS],
}

impl ModelCache {
    pub fn new(model: &PoeModel) -> Self {
        let mut screws = [Twist::zeros(); MAX_JOINTS];
        let mut offsets = [0.0; MAX_JOINTS];
        for (i, j) in model.joints.iter().enumerate() {
            screws[i] = j.screw;
            offsets[i] = j.offset;
        }
        let mut targets = [Vector3::zeros(); MAX_TARGETS];
        for (t, m) in targets.iter_mut().zip(&model.targets) {
            *t = m.offset;
        }
        ModelCache {
            targets,
            n: model.dof(),
            screws,
            offsets,
            home: model.home,
            home_jl: lie::se3_left_jacobian(&model.home_twist()),
            base_inv: model.base.inverse(),
        }
    }
}

/// One sample's weighted rows: up to 6 rows of `dim` Jacobian entries plus the weighted residual
/// in column `dim`. Row-major, so that the column loops below vectorise.
pub(crate) type Rows = [[f64; MAX_DIM + 1]; 6];

/// Per-solve scratch of [`eval_sample`], allocated once so that nothing is allocated or cleared
/// per sample.
pub(crate) struct Scratch {
    prev: [Se3; MAX_JOINTS + 1],
    y: Rows,
    z: Rows,
    /// The batched pass's ([`super::batch`]) constants and scratch.
    pub batch: Box<super::batch::BatchScratch>,
}

impl Scratch {
    pub fn new() -> Box<Self> {
        Box::new(Scratch {
            prev: [Se3::IDENTITY; MAX_JOINTS + 1],
            y: [[0.0; MAX_DIM + 1]; 6],
            z: [[0.0; MAX_DIM + 1]; 6],
            batch: super::batch::BatchScratch::new(),
        })
    }
}

/// `z[.., c] = Ad(s) y[.., c]` for columns `c0..c1`: `z_w = R y_w`, `z_v = p x z_w + R y_v`.
#[inline(always)]
fn adjoint_columns(s: &Se3, y: &Rows, z: &mut Rows, c0: usize, c1: usize) {
    let r = &s.rot;
    let p = &s.trans;
    for k in 0..3 {
        let (a0, a1, a2) = (r[(k, 0)], r[(k, 1)], r[(k, 2)]);
        for c in c0..c1 {
            z[k][c] = a0 * y[0][c] + a1 * y[1][c] + a2 * y[2][c];
            z[3 + k][c] = a0 * y[3][c] + a1 * y[4][c] + a2 * y[5][c];
        }
    }
    for c in c0..c1 {
        z[3][c] += p.y * z[2][c] - p.z * z[1][c];
        z[4][c] += p.z * z[0][c] - p.x * z[2][c];
        z[5][c] += p.x * z[1][c] - p.y * z[0][c];
    }
}

/// What [`eval_sample`] tells besides the rows it writes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Evaluated {
    /// Rows written: 6 for a pose, 3 for a position.
    pub rows: usize,
    /// The sample's physical errors at this model: `|p_meas - p|` and, for a pose,
    /// `|log(R^T R_meas)|` (the angle of the rotation residual, whichever frame it is in).
    pub errors: (f64, Option<f64>),
}

/// Evaluates one sample at the cached model. Writes the weighted residual into column
/// `layout.dim` of `out` and the reduced Jacobian rows into columns `0..layout.dim`.
///
/// The Jacobian is assembled frame by frame: each block's columns are first formed in the frame
/// of its joint (`x_i J_l(x_i A_i) N_i`, the offset column `A_i`, `J_l(Gamma)` for `M`), moved to
/// the residual's frame with one cheap adjoint application (`Ad(T^-1 P_{i-1})` for the tool
/// residual, `Ad(P_{i-1})` otherwise), and finally mapped by the residual's own 6x6 derivative.
#[allow(clippy::too_many_arguments)]
pub(crate) fn eval_sample(
    cache: &ModelCache,
    layout: &Layout,
    sample: &Sample,
    w: Weights,
    kind: ResidualKind,
    scratch: &mut Scratch,
    out: &mut Rows,
) -> Evaluated {
    let n = cache.n;
    let dim = layout.dim;
    let p = joint_chain(cache, layout, &sample.q, scratch);
    let t = p.compose(&cache.home);
    let tinv = t.inverse();
    // With a base block the measurement frame is `E` (`model.base`) from the robot's.
    let moved;
    let target = if layout.base_col.is_some() {
        moved = in_robot_frame(&cache.base_inv, &sample.target);
        &moved
    } else {
        &sample.target
    };
    let res = residual(cache, target, &t, &tinv, w, kind);
    for k in 0..res.rows {
        out[k][dim] = res.r[k];
    }

    // Home block in the frame after all joints.
    scratch.prev[n] = p;
    home_columns(cache, layout, &mut scratch.y);
    base_columns(layout, &mut scratch.y);
    to_residual_frame(cache, layout, &sample.target, kind, &tinv, scratch);

    // The residual's derivative, weighted: dr = -W map d.
    match &res.map {
        Some(m) => pose_rows(m, w, &scratch.z, dim, out),
        None => position_rows(&res.point, w, &scratch.z, dim, out),
    }
    target_columns(layout, &sample.target, &t, w, out);
    Evaluated {
        rows: res.rows,
        errors: res.errors,
    }
}

/// The joint chain: each joint's exponential, the running product `P_i` (into `scratch.prev`)
/// and the joints' columns in their own frames (into `scratch.y`). Returns `P_n`.
#[inline]
fn joint_chain(cache: &ModelCache, layout: &Layout, q: &[f64], scratch: &mut Scratch) -> Se3 {
    let mut p = Se3::IDENTITY;
    for i in 0..cache.n {
        let x = q[i] + cache.offsets[i];
        let xi = cache.screws[i] * x;
        let (e, jl) = lie::se3_exp_with_left_jacobian(&xi);
        scratch.prev[i] = p;
        p = p.compose(&e);
        let Block::Screw { dim: bd, basis, .. } = &layout.blocks[i] else {
            unreachable!("blocks 0..n are the joints' screw blocks")
        };
        let (c0, off) = layout.joint_cols[i];
        joint_columns(&jl, basis, *bd, x, c0, &mut scratch.y);
        if let Some(oc) = off {
            // d/dx of e^[A]x is A itself (J_l(xA) A = A).
            for k in 0..6 {
                scratch.y[k][oc] = cache.screws[i][k];
            }
        }
    }
    p
}

/// The joint columns in the joint's frame: `x [[J Bw], [Q Bw + J Bv]]` for the basis
/// `[Bw; Bv]`, into columns `c0..c0 + bd` of `y`.
#[inline]
fn joint_columns(
    jl: &Matrix6<f64>,
    basis: &Matrix6<f64>,
    bd: usize,
    x: f64,
    c0: usize,
    y: &mut Rows,
) {
    for c in 0..bd {
        let b = basis.column(c);
        for k in 0..3 {
            let (j0, j1, j2) = (jl[(k, 0)], jl[(k, 1)], jl[(k, 2)]);
            let (q0, q1, q2) = (jl[(3 + k, 0)], jl[(3 + k, 1)], jl[(3 + k, 2)]);
            y[k][c0 + c] = x * (j0 * b[0] + j1 * b[1] + j2 * b[2]);
            y[3 + k][c0 + c] =
                x * (q0 * b[0] + q1 * b[1] + q2 * b[2] + j0 * b[3] + j1 * b[4] + j2 * b[5]);
        }
    }
}

/// The measurement moved from the measurement frame into the robot's by `base_inv`.
#[inline]
fn in_robot_frame(base_inv: &Se3, target: &Target) -> Target {
    match target {
        Target::Pose(tm) => Target::Pose(base_inv.compose(tm)),
        Target::Position { position, point } => Target::Position {
            position: base_inv.transform_point(position),
            point: *point,
        },
        Target::Named { position, target } => Target::Named {
            position: base_inv.transform_point(position),
            target: *target,
        },
    }
}

/// The residual of one target, weighted, with what its rows need.
struct Residual {
    /// Rows: 6 for a pose, 3 for a position.
    rows: usize,
    /// The weighted residual (the first `rows` entries).
    r: Vector6<f64>,
    /// The residual's own derivative map (full poses only).
    map: Option<Matrix6<f64>>,
    /// The measured point in the base frame (position samples only; the tool origin otherwise).
    point: Vector3<f64>,
    /// The physical errors, as in [`Evaluated::errors`].
    errors: (f64, Option<f64>),
}

/// The residual of one target at the model pose `t` (`tinv` its inverse).
#[inline]
fn residual(
    cache: &ModelCache,
    target: &Target,
    t: &Se3,
    tinv: &Se3,
    w: Weights,
    kind: ResidualKind,
) -> Residual {
    match target {
        Target::Pose(tm) => pose_residual(tm, t, tinv, w, kind),
        Target::Position {
            position: pm,
            point,
        } => point_residual(pm, t.transform_point(point), w),
        Target::Named {
            position: pm,
            target,
        } => point_residual(pm, t.transform_point(&cache.targets[*target]), w),
    }
}

/// The residual of a full-pose target `tm`, in the frame `kind` says.
#[inline]
fn pose_residual(tm: &Se3, t: &Se3, tinv: &Se3, w: Weights, kind: ResidualKind) -> Residual {
    let (res, map) = match kind {
        ResidualKind::Tool => {
            let res = lie::se3_log(&tinv.compose(tm));
            (res, Some(lie::se3_left_jacobian_inv(&res)))
        }
        ResidualKind::Spatial => {
            let res = lie::se3_log(&tm.compose(tinv));
            (res, Some(lie::se3_right_jacobian_inv(&res)))
        }
    };
    let mut r = Vector6::zeros();
    for k in 0..3 {
        r[k] = res[k] * w.rot;
        r[3 + k] = res[3 + k] * w.pos;
    }
    let angle = (res[0] * res[0] + res[1] * res[1] + res[2] * res[2]).sqrt();
    Residual {
        rows: 6,
        r,
        map,
        point: t.trans,
        errors: ((tm.trans - t.trans).norm(), Some(angle)),
    }
}

/// The residual of a measured position `pm` of the point the model puts at `pw`.
#[inline]
fn point_residual(pm: &Vector3<f64>, pw: Vector3<f64>, w: Weights) -> Residual {
    let d = pm - pw;
    let mut r = Vector6::zeros();
    for k in 0..3 {
        r[k] = d[k] * w.pos;
    }
    Residual {
        rows: 3,
        r,
        map: None,
        point: pw,
        errors: (d.norm(), None),
    }
}

/// The home columns in the frame after all joints: `J_l(Gamma)`, times the home basis if any.
#[inline]
fn home_columns(cache: &ModelCache, layout: &Layout, y: &mut Rows) {
    let Some(hc) = layout.home_col else {
        return;
    };
    match &layout.home_basis {
        None => {
            for k in 0..6 {
                for c in 0..6 {
                    y[k][hc + c] = cache.home_jl[(k, c)];
                }
            }
        }
        Some((hd, b)) => {
            let cols = cache.home_jl * b;
            for k in 0..6 {
                for c in 0..*hd {
                    y[k][hc + c] = cols[(k, c)];
                }
            }
        }
    }
}

/// The base columns in the measurement frame: the identity.
#[inline]
fn base_columns(layout: &Layout, y: &mut Rows) {
    if let Some(bc) = layout.base_col {
        for k in 0..6 {
            for c in 0..6 {
                y[k][bc + c] = if k == c { 1.0 } else { 0.0 };
            }
        }
    }
}

/// Every block's columns moved to the residual's frame: `scratch.z = Ad(.) scratch.y`.
#[inline]
fn to_residual_frame(
    cache: &ModelCache,
    layout: &Layout,
    target: &Target,
    kind: ResidualKind,
    tinv: &Se3,
    scratch: &mut Scratch,
) {
    let n = cache.n;
    let frame = |s: &Se3| match (target, kind) {
        (Target::Pose(_), ResidualKind::Tool) => tinv.compose(s),
        _ => *s,
    };
    for i in 0..n {
        let s = frame(&scratch.prev[i]);
        let (c0, off) = layout.joint_cols[i];
        let bd = layout.blocks[i].dim();
        adjoint_columns(&s, &scratch.y, &mut scratch.z, c0, c0 + bd);
        if let Some(oc) = off {
            adjoint_columns(&s, &scratch.y, &mut scratch.z, oc, oc + 1);
        }
    }
    if let Some(hc) = layout.home_col {
        let s = frame(&scratch.prev[n]);
        let hd = layout.home_basis.as_ref().map_or(6, |h| h.0);
        adjoint_columns(&s, &scratch.y, &mut scratch.z, hc, hc + hd);
    }
    if let Some(bc) = layout.base_col {
        // A perturbation xi of E in the measurement frame is Ad(E^-1) xi in the robot's.
        let s = frame(&cache.base_inv);
        adjoint_columns(&s, &scratch.y, &mut scratch.z, bc, bc + 6);
    }
}

/// The pose rows: `out = -W m z` over columns `0..dim`, with `m = [[A, 0], [B, A]]`.
#[inline]
fn pose_rows(m: &Matrix6<f64>, w: Weights, z: &Rows, dim: usize, out: &mut Rows) {
    for k in 0..3 {
        let (a0, a1, a2) = (-w.rot * m[(k, 0)], -w.rot * m[(k, 1)], -w.rot * m[(k, 2)]);
        let (b0, b1, b2) = (
            -w.pos * m[(3 + k, 0)],
            -w.pos * m[(3 + k, 1)],
            -w.pos * m[(3 + k, 2)],
        );
        let (d0, d1, d2) = (
            -w.pos * m[(3 + k, 3)],
            -w.pos * m[(3 + k, 4)],
            -w.pos * m[(3 + k, 5)],
        );
        for c in 0..dim {
            out[k][c] = a0 * z[0][c] + a1 * z[1][c] + a2 * z[2][c];
            out[3 + k][c] = b0 * z[0][c]
                + b1 * z[1][c]
                + b2 * z[2][c]
                + d0 * z[3][c]
                + d1 * z[4][c]
                + d2 * z[5][c];
        }
    }
}

/// The position rows: `dp = z_v + z_w x p` (`pt` the measured point in the base frame),
/// `dr = -w dp`, over columns `0..dim`.
#[inline]
fn position_rows(pt: &Vector3<f64>, w: Weights, z: &Rows, dim: usize, out: &mut Rows) {
    let wp = -w.pos;
    for c in 0..dim {
        out[0][c] = wp * (z[3][c] + z[1][c] * pt.z - z[2][c] * pt.y);
        out[1][c] = wp * (z[4][c] + z[2][c] * pt.x - z[0][c] * pt.z);
        out[2][c] = wp * (z[5][c] + z[0][c] * pt.y - z[1][c] * pt.x);
    }
}

/// The target columns: `z` is zero there (no block writes them), so only the sample's own
/// target is non-zero: the point moves with the tool, `dp = R d(offset)`, so `dr = -w R`.
#[inline]
fn target_columns(layout: &Layout, target: &Target, t: &Se3, w: Weights, out: &mut Rows) {
    if let Target::Named { target, .. } = target {
        if let Some(&tc) = layout.target_cols.get(*target) {
            for k in 0..3 {
                for c in 0..3 {
                    out[k][tc + c] = -w.pos * t.rot[(k, c)];
                }
            }
        }
    }
}

/// Rows per accumulation chunk: small enough to stay in L1 with the Gram matrix.
const CHUNK_ROWS: usize = 64;

/// Accumulates `[J r]^T [J r]` over samples: a chunk of rows is gathered, then folded in with one
/// symmetric rank-k update ([`super::linalg::syrk_lower`], register-tiled), which runs far faster
/// than per-row rank-1 updates. Rows and the Gram matrix are stored with a leading dimension
/// `ld` padded to a multiple of 8 (the kernel's tile width), the padding zero. Allocated once per
/// solve; nothing is allocated per sample.
pub(crate) struct Accumulator {
    cols: usize,
    /// Row stride of `chunk` and of `gram`: `cols` rounded up to a multiple of 8.
    pub ld: usize,
    chunk: Vec<f64>,
    used: usize,
    /// Lower triangle, row-major with stride `ld`, of the `(dim+1) x (dim+1)`
    /// `[[J^T J, J^T r], [r^T J, r^T r]]`. Entries above the diagonal and in the padding are
    /// scratch of the kernel and meaningless.
    pub gram: Vec<f64>,
}

impl Accumulator {
    /// An accumulator for `dim` unknowns; `max_rows` (the most rows it will see) only bounds
    /// the chunk so that small problems do not allocate a full one.
    pub fn new(dim: usize, max_rows: usize) -> Self {
        let cols = dim + 1;
        let ld = cols.div_ceil(8) * 8;
        Accumulator {
            cols,
            ld,
            // At least one batch's rows (see `rows_mut`).
            chunk: vec![0.0; CHUNK_ROWS.min(max_rows.max(3 * super::batch::LANES)) * ld],
            used: 0,
            gram: vec![0.0; ld * ld],
        }
    }

    pub fn reset(&mut self) {
        self.used = 0;
        self.gram.iter_mut().for_each(|x| *x = 0.0);
    }

    #[inline]
    pub fn push(&mut self, row: &[f64]) {
        if self.used * self.ld == self.chunk.len() {
            self.flush();
        }
        // The padding columns of the chunk were zeroed at allocation and are never written.
        let u = self.used * self.ld;
        self.chunk[u..u + self.cols].copy_from_slice(&row[..self.cols]);
        self.used += 1;
    }

    /// The next `count` rows of the chunk (stride `ld`), to be written whole by the caller
    /// (columns `0..=dim`; the padding stays zero); flushes first if they do not fit.
    #[inline]
    pub fn rows_mut(&mut self, count: usize) -> &mut [f64] {
        assert!(
            count * self.ld <= self.chunk.len(),
            "a batch wider than the chunk"
        );
        if (self.used + count) * self.ld > self.chunk.len() {
            self.flush();
        }
        let u = self.used * self.ld;
        self.used += count;
        &mut self.chunk[u..u + count * self.ld]
    }

    pub fn flush(&mut self) {
        if self.used == 0 {
            return;
        }
        super::linalg::syrk_lower(&self.chunk, self.used, self.ld, &mut self.gram);
        self.used = 0;
    }

    /// `J^T J` entry (only the lower triangle of `gram` is accumulated).
    #[inline]
    pub fn a(&self, i: usize, j: usize) -> f64 {
        let (hi, lo) = if i >= j { (i, j) } else { (j, i) };
        self.gram[hi * self.ld + lo]
    }

    /// `J^T r` entry: row `dim` of the lower triangle.
    #[inline]
    pub fn g(&self, i: usize) -> f64 {
        self.gram[(self.cols - 1) * self.ld + i]
    }

    /// `r^T r`.
    pub fn cost(&self) -> f64 {
        self.gram[(self.cols - 1) * self.ld + self.cols - 1]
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
        let mut scratch = Scratch::new();
        let nr = eval_sample(&cache, layout, s, w, kind, &mut scratch, &mut rows).rows;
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
            check(
                &m,
                false,
                |t| {
                    let point = nalgebra::Vector3::new(30.0, -20.0, 45.0);
                    Target::Position {
                        position: t.transform_point(&point),
                        point,
                    }
                },
                ResidualKind::Tool,
            );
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
            |t| Target::Position {
                position: t.trans,
                point: nalgebra::Vector3::zeros(),
            },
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
        let mut acc = Accumulator::new(layout.dim, 1000);
        let mut all = Vec::new();
        let mut rows = [[0.0; MAX_DIM + 1]; 6];
        let mut scratch = Scratch::new();
        // 150 samples: crosses the chunk boundary twice, mixing pose and position samples.
        for k in 0..150 {
            let q: Vec<f64> = (0..6).map(|i| ((k * 13 + i) as f64).sin() * 3.0).collect();
            let t = truth.forward(&q);
            let target = if k % 3 == 0 {
                Target::Position {
                    position: t.trans,
                    point: nalgebra::Vector3::zeros(),
                }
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
                &mut scratch,
                &mut rows,
            )
            .rows;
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
                let e = (g[(i, j)] - acc.a(i, j)).abs();
                assert!(e <= 1e-9 * g[(i, j)].abs().max(1.0), "({i},{j})");
            }
        }
    }
}
