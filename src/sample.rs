//! Seeded particle distributions and random tensors for experiments, tests and benchmarks
//! (METHOD §7.1: distorted Cartesian grids, tensors with random rotations).

use nalgebra::Const;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::metric::Tensor;
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// The seeded generator used across the crate.
pub type SeededRng = ChaCha8Rng;

/// A generator from a seed.
pub fn rng(seed: u64) -> SeededRng {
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

/// A uniformly random rotation (columns orthonormal, determinant +1) by Gram–Schmidt on Gaussian
/// vectors.
pub fn random_rotation<const D: usize>(r: &mut SeededRng) -> Matrix<D>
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

/// The benchmark pair used by the report and the criterion benches: a distorted grid of `n_axis`
/// points per axis on `[0, 1]^D` (distortion 0.25 of the spacing `h`, seed 1), once with the
/// isotropic metric `h` and once with random tensors of anisotropy up to 4 (seed 2).
pub fn benchmark_sets<const D: usize>(
    n_axis: usize,
) -> Result<(crate::particles::ParticleSet<D, crate::metric::Iso>, crate::particles::ParticleSet<D, Tensor<D>>)>
where
    Const<D>: SpaceDim<D>,
{
    use crate::metric::Iso;
    use crate::particles::ParticleSet;
    let (pts, h) = distorted_grid::<D>(n_axis, 0.0, 1.0, 0.25, 1)?;
    let iso = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h)?)?;
    let t = random_tensors::<D>(pts.len(), h, 4.0, 2)?;
    Ok((iso, ParticleSet::new(pts, t)?))
}
