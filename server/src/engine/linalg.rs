//! Small dense kernels for the scaled normal equations: a rank-revealing (diagonally pivoted)
//! Cholesky factorisation and a plain Cholesky solve, both in caller-owned buffers.
//!
//! Diagonal pivoting on `A = J^T J` selects the same columns, in the same order, as QR with column
//! pivoting on `J` (`R^T R = P^T A P`), so the rank it reveals is the QRCP rank. The solver never
//! inverts a singular matrix: it factors only the pivoted leading block whose pivots clear the
//! threshold.

multiversion! {
/// Factors the symmetric positive semi-definite `n x n` matrix `a` (column-major, only the lower
/// triangle is read) as `P^T A P = L L^T`, stopping at the first pivot `<= tol`.
///
/// On return `work` holds `L` in its lower triangle (in pivoted order), `perm[k]` is the original
/// index of pivoted column `k`, and the returned rank `r` is the number of accepted pivots.
///
/// Left-looking (LAPACK `dpstrf`'s scheme without its blocking): the trailing diagonal is
/// down-dated after every pivot so the next pivot can be chosen, and column `k` of `L` is formed
/// only once it is chosen, from the columns before it four at a time ([`update_column`]), so
/// each entry of the column is loaded and stored once per four earlier columns.
pub(crate) fn pivoted_cholesky(
    a: &[f64],
    n: usize,
    tol: f64,
    work: &mut [f64],
    perm: &mut [usize],
) -> usize {
    let lower = |i: usize, j: usize| if i >= j { a[j * n + i] } else { a[i * n + j] };
    for (k, p) in perm.iter_mut().enumerate().take(n) {
        *p = k;
    }
    // The trailing diagonal, down-dated as columns are formed, in a contiguous array of its own.
    let mut diag_buf = [0.0f64; super::jacobian::MAX_DIM];
    let diag = &mut diag_buf[..n];
    for (j, d) in diag.iter_mut().enumerate() {
        *d = a[j * n + j];
    }
    for k in 0..n {
        let (mut best, mut best_val) = (k, diag[k]);
        for (j, &v) in diag.iter().enumerate().skip(k + 1) {
            if v > best_val {
                best = j;
                best_val = v;
            }
        }
        // NaN pivots stop the factorisation too.
        if best_val <= tol || best_val.is_nan() {
            return k;
        }
        if best != k {
            perm.swap(k, best);
            diag.swap(k, best);
            // Rows k and best of the columns formed so far.
            for p in 0..k {
                work.swap(p * n + k, p * n + best);
            }
        }
        let d = diag[k].sqrt();
        let (head, tail) = work.split_at_mut(k * n);
        let pk = perm[k];
        for i in k + 1..n {
            tail[i] = lower(perm[i], pk);
        }
        // Rows from the multiple of 4 at or below k + 1 (full vectors): the rows above the
        // diagonal take garbage, which nothing reads, and the diagonal is written after.
        update_column(head, n, k, k, &mut tail[..n], k + 1);
        let inv = 1.0 / d;
        for x in &mut tail[(k + 1) & !3..n] {
            *x *= inv;
        }
        tail[k] = d;
        for (dg, &l) in diag[k + 1..].iter_mut().zip(&tail[k + 1..n]) {
            *dg -= l * l;
        }
    }
    n
}
}

/// `col[r] -= sum_{p < k} L[r, p] L[c, p]` for the rows `r` from `row0 & !3` (rounded down to a
/// multiple of 4, so that every vector is full; the caller tolerates the rows below `row0`
/// changing) to the end of `col`, over the columns `0..k` of the column-major `l` (leading
/// dimension `ld`), `c` the row whose entries are the coefficients. Four columns are folded per
/// sweep, so `col` is loaded and stored once per four columns.
#[inline(always)]
fn update_column(l: &[f64], ld: usize, k: usize, c: usize, col: &mut [f64], row0: usize) {
    let s = row0 & !3;
    let out = &mut col[s..];
    let len = out.len();
    let x = |p: usize| &l[p * ld + s..p * ld + s + len];
    let mut p = 0;
    while p + 4 <= k {
        let (c0, c1, c2, c3) = (
            l[p * ld + c],
            l[(p + 1) * ld + c],
            l[(p + 2) * ld + c],
            l[(p + 3) * ld + c],
        );
        let (x0, x1, x2, x3) = (x(p), x(p + 1), x(p + 2), x(p + 3));
        for ((((o, &y0), &y1), &y2), &y3) in out.iter_mut().zip(x0).zip(x1).zip(x2).zip(x3) {
            *o -= (y0 * c0 + y1 * c1) + (y2 * c2 + y3 * c3);
        }
        p += 4;
    }
    while p < k {
        let c0 = l[p * ld + c];
        for (o, &y0) in out.iter_mut().zip(x(p)) {
            *o -= y0 * c0;
        }
        p += 1;
    }
}

multiversion! {
/// Factors the `n x n` symmetric positive-definite `a` (lower triangle, column-major) in place
/// as `L L^T`: left-looking, each column formed from the earlier ones four at a time
/// ([`update_column`]). Returns `false` if a pivot is not positive.
pub(crate) fn cholesky_in_place(a: &mut [f64], n: usize) -> bool {
    for k in 0..n {
        let (head, tail) = a.split_at_mut(k * n);
        // Rows from the multiple of 4 at or below k (full vectors): the rows above the diagonal
        // take garbage, which nothing reads.
        update_column(head, n, k, k, &mut tail[..n], k);
        let d = tail[k];
        if d <= 0.0 || d.is_nan() {
            return false;
        }
        let d = d.sqrt();
        let inv = 1.0 / d;
        for x in &mut tail[k & !3..n] {
            *x *= inv;
        }
        tail[k] = d;
    }
    true
}
}

/// The inverse of a symmetric positive-definite matrix (column-major, `n x n`) by Cholesky:
/// `A^-1 = L^-T L^-1`. Returns `None` if `a` is not positive definite.
pub(crate) fn spd_inverse(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = a[..n * n].to_vec();
    if !cholesky_in_place(&mut l, n) {
        return None;
    }
    Some(inverse_from_cholesky(&l, n, n))
}

multiversion! {
/// `(L L^T)^-1 = L^-T L^-1` from the lower triangle `L` of `l` (column-major, leading dimension
/// `ld`, the leading `n x n` block), as a full column-major `n x n` matrix.
///
/// `X = L^-1` comes by right-looking forward substitution, four columns of `X` at a time (one
/// vector per row of `X`, rows padded to a multiple of 8), so that `X^T X` is then one
/// register-tiled [`syrk_lower`].
pub(crate) fn inverse_from_cholesky(l: &[f64], ld: usize, n: usize) -> Vec<f64> {
    let xl = n.div_ceil(8) * 8;
    let mut inv_buf = [0.0f64; super::jacobian::MAX_DIM];
    let inv_diag = &mut inv_buf[..n];
    for (k, x) in inv_diag.iter_mut().enumerate() {
        *x = 1.0 / l[k * ld + k];
    }
    // X[k][j] = (L^-1)_kj, row-major with stride xl; X starts as the identity.
    let mut x = vec![0.0; xl * xl];
    for k in 0..n {
        x[k * xl + k] = 1.0;
    }
    for c0 in (0..n).step_by(4) {
        for k in c0..n {
            // Row k of this block is final once scaled; eliminate it from the rows below.
            let (head, tail) = x.split_at_mut((k + 1) * xl);
            let xk: &mut [f64; 4] = (&mut head[k * xl + c0..k * xl + c0 + 4]).try_into().unwrap();
            xk.iter_mut().for_each(|v| *v *= inv_diag[k]);
            let xk = *xk;
            let lcol = &l[k * ld + k + 1..k * ld + n];
            for (row, &lik) in tail.chunks_exact_mut(xl).zip(lcol) {
                let xi: &mut [f64; 4] = (&mut row[c0..c0 + 4]).try_into().unwrap();
                for q in 0..4 {
                    xi[q] -= lik * xk[q];
                }
            }
        }
    }
    let mut g = vec![0.0; xl * xl];
    syrk_lower(&x, n, xl, &mut g);
    // Mirror the lower triangle into a full column-major matrix.
    let mut li = vec![0.0; n * n];
    for j in 0..n {
        for i in j..n {
            let v = g[i * xl + j];
            li[j * n + i] = v;
            li[i * n + j] = v;
        }
    }
    li
}
}

/// `a . b` over the shorter length, with four independent partial sums so that the additions
/// are not one serial dependency chain (the hot loops here are latency-bound, not width-bound).
#[inline]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut s = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            s[k] += x[k] * y[k];
        }
    }
    let mut t = (s[0] + s[1]) + (s[2] + s[3]);
    for (x, y) in ra.iter().zip(rb) {
        t += x * y;
    }
    t
}

multiversion! {
/// Solves `L L^T x = b` in place, `L` the lower triangle of `l` (column-major, leading dimension
/// `ld`), for the leading `n` unknowns.
pub(crate) fn cholesky_solve(l: &[f64], ld: usize, n: usize, b: &mut [f64]) -> () {
    let at = |i: usize, j: usize| j * ld + i;
    // Forward: column-oriented (axpy down contiguous columns of L).
    for i in 0..n {
        let xi = b[i] / l[at(i, i)];
        b[i] = xi;
        let col = &l[at(i + 1, i)..at(n, i)];
        for (bs, &lsi) in b[i + 1..n].iter_mut().zip(col) {
            *bs -= lsi * xi;
        }
    }
    // Backward with L^T: row i of L^T is column i of L, so each step is one contiguous dot.
    for i in (0..n).rev() {
        let col = &l[at(i + 1, i)..at(n, i)];
        b[i] = (b[i] - dot(col, &b[i + 1..n])) / l[at(i, i)];
    }
}
}

multiversion! {
/// Eigenvalues of the symmetric `n x n` matrix `a` (column-major; the lower triangle is read),
/// unsorted: Householder reduction to tridiagonal form, then the implicit QL iteration with
/// Wilkinson-type shifts (the classical `tred2` / `tqli` pair, eigenvalues only). About a quarter
/// of the cost of a decomposition with eigenvectors. Returns `None` if QL does not converge in
/// 60 sweeps for some eigenvalue (not seen in practice; the caller falls back).
pub(crate) fn symmetric_eigenvalues(a: &[f64], n: usize) -> Option<Vec<f64>> {
    // w[i][k] = a(i, k) for k <= i, row-major copy of the lower triangle.
    let mut w = vec![0.0; n * n];
    for i in 0..n {
        for k in 0..=i {
            w[i * n + k] = a[k * n + i];
        }
    }
    let mut d = vec![0.0; n];
    let mut e = vec![0.0; n];
    for i in (1..n).rev() {
        let l = i - 1;
        let mut h = 0.0;
        if l > 0 {
            let scale: f64 = (0..=l).map(|k| w[i * n + k].abs()).sum();
            if scale == 0.0 {
                e[i] = w[i * n + l];
            } else {
                for k in 0..=l {
                    w[i * n + k] /= scale;
                    h += w[i * n + k] * w[i * n + k];
                }
                let f = w[i * n + l];
                let g = if f >= 0.0 { -h.sqrt() } else { h.sqrt() };
                e[i] = scale * g;
                h -= f * g;
                w[i * n + l] = f - g;
                let mut f = 0.0;
                let (head, row_i) = w.split_at_mut(i * n);
                let row_i = &row_i[..=l];
                // e = A u / h with A the leading block, stored as its lower triangle: a
                // symmetric matrix-vector product that reads rows only.
                e[..=l].iter_mut().for_each(|x| *x = 0.0);
                for j in 0..=l {
                    let row_j = &head[j * n..j * n + j + 1];
                    let uj = row_i[j];
                    let acc = dot(&row_j[..j], &row_i[..j]);
                    for (&ajk, ek) in row_j[..j].iter().zip(&mut e[..j]) {
                        *ek += ajk * uj;
                    }
                    e[j] += acc + row_j[j] * uj;
                }
                for j in 0..=l {
                    e[j] /= h;
                    f += e[j] * row_i[j];
                }
                let hh = f / (h + h);
                for j in 0..=l {
                    let f = row_i[j];
                    let g = e[j] - hh * f;
                    e[j] = g;
                    let row_j = &mut head[j * n..j * n + j + 1];
                    for ((x, &ek), &wik) in row_j.iter_mut().zip(&e[..=j]).zip(&row_i[..=j]) {
                        *x -= f * ek + g * wik;
                    }
                }
            }
        } else {
            e[i] = w[i * n + l];
        }
        d[i] = h;
    }
    for i in 0..n {
        d[i] = w[i * n + i];
    }
    tridiagonal_eigenvalues(&mut d, &mut e).then_some(d)
}
}

/// Eigenvalues of the symmetric tridiagonal matrix with diagonal `d` and off-diagonal `e[1..n]`
/// (`e[i]` couples `d[i - 1]` and `d[i]`, `e[0]` unused), into `d`: the square-root-free
/// implicit QL iteration of Pal, Walker and Kahan (LAPACK `dsterf`), which works on the squared
/// off-diagonal and so needs one division per rotation instead of a square root and two
/// divisions, with 2 x 2 blocks solved in closed form. Returns `false` if some eigenvalue takes
/// more than 60 sweeps.
fn tridiagonal_eigenvalues(d: &mut [f64], e: &mut [f64]) -> bool {
    // The iteration works on squares, so it needs the entries near 1 (as dsterf scales them):
    // scale by a power of two (exactly) to a largest entry in [1, 2), and back at the end.
    let anorm = d
        .iter()
        .chain(e.iter().skip(1))
        .fold(0.0f64, |m, x| m.max(x.abs()));
    if !anorm.is_finite() {
        return false;
    }
    if anorm == 0.0 {
        return true;
    }
    let exp = anorm.log2().floor() as i32;
    let (down, up) = (2f64.powi(-exp), 2f64.powi(exp));
    if !(down.is_normal() && up.is_normal()) {
        return false;
    }
    d.iter_mut().chain(e.iter_mut()).for_each(|x| *x *= down);
    let converged = tridiagonal_eigenvalues_scaled(d, e);
    d.iter_mut().for_each(|x| *x *= up);
    converged
}

/// [`tridiagonal_eigenvalues`] on entries scaled near 1.
fn tridiagonal_eigenvalues_scaled(d: &mut [f64], e: &mut [f64]) -> bool {
    let n = d.len();
    square_off_diagonal(e, n);
    let e2 = e;
    let eps2 = f64::EPSILON * f64::EPSILON;
    for l in 0..n {
        let mut iter = 0;
        loop {
            let m = block_end(d, e2, l, eps2);
            if m == l {
                break;
            }
            if m == l + 1 {
                let (r1, r2) = eigenvalues_2x2(d[l], e2[l].sqrt(), d[l + 1]);
                d[l] = r1;
                d[l + 1] = r2;
                e2[l] = 0.0;
                break;
            }
            iter += 1;
            if iter > 60 {
                return false;
            }
            ql_sweep(d, e2, l, m);
        }
    }
    true
}

/// The squared off-diagonal of an `n x n` matrix, in place: `e2[i] = e_i^2` couples `d[i]` and
/// `d[i + 1]` (entry `n - 1` zero).
fn square_off_diagonal(e: &mut [f64], n: usize) {
    for i in 1..n {
        e[i - 1] = e[i] * e[i];
    }
    if n > 0 {
        e[n - 1] = 0.0;
    }
}

/// The end of the unreduced block from `l`: the first `m >= l` whose coupling `e2[m]` to the
/// next is negligible (`n - 1` if none is).
#[inline]
fn block_end(d: &[f64], e2: &[f64], l: usize, eps2: f64) -> usize {
    let n = d.len();
    let mut m = l;
    while m + 1 < n {
        let dd = d[m].abs() + d[m + 1].abs();
        if e2[m] <= eps2 * dd * dd {
            break;
        }
        m += 1;
    }
    m
}

/// One implicit QL sweep over the block `l..=m` (at least 3 x 3), with the shift from the
/// leading 2 x 2.
#[inline]
fn ql_sweep(d: &mut [f64], e2: &mut [f64], l: usize, m: usize) {
    let rte = e2[l].sqrt();
    let sigma = (d[l + 1] - d[l]) / (2.0 * rte);
    let r = sigma.hypot(1.0);
    let sigma = d[l] - rte / (sigma + r.copysign(sigma));
    let (mut c, mut s) = (1.0, 0.0);
    let mut gamma = d[m] - sigma;
    let mut p = gamma * gamma;
    for i in (l..m).rev() {
        let bb = e2[i];
        let r = p + bb;
        if i + 1 != m {
            e2[i + 1] = s * r;
        }
        let oldgam = gamma;
        let alpha = d[i];
        (c, s, gamma, p) = ql_rotation(p, bb, r, alpha - sigma, oldgam, c);
        d[i + 1] = oldgam + (alpha - gamma);
    }
    e2[l] = s * p;
    d[l] = sigma + gamma;
}

/// One rotation of the sweep: from `p`, the coupling `bb`, `r = p + bb`, the shifted diagonal
/// entry `shifted = alpha - sigma`, the last `gamma` and `c`, the new `(c, s, gamma, p)`.
#[inline(always)]
fn ql_rotation(
    p: f64,
    bb: f64,
    r: f64,
    shifted: f64,
    oldgam: f64,
    oldc: f64,
) -> (f64, f64, f64, f64) {
    // dsterf's step is c = p / r, s = bb / r, gamma = c (alpha - sigma) - s oldgam
    // and p' = gamma^2 / c: two divisions in a row on the chain from p to p'. With
    // u = p (alpha - sigma) - bb oldgam it is gamma = u / r and p' = u^2 / (r p),
    // and one reciprocal of r p gives every quotient, so the chain holds a single
    // division (the loop is latency-bound). Where r p is not a normal number (p = 0,
    // or an under/overflow) the step is taken as dsterf writes it.
    let rp = r * p;
    if rp.is_normal() {
        let inv_rp = 1.0 / rp;
        let u = p * shifted - bb * oldgam;
        let inv_r = p * inv_rp;
        (p * inv_r, bb * inv_r, u * inv_r, u * u * inv_rp)
    } else {
        let inv_r = 1.0 / r;
        let c = p * inv_r;
        let s = bb * inv_r;
        let gamma = c * shifted - s * oldgam;
        let p = if c != 0.0 {
            gamma * gamma / c
        } else {
            oldc * bb
        };
        (c, s, gamma, p)
    }
}

/// Eigenvalues of `[[a, b], [b, c]]` (LAPACK `dlae2`): the larger in magnitude first, the other
/// from the determinant so that it keeps its relative accuracy.
fn eigenvalues_2x2(a: f64, b: f64, c: f64) -> (f64, f64) {
    let sm = a + c;
    let (acmx, acmn) = if a.abs() > c.abs() { (a, c) } else { (c, a) };
    let rt = (a - c).hypot(2.0 * b);
    if sm == 0.0 {
        return (0.5 * rt, -0.5 * rt);
    }
    let rt1 = if sm > 0.0 {
        0.5 * (sm + rt)
    } else {
        0.5 * (sm - rt)
    };
    let rt2 = (acmx / rt1) * acmn - (b / rt1) * b;
    (rt1, rt2)
}

/// `gram += X^T X` on the lower triangle (row-major `gram[i * ld + j]`, `j <= i`), for the
/// row-major `rows x ld` matrix `x`. A symmetric rank-k update: half the work of a general
/// product, no packing buffers and so no allocation.
///
/// Where the processor has AVX2 and FMA and `ld` is a multiple of 8, the update is register
/// tiled: each 4 x 8 tile of `gram` on or below the diagonal is accumulated over all `rows` in
/// eight vector registers and added to memory once, so the loop is bound by the FMA units, not
/// by loads and stores of `gram`. Tiles on the diagonal also write above it (and columns in the
/// padding of `ld` are zero in `x`): the upper triangle is scratch. Elsewhere a portable loop
/// folds four rows per sweep.
pub(crate) fn syrk_lower(x: &[f64], rows: usize, ld: usize, gram: &mut [f64]) {
    assert!(x.len() >= rows * ld && gram.len() >= ld * ld);
    #[cfg(target_arch = "x86_64")]
    {
        if ld.is_multiple_of(8)
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the features it was compiled for were just detected, `ld` is a multiple of
            // 8 and the slices hold `rows * ld` and `ld * ld` entries (asserted above).
            unsafe { syrk_lower_avx2(x, rows, ld, gram) };
            return;
        }
    }
    syrk_lower_generic(x, rows, ld, gram)
}

/// The register-tiled kernel of [`syrk_lower`].
///
/// # Safety
/// The processor must have AVX2 and FMA, `ld % 8 == 0`, `x.len() >= rows * ld` and
/// `gram.len() >= ld * ld`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn syrk_lower_avx2(x: &[f64], rows: usize, ld: usize, gram: &mut [f64]) {
    use std::arch::x86_64::*;
    let xp = x.as_ptr();
    let gp = gram.as_mut_ptr();
    let mut i0 = 0;
    while i0 < ld {
        // Column tiles that reach the diagonal of rows i0..i0 + 4; j0 <= i0 + 3 < ld, so
        // j0 + 8 <= ld.
        let mut j0 = 0;
        while j0 <= i0 + 3 {
            // SAFETY (whole block): every row k < rows starts at k * ld and the reads are at
            // columns i0..i0 + 4 and j0..j0 + 8, all below ld; gram rows i0..i0 + 4 < ld.
            unsafe {
                let mut acc = [_mm256_setzero_pd(); 8];
                for k in 0..rows {
                    let row = xp.add(k * ld);
                    let b0 = _mm256_loadu_pd(row.add(j0));
                    let b1 = _mm256_loadu_pd(row.add(j0 + 4));
                    for r in 0..4 {
                        let a = _mm256_broadcast_sd(&*row.add(i0 + r));
                        acc[2 * r] = _mm256_fmadd_pd(a, b0, acc[2 * r]);
                        acc[2 * r + 1] = _mm256_fmadd_pd(a, b1, acc[2 * r + 1]);
                    }
                }
                for r in 0..4 {
                    let g = gp.add((i0 + r) * ld + j0);
                    _mm256_storeu_pd(g, _mm256_add_pd(_mm256_loadu_pd(g), acc[2 * r]));
                    let g = g.add(4);
                    _mm256_storeu_pd(g, _mm256_add_pd(_mm256_loadu_pd(g), acc[2 * r + 1]));
                }
            }
            j0 += 8;
        }
        i0 += 4;
    }
}

/// The portable [`syrk_lower`]: four rows folded per sweep, so each `gram` entry is loaded and
/// stored once per four rows; the inner loop runs over contiguous `j` and vectorises.
fn syrk_lower_generic(x: &[f64], rows: usize, c: usize, gram: &mut [f64]) {
    let mut r = 0;
    while r + 4 <= rows {
        let x0 = &x[r * c..(r + 1) * c];
        let x1 = &x[(r + 1) * c..(r + 2) * c];
        let x2 = &x[(r + 2) * c..(r + 3) * c];
        let x3 = &x[(r + 3) * c..(r + 4) * c];
        for i in 0..c {
            let (a0, a1, a2, a3) = (x0[i], x1[i], x2[i], x3[i]);
            let g = &mut gram[i * c..i * c + i + 1];
            // Equal-length slices and zips: no bounds checks, so the loop vectorises.
            let (b0, b1, b2, b3) = (&x0[..=i], &x1[..=i], &x2[..=i], &x3[..=i]);
            for ((((gj, &y0), &y1), &y2), &y3) in g.iter_mut().zip(b0).zip(b1).zip(b2).zip(b3) {
                *gj += (a0 * y0 + a1 * y1) + (a2 * y2 + a3 * y3);
            }
        }
        r += 4;
    }
    while r < rows {
        let x0 = &x[r * c..(r + 1) * c];
        for i in 0..c {
            let a0 = x0[i];
            let g = &mut gram[i * c..i * c + i + 1];
            for (gj, &y0) in g.iter_mut().zip(&x0[..=i]) {
                *gj += a0 * y0;
            }
        }
        r += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    #[test]
    fn pivoted_cholesky_reconstructs_and_reveals_rank() {
        // A = B B^T with B 8x5 has rank 5.
        let b = DMatrix::from_fn(8, 5, |i, j| ((i * i * 13 + j * j * 7 + i * j) as f64).sin());
        let a = &b * b.transpose();
        let n = 8;
        let mut work = vec![0.0; n * n];
        let mut perm = vec![0; n];
        let rank = pivoted_cholesky(a.as_slice(), n, 1e-10 * a.max(), &mut work, &mut perm);
        assert_eq!(rank, 5);
        let l = DMatrix::from_fn(n, rank, |i, j| if i >= j { work[j * n + i] } else { 0.0 });
        let pa = DMatrix::from_fn(n, n, |i, j| a[(perm[i], perm[j])]);
        let e = (&l * l.transpose() - pa).amax();
        assert!(e < 1e-12, "{e}");
    }

    #[test]
    fn eigenvalues_match_nalgebra_on_full_and_deficient_matrices() {
        for (rows, n) in [(40, 12), (8, 12), (120, 36), (1, 5), (3, 1)] {
            let b = DMatrix::from_fn(rows, n, |i, j| {
                ((i * i * 13 + j * j * 7 + i * j) as f64).sin() * (1.0 + j as f64)
            });
            let a = b.transpose() * &b;
            let mut got = symmetric_eigenvalues(a.as_slice(), n).unwrap();
            let mut want: Vec<f64> = a.clone().symmetric_eigenvalues().iter().copied().collect();
            got.sort_by(f64::total_cmp);
            want.sort_by(f64::total_cmp);
            let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-12 * scale, "{rows}x{n}: {g} vs {w}");
            }
        }
    }

    #[test]
    fn eigenvalues_are_exact_on_known_spectra() {
        // Q diag(l) Q^T with Q orthogonal: repeated, zero, negative and widely graded eigenvalues.
        let spectra: [&[f64]; 5] = [
            &[0.0, 0.0, 1.0, 1.0, 2.0],
            &[1e-12, 1e-6, 1.0, 3.0, 3.0, 7.5],
            &[-2.0, 5.0],
            &[4.0],
            &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        ];
        for want in spectra {
            let n = want.len();
            let b = DMatrix::from_fn(n, n, |i, j| ((i * 7 + j * 3 + 1) as f64 * 0.71).sin());
            let q = b.qr().q();
            let a = &q
                * DMatrix::from_diagonal(&nalgebra::DVector::from_row_slice(want))
                * q.transpose();
            let mut got = symmetric_eigenvalues(a.as_slice(), n).unwrap();
            got.sort_by(f64::total_cmp);
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() <= 1e-13 * 8.0, "{want:?}: got {got:?}");
            }
        }
        // Far from 1 in scale the QL step's product r p under- or overflows and the step falls
        // back to dsterf's own form: the spectrum must still come out exactly, relative to it.
        for scale in [1e-170, 1e150] {
            let want = [0.5, 1.0, 2.0, 3.0, 7.0, 11.0];
            let n = want.len();
            let b = DMatrix::from_fn(n, n, |i, j| ((i * 5 + j * 11 + 2) as f64 * 0.37).sin());
            let q = b.qr().q();
            let a = &q
                * DMatrix::from_diagonal(&nalgebra::DVector::from_row_slice(&want))
                * q.transpose()
                * scale;
            let mut got = symmetric_eigenvalues(a.as_slice(), n).unwrap();
            got.sort_by(f64::total_cmp);
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (g / scale - w).abs() <= 1e-12 * 11.0,
                    "scale {scale}: {got:?}"
                );
            }
        }
        assert_eq!(eigenvalues_2x2(3.0, 0.0, -1.0), (3.0, -1.0));
        let (r1, r2) = eigenvalues_2x2(2.0, 1.0, 2.0);
        assert!((r1 - 3.0).abs() < 1e-15 && (r2 - 1.0).abs() < 1e-15);
    }

    #[test]
    fn syrk_matches_a_dense_product() {
        // Both kernels: ld = 16 (tiled where the processor has AVX2) and ld = c = 9 (portable),
        // and the portable one directly with the padded stride.
        type Kernel = fn(&[f64], usize, usize, &mut [f64]);
        let kernels: [(Kernel, usize); 3] =
            [(syrk_lower, 16), (syrk_lower, 9), (syrk_lower_generic, 16)];
        for (kernel, ld) in kernels {
            for rows in [0, 1, 3, 4, 7, 13, 64] {
                let c = 9;
                let x = DMatrix::from_fn(rows, c, |i, j| ((i * 31 + j * 7) as f64 * 0.37).sin());
                let mut xr = vec![0.0; rows * ld];
                for i in 0..rows {
                    for j in 0..c {
                        xr[i * ld + j] = x[(i, j)];
                    }
                }
                let mut g = vec![1.0; ld * ld];
                kernel(&xr, rows, ld, &mut g);
                let want = x.transpose() * &x;
                for i in 0..c {
                    for j in 0..=i {
                        assert!(
                            (g[i * ld + j] - 1.0 - want[(i, j)]).abs() < 1e-12,
                            "ld {ld} rows {rows} ({i},{j})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn cholesky_solves_spd_systems() {
        let b = DMatrix::from_fn(9, 6, |i, j| ((i * 6 + j) as f64 * 1.37).cos());
        let a = b.transpose() * &b + DMatrix::identity(6, 6) * 0.1;
        let rhs: Vec<f64> = (0..6).map(|i| i as f64 - 2.0).collect();
        let mut l = a.as_slice().to_vec();
        assert!(cholesky_in_place(&mut l, 6));
        let mut x = rhs.clone();
        cholesky_solve(&l, 6, 6, &mut x);
        let ax = &a * DMatrix::from_column_slice(6, 1, &x);
        for i in 0..6 {
            assert!((ax[i] - rhs[i]).abs() < 1e-12);
        }
        let mut singular = vec![1.0, 1.0, 1.0, 1.0];
        assert!(!cholesky_in_place(&mut singular, 2));
        let inv = spd_inverse(a.as_slice(), 6).unwrap();
        let prod = &a * DMatrix::from_column_slice(6, 6, &inv);
        assert!((prod - DMatrix::identity(6, 6)).amax() < 1e-12);
        assert!(spd_inverse(&[1.0, 2.0, 2.0, 1.0], 2).is_none());
    }
}
