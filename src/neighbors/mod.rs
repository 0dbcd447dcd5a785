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
mod kdtree;

pub use brute::BruteForce;
pub use kdtree::KdTree;

use nalgebra::Const;
use rayon::prelude::*;

use crate::error::{Error, Result, check_len};
use crate::metric::LocalMetric;
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim, Vector};

/// A spatial search structure over a fixed point set.
pub trait NeighborSearch<const D: usize>: Sized + Sync {
    /// Builds the structure over `points`.
    fn build(points: &[[Real; D]]) -> Result<Self>;
    /// Calls `f` with the index of every point within squared Euclidean distance `r2` of
    /// `center` (points at exactly `r2` may or may not be reported; callers filter exactly).
    fn for_each_within<F: FnMut(u32)>(&self, center: &[Real; D], r2: Real, f: F);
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
    /// Gather lists within one set, with each particle's own metric, using a kd-tree.
    pub fn gather<const D: usize, M: LocalMetric<D>>(
        set: &ParticleSet<D, M>,
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let tree = KdTree::build(set.positions())?;
        Self::within_set(&tree, set, cutoff, periodic, Rule::Gather)
    }

    /// Symmetric lists within one set (both metrics must accept the pair), using a kd-tree.
    pub fn symmetric<const D: usize, M: LocalMetric<D>>(
        set: &ParticleSet<D, M>,
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let tree = KdTree::build(set.positions())?;
        Self::within_set(&tree, set, cutoff, periodic, Rule::Symmetric)
    }

    /// Cross-set lists: for every target point (with its own metric) the source particles inside
    /// its ellipsoid, using a kd-tree over the sources.
    pub fn cross<const D: usize, M: LocalMetric<D>>(
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        cutoff: Real,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let tree = KdTree::build(sources)?;
        Self::cross_with(&tree, targets, target_metrics, sources, cutoff, periodic)
    }

    /// Within-set lists with a given search structure (for example [`BruteForce`]).
    pub fn within_set<const D: usize, M: LocalMetric<D>, S: NeighborSearch<D>>(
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
        build(search, set.positions(), set.positions(), set.metrics(), sym, cutoff, periodic, true)
    }

    /// Cross-set lists with a given search structure built over `sources`.
    pub fn cross_with<const D: usize, M: LocalMetric<D>, S: NeighborSearch<D>>(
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
        for (i, p) in targets.iter().enumerate() {
            if let Some(v) = p.iter().find(|v| !v.is_finite()) {
                return Err(Error::NonFinite { what: "target position".into(), index: i, value: *v });
            }
        }
        build(search, targets, sources, target_metrics, None, cutoff, periodic, false)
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

fn build<const D: usize, M: LocalMetric<D>, S: NeighborSearch<D>>(
    search: &S,
    targets: &[[Real; D]],
    sources: &[[Real; D]],
    metrics: &[M],
    symmetric: Option<&[M]>,
    cutoff: Real,
    periodic: Option<&PeriodicBox<D>>,
    exclude_self: bool,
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
                let r = cutoff * mp.extent();
                let mut visit = |center: &[Real; D]| {
                    search.for_each_within(center, r * r * (1.0 + 1e-12), |q| {
                        if exclude_self && q as usize == p {
                            return;
                        }
                        let xq = &sources[q as usize];
                        let mut dx: [Real; D] = std::array::from_fn(|k| xp[k] - xq[k]);
                        if let Some(b) = periodic {
                            dx = b.min_image(dx);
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
                    Some(b) => for_each_image(b, &xp, r, &mut visit),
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
fn for_each_image<const D: usize, F: FnMut(&[Real; D])>(b: &PeriodicBox<D>, x: &[Real; D], r: Real, f: &mut F) {
    // Shifts per axis: 0 always; ±L where the ball crosses the opposite face.
    let mut shifts = [[0.0; 3]; D];
    let mut counts = [1usize; D];
    for k in 0..D {
        if b.periodic[k] {
            let l = b.hi[k] - b.lo[k];
            if x[k] - r < b.lo[k] {
                shifts[k][counts[k]] = l;
                counts[k] += 1;
            }
            if x[k] + r >= b.hi[k] {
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
            let d = tree.nearest_distances(x, k + 1);
            // The first hit is the point itself (or a duplicate at distance 0).
            let h = d.iter().skip(1).map(|d2| d2.sqrt()).sum::<Real>() / k as Real;
            if h > 0.0 { Ok(h) } else { Err(Error::DuplicateParticles { first: p, second: p }) }
        })
        .collect()
}
