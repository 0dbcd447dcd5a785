//! Point-cloud families for testing supports and operators on data nobody tuned a default for:
//! every family fills a box with corners, none is a lattice aligned with the axes.

use aniso_particles::error::Result;
use aniso_particles::sample::{distorted_grid, shuffled, uniform_random};
use aniso_particles::space::Real;

/// A family of point clouds.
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
    /// `[0, 1]² × [0, 0.05]` (3D). (A slab 0.01 thick is a single sheet of particles below about
    /// 10⁶ of them, `(0.01/N)^{1/3} > 0.01`: no support can determine derivatives across it, and
    /// DC-PSE reports it as rank deficient or, at order 2, returns Laplacians 150 % off, which
    /// the error estimates of `derive` flag.)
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
            hi[D - 1] = if D == 2 { 0.01 } else { 0.05 };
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
        use aniso_particles::neighbors::{KdTree, NeighborSearch};
        use rayon::prelude::*;
        let tree = KdTree::build(points)?;
        let (lo, hi) = self.bounds::<D>();
        let dims: [usize; D] = std::array::from_fn(|k| ((hi[k] - lo[k]) / spacing).ceil().max(1.0) as usize);
        let total: usize = dims.iter().product();
        let h2 = (0..total)
            .into_par_iter()
            .map(|code| {
                let mut r = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(
                    seed ^ (code as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                );
                let mut rem = code;
                let x: [Real; D] = std::array::from_fn(|k| {
                    let i = rem % dims[k];
                    rem /= dims[k];
                    let cell = (hi[k] - lo[k]) / dims[k] as Real;
                    lo[k] + (i as Real + rand::Rng::random::<Real>(&mut r)) * cell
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
