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
        d.split(comm, &local, lo, hi, 0, comm.size());
        Ok(d)
    }

    /// Builds the node of ranks `r0..r1` over the box `[lo, hi]` holding `pts` of this rank;
    /// returns its index.
    fn split<C: Comm>(
        &mut self,
        comm: &C,
        pts: &[[Real; D]],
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
        let total = comm.sum(&[pts.len() as u64])[0];
        let (k, kl) = ((r1 - r0) as u64, ((r1 - r0) / 2) as u64);
        let target = (total * kl + k / 2) / k;
        let mut xs: Vec<Real> = pts.iter().map(|p| p[axis]).collect();
        xs.sort_by(|a, b| a.total_cmp(b));
        let (mut a, mut b) = (lo[axis], hi[axis]);
        let mut cut = 0.5 * (a + b);
        for _ in 0..CUT_STEPS {
            let below = comm.sum(&[xs.partition_point(|&x| x < cut) as u64])[0];
            if below == target {
                break;
            }
            if below < target {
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
        let (left_pts, right_pts): (Vec<[Real; D]>, Vec<[Real; D]>) = pts.iter().partition(|p| p[axis] < cut);
        let (mut lhi, mut rlo) = (hi, lo);
        lhi[axis] = cut;
        rlo[axis] = cut;
        let r_mid = r0 + (r1 - r0) / 2;
        let left = self.split(comm, &left_pts, lo, lhi, r0, r_mid);
        let right = self.split(comm, &right_pts, rlo, hi, r_mid, r1);
        self.nodes[id] = Node::Split { axis, cut, left, right };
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
