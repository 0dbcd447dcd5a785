//! The quality of a particle distribution, measured in its own metric (METHOD §10).
//!
//! With `T_p` the target tensor of particle `p` and `G_p = T_p⁻¹`:
//! - separation `σ_p = min_{q≠p} |G_p (x_q − x_p)|` (the nearest neighbour in `p`'s metric);
//! - covering radius `ρ = max_y min_q |G(y) (y − x_q)|` over the box, with `G(y)` the metric of
//!   the particle nearest to `y` (Euclidean), sampled on a seeded jittered lattice of
//!   [`SAMPLES_PER_PARTICLE`] points per particle (a lower bound of the true supremum);
//! - mesh ratio `γ = ρ / min_p σ_p`: 0.5 is its lower limit (every point set has `ρ ≥ ½ min σ`),
//!   a perfect hexagonal lattice gives `1/√3 ≈ 0.58`; Slak & Kosec report about 0.78 for
//!   variable-density 2D fills, van der Sande & Fornberg 0.64 (the scale of these quoted values,
//!   whose limit is 0.5, is that of `ρ` over the minimum distance, so that is the ratio here);
//! - packing density `Σ_p vol(B_p(σ_p / 2)) / |Ω|`, `B_p` the ball of `p`'s metric;
//! - neighbour counts within `r*` in each particle's metric: min, median, max, and their
//!   coefficient of variation.

use nalgebra::Const;

use crate::error::{Error, Result};
use crate::metric::{Iso, Kernel};
use crate::neighbors::{CountRule, NeighborList, PeriodicBox};
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};

/// Sample points per particle of the covering-radius estimate.
pub const SAMPLES_PER_PARTICLE: usize = 8;

/// The quality measures of a distribution (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DistributionQuality {
    /// Particles.
    pub n: usize,
    /// `min_p σ_p`.
    pub min_separation: Real,
    /// Median of `σ_p`.
    pub median_separation: Real,
    /// The covering radius `ρ` (sampled).
    pub covering_radius: Real,
    /// `γ = ρ / min σ`.
    pub mesh_ratio: Real,
    /// `ρ / median σ`: the mesh ratio against a typical separation, less sensitive to one close pair.
    pub median_mesh_ratio: Real,
    /// `Σ vol(B_p(σ_p/2)) / |Ω|`.
    pub packing_density: Real,
    /// Fewest neighbours within `r*`.
    pub neighbors_min: usize,
    /// Median neighbours within `r*`.
    pub neighbors_median: usize,
    /// Most neighbours within `r*`.
    pub neighbors_max: usize,
    /// Standard deviation over mean of the neighbour counts.
    pub neighbors_cv: Real,
}

/// Measures `set` in `domain` (neighbour counts within `r_star`; `seed` for the sample points).
pub fn distribution_quality<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    domain: &PeriodicBox<D>,
    r_star: Real,
    seed: u64,
) -> Result<DistributionQuality>
where
    Const<D>: SpaceDim<D>,
{
    let n = set.len();
    if n < 2 {
        return Err(Error::param("particles", format!("need at least 2 to measure a distribution, got {n}")));
    }
    let periodic = domain.periodic().iter().any(|&p| p).then_some(domain);
    let nearest = NeighborList::by_count(set, CountRule { k: 1, tie: 0.0 }, periodic)?;
    let mut sep = nearest.radius.clone();
    sep.sort_by(Real::total_cmp);
    let min_sep = sep[0];
    let median_sep = sep[n / 2];
    // Samples: a jittered lattice over the box, about SAMPLES_PER_PARTICLE per particle.
    let (lo, hi) = (domain.lo(), domain.hi());
    let volume: Real = (0..D).map(|k| hi[k] - lo[k]).product();
    let per_axis = ((SAMPLES_PER_PARTICLE * n) as Real).powf(1.0 / D as Real).ceil().max(2.0) as usize;
    let total = per_axis.pow(D as u32);
    let mut rng = crate::sample::rng(seed);
    let samples: Vec<[Real; D]> = (0..total)
        .map(|i| {
            let mut rest = i;
            std::array::from_fn(|k| {
                let c = rest % per_axis;
                rest /= per_axis;
                let u: Real = rand::Rng::random(&mut rng);
                lo[k] + (hi[k] - lo[k]) * ((c as Real + u) / per_axis as Real)
            })
        })
        .collect();
    let unit = vec![Iso::new(1.0)?; samples.len()];
    let euclid =
        NeighborList::cross_by_count(&samples, &unit, set.positions(), CountRule { k: 1, tie: 0.0 }, periodic)?;
    let local: Vec<M> = (0..samples.len()).map(|i| set.metrics()[euclid.list.row(i)[0] as usize]).collect();
    let cover =
        NeighborList::cross_by_count(&samples, &local, set.positions(), CountRule { k: 1, tie: 0.0 }, periodic)?;
    let covering_radius = cover.radius.iter().cloned().fold(0.0, Real::max);
    // Packing: balls of radius σ_p/2 in each metric (volume ω_D r^D det T_p).
    let omega = if D == 2 { std::f64::consts::PI } else { 4.0 / 3.0 * std::f64::consts::PI };
    let packing: Real = set
        .metrics()
        .iter()
        .zip(&nearest.radius)
        .map(|(m, s)| {
            omega * (0.5 * s).powi(D as i32) * <Const<D> as SpaceDim<D>>::determinant(&m.smoothing_tensor()).abs()
        })
        .sum::<Real>()
        / volume;
    let nn = NeighborList::gather(set, r_star, periodic)?;
    let mut counts: Vec<usize> = nn.support_sizes().collect();
    counts.sort_unstable();
    let mean = counts.iter().sum::<usize>() as Real / n as Real;
    let var = counts.iter().map(|&c| (c as Real - mean).powi(2)).sum::<Real>() / n as Real;
    Ok(DistributionQuality {
        n,
        min_separation: min_sep,
        median_separation: median_sep,
        covering_radius,
        mesh_ratio: covering_radius / min_sep,
        median_mesh_ratio: covering_radius / median_sep,
        packing_density: packing,
        neighbors_min: counts[0],
        neighbors_median: counts[n / 2],
        neighbors_max: counts[n - 1],
        neighbors_cv: var.sqrt() / mean.max(Real::MIN_POSITIVE),
    })
}
