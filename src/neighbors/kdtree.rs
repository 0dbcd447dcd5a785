//! The kd-tree adapter: the only file of the crate that names `kiddo`, whose API moves between
//! versions.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::NeighborSearch;
use crate::error::{Error, Result};
use crate::space::Real;

/// A kd-tree over a fixed point set (kiddo's immutable tree), built once per particle set.
pub struct KdTree<const D: usize> {
    tree: Option<ImmutableKdTree<Real, D>>,
}

impl<const D: usize> NeighborSearch<D> for KdTree<D> {
    fn build(points: &[[Real; D]]) -> Result<Self> {
        if points.is_empty() {
            return Ok(KdTree { tree: None });
        }
        let tree = ImmutableKdTree::new_from_slice(points)
            .map_err(|e| Error::Io(format!("kd-tree construction failed: {e:?}")))?;
        Ok(KdTree { tree: Some(tree) })
    }

    #[inline]
    fn for_each_within<F: FnMut(u32)>(&self, center: &[Real; D], r2: Real, mut f: F) {
        if let Some(tree) = &self.tree {
            tree.query(center).within::<SquaredEuclidean<Real>>(r2).unsorted().visit(|hit| f(hit.item));
        }
    }
}

impl<const D: usize> KdTree<D> {
    /// Squared distance from `center` to its `k`-th nearest point (`k ≥ 1`), counting a point at
    /// `center` itself; `None` when the set has fewer than `k` points.
    pub fn kth_nearest_distance2(&self, center: &[Real; D], k: usize) -> Option<Real> {
        let tree = self.tree.as_ref()?;
        let k = std::num::NonZero::new(k)?;
        let hits = tree.query(center).nearest_n::<SquaredEuclidean<Real>>(k).execute();
        if hits.len() < k.get() { None } else { hits.last().map(|h| h.distance) }
    }
}
