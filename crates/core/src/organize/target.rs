//! The target metric as a function of position (METHOD §6.5): what the monitor asked for at the
//! old particles, carried to any point.
//!
//! At a point `x`, the target metric is the mean of the old particles' target metrics
//! `D_q⁻ᵀD_q⁻¹`, weighted by `exp(−|T_q⁻¹(x − x_q)|²)` over the old particles whose own ellipse
//! `T_q` (the *window*: the old set's smoothing tensor, the resolution of the data), scaled by
//! `r*`, holds `x`; SPD by construction. A point in no old particle's reach takes the nearest old
//! particle's metric. It is a fixed function of position: it depends neither on the new
//! particles nor on their current metrics.
//!
//! Both users read this one function: the fill places its particles in it
//! ([`metric_fill`](super::fill::metric_fill)), and every outer iteration of the organizer
//! interpolates it at the new positions ([`interpolate_metric`](super::driver::interpolate_metric)).
//! They used to differ (the fill averaged the 8 nearest old particles weighted in the nearest
//! one's *target* ellipse, which on a coarse old set is a piecewise-constant metric): on the ridge
//! with the Hessian monitor at Dmax 0.014 the fill placed 19 147 particles for a target the
//! organizer then grew to 41 217, 150 insertions per outer iteration over 88 iterations.
//!
//! Which old particles hold `x` is answered by kd-trees over the old positions, one per class of
//! window reach (reaches within a factor of two of each other), each queried within its class's
//! largest reach and filtered in the windows exactly (`|T_q⁻¹ dx| < r*`), so that a graded old set
//! does not query every class at its largest reach.

use nalgebra::Const;

use crate::error::{Error, Result, check_len};
use crate::metric::Kernel;
use crate::neighbors::{KdTree, NeighborSearch, PeriodicBox};
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// The old particles of one class of window reach.
struct Class<const D: usize> {
    /// The largest reach `r* · extent(T_q)` in the class.
    reach: Real,
    /// The old particles of the class (indices into the sources), in the tree's numbering.
    ids: Vec<u32>,
    tree: KdTree<D>,
}

/// The target metric of a self-organization as a function of position (see the module docs).
pub struct TargetMetric<'a, const D: usize, M, W> {
    sources: &'a [[Real; D]],
    windows: &'a [W],
    metrics: &'a [M],
    r_star: Real,
    periodic: Option<&'a PeriodicBox<D>>,
    classes: Vec<Class<D>>,
    all: KdTree<D>,
}

impl<'a, const D: usize, M: Kernel<D>, W: Kernel<D>> TargetMetric<'a, D, M, W>
where
    Const<D>: SpaceDim<D>,
{
    /// The target metric given by `metrics` at the old particles `sources`, each weighting within
    /// its window `windows[q]` scaled by `r_star`; `periodic` for minimum-image distances.
    pub fn new(
        sources: &'a [[Real; D]],
        windows: &'a [W],
        metrics: &'a [M],
        r_star: Real,
        periodic: Option<&'a PeriodicBox<D>>,
    ) -> Result<Self> {
        check_len("metric interpolation windows", sources.len(), windows.len())?;
        check_len("metric interpolation sources", sources.len(), metrics.len())?;
        if sources.is_empty() {
            return Err(Error::param("sources", "no old particles to interpolate the metric from"));
        }
        if !(r_star > 0.0 && r_star.is_finite()) {
            return Err(Error::param("r_star", format!("must be positive and finite, got {r_star}")));
        }
        let reach: Vec<Real> = windows.iter().map(|w| r_star * w.extent()).collect();
        if let Some(q) = reach.iter().position(|r| !(*r > 0.0 && r.is_finite())) {
            return Err(Error::metric(Some(q), "window with a non-positive or non-finite extent"));
        }
        let smallest = reach.iter().copied().fold(Real::INFINITY, Real::min);
        let mut by_class: Vec<Vec<u32>> = Vec::new();
        for (q, r) in reach.iter().enumerate() {
            let c = (r / smallest).log2().floor().max(0.0) as usize;
            if by_class.len() <= c {
                by_class.resize(c + 1, Vec::new());
            }
            by_class[c].push(q as u32);
        }
        let classes = by_class
            .into_iter()
            .filter(|ids| !ids.is_empty())
            .map(|ids| {
                let pts: Vec<[Real; D]> = ids.iter().map(|&q| sources[q as usize]).collect();
                let reach = ids.iter().map(|&q| reach[q as usize]).fold(0.0, Real::max);
                Ok(Class { reach, tree: KdTree::build(&pts)?, ids })
            })
            .collect::<Result<_>>()?;
        Ok(TargetMetric { sources, windows, metrics, r_star, periodic, classes, all: KdTree::build(sources)? })
    }

    /// The old particles.
    pub fn sources(&self) -> &'a [[Real; D]] {
        self.sources
    }

    /// The target metric at `x` (inside the box; wrapped along periodic axes).
    pub fn at(&self, x: &[Real; D]) -> Result<M> {
        let mut holders: Vec<u32> = Vec::new();
        for class in &self.classes {
            for_each_image(x, class.reach, self.periodic, |im| {
                class.tree.for_each_within(im, class.reach * class.reach, |i, _| holders.push(class.ids[i as usize]));
            });
        }
        // One order whatever the classes and images: the sum is the same on every path.
        holders.sort_unstable();
        holders.dedup();
        let r2 = self.r_star * self.r_star;
        let mut acc = Matrix::<D>::zeros();
        let mut wsum = 0.0;
        for &q in &holders {
            let q = q as usize;
            let mut dx: [Real; D] = std::array::from_fn(|k| x[k] - self.sources[q][k]);
            if let Some(b) = self.periodic {
                dx = b.min_image(dx);
            }
            let z2 = self.windows[q].to_reference(&Vector::<D>::from(dx)).norm_squared();
            if z2 < r2 {
                let w = (-z2).exp();
                acc += self.metrics[q].metric() * w;
                wsum += w;
            }
        }
        if wsum > 0.0 {
            return M::from_metric(&(acc / wsum));
        }
        let mut best = (Real::INFINITY, 0usize);
        for_each_image(x, Real::INFINITY, self.periodic, |im| {
            if let Some(&(d2, q)) = self.all.nearest(im, 1).first()
                && (d2 < best.0 || (d2 == best.0 && (q as usize) < best.1))
            {
                best = (d2, q as usize);
            }
        });
        Ok(self.metrics[best.1])
    }

    /// The target metric at every point of `targets` (in parallel; the same as [`Self::at`] at
    /// each, whatever the thread count).
    pub fn at_all(&self, targets: &[[Real; D]]) -> Result<Vec<M>>
    where
        M: Send,
        W: Sync,
        M: Sync,
    {
        use rayon::prelude::*;
        targets.par_iter().enumerate().map(|(p, x)| self.at(x).map_err(|e| e.at_particle(p))).collect()
    }
}

/// Calls `f` with `x` and, along periodic axes, its images shifted by one period towards the
/// faces within `reach` of `x` (every image within `reach` of a point of the box); without a
/// periodic box, with `x` alone.
pub(crate) fn for_each_image<const D: usize, F: FnMut(&[Real; D])>(
    x: &[Real; D],
    reach: Real,
    periodic: Option<&PeriodicBox<D>>,
    mut f: F,
) {
    let Some(b) = periodic else {
        f(x);
        return;
    };
    let (lo, hi, axes) = (b.lo(), b.hi(), b.periodic());
    // Per axis: no shift, and a shift of ± one period when x is within reach of a face.
    let shifts: [[Real; 3]; D] = std::array::from_fn(|k| {
        let l = hi[k] - lo[k];
        if !axes[k] {
            return [0.0, Real::NAN, Real::NAN];
        }
        let up = if x[k] - lo[k] < reach { l } else { Real::NAN };
        let down = if hi[k] - x[k] < reach { -l } else { Real::NAN };
        [0.0, up, down]
    });
    let mut choice = [0usize; D];
    loop {
        if (0..D).all(|k| !shifts[k][choice[k]].is_nan()) {
            let im: [Real; D] = std::array::from_fn(|k| x[k] + shifts[k][choice[k]]);
            f(&im);
        }
        // Next combination of shifts.
        let mut k = 0;
        loop {
            if k == D {
                return;
            }
            choice[k] += 1;
            if choice[k] < 3 {
                break;
            }
            choice[k] = 0;
            k += 1;
        }
    }
}
