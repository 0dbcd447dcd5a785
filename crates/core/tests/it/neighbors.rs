//! Neighbour lists equal an independent O(N²) evaluation of their definition (METHOD §3), as
//! sets, for isotropic, anisotropic, symmetric, cross-set and periodic cases; the kd-tree and the
//! brute-force search give identical lists.

use aniso_particles::neighbors::{
    AutoSearch, BruteForce, CellList, CountRule, CountedList, KdTree, NeighborSearch, Rule,
};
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

/// Supports by count by their definition (METHOD §8), brute force: for target `p` with metric
/// `m`, `ρ_k` is the `k`-th smallest `|G (x_p − x_q)|` over the sources `q ≠ p`, and the support
/// is every `q` within `(1 + δ) ρ_k`. Returns the radius and the distances of every source.
fn counted_definition<const D: usize, M: Kernel<D>>(
    x: &[[f64; D]],
    p: usize,
    m: &M,
    k: usize,
    tie: f64,
) -> (f64, Vec<f64>)
where
    Const<D>: SpaceDim<D>,
{
    let d: Vec<f64> = x
        .iter()
        .enumerate()
        .map(|(q, xq)| {
            if q == p {
                return f64::INFINITY;
            }
            m.to_reference(&Vector::<D>::from(std::array::from_fn(|j| x[p][j] - xq[j]))).norm()
        })
        .collect();
    let mut sorted = d.clone();
    let (_, rho, _) = sorted.select_nth_unstable_by(k - 1, f64::total_cmp);
    ((1.0 + tie) * *rho, d)
}

/// A counted list's rows against [`counted_definition`] (row `i` is target `targets[i]` with
/// metric `metrics[i]`): the radius to 1e-12, every source within it (1e-10 inside) in the row and
/// none beyond it (1e-10 outside), rows strictly ascending and at least `k` long.
fn check_counted<const D: usize, M: Kernel<D>>(
    what: &str,
    x: &[[f64; D]],
    targets: &[usize],
    metrics: &[M],
    c: &CountedList,
    rule: CountRule,
) where
    Const<D>: SpaceDim<D>,
{
    assert_eq!(c.list.len(), targets.len(), "{what}");
    for (i, (&p, m)) in targets.iter().zip(metrics).enumerate() {
        let (r, d) = counted_definition(x, p, m, rule.k, rule.tie);
        let row = c.list.row(i);
        assert!((c.radius[i] - r).abs() <= 1e-12 * r, "{what}, particle {p}: radius {} against {r}", c.radius[i]);
        assert!(row.windows(2).all(|w| w[0] < w[1]), "{what}, particle {p}: row not ascending");
        assert!(row.len() >= rule.k, "{what}, particle {p}: {} neighbours of {}", row.len(), rule.k);
        for &q in row {
            assert!(d[q as usize] <= r * (1.0 + 1e-10), "{what}, particle {p}: {q} at {} beyond {r}", d[q as usize]);
        }
        let inside = d.iter().filter(|&&dq| dq <= r * (1.0 - 1e-10)).count();
        let held = row.iter().filter(|&&q| d[q as usize] <= r * (1.0 - 1e-10)).count();
        assert_eq!(held, inside, "{what}, particle {p}: {held} of the {inside} sources inside the support");
    }
}

/// Supports by count equal their definition on sets nobody tuned the search for (uniform random
/// points with varying resolutions, a shuffled jittered grid with random tensors, a dense cluster
/// in sparse points, a 100:1 strip, 3D random points), searched as given, in the search's own
/// order ([`search_order`]: a cell list then finds the rows already ascending) and for a subset
/// with wider metrics (the fallback's search). The search's order is that of the particles, not
/// of their indices: a set put in it is in it ([`search_order`] of the reordered set is the
/// identity), its cell list takes it as given, and the same particles reversed are put in the
/// same sequence.
#[test]
fn counted_supports_match_their_definition_in_any_order() {
    use aniso_particles::neighbors::search_order;
    fn case<const D: usize, M: Kernel<D>>(what: &str, set: ParticleSet<D, M>, k: usize, tie: f64, cells: bool)
    where
        Const<D>: SpaceDim<D>,
    {
        let rule = CountRule { k, tie };
        let order = search_order(set.positions(), set.metrics(), k).unwrap();
        let mut seen = vec![false; set.len()];
        order.iter().for_each(|&p| seen[p] = true);
        assert!(seen.iter().all(|&s| s), "{what}: the order is no permutation");
        let sorted = set.reordered(&order).unwrap();
        let again = search_order(sorted.positions(), sorted.metrics(), k).unwrap();
        assert!(again.iter().enumerate().all(|(i, &p)| i == p), "{what}: a set in the search's order is not in it");
        // The same particles reversed: the same sequence of positions.
        let rev: Vec<usize> = (0..set.len()).rev().collect();
        let reversed = set.reordered(&rev).unwrap();
        let order_rev = search_order(reversed.positions(), reversed.metrics(), k).unwrap();
        let seq = |s: &ParticleSet<D, M>, o: &[usize]| o.iter().map(|&p| s.positions()[p]).collect::<Vec<_>>();
        assert!(seq(&set, &order) == seq(&reversed, &order_rev), "{what}: the order depends on the indices");
        for (name, s) in [("as given", &set), ("in the search's order", &sorted)] {
            let x = s.positions();
            let search = AutoSearch::for_count(x, s.metrics(), |i| x[i], k).unwrap();
            match &search {
                AutoSearch::Cells(cl) => {
                    assert!(cells, "{what}: cells where a tree was expected");
                    assert_eq!(cl.in_order(), name != "as given", "{what} {name}: the cell list's order");
                }
                AutoSearch::Tree(_) => assert!(!cells, "{what}: a tree where cells were expected"),
            }
            let all: Vec<usize> = (0..s.len()).collect();
            let c = NeighborList::by_count(s, rule, None).unwrap();
            check_counted(&format!("{what} {name}"), x, &all, s.metrics(), &c, rule);
            let ids: Vec<usize> = (0..s.len()).step_by(13).collect();
            let wide: Vec<M> = ids.iter().map(|&p| s.metrics()[p].scaled(1.5)).collect();
            let c = NeighborList::by_count_subset(&search, s, &ids, &wide, rule, None).unwrap();
            check_counted(&format!("{what} {name}, subset"), x, &ids, &wide, &c, rule);
        }
    }
    let n = 6000;
    let pts = sample::shuffled(random_points::<2>(n, 31), 32);
    case("2D uniform random, varying h", ParticleSet::new(pts, iso_metrics(n, 33)).unwrap(), 14, 0.02, true);
    let (grid, h) = sample::distorted_grid::<2>(80, 0.0, 1.0, 0.3, 34).unwrap();
    let grid = sample::shuffled(grid, 35);
    let t = sample::random_tensors::<2>(grid.len(), 1.5 * h, 5.0, 36).unwrap();
    case("2D shuffled jittered grid, random tensors", ParticleSet::new(grid, t).unwrap(), 14, 0.0, true);
    let mut clus = random_points::<2>(4000, 37);
    clus.extend(random_points::<2>(2000, 38).into_iter().map(|p| [0.3 + 0.01 * p[0], 0.6 + 0.01 * p[1]]));
    let clus = sample::shuffled(clus, 39);
    case("2D cluster", ParticleSet::with_uniform_metric(clus, Iso::new(0.01).unwrap()).unwrap(), 12, 0.02, false);
    let strip: Vec<[f64; 2]> = random_points::<2>(n, 40).into_iter().map(|p| [p[0], 0.01 * p[1]]).collect();
    case("2D 100:1 strip", ParticleSet::with_uniform_metric(strip, Iso::new(1e-3).unwrap()).unwrap(), 14, 0.02, true);
    let m3: Vec<Iso> = iso_metrics(n, 42).into_iter().map(|m| Iso::new(2.0 * m.h()).unwrap()).collect();
    case("3D uniform random", ParticleSet::new(random_points::<3>(n, 41), m3).unwrap(), 22, 0.02, true);
}
