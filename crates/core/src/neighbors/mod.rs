//! Neighbour lists for variable and anisotropic cut-offs (METHOD §3).
//!
//! A [`NeighborList`] is a CSR structure: row `p` lists the source indices of `p`'s neighbours,
//! sorted ascending. Three rules:
//!
//! - **gather** ([`NeighborList::gather`]): `q ∈ N(p)` iff `q ≠ p` and `|G_p (x_p − x_q)| < r_c`,
//!   with `p`'s own metric. This is what a DC-PSE stencil of `p` uses.
//! - **symmetric** ([`NeighborList::symmetric`]): both metrics must agree,
//!   `|G_p dx| < r_c` and `|G_q dx| < r_c`; for isotropic metrics this is
//!   `|dx| < r_c min(h_p, h_q)`. Lists are symmetric (`q ∈ N(p) ⇔ p ∈ N(q)`).
//! - **cross-set** ([`NeighborList::cross`]): target points with their own metrics queried against
//!   a source set, `|G_t (x_t − x_q)| < r_c`.
//!
//! The search is a kd-tree ([`KdTree`]) behind the [`NeighborSearch`] trait, queried with the
//! Euclidean ball of radius `r_c · extent(G_p)` (the longest semi-axis) and filtered exactly in
//! the metric. [`BruteForce`] is the test oracle. Lists are built in parallel over fixed chunks of
//! targets and concatenated in order, so the result does not depend on the thread count; a query
//! allocates nothing. Periodic boxes use the minimum image convention ([`PeriodicBox`]).

mod brute;
mod cells;
mod count;
mod kdtree;

pub use brute::BruteForce;
pub use cells::CellList;
pub use count::{CountRule, CountedList, curve_order};
pub(crate) use count::{SPATIAL_MIN, spatial_order};
pub use kdtree::KdTree;

use nalgebra::Const;
use rayon::prelude::*;

use crate::error::{Error, Result, check_len};
use crate::metric::Kernel;
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim, Vector};
use crate::spare::Spare;

/// A spatial search structure over a fixed point set. Callbacks receive a candidate's index and
/// its position (the structure's own copy, stored in its traversal order, so that a query reads
/// memory in sequence whatever the order of the points given).
pub trait NeighborSearch<const D: usize>: Sized + Sync {
    /// Builds the structure over `points`.
    fn build(points: &[[Real; D]]) -> Result<Self>;
    /// Calls `f` with the index and position of every point within squared Euclidean distance
    /// `r2` of `center` (points at exactly `r2` may or may not be reported; callers filter
    /// exactly).
    fn for_each_within<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], r2: Real, f: F);
    /// Calls `f` with (at least) every point inside both the axis-aligned box `center ± half`
    /// and the ball of squared radius `r2` around `center`; callers filter exactly. The default
    /// queries the ball; structures with cheap box queries (a cell list) use the box.
    fn for_each_candidate<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], half: &[Real; D], r2: Real, f: F) {
        let _ = half;
        self.for_each_within(center, r2, f)
    }
    /// Calls `f` with runs of candidates, `(indices, positions)` of equal length, covering (at
    /// least) the candidates of [`NeighborSearch::for_each_candidate`]: a structure that stores its
    /// points in runs (a cell list: one run per line of cells) hands them over whole, so that the
    /// caller's loop over a run is tight. The default hands over one point at a time.
    fn for_each_run<F: FnMut(&[u32], &[[Real; D]])>(&self, center: &[Real; D], half: &[Real; D], r2: Real, mut f: F) {
        self.for_each_candidate(center, half, r2, |q, x| f(&[q], std::slice::from_ref(x)))
    }
    /// The structure as a cell list, when it is one (the searches have a dedicated kernel for it).
    fn as_cells(&self) -> Option<&CellList<D>> {
        None
    }
}

/// The search a list builder picks for a query set: a [`CellList`] when the query boxes are of
/// similar size (the 10th and 90th percentiles of their half-widths within a factor of 3, the
/// quasi-uniform case), with cells of half the median half-width (measured fastest among 0.35,
/// 0.5, 0.7 and 1: 2D gathers 2–3× faster than the kd-tree; the search by count chooses its own,
/// [`AutoSearch::for_count`]), else a [`KdTree`], which adapts to resolutions that vary by orders
/// of magnitude. Both give the same lists.
pub enum AutoSearch<const D: usize> {
    /// Uniform binning.
    Cells(CellList<D>),
    /// kd-tree.
    Tree(KdTree<D>),
}

impl<const D: usize> AutoSearch<D> {
    /// The search for queries with these metrics and cut-off over `sources`.
    pub fn for_queries<M: Kernel<D>>(sources: &[[Real; D]], metrics: &[M], cutoff: Real) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let step = metrics.len().div_ceil(2048).max(1);
        let mut w: Vec<Real> = metrics
            .iter()
            .step_by(step)
            .map(|m| m.half_widths().iter().cloned().fold(0.0, Real::max) * cutoff)
            .filter(|w| w.is_finite() && *w > 0.0)
            .collect();
        if w.len() >= 8 && sources.len() >= 64 {
            w.sort_by(|a, b| a.total_cmp(b));
            let (p10, p50, p90) = (w[w.len() / 10], w[w.len() / 2], w[9 * w.len() / 10]);
            if p90 <= 3.0 * p10 {
                return Ok(AutoSearch::Cells(CellList::with_cell_size(sources, 0.5 * p50)?));
            }
        }
        Ok(AutoSearch::Tree(KdTree::build(sources)?))
    }

    /// The search for supports of `k` neighbours by count (METHOD §8) over `sources`, for
    /// queries with these metrics: the local density of a sample of the metrics' particles
    /// (from a coarse binning) gives each one's expected support box; a [`CellList`] with cells of
    /// half the median box half-width in 2D, the whole of it in 3D (fewer lines of cells per
    /// query, measured faster), when the 10th and 90th percentiles of the densities are within a
    /// factor of 4 (quasi-uniform sets, corners and gaps included), else a [`KdTree`].
    /// `at` gives the position of the `i`-th metric's particle. The sample is drawn by the
    /// particles' positions, not their indices, so that the same particles in any order get the
    /// same search (what [`search_order`] relies on).
    pub fn for_count<M: Kernel<D>>(
        sources: &[[Real; D]],
        metrics: &[M],
        at: impl Fn(usize) -> [Real; D] + Sync,
        k: usize,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        Ok(match count_cells(sources, metrics, at, k)? {
            Some(cl) => AutoSearch::Cells(cl),
            None => AutoSearch::Tree(KdTree::build(sources)?),
        })
    }
}

/// The cell list of [`AutoSearch::for_count`], `None` where it takes a kd-tree.
fn count_cells<const D: usize, M: Kernel<D>>(
    sources: &[[Real; D]],
    metrics: &[M],
    at: impl Fn(usize) -> [Real; D] + Sync,
    k: usize,
) -> Result<Option<CellList<D>>>
where
    Const<D>: SpaceDim<D>,
{
    if sources.len() < 64 || metrics.is_empty() {
        return Ok(None);
    }
    // The expected support from the mean density over the bounding box; a cell list with
    // cells of a fraction of its width; its own occupancy then tells whether the set is quasi-uniform
    // (the 10th and 90th percentiles of the local densities within a factor of 4) and whether
    // the local widths agree with the expected one (else it is rebuilt once).
    let (mut lo, mut hi) = ([Real::INFINITY; D], [Real::NEG_INFINITY; D]);
    for p in sources {
        for j in 0..D {
            lo[j] = lo[j].min(p[j]);
            hi[j] = hi[j].max(p[j]);
        }
    }
    let omega = <Const<D> as SpaceDim<D>>::UNIT_BALL_VOLUME;
    let sample = sample_by_position(metrics.len(), &at, 2048);
    let width = |m: &M, rho: Real| -> Real {
        let det = <Const<D> as SpaceDim<D>>::determinant(&m.smoothing_tensor()).abs();
        (k as Real / (omega * rho * det)).powf(1.0 / D as Real) * m.half_widths().iter().cloned().fold(0.0, Real::max)
    };
    let vol: Real = (0..D).map(|j| (hi[j] - lo[j]).max(Real::MIN_POSITIVE)).product();
    let rho_mean = sources.len() as Real / vol;
    let mut w: Vec<Real> =
        sample.iter().map(|&i| width(&metrics[i], rho_mean)).filter(|w| w.is_finite() && *w > 0.0).collect();
    if w.len() < 8 {
        return Ok(None);
    }
    w.sort_by(|a, b| a.total_cmp(b));
    let fraction = count_cell_fraction(D);
    let mut cell = fraction * w[w.len() / 2];
    for _ in 0..2 {
        let cl = CellList::with_cell_size(sources, cell)?;
        let c = cl.cell_size();
        let mut density = Vec::with_capacity(sample.len());
        let mut widths = Vec::with_capacity(sample.len());
        for &i in &sample {
            // The density of the cells within about one support width.
            let (count, v) = cl.count_in_cells(&at(i), &[c / fraction; D]);
            let rho = count as Real / v;
            let wi = width(&metrics[i], rho);
            if rho > 0.0 && wi.is_finite() && wi > 0.0 {
                density.push(rho);
                widths.push(wi);
            }
        }
        if density.len() < 8 {
            break;
        }
        density.sort_by(|a, b| a.total_cmp(b));
        widths.sort_by(|a, b| a.total_cmp(b));
        let (p10, p90) = (density[density.len() / 10], density[9 * density.len() / 10]);
        if p90 > 4.0 * p10 {
            break;
        }
        let want = fraction * widths[widths.len() / 2];
        if (want / c - 1.0).abs() <= 0.3 {
            return Ok(Some(cl));
        }
        cell = want;
    }
    Ok(None)
}

/// About `want` of the indices `0..n` (all of them when `n ≤ 2 want`), chosen by a hash of the
/// position `at(i)`: the same particles whatever their order (a sample by index, every `n/want`-th,
/// picked other particles once the set was reordered), in ascending order of index.
fn sample_by_position<const D: usize>(n: usize, at: &(impl Fn(usize) -> [Real; D] + Sync), want: usize) -> Vec<usize> {
    if n <= 2 * want {
        return (0..n).collect();
    }
    let keep = |i: usize| {
        let mut h = 0x9E37_79B9_7F4A_7C15u64;
        for x in at(i) {
            h = (h ^ x.to_bits()).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            h ^= h >> 31;
        }
        // Kept with probability want / n.
        ((u128::from(h) * n as u128) >> 64) < want as u128
    };
    (0..n).into_par_iter().with_min_len(1 << 14).filter(|&i| keep(i)).collect()
}

/// The order in which the search by count of `k` neighbours (for particles at `positions` with
/// these `metrics`, [`AutoSearch::for_count`]) visits them: the cell list's order, cell by cell
/// and by position within a cell (coordinate by coordinate; equal positions by index), for a
/// quasi-uniform set, else the Morton curve's ([`curve_order`]). `order[i]` is the particle to
/// put at place `i`. It depends on the particles, not on their order: the same points in
/// another order give the same sequence of positions.
///
/// A set reordered so ([`ParticleSet::reordered`](crate::particles::ParticleSet::reordered))
/// is in that order already when searched again (the search's cells do not depend on the
/// particles' order): its rows come out of the cells' runs in ascending order, without the
/// mapping from the cells' order and the sort of every row (the search by count of 10⁶
/// jittered-grid points, 2D gradient, order 2: 1.2–1.3× faster than on the same points in the
/// curve's order), and neighbours sit in nearby memory for the build and the apply.
/// [`DcPse::search_order`](crate::dcpse::DcPse::search_order) gives the order for the supports of
/// a set of operators. Fails on a non-finite position (naming the first) and on lengths that
/// differ.
pub fn search_order<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    k: usize,
) -> Result<Vec<usize>>
where
    Const<D>: SpaceDim<D>,
{
    Ok(search_order_in(positions, metrics, k, false)?.0)
}

/// [`search_order`] with the search's cell list over the points put in that order (`None` where
/// the search takes a kd-tree, and the order is the curve's): the list the search by count of
/// the reordered set would build, from the buffers of the one that found the order. A caller that
/// reorders its set and searches it then
/// ([`DcPse::values_searched_with`](crate::dcpse::DcPse::values_searched_with)) saves the
/// search the binning of the reordered set (`aniso-particles derive`, 10⁶ 2D points: 25–40 ms).
pub fn search_order_with_cells<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    k: usize,
) -> Result<(Vec<usize>, Option<CellList<D>>)>
where
    Const<D>: SpaceDim<D>,
{
    search_order_in(positions, metrics, k, true)
}

/// [`search_order`], and with `keep` its cell list put in that order.
pub(crate) fn search_order_in<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    metrics: &[M],
    k: usize,
    keep: bool,
) -> Result<(Vec<usize>, Option<CellList<D>>)>
where
    Const<D>: SpaceDim<D>,
{
    check_len("metrics (one per position)", positions.len(), metrics.len())?;
    check_positions("position", positions)?;
    let Some(cl) = count_cells(positions, metrics, |i| positions[i], k)? else {
        return Ok((curve_order(positions), None));
    };
    let starts = cl.starts();
    let mut order: Vec<usize> = cl.sorted().0.par_iter().map(|&i| i as usize).collect();
    // Within a cell by position (ties by index): the order is then that of the particles, not of
    // their indices (computations on it give the same bits for the particles in any order).
    let ncell = starts.len() - 1;
    let block = ncell.div_ceil(64).max(1);
    let mut parts = Vec::with_capacity(64);
    let mut rest = order.as_mut_slice();
    for c0 in (0..ncell).step_by(block) {
        let c1 = (c0 + block).min(ncell);
        let (head, tail) = std::mem::take(&mut rest).split_at_mut((starts[c1] - starts[c0]) as usize);
        parts.push((c0, c1, head));
        rest = tail;
    }
    let by_position = |&a: &usize, &b: &usize| count::position_order(&positions[a], &positions[b]).then(a.cmp(&b));
    parts.into_par_iter().for_each(|(c0, c1, part)| {
        let base = starts[c0];
        for c in c0..c1 {
            let cell = &mut part[(starts[c] - base) as usize..(starts[c + 1] - base) as usize];
            if cell.len() > 1 {
                cell.sort_unstable_by(by_position);
            }
        }
    });
    let cells = keep.then(|| cl.into_in_order(&order, positions));
    Ok((order, cells))
}

/// Every coordinate of `points` finite, else the first point with one that is not (as `what`).
fn check_positions<const D: usize>(what: &str, points: &[[Real; D]]) -> Result<()> {
    for (i, p) in points.iter().enumerate() {
        if let Some(v) = p.iter().find(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: what.into(), index: i, value: *v });
        }
    }
    Ok(())
}

/// The cell width of the count search's cell list as a fraction of the expected support box's
/// half-width. A query visits every line of cells its box meets, `(2/f + 1)^(D−1)` lines of about
/// `(2/f + 1)·f` box half-widths each: halving the cells shrinks the candidates scanned, but in
/// 3D multiplies the lines (25 against 9), each with the overhead of a run. Measured on the search
/// by count alone (order-2 supports, 2 threads, 4 alternations of the two fractions): 3D jittered
/// grid of 3·10⁵ points 1.03–1.31× faster with whole-width cells, 3D uniform random 1.07–1.18×;
/// in 2D (10⁶ points: grid, random tensors, uniform random) 0.92–1.17×, no gain, so 2D keeps half.
/// Which cells there are does not change a support (the search is exact whatever the cells).
fn count_cell_fraction(dim: usize) -> Real {
    if dim >= 3 { 1.0 } else { 0.5 }
}

impl<const D: usize> NeighborSearch<D> for AutoSearch<D> {
    fn build(points: &[[Real; D]]) -> Result<Self> {
        Ok(AutoSearch::Tree(KdTree::build(points)?))
    }
    #[inline]
    fn for_each_within<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], r2: Real, f: F) {
        match self {
            AutoSearch::Cells(c) => c.for_each_within(center, r2, f),
            AutoSearch::Tree(t) => t.for_each_within(center, r2, f),
        }
    }
    #[inline]
    fn for_each_candidate<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], half: &[Real; D], r2: Real, f: F) {
        match self {
            AutoSearch::Cells(c) => c.for_each_candidate(center, half, r2, f),
            AutoSearch::Tree(t) => t.for_each_candidate(center, half, r2, f),
        }
    }
    fn for_each_run<F: FnMut(&[u32], &[[Real; D]])>(&self, center: &[Real; D], half: &[Real; D], r2: Real, f: F) {
        match self {
            AutoSearch::Cells(c) => c.for_each_run(center, half, r2, f),
            AutoSearch::Tree(t) => t.for_each_run(center, half, r2, f),
        }
    }
    fn as_cells(&self) -> Option<&CellList<D>> {
        match self {
            AutoSearch::Cells(c) => Some(c),
            AutoSearch::Tree(_) => None,
        }
    }
}

/// An axis-aligned box `[lo, hi)` with periodicity per axis (minimum image convention).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeriodicBox<const D: usize> {
    lo: [Real; D],
    hi: [Real; D],
    periodic: [bool; D],
}

impl<const D: usize> PeriodicBox<D> {
    /// A box periodic along the axes where `periodic[k]` is true.
    pub fn new(lo: [Real; D], hi: [Real; D], periodic: [bool; D]) -> Result<Self> {
        for k in 0..D {
            if !(lo[k].is_finite() && hi[k].is_finite() && hi[k] > lo[k]) {
                return Err(Error::param("box", format!("axis {k}: need finite lo < hi, got [{}, {})", lo[k], hi[k])));
            }
        }
        Ok(PeriodicBox { lo, hi, periodic })
    }
    /// A box periodic along every axis.
    pub fn fully_periodic(lo: [Real; D], hi: [Real; D]) -> Result<Self> {
        Self::new(lo, hi, [true; D])
    }
    /// Lower corner.
    pub fn lo(&self) -> [Real; D] {
        self.lo
    }
    /// Upper corner.
    pub fn hi(&self) -> [Real; D] {
        self.hi
    }
    /// Periodicity per axis.
    pub fn periodic(&self) -> [bool; D] {
        self.periodic
    }
    /// The minimum image of a displacement.
    #[inline(always)]
    pub fn min_image(&self, mut dx: [Real; D]) -> [Real; D] {
        for k in 0..D {
            if self.periodic[k] {
                let l = self.hi[k] - self.lo[k];
                dx[k] -= l * (dx[k] / l).round();
            }
        }
        dx
    }
    /// Wraps a point into the box along periodic axes.
    pub fn wrap(&self, mut x: [Real; D]) -> [Real; D] {
        for k in 0..D {
            if self.periodic[k] {
                let l = self.hi[k] - self.lo[k];
                x[k] = self.lo[k] + (x[k] - self.lo[k]).rem_euclid(l);
                if x[k] >= self.hi[k] {
                    x[k] = self.lo[k];
                }
            }
        }
        x
    }
    /// A point brought into the box: wrapped along periodic axes, clamped onto the walls along
    /// the others.
    pub fn confine(&self, x: [Real; D]) -> [Real; D] {
        let x = self.wrap(x);
        std::array::from_fn(|k| if self.periodic[k] { x[k] } else { x[k].clamp(self.lo[k], self.hi[k]) })
    }
    fn check_inside(&self, points: &[[Real; D]], what: &str) -> Result<()> {
        for (i, p) in points.iter().enumerate() {
            for k in 0..D {
                if self.periodic[k] && !(p[k] >= self.lo[k] && p[k] < self.hi[k]) {
                    return Err(Error::param(
                        "positions",
                        format!(
                            "{what} {i} has coordinate {} = {} outside the periodic box [{}, {})",
                            k, p[k], self.lo[k], self.hi[k]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Which pairs a list keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    /// `|G_p dx| < r_c` with the target's metric.
    Gather,
    /// `|G_p dx| < r_c` and `|G_q dx| < r_c` (within one set).
    Symmetric,
}

/// Neighbour lists in compressed sparse row form.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NeighborList {
    offsets: Vec<usize>,
    indices: Vec<u32>,
    n_sources: usize,
}

/// Minimum, mean and maximum number of neighbours per row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SupportStats {
    /// Fewest neighbours of any row (0 for an empty list).
    pub min: usize,
    /// Mean neighbours per row.
    pub mean: Real,
    /// Most neighbours of any row.
    pub max: usize,
}

const CHUNK: usize = 256;

impl NeighborList {
    /// The offsets and the indices, for [`Spare::keep`](crate::spare::Spare::keep).
    pub(crate) fn into_parts(self) -> (Vec<usize>, Vec<u32>) {
        (self.offsets, self.indices)
    }
}

impl NeighborList {
    /// Gather lists within one set, with each particle's own metric ([`AutoSearch`]).
    pub fn gather<const D: usize, M: Kernel<D>>(
        set: &ParticleSet<D, M>,
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        Self::within_set_auto(set, cutoff, periodic, Rule::Gather)
    }

    /// Symmetric lists within one set (both metrics must accept the pair), [`AutoSearch`].
    pub fn symmetric<const D: usize, M: Kernel<D>>(
        set: &ParticleSet<D, M>,
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        Self::within_set_auto(set, cutoff, periodic, Rule::Symmetric)
    }

    fn within_set_auto<const D: usize, M: Kernel<D>>(
        set: &ParticleSet<D, M>,
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
        rule: Rule,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let search = AutoSearch::for_queries(set.positions(), set.metrics(), cutoff)?;
        Self::within_set(&search, set, cutoff, periodic, rule)
    }

    /// Cross-set lists: for every target point (with its own metric) the source particles inside
    /// its ellipsoid ([`AutoSearch`] over the sources).
    pub fn cross<const D: usize, M: Kernel<D>>(
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let search = AutoSearch::for_queries(sources, target_metrics, cutoff)?;
        Self::cross_with(&search, targets, target_metrics, sources, cutoff, periodic)
    }

    /// Within-set lists with a given search structure (for example [`BruteForce`]).
    pub fn within_set<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
        search: &S,
        set: &ParticleSet<D, M>,
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
        rule: Rule,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let sym = (rule == Rule::Symmetric).then_some(set.metrics());
        build(search, set.positions(), set.positions(), set.metrics(), sym, cutoff, periodic, SelfIndex::Identity)
    }

    /// Cross-set lists with a given search structure built over `sources`.
    pub fn cross_with<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
        search: &S,
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("target metrics (one per target)", targets.len(), target_metrics.len())?;
        check_positions("target position", targets)?;
        build(search, targets, sources, target_metrics, None, cutoff, periodic, SelfIndex::None)
    }

    /// Gather rows, within `set`, for the particles `ids` only, each with the metric given in
    /// `metrics` (one per id) instead of its own: what a support-widening fallback needs.
    /// Returns one sorted row per id.
    pub fn gather_subset<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
        search: &S,
        set: &ParticleSet<D, M>,
        ids: &[usize],
        metrics: &[M],
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Vec<Vec<u32>>>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("subset metrics (one per id)", ids.len(), metrics.len())?;
        if let Some(&p) = ids.iter().find(|&&p| p >= set.len()) {
            return Err(Error::param("ids", format!("particle {p} of {}", set.len())));
        }
        let targets: Vec<[Real; D]> = ids.iter().map(|&p| set.positions()[p]).collect();
        let l = build(search, &targets, set.positions(), metrics, None, cutoff, periodic, SelfIndex::Ids(ids))?;
        Ok((0..l.len()).map(|i| l.row(i).to_vec()).collect())
    }

    /// Supports by count within one set (METHOD §8): for every particle the `rule.k` nearest
    /// others in its own metric, and near-ties within `rule.tie`, with the radius of every
    /// support ([`AutoSearch::for_count`]).
    pub fn by_count<const D: usize, M: Kernel<D>>(
        set: &ParticleSet<D, M>,
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        Self::by_count_in(set, rule, periodic, None, &mut Spare::default())
    }

    /// [`NeighborList::by_count`] with its large arrays drawn from `spare`. With `along`, the rows
    /// come in the order it visits the particles (row `i` is particle `along[i]`), for a build
    /// along the same order; an error may then name another particle than `by_count`'s (the
    /// first the order reached): a caller reports the error of `by_count` instead.
    pub(crate) fn by_count_in<const D: usize, M: Kernel<D>>(
        set: &ParticleSet<D, M>,
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
        along: Option<&[usize]>,
        spare: &mut Spare,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        let search = AutoSearch::for_count(set.positions(), set.metrics(), |i| set.positions()[i], rule.k)?;
        match along {
            None => Self::within(&search, set, rule, periodic, spare),
            Some(order) => {
                count::build_counted_along(&search, set.positions(), set.metrics(), rule, periodic, order, spare)
            }
        }
    }

    /// Supports by count within one set, given to `sink` a wave of rows at a time with the first
    /// row's particle ([`count::counted_waves`]); the set is searched in its given order, through
    /// `cells` where given (a cell list over the set's positions in their order), else through the
    /// structure [`AutoSearch::for_count`] builds.
    pub(crate) fn by_count_waves<const D: usize, M: Kernel<D>>(
        set: &ParticleSet<D, M>,
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
        cells: Option<CellList<D>>,
        sink: impl FnMut(usize, &count::Wave<'_>) -> Result<()>,
    ) -> Result<()>
    where
        Const<D>: SpaceDim<D>,
    {
        let (p, m) = (set.positions(), set.metrics());
        let search = match cells {
            Some(cl) => AutoSearch::Cells(cl),
            None => AutoSearch::for_count(p, m, |i| p[i], rule.k)?,
        };
        let q = count::Query {
            search: &search,
            targets: p,
            metrics: m,
            sources: p,
            rule,
            periodic,
            self_index: SelfIndex::Identity,
        };
        count::counted_waves(&q, None, sink)
    }

    /// Supports by count within one set with a given search structure over its positions.
    pub fn by_count_with<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
        search: &S,
        set: &ParticleSet<D, M>,
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        Self::within(search, set, rule, periodic, &mut Spare::default())
    }

    /// Supports by count of every particle of `set` among the others, through `search`.
    fn within<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
        search: &S,
        set: &ParticleSet<D, M>,
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
        spare: &mut Spare,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        let p = set.positions();
        count::build_counted(search, p, set.metrics(), p, rule, periodic, SelfIndex::Identity, spare)
    }

    /// Supports by count for the particles `ids` of `set` only, each with the metric given in
    /// `metrics` (one per id): what a fallback that grows the count of some particles needs.
    pub fn by_count_subset<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
        search: &S,
        set: &ParticleSet<D, M>,
        ids: &[usize],
        metrics: &[M],
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("subset metrics (one per id)", ids.len(), metrics.len())?;
        if let Some(&p) = ids.iter().find(|&&p| p >= set.len()) {
            return Err(Error::param("ids", format!("particle {p} of {}", set.len())));
        }
        let targets: Vec<[Real; D]> = ids.iter().map(|&p| set.positions()[p]).collect();
        count::build_counted(
            search,
            &targets,
            metrics,
            set.positions(),
            rule,
            periodic,
            SelfIndex::Ids(ids),
            &mut Spare::default(),
        )
        .map_err(|e| e.renumber(ids))
    }

    /// Cross-set supports by count: for every target (with its own metric) the `rule.k` nearest
    /// sources in that metric, and near-ties ([`AutoSearch::for_count`] over the sources).
    pub fn cross_by_count<const D: usize, M: Kernel<D>>(
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        rule: CountRule,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("target metrics (one per target)", targets.len(), target_metrics.len())?;
        check_positions("target position", targets)?;
        check_positions("source position", sources)?;
        let search = AutoSearch::for_count(sources, target_metrics, |i| targets[i], rule.k)?;
        count::build_counted(
            &search,
            targets,
            target_metrics,
            sources,
            rule,
            periodic,
            SelfIndex::None,
            &mut Spare::default(),
        )
    }

    /// The same list with the rows `ids[i]` replaced by `rows[i]` (each sorted here).
    pub fn with_rows_replaced(&self, ids: &[usize], rows: &[Vec<u32>]) -> Result<Self> {
        self.with_rows_replaced_in(ids, rows, &mut Spare::default())
    }

    /// [`NeighborList::with_rows_replaced`] with its arrays drawn from `spare`.
    pub(crate) fn with_rows_replaced_in(&self, ids: &[usize], rows: &[Vec<u32>], spare: &mut Spare) -> Result<Self> {
        check_len("replacement rows", ids.len(), rows.len())?;
        let mut replace: Vec<Option<usize>> = vec![None; self.len()];
        for (i, &p) in ids.iter().enumerate() {
            if p >= self.len() {
                return Err(Error::param("ids", format!("row {p} of {}", self.len())));
            }
            if let Some(&q) = rows[i].iter().find(|&&q| q as usize >= self.n_sources) {
                return Err(Error::param("rows", format!("row {p} names source {q} of {}", self.n_sources)));
            }
            replace[p] = Some(i);
        }
        let extra: usize = rows.iter().map(|r| r.len()).sum();
        let mut offsets = spare.usize_room(self.offsets.len());
        let mut indices = spare.u32_room(self.indices.len() + extra);
        offsets.push(0);
        for p in 0..self.len() {
            match replace[p] {
                Some(i) => {
                    let start = indices.len();
                    indices.extend_from_slice(&rows[i]);
                    indices[start..].sort_unstable();
                }
                None => indices.extend_from_slice(self.row(p)),
            }
            offsets.push(indices.len());
        }
        Ok(NeighborList { offsets, indices, n_sources: self.n_sources })
    }

    /// Assembles a list from rows (each row's indices are sorted here). For tests and adapters.
    pub fn from_rows(rows: &[Vec<u32>], n_sources: usize) -> Result<Self> {
        let mut offsets = Vec::with_capacity(rows.len() + 1);
        let mut indices = Vec::new();
        offsets.push(0);
        for (p, r) in rows.iter().enumerate() {
            let mut r = r.clone();
            r.sort_unstable();
            if let Some(&q) = r.iter().find(|&&q| q as usize >= n_sources) {
                return Err(Error::param("rows", format!("row {p} names source {q} of {n_sources}")));
            }
            indices.extend_from_slice(&r);
            offsets.push(indices.len());
        }
        Ok(NeighborList { offsets, indices, n_sources })
    }

    /// The list whose row `r` is row `src[r]` of this one; every array of `values` (one entry
    /// per entry of this list, e.g. stencil weights) follows its rows. In parallel over fixed
    /// chunks of rows, so the result does not depend on the thread count.
    pub(crate) fn rows_from(&self, src: &[u32], values: &[&[Real]], spare: &mut Spare) -> (Self, Vec<Vec<Real>>) {
        const ROWS: usize = 2048;
        let n = src.len();
        let mut offsets = spare.usize_room(n + 1);
        offsets.push(0);
        let mut at = 0;
        for &s in src {
            at += self.offsets[s as usize + 1] - self.offsets[s as usize];
            offsets.push(at);
        }
        let mut indices = spare.u32s(at);
        let mut vals: Vec<Vec<Real>> = values.iter().map(|_| spare.reals(at)).collect();
        // One disjoint slice of every output per chunk of rows.
        type Part<'a> = (usize, &'a mut [u32], Vec<&'a mut [Real]>);
        let mut parts: Vec<Part<'_>> = Vec::with_capacity(n.div_ceil(ROWS));
        {
            let mut i_rest = indices.as_mut_slice();
            let mut v_rest: Vec<&mut [Real]> = vals.iter_mut().map(|v| v.as_mut_slice()).collect();
            for c in 0..n.div_ceil(ROWS) {
                let (lo, hi) = (c * ROWS, ((c + 1) * ROWS).min(n));
                let len = offsets[hi] - offsets[lo];
                let (head, tail) = std::mem::take(&mut i_rest).split_at_mut(len);
                i_rest = tail;
                let mut vs = Vec::with_capacity(v_rest.len());
                for r in v_rest.iter_mut() {
                    let (h, t) = std::mem::take(r).split_at_mut(len);
                    vs.push(h);
                    *r = t;
                }
                parts.push((lo, head, vs));
            }
        }
        parts.into_par_iter().for_each(|(lo, idx, mut vs)| {
            let mut e = 0;
            for &s in &src[lo..(lo + ROWS).min(n)] {
                let (a, b) = (self.offsets[s as usize], self.offsets[s as usize + 1]);
                idx[e..e + b - a].copy_from_slice(&self.indices[a..b]);
                for (out, v) in vs.iter_mut().zip(values) {
                    out[e..e + b - a].copy_from_slice(&v[a..b]);
                }
                e += b - a;
            }
        });
        (NeighborList { offsets, indices, n_sources: self.n_sources }, vals)
    }

    /// Rows `lo..hi` of this list (the same sources), in buffers from `spare`.
    pub(crate) fn rows_range(&self, lo: usize, hi: usize, spare: &mut Spare) -> Self {
        let (a, b) = (self.offsets[lo], self.offsets[hi]);
        let mut offsets = spare.usize_room(hi - lo + 1);
        offsets.extend(self.offsets[lo..=hi].iter().map(|&o| o - a));
        let mut indices = spare.u32_room(b - a);
        indices.extend_from_slice(&self.indices[a..b]);
        NeighborList { offsets, indices, n_sources: self.n_sources }
    }

    /// The list whose row `i` is row `order[i]` of this one (in parallel, [`Self::rows_from`]).
    pub(crate) fn rows_in(&self, order: &[usize], spare: &mut Spare) -> Self {
        let src: Vec<u32> = order.iter().map(|&p| p as u32).collect();
        self.rows_from(&src, &[], spare).0
    }

    /// Number of rows (targets).
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }
    /// `true` when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Number of source points the indices refer to.
    pub fn n_sources(&self) -> usize {
        self.n_sources
    }
    /// The neighbours of row `p`, sorted ascending.
    #[inline(always)]
    pub fn row(&self, p: usize) -> &[u32] {
        &self.indices[self.offsets[p]..self.offsets[p + 1]]
    }
    /// Row offsets (length `len() + 1`).
    pub fn offsets(&self) -> &[usize] {
        &self.offsets
    }
    /// All column indices, row after row.
    pub fn indices(&self) -> &[u32] {
        &self.indices
    }
    /// Total number of stored pairs.
    pub fn nnz(&self) -> usize {
        self.indices.len()
    }
    /// Number of neighbours of every row.
    pub fn support_sizes(&self) -> impl Iterator<Item = usize> + '_ {
        self.offsets.windows(2).map(|w| w[1] - w[0])
    }
    /// Minimum, mean and maximum row length.
    pub fn support_stats(&self) -> SupportStats {
        let n = self.len();
        if n == 0 {
            return SupportStats { min: 0, mean: 0.0, max: 0 };
        }
        let (mut min, mut max) = (usize::MAX, 0);
        for s in self.support_sizes() {
            min = min.min(s);
            max = max.max(s);
        }
        SupportStats { min, mean: self.nnz() as Real / n as Real, max }
    }
    /// The transposed list: row `q` lists every `p` with `q` in row `p` (square lists and cross
    /// lists alike; the result has `n_sources` rows).
    pub fn transpose(&self) -> Self {
        let mut counts = vec![0usize; self.n_sources + 1];
        for &q in &self.indices {
            counts[q as usize + 1] += 1;
        }
        for i in 0..self.n_sources {
            counts[i + 1] += counts[i];
        }
        let offsets = counts.clone();
        let mut fill = counts;
        let mut indices = vec![0u32; self.indices.len()];
        // Rows are visited in increasing p, so every transposed row comes out sorted.
        for p in 0..self.len() {
            for &q in self.row(p) {
                indices[fill[q as usize]] = p as u32;
                fill[q as usize] += 1;
            }
        }
        NeighborList { offsets, indices, n_sources: self.len() }
    }

    /// Row-wise union with another list of the same shape (rows stay sorted, no repeats).
    pub fn union(&self, other: &Self) -> Result<Self> {
        check_len("rows of the lists to unite", self.len(), other.len())?;
        check_len("sources of the lists to unite", self.n_sources, other.n_sources)?;
        let mut offsets = Vec::with_capacity(self.len() + 1);
        let mut indices = Vec::with_capacity(self.nnz() + other.nnz());
        offsets.push(0);
        for p in 0..self.len() {
            let (a, b) = (self.row(p), other.row(p));
            let (mut i, mut j) = (0, 0);
            while i < a.len() && j < b.len() {
                let (x, y) = (a[i], b[j]);
                indices.push(x.min(y));
                i += usize::from(x <= y);
                j += usize::from(y <= x);
            }
            indices.extend_from_slice(&a[i..]);
            indices.extend_from_slice(&b[j..]);
            offsets.push(indices.len());
        }
        Ok(NeighborList { offsets, indices, n_sources: self.n_sources })
    }

    /// The pair list of a within-set gather list: `q ∈ U(p)` iff `q ∈ N(p)` or `p ∈ N(q)`
    /// (either metric accepts the pair). Symmetric by construction; what a pair energy whose terms
    /// use each particle's own metric needs to evaluate every gradient locally.
    pub fn symmetrized(&self) -> Result<Self> {
        self.union(&self.transpose())
    }

    /// `true` when the list is square and `q ∈ N(p) ⇔ p ∈ N(q)`.
    pub fn is_symmetric(&self) -> bool {
        if self.len() != self.n_sources {
            return false;
        }
        (0..self.len()).all(|p| self.row(p).iter().all(|&q| self.row(q as usize).binary_search(&(p as u32)).is_ok()))
    }
    /// Heap bytes held by the list.
    pub fn bytes(&self) -> usize {
        self.offsets.len() * std::mem::size_of::<usize>() + self.indices.len() * std::mem::size_of::<u32>()
    }
}

/// Which source index, if any, is the target itself (and so not its own neighbour).
#[derive(Clone, Copy)]
enum SelfIndex<'a> {
    None,
    Identity,
    Ids(&'a [usize]),
}

fn build<const D: usize, M: Kernel<D>, S: NeighborSearch<D>>(
    search: &S,
    targets: &[[Real; D]],
    sources: &[[Real; D]],
    metrics: &[M],
    symmetric: Option<&[M]>,
    cutoff: Real,
    periodic: Option<&PeriodicBox<D>>,
    self_index: SelfIndex<'_>,
) -> Result<NeighborList>
where
    Const<D>: SpaceDim<D>,
{
    if !(cutoff.is_finite() && cutoff > 0.0) {
        return Err(Error::param("cutoff", format!("must be positive and finite, got {cutoff}")));
    }
    if sources.len() > u32::MAX as usize {
        return Err(Error::param("sources", format!("{} points exceed the u32 index range", sources.len())));
    }
    if let Some(b) = periodic {
        b.check_inside(targets, "target")?;
        b.check_inside(sources, "source")?;
        for (p, m) in metrics.iter().enumerate() {
            let r = cutoff * m.extent();
            for k in 0..D {
                if b.periodic[k] && 2.0 * r >= b.hi[k] - b.lo[k] {
                    return Err(Error::param(
                        "cutoff",
                        format!(
                            "particle {p}: search radius {r} is not below half the periodic length {} of axis {k}",
                            b.hi[k] - b.lo[k]
                        ),
                    ));
                }
            }
        }
    }
    let rc2 = cutoff * cutoff;
    let n = targets.len();
    let chunks: Vec<(Vec<usize>, Vec<u32>)> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            let range = c * CHUNK..((c + 1) * CHUNK).min(n);
            let mut counts = Vec::with_capacity(range.len());
            let mut idx: Vec<u32> = Vec::with_capacity(range.len() * 32);
            for p in range {
                let start = idx.len();
                let xp = targets[p];
                let mp = &metrics[p];
                // The query box: the ellipsoid's bounding box, or for the kd-tree the ball of
                // radius r_c · (longest axis) (METHOD §3), whichever the search supports.
                let r = cutoff * mp.extent() * (1.0 + 1e-12);
                let half: [Real; D] = {
                    let hw = mp.half_widths();
                    std::array::from_fn(|k| (cutoff * hw[k] * (1.0 + 1e-12)).min(r))
                };
                let mut visit = |center: &[Real; D]| {
                    search.for_each_candidate(center, &half, r * r, |q, xq| {
                        match self_index {
                            SelfIndex::Identity if q as usize == p => return,
                            SelfIndex::Ids(ids) if q as usize == ids[p] => return,
                            _ => {}
                        }
                        // Displacement from this image of x_p; the box test keeps each pair to
                        // the one image whose box holds it (half-widths are below L/2).
                        let dx: [Real; D] = std::array::from_fn(|k| center[k] - xq[k]);
                        if (0..D).any(|k| dx[k].abs() > half[k]) {
                            return;
                        }
                        let dxv = Vector::<D>::from(dx);
                        if mp.to_reference(&dxv).norm_squared() >= rc2 {
                            return;
                        }
                        if let Some(sm) = symmetric
                            && sm[q as usize].to_reference(&dxv).norm_squared() >= rc2
                        {
                            return;
                        }
                        idx.push(q);
                    })
                };
                match periodic {
                    None => visit(&xp),
                    Some(b) => for_each_image(b, &xp, &half, &mut visit),
                }
                idx[start..].sort_unstable();
                counts.push(idx.len() - start);
            }
            (counts, idx)
        })
        .collect();
    let mut offsets = Vec::with_capacity(n + 1);
    offsets.push(0);
    let mut indices = Vec::with_capacity(chunks.iter().map(|c| c.1.len()).sum());
    for (counts, idx) in chunks {
        for c in counts {
            offsets.push(offsets.last().unwrap() + c);
        }
        indices.extend_from_slice(&idx);
    }
    Ok(NeighborList { offsets, indices, n_sources: sources.len() })
}

/// Calls `f` with every periodic image of `x` whose ball of radius `r` reaches into the box.
fn for_each_image<const D: usize, F: FnMut(&[Real; D])>(
    b: &PeriodicBox<D>,
    x: &[Real; D],
    half: &[Real; D],
    f: &mut F,
) {
    // Shifts per axis: 0 always; ±L where the ball crosses the opposite face.
    let mut shifts = [[0.0; 3]; D];
    let mut counts = [1usize; D];
    for k in 0..D {
        if b.periodic[k] {
            let l = b.hi[k] - b.lo[k];
            if x[k] - half[k] < b.lo[k] {
                shifts[k][counts[k]] = l;
                counts[k] += 1;
            }
            if x[k] + half[k] >= b.hi[k] {
                shifts[k][counts[k]] = -l;
                counts[k] += 1;
            }
        }
    }
    let total: usize = counts.iter().product();
    for code in 0..total {
        let mut rem = code;
        let mut c = *x;
        for k in 0..D {
            c[k] += shifts[k][rem % counts[k]];
            rem /= counts[k];
        }
        f(&c);
    }
}

/// The local particle spacing: the mean distance of every point to its `2D` nearest other points
/// (exactly `h` on a Cartesian lattice of spacing `h`). Fails for sets of fewer than `2D + 1`
/// points.
pub fn local_spacing<const D: usize>(points: &[[Real; D]]) -> Result<Vec<Real>> {
    let k = 2 * D;
    if points.len() <= k {
        return Err(Error::param(
            "points",
            format!("need more than {k} points to estimate a spacing, got {}", points.len()),
        ));
    }
    let tree = KdTree::build(points)?;
    points
        .par_iter()
        .enumerate()
        .map(|(p, x)| {
            let d = tree.nearest(x, k + 1);
            // The point itself is among the hits at distance 0 (with any duplicate of it).
            let h = d.iter().map(|h| h.0.sqrt()).sum::<Real>() / k as Real;
            if h > 0.0 {
                Ok(h)
            } else {
                let other = d.iter().map(|h| h.1 as usize).find(|&q| q != p).unwrap_or(p);
                Err(Error::DuplicateParticles { first: p.min(other), second: p.max(other) })
            }
        })
        .collect()
}
