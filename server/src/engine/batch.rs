//! The per-sample pass of [`super::jacobian::eval_sample`], four full-pose samples at a time.
//!
//! Every quantity that differs between samples (joint values, poses, residuals, Jacobian
//! entries) is a lane of [`F4`], so the arithmetic of four samples runs as one stream of 4-wide
//! vector operations instead of four scalar ones. Only what must branch per sample stays scalar:
//! the five exponential coefficients of each joint (one `sin_cos` each, or a series near zero)
//! and the residual's logarithm with its inverse Jacobian.
//!
//! The Jacobian columns of a joint are linear in model-constant matrices, which are formed once
//! per evaluation in [`BatchModel`]. With the joint's screw `A = (w, v)`, `K = [w]`, value `x`,
//! `t = |x w|` and the coefficients `a, b, c, c2, c3` of [`lie::se3_coefficients`] at `t`, the
//! exponential of `x A` is `R = I + a x K + b x^2 K^2`, `p = x v + b x^2 K v + c x^3 K^2 v`, and
//! its left Jacobian `[[J, 0], [Q, J]]` has `J = I + b x K + c x^2 K^2` and (Barfoot's `Q`,
//! written out in `poe_calib_proto::lie`) `Q = x(1/2 - 2 c2 t^2) [v] + x^2 c (v w^T + w v^T)
//! + x^3 s (3 c2 - c) K + x^3 c2 [(w x v) x w] - 2 x^4 c3 s w w^T + x^2 s (2 c3 t^2 - 2 c) I`
//! with `s = w . v`. The joint's columns in its own frame, `x J_l(x A) N` for the block basis
//! `N = [N_w; N_v]`, are then
//! - top: `x N_w + b x^2 K N_w + c x^3 K^2 N_w`,
//! - bottom: `x N_v + b x^2 K N_v + c x^3 K^2 N_v + x Q N_w`, where `x Q N_w` is the same sum
//!   of six constant matrices (`[v] N_w`, `(v w^T + w v^T) N_w`, ...) with the coefficients
//!   above times `x`.
//!
//! Each column is then moved to the residual's frame and mapped by the residual's derivative
//! in registers and written straight into the accumulators' row chunks. The result equals
//! `eval_sample`'s to rounding (a test holds it to 1e-12).

use super::jacobian::{Accumulator, Evaluated, ModelCache, ResidualKind, Weights};
use super::params::{Block, Layout};
use nalgebra::Matrix3;
use poe_calib_proto::lie::{self, Se3};
use poe_calib_proto::{Sample, Target, MAX_JOINTS};
use std::ops::{Add, AddAssign, Mul, Neg, Sub};

/// Samples per batch.
pub(crate) const LANES: usize = 4;

/// One value per sample of a batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(32))]
pub(crate) struct F4(pub [f64; LANES]);

impl F4 {
    #[inline(always)]
    pub fn splat(x: f64) -> F4 {
        F4([x; LANES])
    }
}

macro_rules! lanewise {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                F4([self.0[0] $op o.0[0], self.0[1] $op o.0[1], self.0[2] $op o.0[2], self.0[3] $op o.0[3]])
            }
        }
        impl $tr<f64> for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: f64) -> F4 {
                F4([self.0[0] $op o, self.0[1] $op o, self.0[2] $op o, self.0[3] $op o])
            }
        }
    };
}
lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);

impl Neg for F4 {
    type Output = F4;
    #[inline(always)]
    fn neg(self) -> F4 {
        F4([-self.0[0], -self.0[1], -self.0[2], -self.0[3]])
    }
}

impl AddAssign for F4 {
    #[inline(always)]
    fn add_assign(&mut self, o: F4) {
        *self = *self + o;
    }
}

/// A 3x3 matrix of lanes, row-major.
type M3 = [[F4; 3]; 3];
/// A 3-vector of lanes.
type V3 = [F4; 3];
/// The weighted derivative maps `[[a, 0], [b, d]]` of a batch's residuals.
type Maps = [[[F4; 3]; 3]; 3];

/// Four poses.
#[derive(Clone, Copy)]
struct Pose4 {
    rot: M3,
    trans: V3,
}

impl Pose4 {
    fn identity() -> Self {
        let (o, z) = (F4::splat(1.0), F4::splat(0.0));
        Pose4 {
            rot: [[o, z, z], [z, o, z], [z, z, o]],
            trans: [z; 3],
        }
    }

    fn splat(s: &Se3) -> Self {
        Pose4 {
            rot: std::array::from_fn(|r| std::array::from_fn(|c| F4::splat(s.rot[(r, c)]))),
            trans: std::array::from_fn(|r| F4::splat(s.trans[r])),
        }
    }

    #[inline(always)]
    fn compose(&self, o: &Pose4) -> Pose4 {
        let (a, b, t) = (&self.rot, &o.rot, &o.trans);
        let mut out = Pose4 {
            rot: [[F4::default(); 3]; 3],
            trans: [F4::default(); 3],
        };
        for r in 0..3 {
            for c in 0..3 {
                out.rot[r][c] = a[r][0] * b[0][c] + a[r][1] * b[1][c] + a[r][2] * b[2][c];
            }
            out.trans[r] = a[r][0] * t[0] + a[r][1] * t[1] + a[r][2] * t[2] + self.trans[r];
        }
        out
    }

    #[inline(always)]
    fn inverse(&self) -> Pose4 {
        let (a, t) = (&self.rot, &self.trans);
        let mut out = Pose4 {
            rot: [[F4::default(); 3]; 3],
            trans: [F4::default(); 3],
        };
        for r in 0..3 {
            for c in 0..3 {
                out.rot[r][c] = a[c][r];
            }
            out.trans[r] = -(a[0][r] * t[0] + a[1][r] * t[1] + a[2][r] * t[2]);
        }
        out
    }

    fn lane(&self, l: usize) -> Se3 {
        Se3 {
            rot: Matrix3::from_fn(|r, c| self.rot[r][c].0[l]),
            trans: nalgebra::Vector3::from_fn(|r, _| self.trans[r].0[l]),
        }
    }
}

/// Up to six columns of a 3-row model-constant matrix.
type C3 = [[f64; 6]; 3];

/// One joint's model-constant pieces.
#[derive(Clone, Copy, Default)]
struct JointConsts {
    /// `[w]`, `[w]^2` and `|w|`.
    k: [[f64; 3]; 3],
    k2: [[f64; 3]; 3],
    wnorm: f64,
    /// `s = w . v`.
    s: f64,
    /// `v`, `K v`, `K^2 v` (the exponential's translation).
    v: [f64; 3],
    kv: [f64; 3],
    k2v: [f64; 3],
    /// The offset's column `A` itself.
    screw: [f64; 6],
    offset: f64,
    /// Block basis products: `N_w, K N_w, K^2 N_w`, `N_v, K N_v, K^2 N_v`, and the `Q` terms
    /// `[v] N_w, (v w^T + w v^T) N_w, [(w x v) x w] N_w, w w^T N_w`.
    nw: C3,
    knw: C3,
    k2nw: C3,
    nv: C3,
    knv: C3,
    k2nv: C3,
    hv_nw: C3,
    svw_nw: C3,
    hu_nw: C3,
    ww_nw: C3,
    /// Block width and first column; the offset column if estimated.
    bd: usize,
    c0: usize,
    off: Option<usize>,
}

/// The model in the form the batched pass wants, rebuilt once per evaluation.
pub(crate) struct BatchModel {
    n: usize,
    joints: [JointConsts; MAX_JOINTS],
    home: Pose4,
    /// `J_l(Gamma)`, the home block's columns in the frame after the joints.
    home_jl: [[f64; 6]; 6],
    home_col: Option<usize>,
    /// Columns of the home block (6 unless half of `M` is held).
    home_dim: usize,
    /// The named targets' columns (zero in full-pose rows).
    target_cols: std::ops::Range<usize>,
    dim: usize,
}

fn mat3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// `m x (3 x bd block of basis rows r0..r0 + 3)`.
fn times_basis(m: &Matrix3<f64>, basis: &nalgebra::Matrix6<f64>, r0: usize, bd: usize) -> C3 {
    let mut out = [[0.0; 6]; 3];
    for r in 0..3 {
        for c in 0..bd {
            out[r][c] = (0..3).map(|k| m[(r, k)] * basis[(r0 + k, c)]).sum();
        }
    }
    out
}

impl BatchModel {
    /// Rebuilds the constants for the cached model and layout, in place.
    fn load(&mut self, cache: &ModelCache, layout: &Layout) {
        for (i, jc) in self.joints.iter_mut().enumerate().take(cache.n) {
            let Block::Screw { dim: bd, basis, .. } = &layout.blocks[i] else {
                unreachable!("blocks 0..n are the joints' screw blocks")
            };
            let screw = cache.screws[i];
            let w = lie::angular(&screw);
            let v = lie::linear(&screw);
            let k = lie::hat(&w);
            let k2 = k * k;
            let id = Matrix3::identity();
            let hv = lie::hat(&v);
            let svw = v * w.transpose() + w * v.transpose();
            let hu = lie::hat(&w.cross(&v).cross(&w));
            let ww = w * w.transpose();
            let (c0, off) = layout.joint_cols[i];
            *jc = JointConsts {
                k: mat3(&k),
                k2: mat3(&k2),
                wnorm: w.norm(),
                s: w.dot(&v),
                v: v.into(),
                kv: (k * v).into(),
                k2v: (k2 * v).into(),
                screw: screw.into(),
                offset: cache.offsets[i],
                nw: times_basis(&id, basis, 0, *bd),
                knw: times_basis(&k, basis, 0, *bd),
                k2nw: times_basis(&k2, basis, 0, *bd),
                nv: times_basis(&id, basis, 3, *bd),
                knv: times_basis(&k, basis, 3, *bd),
                k2nv: times_basis(&k2, basis, 3, *bd),
                hv_nw: times_basis(&hv, basis, 0, *bd),
                svw_nw: times_basis(&svw, basis, 0, *bd),
                hu_nw: times_basis(&hu, basis, 0, *bd),
                ww_nw: times_basis(&ww, basis, 0, *bd),
                bd: *bd,
                c0,
                off,
            };
        }
        self.n = cache.n;
        self.home = Pose4::splat(&cache.home);
        let home_cols = match &layout.home_basis {
            Some((_, b)) => cache.home_jl * b,
            None => cache.home_jl,
        };
        self.home_jl = std::array::from_fn(|r| std::array::from_fn(|c| home_cols[(r, c)]));
        self.home_dim = layout.home_basis.as_ref().map_or(6, |h| h.0);
        self.home_col = layout.home_col;
        let t0 = layout.target_cols.first().copied().unwrap_or(0);
        self.target_cols = t0..t0 + 3 * layout.target_cols.len();
        self.dim = layout.dim;
    }
}

/// Per-joint lane coefficients of the column formula (module doc): `f = (x, b x^2, c x^3)` for
/// `N`, `K N`, `K^2 N`, and `g` for the six `x Q N_w` terms.
#[derive(Clone, Copy, Default)]
struct Coeffs {
    f: [F4; 3],
    g: [F4; 6],
}

/// The batched pass's model constants and per-batch scratch, allocated once per solve.
pub(crate) struct BatchScratch {
    model: BatchModel,
    coeffs: [Coeffs; MAX_JOINTS],
    prev: [Pose4; MAX_JOINTS + 1],
}

impl BatchScratch {
    pub fn new() -> Box<Self> {
        Box::new(BatchScratch {
            model: BatchModel {
                n: 0,
                joints: [JointConsts::default(); MAX_JOINTS],
                home: Pose4::identity(),
                home_jl: [[0.0; 6]; 6],
                home_col: None,
                home_dim: 6,
                target_cols: 0..0,
                dim: 0,
            },
            coeffs: [Coeffs::default(); MAX_JOINTS],
            prev: [Pose4::identity(); MAX_JOINTS + 1],
        })
    }

    /// Loads the model constants for one evaluation.
    pub fn load(&mut self, cache: &ModelCache, layout: &Layout) {
        self.model.load(cache, layout);
    }
}

/// Moves one column `y = (y_w, y_v)` by `Ad(s)` and maps it by the residual's weighted
/// derivative `[[a, 0], [b, d]]`: returns the six output entries.
#[inline(always)]
fn column(s: &Pose4, map: &Maps, y: [F4; 6]) -> [F4; 6] {
    let r = &s.rot;
    let zw: V3 = [
        r[0][0] * y[0] + r[0][1] * y[1] + r[0][2] * y[2],
        r[1][0] * y[0] + r[1][1] * y[1] + r[1][2] * y[2],
        r[2][0] * y[0] + r[2][1] * y[1] + r[2][2] * y[2],
    ];
    let p = &s.trans;
    let zv: V3 = [
        r[0][0] * y[3] + r[0][1] * y[4] + r[0][2] * y[5] + (p[1] * zw[2] - p[2] * zw[1]),
        r[1][0] * y[3] + r[1][1] * y[4] + r[1][2] * y[5] + (p[2] * zw[0] - p[0] * zw[2]),
        r[2][0] * y[3] + r[2][1] * y[4] + r[2][2] * y[5] + (p[0] * zw[1] - p[1] * zw[0]),
    ];
    let [a, b, d] = map;
    let mut out = [F4::default(); 6];
    for k in 0..3 {
        out[k] = a[k][0] * zw[0] + a[k][1] * zw[1] + a[k][2] * zw[2];
        out[3 + k] = b[k][0] * zw[0]
            + b[k][1] * zw[1]
            + b[k][2] * zw[2]
            + (d[k][0] * zv[0] + d[k][1] * zv[1] + d[k][2] * zv[2]);
    }
    out
}

multiversion! {
/// Evaluates four full-pose samples, pushing their weighted rows into `rot` (rows 0..3 of each
/// sample) and `pos` (rows 3..6), in sample order. Returns what `eval_sample` returns per
/// sample, and whether each sample's residual is finite.
#[allow(clippy::too_many_arguments)]
pub(crate) fn eval_batch(
    samples: [&Sample; LANES],
    w: [Weights; LANES],
    kind: ResidualKind,
    scratch: &mut BatchScratch,
    rot: &mut Accumulator,
    pos: &mut Accumulator,
) -> [(Evaluated, bool); LANES] {
    eval_batch_body(samples, w, kind, scratch, rot, pos)
}
}

#[inline(always)]
fn eval_batch_body(
    samples: [&Sample; LANES],
    w: [Weights; LANES],
    kind: ResidualKind,
    scratch: &mut BatchScratch,
    rot_acc: &mut Accumulator,
    pos_acc: &mut Accumulator,
) -> [(Evaluated, bool); LANES] {
    let BatchScratch {
        model: bm,
        coeffs,
        prev,
    } = scratch;
    let n = bm.n;
    // Joints: exponentials, the running product, and each joint's column coefficients.
    let p = joint_chain(bm, &samples, coeffs, prev);
    prev[n] = p;
    let t = p.compose(&bm.home);
    let tinv = t.inverse();
    let (res, map, out) = residuals(&samples, &w, kind, &t, &tinv);

    // Rows: lane l's rotation rows are rot rows 3l..3l + 3 of this batch, its position rows pos
    // rows 3l..3l + 3.
    let mut sink = Sink {
        rot_ld: rot_acc.ld,
        pos_ld: pos_acc.ld,
        rot: rot_acc.rows_mut(3 * LANES),
        pos: pos_acc.rows_mut(3 * LANES),
    };
    sink.put(bm.dim, res);
    let frame = |s: &Pose4| match kind {
        ResidualKind::Tool => tinv.compose(s),
        ResidualKind::Spatial => *s,
    };
    for i in 0..n {
        joint_columns(&bm.joints[i], &frame(&prev[i]), &map, &coeffs[i], &mut sink);
    }
    if let Some(hc) = bm.home_col {
        home_columns(bm, hc, &frame(&prev[n]), &map, &mut sink);
    }
    for c in bm.target_cols.clone() {
        sink.put(c, [F4::default(); 6]);
    }
    out
}

/// The joint chain of a batch: each joint's exponential, the running product (into `prev`)
/// and each joint's column coefficients (into `coeffs`). Returns the product of all joints.
#[inline(always)]
fn joint_chain(
    bm: &BatchModel,
    samples: &[&Sample; LANES],
    coeffs: &mut [Coeffs; MAX_JOINTS],
    prev: &mut [Pose4; MAX_JOINTS + 1],
) -> Pose4 {
    let mut p = Pose4::identity();
    for i in 0..bm.n {
        let jc = &bm.joints[i];
        let x = F4([
            samples[0].q[i] + jc.offset,
            samples[1].q[i] + jc.offset,
            samples[2].q[i] + jc.offset,
            samples[3].q[i] + jc.offset,
        ]);
        let (e, cf) = joint_exponential(jc, x);
        prev[i] = p;
        p = p.compose(&e);
        coeffs[i] = cf;
    }
    p
}

/// One joint's exponential at the lanes' values `x`, and its column coefficients.
#[inline(always)]
fn joint_exponential(jc: &JointConsts, x: F4) -> (Pose4, Coeffs) {
    let mut cf = [F4::default(); 5];
    for l in 0..LANES {
        let c = lie::se3_coefficients(x.0[l].abs() * jc.wnorm);
        for k in 0..5 {
            cf[k].0[l] = c[k];
        }
    }
    let [a, b, c, c2, c3] = cf;
    let x2 = x * x;
    let x3 = x2 * x;
    let t2 = x2 * (jc.wnorm * jc.wnorm);
    let (ra, rb) = (a * x, b * x2);
    let (f1, f2) = (b * x2, c * x3);
    let mut e = Pose4 {
        rot: [[F4::default(); 3]; 3],
        trans: [F4::default(); 3],
    };
    for r in 0..3 {
        for cc in 0..3 {
            let id = if r == cc { 1.0 } else { 0.0 };
            e.rot[r][cc] = ra * jc.k[r][cc] + rb * jc.k2[r][cc] + id;
        }
        e.trans[r] = x * jc.v[r] + f1 * jc.kv[r] + f2 * jc.k2v[r];
    }
    // x Q N_w coefficients (module doc), each times x.
    let x4 = x2 * x2;
    let s = jc.s;
    let coeffs = Coeffs {
        f: [x, f1, f2],
        g: [
            x2 * (F4::splat(0.5) - c2 * t2 * 2.0),
            x3 * c,
            x4 * (c2 * 3.0 - c) * s,
            x4 * c2,
            x4 * x * c3 * (-2.0 * s),
            x3 * (c3 * t2 * 2.0 - c * 2.0) * s,
        ],
    };
    (e, coeffs)
}

/// The residuals of a batch (scalar per sample) at the model poses `t` (`tinv` their inverses):
/// the weighted residuals, the weighted derivative maps, and what each sample reports.
#[inline(always)]
fn residuals(
    samples: &[&Sample; LANES],
    w: &[Weights; LANES],
    kind: ResidualKind,
    t: &Pose4,
    tinv: &Pose4,
) -> ([F4; 6], Maps, [(Evaluated, bool); LANES]) {
    let mut res = [F4::default(); 6];
    let mut map = [[[F4::default(); 3]; 3]; 3];
    let mut out = [(
        Evaluated {
            rows: 6,
            errors: (0.0, None),
        },
        true,
    ); LANES];
    for l in 0..LANES {
        let Target::Pose(tm) = &samples[l].target else {
            unreachable!("batches hold full-pose samples only")
        };
        out[l] = lane_residual(
            tm,
            &t.lane(l),
            &tinv.lane(l),
            w[l],
            kind,
            l,
            &mut res,
            &mut map,
        );
    }
    (res, map, out)
}

/// The residual of lane `l`'s target `tm` at the model pose `tl` (`tinv_l` its inverse), into
/// lane `l` of `res` and `map`; returns what the sample reports and whether it is finite.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn lane_residual(
    tm: &Se3,
    tl: &Se3,
    tinv_l: &Se3,
    wl: Weights,
    kind: ResidualKind,
    l: usize,
    res: &mut [F4; 6],
    map: &mut Maps,
) -> (Evaluated, bool) {
    let (r, m) = match kind {
        ResidualKind::Tool => {
            let r = lie::se3_log(&tinv_l.compose(tm));
            (r, lie::se3_left_jacobian_inv(&r))
        }
        ResidualKind::Spatial => {
            let r = lie::se3_log(&tm.compose(tinv_l));
            (r, lie::se3_right_jacobian_inv(&r))
        }
    };
    let mut sq = 0.0;
    for k in 0..3 {
        res[k].0[l] = r[k] * wl.rot;
        res[3 + k].0[l] = r[3 + k] * wl.pos;
        for j in 0..3 {
            map[0][k][j].0[l] = -wl.rot * m[(k, j)];
            map[1][k][j].0[l] = -wl.pos * m[(3 + k, j)];
            map[2][k][j].0[l] = -wl.pos * m[(3 + k, 3 + j)];
        }
    }
    for k in 0..6 {
        sq += res[k].0[l] * res[k].0[l];
    }
    let angle = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    (
        Evaluated {
            rows: 6,
            errors: ((tm.trans - tl.trans).norm(), Some(angle)),
        },
        sq.is_finite(),
    )
}

/// A batch's rows in the accumulators' chunks: lane `l`'s rotation rows are `rot` rows
/// `3l..3l + 3`, its position rows `pos` rows `3l..3l + 3` (strides `rot_ld`, `pos_ld`).
struct Sink<'a> {
    rot: &'a mut [f64],
    pos: &'a mut [f64],
    rot_ld: usize,
    pos_ld: usize,
}

impl Sink<'_> {
    /// Writes one column's six outputs of every lane.
    #[inline(always)]
    fn put(&mut self, col: usize, o: [F4; 6]) {
        for l in 0..LANES {
            for k in 0..3 {
                self.rot[(3 * l + k) * self.rot_ld + col] = o[k].0[l];
                self.pos[(3 * l + k) * self.pos_ld + col] = o[3 + k].0[l];
            }
        }
    }
}

/// The joint columns of one joint (and its offset column), moved by `s` and mapped.
#[inline(always)]
fn joint_columns(jc: &JointConsts, s: &Pose4, map: &Maps, cf: &Coeffs, sink: &mut Sink<'_>) {
    let Coeffs { f, g } = *cf;
    for cc in 0..jc.bd {
        let mut y = [F4::default(); 6];
        for r in 0..3 {
            y[r] = f[0] * jc.nw[r][cc] + f[1] * jc.knw[r][cc] + f[2] * jc.k2nw[r][cc];
            y[3 + r] = f[0] * jc.nv[r][cc]
                + f[1] * jc.knv[r][cc]
                + f[2] * jc.k2nv[r][cc]
                + (g[0] * jc.hv_nw[r][cc] + g[1] * jc.svw_nw[r][cc])
                + (g[2] * jc.knw[r][cc] + g[3] * jc.hu_nw[r][cc])
                + (g[4] * jc.ww_nw[r][cc] + g[5] * jc.nw[r][cc]);
        }
        sink.put(jc.c0 + cc, column(s, map, y));
    }
    if let Some(oc) = jc.off {
        // d/dx of e^[A]x is A itself.
        let y = jc.screw.map(F4::splat);
        sink.put(oc, column(s, map, y));
    }
}

/// The home columns (from column `hc`), moved by `s` and mapped.
#[inline(always)]
fn home_columns(bm: &BatchModel, hc: usize, s: &Pose4, map: &Maps, sink: &mut Sink<'_>) {
    for cc in 0..bm.home_dim {
        let h = &bm.home_jl;
        let y = [0, 1, 2, 3, 4, 5].map(|r| F4::splat(h[r][cc]));
        sink.put(hc + cc, column(s, map, y));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::jacobian::{eval_sample, Rows, Scratch, MAX_DIM};
    use poe_calib_client::{simulate, Noise, SimConfig};
    use poe_calib_proto::{builtin, JointKind, PoeModel};
    use std::f64::consts::PI;

    /// A helical joint and nonzero offsets, so that every term of the column formula (the
    /// `w . v` ones vanish for revolute joints) and the offset columns are exercised.
    fn helical_variant() -> PoeModel {
        let mut m = builtin::puma560_actual();
        m.joints[2].kind = JointKind::Helical;
        m.joints[2].screw[3] += 0.3;
        m.joints[2].screw[5] -= 0.2;
        for (i, j) in m.joints.iter_mut().enumerate() {
            j.offset = 0.01 * (i as f64 + 1.0);
        }
        m
    }

    /// The Gram matrices `[J r]^T [J r]` (rotation rows, position rows) of a set of full-pose
    /// samples, and their errors, by the scalar pass or the batched one.
    fn grams(
        model: &PoeModel,
        offsets: bool,
        kind: ResidualKind,
        samples: &[Sample],
        batched: bool,
    ) -> (Accumulator, Accumulator, Vec<(f64, Option<f64>)>) {
        let layout = Layout::new(model, offsets);
        let cache = ModelCache::new(model);
        let mut scratch = Scratch::new();
        scratch.batch.load(&cache, &layout);
        let rows_total = 6 * samples.len();
        let mut rot = Accumulator::new(layout.dim, rows_total);
        let mut pos = Accumulator::new(layout.dim, rows_total);
        rot.reset();
        pos.reset();
        let w = |i: usize| Weights {
            rot: 50.0 + i as f64,
            pos: 0.5 + 0.1 * i as f64,
        };
        let mut errors = Vec::new();
        if batched {
            for (b, chunk) in samples.chunks_exact(LANES).enumerate() {
                let ss: [&Sample; LANES] = std::array::from_fn(|l| &chunk[l]);
                let ws = std::array::from_fn(|l| w(b * LANES + l));
                for (ev, finite) in eval_batch(ss, ws, kind, &mut scratch.batch, &mut rot, &mut pos)
                {
                    assert!(finite);
                    errors.push(ev.errors);
                }
            }
        } else {
            let mut rows: Rows = [[0.0; MAX_DIM + 1]; 6];
            for (i, s) in samples.iter().enumerate() {
                let ev = eval_sample(&cache, &layout, s, w(i), kind, &mut scratch, &mut rows);
                errors.push(ev.errors);
                for (k, row) in rows.iter().enumerate().take(6) {
                    if k < 3 {
                        rot.push(row);
                    } else {
                        pos.push(row);
                    }
                }
            }
        }
        rot.flush();
        pos.flush();
        (rot, pos, errors)
    }

    #[test]
    fn the_batched_pass_equals_the_scalar_one() {
        let mut checked = 0;
        for (truth, nominal) in [
            (builtin::puma560_actual(), builtin::puma560_nominal()),
            (builtin::scara_actual(), builtin::scara_nominal()),
            (builtin::elbow3r_actual(), builtin::elbow3r_nominal()),
            (helical_variant(), builtin::puma560_nominal()),
        ] {
            let mut data = simulate(
                &truth,
                &SimConfig {
                    poses: 12,
                    noise: Noise::Paper {
                        pos: 1.0,
                        rot: 0.01,
                    },
                    seed: 7,
                    ..Default::default()
                },
            );
            // Joint values at and near zero and near pi, where the coefficients switch to
            // series or lose precision.
            for (k, v) in [0.0, 1e-9, -1e-5, PI - 2e-6, -PI + 5e-8]
                .into_iter()
                .enumerate()
            {
                data.samples[k].q[k % truth.dof()] = v;
            }
            // Evaluate at the truth with the offsets of the helical variant too.
            let at = if truth.name == nominal.name {
                &nominal
            } else {
                &truth
            };
            for model in [at, &nominal] {
                for offsets in [false, true] {
                    for kind in [ResidualKind::Tool, ResidualKind::Spatial] {
                        let (r1, p1, e1) = grams(model, offsets, kind, &data.samples, false);
                        let (r2, p2, e2) = grams(model, offsets, kind, &data.samples, true);
                        let cols = Layout::new(model, offsets).dim + 1;
                        for (a, b) in [(&r1, &r2), (&p1, &p2)] {
                            for i in 0..cols {
                                for j in 0..=i {
                                    let scale = (a.a(i, i) * a.a(j, j)).sqrt().max(1e-300);
                                    let (x, y) = (a.a(i, j), b.a(i, j));
                                    assert!(
                                        (x - y).abs() <= 1e-12 * scale,
                                        "{} offsets {offsets} {kind:?} ({i},{j}): {x} vs {y}",
                                        model.name
                                    );
                                }
                            }
                        }
                        for (x, y) in e1.iter().zip(&e2) {
                            assert!((x.0 - y.0).abs() <= 1e-12 * x.0.max(1.0));
                            assert!((x.1.unwrap() - y.1.unwrap()).abs() <= 1e-12);
                        }
                        checked += 1;
                    }
                }
            }
        }
        assert_eq!(checked, 32);
    }
}
