//! Seeded particle distributions and random tensors: start sets and test data (distorted
//! Cartesian grids, uniform random points, tensors with random rotations, METHOD §7.1). Every
//! function takes a seed; the same seed gives the same points on every machine.

use nalgebra::Const;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::metric::Tensor;
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// The seeded generator used across the crate.
pub(crate) type SeededRng = ChaCha8Rng;

/// A generator from a seed.
pub(crate) fn rng(seed: u64) -> SeededRng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A Cartesian grid of `n` points per axis with spacing `h = (hi − lo)/n` (cell centres), each
/// point moved by a uniform random offset of at most `distortion · h` per axis.
/// Returns the points and `h`.
pub fn distorted_grid<const D: usize>(
    n: usize,
    lo: Real,
    hi: Real,
    distortion: Real,
    seed: u64,
) -> Result<(Vec<[Real; D]>, Real)> {
    if n == 0 || hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) || !(0.0..0.5).contains(&distortion) {
        return Err(Error::param(
            "grid",
            format!("need n ≥ 1, lo < hi and distortion in [0, 0.5); got n = {n}, [{lo}, {hi}], {distortion}"),
        ));
    }
    let h = (hi - lo) / n as Real;
    let total = n.checked_pow(D as u32).ok_or_else(|| Error::param("n", "grid too large"))?;
    let mut r = rng(seed);
    let mut pts = Vec::with_capacity(total);
    for code in 0..total {
        let mut rem = code;
        let mut p = [0.0; D];
        for x in p.iter_mut() {
            let i = rem % n;
            rem /= n;
            *x = lo + (i as Real + 0.5) * h + distortion * h * (2.0 * r.random::<Real>() - 1.0);
        }
        pts.push(p);
    }
    Ok((pts, h))
}

/// `n` points uniformly random in the box `[lo, hi]` (seeded).
pub fn uniform_random<const D: usize>(n: usize, lo: [Real; D], hi: [Real; D], seed: u64) -> Result<Vec<[Real; D]>> {
    if (0..D).any(|k| !(lo[k].is_finite() && hi[k].is_finite() && hi[k] > lo[k])) {
        return Err(Error::param("box", format!("need finite lo < hi on every axis, got {lo:?}, {hi:?}")));
    }
    let mut r = rng(seed);
    Ok((0..n).map(|_| std::array::from_fn(|k| lo[k] + (hi[k] - lo[k]) * r.random::<Real>())).collect())
}

/// The points in a seeded random order (Fisher–Yates): data as a user's file may hold it.
pub fn shuffled<T>(mut points: Vec<T>, seed: u64) -> Vec<T> {
    let mut r = rng(seed);
    for i in (1..points.len()).rev() {
        let j = r.random_range(0..=i);
        points.swap(i, j);
    }
    points
}

/// A uniformly random rotation (columns orthonormal, determinant +1) by Gram–Schmidt on Gaussian
/// vectors.
pub(crate) fn random_rotation<const D: usize>(r: &mut SeededRng) -> Matrix<D>
where
    Const<D>: SpaceDim<D>,
{
    loop {
        let mut q = Matrix::<D>::from_fn(|_, _| gaussian(r));
        let mut ok = true;
        for j in 0..D {
            let mut c: Vector<D> = q.column(j).into_owned();
            for i in 0..j {
                let qi: Vector<D> = q.column(i).into_owned();
                c -= qi * qi.dot(&c);
            }
            let nrm = c.norm();
            if nrm < 1e-8 {
                ok = false;
                break;
            }
            q.set_column(j, &(c / nrm));
        }
        if ok {
            if <Const<D> as SpaceDim<D>>::determinant(&q) < 0.0 {
                let c: Vector<D> = -q.column(0).into_owned();
                q.set_column(0, &c);
            }
            return q;
        }
    }
}

fn gaussian(r: &mut SeededRng) -> Real {
    // Box–Muller.
    let u1: Real = 1.0 - r.random::<Real>();
    let u2: Real = r.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// `n` tensors with random rotations and axis lengths `ε · e^{s_i}`, `s_i` uniform with
/// `Σ s_i = 0` (volume `ε^D` preserved) and longest/shortest ratio at most `max_ratio`.
pub fn random_tensors<const D: usize>(n: usize, eps: Real, max_ratio: Real, seed: u64) -> Result<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    if !(eps > 0.0 && eps.is_finite() && max_ratio >= 1.0 && max_ratio.is_finite()) {
        return Err(Error::param("tensors", format!("need eps > 0 and max_ratio ≥ 1, got {eps}, {max_ratio}")));
    }
    let mut r = rng(seed);
    let half = 0.5 * max_ratio.ln();
    (0..n)
        .map(|_| {
            let rot = random_rotation::<D>(&mut r);
            let mut s: [Real; D] = std::array::from_fn(|_| r.random_range(-half..=half));
            let mean = s.iter().sum::<Real>() / D as Real;
            s.iter_mut().for_each(|v| *v -= mean);
            // Keep the spread within ln(max_ratio) after centring.
            let spread = s.iter().cloned().fold(Real::MIN, Real::max) - s.iter().cloned().fold(Real::MAX, Real::min);
            let shrink = if spread > 2.0 * half && spread > 0.0 { 2.0 * half / spread } else { 1.0 };
            let lengths: [Real; D] = std::array::from_fn(|i| eps * (s[i] * shrink).exp());
            let dirs: [Vector<D>; D] = std::array::from_fn(|j| rot.column(j).into_owned());
            Tensor::from_axes(dirs, lengths)
        })
        .collect()
}

/// `n` tensors with random rotations and each axis length uniform in `[ε/1.5, 1.5ε]`, as in the
/// paper's operator-convergence experiment (METHOD §7.1).
pub fn paper_tensors<const D: usize>(n: usize, eps: Real, seed: u64) -> Result<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    let mut r = rng(seed);
    (0..n)
        .map(|_| {
            let rot = random_rotation::<D>(&mut r);
            let lengths: [Real; D] = std::array::from_fn(|_| r.random_range(eps / 1.5..=1.5 * eps));
            let dirs: [Vector<D>; D] = std::array::from_fn(|j| rot.column(j).into_owned());
            Tensor::from_axes(dirs, lengths)
        })
        .collect()
}
