//! Supports chosen by count, in each target's own metric (METHOD §8).
//!
//! For a target `t` with inverse smoothing tensor `G_t`, let `ρ_k(t)` be the `k`-th smallest
//! reference distance `|G_t (x_t − x_q)|` over the sources `q` (the target itself excluded within
//! one set). The support is `{ q : |G_t (x_t − x_q)| ≤ (1 + δ) ρ_k(t) }`: at least `k` sources,
//! and near-ties within `δ` kept in or out together, so that supports do not flicker between
//! neighbouring particles. The radius `R_t = (1 + δ) ρ_k(t)` (in reference units) is returned
//! with the list; the DC-PSE kernel of `t` is then scaled so that its cut-off sits on `R_t`.
//!
//! The search grows a query box: the sources inside the metric ball of radius `s` lie in the box
//! `x_t ± s·|row_k(T_t)|` (the ellipsoid's bounding box). With `c` sources found within `s`:
//! if `c ≥ k`, the `k`-th distance `ρ` is exact once `(1 + δ) ρ ≤ s` (every source within the
//! support was inside the box); otherwise `s` grows. The first guess of every target is the
//! radius of the target before it in the same chunk (neighbouring targets have similar
//! supports), so on a quasi-uniform set almost every target takes one query.

use nalgebra::Const;
use rayon::prelude::*;

use super::{NeighborList, NeighborSearch, PeriodicBox, SelfIndex, for_each_image};
use crate::error::{Error, Result};
use crate::metric::LocalMetric;
use crate::space::{Real, SpaceDim, Vector};

/// Targets per parallel chunk (fixed, so the lists do not depend on the thread count).
const CHUNK: usize = 256;

/// A count-based support rule: at least `k` neighbours, near-ties within a relative `tie`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CountRule {
    /// Neighbours every support holds at least.
    pub k: usize,
    /// Relative tie margin `δ ≥ 0`: the support reaches `(1 + δ) ρ_k`.
    pub tie: Real,
}

/// Lists chosen by count with the radius of every row.
#[derive(Clone, Debug, PartialEq)]
pub struct CountedList {
    /// The supports.
    pub list: NeighborList,
    /// `R_t = (1 + δ) ρ_k(t)` per row, in the target's reference units.
    pub radius: Vec<Real>,
}

/// The bounding box of a point set (the origin twice for an empty set).
fn bounds<const D: usize>(points: &[[Real; D]]) -> ([Real; D], [Real; D]) {
    if points.is_empty() {
        return ([0.0; D], [0.0; D]);
    }
    let mut lo = [Real::INFINITY; D];
    let mut hi = [Real::NEG_INFINITY; D];
    for p in points {
        for k in 0..D {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// A first guess of the reference radius holding `k` sources for a target with metric `m`: the
/// radius of a ball of the sources' mean density (over their bounding box) holding `2k`.
fn global_guess<const D: usize, M: LocalMetric<D>>(
    m: &M,
    k: usize,
    n_sources: usize,
    lo: &[Real; D],
    hi: &[Real; D],
) -> Real
where
    Const<D>: SpaceDim<D>,
{
    let ext = m.extent();
    // Degenerate extents (all sources on a line or plane) count one kernel extent thick.
    let vol: Real = (0..D).map(|j| (hi[j] - lo[j]).max(ext * 1e-3)).product();
    let det = <Const<D> as SpaceDim<D>>::determinant(&m.smoothing_tensor()).abs();
    let density = n_sources.max(1) as Real / vol;
    let s = (2.0 * k as Real / (<Const<D> as SpaceDim<D>>::UNIT_BALL_VOLUME * density * det)).powf(1.0 / D as Real);
    if s.is_finite() && s > 0.0 { s } else { 1.0 }
}

/// Supports by count for every target (METHOD §8). `self_index` says which source, if any, is
/// the target itself.
#[allow(clippy::too_many_arguments)]
pub(crate) fn build_counted<const D: usize, M: LocalMetric<D>, S: NeighborSearch<D>>(
    search: &S,
    targets: &[[Real; D]],
    metrics: &[M],
    sources: &[[Real; D]],
    rule: CountRule,
    periodic: Option<&PeriodicBox<D>>,
    self_index: SelfIndex<'_>,
) -> Result<CountedList>
where
    Const<D>: SpaceDim<D>,
{
    let CountRule { k, tie } = rule;
    if k == 0 {
        return Err(Error::param("neighbours", "a support needs at least one neighbour"));
    }
    if !(tie >= 0.0 && tie.is_finite()) {
        return Err(Error::param("tie", format!("must be finite and non-negative, got {tie}")));
    }
    if sources.len() > u32::MAX as usize {
        return Err(Error::param("sources", format!("{} points exceed the u32 index range", sources.len())));
    }
    if let Some(b) = periodic {
        b.check_inside(targets, "target")?;
        b.check_inside(sources, "source")?;
    }
    let available = match self_index {
        SelfIndex::None => sources.len(),
        _ => sources.len().saturating_sub(1),
    };
    if available < k {
        let particle = 0;
        return Err(Error::TooFewNeighbors { particle, found: available, needed: k });
    }
    let (lo, hi) = bounds(sources);
    let n = targets.len();
    let grow = 1.0 + tie;
    // Per chunk: the row lengths, the concatenated rows and the radii.
    type Chunk = (Vec<usize>, Vec<u32>, Vec<Real>);
    let chunks: Vec<Result<Chunk>> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            let range = c * CHUNK..((c + 1) * CHUNK).min(n);
            let mut counts = Vec::with_capacity(range.len());
            let mut radii = Vec::with_capacity(range.len());
            let mut idx: Vec<u32> = Vec::with_capacity(range.len() * (k + k / 2));
            let mut buf: Vec<(Real, u32)> = Vec::with_capacity(4 * k);
            let mut last: Option<Real> = None;
            for p in range {
                let xp = targets[p];
                let mp = &metrics[p];
                let hw = mp.half_widths();
                let ext = mp.extent();
                let mut s = last.map_or_else(|| global_guess(mp, k, sources.len(), &lo, &hi), |r| r * 1.02);
                let radius = loop {
                    // The ball of radius s in the metric lies in the box x_p ± s·hw.
                    let half: [Real; D] = std::array::from_fn(|j| s * hw[j] * (1.0 + 1e-12));
                    if let Some(b) = periodic {
                        for j in 0..D {
                            if b.periodic[j] && 2.0 * half[j] >= b.hi[j] - b.lo[j] {
                                return Err(Error::param(
                                    "support",
                                    format!(
                                        "particle {p}: a support of {k} neighbours reaches {} along axis {j}, not below half the periodic length {}",
                                        half[j],
                                        b.hi[j] - b.lo[j]
                                    ),
                                ));
                            }
                        }
                    }
                    let r = s * ext * (1.0 + 1e-12);
                    let s2 = s * s;
                    buf.clear();
                    let mut visit = |center: &[Real; D]| {
                        search.for_each_candidate(center, &half, r * r, |q| {
                            match self_index {
                                SelfIndex::Identity if q as usize == p => return,
                                SelfIndex::Ids(ids) if q as usize == ids[p] => return,
                                _ => {}
                            }
                            let xq = &sources[q as usize];
                            let dx: [Real; D] = std::array::from_fn(|j| center[j] - xq[j]);
                            if (0..D).any(|j| dx[j].abs() > half[j]) {
                                return;
                            }
                            let d2 = mp.to_reference(&Vector::<D>::from(dx)).norm_squared();
                            if d2 <= s2 {
                                buf.push((d2, q));
                            }
                        })
                    };
                    match periodic {
                        None => visit(&xp),
                        Some(b) => for_each_image(b, &xp, &half, &mut visit),
                    }
                    if buf.len() >= k {
                        let (_, kth, _) = buf.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
                        let rho = kth.0.sqrt();
                        let radius = grow * rho;
                        if radius <= s {
                            break radius;
                        }
                        // The support reaches beyond the box searched: search exactly that far.
                        s = radius * (1.0 + 1e-9);
                    } else {
                        // Fewer than k in the ball: grow it (the set holds at least k sources,
                        // checked above, so this ends).
                        let f = (k as Real / buf.len().max(1) as Real).powf(1.0 / D as Real) * 1.1;
                        s *= f.clamp(1.25, 4.0);
                    }
                };
                let r2 = radius * radius;
                let start = idx.len();
                idx.extend(buf.iter().filter(|e| e.0 <= r2).map(|e| e.1));
                idx[start..].sort_unstable();
                counts.push(idx.len() - start);
                radii.push(radius);
                last = Some(radius);
            }
            Ok((counts, idx, radii))
        })
        .collect();
    let mut offsets = Vec::with_capacity(n + 1);
    offsets.push(0);
    let mut indices = Vec::new();
    let mut radius = Vec::with_capacity(n);
    for ch in chunks {
        let (counts, idx, radii) = ch?;
        for c in counts {
            offsets.push(offsets.last().unwrap() + c);
        }
        indices.extend_from_slice(&idx);
        radius.extend_from_slice(&radii);
    }
    Ok(CountedList { list: NeighborList { offsets, indices, n_sources: sources.len() }, radius })
}
