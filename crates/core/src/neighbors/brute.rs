//! Brute-force search: the O(N²) oracle the kd-tree lists are tested against.

use super::NeighborSearch;
use crate::error::Result;
use crate::space::Real;

/// Checks every point; for tests and tiny sets.
pub struct BruteForce<const D: usize> {
    points: Vec<[Real; D]>,
}

impl<const D: usize> NeighborSearch<D> for BruteForce<D> {
    fn build(points: &[[Real; D]]) -> Result<Self> {
        Ok(BruteForce { points: points.to_vec() })
    }

    fn for_each_within<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], r2: Real, mut f: F) {
        for (i, p) in self.points.iter().enumerate() {
            let d2: Real = (0..D).map(|k| (p[k] - center[k]).powi(2)).sum();
            if d2 <= r2 {
                f(i as u32, p);
            }
        }
    }
}
