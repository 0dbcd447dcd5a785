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
use crate::error::{Error, Result, check_len};
use crate::metric::Kernel;
use crate::space::{Matrix, Real, SpaceDim, Vector};
use crate::spare::Spare;

/// Targets per parallel chunk (fixed, so the lists do not depend on the thread count).
const CHUNK: usize = 256;

/// Calls `$f::<T>($args)` with the const `T` equal to `$t` (1 to 16).
macro_rules! with_slots {
    ($t:expr, $f:ident, $($arg:expr),*) => {
        match $t {
            1 => $f::<1>($($arg),*),
            2 => $f::<2>($($arg),*),
            3 => $f::<3>($($arg),*),
            4 => $f::<4>($($arg),*),
            5 => $f::<5>($($arg),*),
            6 => $f::<6>($($arg),*),
            7 => $f::<7>($($arg),*),
            8 => $f::<8>($($arg),*),
            9 => $f::<9>($($arg),*),
            10 => $f::<10>($($arg),*),
            11 => $f::<11>($($arg),*),
            12 => $f::<12>($($arg),*),
            13 => $f::<13>($($arg),*),
            14 => $f::<14>($($arg),*),
            15 => $f::<15>($($arg),*),
            16 => $f::<16>($($arg),*),
            _ => unreachable!("networks of 1 to 16 slots"),
        }
    };
}

/// Slots of the largest selection network (more go to the heap).
const MAX_SLOTS: usize = 16;

/// Networks wider than this use the pivot: its count costs a pass over the keys, which a
/// narrower network does not make up for (one-thread searches, time against no pivot: with the
/// pivot always, 2D 1.01–1.03× with `t` of 1–8 mostly, 3D 0.89×; with it above 8 slots, 2D
/// 0.96–0.99×, 3D 0.87–0.96×).
const PIVOT_FROM: usize = 8;

/// The bits of the `k`-th smallest key of `buf` (squared distances as bits). With few more
/// candidates than `k` (a good first guess) the `k`-th smallest is the `t`-th largest,
/// `t = n − k + 1`, kept by a branch-free insertion network of exactly `t` slots (a
/// compare-exchange per slot and candidate: the branchy insertion mispredicted on most
/// candidates, measured 20 % of a 2D search; networks of 4, 8 or 16 slots for every `t` up to
/// that were 1.04–1.10× slower); else a max-heap of the `k` smallest keys (about
/// `n + (n − k) log k` comparisons).
///
/// A `pivot` near the answer (the previous target's) cuts a wide network: with `c` keys at
/// most the pivot, the `k`-th smallest is the `(c − k + 1)`-th largest of those if `c ≥ k`,
/// else the `(k − c)`-th smallest of the others; the keys on the wrong side are masked, not
/// moved. The answer is the same with any pivot or none.
fn kth_key(buf: &[(u64, u32)], k: usize, pivot: Option<u64>, heap: &mut Vec<u64>) -> u64 {
    debug_assert!(k >= 1 && buf.len() >= k);
    let t = buf.len() - k + 1;
    if t > PIVOT_FROM
        && let Some(p) = pivot
    {
        let c: usize = buf.iter().map(|e| usize::from(e.0 <= p)).sum();
        if c >= k {
            let t = c - k + 1;
            if t <= MAX_SLOTS {
                return with_slots!(t, top_t, buf, t, p);
            }
        } else if k - c <= MAX_SLOTS && k - c < t {
            return with_slots!(k - c, bottom_t, buf, k - c, p);
        }
    }
    if t <= MAX_SLOTS { with_slots!(t, top_t, buf, t, u64::MAX) } else { kth_by_heap(buf, k, heap) }
}

/// The `t`-th largest key at most `pivot` in `buf` (`1 ≤ t ≤ T`, and at least `t` such keys):
/// the `T` largest in descending order, each candidate passed down the slots by `max`/`min` (no
/// data-dependent branch). Keys are non-negative floats' bits, so the zero padding (and a
/// masked key) is never above a real key.
#[inline]
fn top_t<const T: usize>(buf: &[(u64, u32)], t: usize, pivot: u64) -> u64 {
    let mut top = [0u64; T];
    for e in buf {
        let mut v = if e.0 <= pivot { e.0 } else { 0 };
        for slot in top.iter_mut() {
            let a = *slot;
            *slot = a.max(v);
            v = a.min(v);
        }
    }
    top[t - 1]
}

/// The `t`-th smallest key above `pivot` in `buf` (`1 ≤ t ≤ T`, and at least `t` such keys), as
/// [`top_t`] from below; a masked key is `u64::MAX`, above every float's bits.
#[inline]
fn bottom_t<const T: usize>(buf: &[(u64, u32)], t: usize, pivot: u64) -> u64 {
    let mut low = [u64::MAX; T];
    for e in buf {
        let mut v = if e.0 > pivot { e.0 } else { u64::MAX };
        for slot in low.iter_mut() {
            let a = *slot;
            *slot = a.min(v);
            v = a.max(v);
        }
    }
    low[t - 1]
}

/// The `k`-th smallest key of `buf` by a max-heap of the `k` smallest.
fn kth_by_heap(buf: &[(u64, u32)], k: usize, heap: &mut Vec<u64>) -> u64 {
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
    heap[0]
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

/// The candidates found for one target: `(squared distance as its bit pattern, index)`. Its
/// storage only grows (a scan writes into room sized once, instead of zero-filling a `Vec` for
/// every candidate before overwriting it: 6 % of a 2D search's samples; the search of 10⁶
/// curve-ordered 2D points 1.08–1.16× faster without it).
#[derive(Default)]
struct Found {
    all: Vec<(u64, u32)>,
    len: usize,
}

impl Found {
    fn clear(&mut self) {
        self.len = 0;
    }
    /// Room for `n` more entries after the found ones.
    #[inline(always)]
    fn room(&mut self, n: usize) -> &mut [(u64, u32)] {
        if self.all.len() < self.len + n {
            self.all.resize(self.len + n, (0, 0));
        }
        &mut self.all[self.len..self.len + n]
    }
    fn push(&mut self, e: (u64, u32)) {
        self.room(1)[0] = e;
        self.len += 1;
    }
    fn as_slice(&self) -> &[(u64, u32)] {
        &self.all[..self.len]
    }
    fn len(&self) -> usize {
        self.len
    }
    /// Keeps the entries `keep` accepts, in their order.
    fn retain(&mut self, keep: impl Fn(&(u64, u32)) -> bool) {
        let mut n = 0;
        for i in 0..self.len {
            let e = self.all[i];
            self.all[n] = e;
            n += usize::from(keep(&e));
        }
        self.len = n;
    }
}

/// Appends `(d², base + offset)` of every point of the run `pts` within `s2` of `center` in the
/// isotropic metric `|dx|² · inv_h2` (parameters by value, so that they stay in registers). The
/// target itself is kept (at distance 0, [`counted_waves`] counts it and drops it from the
/// row): a test of every candidate against the target's place was 4 of the loop's 25
/// instructions (the search 1.04–1.16× slower with it).
#[inline(always)]
fn scan_iso<const D: usize>(
    pts: &[[Real; D]],
    base: u32,
    center: [Real; D],
    inv_h2: Real,
    s2: Real,
    found: &mut Found,
) {
    // Branch-free filter: every candidate is written, the length advances only for the kept
    // ones (a kept/dropped branch per candidate mispredicts about half the time).
    let out = found.room(pts.len());
    let mut n = 0;
    for (off, xq) in pts.iter().enumerate() {
        let mut d2 = 0.0;
        for j in 0..D {
            let d = center[j] - xq[j];
            d2 += d * d;
        }
        let d2 = d2 * inv_h2;
        out[n] = (d2.to_bits(), base + off as u32);
        n += usize::from(d2 <= s2);
    }
    found.len += n;
}

/// As [`scan_iso`] with the metric `|G dx|²`.
#[inline(always)]
fn scan_tensor<const D: usize>(
    pts: &[[Real; D]],
    base: u32,
    center: [Real; D],
    g: Matrix<D>,
    s2: Real,
    found: &mut Found,
) {
    let out = found.room(pts.len());
    let mut n = 0;
    for (off, xq) in pts.iter().enumerate() {
        let dx = Vector::<D>::from_fn(|j, _| center[j] - xq[j]);
        let d2 = (g * dx).norm_squared();
        out[n] = (d2.to_bits(), base + off as u32);
        n += usize::from(d2 <= s2);
    }
    found.len += n;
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
fn global_guess<const D: usize, M: Kernel<D>>(m: &M, k: usize, n_sources: usize, lo: &[Real; D], hi: &[Real; D]) -> Real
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
pub(crate) fn build_counted<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
    search: &S,
    targets: &[[Real; D]],
    metrics: &[M],
    sources: &[[Real; D]],
    rule: CountRule,
    periodic: Option<&PeriodicBox<D>>,
    self_index: SelfIndex<'_>,
    spare: &mut Spare,
) -> Result<CountedList>
where
    Const<D>: SpaceDim<D>,
{
    // Targets are searched in an order along a space-filling curve, so that consecutive queries
    // visit the same cells (measured: the search of 10⁶ random points 3× faster than in their
    // given order), unless their given order is local already ([`spatial_order`]); the rows are
    // the same whatever the order. An error is that of the lowest particle: where the curve's
    // order meets one, the search runs again in the given order.
    let q = Query { search, targets, metrics, sources, rule, periodic, self_index };
    if targets.len() >= SPATIAL_MIN
        && let Some(order) = spatial_order(targets)
        && let Ok(c) = counted_in_order(&q, Some(&order), Rows::ByTarget, spare)
    {
        return Ok(c);
    }
    counted_in_order(&q, None, Rows::ByTarget, spare)
}

/// One search by count: the targets, their metrics, the sources (through `search`), the rule,
/// the periodic box, and which source is the target itself.
pub(super) struct Query<'a, const D: usize, M, S> {
    pub(super) search: &'a S,
    pub(super) targets: &'a [[Real; D]],
    pub(super) metrics: &'a [M],
    pub(super) sources: &'a [[Real; D]],
    pub(super) rule: CountRule,
    pub(super) periodic: Option<&'a PeriodicBox<D>>,
    pub(super) self_index: SelfIndex<'a>,
}

/// Supports by count of every point of `points` among the others, with the rows in the order
/// `order` visits them (row `i` is point `order[i]`): what a build along the same curve reads,
/// without the rows put back in the points' order and gathered again. An error may be that of
/// any particle the curve reached first: a caller reports errors from [`build_counted`].
pub(crate) fn build_counted_along<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
    search: &S,
    points: &[[Real; D]],
    metrics: &[M],
    rule: CountRule,
    periodic: Option<&PeriodicBox<D>>,
    order: &[usize],
    spare: &mut Spare,
) -> Result<CountedList>
where
    Const<D>: SpaceDim<D>,
{
    check_len("order (one per point)", points.len(), order.len())?;
    let q =
        Query { search, targets: points, metrics, sources: points, rule, periodic, self_index: SelfIndex::Identity };
    counted_in_order(&q, Some(order), Rows::AsVisited, spare)
}

/// Where [`counted_in_order`] puts the rows of a list searched in an order.
#[derive(Clone, Copy, PartialEq)]
enum Rows {
    /// Row `p` is target `p`.
    ByTarget,
    /// Row `i` is the `i`-th target visited.
    AsVisited,
}

/// Targets below which searches and builds run in their given order.
pub(crate) const SPATIAL_MIN: usize = 4096;

/// The 16 low bits of `q` spread so that bit `b` lands on bit `b·D` (the Morton interleave of
/// one axis): by masks in 2D and 3D (five shifts instead of sixteen bit moves; the keys were
/// 6 % of a 10⁶-particle `derive`), bit by bit otherwise.
#[inline(always)]
fn spread<const D: usize>(q: u64) -> u64 {
    let mut x = q & 0xFFFF;
    match D {
        2 => {
            x = (x | (x << 8)) & 0x00FF_00FF;
            x = (x | (x << 4)) & 0x0F0F_0F0F;
            x = (x | (x << 2)) & 0x3333_3333;
            (x | (x << 1)) & 0x5555_5555
        }
        3 => {
            x = (x | (x << 32)) & 0x001F_0000_0000_FFFF;
            x = (x | (x << 16)) & 0x001F_0000_FF00_00FF;
            x = (x | (x << 8)) & 0x100F_00F0_0F00_F00F;
            x = (x | (x << 4)) & 0x10C3_0C30_C30C_30C3;
            (x | (x << 2)) & 0x1249_2492_4924_9249
        }
        _ => (0..16).fold(0, |c, b| c | (((q >> b) & 1) << (b * D))),
    }
}

/// The order in which searches and builds visit `points`: `None` (as given) when the given order
/// is local already, else the indices along a Morton (Z-order) curve ([`morton_order`]).
///
/// Local means that at most one step in 20 between consecutive points (sampled) is longer than
/// 8 mean spacings of the bounding box: rows of a lattice, a curve order, a set sorted by cells.
/// Visiting those as given is as fast as along the curve (2D and 3D jittered lattices in row order,
/// 10⁶ and 3·10⁵ points: the search by count 20–30 % faster without the reordering and the rows
/// put back), and saves both.
pub(crate) fn spatial_order<const D: usize>(points: &[[Real; D]]) -> Option<Vec<usize>> {
    let (lo, hi) = bounds(points);
    if is_local(points, &lo, &hi) { None } else { morton_order(points, &lo, &hi) }
}

/// Whether consecutive points of `points` (within the box `lo`–`hi`) are mostly near each other:
/// of up to 4096 sampled steps, at most one in 20 longer than 8 mean spacings (the spacing of
/// the points' mean density over the box, in the axes along which it has an extent).
fn is_local<const D: usize>(points: &[[Real; D]], lo: &[Real; D], hi: &[Real; D]) -> bool {
    let n = points.len();
    let (mut vol, mut dims) = (1.0, 0);
    for j in 0..D {
        if hi[j] > lo[j] {
            vol *= hi[j] - lo[j];
            dims += 1;
        }
    }
    if n < 2 || dims == 0 {
        return true;
    }
    let spacing = (vol / n as Real).powf(1.0 / dims as Real);
    let long2 = (8.0 * spacing) * (8.0 * spacing);
    let step = (n - 1).div_ceil(4096).max(1);
    let (mut steps, mut long) = (0usize, 0usize);
    for i in (0..n - 1).step_by(step) {
        let d2: Real = (0..D).map(|j| (points[i + 1][j] - points[i][j]).powi(2)).sum();
        steps += 1;
        long += usize::from(!(d2 <= long2));
    }
    20 * long <= steps
}

/// Positions compared coordinate by coordinate (`total_cmp`): the order within a cell or a curve's
/// key that makes an order the points' own, whatever their indices.
pub(crate) fn position_order<const D: usize>(a: &[Real; D], b: &[Real; D]) -> std::cmp::Ordering {
    (0..D).map(|j| a[j].total_cmp(&b[j])).find(|o| o.is_ne()).unwrap_or(std::cmp::Ordering::Equal)
}

/// The indices of `points` (within the box `lo`–`hi`) along a Morton (Z-order) curve over that
/// box, 16 bits per axis; points of one key by position, equal positions by index. `None` when
/// the points are in that order already.
fn morton_order<const D: usize>(points: &[[Real; D]], lo: &[Real; D], hi: &[Real; D]) -> Option<Vec<usize>> {
    let scale: [Real; D] = std::array::from_fn(|k| if hi[k] > lo[k] { 65535.0 / (hi[k] - lo[k]) } else { 0.0 });
    let key = |p: &[Real; D]| -> u64 {
        let mut code = 0u64;
        for k in 0..D {
            let q = ((p[k] - lo[k]) * scale[k]).clamp(0.0, 65535.0) as u64;
            code |= spread::<D>(q) << k;
        }
        code
    };
    let mut keyed: Vec<(u64, usize)> = points.par_iter().enumerate().map(|(i, p)| (key(p), i)).collect();
    // Points of one key by position (coordinate by coordinate), equal positions by index: the
    // order is that of the points, whatever their indices.
    let by_position =
        |a: &(u64, usize), b: &(u64, usize)| position_order(&points[a.1], &points[b.1]).then(a.1.cmp(&b.1));
    if keyed.par_windows(2).all(|w| w[0].0 < w[1].0 || (w[0].0 == w[1].0 && by_position(&w[0], &w[1]).is_lt())) {
        return None;
    }
    keyed.par_sort_unstable();
    // Runs of one key (rare: 16 bits per axis) put by position.
    let mut at = 0;
    while at < keyed.len() {
        let end = at + keyed[at..].iter().take_while(|e| e.0 == keyed[at].0).count();
        if end - at > 1 {
            keyed[at..end].sort_unstable_by(by_position);
        }
        at = end;
    }
    Some(keyed.into_iter().map(|(_, i)| i).collect())
}

/// The permutation that puts `points` in the order along a Morton (Z-order) curve that searches
/// and builds use internally: `order[i]` is the particle to put at place `i`. A caller that
/// reorders its data so once ([`ParticleSet::reordered`](crate::particles::ParticleSet::reordered))
/// saves the library the reordering of every search and build and reads neighbours from nearby
/// memory (measured with `aniso-particles derive`, which did so, on 10⁶ randomly ordered points,
/// 2D ∂x order 2: search + build + apply 1.7× faster). The identity for points in that order
/// already. For supports by count, [`search_order`](super::search_order) is faster still on a
/// quasi-uniform set (and this order on the others); it is what `derive` uses now.
pub fn curve_order<const D: usize>(points: &[[Real; D]]) -> Vec<usize> {
    let (lo, hi) = bounds(points);
    morton_order(points, &lo, &hi).unwrap_or_else(|| (0..points.len()).collect())
}

/// [`build_counted`] with the targets searched in `order` (`None`: as given), the rows by target
/// or as visited.
fn counted_in_order<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
    q: &Query<'_, D, M, S>,
    order: Option<&[usize]>,
    rows: Rows,
    spare: &mut Spare,
) -> Result<CountedList>
where
    Const<D>: SpaceDim<D>,
{
    let Query { targets, sources, rule, .. } = *q;
    // The waves' rows copied in parallel into the list as visited. The large arrays of the list
    // from the spare (a rebuild touches no new memory); the indices sized for rows of `k + k/2`
    // (zeros the allocator maps lazily: only the part written is touched), grown if the rows
    // are longer.
    let n = targets.len();
    let k = rule.k;
    let mut offsets = spare.usize_room(n + 1);
    offsets.push(0);
    let mut radius = spare.real_room(n);
    let mut indices = spare.u32s(n * (k + k / 2));
    let mut at = 0;
    counted_waves(q, order, |_, wave| {
        let mut len = 0;
        for out in wave.0 {
            for &c in &out.counts {
                offsets.push(offsets.last().unwrap() + c);
            }
            radius.extend_from_slice(&out.radii);
            len += out.idx.len();
        }
        if indices.len() < at + len {
            indices.resize((at + len).max(indices.len() + indices.len() / 4), 0);
        }
        let mut rest = &mut indices[at..at + len];
        let mut parts = Vec::with_capacity(wave.0.len());
        for out in wave.0 {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(out.idx.len());
            parts.push(head);
            rest = tail;
        }
        parts.into_par_iter().zip(wave.0.par_iter()).for_each(|(dst, out)| dst.copy_from_slice(&out.idx));
        at += len;
        Ok(())
    })?;
    indices.truncate(at);
    let visited = CountedList { list: NeighborList { offsets, indices, n_sources: sources.len() }, radius };
    let Some(order) = order.filter(|_| rows == Rows::ByTarget) else {
        return Ok(visited);
    };
    // Rows back in the targets' order: lengths and radii first, then every row to its place.
    let CountedList { list: seen, radius: seen_radius } = visited;
    let mut len = vec![0usize; n];
    let mut radius = spare.reals(n);
    for (i, &p) in order.iter().enumerate() {
        len[p] = seen.offsets[i + 1] - seen.offsets[i];
        radius[p] = seen_radius[i];
    }
    let mut offsets = spare.usize_room(n + 1);
    offsets.push(0);
    for &l in &len {
        offsets.push(offsets.last().unwrap() + l);
    }
    let mut indices = spare.u32s(offsets[n]);
    for (i, &p) in order.iter().enumerate() {
        indices[offsets[p]..offsets[p + 1]].copy_from_slice(&seen.indices[seen.offsets[i]..seen.offsets[i + 1]]);
    }
    spare.keep_reals(seen_radius);
    spare.keep_list(std::sync::Arc::new(seen));
    Ok(CountedList { list: NeighborList { offsets, indices, n_sources: sources.len() }, radius })
}

/// The rows by count of `targets` in the order `order` visits them (`None`: as given), a wave
/// of chunks at a time: each wave's chunks searched in parallel into buffers kept from the wave
/// before, then given to `sink` with the first row's place in that order. Holding every chunk's
/// rows until the end (as the search did before) touched the list's memory twice; a caller that
/// consumes the rows wave by wave ([`DcPse::values_searched`](crate::dcpse::DcPse::values_searched))
/// never holds them all. An error is that of the first chunk in the order that meets one (the
/// waves before it given to `sink`), or `sink`'s.
pub(super) fn counted_waves<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
    q: &Query<'_, D, M, S>,
    order: Option<&[usize]>,
    mut sink: impl FnMut(usize, &Wave<'_>) -> Result<()>,
) -> Result<()>
where
    Const<D>: SpaceDim<D>,
{
    let Query { search, targets, metrics, sources, rule, periodic, self_index } = *q;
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
    // (to recognize the target among the sources), unless its order is the sources' own (then a
    // position is the source's index, and a row comes out of the runs in ascending order).
    let cells = search.as_cells().map(|cl| {
        let (ids, pts) = cl.sorted();
        let mut inv = Vec::new();
        if !cl.in_order() {
            inv = vec![0u32; ids.len()];
            for (j, &q) in ids.iter().enumerate() {
                inv[q as usize] = j as u32;
            }
        }
        (cl, ids, pts, inv)
    });
    // One chunk's rows into `out` (its lengths, concatenated rows and radii; the scratch of
    // the search reused).
    let search_chunk = |c: usize, out: &mut ChunkRows| -> Result<()> {
        let range = c * CHUNK..((c + 1) * CHUNK).min(n);
        let ChunkRows { counts, idx, radii, buf, runs, heap } = out;
        counts.clear();
        idx.clear();
        radii.clear();
        let mut last: Option<Real> = None;
        // The previous target's k-th key: the selection's pivot.
        let mut last_key: Option<u64> = None;
        // The periodic images of a target (at most 3^D), reused across queries.
        let mut centers = [[0.0; D]; 27];
        for s_i in range {
            let p = order.map_or(s_i, |o| o[s_i]);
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
                (SelfIndex::Identity, Some((cl, ..))) if cl.in_order() => p as u32,
                (SelfIndex::Ids(ids), Some((cl, ..))) if cl.in_order() => ids[p] as u32,
                (SelfIndex::Identity, Some((_, _, _, inv))) => inv[p],
                (SelfIndex::Ids(ids), Some((_, _, _, inv))) => inv[ids[p]],
                _ => u32::MAX,
            };
            // The cell kernel finds the target itself once (at distance 0 from its own image;
            // no other image's box reaches it, as the periodic length exceeds the box's width,
            // checked below): one more entry than the support counts, and the smallest.
            let me_found = usize::from(me_pos != u32::MAX);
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
                    if iso {
                        inv_h2 * dx.iter().map(|v| v * v).sum::<Real>()
                    } else {
                        (g * Vector::<D>::from(dx)).norm_squared()
                    }
                };
                match cells {
                    Some((cl, ids, pts, _)) => {
                        // Positions in the cell list's order; mapped to indices at the end.
                        for center in &centers[..nc] {
                            runs.clear();
                            cl.box_runs(center, &half, runs);
                            for &(a, e) in runs.iter() {
                                let run = &pts[a as usize..e as usize];
                                if iso {
                                    scan_iso(run, a, *center, inv_h2, s2, buf);
                                } else {
                                    scan_tensor(run, a, *center, g, s2, buf);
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
                // The target itself is no neighbour of its own (the cell kernel keeps it, and it
                // is left out of the row below).
                if cells.is_none()
                    && let Some(me) = match self_index {
                        SelfIndex::None => None,
                        SelfIndex::Identity => Some(p as u32),
                        SelfIndex::Ids(ids) => Some(ids[p] as u32),
                    }
                {
                    buf.retain(|e| e.1 != me);
                }
                debug_assert!(me_found == 0 || buf.as_slice().iter().filter(|e| e.1 == me_pos).count() == 1);
                // Without the target itself (the smallest key), the k-th smallest is the
                // (k + 1)-th of all.
                if buf.len() >= k + me_found {
                    let key = kth_key(buf.as_slice(), k + me_found, last_key, heap);
                    let radius = grow * Real::from_bits(key).sqrt();
                    if radius <= s {
                        last_key = Some(key);
                        break radius;
                    }
                    // The support reaches beyond the box searched: search exactly that far.
                    s = radius * (1.0 + 1e-9);
                } else {
                    // Fewer than k in the ball: grow it (the set holds at least k sources,
                    // checked above, so this ends).
                    let f = (k as Real / buf.len().saturating_sub(me_found).max(1) as Real).powf(1.0 / D as Real) * 1.1;
                    s *= f.clamp(1.25, 4.0);
                }
            };
            // The k-th itself is inside whatever the rounding of √ and of the square: the
            // squared reach gets a few ulps of room (also with tie margin 0).
            let r2 = (radius * radius * (1.0 + 4.0 * Real::EPSILON)).to_bits();
            // Branch-free as the scan: every entry written, the kept ones counted (the target
            // itself not).
            let start = idx.len();
            idx.resize(start + buf.len(), 0);
            let row = &mut idx[start..];
            let mut kept = 0;
            match &cells {
                Some((cl, ids, _, _)) if !cl.in_order() => {
                    for e in buf.as_slice() {
                        row[kept] = ids[e.1 as usize];
                        kept += usize::from(e.0 <= r2 && e.1 != me_pos);
                    }
                }
                _ => {
                    for e in buf.as_slice() {
                        row[kept] = e.1;
                        kept += usize::from(e.0 <= r2 && e.1 != me_pos);
                    }
                }
            }
            idx.truncate(start + kept);
            // Rows are kept in ascending order. Runs of a cell list in its sources' order
            // (one target image) give them so already: sorting those was a fifth of the
            // search's time.
            let row = &mut idx[start..];
            if !row.windows(2).fold(true, |up, w| up & (w[0] < w[1])) {
                row.sort_unstable();
            }
            counts.push(idx.len() - start);
            radii.push(radius);
            last = Some(radius);
        }
        Ok(())
    };
    let chunks = n.div_ceil(CHUNK);
    let mut pool: Vec<ChunkRows> = (0..chunks.min(WAVE)).map(|_| ChunkRows::default()).collect();
    for w0 in (0..chunks).step_by(WAVE) {
        let wave = &mut pool[..(chunks - w0).min(WAVE)];
        wave.par_iter_mut().enumerate().try_for_each(|(i, out)| search_chunk(w0 + i, out))?;
        sink(w0 * CHUNK, &Wave(wave))?;
    }
    Ok(())
}

/// The rows of one wave of chunks: row lengths, rows and radii, chunk after chunk.
pub(crate) struct Wave<'a>(&'a [ChunkRows]);

impl Wave<'_> {
    /// The wave's rows as a list (over `n_sources` sources), in buffers from `spare`.
    pub(crate) fn to_list(&self, n_sources: usize, spare: &mut Spare) -> CountedList {
        let rows: usize = self.0.iter().map(|c| c.counts.len()).sum();
        let nnz: usize = self.0.iter().map(|c| c.idx.len()).sum();
        let mut offsets = spare.usize_room(rows + 1);
        let mut indices = spare.u32_room(nnz);
        let mut radius = spare.real_room(rows);
        offsets.push(0);
        for c in self.0 {
            for &l in &c.counts {
                offsets.push(offsets.last().unwrap() + l);
            }
            indices.extend_from_slice(&c.idx);
            radius.extend_from_slice(&c.radii);
        }
        CountedList { list: NeighborList { offsets, indices, n_sources }, radius }
    }
}

/// Chunks searched at once before their rows are copied into the list (a wave's buffers, about
/// 1.5 MB of rows in 2D at order 2, stay in the caches; the threads wait for each other once a
/// wave, on chunks of about 0.1 ms).
const WAVE: usize = 64;

/// One chunk's rows (lengths, concatenated indices, radii) and the search's scratch: kept from
/// wave to wave, so that the search touches no new memory after the first.
#[derive(Default)]
pub(crate) struct ChunkRows {
    counts: Vec<usize>,
    idx: Vec<u32>,
    radii: Vec<Real>,
    /// (squared distance as its bit pattern, index): non-negative floats order as their bits,
    /// and integer comparisons select faster.
    buf: Found,
    runs: Vec<(u32, u32)>,
    heap: Vec<u64>,
}

#[cfg(test)]
mod tests {
    use super::{curve_order, kth_key, spatial_order, spread};

    /// The masked interleave equals the bit-by-bit one, 2D and 3D, on every 16-bit value.
    #[test]
    fn spread_matches_bit_by_bit() {
        let slow = |q: u64, d: usize| (0..16).fold(0u64, |c, b| c | (((q >> b) & 1) << (b * d)));
        for q in 0..=0xFFFFu64 {
            assert_eq!(spread::<2>(q), slow(q, 2), "2D, {q:#x}");
            assert_eq!(spread::<3>(q), slow(q, 3), "3D, {q:#x}");
        }
    }

    /// The given order is kept where it is local (a lattice row by row, its curve order, a
    /// lattice cut into a few blocks, points on a line) and replaced by the curve's where it is
    /// not (shuffled, or a local order with a tenth of the points moved to its end and shuffled),
    /// in 2D and 3D.
    #[test]
    fn local_orders_are_kept() {
        let mut seed = 70;
        let mut shuffle = |v: &mut Vec<usize>| {
            seed += 1;
            *v = crate::sample::shuffled(std::mem::take(v), seed);
        };
        let rows2: Vec<[f64; 2]> = (0..100 * 80).map(|i| [(i % 100) as f64 * 0.01, (i / 100) as f64 * 0.01]).collect();
        let rows3: Vec<[f64; 3]> =
            (0..25 * 25 * 25).map(|i| [(i % 25) as f64, ((i / 25) % 25) as f64, (i / 625) as f64]).collect();
        let line: Vec<[f64; 2]> = (0..5000).map(|i| [i as f64 * 1e-3, 0.5]).collect();
        assert!(spatial_order(&rows2).is_none());
        assert!(spatial_order(&rows3).is_none());
        assert!(spatial_order(&line).is_none());
        let curve: Vec<[f64; 2]> = curve_order(&rows2).iter().map(|&i| rows2[i]).collect();
        assert!(spatial_order(&curve).is_none());
        // Four row-ordered blocks of 25 columns one after the other: a long step at the end of
        // every row (4 %) and between the blocks.
        let blocks: Vec<[f64; 2]> =
            (0..4).flat_map(|b| rows2.iter().filter(move |p| ((p[0] * 4.0) as usize).min(3) == b).cloned()).collect();
        assert!(spatial_order(&blocks).is_none());
        let mut perm: Vec<usize> = (0..rows2.len()).collect();
        shuffle(&mut perm);
        let shuffled: Vec<[f64; 2]> = perm.iter().map(|&i| rows2[i]).collect();
        let order = spatial_order(&shuffled).expect("a shuffled set is reordered");
        assert_eq!(order, curve_order(&shuffled));
        let mut perm3: Vec<usize> = (0..rows3.len()).collect();
        shuffle(&mut perm3);
        let shuffled3: Vec<[f64; 3]> = perm3.iter().map(|&i| rows3[i]).collect();
        assert!(spatial_order(&shuffled3).is_some());
        let mut line_perm: Vec<usize> = (0..line.len()).collect();
        shuffle(&mut line_perm);
        let line_shuffled: Vec<[f64; 2]> = line_perm.iter().map(|&i| line[i]).collect();
        assert!(spatial_order(&line_shuffled).is_some());
        // Every tenth point moved to the end, those shuffled: long steps on 10 %.
        let mut moved: Vec<usize> = (0..rows2.len()).step_by(10).collect();
        shuffle(&mut moved);
        let mut mixed_order: Vec<usize> = (0..rows2.len()).filter(|i| i % 10 != 0).collect();
        mixed_order.extend(moved);
        let mixed: Vec<[f64; 2]> = mixed_order.iter().map(|&i| rows2[i]).collect();
        assert!(spatial_order(&mixed).is_some());
    }

    /// Every path of the selection (networks of every width from above and below the pivot,
    /// the heap) against a sort, on keys with many ties (drawn from a few values) and on
    /// distinct keys, with no pivot and with pivots at a key, between keys, below and above all.
    #[test]
    fn kth_key_matches_a_sort() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut heap = Vec::new();
        for n in 1..60usize {
            for k in 1..=n {
                for ties in [true, false] {
                    let buf: Vec<(u64, u32)> = (0..n)
                        .map(|i| {
                            let d2 = if ties { (next() % 5) as f64 * 0.25 } else { (next() % 1_000_000) as f64 * 1e-3 };
                            (d2.to_bits(), i as u32)
                        })
                        .collect();
                    let mut keys: Vec<f64> = buf.iter().map(|e| f64::from_bits(e.0)).collect();
                    keys.sort_by(f64::total_cmp);
                    let want = keys[k - 1].to_bits();
                    let at = keys[(next() % n as u64) as usize];
                    let pivots = [None, Some(at), Some(at * 1.0001 + 1e-9), Some(0.0), Some(-1.0), Some(f64::MAX)];
                    for pivot in pivots {
                        let got = kth_key(&buf, k, pivot.map(f64::to_bits), &mut heap);
                        assert_eq!(got, want, "n {n} k {k} ties {ties} pivot {pivot:?}");
                    }
                }
            }
        }
    }
}
