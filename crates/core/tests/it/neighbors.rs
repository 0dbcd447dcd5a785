//! Neighbour lists equal an independent O(N²) evaluation of their definition (METHOD §3), as
//! sets, for isotropic, anisotropic, symmetric, cross-set and periodic cases; the kd-tree and the
//! brute-force search give identical lists.

use aniso_particles::neighbors::{AutoSearch, BruteForce, CellList, KdTree, NeighborSearch, Rule};
use aniso_particles::prelude::*;
use nalgebra::Const;
use rand::Rng;

fn definition<const D: usize, M: Kernel<D>>(
    targets: &[[f64; D]],
    tm: &[M],
    sources: &[[f64; D]],
    sm: Option<&[M]>,
    rc: f64,
    periodic: Option<&PeriodicBox<D>>,
    exclude_self: bool,
) -> Vec<Vec<u32>>
where
    Const<D>: SpaceDim<D>,
{
    targets
        .iter()
        .enumerate()
        .map(|(p, xp)| {
            (0..sources.len())
                .filter(|&q| {
                    if exclude_self && q == p {
                        return false;
                    }
                    let mut dx: [f64; D] = std::array::from_fn(|k| xp[k] - sources[q][k]);
                    if let Some(b) = periodic {
                        dx = b.min_image(dx);
                    }
                    let v = Vector::<D>::from(dx);
                    tm[p].to_reference(&v).norm() < rc && sm.is_none_or(|s| s[q].to_reference(&v).norm() < rc)
                })
                .map(|q| q as u32)
                .collect()
        })
        .collect()
}

fn random_points<const D: usize>(n: usize, seed: u64) -> Vec<[f64; D]> {
    let mut r = crate::common::rng(seed);
    (0..n).map(|_| std::array::from_fn(|_| r.random::<f64>())).collect()
}

fn iso_metrics(n: usize, seed: u64) -> Vec<Iso> {
    let mut r = crate::common::rng(seed);
    (0..n).map(|_| Iso::new(r.random_range(0.02..0.08)).unwrap()).collect()
}

fn check_all<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, rc: f64, periodic: Option<&PeriodicBox<D>>)
where
    Const<D>: SpaceDim<D>,
{
    let kd = KdTree::build(set.positions()).unwrap();
    let bf = BruteForce::build(set.positions()).unwrap();
    // Cell lists with cells far smaller and far larger than the queries, and the default.
    let cells: Vec<CellList<D>> = [0.003, 0.05, 0.7]
        .iter()
        .map(|&s| CellList::with_cell_size(set.positions(), s).unwrap())
        .chain(std::iter::once(CellList::build(set.positions()).unwrap()))
        .collect();
    for rule in [Rule::Gather, Rule::Symmetric] {
        let sm = (rule == Rule::Symmetric).then_some(set.metrics());
        let expect = NeighborList::from_rows(
            &definition(set.positions(), set.metrics(), set.positions(), sm, rc, periodic, true),
            set.len(),
        )
        .unwrap();
        let a = NeighborList::within_set(&kd, set, rc, periodic, rule).unwrap();
        let b = NeighborList::within_set(&bf, set, rc, periodic, rule).unwrap();
        assert_eq!(a, expect, "{rule:?} kd-tree list differs from the definition");
        assert_eq!(b, expect, "{rule:?} brute-force list differs from the definition");
        for c in &cells {
            let l = NeighborList::within_set(c, set, rc, periodic, rule).unwrap();
            assert_eq!(l, expect, "{rule:?} cell list (cell {}) differs from the definition", c.cell_size());
        }
        assert!(a.nnz() > 3 * set.len(), "lists too sparse to test anything: {}", a.nnz());
        if rule == Rule::Symmetric {
            assert!(a.is_symmetric());
        }
    }
    let g = NeighborList::gather(set, rc, periodic).unwrap();
    let s = NeighborList::symmetric(set, rc, periodic).unwrap();
    assert_eq!(g, NeighborList::within_set(&kd, set, rc, periodic, Rule::Gather).unwrap());
    assert!(s.is_symmetric() && s.nnz() <= g.nnz());
}

#[test]
fn isotropic_variable_cutoff_2d_and_3d() {
    let set = ParticleSet::new(random_points::<2>(1500, 1), iso_metrics(1500, 2)).unwrap();
    check_all(&set, 1.0, None);
    let set = ParticleSet::new(
        random_points::<3>(2000, 3),
        iso_metrics(2000, 4).into_iter().map(|m| Iso::new(m.h() * 2.5).unwrap()).collect(),
    )
    .unwrap();
    check_all(&set, 1.0, None);
}

#[test]
fn anisotropic_2d_and_3d() {
    let t2 = sample::random_tensors::<2>(1500, 0.04, 10.0, 5).unwrap();
    check_all(&ParticleSet::new(random_points::<2>(1500, 6), t2).unwrap(), 1.2, None);
    let t3 = sample::random_tensors::<3>(2000, 0.1, 10.0, 7).unwrap();
    check_all(&ParticleSet::new(random_points::<3>(2000, 8), t3).unwrap(), 1.0, None);
}

#[test]
fn periodic_boxes() {
    let b2 = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let t2 = sample::random_tensors::<2>(1500, 0.04, 8.0, 9).unwrap();
    check_all(&ParticleSet::new(random_points::<2>(1500, 10), t2).unwrap(), 1.2, Some(&b2));
    // Periodic along x only, in 3D, isotropic.
    let b3 = PeriodicBox::new([0.0; 3], [1.0; 3], [true, false, false]).unwrap();
    let set = ParticleSet::new(
        random_points::<3>(2000, 11),
        iso_metrics(2000, 12).into_iter().map(|m| Iso::new(m.h() * 2.5).unwrap()).collect(),
    )
    .unwrap();
    check_all(&set, 1.0, Some(&b3));
    // Pairs across the seam exist.
    let l = NeighborList::gather(&set, 1.0, Some(&b3)).unwrap();
    let seam = (0..set.len())
        .any(|p| l.row(p).iter().any(|&q| (set.positions()[p][0] - set.positions()[q as usize][0]).abs() > 0.5));
    assert!(seam, "no pair across the periodic seam");
}

#[test]
fn cross_set_lists() {
    let src = random_points::<2>(2000, 13);
    let tgt = random_points::<2>(700, 14);
    let tm = sample::random_tensors::<2>(700, 0.03, 6.0, 15).unwrap();
    let expect = NeighborList::from_rows(&definition(&tgt, &tm, &src, None, 1.5, None, false), src.len()).unwrap();
    let a = NeighborList::cross(&tgt, &tm, &src, 1.5, None).unwrap();
    let b = NeighborList::cross_with(&BruteForce::build(&src).unwrap(), &tgt, &tm, &src, 1.5, None).unwrap();
    assert_eq!(a, expect);
    assert_eq!(b, expect);
    assert_eq!(a.len(), 700);
    assert_eq!(a.n_sources(), 2000);
    let pb = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let expect = NeighborList::from_rows(&definition(&tgt, &tm, &src, None, 1.5, Some(&pb), false), src.len()).unwrap();
    assert_eq!(NeighborList::cross(&tgt, &tm, &src, 1.5, Some(&pb)).unwrap(), expect);
}

#[test]
fn periodic_radius_must_fit_the_box() {
    let b = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let set = ParticleSet::with_uniform_metric(random_points::<2>(50, 16), Iso::new(0.3).unwrap()).unwrap();
    assert!(matches!(NeighborList::gather(&set, 2.0, Some(&b)), Err(Error::InvalidParameter { .. })));
    let outside = ParticleSet::with_uniform_metric(vec![[0.5, 0.5], [1.5, 0.2]], Iso::new(0.1).unwrap()).unwrap();
    assert!(matches!(NeighborList::gather(&outside, 1.0, Some(&b)), Err(Error::InvalidParameter { .. })));
}

/// Resolutions spanning a factor of 40: the automatic choice is the kd-tree, and it is exact.
#[test]
fn strongly_varying_resolution_uses_the_tree() {
    let pts = random_points::<2>(3000, 17);
    let mut r = crate::common::rng(18);
    let metrics: Vec<Iso> = (0..3000).map(|_| Iso::new(0.005 * 40f64.powf(r.random::<f64>())).unwrap()).collect();
    let set = ParticleSet::new(pts, metrics).unwrap();
    assert!(matches!(AutoSearch::for_queries(set.positions(), set.metrics(), 1.0).unwrap(), AutoSearch::Tree(_)));
    check_all(&set, 1.0, None);
    let uniform = ParticleSet::with_uniform_metric(random_points::<2>(3000, 19), Iso::new(0.03).unwrap()).unwrap();
    assert!(matches!(
        AutoSearch::for_queries(uniform.positions(), uniform.metrics(), 1.0).unwrap(),
        AutoSearch::Cells(_)
    ));
}
