//! Closed-form Lie-group maths for SO(3) and SE(3): hat/vee, exp, log, adjoint and left Jacobians.
//! Owns every formula the kinematics and the identification Jacobian are built from.
//!
//! Conventions (see docs/METHOD.md): a twist is the 6-vector `(w, v)`, angular part
//! first, and `[xi] = [[ [w], v ], [0, 0]]`. Poses are named `a_from_b`: composition reads right to
//! left. All coefficient functions switch to their Taylor series below [`SERIES_THRESHOLD`] so that
//! nothing divides 0 by 0; above it the closed forms lose at most a few ulps in absolute terms.

use nalgebra::{Matrix3, Matrix4, Matrix6, Vector3, Vector6};

/// A twist `(w, v)`: angular velocity first, then linear.
pub type Twist = Vector6<f64>;

/// Below this rotation angle (rad) the `sin`/`cos` coefficient functions use Taylor series
/// (kept to the theta^10 term: the truncation error is below 1e-16 relative here). Just above
/// it the closed forms of the higher coefficients lose a few digits to cancellation (about 2e-12
/// relative for `c3`), which the small `theta` multiplying them makes negligible in absolute terms.
pub const SERIES_THRESHOLD: f64 = 0.25;

/// A rigid transform `x_target = rot * x_source + trans`, stored as rotation and translation.
///
/// Cheaper to compose than a 4x4 matrix (36 multiplications against 64) and the form the hot
/// loops of the solver use.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3 {
    /// Rotation part, orthonormal with determinant +1.
    pub rot: Matrix3<f64>,
    /// Translation part, in the model's length unit.
    pub trans: Vector3<f64>,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Se3 {
    /// The identity transform.
    pub const IDENTITY: Se3 = Se3 {
        rot: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        trans: Vector3::new(0.0, 0.0, 0.0),
    };

    /// Builds a transform from its parts (no orthonormality check).
    pub fn new(rot: Matrix3<f64>, trans: Vector3<f64>) -> Self {
        Self { rot, trans }
    }

    /// The rigid inverse `[R^T, -R^T p]`.
    pub fn inverse(&self) -> Self {
        let rt = self.rot.transpose();
        Self {
            rot: rt,
            trans: -(rt * self.trans),
        }
    }

    /// `self * other`, i.e. `a_from_c = a_from_b * b_from_c`.
    #[inline]
    pub fn compose(&self, other: &Se3) -> Se3 {
        Se3 {
            rot: self.rot * other.rot,
            trans: self.rot * other.trans + self.trans,
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rot * p + self.trans
    }

    /// The homogeneous 4x4 matrix.
    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rot);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.trans);
        m
    }

    /// Takes the rotation and translation blocks of a homogeneous matrix (the last row is not
    /// checked here; file loaders validate it).
    pub fn from_matrix(m: &Matrix4<f64>) -> Self {
        Self {
            rot: m.fixed_view::<3, 3>(0, 0).into_owned(),
            trans: m.fixed_view::<3, 1>(0, 3).into_owned(),
        }
    }

    /// The 6x6 adjoint `Ad_T = [[R, 0], [[p] R, R]]`, mapping twists in frame b to frame a:
    /// `[Ad_T xi] = T [xi] T^-1`.
    pub fn adjoint(&self) -> Matrix6<f64> {
        let mut ad = Matrix6::zeros();
        let pr = hat(&self.trans) * self.rot;
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rot);
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&self.rot);
        ad.fixed_view_mut::<3, 3>(3, 0).copy_from(&pr);
        ad
    }

    /// `Ad_T * xi` without forming the 6x6 matrix.
    pub fn adjoint_apply(&self, xi: &Twist) -> Twist {
        let w = self.rot * xi.fixed_rows::<3>(0);
        let v = self.trans.cross(&w) + self.rot * xi.fixed_rows::<3>(3);
        twist(&w, &v)
    }

    /// Largest deviation of `R^T R` from the identity, a measure of non-orthonormality.
    pub fn orthonormality_error(rot: &Matrix3<f64>) -> f64 {
        (rot.transpose() * rot - Matrix3::identity()).amax()
    }
}

/// Stacks `(w, v)` into a twist.
#[inline]
pub fn twist(w: &Vector3<f64>, v: &Vector3<f64>) -> Twist {
    Twist::new(w.x, w.y, w.z, v.x, v.y, v.z)
}

/// Angular part of a twist.
#[inline]
pub fn angular(xi: &Twist) -> Vector3<f64> {
    xi.fixed_rows::<3>(0).into_owned()
}

/// Linear part of a twist.
#[inline]
pub fn linear(xi: &Twist) -> Vector3<f64> {
    xi.fixed_rows::<3>(3).into_owned()
}

/// The skew-symmetric matrix `[w]` with `[w] x = w x x`.
#[inline]
pub fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// Inverse of [`hat`] for the skew part of a matrix: `vee(A) = vee((A - A^T) / 2)`.
#[inline]
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

/// The 4x4 matrix `[xi]` of a twist.
pub fn hat6(xi: &Twist) -> Matrix4<f64> {
    let mut m = Matrix4::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&hat(&angular(xi)));
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&linear(xi));
    m
}

/// Evaluates `sum_k c[k] * t2^k` (Horner).
#[inline]
fn series(t2: f64, c: &[f64]) -> f64 {
    c.iter().rev().fold(0.0, |acc, &ck| acc * t2 + ck)
}

/// The SO(3) coefficient functions of angle `t`:
/// `a = sin t / t`, `b = (1 - cos t) / t^2`, `c = (t - sin t) / t^3`.
#[inline]
fn so3_coefficients(t: f64) -> (f64, f64, f64) {
    let t2 = t * t;
    if t < SERIES_THRESHOLD {
        (
            series(
                t2,
                &[
                    1.0,
                    -1.0 / 6.0,
                    1.0 / 120.0,
                    -1.0 / 5040.0,
                    1.0 / 362880.0,
                    -1.0 / 39916800.0,
                ],
            ),
            series(
                t2,
                &[
                    0.5,
                    -1.0 / 24.0,
                    1.0 / 720.0,
                    -1.0 / 40320.0,
                    1.0 / 3628800.0,
                    -1.0 / 479001600.0,
                ],
            ),
            series(
                t2,
                &[
                    1.0 / 6.0,
                    -1.0 / 120.0,
                    1.0 / 5040.0,
                    -1.0 / 362880.0,
                    1.0 / 39916800.0,
                    -1.0 / 6227020800.0,
                ],
            ),
        )
    } else {
        let (s, co) = t.sin_cos();
        // 1 - cos t without cancellation: sin^2 t / (1 + cos t) where cos t > 0.
        let one_minus_cos = if co > 0.0 {
            s * s / (1.0 + co)
        } else {
            1.0 - co
        };
        (s / t, one_minus_cos / t2, (t - s) / (t2 * t))
    }
}

/// Rodrigues' formula: `exp([w]) = I + (sin t / t) [w] + ((1 - cos t) / t^2) [w]^2`, `t = |w|`.
pub fn so3_exp(w: &Vector3<f64>) -> Matrix3<f64> {
    let t = w.norm();
    let (a, b, _) = so3_coefficients(t);
    let k = hat(w);
    Matrix3::identity() + k * a + k * k * b
}

/// The rotation vector `w` with `exp([w]) = r` and `|w| <= pi`.
///
/// The angle comes from `atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`, accurate at every angle.
/// Below pi/2 the axis is `vee(R - R^T)` scaled by `t / sin t` (paper eq. 2.11, with its series near
/// 0); above, where `sin t` loses the axis, it comes from the symmetric part
/// `(R + R^T)/2 - cos t I = (1 - cos t) k k^T`, with its sign taken from the skew part.
pub fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let skew = vee(r); // = sin t * k
    let s = skew.norm();
    let c = 0.5 * (r.trace() - 1.0);
    let t = s.atan2(c);
    if c > 0.0 {
        // t / sin t; its series converges slowly (radius pi), so it is used only where the
        // direct quotient would be 0/0.
        let scale = if t < 1e-3 {
            series(t * t, &[1.0, 1.0 / 6.0, 7.0 / 360.0, 31.0 / 15120.0])
        } else {
            t / s
        };
        return skew * scale;
    }
    let one_minus_c = 1.0 - c; // >= 1 here
    let sym = 0.5 * (r + r.transpose()) - Matrix3::identity() * c;
    let j = sym.diagonal().imax();
    let col: Vector3<f64> = sym.column(j).into_owned();
    let mut k = col / (one_minus_c * sym[(j, j)].max(0.0)).sqrt();
    // Re-normalise: rounding in `sym` can leave |k| a few ulps off 1.
    k /= k.norm();
    if k.dot(&skew) < 0.0 {
        k = -k;
    }
    k * t
}

/// The SO(3) left Jacobian `J(w) = I + ((1 - cos t)/t^2) [w] + ((t - sin t)/t^3) [w]^2`
/// (paper eq. 2.9, corrected), with `d exp([w]) exp(-[w]) = [J(w) dw]`.
pub fn so3_left_jacobian(w: &Vector3<f64>) -> Matrix3<f64> {
    let t = w.norm();
    let (_, b, c) = so3_coefficients(t);
    let k = hat(w);
    Matrix3::identity() + k * b + k * k * c
}

/// `(1 - (t/2) cot(t/2)) / t^2`, the `[w]^2` coefficient of the inverse left Jacobian.
/// Finite for every `t < 2 pi`, including `t = pi` where the textbook form is 0/0.
#[inline]
fn so3_inv_coefficient(t: f64) -> f64 {
    if t < SERIES_THRESHOLD {
        series(
            t * t,
            &[
                1.0 / 12.0,
                1.0 / 720.0,
                1.0 / 30240.0,
                1.0 / 1209600.0,
                1.0 / 47900160.0,
                691.0 / 1307674368000.0,
            ],
        )
    } else {
        let h = 0.5 * t;
        (1.0 - h * h.cos() / h.sin()) / (t * t)
    }
}

/// Inverse of [`so3_left_jacobian`]: `I - [w]/2 + d(t) [w]^2` (paper eq. 2.12, in a form finite
/// up to `t = 2 pi`).
pub fn so3_left_jacobian_inv(w: &Vector3<f64>) -> Matrix3<f64> {
    let t = w.norm();
    let d = so3_inv_coefficient(t);
    let k = hat(w);
    Matrix3::identity() - k * 0.5 + k * k * d
}

/// The SE(3) exponential: `exp([xi]) = [exp([w]), J(w) v]` (Theorem 1 of the paper).
pub fn se3_exp(xi: &Twist) -> Se3 {
    let w = angular(xi);
    let v = linear(xi);
    let t = w.norm();
    let (a, b, c) = so3_coefficients(t);
    let k = hat(&w);
    let k2 = k * k;
    let rot = Matrix3::identity() + k * a + k2 * b;
    let jac = Matrix3::identity() + k * b + k2 * c;
    Se3 {
        rot,
        trans: jac * v,
    }
}

/// The SE(3) logarithm: `w = log R`, `v = J(w)^-1 p`, so `se3_exp(se3_log(T)) = T`, `|w| <= pi`.
pub fn se3_log(tf: &Se3) -> Twist {
    let w = so3_log(&tf.rot);
    let v = so3_left_jacobian_inv(&w) * tf.trans;
    twist(&w, &v)
}

/// The SE(3) coefficient functions of angle `t`: `(a, b, c, c2, c3)` with the SO(3) ones
/// `a = sin t / t`, `b = (1 - cos t) / t^2`, `c = (t - sin t) / t^3` and Barfoot's
/// `c2 = (t^2 + 2 cos t - 2) / (2 t^4)`, `c3 = (2 t - 3 sin t + t cos t) / (2 t^5)`,
/// from one `sin_cos`, with series below a small angle. Exposed for batched evaluators that build
/// the exponential and its left Jacobian from these five numbers themselves.
#[inline]
pub fn se3_coefficients(t: f64) -> [f64; 5] {
    let t2 = t * t;
    if t < SERIES_THRESHOLD {
        let (a, b, c) = so3_coefficients(t);
        return [
            a,
            b,
            c,
            series(
                t2,
                &[
                    1.0 / 24.0,
                    -1.0 / 720.0,
                    1.0 / 40320.0,
                    -1.0 / 3628800.0,
                    1.0 / 479001600.0,
                    -1.0 / 87178291200.0,
                ],
            ),
            series(
                t2,
                &[
                    1.0 / 120.0,
                    -1.0 / 2520.0,
                    1.0 / 120960.0,
                    -4.0 / 39916800.0,
                    5.0 / 6227020800.0,
                    -6.0 / 1307674368000.0,
                ],
            ),
        ];
    }
    let (s, co) = t.sin_cos();
    // 1 - cos t without cancellation: sin^2 t / (1 + cos t) where cos t > 0.
    let one_minus_cos = if co > 0.0 {
        s * s / (1.0 + co)
    } else {
        1.0 - co
    };
    let t4 = t2 * t2;
    [
        s / t,
        one_minus_cos / t2,
        (t - s) / (t2 * t),
        (t2 - 2.0 * one_minus_cos) / (2.0 * t4),
        (2.0 * t - 3.0 * s + t * co) / (2.0 * t4 * t),
    ]
}

/// The coupling block `Q(w, v)` of the SE(3) left Jacobian: Barfoot's
/// `Q = [v]/2 + c1 ([w][v] + [v][w] + [w][v][w]) + c2 ([w]^2[v] + [v][w]^2 - 3[w][v][w])
///  + c3 ([w][v][w]^2 + [w]^2[v][w])`, reordered for angular-first twists and reduced with
/// `[a][b] = b a^T - (a.b) I` to outer products of `w`, `v` and `u = w x v`:
/// `Q = [v]/2 + c1 (v w^T + w v^T - 2s I - s[w]) + c2 ([u x w] - 2 t^2 [v] + 3 s [w])
///  - 2 c3 s (w w^T - t^2 I)`, `s = w . v`.
#[inline]
fn se3_q_from(
    w: &Vector3<f64>,
    v: &Vector3<f64>,
    t2: f64,
    c1: f64,
    c2: f64,
    c3: f64,
) -> Matrix3<f64> {
    let s = w.dot(v);
    let u = w.cross(v);
    let vw = v * w.transpose();
    let ww = w * w.transpose();
    let hv = hat(v);
    let hw = hat(w);
    let hu = hat(&u.cross(w));
    hv * (0.5 - 2.0 * c2 * t2) + (vw + vw.transpose()) * c1 + hw * (3.0 * c2 * s - c1 * s) + hu * c2
        - ww * (2.0 * c3 * s)
        + Matrix3::from_diagonal_element(2.0 * c3 * s * t2 - 2.0 * c1 * s)
}

fn se3_q_block(w: &Vector3<f64>, v: &Vector3<f64>) -> Matrix3<f64> {
    let t = w.norm();
    let [_, _, c1, c2, c3] = se3_coefficients(t);
    se3_q_from(w, v, t * t, c1, c2, c3)
}

/// The SE(3) left Jacobian `J_l(xi) = int_0^1 Ad(exp(s [xi])) ds = [[J, 0], [Q, J]]`, closed form,
/// with `d exp([xi]) exp(-[xi]) = [J_l(xi) dxi]`. This is the integral of paper eq. 3.7/3.12.
pub fn se3_left_jacobian(xi: &Twist) -> Matrix6<f64> {
    let w = angular(xi);
    let v = linear(xi);
    let j = so3_left_jacobian(&w);
    let q = se3_q_block(&w, &v);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
    out.fixed_view_mut::<3, 3>(3, 0).copy_from(&q);
    out
}

/// Inverse of [`se3_left_jacobian`]: `[[J^-1, 0], [-J^-1 Q J^-1, J^-1]]`, finite for `|w| < 2 pi`.
pub fn se3_left_jacobian_inv(xi: &Twist) -> Matrix6<f64> {
    let w = angular(xi);
    let v = linear(xi);
    let ji = so3_left_jacobian_inv(&w);
    let q = se3_q_block(&w, &v);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&ji);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&ji);
    out.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(-(ji * q * ji)));
    out
}

/// `se3_exp(xi)` and `se3_left_jacobian(xi)` together, sharing the coefficient evaluation (the
/// identification Jacobian needs both at every joint of every sample).
pub fn se3_exp_with_left_jacobian(xi: &Twist) -> (Se3, Matrix6<f64>) {
    let w = angular(xi);
    let v = linear(xi);
    let t = w.norm();
    let [a, b, c, c2, c3] = se3_coefficients(t);
    let k = hat(&w);
    let k2 = k * k;
    let rot = Matrix3::identity() + k * a + k2 * b;
    let j = Matrix3::identity() + k * b + k2 * c;
    let q = se3_q_from(&w, &v, t * t, c, c2, c3);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
    out.fixed_view_mut::<3, 3>(3, 0).copy_from(&q);
    (Se3 { rot, trans: j * v }, out)
}

/// The SE(3) right Jacobian, `J_r(xi) = J_l(-xi)`.
pub fn se3_right_jacobian_inv(xi: &Twist) -> Matrix6<f64> {
    se3_left_jacobian_inv(&(-xi))
}

/// The paper's distance on SE(3) (eq. 4.2): `sqrt(|b_c - b_a|^2 + |log(R_a^T R_c)|^2)`.
pub fn pose_distance(a: &Se3, c: &Se3) -> f64 {
    let dp = (c.trans - a.trans).norm_squared();
    let dr = so3_log(&(a.rot.transpose() * c.rot)).norm_squared();
    (dp + dr).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Matrix exponential by scaling and squaring of a truncated Taylor series: an independent
    /// reference for the closed forms.
    fn expm(a: &Matrix4<f64>) -> Matrix4<f64> {
        let norm = a.abs().max();
        let squarings = (norm.max(1e-300).log2().ceil() + 4.0).max(0.0) as u32;
        let scaled = a / 2f64.powi(squarings as i32);
        let mut term = Matrix4::identity();
        let mut sum = Matrix4::identity();
        for k in 1..30 {
            term = term * scaled / k as f64;
            sum += term;
        }
        for _ in 0..squarings {
            sum = sum * sum;
        }
        sum
    }

    fn curated_angles() -> Vec<f64> {
        vec![
            0.0,
            1e-12,
            1e-9,
            1e-6,
            1e-3,
            0.2499,
            0.25,
            0.2501,
            0.5,
            1.0,
            2.0,
            3.0,
            std::f64::consts::PI - 1e-3,
            std::f64::consts::PI - 1e-6,
            std::f64::consts::PI - 1e-9,
            std::f64::consts::PI,
        ]
    }

    fn axes() -> Vec<Vector3<f64>> {
        vec![
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            Vector3::new(1.0, 2.0, -3.0).normalize(),
            Vector3::new(-0.3, 0.1, 0.9).normalize(),
        ]
    }

    fn assert_close_m3(a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64, ctx: &str) {
        let e = (a - b).amax();
        assert!(e <= tol, "{ctx}: error {e:e} > {tol:e}\n{a}\n{b}");
    }

    /// `sum_k term(k) t^(2k)` over 14 terms, far past where the production series stop, as an
    /// independent reference for their truncation.
    fn long_series(t: f64, term: impl Fn(u32) -> f64) -> f64 {
        (0..14).map(|k| term(k) * t.powi(2 * k as i32)).sum()
    }

    fn factorial(n: u32) -> f64 {
        (1..=n).map(f64::from).product()
    }

    #[test]
    fn series_branches_match_long_reference_series() {
        // Catches a missing or wrong term: at t = 0.25 the theta^10 terms are still ~1e-15
        // relative, so each coefficient must agree with a 14-term series to ~1e-16.
        let sign = |k: u32| if k.is_multiple_of(2) { 1.0 } else { -1.0 };
        for t in [0.1, 0.2, SERIES_THRESHOLD * (1.0 - 1e-12)] {
            let (a, b, c) = so3_coefficients(t);
            let [_, _, _, c2, c3] = se3_coefficients(t);
            let refs = [
                (a, long_series(t, |k| sign(k) / factorial(2 * k + 1)), "a"),
                (b, long_series(t, |k| sign(k) / factorial(2 * k + 2)), "b"),
                (c, long_series(t, |k| sign(k) / factorial(2 * k + 3)), "c"),
                (c2, long_series(t, |k| sign(k) / factorial(2 * k + 4)), "c2"),
                (
                    c3,
                    long_series(t, |k| sign(k) * (k + 1) as f64 / factorial(2 * k + 5)),
                    "c3",
                ),
            ];
            for (got, want, name) in refs {
                assert!(
                    (got - want).abs() <= 2e-16 * want.abs(),
                    "{name} at {t}: {got:e} vs {want:e}"
                );
            }
        }
    }

    #[test]
    fn series_branches_match_the_closed_forms_at_the_threshold() {
        // Just below the switch the series must agree with the (there still accurate) closed
        // forms of sin t / t and (1 - cos t) / t^2 to rounding, and with the cancelling ones
        // to their own precision.
        for t in [0.2, 0.24, SERIES_THRESHOLD * (1.0 - 1e-12)] {
            let (a, b, c) = so3_coefficients(t);
            let [_, _, _, c2, c3] = se3_coefficients(t);
            let (s, co) = t.sin_cos();
            let t2 = t * t;
            assert!((a - s / t).abs() <= 2e-16, "a at {t}");
            assert!(
                (b - 2.0 * (0.5 * t).sin().powi(2) / t2).abs() <= 2e-16,
                "b at {t}"
            );
            assert!((c - (t - s) / (t2 * t)).abs() <= 1e-13 * c, "c at {t}");
            assert!(
                (c2 - (t2 + 2.0 * co - 2.0) / (2.0 * t2 * t2)).abs() <= 1e-10 * c2,
                "c2 at {t}"
            );
            assert!(
                (c3 - (2.0 * t - 3.0 * s + t * co) / (2.0 * t2 * t2 * t)).abs() <= 1e-8 * c3,
                "c3 at {t}"
            );
            let d = so3_inv_coefficient(t);
            let h = 0.5 * t;
            assert!(
                (d - (1.0 - h * h.cos() / h.sin()) / t2).abs() <= 1e-13 * d,
                "d at {t}"
            );
        }
    }

    #[test]
    fn so3_exp_matches_matrix_exponential_at_curated_angles() {
        for axis in axes() {
            for t in curated_angles() {
                let w = axis * t;
                let mut h = Matrix4::zeros();
                h.fixed_view_mut::<3, 3>(0, 0).copy_from(&hat(&w));
                let reference = expm(&h).fixed_view::<3, 3>(0, 0).into_owned();
                assert_close_m3(&so3_exp(&w), &reference, 1e-14, &format!("t={t}"));
            }
        }
    }

    #[test]
    fn so3_log_inverts_exp_at_curated_angles() {
        for axis in axes() {
            for t in curated_angles() {
                let w = axis * t;
                let back = so3_log(&so3_exp(&w));
                let err = if t > std::f64::consts::PI - 1e-6 {
                    // At pi the axis sign is ambiguous: compare rotations instead.
                    (so3_exp(&back) - so3_exp(&w)).amax()
                } else {
                    (back - w).amax()
                };
                assert!(err < 1e-12, "axis {axis:?} t={t}: err {err:e}");
            }
        }
    }

    #[test]
    fn so3_log_is_accurate_near_pi() {
        // Near pi the axis must come out to full precision, not sqrt(eps).
        let axis = Vector3::new(0.48, -0.6, 0.64);
        for eps in [1e-4, 1e-7, 1e-10, 1e-13] {
            let w = axis * (std::f64::consts::PI - eps);
            let back = so3_log(&so3_exp(&w));
            assert!((back - w).amax() < 1e-12, "eps={eps}: {back:?} vs {w:?}");
        }
    }

    #[test]
    fn se3_exp_matches_matrix_exponential() {
        for axis in axes() {
            for t in curated_angles() {
                let xi = twist(&(axis * t), &Vector3::new(0.3, -1.2, 2.5));
                let reference = expm(&hat6(&xi));
                let got = se3_exp(&xi).to_matrix();
                let e = (got - reference).amax();
                assert!(e < 1e-13, "t={t} e={e:e}");
            }
        }
    }

    #[test]
    fn left_jacobian_matches_quadrature_of_adjoint() {
        // J_l(xi) = int_0^1 Ad(exp(s xi)) ds, by composite Simpson with 2000 panels.
        for axis in axes() {
            for t in [0.0, 1e-7, 0.1, 0.2499, 0.2501, 1.0, 2.5, 3.1] {
                let xi = twist(&(axis * t), &Vector3::new(-0.7, 0.4, 1.9));
                let n = 2000;
                let mut acc = Matrix6::zeros();
                for i in 0..=n {
                    let s = i as f64 / n as f64;
                    let wgt = if i == 0 || i == n {
                        1.0
                    } else if i % 2 == 1 {
                        4.0
                    } else {
                        2.0
                    };
                    acc += se3_exp(&(xi * s)).adjoint() * wgt;
                }
                acc /= 3.0 * n as f64;
                let e = (se3_left_jacobian(&xi) - acc).amax();
                assert!(e < 1e-11, "t={t} e={e:e}");
            }
        }
    }

    #[test]
    fn left_jacobian_is_the_derivative_of_exp() {
        // exp(xi + h d) exp(-xi) ~ exp(h J_l(xi) d), checked by central differences.
        let xi = twist(
            &Vector3::new(0.4, -0.9, 0.3),
            &Vector3::new(12.0, -3.0, 5.0),
        );
        let jl = se3_left_jacobian(&xi);
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Twist::zeros();
            d[k] = 1.0;
            let plus = se3_exp(&(xi + d * h)).compose(&se3_exp(&xi).inverse());
            let minus = se3_exp(&(xi - d * h)).compose(&se3_exp(&xi).inverse());
            let fd = (se3_log(&plus) - se3_log(&minus)) / (2.0 * h);
            let col = jl.column(k);
            let rel = (fd - col).norm() / col.norm().max(1.0);
            assert!(rel < 1e-8, "column {k}: rel {rel:e}");
        }
    }

    #[test]
    fn fused_exp_and_jacobian_agree_with_separate_ones() {
        for t in [0.0, 1e-8, 0.1, 0.3, 2.0, 3.1] {
            let xi = twist(
                &(Vector3::new(0.2, -0.5, 0.9).normalize() * t),
                &Vector3::new(3.0, 1.0, -2.0),
            );
            let (e, j) = se3_exp_with_left_jacobian(&xi);
            assert!((e.to_matrix() - se3_exp(&xi).to_matrix()).amax() < 1e-14);
            assert!((j - se3_left_jacobian(&xi)).amax() < 1e-14);
        }
    }

    #[test]
    fn inverse_jacobians_invert() {
        for axis in axes() {
            for t in curated_angles().into_iter().chain([4.0, 5.5, 6.0]) {
                let xi = twist(&(axis * t), &Vector3::new(1.0, 2.0, -0.5));
                let prod = se3_left_jacobian(&xi) * se3_left_jacobian_inv(&xi);
                let e = (prod - Matrix6::identity()).amax();
                assert!(e < 1e-12, "t={t} e={e:e}");
            }
        }
    }

    #[test]
    fn adjoint_conjugates_twists() {
        let tf = se3_exp(&twist(
            &Vector3::new(0.3, 1.1, -0.4),
            &Vector3::new(5.0, -2.0, 1.0),
        ));
        let xi = twist(&Vector3::new(-0.2, 0.5, 0.7), &Vector3::new(1.0, 3.0, -4.0));
        let lhs = hat6(&(tf.adjoint() * xi));
        let rhs = tf.to_matrix() * hat6(&xi) * tf.inverse().to_matrix();
        assert!((lhs - rhs).amax() < 1e-12);
        assert!((tf.adjoint_apply(&xi) - tf.adjoint() * xi).amax() < 1e-12);
        // Ad is a homomorphism and Ad_{T^-1} = Ad_T^-1.
        let other = se3_exp(&twist(
            &Vector3::new(0.9, 0.0, 0.1),
            &Vector3::new(0.0, 1.0, 2.0),
        ));
        let e = (tf.compose(&other).adjoint() - tf.adjoint() * other.adjoint()).amax();
        assert!(e < 1e-12);
        let e = (tf.inverse().adjoint() * tf.adjoint() - Matrix6::identity()).amax();
        assert!(e < 1e-12);
    }

    #[test]
    fn pose_distance_is_zero_on_equal_poses_and_symmetric() {
        let a = se3_exp(&twist(
            &Vector3::new(0.1, 0.2, 0.3),
            &Vector3::new(1.0, 2.0, 3.0),
        ));
        let b = se3_exp(&twist(
            &Vector3::new(0.1, 0.25, 0.3),
            &Vector3::new(1.0, 2.5, 3.0),
        ));
        assert_eq!(pose_distance(&a, &a), 0.0);
        assert!((pose_distance(&a, &b) - pose_distance(&b, &a)).abs() < 1e-12);
        assert!(pose_distance(&a, &b) > 0.4);
    }

    fn vec3(range: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-range..range, -range..range, -range..range).prop_map(|(x, y, z)| Vector3::new(x, y, z))
    }

    /// Rotation vectors of any angle in [0, pi), mixed with tiny ones.
    fn rotvec() -> impl Strategy<Value = Vector3<f64>> {
        prop_oneof![
            vec3(1.0).prop_map(|v| v * 1e-7),
            vec3(1.0)
                .prop_filter("nonzero", |v| v.norm() > 1e-3)
                .prop_flat_map(|axis| {
                    (0.0..std::f64::consts::PI - 1e-6).prop_map(move |t| axis.normalize() * t)
                }),
        ]
    }

    proptest! {
        #[test]
        fn prop_so3_log_exp_roundtrip(w in rotvec()) {
            let back = so3_log(&so3_exp(&w));
            prop_assert!((back - w).amax() < 1e-10, "{:?} -> {:?}", w, back);
        }

        #[test]
        fn prop_so3_exp_is_orthonormal(w in vec3(10.0)) {
            let r = so3_exp(&w);
            prop_assert!(Se3::orthonormality_error(&r) < 1e-14);
            prop_assert!((r.determinant() - 1.0).abs() < 1e-14);
        }

        #[test]
        fn prop_se3_log_exp_roundtrip(w in rotvec(), v in vec3(500.0)) {
            let xi = twist(&w, &v);
            let back = se3_log(&se3_exp(&xi));
            let scale = 1.0 + v.norm();
            prop_assert!((back - xi).amax() < 1e-10 * scale, "{:?} -> {:?}", xi, back);
        }

        #[test]
        fn prop_exp_of_negative_is_inverse(w in vec3(4.0), v in vec3(100.0)) {
            let xi = twist(&w, &v);
            let prod = se3_exp(&xi).compose(&se3_exp(&(-xi)));
            prop_assert!((prod.to_matrix() - Matrix4::identity()).amax() < 1e-12 * (1.0 + v.norm()));
        }

        #[test]
        fn prop_exp_log_roundtrip_on_poses(w in vec3(4.0), v in vec3(100.0)) {
            let tf = se3_exp(&twist(&w, &v));
            let back = se3_exp(&se3_log(&tf));
            prop_assert!((back.to_matrix() - tf.to_matrix()).amax() < 1e-10 * (1.0 + v.norm()));
        }

        #[test]
        fn prop_adjoint_of_exp_is_exp_of_ad(w in vec3(2.0), v in vec3(10.0), d in vec3(1.0)) {
            // exp(Ad_T xi) = T exp(xi) T^-1
            let tf = se3_exp(&twist(&w, &v));
            let xi = twist(&d, &(d * 2.0));
            let lhs = se3_exp(&(tf.adjoint() * xi));
            let rhs = tf.compose(&se3_exp(&xi)).compose(&tf.inverse());
            prop_assert!((lhs.to_matrix() - rhs.to_matrix()).amax() < 1e-11 * (1.0 + v.norm()));
        }

        #[test]
        fn prop_left_jacobian_inverse(w in vec3(3.5), v in vec3(50.0)) {
            let xi = twist(&w, &v);
            let e = (se3_left_jacobian(&xi) * se3_left_jacobian_inv(&xi) - Matrix6::identity()).amax();
            prop_assert!(e < 1e-10 * (1.0 + v.norm()));
        }
    }
}
