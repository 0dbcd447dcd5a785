//! The kd-tree adapter: the only file of the crate that names `kiddo`, whose API moves between
//! versions.

use kiddo::leaf_strategies::VecOfArenas;
use kiddo::{Eytzinger, SquaredEuclidean};

/// kiddo's immutable layout with leaves of 16 points: smaller leaves than kiddo's default (32)
/// suit the short radius queries of particle methods (measured: 30 % faster 2D gathers).
type ImmutableKdTree<A, const K: usize> = kiddo::kd_tree::KdTree<A, u32, Eytzinger, VecOfArenas<A, u32, K, 16>, K, 16>;

use super::NeighborSearch;
use crate::error::{Error, Result};
use crate::space::Real;

/// A kd-tree over a fixed point set (kiddo's immutable tree), built once per particle set, with
/// the points (for the callbacks).
pub struct KdTree<const D: usize> {
    tree: Option<ImmutableKdTree<Real, D>>,
    points: Vec<[Real; D]>,
}

impl<const D: usize> NeighborSearch<D> for KdTree<D> {
    fn build(points: &[[Real; D]]) -> Result<Self> {
        if points.is_empty() {
            return Ok(KdTree { tree: None, points: Vec::new() });
        }
        let tree = ImmutableKdTree::new_from_slice(points)
            .map_err(|e| Error::Io(format!("kd-tree construction failed: {e:?}")))?;
        Ok(KdTree { tree: Some(tree), points: points.to_vec() })
    }

    #[inline]
    fn for_each_within<F: FnMut(u32, &[Real; D])>(&self, center: &[Real; D], r2: Real, mut f: F) {
        if let Some(tree) = &self.tree {
            let pts = &self.points;
            tree.query(center)
                .within::<SquaredEuclidean<Real>>(r2)
                .unsorted()
                .visit(|hit| f(hit.item, &pts[hit.item as usize]));
        }
    }
}

impl<const D: usize> KdTree<D> {
    /// `(squared distance, index)` of the `k` nearest points to `center` (a point at `center`
    /// counts), ascending; fewer when the set is smaller.
    pub fn nearest(&self, center: &[Real; D], k: usize) -> Vec<(Real, u32)> {
        match (&self.tree, std::num::NonZero::new(k)) {
            (Some(tree), Some(k)) => tree
                .query(center)
                .nearest_n::<SquaredEuclidean<Real>>(k)
                .execute()
                .iter()
                .map(|h| (h.distance, h.item))
                .collect(),
            _ => Vec::new(),
        }
    }

    /// Squared distances from `center` to its `k` nearest points (a point at `center` counts),
    /// ascending; fewer when the set is smaller.
    pub fn nearest_distances(&self, center: &[Real; D], k: usize) -> Vec<Real> {
        match (&self.tree, std::num::NonZero::new(k)) {
            (Some(tree), Some(k)) => {
                tree.query(center).nearest_n::<SquaredEuclidean<Real>>(k).execute().iter().map(|h| h.distance).collect()
            }
            _ => Vec::new(),
        }
    }
}
