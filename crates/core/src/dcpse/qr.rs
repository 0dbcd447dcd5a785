//! A small Householder QR for the per-particle weighted Vandermonde matrices (METHOD §4.2).
//!
//! The matrices are tall (`n` neighbours × `m` monomials, `n ≥ m`, `m ≤ ~50`) and solved once per
//! particle, so a column-major in-place factorization on reusable scratch beats a general-purpose
//! allocating one. The minimum-norm solution of `Bᵀ y = b` is `y = Q R⁻ᵀ b`: one triangular solve
//! and one product with `Q`, never the normal equations.

/// Factorizes the column-major `n × m` matrix `a` in place: on return the strict upper triangle
/// holds `R`, `rdiag` its diagonal, and the lower part with `tau` the Householder vectors.
pub(crate) fn factorize(a: &mut [f64], n: usize, m: usize, tau: &mut [f64], rdiag: &mut [f64]) {
    debug_assert!(n >= m && a.len() >= n * m);
    for j in 0..m {
        let (left, right) = a.split_at_mut((j + 1) * n);
        let col = &mut left[j * n + j..(j + 1) * n];
        let norm = col.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm == 0.0 {
            tau[j] = 0.0;
            rdiag[j] = 0.0;
            continue;
        }
        let x0 = col[0];
        let alpha = if x0 >= 0.0 { -norm } else { norm };
        let v0 = x0 - alpha;
        col[0] = v0;
        let vtv = norm * norm - x0 * x0 + v0 * v0;
        let t = 2.0 / vtv;
        tau[j] = t;
        rdiag[j] = alpha;
        for k in 0..(m - j - 1) {
            let other = &mut right[k * n + j..(k + 1) * n];
            let s = t * col.iter().zip(other.iter()).map(|(v, o)| v * o).sum::<f64>();
            for (o, v) in other.iter_mut().zip(col.iter()) {
                *o -= s * v;
            }
        }
    }
}

/// The minimum-norm solutions `y_r` (each of length `n`, stored one after another in `y`) of
/// `Bᵀ y_r = b_r` for `nr` right-hand sides `b_r` (each of length `m`, one after another in `b`)
/// from one factorization: the triangular solves, then one pass over the Householder reflectors
/// for all right-hand sides together (the operators of one degree share it).
pub(crate) fn min_norm_solve_many(
    a: &[f64],
    n: usize,
    m: usize,
    tau: &[f64],
    rdiag: &[f64],
    b: &[f64],
    nr: usize,
    c: &mut [f64],
    y: &mut [f64],
) {
    debug_assert!(b.len() >= m * nr && c.len() >= m * nr && y.len() >= n * nr);
    for r in 0..nr {
        let (br, cr) = (&b[r * m..(r + 1) * m], &mut c[r * m..(r + 1) * m]);
        for k in 0..m {
            let col = &a[k * n..k * n + k];
            let s: f64 = col.iter().zip(cr.iter()).map(|(ri, ci)| ri * ci).sum();
            cr[k] = (br[k] - s) / rdiag[k];
        }
        let yr = &mut y[r * n..(r + 1) * n];
        yr[..m].copy_from_slice(cr);
        yr[m..].fill(0.0);
    }
    for j in (0..m).rev() {
        let v = &a[j * n + j..(j + 1) * n];
        for r in 0..nr {
            let yj = &mut y[r * n + j..(r + 1) * n];
            let s = tau[j] * v.iter().zip(yj.iter()).map(|(vi, yi)| vi * yi).sum::<f64>();
            for (yi, vi) in yj.iter_mut().zip(v.iter()) {
                *yi -= s * vi;
            }
        }
    }
}

/// The 1-norm condition number `‖R‖₁ ‖R⁻¹‖₁` of the triangular factor (equal to that of `B` up
/// to a factor of at most `m`); infinite when a diagonal entry vanishes.
pub(crate) fn condition(a: &[f64], n: usize, m: usize, rdiag: &[f64], work: &mut [f64]) -> f64 {
    let r = |i: usize, k: usize| if i == k { rdiag[k] } else { a[k * n + i] };
    let mut norm_r = 0.0_f64;
    for k in 0..m {
        let s: f64 = (0..=k).map(|i| r(i, k).abs()).sum();
        norm_r = norm_r.max(s);
    }
    if rdiag[..m].iter().any(|&d| d == 0.0 || !d.is_finite()) {
        return f64::INFINITY;
    }
    let mut norm_inv = 0.0_f64;
    for col in 0..m {
        // Solve R x = e_col by back substitution; x_i = 0 for i > col.
        let x = &mut work[..m];
        x.fill(0.0);
        for i in (0..=col).rev() {
            let mut s = if i == col { 1.0 } else { 0.0 };
            for k in (i + 1)..=col {
                s -= r(i, k) * x[k];
            }
            x[i] = s / rdiag[i];
        }
        norm_inv = norm_inv.max(x.iter().map(|v| v.abs()).sum());
    }
    norm_r * norm_inv
}
