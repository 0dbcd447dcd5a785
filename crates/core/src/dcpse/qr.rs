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
    if rdiag[..m].iter().any(|&d| d == 0.0 || !d.is_finite()) {
        return f64::INFINITY;
    }
    // Column k of R: `a[k n .. k n + k]` above the diagonal, `rdiag[k]` on it (direct slices: a
    // closure choosing between them per entry was most of this function's time).
    let mut norm_r = 0.0_f64;
    for k in 0..m {
        let s: f64 = a[k * n..k * n + k].iter().map(|v| v.abs()).sum::<f64>() + rdiag[k].abs();
        norm_r = norm_r.max(s);
    }
    let mut norm_inv = 0.0_f64;
    let x = &mut work[..m];
    for col in 0..m {
        // Solve R x = e_col by back substitution; x_i = 0 for i > col.
        for i in (0..=col).rev() {
            let mut s = if i == col { 1.0 } else { 0.0 };
            for k in (i + 1)..=col {
                s -= a[k * n + i] * x[k];
            }
            x[i] = s / rdiag[i];
        }
        norm_inv = norm_inv.max(x[..=col].iter().map(|v| v.abs()).sum());
    }
    norm_r * norm_inv
}

/// Lanes: the systems of [`LANES`] particles side by side, entry `[l]` of every element belonging
/// to particle `l`. The functions below perform, lane by lane, exactly the operations of their
/// one-system counterparts in the same order (the results are the same numbers), but the lanes'
/// independent chains fill the pipeline where one system's short dot products wait on each other
/// (measured: 155 → 74 ns for the factorization of a 15 × 5 system, transposition included).
pub(crate) const LANES: usize = 4;
/// One entry of [`LANES`] systems.
pub(crate) type Lanes = [f64; LANES];

/// [`factorize`] of [`LANES`] systems of `n` rows at once. A system with fewer rows is padded with
/// zero rows at the end, which leave its factorization unchanged (its norms and dot products gain
/// exact zeros; its Householder vectors are zero there).
pub(crate) fn factorize_lanes(a: &mut [Lanes], n: usize, m: usize, tau: &mut [Lanes], rdiag: &mut [Lanes]) {
    debug_assert!(n >= m && a.len() >= n * m);
    for j in 0..m {
        let (left, right) = a.split_at_mut((j + 1) * n);
        let col = &mut left[j * n + j..(j + 1) * n];
        let mut nn = [-0.0; LANES];
        for v in col.iter() {
            for l in 0..LANES {
                nn[l] += v[l] * v[l];
            }
        }
        let (mut t, mut al) = ([0.0; LANES], [0.0; LANES]);
        // Every lane's reflection computed, then a lane whose column is zero given none (as
        // `factorize`: t = 0 leaves the other columns as they are), so that the square roots
        // and divisions run on the lanes together: skipping a zero lane by a branch kept them
        // one lane at a time (measured: the one-thread 2D build in 0.96–0.97× the time of the
        // branch's; the same bits).
        let norm: Lanes = std::array::from_fn(|l| nn[l].sqrt());
        let x0: Lanes = col[0];
        let alpha: Lanes = std::array::from_fn(|l| if x0[l] >= 0.0 { -norm[l] } else { norm[l] });
        let v0: Lanes = std::array::from_fn(|l| x0[l] - alpha[l]);
        let vtv: Lanes = std::array::from_fn(|l| norm[l] * norm[l] - x0[l] * x0[l] + v0[l] * v0[l]);
        let inv: Lanes = std::array::from_fn(|l| 2.0 / vtv[l]);
        for l in 0..LANES {
            let z = norm[l] == 0.0;
            col[0][l] = if z { x0[l] } else { v0[l] };
            t[l] = if z { 0.0 } else { inv[l] };
            al[l] = if z { 0.0 } else { alpha[l] };
        }
        tau[j] = t;
        rdiag[j] = al;
        for k in 0..(m - j - 1) {
            let other = &mut right[k * n + j..(k + 1) * n];
            let mut s = [-0.0; LANES];
            for (v, o) in col.iter().zip(other.iter()) {
                for l in 0..LANES {
                    s[l] += v[l] * o[l];
                }
            }
            for l in 0..LANES {
                s[l] *= t[l];
            }
            for (o, v) in other.iter_mut().zip(col.iter()) {
                for l in 0..LANES {
                    o[l] -= s[l] * v[l];
                }
            }
        }
    }
}

/// [`min_norm_solve_many`] of [`LANES`] systems factorized by [`factorize_lanes`]: `b` holds the
/// `nr` right-hand sides (`m` entries each), `y` receives the `nr` solutions (`n` entries each).
pub(crate) fn min_norm_solve_many_lanes(
    a: &[Lanes],
    n: usize,
    m: usize,
    tau: &[Lanes],
    rdiag: &[Lanes],
    b: &[Lanes],
    nr: usize,
    c: &mut [Lanes],
    y: &mut [Lanes],
) {
    debug_assert!(b.len() >= m * nr && c.len() >= m * nr && y.len() >= n * nr);
    for r in 0..nr {
        let (br, cr) = (&b[r * m..(r + 1) * m], &mut c[r * m..(r + 1) * m]);
        for k in 0..m {
            let mut s = [-0.0; LANES];
            for (ri, ci) in a[k * n..k * n + k].iter().zip(cr.iter()) {
                for l in 0..LANES {
                    s[l] += ri[l] * ci[l];
                }
            }
            for l in 0..LANES {
                cr[k][l] = (br[k][l] - s[l]) / rdiag[k][l];
            }
        }
        let yr = &mut y[r * n..(r + 1) * n];
        yr[..m].copy_from_slice(cr);
        yr[m..].fill([0.0; LANES]);
    }
    for j in (0..m).rev() {
        let v = &a[j * n + j..(j + 1) * n];
        for r in 0..nr {
            let yj = &mut y[r * n + j..(r + 1) * n];
            let mut s = [-0.0; LANES];
            for (vi, yi) in v.iter().zip(yj.iter()) {
                for l in 0..LANES {
                    s[l] += vi[l] * yi[l];
                }
            }
            for l in 0..LANES {
                s[l] *= tau[j][l];
            }
            for (yi, vi) in yj.iter_mut().zip(v.iter()) {
                for l in 0..LANES {
                    yi[l] -= s[l] * vi[l];
                }
            }
        }
    }
}

/// [`condition`] of [`LANES`] factorized systems.
pub(crate) fn condition_lanes(a: &[Lanes], n: usize, m: usize, rdiag: &[Lanes], work: &mut [Lanes]) -> Lanes {
    let mut norm_r = [0.0_f64; LANES];
    for k in 0..m {
        let mut s = [-0.0; LANES];
        for v in &a[k * n..k * n + k] {
            for l in 0..LANES {
                s[l] += v[l].abs();
            }
        }
        for l in 0..LANES {
            norm_r[l] = norm_r[l].max(s[l] + rdiag[k][l].abs());
        }
    }
    let mut norm_inv = [0.0_f64; LANES];
    let x = &mut work[..m];
    for col in 0..m {
        for i in (0..=col).rev() {
            let mut s = [if i == col { 1.0 } else { 0.0 }; LANES];
            for k in (i + 1)..=col {
                for l in 0..LANES {
                    s[l] -= a[k * n + i][l] * x[k][l];
                }
            }
            for l in 0..LANES {
                x[i][l] = s[l] / rdiag[i][l];
            }
        }
        let mut s = [-0.0; LANES];
        for v in &x[..=col] {
            for l in 0..LANES {
                s[l] += v[l].abs();
            }
        }
        for l in 0..LANES {
            norm_inv[l] = norm_inv[l].max(s[l]);
        }
    }
    std::array::from_fn(|l| {
        if rdiag[..m].iter().any(|d| d[l] == 0.0 || !d[l].is_finite()) {
            f64::INFINITY
        } else {
            norm_r[l] * norm_inv[l]
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The condition of the factor equals `‖R‖₁ ‖R⁻¹‖₁` from nalgebra's QR and inverse, and the
    /// minimum-norm solution satisfies `Bᵀ y = b`.
    #[test]
    fn condition_and_min_norm_solution_against_nalgebra() {
        let (n, m) = (9, 5);
        let b_mat = nalgebra::DMatrix::<f64>::from_fn(n, m, |i, j| {
            ((i * 7 + j * 3) as f64 * 0.37).sin() + (i == j) as u8 as f64
        });
        let mut a: Vec<f64> = b_mat.as_slice().to_vec();
        let (mut tau, mut rdiag, mut work) = (vec![0.0; m], vec![0.0; m], vec![0.0; m]);
        factorize(&mut a, n, m, &mut tau, &mut rdiag);
        let cond = condition(&a, n, m, &rdiag, &mut work);
        let r = b_mat.clone().qr().r();
        let one_norm = |x: &nalgebra::DMatrix<f64>| (0..x.ncols()).map(|j| x.column(j).abs().sum()).fold(0.0, f64::max);
        let expected = one_norm(&r) * one_norm(&r.clone().try_inverse().unwrap());
        assert!((cond - expected).abs() <= 1e-12 * expected, "{cond} vs {expected}");
        let rhs = [1.0, -0.5, 0.25, 2.0, 0.0];
        let (mut c, mut y) = (vec![0.0; m], vec![0.0; n]);
        min_norm_solve_many(&a, n, m, &tau, &rdiag, &rhs, 1, &mut c, &mut y);
        let bty = b_mat.transpose() * nalgebra::DVector::from_column_slice(&y);
        for k in 0..m {
            assert!((bty[k] - rhs[k]).abs() < 1e-13, "row {k}: {} vs {}", bty[k], rhs[k]);
        }
    }

    /// The lane functions give, lane by lane, the very numbers of the one-system functions, for
    /// systems of different row counts padded with zero rows to the longest, with one right-hand
    /// side and with two, three and five, and a rank-deficient lane (a zero column) flagged as the
    /// scalar is; for bases of 1 to 10 columns.
    #[test]
    fn lanes_equal_the_one_system_functions() {
        for m in 1..=10 {
            lanes_equal_for(m);
        }
    }

    fn lanes_equal_for(m: usize) {
        let rows = [m + 3, m + 8, m + 5, m];
        let zero_at = 3 % m;
        let n = *rows.iter().max().unwrap();
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut rnd = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for zero_column in [false, true] {
            let mats: Vec<Vec<f64>> = rows
                .iter()
                .enumerate()
                .map(|(l, &nl)| {
                    (0..nl * m).map(|i| if zero_column && l == 2 && i / nl == zero_at { 0.0 } else { rnd() }).collect()
                })
                .collect();
            for nr in [1, 2, 3, 5] {
                let rhs: Vec<Vec<f64>> = (0..LANES).map(|_| (0..m * nr).map(|_| rnd()).collect()).collect();
                let mut a = vec![[0.0; LANES]; n * m];
                let mut b = vec![[0.0; LANES]; m * nr];
                for l in 0..LANES {
                    for j in 0..m {
                        for i in 0..rows[l] {
                            a[j * n + i][l] = mats[l][j * rows[l] + i];
                        }
                    }
                    for k in 0..m * nr {
                        b[k][l] = rhs[l][k];
                    }
                }
                let (mut tau, mut rdiag, mut work) =
                    (vec![[0.0; LANES]; m], vec![[0.0; LANES]; m], vec![[0.0; LANES]; m]);
                factorize_lanes(&mut a, n, m, &mut tau, &mut rdiag);
                let cond = condition_lanes(&a, n, m, &rdiag, &mut work);
                let (mut c, mut y) = (vec![[0.0; LANES]; m * nr], vec![[0.0; LANES]; n * nr]);
                min_norm_solve_many_lanes(&a, n, m, &tau, &rdiag, &b, nr, &mut c, &mut y);
                for l in 0..LANES {
                    let nl = rows[l];
                    let mut s = mats[l].clone();
                    let (mut ts, mut rs, mut ws) = (vec![0.0; m], vec![0.0; m], vec![0.0; m]);
                    factorize(&mut s, nl, m, &mut ts, &mut rs);
                    let cs = condition(&s, nl, m, &rs, &mut ws);
                    assert_eq!(cond[l], cs, "m {m}, lane {l}: condition");
                    assert_eq!(cs.is_infinite(), zero_column && l == 2, "m {m}, lane {l}: rank deficiency");
                    if cs.is_infinite() {
                        continue;
                    }
                    for j in 0..m {
                        assert_eq!(rdiag[j][l], rs[j], "m {m}, lane {l}, column {j}: diagonal of R");
                        assert_eq!(tau[j][l], ts[j], "m {m}, lane {l}, column {j}: tau");
                    }
                    let (mut cc, mut yy) = (vec![0.0; m * nr], vec![0.0; nl * nr]);
                    min_norm_solve_many(&s, nl, m, &ts, &rs, &rhs[l], nr, &mut cc, &mut yy);
                    for r in 0..nr {
                        for i in 0..n {
                            let expect = if i < nl { yy[r * nl + i] } else { 0.0 };
                            assert_eq!(y[r * n + i][l], expect, "m {m}, lane {l}, rhs {r}, row {i}");
                        }
                    }
                }
            }
        }
    }
}
