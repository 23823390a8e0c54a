//! Small dense kernels for the scaled normal equations: a rank-revealing (diagonally pivoted)
//! Cholesky factorisation and a plain Cholesky solve, both in caller-owned buffers.
//!
//! Diagonal pivoting on `A = J^T J` selects the same columns, in the same order, as QR with column
//! pivoting on `J` (`R^T R = P^T A P`), so the rank it reveals is the QRCP rank. The solver never
//! inverts a singular matrix: it factors only the pivoted leading block whose pivots clear the
//! threshold.

/// Factors the symmetric positive semi-definite `n x n` matrix `a` (column-major, only the lower
/// triangle is read) as `P^T A P = L L^T`, stopping at the first pivot `<= tol`.
///
/// On return `work` holds `L` in its lower triangle (in pivoted order), `perm[k]` is the original
/// index of pivoted column `k`, and the returned rank `r` is the number of accepted pivots.
pub(crate) fn pivoted_cholesky(
    a: &[f64],
    n: usize,
    tol: f64,
    work: &mut [f64],
    perm: &mut [usize],
) -> usize {
    work[..n * n].copy_from_slice(&a[..n * n]);
    for (k, p) in perm.iter_mut().enumerate().take(n) {
        *p = k;
    }
    let at = |i: usize, j: usize| j * n + i;
    for k in 0..n {
        // Choose the largest remaining diagonal.
        let (mut best, mut best_val) = (k, work[at(k, k)]);
        for j in k + 1..n {
            if work[at(j, j)] > best_val {
                best = j;
                best_val = work[at(j, j)];
            }
        }
        // NaN pivots stop the factorisation too.
        if best_val <= tol || best_val.is_nan() {
            return k;
        }
        if best != k {
            swap_symmetric(work, n, k, best);
            perm.swap(k, best);
        }
        let d = work[at(k, k)].sqrt();
        work[at(k, k)] = d;
        for i in k + 1..n {
            work[at(i, k)] /= d;
        }
        // Schur complement update of the trailing lower triangle.
        for j in k + 1..n {
            let ljk = work[at(j, k)];
            if ljk == 0.0 {
                continue;
            }
            for i in j..n {
                work[at(i, j)] -= work[at(i, k)] * ljk;
            }
        }
    }
    n
}

/// Swaps rows and columns `p < q` of a symmetric matrix stored in its lower triangle.
fn swap_symmetric(w: &mut [f64], n: usize, p: usize, q: usize) {
    let at = |i: usize, j: usize| j * n + i;
    w.swap(at(p, p), at(q, q));
    for j in 0..p {
        w.swap(at(p, j), at(q, j));
    }
    for i in p + 1..q {
        w.swap(at(i, p), at(q, i));
    }
    for i in q + 1..n {
        w.swap(at(i, p), at(i, q));
    }
}

/// Factors the `n x n` symmetric positive-definite `a` (lower triangle, column-major) in place
/// as `L L^T`. Returns `false` if a pivot is not positive.
pub(crate) fn cholesky_in_place(a: &mut [f64], n: usize) -> bool {
    let at = |i: usize, j: usize| j * n + i;
    for k in 0..n {
        let mut d = a[at(k, k)];
        for s in 0..k {
            d -= a[at(k, s)] * a[at(k, s)];
        }
        if d <= 0.0 || d.is_nan() {
            return false;
        }
        let d = d.sqrt();
        a[at(k, k)] = d;
        for i in k + 1..n {
            let mut x = a[at(i, k)];
            for s in 0..k {
                x -= a[at(i, s)] * a[at(k, s)];
            }
            a[at(i, k)] = x / d;
        }
    }
    true
}

/// Solves `L L^T x = b` in place, `L` the lower triangle of `l` (column-major, leading dimension
/// `ld`), for the leading `n` unknowns.
pub(crate) fn cholesky_solve(l: &[f64], ld: usize, n: usize, b: &mut [f64]) {
    let at = |i: usize, j: usize| j * ld + i;
    for i in 0..n {
        let mut x = b[i];
        for s in 0..i {
            x -= l[at(i, s)] * b[s];
        }
        b[i] = x / l[at(i, i)];
    }
    for i in (0..n).rev() {
        let mut x = b[i];
        for s in i + 1..n {
            x -= l[at(s, i)] * b[s];
        }
        b[i] = x / l[at(i, i)];
    }
}

/// `gram += X^T X` on the lower triangle (row-major `gram[i * c + j]`, `j <= i`), for the
/// row-major `rows x c` matrix `x`. A symmetric rank-k update: half the work of a general
/// product, no packing buffers and so no allocation. Four rows are folded per sweep so each
/// `gram` entry is loaded and stored once per four rows; the inner loop runs over contiguous
/// `j` and vectorises. Compiled twice, and the AVX2+FMA copy is chosen at run time where the
/// processor has it.
pub(crate) fn syrk_lower(x: &[f64], rows: usize, c: usize, gram: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the features it was compiled for were just detected.
            unsafe { syrk_lower_avx2(x, rows, c, gram) };
            return;
        }
    }
    syrk_lower_generic(x, rows, c, gram)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn syrk_lower_avx2(x: &[f64], rows: usize, c: usize, gram: &mut [f64]) {
    syrk_lower_generic(x, rows, c, gram)
}

#[inline(always)]
fn syrk_lower_generic(x: &[f64], rows: usize, c: usize, gram: &mut [f64]) {
    assert!(x.len() >= rows * c && gram.len() >= c * c);
    let mut r = 0;
    while r + 4 <= rows {
        let x0 = &x[r * c..(r + 1) * c];
        let x1 = &x[(r + 1) * c..(r + 2) * c];
        let x2 = &x[(r + 2) * c..(r + 3) * c];
        let x3 = &x[(r + 3) * c..(r + 4) * c];
        for i in 0..c {
            let (a0, a1, a2, a3) = (x0[i], x1[i], x2[i], x3[i]);
            let g = &mut gram[i * c..i * c + i + 1];
            for (j, gj) in g.iter_mut().enumerate() {
                *gj += a0 * x0[j] + a1 * x1[j] + a2 * x2[j] + a3 * x3[j];
            }
        }
        r += 4;
    }
    while r < rows {
        let x0 = &x[r * c..(r + 1) * c];
        for i in 0..c {
            let a0 = x0[i];
            let g = &mut gram[i * c..i * c + i + 1];
            for (j, gj) in g.iter_mut().enumerate() {
                *gj += a0 * x0[j];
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
    fn syrk_matches_a_dense_product() {
        for rows in [0, 1, 3, 4, 7, 13] {
            let c = 9;
            let x = DMatrix::from_fn(rows, c, |i, j| ((i * 31 + j * 7) as f64 * 0.37).sin());
            let xr: Vec<f64> = (0..rows).flat_map(|i| (0..c).map(move |j| (i, j))).map(|(i, j)| x[(i, j)]).collect();
            let mut g = vec![1.0; c * c];
            syrk_lower(&xr, rows, c, &mut g);
            let want = x.transpose() * &x;
            for i in 0..c {
                for j in 0..=i {
                    assert!((g[i * c + j] - 1.0 - want[(i, j)]).abs() < 1e-12, "rows {rows} ({i},{j})");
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
    }
}
