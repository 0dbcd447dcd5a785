//! A fill in the metric (METHOD §10): particles placed at about unit spacing in a target tensor
//! field at once, so that self-organization only polishes.
//!
//! An advancing front after Slak & Kosec's variable-density node generation, with distances
//! measured in the metric: a particle `p` taken from the front (first in, first out) proposes
//! candidates `x_p + σ T_p u_i` on the sphere of radius `σ` (the spacing: 1 in 2D, 0.95 in 3D,
//! see [`FillOptions::spacing`]) of its own metric (`n` directions, evenly spaced
//! with a seeded random phase in 2D, a Fibonacci sphere under a seeded random rotation in 3D); a
//! candidate `c` inside the box is accepted when every accepted `q` has
//! `min(|T(c)⁻¹(c − x_q)|, |T_q⁻¹(c − x_q)|) ≥ ζσ` (both metrics), and joins the front. The target
//! `T(x)` at a candidate is the organizer's own target metric ([`TargetMetric`]: the old
//! particles' metrics averaged in their own windows), so that the fill and the outer iterations
//! aim at the same density. Accepted particles
//! sit in a kd-tree rebuilt every [`REBUILD`] insertions plus a list of the most recent ones; the
//! neighbours tested are those within `ζσ · 2 · extent(c)` (the targets of a monitor vary
//! smoothly: a neighbour's ellipse is assumed at most twice as far-reaching as the candidate's).
//! Deterministic for a seed, whatever the thread count (the front is sequential).

use nalgebra::Const;

use super::target::{TargetMetric, for_each_image};
use crate::error::{Error, Result};
use crate::metric::Kernel;
use crate::neighbors::{KdTree, NeighborSearch, PeriodicBox};
use crate::space::{Real, SpaceDim, Vector};

/// Insertions between rebuilds of the fill's kd-tree.
pub const REBUILD: usize = 512;

/// Parameters of [`metric_fill`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FillOptions {
    /// The acceptance distance `ζ`, as a fraction of the spacing.
    pub zeta: Real,
    /// The distance in the metric at which a front particle proposes candidates (`None`: 1 in
    /// 2D, 0.95 in 3D). Measured on the 3D column (isotropic and gradient-aligned, Dmax 0.35,
    /// 0.25, 0.18): from a fill at spacing 1 the isotropic runs took 33, 67 and 150 outer
    /// iterations, insertion refilling the walls and edges in every one; at 0.95 all six ended
    /// `Converged` in at most 17. (At spacing 1 the fill's density is 0.81 of the potential's
    /// hexagonal equilibrium lattice in 2D, and 0.77 of its FCC lattice in 3D; at 0.95, 0.90.)
    pub spacing: Option<Real>,
    /// Candidates per front particle (`None`: 12 in 2D, 40 in 3D).
    pub candidates: Option<usize>,
    /// Seed of the directions.
    pub seed: u64,
}

impl Default for FillOptions {
    fn default() -> Self {
        FillOptions { zeta: 0.85, spacing: None, candidates: None, seed: 1 }
    }
}

/// Unit directions of the candidates.
fn directions<const D: usize>(n: usize, rng: &mut crate::sample::SeededRng) -> Vec<Vector<D>>
where
    Const<D>: SpaceDim<D>,
{
    use rand::Rng;
    if D == 2 {
        let phase: Real = rng.random::<Real>() * std::f64::consts::TAU;
        (0..n)
            .map(|i| {
                let a = phase + std::f64::consts::TAU * i as Real / n as Real;
                Vector::<D>::from_fn(|k, _| if k == 0 { a.cos() } else { a.sin() })
            })
            .collect()
    } else {
        let rot = crate::sample::random_rotation::<D>(rng);
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as Real + 0.5) / n as Real;
                let r = (1.0 - z * z).sqrt();
                let a = golden * i as Real;
                let v = Vector::<D>::from_fn(|k, _| match k {
                    0 => r * a.cos(),
                    1 => r * a.sin(),
                    _ => z,
                });
                rot * v
            })
            .collect()
    }
}

/// Fills `domain` with particles at about unit spacing in the target metric `target` (see the
/// module docs), starting from the old particle nearest the box centre; at most `max_particles`
/// (more is [`Error::TooManyParticles`]).
pub fn metric_fill<const D: usize, M: Kernel<D>, W: Kernel<D>>(
    domain: &PeriodicBox<D>,
    target: &TargetMetric<'_, D, M, W>,
    options: &FillOptions,
    max_particles: usize,
) -> Result<(Vec<[Real; D]>, Vec<M>)>
where
    Const<D>: SpaceDim<D>,
{
    let sources = target.sources();
    if !(options.zeta > 0.0 && options.zeta < 1.0) {
        return Err(Error::param("zeta", format!("must be in (0, 1), got {}", options.zeta)));
    }
    let n_dir = options.candidates.unwrap_or(if D == 2 { 12 } else { 40 });
    if n_dir < D + 1 {
        return Err(Error::param("candidates", format!("need at least {} directions, got {n_dir}", D + 1)));
    }
    let periodic_axes = domain.periodic();
    let periodic = periodic_axes.iter().any(|&p| p).then_some(domain);
    let (lo, hi) = (domain.lo(), domain.hi());
    let len: [Real; D] = std::array::from_fn(|k| hi[k] - lo[k]);
    let centre: [Real; D] = std::array::from_fn(|k| 0.5 * (lo[k] + hi[k]));
    let seed_pos = {
        let near = KdTree::build(sources)?.nearest(&centre, 1);
        sources[near[0].1 as usize]
    };
    let mut rng = crate::sample::rng(options.seed);
    let mut pos: Vec<[Real; D]> = vec![seed_pos];
    let mut met: Vec<M> = vec![target.at(&seed_pos)?];
    let mut tree = KdTree::build(&pos)?;
    let mut indexed = pos.len();
    let spacing = options.spacing.unwrap_or(if D == 2 { 1.0 } else { 0.95 });
    if !(spacing > 0.0 && spacing.is_finite()) {
        return Err(Error::param("spacing", format!("must be positive, got {spacing}")));
    }
    let zeta2 = (options.zeta * spacing).powi(2);
    let inside = |x: &mut [Real; D]| -> bool {
        for k in 0..D {
            if periodic_axes[k] {
                x[k] = lo[k] + (x[k] - lo[k]).rem_euclid(len[k]);
            } else if x[k] < lo[k] || x[k] > hi[k] {
                return false;
            }
        }
        true
    };
    let mut front = 0usize;
    let mut near: Vec<u32> = Vec::new();
    while front < pos.len() {
        let p = front;
        front += 1;
        let (xp, tp) = (pos[p], met[p].smoothing_tensor());
        for u in directions::<D>(n_dir, &mut rng) {
            let step = tp * u * spacing;
            let mut c: [Real; D] = std::array::from_fn(|k| xp[k] + step[k]);
            if !inside(&mut c) {
                continue;
            }
            let mc = target.at(&c)?;
            let reach = 2.0 * options.zeta * spacing * mc.extent();
            // Neighbours within reach: the indexed ones (with periodic images of c near faces)
            // and the recent ones.
            near.clear();
            for_each_image(&c, reach, periodic, |im| tree.for_each_within(im, reach * reach, |q, _| near.push(q)));
            near.extend((indexed..pos.len()).map(|q| q as u32));
            let ok = near.iter().all(|&q| {
                let q = q as usize;
                let mut dx: [Real; D] = std::array::from_fn(|k| c[k] - pos[q][k]);
                if let Some(b) = periodic {
                    dx = b.min_image(dx);
                }
                let v = Vector::<D>::from(dx);
                mc.to_reference(&v).norm_squared() >= zeta2 && met[q].to_reference(&v).norm_squared() >= zeta2
            });
            if !ok {
                continue;
            }
            if pos.len() >= max_particles {
                return Err(Error::TooManyParticles {
                    what: "the metric fill".into(),
                    requested: pos.len() + 1,
                    limit: max_particles,
                    why: "the bound of the run".into(),
                });
            }
            pos.push(c);
            met.push(mc);
            if pos.len() - indexed >= REBUILD {
                tree = KdTree::build(&pos)?;
                indexed = pos.len();
            }
        }
    }
    Ok((pos, met))
}
