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

/// Point-cloud families for testing supports on data nobody tuned a default for (issue 9):
/// every family fills a box with corners, none is a lattice aligned with the axes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cloud {
    /// A cell-centred grid on `[0, 1]^D`, every coordinate jittered by `U(−0.3h, 0.3h)`, in a
    /// random order.
    JitteredGrid,
    /// Uniform random points in `[0, 1]^D`.
    Uniform,
    /// Two uniform clusters, `x ∈ [0, 0.4]` and `x ∈ [0.6, 1]` (a gap between them), in `[0, 1]^D`.
    Clusters,
    /// Uniform random points in the thin strip `[0, 1] × [0, 0.01]` (2D) or slab
    /// `[0, 1]² × [0, 0.01]` (3D).
    Strip,
}

impl Cloud {
    /// Every family.
    pub const ALL: [Cloud; 4] = [Cloud::JitteredGrid, Cloud::Uniform, Cloud::Clusters, Cloud::Strip];

    /// A short name for tables.
    pub fn name(&self) -> &'static str {
        match self {
            Cloud::JitteredGrid => "jittered",
            Cloud::Uniform => "uniform",
            Cloud::Clusters => "clusters",
            Cloud::Strip => "strip",
        }
    }

    /// The box the family fills.
    pub fn bounds<const D: usize>(&self) -> ([Real; D], [Real; D]) {
        let mut hi = [1.0; D];
        if *self == Cloud::Strip {
            hi[D - 1] = 0.01;
        }
        ([0.0; D], hi)
    }

    /// About `n` points of the family (exactly `n` but for the grid, which has `⌈n^{1/D}⌉^D`) and
    /// the mean spacing `h = (|Ω| / N)^{1/D}`.
    pub fn points<const D: usize>(&self, n: usize, seed: u64) -> Result<(Vec<[Real; D]>, Real)> {
        let (lo, hi) = self.bounds::<D>();
        let pts = match self {
            Cloud::JitteredGrid => {
                let side = (n as Real).powf(1.0 / D as Real).round().max(1.0) as usize;
                shuffled(distorted_grid::<D>(side, 0.0, 1.0, 0.3, seed)?.0, seed ^ 0x5EED)
            }
            Cloud::Uniform | Cloud::Strip => uniform_random::<D>(n, lo, hi, seed)?,
            Cloud::Clusters => {
                let mut a_hi = hi;
                a_hi[0] = 0.4;
                let mut b_lo = lo;
                b_lo[0] = 0.6;
                let mut pts = uniform_random::<D>(n / 2, lo, a_hi, seed)?;
                pts.extend(uniform_random::<D>(n - n / 2, b_lo, hi, seed.wrapping_add(1))?);
                shuffled(pts, seed ^ 0xC1)
            }
        };
        let vol: Real =
            (0..D).map(|k| hi[k] - lo[k]).product::<Real>() * if *self == Cloud::Clusters { 0.8 } else { 1.0 };
        let h = (vol / pts.len() as Real).powf(1.0 / D as Real);
        Ok((pts, h))
    }

    /// Whether `x` lies in the region the family samples (the clusters exclude their gap).
    pub fn contains<const D: usize>(&self, x: &[Real; D]) -> bool {
        let (lo, hi) = self.bounds::<D>();
        (0..D).all(|k| x[k] >= lo[k] && x[k] <= hi[k]) && (*self != Cloud::Clusters || (x[0] - 0.5).abs() >= 0.1)
    }

    /// The fill distance `h_X = sup_{x ∈ Ω'} min_p |x − x_p|` of `points` over the part `Ω'` of
    /// the sampled region where `keep` holds: the length that bounds max-norm errors of meshfree
    /// approximations (`O(h_X^r)`; on uniform random points it shrinks like `√(log N / N)`, slower
    /// than the mean spacing). Estimated on a jittered grid of probes `spacing` apart (at most
    /// `spacing · √D / 2` below the true value).
    pub fn fill_distance<const D: usize>(
        &self,
        points: &[[Real; D]],
        keep: impl Fn(&[Real; D]) -> bool + Sync,
        spacing: Real,
        seed: u64,
    ) -> Result<Real> {
        use crate::neighbors::{KdTree, NeighborSearch};
        use rayon::prelude::*;
        let tree = KdTree::build(points)?;
        let (lo, hi) = self.bounds::<D>();
        let dims: [usize; D] = std::array::from_fn(|k| ((hi[k] - lo[k]) / spacing).ceil().max(1.0) as usize);
        let total: usize = dims.iter().product();
        let h2 = (0..total)
            .into_par_iter()
            .map(|code| {
                let mut r = rng(seed ^ (code as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                let mut rem = code;
                let x: [Real; D] = std::array::from_fn(|k| {
                    let i = rem % dims[k];
                    rem /= dims[k];
                    let cell = (hi[k] - lo[k]) / dims[k] as Real;
                    lo[k] + (i as Real + r.random::<Real>()) * cell
                });
                if !self.contains(&x) || !keep(&x) {
                    return 0.0;
                }
                tree.nearest_distances(&x, 1).first().copied().unwrap_or(0.0)
            })
            .reduce(|| 0.0, Real::max);
        Ok(h2.sqrt())
    }

    /// Whether `x` lies in the family's interior: at least 10 % of the box (of the strip's
    /// length along its long axes) from every face, and from the clusters' inner faces.
    pub fn interior<const D: usize>(&self, x: &[Real; D]) -> bool {
        let (lo, hi) = self.bounds::<D>();
        let long = |k: usize| *self != Cloud::Strip || k < D - 1;
        let inside = (0..D).filter(|&k| long(k)).all(|k| {
            let m = 0.1 * (hi[k] - lo[k]);
            x[k] >= lo[k] + m && x[k] <= hi[k] - m
        });
        inside && (*self != Cloud::Clusters || (x[0] - 0.5).abs() >= 0.2)
    }
}
