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
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// Targets per parallel chunk (fixed, so the lists do not depend on the thread count).
const CHUNK: usize = 256;

/// The `k`-th smallest distance of `buf` (squared distances as bits): a max-heap of the `k`
/// smallest keys, built by one pass (about `n + (n − k) log k` comparisons; a general selection
/// on slices of a few dozen entries spends most of its time in set-up and unpredictable branches:
/// measured 6× the instructions on supports of 14).
fn kth_distance(buf: &[(u64, u32)], k: usize, heap: &mut Vec<u64>) -> Real {
    debug_assert!(k >= 1 && buf.len() >= k);
    // Few more candidates than k (a good first guess): the k-th smallest is the t-th largest,
    // t = n − k + 1, kept in a small sorted array.
    let t = buf.len() - k + 1;
    if t <= 8 {
        let mut top = [0u64; 8];
        let mut len = 0;
        for e in buf {
            let v = e.0;
            if len < t {
                let mut i = len;
                while i > 0 && top[i - 1] < v {
                    top[i] = top[i - 1];
                    i -= 1;
                }
                top[i] = v;
                len += 1;
            } else if v > top[t - 1] {
                let mut i = t - 1;
                while i > 0 && top[i - 1] < v {
                    top[i] = top[i - 1];
                    i -= 1;
                }
                top[i] = v;
            }
        }
        return Real::from_bits(top[t - 1]).sqrt();
    }
    heap.clear();
    heap.extend(buf[..k].iter().map(|e| e.0));
    // Heapify (max at the root).
    for i in (0..k / 2).rev() {
        sift_down(heap, i);
    }
    for e in &buf[k..] {
        if e.0 < heap[0] {
            heap[0] = e.0;
            sift_down(heap, 0);
        }
    }
    Real::from_bits(heap[0]).sqrt()
}

#[inline]
fn sift_down(h: &mut [u64], mut i: usize) {
    let n = h.len();
    loop {
        let l = 2 * i + 1;
        if l >= n {
            return;
        }
        let c = if l + 1 < n && h[l + 1] > h[l] { l + 1 } else { l };
        if h[c] <= h[i] {
            return;
        }
        h.swap(c, i);
        i = c;
    }
}

/// Appends `(d², base + offset)` of every point of the run `pts` within `s2` of `center` in the
/// isotropic metric `|dx|² · inv_h2` (parameters by value, so that they stay in registers).
#[inline(always)]
fn scan_iso<const D: usize>(
    pts: &[[Real; D]],
    base: u32,
    center: [Real; D],
    inv_h2: Real,
    s2: Real,
    me: u32,
    buf: &mut Vec<(u64, u32)>,
) {
    for (off, xq) in pts.iter().enumerate() {
        let pos = base + off as u32;
        let mut d2 = 0.0;
        for j in 0..D {
            let d = center[j] - xq[j];
            d2 += d * d;
        }
        let d2 = d2 * inv_h2;
        if d2 <= s2 && pos != me {
            buf.push((d2.to_bits(), pos));
        }
    }
}

/// As [`scan_iso`] with the metric `|G dx|²`.
#[inline(always)]
fn scan_tensor<const D: usize>(
    pts: &[[Real; D]],
    base: u32,
    center: [Real; D],
    g: Matrix<D>,
    s2: Real,
    me: u32,
    buf: &mut Vec<(u64, u32)>,
) {
    for (off, xq) in pts.iter().enumerate() {
        let pos = base + off as u32;
        let dx = Vector::<D>::from_fn(|j, _| center[j] - xq[j]);
        let d2 = (g * dx).norm_squared();
        if d2 <= s2 && pos != me {
            buf.push((d2.to_bits(), pos));
        }
    }
}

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
    // A cell list gets a dedicated kernel over its runs of points, with the inverse of its order
    // (to recognize the target among the sources).
    let cells = search.as_cells().map(|cl| {
        let (ids, pts) = cl.sorted();
        let mut inv = vec![0u32; ids.len()];
        for (j, &q) in ids.iter().enumerate() {
            inv[q as usize] = j as u32;
        }
        (cl, ids, pts, inv)
    });
    // Per chunk: the row lengths, the concatenated rows and the radii.
    type Chunk = (Vec<usize>, Vec<u32>, Vec<Real>);
    let chunks: Vec<Result<Chunk>> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            let range = c * CHUNK..((c + 1) * CHUNK).min(n);
            let mut counts = Vec::with_capacity(range.len());
            let mut radii = Vec::with_capacity(range.len());
            let mut idx: Vec<u32> = Vec::with_capacity(range.len() * (k + k / 2));
            // (squared distance as its bit pattern, index): non-negative floats order as their
            // bits, and integer comparisons select faster.
            let mut buf: Vec<(u64, u32)> = Vec::with_capacity(4 * k);
            let mut runs: Vec<(u32, u32)> = Vec::with_capacity(64);
            let mut heap: Vec<u64> = Vec::with_capacity(k);
            let mut last: Option<Real> = None;
            for p in range {
                let xp = targets[p];
                let mp = &metrics[p];
                let hw = mp.half_widths();
                let ext = mp.extent();
                // Isotropic metrics scale |dx|²; tensors apply G.
                let iso = M::ISOTROPIC;
                let g = mp.frame();
                let inv_h2 = g[(0, 0)] * g[(0, 0)];
                // The target's own position in the cell list's order (u32::MAX: none).
                let me_pos = match (self_index, &cells) {
                    (SelfIndex::Identity, Some((_, _, _, inv))) => inv[p],
                    (SelfIndex::Ids(ids), Some((_, _, _, inv))) => inv[ids[p]],
                    _ => u32::MAX,
                };
                let mut s = last.map_or_else(|| global_guess(mp, k, sources.len(), &lo, &hi), |r| r * 1.06);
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
                    // The periodic images of the target whose box reaches into the box.
                    let mut centers = [[0.0; D]; 27];
                    let mut nc = 0;
                    match periodic {
                        None => {
                            centers[0] = xp;
                            nc = 1;
                        }
                        Some(b) => for_each_image(b, &xp, &half, &mut |c: &[Real; D]| {
                            centers[nc] = *c;
                            nc += 1;
                        }),
                    }
                    // The metric ball lies in the box: the distance alone decides.
                    let dist2 = |center: &[Real; D], xq: &[Real; D]| -> Real {
                        let dx: [Real; D] = std::array::from_fn(|j| center[j] - xq[j]);
                        if iso { inv_h2 * dx.iter().map(|v| v * v).sum::<Real>() } else { (g * Vector::<D>::from(dx)).norm_squared() }
                    };
                    match cells {
                        Some((cl, ids, pts, _)) => {
                            // Positions in the cell list's order; mapped to indices at the end.
                            for center in &centers[..nc] {
                                runs.clear();
                                cl.box_runs(center, &half, &mut runs);
                                for &(a, e) in &runs {
                                    let run = &pts[a as usize..e as usize];
                                    if iso {
                                        scan_iso(run, a, *center, inv_h2, s2, me_pos, &mut buf);
                                    } else {
                                        scan_tensor(run, a, *center, g, s2, me_pos, &mut buf);
                                    }
                                }
                            }
                            let _ = ids;
                        }
                        None => {
                            for center in &centers[..nc] {
                                search.for_each_run(center, &half, r * r, |qs, pts| {
                                    for (&q, xq) in qs.iter().zip(pts) {
                                        let d2 = dist2(center, xq);
                                        if d2 <= s2 {
                                            buf.push((d2.to_bits(), q));
                                        }
                                    }
                                });
                            }
                        }
                    }
                    // The target itself is no neighbour of its own (skipped by the cell kernel).
                    if cells.is_none()
                        && let Some(me) = match self_index {
                            SelfIndex::None => None,
                            SelfIndex::Identity => Some(p as u32),
                            SelfIndex::Ids(ids) => Some(ids[p] as u32),
                        }
                    {
                        buf.retain(|e| e.1 != me);
                    }
                    if buf.len() >= k {
                        let rho = kth_distance(&buf, k, &mut heap);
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
                // The k-th itself is inside whatever the rounding of √ and of the square: the
                // squared reach gets a few ulps of room (also with tie margin 0).
                let r2 = (radius * radius * (1.0 + 4.0 * Real::EPSILON)).to_bits();
                let start = idx.len();
                match &cells {
                    Some((_, ids, _, _)) => {
                        for e in &buf {
                            if e.0 <= r2 {
                                idx.push(ids[e.1 as usize]);
                            }
                        }
                    }
                    None => {
                        for e in &buf {
                            if e.0 <= r2 {
                                idx.push(e.1);
                            }
                        }
                    }
                }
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
