//! Insertion and removal of particles (METHOD §6.3, §6.5).
//!
//! - **Removal** (Eq. 26): a pair is close when `|D_p⁻¹(x_p − x_q)| < 1/2` in either particle's
//!   metric. One-shot and parallel: a particle is removed when, in some close pair, it has the
//!   smaller scaled nearest-neighbour distance (ties broken by a seeded random priority); the
//!   other member of that pair stays.
//! - **Insertion**: a particle with fewer neighbours (`|D_p⁻¹(x_p − x_q)| < r*`) than it needs
//!   gets one new particle at scaled distance 1, `x_p + D_p y` with `y` a seeded random unit
//!   vector, reflected into the box at walls and wrapped on periodic axes; up to 8 directions are
//!   tried (at scaled distances 1, 1.1, …, 1.7, so a crowded ring does not block insertion) and a
//!   candidate that removal would delete at once (closer than 1/2 to an existing
//!   particle or an earlier accepted candidate, in the mother's metric) is rejected. The new
//!   particle inherits the mother's tensor.
//! - **Need at walls**: a particle needs `max(⌈N* f_p⌉, N_abs)` neighbours, `f_p` the fraction of
//!   its neighbourhood ellipsoid inside the box (walls only; periodic axes count as inside),
//!   estimated on a fixed quadrature pattern. A wall or corner particle can never reach `N*`.
//!
//! Random choices come from a generator seeded by `(seed, iteration, particle, try)`, so they do
//! not depend on the thread count.

use nalgebra::Const;
use rand::Rng;
use rayon::prelude::*;

use crate::error::Result;
use crate::metric::LocalMetric;
use crate::neighbors::{AutoSearch, CellList, NeighborList, NeighborSearch, PeriodicBox};
use crate::sample;
use crate::space::{Real, SpaceDim, Vector};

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
/// `r*`; `close` the symmetrized list with cut-off 1/2.
pub fn removal_mask<const D: usize, M: LocalMetric<D>>(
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
            (d, rng_for(seed, iteration, p as u64, u64::MAX).random::<u64>())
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

/// Fixed quadrature points in the unit ball (a Vogel spiral in 2D, a lattice in 3D).
fn ball_pattern<const D: usize>() -> Vec<Vector<D>> {
    if D == 2 {
        let n = 64;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let r = ((i as Real + 0.5) / n as Real).sqrt();
                let t = i as Real * golden;
                let mut v = Vector::<D>::zeros();
                v[0] = r * t.cos();
                v[1] = r * t.sin();
                v
            })
            .collect()
    } else {
        let k = 7;
        let mut out = Vec::new();
        for code in 0..k * k * k {
            let c = [code % k, (code / k) % k, code / (k * k)];
            let mut v = Vector::<D>::zeros();
            for j in 0..D {
                v[j] = (c[j] as Real + 0.5) / k as Real * 2.0 - 1.0;
            }
            if v.norm() <= 1.0 {
                out.push(v);
            }
        }
        out
    }
}

/// The number of neighbours each particle needs: `max(⌈N* f_p⌉, N_abs)`.
pub fn needed_neighbors<const D: usize, M: LocalMetric<D>>(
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
    let pattern = ball_pattern::<D>();
    let (lo, hi, per) = (domain.lo(), domain.hi(), domain.periodic());
    (0..positions.len())
        .into_par_iter()
        .map(|p| {
            let t = metrics[p].smoothing_tensor() * r_star;
            let x = Vector::<D>::from(positions[p]);
            let inside = pattern
                .iter()
                .filter(|y| {
                    let z = x + t * **y;
                    (0..D).all(|k| per[k] || (z[k] >= lo[k] && z[k] <= hi[k]))
                })
                .count();
            let f = inside as Real / pattern.len() as Real;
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
/// count `counts[p]` is below `need[p]`.
pub fn insertion_candidates<const D: usize, M: LocalMetric<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    counts: &[usize],
    need: &[usize],
    domain: &PeriodicBox<D>,
    seed: u64,
    iteration: u64,
) -> Result<(Vec<[Real; D]>, Vec<M>)>
where
    Const<D>: SpaceDim<D>,
{
    let search = AutoSearch::for_queries(positions, metrics, 0.5)?;
    let too_close = |x: &[Real; D], m: &M, pts: &[[Real; D]], s: &dyn Fn(&mut dyn FnMut(u32))| {
        let mut close = false;
        s(&mut |q| {
            let dx: [Real; D] = std::array::from_fn(|k| x[k] - pts[q as usize][k]);
            let dx = Vector::<D>::from(domain.min_image(dx));
            // Close in either metric is what removal would act on (Eq. 26).
            if m.to_reference(&dx).norm() < 0.5 || metrics[q as usize].to_reference(&dx).norm() < 0.5 {
                close = true;
            }
        });
        close
    };
    // Candidates in parallel against the existing particles.
    let cands: Vec<Option<([Real; D], usize)>> = (0..positions.len())
        .into_par_iter()
        .map(|p| {
            if counts[p] >= need[p] {
                return None;
            }
            let m = &metrics[p];
            let t = m.smoothing_tensor();
            // Neighbours up to twice as large as the mother can see the candidate as close.
            let half: [Real; D] = [m.extent() * (1.0 + 1e-9); D];
            let r2 = m.extent().powi(2) * (1.0 + 1e-9);
            for attempt in 0..8u64 {
                let mut rng = rng_for(seed, iteration, p as u64, attempt);
                let y = loop {
                    let v = Vector::<D>::from_fn(|_, _| rng.random_range(-1.0..1.0));
                    let n = v.norm();
                    if n > 1e-3 && n <= 1.0 {
                        break v / n;
                    }
                };
                // Scaled distance 1 (the potential's minimum) first, then further out.
                let radius = 1.0 + 0.1 * attempt as Real;
                let x = reflect((Vector::<D>::from(positions[p]) + t * y * radius).into(), domain);
                let query = |f: &mut dyn FnMut(u32)| {
                    // Periodic images of the candidate's small ball.
                    let c = x;
                    search.for_each_candidate(&c, &half, r2, &mut *f);
                    for k in 0..D {
                        if domain.periodic()[k] {
                            for shift in [-1.0, 1.0] {
                                let mut cs = c;
                                cs[k] += shift * (domain.hi()[k] - domain.lo()[k]);
                                search.for_each_candidate(&cs, &half, r2, &mut *f);
                            }
                        }
                    }
                };
                if !too_close(&x, m, positions, &query) {
                    return Some((x, p));
                }
            }
            None
        })
        .collect();
    let cands: Vec<([Real; D], usize)> = cands.into_iter().flatten().collect();
    // Sequentially, in particle order, drop candidates too close to an earlier accepted one.
    let pts: Vec<[Real; D]> = cands.iter().map(|c| c.0).collect();
    let cell = metrics.iter().map(|m| m.extent()).fold(0.0, Real::max).max(Real::MIN_POSITIVE);
    let grid = CellList::with_cell_size(&pts, cell)?;
    let mut accepted = vec![false; cands.len()];
    for (i, (x, p)) in cands.iter().enumerate() {
        let m = &metrics[*p];
        let half: [Real; D] = m.half_widths().map(|h| 0.5 * h * (1.0 + 1e-9));
        let mut close = false;
        grid.for_each_candidate(x, &half, Real::INFINITY, |j| {
            let j = j as usize;
            if j < i && accepted[j] {
                let dx = domain.min_image(std::array::from_fn(|k| x[k] - pts[j][k]));
                if m.to_reference(&Vector::<D>::from(dx)).norm() < 0.5 {
                    close = true;
                }
            }
        });
        accepted[i] = !close;
    }
    let mut new_pos = Vec::new();
    let mut new_met = Vec::new();
    for (i, (x, p)) in cands.iter().enumerate() {
        if accepted[i] {
            new_pos.push(*x);
            new_met.push(metrics[*p]);
        }
    }
    Ok((new_pos, new_met))
}
