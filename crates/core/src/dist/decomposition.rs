//! The split of the domain into one box per rank: recursive coordinate bisection balanced by
//! particle count.

use super::comm::Comm;
use crate::error::{Error, Result};
use crate::neighbors::PeriodicBox;
use crate::space::Real;

/// One sub-domain per rank, by recursive coordinate bisection (RCB): a box of `K` ranks is cut
/// across its longest side so that the `⌊K/2⌋` ranks on the low side get `⌊K/2⌋/K` of its
/// particles, and each half is cut again. The cut is found by bisection on its coordinate, each
/// step one global count, so no rank ever holds more than its own particles; it is exact (the
/// counts match to the particle) unless particles share the cut's coordinate. The result is the
/// same on every rank and does not depend on how the particles were spread over the ranks
/// before.
#[derive(Clone, Debug, PartialEq)]
pub struct Decomposition<const D: usize> {
    lo: [Real; D],
    hi: [Real; D],
    periodic: Option<PeriodicBox<D>>,
    nodes: Vec<Node>,
    boxes: Vec<([Real; D], [Real; D])>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Node {
    Leaf(usize),
    Split { axis: usize, cut: Real, left: usize, right: usize },
}

/// Bisection steps of one cut at most (each halves the interval; 64 reach the spacing of f64).
const CUT_STEPS: usize = 64;

impl<const D: usize> Decomposition<D> {
    /// The decomposition of the particles that the ranks hold together (`positions`: this rank's
    /// share, any share) into `comm.size()` boxes. The domain is the periodic box where one is
    /// given, else the particles' bounding box. Fails (on every rank) on a non-finite position,
    /// naming it by its index in this rank's share.
    pub fn balanced<C: Comm>(comm: &C, positions: &[[Real; D]], periodic: Option<&PeriodicBox<D>>) -> Result<Self> {
        Self::build(comm, positions, None, periodic)
    }

    /// The decomposition balanced by weight instead of count: every rank's box holds about
    /// `1/K` of the total weight (`weights`: one per particle of this rank's share, finite and
    /// non-negative), each cut found by bisection on its coordinate to the spacing of `f64`, the
    /// sums taken in rank order (the same on every rank). What a self-organization balances on
    /// before it creates its particles: each old particle weighted by the new particles its
    /// target resolution asks for. Fails (on every rank) on a bad weight or a length mismatch.
    pub fn balanced_weighted<C: Comm>(
        comm: &C,
        positions: &[[Real; D]],
        weights: &[Real],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self> {
        comm.agree(crate::error::check_len("weights (one per particle)", positions.len(), weights.len()).and_then(
            |_| match weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
                Some(i) => Err(Error::NonFinite { what: "weight (finite, ≥ 0)".into(), index: i, value: weights[i] }),
                None => Ok(()),
            },
        ))?;
        Self::build(comm, positions, Some(weights), periodic)
    }

    fn build<C: Comm>(
        comm: &C,
        positions: &[[Real; D]],
        weights: Option<&[Real]>,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Self> {
        let bad = positions.iter().enumerate().find_map(|(i, p)| p.iter().find(|v| !v.is_finite()).map(|v| (i, *v)));
        comm.agree(match bad {
            Some((i, v)) => Err(Error::NonFinite { what: "position".into(), index: i, value: v }),
            None => Ok(()),
        })?;
        let (lo, hi) = match periodic {
            Some(b) => (b.lo(), b.hi()),
            None => {
                let mut ext = vec![Real::NEG_INFINITY; 2 * D];
                for p in positions {
                    for k in 0..D {
                        ext[k] = ext[k].max(-p[k]);
                        ext[D + k] = ext[D + k].max(p[k]);
                    }
                }
                let ext = comm.max(&ext);
                if ext[0] == Real::NEG_INFINITY {
                    return Err(Error::param("positions", "no particle on any rank"));
                }
                (std::array::from_fn(|k| -ext[k]), std::array::from_fn(|k| ext[D + k]))
            }
        };
        let mut d = Decomposition { lo, hi, periodic: periodic.copied(), nodes: Vec::new(), boxes: Vec::new() };
        d.boxes = vec![(lo, hi); comm.size()];
        let local: Vec<[Real; D]> = positions.iter().map(|p| d.wrapped(*p)).collect();
        d.split(comm, &local, weights, lo, hi, 0, comm.size());
        Ok(d)
    }

    /// Builds the node of ranks `r0..r1` over the box `[lo, hi]` holding `pts` of this rank
    /// (with their `weights`, or counted); returns its index.
    #[allow(clippy::too_many_arguments)]
    fn split<C: Comm>(
        &mut self,
        comm: &C,
        pts: &[[Real; D]],
        weights: Option<&[Real]>,
        lo: [Real; D],
        hi: [Real; D],
        r0: usize,
        r1: usize,
    ) -> usize {
        let id = self.nodes.len();
        if r1 - r0 == 1 {
            self.nodes.push(Node::Leaf(r0));
            self.boxes[r0] = (lo, hi);
            return id;
        }
        self.nodes.push(Node::Leaf(r0));
        let axis = (0..D).fold(0, |a, k| if hi[k] - lo[k] > hi[a] - lo[a] { k } else { a });
        let (k, kl) = ((r1 - r0) as u64, ((r1 - r0) / 2) as u64);
        let mut order: Vec<usize> = (0..pts.len()).collect();
        order.sort_by(|&a, &b| pts[a][axis].total_cmp(&pts[b][axis]));
        let xs: Vec<Real> = order.iter().map(|&i| pts[i][axis]).collect();
        // The measure below a cut: a count (exact, in integers), or the weights' sum, over the
        // ranks in rank order.
        let prefix: Option<Vec<Real>> = weights.map(|w| {
            let mut acc = 0.0;
            std::iter::once(0.0)
                .chain(order.iter().map(|&i| {
                    acc += w[i];
                    acc
                }))
                .collect()
        });
        let below = |cut: Real| -> (u64, Real) {
            let j = xs.partition_point(|&x| x < cut);
            match &prefix {
                None => (comm.sum(&[j as u64])[0], 0.0),
                Some(p) => (0, comm.all_gather_real(p[j]).iter().sum()),
            }
        };
        let total = match &prefix {
            None => (comm.sum(&[pts.len() as u64])[0], 0.0),
            Some(p) => (0, comm.all_gather_real(p[p.len() - 1]).iter().sum::<Real>()),
        };
        let target = ((total.0 * kl + k / 2) / k, total.1 * kl as Real / k as Real);
        let (mut a, mut b) = (lo[axis], hi[axis]);
        let mut cut = 0.5 * (a + b);
        for _ in 0..CUT_STEPS {
            let (n, w) = below(cut);
            if prefix.is_none() && n == target.0 {
                break;
            }
            if (prefix.is_none() && n < target.0) || (prefix.is_some() && w < target.1) {
                a = cut;
            } else {
                b = cut;
            }
            let next = 0.5 * (a + b);
            if next == cut {
                break;
            }
            cut = next;
        }
        let mut left = (Vec::new(), Vec::new());
        let mut right = (Vec::new(), Vec::new());
        for (i, p) in pts.iter().enumerate() {
            let side = if p[axis] < cut { &mut left } else { &mut right };
            side.0.push(*p);
            if let Some(w) = weights {
                side.1.push(w[i]);
            }
        }
        let (mut lhi, mut rlo) = (hi, lo);
        lhi[axis] = cut;
        rlo[axis] = cut;
        let r_mid = r0 + (r1 - r0) / 2;
        let lw = weights.map(|_| left.1.as_slice());
        let rw = weights.map(|_| right.1.as_slice());
        let l = self.split(comm, &left.0, lw, lo, lhi, r0, r_mid);
        let r = self.split(comm, &right.0, rw, rlo, hi, r_mid, r1);
        self.nodes[id] = Node::Split { axis, cut, left: l, right: r };
        id
    }

    fn wrapped(&self, x: [Real; D]) -> [Real; D] {
        match &self.periodic {
            Some(b) => b.wrap(x),
            None => x,
        }
    }

    /// Number of ranks.
    pub fn ranks(&self) -> usize {
        self.boxes.len()
    }
    /// The domain: the periodic box, or the particles' bounding box.
    pub fn domain(&self) -> ([Real; D], [Real; D]) {
        (self.lo, self.hi)
    }
    /// The periodic box, if the domain is one.
    pub fn periodic(&self) -> Option<&PeriodicBox<D>> {
        self.periodic.as_ref()
    }
    /// The box `[lo, hi]` of every rank.
    pub fn boxes(&self) -> &[([Real; D], [Real; D])] {
        &self.boxes
    }
    /// The rank whose box holds `x` (wrapped into a periodic box first; a point outside a
    /// non-periodic domain goes to the nearest box across the cuts).
    pub fn owner(&self, x: &[Real; D]) -> usize {
        let x = self.wrapped(*x);
        let mut n = 0;
        loop {
            match self.nodes[n] {
                Node::Leaf(r) => return r,
                Node::Split { axis, cut, left, right } => n = if x[axis] < cut { left } else { right },
            }
        }
    }
    /// The Euclidean distance from `x` to the box of `rank` (0 inside it), through the periodic
    /// images where the domain is periodic.
    pub fn distance_to(&self, rank: usize, x: &[Real; D]) -> Real {
        let (lo, hi) = self.boxes[rank];
        let gap = |v: Real, k: usize| (lo[k] - v).max(v - hi[k]).max(0.0);
        let mut d2 = 0.0;
        for k in 0..D {
            let mut g = gap(x[k], k);
            if let Some(b) = &self.periodic
                && b.periodic()[k]
            {
                let l = b.hi()[k] - b.lo()[k];
                g = g.min(gap(x[k] - l, k)).min(gap(x[k] + l, k));
            }
            d2 += g * g;
        }
        d2.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::super::comm::{Solo, threads};
    use super::*;
    use crate::sample;

    #[test]
    fn balanced_by_count_whatever_the_share() {
        // Clustered points: a dense blob in a sparse square.
        let mut pts = sample::uniform_random::<2>(3000, [0.0; 2], [1.0; 2], 3).unwrap();
        pts.extend(sample::uniform_random::<2>(3000, [0.1, 0.6], [0.3, 0.9], 4).unwrap());
        for k in [2, 3, 5] {
            // Each rank holds an arbitrary share (every k-th point).
            let ds = threads(k, |c| {
                let mine: Vec<[Real; 2]> = pts.iter().skip(c.rank()).step_by(c.size()).copied().collect();
                Decomposition::balanced(c, &mine, None).unwrap()
            });
            assert!(ds.windows(2).all(|w| w[0] == w[1]), "the same decomposition on every rank");
            // The same decomposition when rank 0 holds everything.
            let from_one = threads(k, |c| {
                let mine = if c.rank() == 0 { pts.clone() } else { Vec::new() };
                Decomposition::balanced(c, &mine, None).unwrap()
            });
            assert_eq!(from_one[0], ds[0]);
            let d = &ds[0];
            let mut count = vec![0usize; k];
            for p in &pts {
                let r = d.owner(p);
                count[r] += 1;
                assert_eq!(d.distance_to(r, p), 0.0);
            }
            let ideal = pts.len() as f64 / k as f64;
            for c in &count {
                assert!((*c as f64 - ideal).abs() <= 1.0 + 1e-9 * ideal, "{k} ranks: counts {count:?}");
            }
        }
        let one = Decomposition::balanced(&Solo, &pts, None).unwrap();
        assert!(pts.iter().all(|p| one.owner(p) == 0));
    }

    #[test]
    fn balanced_by_weight() {
        // Uniform points, the weight 9 on the left fifth: each of K boxes holds 1/K of the weight
        // (to a particle's weight), the same on every rank whatever the share.
        let pts = sample::uniform_random::<2>(4000, [0.0; 2], [1.0; 2], 5).unwrap();
        let w = |p: &[Real; 2]| if p[0] < 0.2 { 9.0 } else { 1.0 };
        let total: Real = pts.iter().map(w).sum();
        for k in [2, 3, 4] {
            let ds = threads(k, |c| {
                let mine: Vec<[Real; 2]> = pts.iter().skip(c.rank()).step_by(c.size()).copied().collect();
                let wm: Vec<Real> = mine.iter().map(w).collect();
                Decomposition::balanced_weighted(c, &mine, &wm, None).unwrap()
            });
            assert!(ds.windows(2).all(|x| x[0] == x[1]), "the same decomposition on every rank");
            let mut sums = vec![0.0; k];
            for p in &pts {
                sums[ds[0].owner(p)] += w(p);
            }
            for s in &sums {
                assert!((s - total / k as Real).abs() <= 9.0 * (k as Real), "{k} ranks: weights {sums:?}");
            }
        }
        // A bad weight fails on every rank.
        let r = threads(2, |c| {
            let mine = vec![[0.5; 2]; 3];
            let wm = if c.rank() == 1 { vec![1.0, Real::NAN, 1.0] } else { vec![1.0; 3] };
            Decomposition::balanced_weighted(c, &mine, &wm, None).is_err()
        });
        assert!(r.iter().all(|&e| e));
    }

    #[test]
    fn periodic_distance_goes_through_the_images() {
        let b = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
        let pts = sample::uniform_random::<2>(1000, [0.0; 2], [1.0; 2], 9).unwrap();
        let ds = threads(2, |c| Decomposition::balanced(c, &pts, Some(&b)).unwrap());
        let d = &ds[0];
        // Two boxes split across one axis: a point at the far face of one is at distance
        // 0.01 from the other through the periodic image.
        let (lo0, hi0) = d.boxes()[0];
        let axis = (0..2).find(|&k| hi0[k] < 1.0).unwrap();
        let mut x = [0.5; 2];
        x[axis] = 0.995;
        assert_eq!(d.owner(&x), 1);
        assert!((d.distance_to(0, &x) - 0.005).abs() < 1e-12, "{}", d.distance_to(0, &x));
        assert_eq!(lo0[axis], 0.0);
    }
}
