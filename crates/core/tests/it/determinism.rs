//! Results are bitwise identical with 1 and 2 rayon threads: neighbour lists, stencil weights,
//! diagnostics and applied derivatives.

use aniso_particles::neighbors::CellList;
use aniso_particles::prelude::*;

fn run(threads: usize) -> (Vec<u32>, Vec<u64>, Vec<u64>, Vec<u64>) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let (pts, h) = sample::distorted_grid::<3>(22, 0.0, 1.0, 0.3, 21).unwrap();
        let t = sample::random_tensors::<3>(pts.len(), 1.2 * h, 5.0, 22).unwrap();
        let set = ParticleSet::new(pts, t).unwrap();
        let mut dcpse = DcPse::with_profile(2, Profile::with_expected_support(3, 50.0).unwrap()).unwrap();
        dcpse.fallback = aniso_particles::dcpse::SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
        let mut ops = Derivative::<3>::gradient();
        ops.push(Derivative::laplacian());
        let st = dcpse.stencils(&set, &ops, None).unwrap();
        let u: Vec<f64> = set.positions().iter().map(|p| (p[0] * 3.0).sin() * p[1] + p[2]).collect();
        let out: Vec<u64> = st.apply_all(&u).unwrap().concat().iter().map(|v| v.to_bits()).collect();
        let w: Vec<u64> = st
            .stencils
            .iter()
            .flat_map(|s| s.weights().iter().chain(s.diagonal().unwrap()))
            .map(|v| v.to_bits())
            .collect();
        let c: Vec<u64> = st.diagnostics.condition.iter().map(|v| v.to_bits()).collect();
        (st.stencils[0].neighbors().indices().to_vec(), w, c, out)
    })
}

#[test]
fn one_and_two_threads_agree_bitwise() {
    let a = run(1);
    let b = run(2);
    assert!(a.0 == b.0, "neighbour lists differ");
    assert!(a.1 == b.1, "stencil weights differ");
    assert!(a.2 == b.2, "condition estimates differ");
    assert!(a.3 == b.3, "applied derivatives differ");
}

/// The same particles in another order give the same stencils, row for row and weight for
/// weight (to 1e-12 of the row's largest weight): the build relabels large sets along a
/// space-filling curve and puts rows and columns back, which must not depend on the order given.
/// Random points with random tensors (2D, 12 000: above the size where the curve is used) and
/// uniform random points (isotropic), shuffled, put in the curve's order (which the build
/// keeps as given: both paths meet), and in the search's own order (`DcPse::search_order`,
/// where rows come out of the cells ascending, unsorted).
#[test]
fn stencils_do_not_depend_on_the_order_of_the_particles() {
    let n = 12_000;
    let pts = sample::uniform_random::<2>(n, [0.0; 2], [1.0; 2], 41).unwrap();
    let h = 1.0 / (n as f64).sqrt();
    let shuffled = sample::shuffled((0..n).collect::<Vec<usize>>(), 42);
    let check = |perm: &[usize], a: &StencilSet, b: &StencilSet| {
        // Row p of `a` is row `at[p]` of `b` (b's particle i is a's particle perm[i]).
        let mut at = vec![0usize; n];
        for (i, &p) in perm.iter().enumerate() {
            at[p] = i;
        }
        for (sa, sb) in a.stencils.iter().zip(&b.stencils) {
            for p in 0..n {
                let ra = sa.neighbors().row(p);
                let rb = sb.neighbors().row(at[p]);
                assert_eq!(ra.len(), rb.len(), "row {p}: support sizes differ");
                let wa = &sa.weights()[sa.neighbors().offsets()[p]..sa.neighbors().offsets()[p + 1]];
                let wb = &sb.weights()[sb.neighbors().offsets()[at[p]]..sb.neighbors().offsets()[at[p] + 1]];
                let scale = wa.iter().fold(0.0f64, |m, w| m.max(w.abs()));
                let mut mapped: Vec<(usize, f64)> = rb.iter().zip(wb).map(|(&q, &w)| (perm[q as usize], w)).collect();
                mapped.sort_by_key(|e| e.0);
                for ((&qa, &w1), &(qb, w2)) in ra.iter().zip(wa).zip(&mapped) {
                    assert_eq!(qa as usize, qb, "row {p}: neighbours differ");
                    assert!((w1 - w2).abs() <= 1e-12 * scale, "row {p}, neighbour {qa}: {w1} against {w2}");
                }
                let (da, db) = (sa.diagonal().unwrap()[p], sb.diagonal().unwrap()[at[p]]);
                assert!((da - db).abs() <= 1e-12 * scale, "row {p}: diagonal {da} against {db}");
            }
        }
        for p in 0..n {
            assert_eq!(a.diagnostics.support[p], b.diagnostics.support[at[p]]);
            let (ca, cb) = (a.diagnostics.condition[p], b.diagnostics.condition[at[p]]);
            assert!((ca - cb).abs() <= 1e-9 * ca, "row {p}: condition {ca} against {cb}");
        }
    };
    let mut ops = Derivative::<2>::gradient();
    ops.push(Derivative::laplacian());
    let dcpse = DcPse::new(2).unwrap();
    let t = sample::random_tensors::<2>(n, 1.2 * h, 3.0, 43).unwrap();
    let a = dcpse.stencils(&ParticleSet::new(pts.clone(), t.clone()).unwrap(), &ops, None).unwrap();
    let curve = aniso_particles::neighbors::curve_order(&pts);
    let search = dcpse.search_order(&ParticleSet::new(pts.clone(), t.clone()).unwrap(), &ops).unwrap();
    let iso = |p: Vec<[f64; 2]>| ParticleSet::with_uniform_metric(p, Iso::new(h).unwrap()).unwrap();
    let a_iso = dcpse.stencils(&iso(pts.clone()), &ops, None).unwrap();
    assert!(search != curve);
    for perm in [&shuffled, &curve, &search] {
        let b = ParticleSet::new(perm.iter().map(|&p| pts[p]).collect(), perm.iter().map(|&p| t[p]).collect()).unwrap();
        check(perm, &a, &dcpse.stencils(&b, &ops, None).unwrap());
        check(perm, &a_iso, &dcpse.stencils(&iso(perm.iter().map(|&p| pts[p]).collect()), &ops, None).unwrap());
    }
}

/// The summary's median, maximum and worst particles are those of a full sort (largest first,
/// ties by particle), on conditions with many ties.
#[test]
fn diagnostics_summary_matches_a_sort() {
    let (pts, h) = sample::distorted_grid::<2>(40, 0.0, 1.0, 0.3, 5).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    let mut st = DcPse::new(2).unwrap().stencils(&set, &Derivative::<2>::gradient(), None).unwrap();
    let n = set.len();
    // Conditions from few values (ties), in a scrambled order.
    st.diagnostics.condition = (0..n).map(|i| ((i * 7919) % 13) as f64).collect();
    let c = &st.diagnostics.condition;
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| c[b].total_cmp(&c[a]).then(a.cmp(&b)));
    for k in [0, 1, 5, 40, n, n + 3] {
        let s = st.diagnostics.summary(k);
        assert_eq!(s.cond_max, c[order[0]]);
        assert_eq!(s.cond_median, c[order[n / 2]]);
        let want: Vec<(usize, f64)> = order.iter().take(k).map(|&i| (i, c[i])).collect();
        assert_eq!(s.worst, want, "k = {k}");
    }
}

/// The bits of a stencil set: weights and diagonals, the neighbour indices, condition estimates
/// and support radii, support sizes.
fn bits(st: &StencilSet) -> (Vec<u64>, Vec<u32>, Vec<u64>, Vec<u32>) {
    let w =
        st.stencils.iter().flat_map(|s| s.weights().iter().chain(s.diagonal().unwrap())).map(|v| v.to_bits()).collect();
    let c = st.diagnostics.condition.iter().chain(&st.diagnostics.radius).map(|v| v.to_bits()).collect();
    (w, st.stencils[0].neighbors().indices().to_vec(), c, st.diagnostics.support.clone())
}

/// The build solves the systems of four particles side by side (each padded with zero rows to
/// the longest); the residual moments ([`Quality::Moments`]) need one particle at a time. Both
/// paths give the same numbers, bit for bit: weights, diagonals, condition estimates and
/// supports, on uniform random points with a tight cluster (isotropic, supports by count, the
/// gradient, the Laplacian and a mixed derivative: two degrees), and on random tensors with
/// the radius rule so small that many supports are too small and are widened (the failures
/// collected, then retried).
#[test]
fn side_by_side_and_one_at_a_time_agree_bitwise() {
    use aniso_particles::dcpse::{Quality, SupportFallback};
    fn both<const D: usize, M: Kernel<D>>(what: &str, dcpse: DcPse, set: &ParticleSet<D, M>, ops: &[Derivative<D>])
    where
        Const<D>: SpaceDim<D>,
    {
        let mut one = dcpse;
        one.quality = Quality::Moments;
        let mut lanes = dcpse;
        lanes.quality = Quality::ConditionOnly;
        let (a, b) = (bits(&one.stencils(set, ops, None).unwrap()), bits(&lanes.stencils(set, ops, None).unwrap()));
        assert!(a.1 == b.1 && a.3 == b.3, "{what}: supports differ");
        assert!(a.2 == b.2, "{what}: condition estimates or radii differ");
        assert!(a.0 == b.0, "{what}: weights differ");
    }
    let mut pts = sample::uniform_random::<2>(3000, [0.0; 2], [1.0; 2], 51).unwrap();
    pts.extend(sample::uniform_random::<2>(500, [0.4; 2], [0.42; 2], 52).unwrap());
    let set = ParticleSet::new(pts, vec![Iso::new(1.0).unwrap(); 3500]).unwrap();
    let mut ops = Derivative::<2>::gradient();
    ops.push(Derivative::laplacian());
    ops.push(Derivative::second(0, 1).unwrap());
    both("2D random points and a cluster", DcPse::new(2).unwrap(), &set, &ops);

    let (pts, h) = sample::distorted_grid::<2>(50, 0.0, 1.0, 0.3, 53).unwrap();
    let t = sample::random_tensors::<2>(pts.len(), 1.2 * h, 4.0, 54).unwrap();
    let set = ParticleSet::new(pts, t).unwrap();
    let mut dcpse = DcPse::with_profile(2, Profile::with_expected_support(2, 11.0).unwrap()).unwrap();
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    let first = DcPse { fallback: SupportFallback::Fail, ..dcpse };
    assert!(first.stencils(&set, &ops, None).is_err(), "the radius is meant to leave some supports too small");
    both("2D random tensors, supports widened", dcpse, &set, &ops);
}

/// A build into the buffers of earlier stencil sets ([`DcPse::stencils_reusing`] after
/// [`Spare::keep`]) gives the stencils of a fresh build, bit for bit, and fills those buffers:
/// on uniform random points with a cluster (supports by count), on the same points moved (a time
/// step's rebuild), and with supports so small that the widening fallback rebuilds rows.
#[test]
fn a_build_into_kept_buffers_equals_a_fresh_one() {
    use aniso_particles::dcpse::SupportFallback;
    use aniso_particles::spare::Spare;
    let mut pts = sample::uniform_random::<2>(6000, [0.0; 2], [1.0; 2], 61).unwrap();
    pts.extend(sample::uniform_random::<2>(800, [0.6; 2], [0.62; 2], 62).unwrap());
    let n = pts.len();
    let set = ParticleSet::new(pts.clone(), vec![Iso::new(1.0).unwrap(); n]).unwrap();
    let moved: Vec<[f64; 2]> =
        pts.iter().enumerate().map(|(i, p)| [p[0] + 1e-3 * (i as f64).sin(), p[1] + 1e-3 * (i as f64).cos()]).collect();
    let moved = ParticleSet::new(moved, vec![Iso::new(1.0).unwrap(); n]).unwrap();
    let mut ops = Derivative::<2>::gradient();
    ops.push(Derivative::laplacian());
    let dcpse = DcPse::new(2).unwrap();

    let mut spare = Spare::new();
    let first = dcpse.stencils_reusing(&set, &ops, None, &mut spare).unwrap();
    assert!(bits(&first) == bits(&dcpse.stencils(&set, &ops, None).unwrap()), "an empty spare: a fresh build");
    spare.keep(first);
    let held = spare.bytes();
    assert!(held > 0);
    // The same set again, twice: every array the build needs comes from the spare and goes back
    // to it, so the spare holds the same bytes (a fresh array would add to them).
    for round in 0..2 {
        let again = dcpse.stencils_reusing(&set, &ops, None, &mut spare).unwrap();
        assert!(bits(&again) == bits(&dcpse.stencils(&set, &ops, None).unwrap()), "round {round}: weights differ");
        spare.keep(again);
        assert_eq!(spare.bytes(), held, "round {round}: the spare grew or shrank");
    }
    // The set moved: whatever buffers fit, the same stencils as a fresh build.
    let next = dcpse.stencils_reusing(&moved, &ops, None, &mut spare).unwrap();
    assert!(bits(&next) == bits(&dcpse.stencils(&moved, &ops, None).unwrap()), "the moved set: weights differ");
    spare.keep(next);

    // Supports too small for many particles: rows widened and merged into kept buffers.
    let (g, h) = sample::distorted_grid::<2>(50, 0.0, 1.0, 0.3, 63).unwrap();
    let t = sample::random_tensors::<2>(g.len(), 1.2 * h, 4.0, 64).unwrap();
    let tight = ParticleSet::new(g, t).unwrap();
    let mut widen = DcPse::with_profile(2, Profile::with_expected_support(2, 11.0).unwrap()).unwrap();
    widen.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    // The first rounds exchange the first set's larger buffers for ones of this size; from then
    // on every round takes what the round before gave back.
    let mut held = 0;
    for round in 0..7 {
        let st = widen.stencils_reusing(&tight, &ops, None, &mut spare).unwrap();
        assert!(!st.diagnostics.widened.is_empty(), "the radius is meant to widen some supports");
        assert!(
            bits(&st) == bits(&widen.stencils(&tight, &ops, None).unwrap()),
            "widened, round {round}: weights differ"
        );
        spare.keep(st);
        if round >= 5 {
            assert_eq!(spare.bytes(), held, "widened, round {round}: the spare grew or shrank");
        }
        held = spare.bytes();
    }
    spare.clear();
    assert_eq!(spare.bytes(), 0);
}

/// [`DcPse::stencils`] searches the supports and builds the stencils along one curve in one call
/// (the rows kept in the curve's order between the two); the stages apart
/// ([`DcPse::supports`], then [`DcPse::stencils_from`]) put the rows back in the particles'
/// order in between. Both give the same stencils bit for bit, and the same error: on shuffled
/// random points with a cluster, random tensors, 3D points, a periodic box, a line of points
/// whose supports are rank-deficient (widened by the default fallback), and a duplicated
/// particle.
#[test]
fn one_call_and_the_two_stages_agree_bitwise() {
    use aniso_particles::neighbors::PeriodicBox;
    fn both<const D: usize, M: Kernel<D>>(
        what: &str,
        dcpse: &DcPse,
        set: &ParticleSet<D, M>,
        ops: &[Derivative<D>],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet, String>
    where
        Const<D>: SpaceDim<D>,
    {
        let one = dcpse.stencils(set, ops, periodic);
        let two = dcpse.supports(set, ops, periodic).and_then(|s| dcpse.stencils_from(set, s, ops, periodic));
        match (one, two) {
            (Ok(a), Ok(b)) => {
                let (x, y) = (bits(&a), bits(&b));
                assert!(x.1 == y.1 && x.3 == y.3, "{what}: supports differ");
                assert!(x.2 == y.2, "{what}: condition estimates or radii differ");
                assert!(x.0 == y.0, "{what}: weights differ");
                assert_eq!(a.diagnostics.widened, b.diagnostics.widened, "{what}: widened particles differ");
                Ok(a)
            }
            (Err(a), Err(b)) => {
                assert_eq!(a.to_string(), b.to_string(), "{what}: errors differ");
                Err(a.to_string())
            }
            (a, b) => panic!("{what}: one call {:?}, two stages {:?}", a.err(), b.err()),
        }
    }
    let dcpse = DcPse::new(2).unwrap();
    let mut ops = Derivative::<2>::gradient();
    ops.push(Derivative::laplacian());
    ops.push(Derivative::second(0, 1).unwrap());

    let mut pts = sample::uniform_random::<2>(8000, [0.0; 2], [1.0; 2], 71).unwrap();
    pts.extend(sample::uniform_random::<2>(1000, [0.3; 2], [0.31; 2], 72).unwrap());
    let pts = sample::shuffled(pts, 73);
    let n = pts.len();
    both(
        "random points and a cluster",
        &dcpse,
        &ParticleSet::new(pts.clone(), vec![Iso::new(1.0).unwrap(); n]).unwrap(),
        &ops,
        None,
    )
    .unwrap();

    let (g, h) = sample::distorted_grid::<2>(100, 0.0, 1.0, 0.3, 74).unwrap();
    let g = sample::shuffled(g, 75);
    let t = sample::random_tensors::<2>(g.len(), 1.5 * h, 5.0, 76).unwrap();
    both("random tensors", &dcpse, &ParticleSet::new(g, t).unwrap(), &ops, None).unwrap();

    let p3 = sample::uniform_random::<3>(6000, [0.0; 3], [1.0; 3], 77).unwrap();
    let ops3 = Derivative::<3>::gradient();
    both("3D random points", &dcpse, &ParticleSet::new(p3, vec![Iso::new(1.0).unwrap(); 6000]).unwrap(), &ops3, None)
        .unwrap();

    let b = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let p = sample::uniform_random::<2>(7000, [0.0; 2], [1.0; 2], 78).unwrap();
    both("a periodic box", &dcpse, &ParticleSet::new(p, vec![Iso::new(1.0).unwrap(); 7000]).unwrap(), &ops, Some(&b))
        .unwrap();

    // 600 points on one line among 6000: the nearest of those on the line lie on it too.
    let mut line = sample::uniform_random::<2>(6000, [0.0; 2], [1.0; 2], 79).unwrap();
    line.extend((0..600).map(|i| [0.2 + 0.6 * (i as f64 + 0.5) / 600.0, 0.5]));
    let line = sample::shuffled(line, 80);
    let n = line.len();
    let st =
        both("a line of points", &dcpse, &ParticleSet::new(line, vec![Iso::new(1.0).unwrap(); n]).unwrap(), &ops, None)
            .unwrap();
    assert!(!st.diagnostics.widened.is_empty(), "the line's supports are meant to be widened");

    let mut dup = pts;
    dup[4321] = dup[17];
    let n = dup.len();
    let e = both(
        "a duplicated particle",
        &dcpse,
        &ParticleSet::new(dup, vec![Iso::new(1.0).unwrap(); n]).unwrap(),
        &ops,
        None,
    );
    let e = e.expect_err("a duplicated particle is an error");
    assert!(e.contains("17") && e.contains("4321"), "{e}");
}

/// `DcPse::derivatives`, which searches, builds and applies on the set in its search order and
/// puts the values back, gives the values of the stencils applied (to rounding: a row's sum
/// visits its neighbours in another order), and the same values bitwise whatever the order the
/// particles come in (the search order depends on the positions only) and with 1 or 2 threads:
/// random tensors on uniform random points in 2D, circles on two clusters in 3D, both above the
/// size where the search order leaves the given one.
#[test]
fn derivatives_are_the_stencils_applied_in_any_order() {
    fn check<const D: usize, M: Kernel<D>>(pts: Vec<[f64; D]>, metrics: Vec<M>, ops: &[Derivative<D>])
    where
        Const<D>: SpaceDim<D>,
    {
        let n = pts.len();
        let field = |x: &[f64; D]| (3.0 * x[0]).sin() * (2.0 * x[1]).cos() + x[D - 1] * x[D - 1];
        let dcpse = DcPse::new(2).unwrap();
        let set = ParticleSet::new(pts.clone(), metrics.clone()).unwrap();
        let u: Vec<f64> = pts.iter().map(field).collect();
        let st = dcpse.stencils(&set, ops, None).unwrap();
        let want = st.apply_all(&u).unwrap();
        assert_ne!(dcpse.search_order(&set, ops).unwrap(), (0..n).collect::<Vec<_>>());
        let got = dcpse.derivatives(&set, ops, &u, None).unwrap();
        assert_eq!(got.len(), ops.len());
        for (k, ((a, b), s)) in want.iter().zip(&got).zip(&st.stencils).enumerate() {
            for p in 0..n {
                // The weights of the two orders agree to 1e-12 of the row's largest (the test
                // above), so the sums to 1e-12 · max |K_pq| · Σ |u_q|.
                let (lo, hi) = (s.neighbors().offsets()[p], s.neighbors().offsets()[p + 1]);
                let d = s.diagonal().unwrap()[p];
                let wmax = s.weights()[lo..hi].iter().fold(d.abs(), |m, w| m.max(w.abs()));
                let usum: f64 = u[p].abs() + s.neighbors().row(p).iter().map(|&q| u[q as usize].abs()).sum::<f64>();
                let bound = 1e-12 * wmax * usum;
                assert!(
                    (a[p] - b[p]).abs() <= bound,
                    "operator {k}, particle {p}: {} against {} (bound {bound:.1e})",
                    a[p],
                    b[p]
                );
            }
        }
        let perm = sample::shuffled((0..n).collect::<Vec<usize>>(), 77);
        let shuffled =
            ParticleSet::new(perm.iter().map(|&p| pts[p]).collect(), perm.iter().map(|&p| metrics[p]).collect())
                .unwrap();
        let us: Vec<f64> = perm.iter().map(|&p| u[p]).collect();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let again = one.install(|| dcpse.derivatives(&shuffled, ops, &us, None).unwrap());
        for (k, (b, c)) in got.iter().zip(&again).enumerate() {
            for (i, &p) in perm.iter().enumerate() {
                assert_eq!(c[i].to_bits(), b[p].to_bits(), "operator {k}, particle {p}: {} against {}", c[i], b[p]);
            }
        }
    }
    let n = 12_000;
    let pts = sample::uniform_random::<2>(n, [0.0; 2], [1.0; 2], 51).unwrap();
    let t = sample::random_tensors::<2>(n, 1.2 / (n as f64).sqrt(), 3.0, 52).unwrap();
    let mut ops = Derivative::<2>::gradient();
    ops.push(Derivative::laplacian());
    check(pts, t, &ops);
    let mut pts = sample::uniform_random::<3>(3000, [0.0; 3], [0.4, 1.0, 1.0], 53).unwrap();
    pts.extend(sample::uniform_random::<3>(3000, [0.6, 0.0, 0.0], [1.0; 3], 54).unwrap());
    let circles = vec![Iso::new(1.0).unwrap(); pts.len()];
    check(pts, circles, &[Derivative::<3>::dx(), Derivative::of(MultiIndex([0, 0, 2]))]);
}

/// `DcPse::values_from` builds and applies a large set block by block (32 768 rows) without
/// holding its stencils, and `DcPse::values_searched` searches, builds and applies it a wave of
/// 16 384 rows at a time without holding its supports: their values and diagnostics are those of
/// `stencils_from` then `apply_all` on the same supports, bit for bit, with 1 and 2 threads, on
/// sets no block size was
/// chosen for: 2D uniform random points with two dense clusters, the box's corners and points on
/// two lines whose supports the fallback widens (in the first block and in later ones: the set is
/// in its search order), with random tensors, the gradient and the Laplacian (two bases, residual
/// moments); 3D circles on two slabs and in a box. `DcPse::values_searched_with` through the cell list that
/// `search_order_with_cells` found the order with gives the same bits, and refuses a cell list
/// over the set in another order. A duplicated particle in a late block is named as
/// `stencils_from` names it, by both.
#[test]
fn values_from_is_the_stencils_applied_block_by_block() {
    use aniso_particles::dcpse::SupportFallback;
    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }
    fn check<const D: usize, M: Kernel<D>>(
        dcpse: &DcPse,
        set: &ParticleSet<D, M>,
        ops: &[Derivative<D>],
        cells: Option<CellList<D>>,
    ) -> usize
    where
        Const<D>: SpaceDim<D>,
    {
        let u: Vec<f64> = set.positions().iter().map(|x| (3.0 * x[0]).sin() * (2.0 * x[1]).cos() + x[D - 1]).collect();
        let sup = dcpse.supports(set, ops, None).unwrap();
        let st = dcpse.stencils_from(set, sup.clone(), ops, None).unwrap();
        let want = st.apply_all(&u).unwrap();
        let (got, diag) = dcpse.values_from(set, sup.clone(), ops, &u, None).unwrap();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let (again, _) = one.install(|| dcpse.values_from(set, sup, ops, &u, None).unwrap());
        for k in 0..ops.len() {
            assert!(bits(&got[k]) == bits(&want[k]), "operator {k}: values differ from the stencils applied");
            assert!(bits(&again[k]) == bits(&got[k]), "operator {k}: 1 and 2 threads differ");
        }
        let d = &st.diagnostics;
        assert_eq!(diag.support, d.support);
        assert!(bits(&diag.condition) == bits(&d.condition), "condition estimates differ");
        assert!(bits(&diag.radius) == bits(&d.radius), "radii differ");
        assert_eq!(diag.moments.len(), d.moments.len());
        for (a, b) in diag.moments.iter().zip(&d.moments) {
            assert!(bits(a) == bits(b), "residual moments differ");
        }
        assert_eq!(diag.moment_degree, d.moment_degree);
        assert_eq!(diag.basis_sizes, d.basis_sizes);
        assert_eq!(diag.widened, d.widened);
        assert_eq!(diag.lowered, d.lowered);
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let (fused, fdiag, times) = pool.install(|| dcpse.values_searched(set, ops, &u, None).unwrap());
            for k in 0..ops.len() {
                assert!(bits(&fused[k]) == bits(&want[k]), "operator {k}, {threads} threads: searched values differ");
            }
            assert!(fdiag == diag, "{threads} threads: the searched diagnostics differ");
            assert!(times.search > 0.0 && times.build > 0.0, "{times:?}");
        }
        let (with, wdiag, _) = dcpse.values_searched_with(set, ops, &u, None, cells).unwrap();
        for k in 0..ops.len() {
            assert!(bits(&with[k]) == bits(&want[k]), "operator {k}: values through the given cells differ");
        }
        assert!(wdiag == diag, "the diagnostics through the given cells differ");
        diag.widened.iter().filter(|w| w.0 >= 32_768).count()
    }
    // The search order with its cell list put in that order: the order of `search_order`, and
    // the list over the reordered positions only.
    fn ordered<const D: usize, M: Kernel<D>>(
        dcpse: &DcPse,
        set: &ParticleSet<D, M>,
        ops: &[Derivative<D>],
    ) -> (ParticleSet<D, M>, Option<CellList<D>>)
    where
        Const<D>: SpaceDim<D>,
    {
        let (order, cells) = dcpse.search_order_with_cells(set, ops).unwrap();
        assert_eq!(order, dcpse.search_order(set, ops).unwrap());
        if let Some(cells) = cells {
            let u = vec![0.0; set.len()];
            let err = dcpse.values_searched_with(set, ops, &u, None, Some(cells)).unwrap_err().to_string();
            assert!(err.contains("cells"), "{err}");
        }
        let (order, cells) = dcpse.search_order_with_cells(set, ops).unwrap();
        (set.reordered(&order).unwrap(), cells)
    }
    let mut dcpse = DcPse::new(2).unwrap();
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };

    let mut pts = sample::uniform_random::<2>(60_000, [0.0; 2], [1.0; 2], 61).unwrap();
    pts.extend(sample::uniform_random::<2>(4000, [0.2, 0.7], [0.23, 0.73], 62).unwrap());
    pts.extend(sample::uniform_random::<2>(4000, [0.8, 0.1], [0.801, 0.2], 63).unwrap());
    pts.extend([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]);
    for y in [0.15, 0.85] {
        pts.extend((0..900).map(|i| [0.05 + 0.9 * (i as f64 + 0.5) / 900.0, y]));
    }
    let n = pts.len();
    let t = sample::random_tensors::<2>(n, 1.0 / (n as f64).sqrt(), 3.0, 64).unwrap();
    let set = ParticleSet::new(pts, t).unwrap();
    let mut ops = Derivative::<2>::gradient();
    ops.push(Derivative::laplacian());
    let (set, cells) = ordered(&dcpse, &set, &ops);
    let late = check(&dcpse, &set, &ops, cells);
    assert!(late > 0, "the line's widened supports are meant to reach the later blocks");

    let mut pts = sample::uniform_random::<3>(20_000, [0.0; 3], [0.4, 1.0, 1.0], 65).unwrap();
    pts.extend(sample::uniform_random::<3>(20_000, [0.6, 0.0, 0.0], [1.0, 1.0, 0.1], 66).unwrap());
    let n = pts.len();
    let set = ParticleSet::new(pts.clone(), vec![Iso::new(1.0).unwrap(); n]).unwrap();
    let ops3 = [Derivative::<3>::dx(), Derivative::of(MultiIndex([0, 0, 2]))];
    let (set, cells) = ordered(&dcpse, &set, &ops3);
    check(&dcpse, &set, &ops3, cells);
    // A quasi-uniform set (uniform random points in a box, circles): searched through cells.
    let box3 = sample::uniform_random::<3>(40_000, [0.0; 3], [1.0, 0.5, 0.8], 67).unwrap();
    let uniform = ParticleSet::new(box3, vec![Iso::new(1.0).unwrap(); 40_000]).unwrap();
    let (uniform, cells) = ordered(&dcpse, &uniform, &ops3);
    assert!(cells.is_some(), "a uniform random set is searched through cells");
    check(&dcpse, &uniform, &ops3, cells);

    let mut dup = set.positions().to_vec();
    dup[39_000] = dup[40];
    let set = ParticleSet::new(dup, vec![Iso::new(1.0).unwrap(); n]).unwrap();
    let sup = dcpse.supports(&set, &ops3, None).unwrap();
    let want = dcpse.stencils_from(&set, sup.clone(), &ops3, None).unwrap_err().to_string();
    let got = dcpse.values_from(&set, sup, &ops3, &vec![1.0; n], None).unwrap_err().to_string();
    assert_eq!(got, want);
    let searched = dcpse.values_searched(&set, &ops3, &vec![1.0; n], None).unwrap_err().to_string();
    assert_eq!(searched, want);
    assert!(got.contains("40") && got.contains("39000"), "{got}");
}
