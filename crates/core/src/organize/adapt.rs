//! Insertion and removal of particles (METHOD §6.3, §6.5).
//!
//! - **Removal** (Eq. 26): a pair is close when `|D_p⁻¹(x_p − x_q)| < 1/2` in either particle's
//!   metric. One-shot and parallel: a particle is removed when, in some close pair, it has the
//!   smaller scaled nearest-neighbour distance (ties broken by a seeded random priority); the
//!   other member of that pair stays.
//! - **Insertion**: a particle with fewer neighbours (`|D_p⁻¹(x_p − x_q)| < r*`) than it needs
//!   gets one new particle in the largest hole near it: of 32 seeded points `x_p + 1.6 D_p y`
//!   (`y` uniform in the unit ball outside radius 0.3; reflected into the box at walls, wrapped on
//!   periodic axes; if none of them has the clearance below, 32 more out to `0.975 r*`, and then
//!   up to 24 steps climbing from the best of them away from the particle nearest to it, within
//!   `max(0.975 r*, 1.6)` of the mother in her metric) the one
//!   farthest, in scaled distance, from every existing particle. It is
//!   accepted only if removal would not delete it at once: at least 1/2 from every existing
//!   particle and every earlier accepted candidate, in both metrics. (METHOD's rule, a random
//!   point at scaled distance 1, misses the holes of a near-hexagonal arrangement, which lie at
//!   1/√3, and left runs with short particles that no attempt could serve.) The new particle
//!   inherits the mother's tensor.
//! - **Need at walls**: a particle whose neighbourhood ellipsoid (`r*` times its own) lies inside
//!   the box needs `N*` neighbours; one whose ellipsoid crosses a wall needs `max(⌈N* f_p⌉,
//!   N_abs)`, `f_p` the part of the ellipsoid inside the box (periodic axes count as inside), in
//!   closed form ([`neighbourhood_inside_fraction`]). A wall or corner particle can never reach `N*`. (The
//!   first rule gave `N*` from one resolution length on, where a sixth of a 3D neighbourhood is
//!   still outside, and estimated `f_p` on 64 (2D) or 179 (3D) fixed points: in 3D, with
//!   `N* = 25`, it asked for 16 neighbours at a wall where 13 fit, 21 at 0.6 lengths from it
//!   where 18 fit, and 25 from one length on where 22 fit; on the 3D column the particles short
//!   of neighbours sat in that band, and insertion fed it in every outer iteration.)
//!
//! Random choices come from a generator seeded by `(seed, iteration, particle, try)`, the particle
//! named by a hash of its position (not its index), so they depend neither on the thread count
//! nor on the particles' numbering: a shuffled input, and the ranks of a distributed run, draw the
//! same numbers for the same particles (their sums may still round differently). Candidates are
//! kept in the order of their mothers' hashes. Every search here takes
//! exactly the particles within its reach (a search structure may hand over more, and which
//! depends on its cells): the clearance of a candidate those within `max(λ_p, λ_max/2)`, where
//! every particle that can see it closer than 1/2 lies, so the result does not depend on the
//! structure either.

use nalgebra::Const;
use rand::Rng;
use rayon::prelude::*;

use super::target::for_each_image;
use crate::error::Result;
use crate::metric::Kernel;
use crate::neighbors::{AutoSearch, CellList, NeighborList, NeighborSearch, PeriodicBox};
use crate::sample;
use crate::space::{Real, SpaceDim, Vector};

/// Insertion attempts per short particle.
const TRIES: u64 = 32;

/// Most steps of the clearance climb from the best attempt when no attempt clears 1/2 (it stays
/// within the sampled neighbourhood, `0.975 r*` of the mother in its metric).
const CLIMB: usize = 24;

/// A particle's key for its random draws: a hash of its coordinates' bits. Draws keyed by
/// position rather than by index do not depend on the particles' numbering (a shuffled input, or
/// the ranks of a distributed run, whose numbering depends on the decomposition).
pub(crate) fn position_key<const D: usize>(x: &[Real; D]) -> u64 {
    let mut h = 0x243F_6A88_85A3_08D3u64;
    for v in x {
        h = (h ^ v.to_bits()).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        h ^= h >> 29;
    }
    h
}

/// How far from its mother, in the mother's metric, an insertion candidate can be: the sampled
/// neighbourhood's rim, `max(0.975 r*, 1.6)` (the climb stays inside it too).
pub(crate) fn candidate_reach(r_star: Real) -> Real {
    (0.975 * r_star).max(1.6)
}

/// A generator for one `(seed, iteration, particle, try)`.
pub(crate) fn rng_for(seed: u64, a: u64, b: u64, c: u64) -> sample::SeededRng {
    let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
    for v in [a, b, c] {
        h = (h ^ v).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    sample::rng(h)
}

/// Which particles removal keeps (METHOD Eq. 26). `nn_list` is the gather list with cut-off
/// `r*`; `close` the symmetrized list with cut-off 1/2. The tie-breaking priority of a particle
/// is drawn for its position (a hash of its coordinates' bits), so the mask does not depend on
/// the particles' order, and ranks that hold the same particle draw the same.
pub fn removal_mask<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    nn_list: &NeighborList,
    close: &NeighborList,
    domain: Option<&PeriodicBox<D>>,
    seed: u64,
    iteration: u64,
) -> Vec<bool>
where
    Const<D>: SpaceDim<D>,
{
    let disp = |p: usize, q: usize| {
        let mut dx: [Real; D] = std::array::from_fn(|k| positions[p][k] - positions[q][k]);
        if let Some(b) = domain {
            dx = b.min_image(dx);
        }
        Vector::<D>::from(dx)
    };
    let nn: Vec<(Real, u64)> = (0..positions.len())
        .into_par_iter()
        .map(|p| {
            let d = nn_list
                .row(p)
                .iter()
                .map(|&q| metrics[p].to_reference(&disp(p, q as usize)).norm())
                .fold(Real::INFINITY, Real::min);
            (d, rng_for(seed, iteration, position_key(&positions[p]), u64::MAX).random::<u64>())
        })
        .collect();
    (0..positions.len())
        .into_par_iter()
        .map(|p| {
            !close.row(p).iter().any(|&q| {
                let q = q as usize;
                let (a, b) = (nn[p], nn[q]);
                a.0 < b.0 || (a.0 == b.0 && a.1 < b.1)
            })
        })
        .collect()
}

/// The part of the unit ball (disc) on the inner side of a plane at signed distance `delta`
/// from its centre (`delta ≥ 1`: all of it; `delta ≤ −1`: none).
fn inside_fraction<const D: usize>(delta: Real) -> Real {
    let d = delta.clamp(-1.0, 1.0);
    // The cap beyond the plane, as a fraction of the ball.
    let cap = if D == 2 {
        (d.acos() - d * (1.0 - d * d).sqrt()) / std::f64::consts::PI
    } else {
        (1.0 - d) * (1.0 - d) * (2.0 + d) / 4.0
    };
    1.0 - cap
}

/// The part `f_p` of a particle's neighbourhood ellipsoid `{x + r* T z : |z| < 1}` (`T` its
/// smoothing tensor) inside the box; periodic axes count as inside. For one wall it is the
/// ball's segment (2D) or cap (3D) on the inner side of the wall's plane seen in the reference
/// space `z`, at distance `δ = d / (r* |row_k(T)|)` from the centre (`d` the distance to the
/// wall, the denominator the ellipsoid's reach along the wall's normal): exact for any
/// ellipsoid. Near an edge or a corner it is the product over the walls the ellipsoid crosses,
/// which treats their segments as independent: exact on the corner of an axis-aligned ellipsoid
/// (a quarter in 2D, an eighth in 3D), within 0.02 (2D) and 0.03 (3D) of the exact part near it
/// (Monte Carlo, in the tests); for a rotated ellipsoid the walls' planes meet at another angle
/// in the reference space and the product is a coarser approximation. A continuous function of
/// the position, 1 from `r*` reaches on.
pub fn neighbourhood_inside_fraction<const D: usize, M: Kernel<D>>(
    x: &[Real; D],
    metric: &M,
    r_star: Real,
    domain: &PeriodicBox<D>,
) -> Real
where
    Const<D>: SpaceDim<D>,
{
    let (lo, hi, per) = (domain.lo(), domain.hi(), domain.periodic());
    let hw = metric.half_widths();
    let mut f = 1.0;
    for k in 0..D {
        if !per[k] {
            let reach = r_star * hw[k];
            f *= inside_fraction::<D>((x[k] - lo[k]) / reach) * inside_fraction::<D>((hi[k] - x[k]) / reach);
        }
    }
    f
}

/// The number of neighbours each particle needs: `N*` where its neighbourhood lies inside the
/// box, else `max(⌈N* f_p⌉, N_abs)` with `f_p` from [`neighbourhood_inside_fraction`].
pub fn needed_neighbors<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    r_star: Real,
    n_star: usize,
    n_abs: usize,
    domain: &PeriodicBox<D>,
) -> Vec<usize>
where
    Const<D>: SpaceDim<D>,
{
    (0..positions.len())
        .into_par_iter()
        .map(|p| {
            let f = neighbourhood_inside_fraction(&positions[p], &metrics[p], r_star, domain);
            if f >= 1.0 {
                return n_star;
            }
            ((n_star as Real * f).ceil() as usize).max(n_abs.min(n_star))
        })
        .collect()
}

fn reflect<const D: usize>(mut x: [Real; D], b: &PeriodicBox<D>) -> [Real; D] {
    let (lo, hi, per) = (b.lo(), b.hi(), b.periodic());
    for k in 0..D {
        if !per[k] {
            if x[k] < lo[k] {
                x[k] = 2.0 * lo[k] - x[k];
            }
            if x[k] > hi[k] {
                x[k] = 2.0 * hi[k] - x[k];
            }
            x[k] = x[k].clamp(lo[k], hi[k]);
        }
    }
    b.wrap(x)
}

/// New particles (positions and inherited metrics) around the particles whose neighbour
/// count `counts[p]` (within `r_star`) is below `need[p]`.
#[allow(clippy::too_many_arguments)]
pub fn insertion_candidates<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    counts: &[usize],
    need: &[usize],
    r_star: Real,
    domain: &PeriodicBox<D>,
    seed: u64,
    iteration: u64,
) -> Result<(Vec<[Real; D]>, Vec<M>)>
where
    Const<D>: SpaceDim<D>,
{
    let lam_max = metrics.iter().map(|m| m.extent()).fold(0.0, Real::max);
    let cands = hole_candidates(positions, metrics, counts, need, r_star, domain, seed, iteration, lam_max)?;
    // Decided in the order of their mothers' keys (not their indices: see [`position_key`]),
    // returned in the mothers' order.
    let mut order: Vec<usize> = (0..cands.len()).collect();
    order.sort_by_cached_key(|&i| (position_key(&positions[cands[i].1]), i));
    let pts: Vec<[Real; D]> = order.iter().map(|&i| cands[i].0).collect();
    let mets: Vec<M> = order.iter().map(|&i| metrics[cands[i].1]).collect();
    let mut accepted = vec![false; cands.len()];
    for (&i, a) in order.iter().zip(accept_in_order(&pts, &mets, domain, lam_max)?) {
        accepted[i] = a;
    }
    Ok(cands.iter().zip(accepted).filter(|(_, a)| *a).map(|(c, _)| (c.0, metrics[c.1])).unzip())
}

/// The first half of insertion: for every particle `p` short of neighbours (`counts[p] <
/// need[p]`), the best hole near it, if one clears the removal bound against every particle
/// given; `(position, p)` in particle order. Random draws are keyed by the mother's position
/// ([`position_key`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn hole_candidates<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    counts: &[usize],
    need: &[usize],
    r_star: Real,
    domain: &PeriodicBox<D>,
    seed: u64,
    iteration: u64,
    lam_max: Real,
) -> Result<Vec<([Real; D], usize)>>
where
    Const<D>: SpaceDim<D>,
{
    let search = AutoSearch::for_queries(positions, metrics, 0.5)?;
    // The clearance of a candidate: its smallest scaled distance to an existing particle, in the
    // candidate's (the mother's) metric or the other particle's, whichever is smaller (Eq. 26).
    // Also the displacement from the particle that sets it (towards the candidate).
    let clearance = |x: &[Real; D], m: &M, half: &[Real; D], r2: Real| {
        let mut c = Real::INFINITY;
        let mut from = Vector::<D>::zeros();
        let mut visit = |q: u32, xq: &[Real; D]| {
            let dx: [Real; D] = std::array::from_fn(|k| x[k] - xq[k]);
            let dx = Vector::<D>::from(domain.min_image(dx));
            // Exactly the particles within `r2` (a search may hand over more, and which depends
            // on its structure: the clearance must not).
            if dx.norm_squared() > r2 {
                return;
            }
            let s = m.to_reference(&dx).norm().min(metrics[q as usize].to_reference(&dx).norm());
            if s < c {
                c = s;
                from = dx;
            }
        };
        // With the images of x across periodic faces within reach (diagonal ones too, at a
        // periodic corner).
        for_each_image(x, half[0], Some(domain), |im| search.for_each_candidate(im, half, r2, &mut visit));
        (c, from)
    };
    // Candidates in parallel against the existing particles: of TRIES seeded points in the
    // mother's ellipse of scaled radius 1.6, the one with the largest clearance, if it is at
    // least 1/2 (a hole-seeking rule: random points at exactly distance 1 miss the holes of a
    // near-hexagonal arrangement, whose centres lie at distance 1/√3).
    let cands: Vec<Option<([Real; D], usize)>> = (0..positions.len())
        .into_par_iter()
        .map(|p| {
            if counts[p] >= need[p] {
                return None;
            }
            let m = &metrics[p];
            let t = m.smoothing_tensor();
            // Every particle that can see the candidate as close (within 1/2 in its metric or the
            // mother's) is within `max(λ_p, λ_max / 2)`: exactly those count.
            let reach = seen_within(m, lam_max);
            let half: [Real; D] = [reach; D];
            let r2 = reach * reach;
            let mut best: Option<([Real; D], Real)> = None;
            // First in the ellipse of scaled radius 1.6 (outside 0.3·1.6); where no hole is found
            // there, in the rest of the neighbourhood out to 0.975 r* (a settled set can have
            // its only hole near the rim: measured on the ridge, isotropic Dmax 0.14, one
            // interior particle with 14 of 15 neighbours and none in reach of 1.6).
            let rim = candidate_reach(r_star) / 1.6;
            for (stage, inner, outer) in [(0u64, 0.3, 1.0), (1, 1.0, rim)] {
                if stage == 1 && (best.is_some_and(|b| b.1 >= 0.5) || rim <= 1.0) {
                    break;
                }
                for attempt in 0..TRIES {
                    let mut rng = rng_for(seed, iteration, position_key(&positions[p]), attempt + stage * TRIES);
                    let y = loop {
                        let v = Vector::<D>::from_fn(|_, _| rng.random_range(-outer..outer));
                        let n = v.norm();
                        if n > inner && n <= outer {
                            break v;
                        }
                    };
                    let x = reflect((Vector::<D>::from(positions[p]) + t * y * 1.6).into(), domain);
                    let (c, _) = clearance(&x, m, &half, r2);
                    if best.is_none_or(|b| c > b.1) {
                        best = Some((x, c));
                    }
                }
            }
            // Where no sampled point clears 1/2, climb from the best one: step away from the
            // particle that sets the clearance while that raises it, halving a failed step. The
            // holes of a settled set are small (around the vertices of its Voronoi diagram) and
            // 64 random points can miss them: measured on the ridge from the fill at Dmax 0.045,
            // one interior particle with 14 of 15 neighbours, its nearest at 0.8, none served.
            if let Some((mut x, mut c)) = best.filter(|b| b.1 < 0.5 && b.1 > 0.0) {
                let mut step = 0.25;
                for _ in 0..CLIMB {
                    let (_, from) = clearance(&x, m, &half, r2);
                    let z = m.to_reference(&from);
                    let zn = z.norm();
                    if !(zn > 0.0) {
                        break;
                    }
                    let y = reflect((Vector::<D>::from(x) + t * z * (step / zn)).into(), domain);
                    // Within the sampled neighbourhood (a hole beyond it gives the mother no
                    // neighbour, and a candidate's reach bounds a distributed run's ghosts).
                    let dy = Vector::<D>::from(domain.min_image(std::array::from_fn(|k| y[k] - positions[p][k])));
                    if m.to_reference(&dy).norm() > candidate_reach(r_star) {
                        step *= 0.5;
                        continue;
                    }
                    let (cy, _) = clearance(&y, m, &half, r2);
                    if cy > c {
                        (x, c) = (y, cy);
                        if c >= 0.5 {
                            break;
                        }
                    } else {
                        step *= 0.5;
                    }
                }
                best = Some((x, c));
            }
            best.filter(|b| b.1 >= 0.5).map(|b| (b.0, p))
        })
        .collect();
    Ok(cands.into_iter().flatten().collect())
}

/// The second half of insertion: which candidates (positions `pts`, metrics `mets`, in their
/// order) are kept: in order, each one not closer than the removal bound (1/2 in either metric)
/// to an earlier kept one. `lam_max` bounds every metric's longest semi-axis.
pub(crate) fn accept_in_order<const D: usize, M: Kernel<D>>(
    pts: &[[Real; D]],
    mets: &[M],
    domain: &PeriodicBox<D>,
    lam_max: Real,
) -> Result<Vec<bool>>
where
    Const<D>: SpaceDim<D>,
{
    let cell = mets.iter().map(|m| m.extent()).fold(0.0, Real::max).max(Real::MIN_POSITIVE);
    let grid = CellList::with_cell_size(pts, cell)?;
    let mut accepted = vec![false; pts.len()];
    for i in 0..pts.len() {
        accepted[i] = !earlier_close(&grid, pts, mets, domain, lam_max, i, |j| accepted[j]);
    }
    Ok(accepted)
}

/// The distance within which a particle of metric `m` and one of any metric with longest
/// semi-axis at most `lam_max` can be closer than 1/2 in either metric: `max(λ_m, λ_max / 2)`.
fn seen_within<const D: usize, M: Kernel<D>>(m: &M, lam_max: Real) -> Real
where
    Const<D>: SpaceDim<D>,
{
    m.extent().max(0.5 * lam_max) * (1.0 + 1e-9)
}

/// Whether candidate `i` is within the removal bound (1/2 in its metric or the other's) of an
/// earlier candidate `j < i` for which `counts(j)` holds; `grid` is a cell list of `pts`, and
/// `lam_max` bounds the candidates' longest semi-axes.
pub(crate) fn earlier_close<const D: usize, M: Kernel<D>>(
    grid: &CellList<D>,
    pts: &[[Real; D]],
    mets: &[M],
    domain: &PeriodicBox<D>,
    lam_max: Real,
    i: usize,
    mut counts: impl FnMut(usize) -> bool,
) -> bool
where
    Const<D>: SpaceDim<D>,
{
    let (x, m) = (&pts[i], &mets[i]);
    let reach = seen_within(m, lam_max);
    let mut close = false;
    grid.for_each_candidate(x, &[reach; D], reach * reach, |j, _| {
        let j = j as usize;
        if !close && j < i && counts(j) {
            let dx = Vector::<D>::from(domain.min_image(std::array::from_fn(|k| x[k] - pts[j][k])));
            if m.to_reference(&dx).norm() < 0.5 || mets[j].to_reference(&dx).norm() < 0.5 {
                close = true;
            }
        }
    });
    close
}
