//! A cell list (uniform binning): for quasi-uniform sets the fastest search, visiting only the
//! cells that overlap a query's bounding box.

use rayon::prelude::*;

use super::NeighborSearch;
use crate::error::{Error, Result};
use crate::space::Real;

/// The corners of the points' bounding box (the origin twice for an empty set).
fn bounding_box<const D: usize>(points: &[[Real; D]]) -> ([Real; D], [Real; D]) {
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

/// Points binned into cubic cells of one size, stored cell by cell.
pub struct CellList<const D: usize> {
    lo: [Real; D],
    hi: [Real; D],
    inv: Real,
    dims: [usize; D],
    start: Vec<u32>,
    idx: Vec<u32>,
    pts: Vec<[Real; D]>,
    /// Whether the points were given cell by cell already (`idx` is the identity).
    in_order: bool,
}

impl<const D: usize> CellList<D> {
    /// Bins `points` into cells of edge `cell` (enlarged where the bounding box would need more
    /// than about two cells per point).
    pub fn with_cell_size(points: &[[Real; D]], cell: Real) -> Result<Self> {
        if !(cell.is_finite() && cell > 0.0) {
            return Err(Error::param("cell size", format!("must be positive and finite, got {cell}")));
        }
        let (lo, hi) = bounding_box(points);
        let max_cells = (2 * points.len()).max(1) as Real;
        let mut cell = cell;
        let count = |c: Real| (0..D).map(|k| ((hi[k] - lo[k]) / c).floor() + 1.0).product::<Real>();
        while count(cell) > max_cells {
            cell *= 1.25;
        }
        let dims: [usize; D] = std::array::from_fn(|k| ((hi[k] - lo[k]) / cell).floor() as usize + 1);
        let inv = 1.0 / cell;
        let ncell: usize = dims.iter().product();
        let cell_of = |p: &[Real; D]| {
            let mut c = 0;
            for k in (0..D).rev() {
                let i = (((p[k] - lo[k]) * inv) as usize).min(dims[k] - 1);
                c = c * dims[k] + i;
            }
            c
        };
        let mut start = vec![0u32; ncell + 1];
        let cells: Vec<usize> = points.par_iter().with_min_len(4096).map(cell_of).collect();
        for &c in &cells {
            start[c + 1] += 1;
        }
        for c in 0..ncell {
            start[c + 1] += start[c];
        }
        // Points given cell by cell already (a set put in this list's order, [`super::search_order`])
        // keep their order: no scatter, and searches know a position for the index it is.
        if cells.par_windows(2).all(|w| w[0] <= w[1]) {
            let idx = (0..points.len() as u32).collect();
            return Ok(CellList { lo, hi, inv, dims, start, idx, pts: points.to_vec(), in_order: true });
        }
        let mut idx = vec![0u32; points.len()];
        let mut pts = vec![[0.0; D]; points.len()];
        // A stable counting sort, scattered in parallel: the cells are cut into blocks of about
        // equal occupancy, and each block's points (found by one pass over all cells) go into
        // its own contiguous part of the output (the serial scatter was two thirds of building
        // the list of 10⁶ points). Stable within a cell, so the same whatever the blocks.
        let blocks = if points.len() >= 1 << 15 { rayon::current_num_threads().clamp(1, 8) } else { 1 };
        let mut bounds = vec![0usize; blocks + 1];
        bounds[blocks] = ncell;
        for (b, bound) in bounds.iter_mut().enumerate().take(blocks).skip(1) {
            let want = (points.len() * b / blocks) as u32;
            *bound = start[..ncell].partition_point(|&s| s < want);
        }
        let mut parts = Vec::with_capacity(blocks);
        let (mut idx_rest, mut pts_rest) = (idx.as_mut_slice(), pts.as_mut_slice());
        for b in 0..blocks {
            let len = (start[bounds[b + 1]] - start[bounds[b]]) as usize;
            let (ih, it) = std::mem::take(&mut idx_rest).split_at_mut(len);
            let (ph, pt) = std::mem::take(&mut pts_rest).split_at_mut(len);
            parts.push((bounds[b], bounds[b + 1], ih, ph));
            (idx_rest, pts_rest) = (it, pt);
        }
        parts.into_par_iter().for_each(|(c0, c1, idx, pts)| {
            let base = start[c0];
            let mut fill: Vec<u32> = start[c0..c1].iter().map(|&s| s - base).collect();
            for (i, &c) in cells.iter().enumerate() {
                if (c0..c1).contains(&c) {
                    let slot = &mut fill[c - c0];
                    idx[*slot as usize] = i as u32;
                    pts[*slot as usize] = points[i];
                    *slot += 1;
                }
            }
        });
        Ok(CellList { lo, hi, inv, dims, start, idx, pts, in_order: false })
    }

    /// This list's cells over the points put in the order `order` (`order[i]` the point at place
    /// `i`; `points` in their given order): `order` must list the points cell by cell, as this
    /// list's own order does up to the order within a cell. The list is then in its points'
    /// order ([`CellList::in_order`]): a position is the index of the reordered point. The
    /// binning is not repeated, and the buffers are this list's (no memory is touched anew).
    pub(crate) fn into_in_order(self, order: &[usize], points: &[[Real; D]]) -> CellList<D> {
        let CellList { lo, hi, inv, dims, start, mut idx, mut pts, .. } = self;
        debug_assert_eq!(order.len(), pts.len());
        idx.par_iter_mut().with_min_len(4096).enumerate().for_each(|(i, v)| *v = i as u32);
        pts.par_iter_mut().with_min_len(4096).zip(order.par_iter()).for_each(|(q, &p)| *q = points[p]);
        CellList { lo, hi, inv, dims, start, idx, pts, in_order: true }
    }

    /// The points' indices and positions, cell by cell (the order the runs refer to).
    pub(crate) fn sorted(&self) -> (&[u32], &[[Real; D]]) {
        (&self.idx, &self.pts)
    }

    /// Where every cell's points begin in the cell-by-cell order (one entry per cell, and the
    /// end).
    pub(crate) fn starts(&self) -> &[u32] {
        &self.start
    }

    /// Whether the points were given cell by cell (the `i`-th of the cell-by-cell order is point
    /// `i`): then the search by count finds its rows in ascending order without sorting them
    /// ([`search_order`](super::search_order) puts a set so).
    pub fn in_order(&self) -> bool {
        self.in_order
    }

    /// Appends to `out` the `(start, end)` ranges of sorted positions of every line of cells
    /// (contiguous along axis 0) that overlaps the box `center ± half`.
    #[inline]
    pub(crate) fn box_runs(&self, center: &[Real; D], half: &[Real; D], out: &mut Vec<(u32, u32)>) {
        if self.pts.is_empty() {
            return;
        }
        let mut a = [0usize; D];
        let mut b = [0usize; D];
        for k in 0..D {
            let lo = (center[k] - half[k] - self.lo[k]) * self.inv;
            let hi = (center[k] + half[k] - self.lo[k]) * self.inv;
            if hi < 0.0 || lo >= self.dims[k] as Real {
                return;
            }
            a[k] = lo.max(0.0) as usize;
            b[k] = (hi as usize).min(self.dims[k] - 1);
        }
        let mut cur = a;
        loop {
            let mut c = 0;
            for k in (1..D).rev() {
                c = (c + cur[k]) * self.dims[k - 1];
            }
            let (s, e) = (self.start[c + a[0]], self.start[c + b[0] + 1]);
            if e > s {
                out.push((s, e));
            }
            let mut k = 1;
            loop {
                if k >= D {
                    return;
                }
                if cur[k] < b[k] {
                    cur[k] += 1;
                    break;
                }
                cur[k] = a[k];
                k += 1;
            }
        }
    }

    /// The cell edge length in use.
    pub fn cell_size(&self) -> Real {
        1.0 / self.inv
    }

    /// The number of points in the cells that overlap the box `center ± half` (a density
    /// estimate: no point is visited), and the volume of those cells inside the points' bounding
    /// box.
    pub fn count_in_cells(&self, center: &[Real; D], half: &[Real; D]) -> (usize, Real) {
        let mut a = [0usize; D];
        let mut b = [0usize; D];
        let cell = 1.0 / self.inv;
        let mut vol = 1.0;
        for k in 0..D {
            let lo = ((center[k] - half[k] - self.lo[k]) * self.inv).max(0.0);
            let hi = ((center[k] + half[k] - self.lo[k]) * self.inv).max(0.0);
            a[k] = (lo as usize).min(self.dims[k] - 1);
            b[k] = (hi as usize).min(self.dims[k] - 1);
            // The cells' extent along k, clipped to the bounding box (the last cell may stick out).
            let top = (self.lo[k] + (b[k] + 1) as Real * cell).min(self.hi[k]);
            let bottom = self.lo[k] + a[k] as Real * cell;
            vol *= (top - bottom).max(cell * 1e-3);
        }
        if self.pts.is_empty() {
            return (0, vol);
        }
        let mut cur = a;
        let mut total = 0usize;
        loop {
            let mut c = 0;
            for k in (1..D).rev() {
                c = (c + cur[k]) * self.dims[k - 1];
            }
            total += (self.start[c + b[0] + 1] - self.start[c + a[0]]) as usize;
            let mut k = 1;
            loop {
                if k >= D {
                    return (total, vol);
                }
                if cur[k] < b[k] {
                    cur[k] += 1;
                    break;
                }
                cur[k] = a[k];
                k += 1;
            }
        }
    }

    /// Calls `f` with every line of cells (along axis 0, contiguous in memory) that overlaps the
    /// box `center ± half`, as `(indices, positions)`.
    #[inline]
    fn visit_runs<F: FnMut(&[u32], &[[Real; D]])>(&self, center: &[Real; D], half: &[Real; D], mut f: F) {
        if self.pts.is_empty() {
            return;
        }
        let mut a = [0usize; D];
        let mut b = [0usize; D];
        for k in 0..D {
            let lo = (center[k] - half[k] - self.lo[k]) * self.inv;
            let hi = (center[k] + half[k] - self.lo[k]) * self.inv;
            if hi < 0.0 || lo >= self.dims[k] as Real {
                return;
            }
            a[k] = lo.max(0.0) as usize;
            b[k] = (hi as usize).min(self.dims[k] - 1);
        }
        let mut cur = a;
        loop {
            let mut c = 0;
            for k in (1..D).rev() {
                c = (c + cur[k]) * self.dims[k - 1];
            }
            let (s, e) = (self.start[c + a[0]] as usize, self.start[c + b[0] + 1] as usize);
            if e > s {
                f(&self.idx[s..e], &self.pts[s..e]);
            }
            let mut k = 1;
            loop {
                if k >= D {
                    return;
                }
                if cur[k] < b[k] {
                    cur[k] += 1;
                    break;
                }
                cur[k] = a[k];
                k += 1;
            }
        }
    }
}

impl<const D: usize> NeighborSearch<D> for CellList<D> {
    /// Cells of about twice the mean spacing of the points' bounding box.
    fn build(points: &[[Real; D]]) -> Result<Self> {
        let (lo, hi) = bounding_box(points);
        let vol: Real = (0..D).map(|k| (hi[k] - lo[k]).max(Real::MIN_POSITIVE)).product();
        let cell = if points.len() > 1 { 2.0 * (vol / points.len() as Real).powf(1.0 / D as Real) } else { 1.0 };
        Self::with_cell_size(points, if cell.is_finite() && cell > 0.0 { cell } else { 1.0 })
    }

    fn for_each_within<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], r2: Real, mut f: F) {
        let r = r2.sqrt();
        self.visit_runs(center, &[r; D], |idx, pts| {
            for (i, p) in idx.iter().zip(pts) {
                let d2: Real = (0..D).map(|k| (p[k] - center[k]).powi(2)).sum();
                if d2 <= r2 {
                    f(*i, p)
                }
            }
        });
    }

    fn for_each_candidate<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], half: &[Real; D], _r2: Real, mut f: F) {
        self.visit_runs(center, half, |idx, pts| {
            for (i, p) in idx.iter().zip(pts) {
                f(*i, p)
            }
        });
    }

    fn for_each_run<F: FnMut(&[u32], &[[Real; D]])>(&self, center: &[Real; D], half: &[Real; D], _r2: Real, f: F) {
        self.visit_runs(center, half, f);
    }

    fn as_cells(&self) -> Option<&CellList<D>> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::CellList;
    use crate::space::Real;

    /// The parallel scatter is a stable counting sort, whatever the number of blocks: on 40 000
    /// points (uniform, plus a dense cluster that fills a few cells), the cell-by-cell order equals
    /// the indices sorted by (cell, index), on 1 and 3 threads; the points put in that order are
    /// kept in it, and the list put in that order (`into_in_order`) is the one binned anew.
    #[test]
    fn binning_is_a_stable_sort_by_cell() {
        let mut points = crate::sample::uniform_random::<2>(32_000, [0.0; 2], [1.0; 2], 61).unwrap();
        points.extend(crate::sample::uniform_random::<2>(8_000, [0.3, 0.7], [0.31, 0.71], 62).unwrap());
        let points = crate::sample::shuffled(points, 63);
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let cl = pool.install(|| CellList::with_cell_size(&points, 0.01)).unwrap();
            let cell_of = |p: &[Real; 2]| {
                let i: [usize; 2] =
                    std::array::from_fn(|k| (((p[k] - cl.lo[k]) * cl.inv) as usize).min(cl.dims[k] - 1));
                i[1] * cl.dims[0] + i[0]
            };
            let mut expected: Vec<u32> = (0..points.len() as u32).collect();
            expected.sort_by_key(|&i| (cell_of(&points[i as usize]), i));
            let (idx, pts) = cl.sorted();
            assert_eq!(idx, expected.as_slice(), "{threads} threads");
            for (&i, p) in idx.iter().zip(pts) {
                assert_eq!(*p, points[i as usize]);
            }
            for c in 0..cl.start.len() - 1 {
                for s in cl.start[c]..cl.start[c + 1] {
                    assert_eq!(cell_of(&pts[s as usize]), c, "slot {s}");
                }
            }
            // The points given cell by cell are taken as given, in the same cells.
            assert!(!cl.in_order());
            let again = pool.install(|| CellList::with_cell_size(pts, 0.01)).unwrap();
            assert!(again.in_order());
            assert_eq!(again.sorted().0, (0..points.len() as u32).collect::<Vec<_>>().as_slice());
            assert_eq!(again.sorted().1, pts);
            assert_eq!((again.start.as_slice(), again.dims, again.inv), (cl.start.as_slice(), cl.dims, cl.inv));
            // The list put in its own order is the list binned anew over the reordered points.
            let order: Vec<usize> = idx.iter().map(|&i| i as usize).collect();
            let moved =
                pool.install(|| CellList::with_cell_size(&points, 0.01).unwrap().into_in_order(&order, &points));
            assert!(moved.in_order());
            assert_eq!(moved.sorted(), again.sorted());
            assert_eq!(
                (moved.start.as_slice(), moved.dims, moved.inv),
                (again.start.as_slice(), again.dims, again.inv)
            );
            assert_eq!((moved.lo, moved.hi), (again.lo, again.hi));
        }
    }
}
