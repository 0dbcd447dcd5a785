//! Bad input gets a typed error naming the particle or parameter: never a panic, never a NaN in
//! the output, never a silently changed input.

use aniso_particles::prelude::*;

fn grid_set(n: usize) -> ParticleSet<2, Iso> {
    let (pts, h) = sample::distorted_grid::<2>(n, 0.0, 1.0, 0.2, 31).unwrap();
    ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap()
}

fn dcpse() -> DcPse {
    DcPse::with_profile(2, Profile::with_expected_support(2, 20.0).unwrap()).unwrap()
}

#[test]
fn nan_and_infinite_coordinates() {
    let pts = vec![[0.0, 0.0], [0.1, f64::NAN], [0.2, 0.0]];
    let e = ParticleSet::with_uniform_metric(pts, Iso::new(0.1).unwrap()).unwrap_err();
    assert!(matches!(e, Error::NonFinite { index: 1, .. }), "{e}");
    let pts = vec![[0.0, 0.0], [0.1, 0.0], [f64::INFINITY, 0.0]];
    let e = ParticleSet::with_uniform_metric(pts, Iso::new(0.1).unwrap()).unwrap_err();
    assert!(matches!(e, Error::NonFinite { index: 2, .. }), "{e}");
}

#[test]
fn degenerate_metrics() {
    assert!(Iso::new(0.0).is_err() && Iso::new(-1.0).is_err() && Iso::new(f64::NAN).is_err());
    let zero = Tensor::<2>::from_axes([Vector::<2>::new(1.0, 0.0), Vector::<2>::zeros()], [1.0, 1.0]);
    assert!(matches!(zero, Err(Error::InvalidMetric { .. })));
    let skew = Tensor::<2>::from_axes([Vector::<2>::new(1.0, 0.0), Vector::<2>::new(1.0, 1.0)], [1.0, 0.5]);
    let e = skew.unwrap_err();
    assert!(e.to_string().contains("not orthogonal"), "{e}");
    let nonpos = Tensor::<3>::from_axes([Vector::<3>::x(), Vector::<3>::y(), Vector::<3>::z()], [1.0, 0.0, 1.0]);
    assert!(nonpos.is_err());
    let m = Matrix::<2>::new(1.0, 0.0, 0.0, -1.0);
    assert!(Tensor::<2>::from_metric(m).is_err());
    let nan = Matrix::<3>::from_element(f64::NAN);
    assert!(Tensor::<3>::from_matrix(nan).is_err());
    let extreme = Tensor::<2>::from_axes([Vector::<2>::x(), Vector::<2>::y()], [1.0, 1e-12]);
    assert!(extreme.is_err());
}

#[test]
fn metric_constructions_agree() {
    let a = Tensor::<2>::from_axes([Vector::<2>::new(1.0, 1.0), Vector::<2>::new(-2.0, 2.0)], [0.3, 0.1]).unwrap();
    let b = Tensor::<2>::from_metric(a.metric()).unwrap();
    assert!((a.metric() - b.metric()).norm() < 1e-9 * a.metric().norm());
    assert!((a.frame() * a.smoothing_tensor() - Matrix::<2>::identity()).norm() < 1e-14);
    assert!((a.anisotropy() - 3.0).abs() < 1e-12);
    let (len, _) = b.axes();
    assert!((len[0] - 0.3).abs() < 1e-12 && (len[1] - 0.1).abs() < 1e-12);
}

#[test]
fn mismatched_lengths() {
    let e = ParticleSet::new(vec![[0.0, 0.0]; 3], vec![Iso::new(1.0).unwrap(); 2]).unwrap_err();
    assert!(matches!(e, Error::LengthMismatch { expected: 3, found: 2, .. }));
    let mut set = grid_set(10);
    assert!(matches!(set.add_field("u", vec![0.0; 99]), Err(Error::LengthMismatch { .. })));
    let st = dcpse().stencils(&set, &[Derivative::dx()], None).unwrap();
    assert!(matches!(st.stencils[0].apply_vec(&[1.0; 7]), Err(Error::LengthMismatch { expected: 100, found: 7, .. })));
}

#[test]
fn too_few_neighbours_names_the_particle() {
    let mut pts = grid_set(12).positions().to_vec();
    pts.push([5.0, 5.0]); // far away from everyone
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(1.0 / 12.0).unwrap()).unwrap();
    let e = dcpse().stencils(&set, &Derivative::gradient(), None).unwrap_err();
    assert_eq!(e, Error::TooFewNeighbors { particle: 144, found: 0, needed: 5 });
    // The opt-in fallback widens that particle's support until it has enough neighbours.
    let mut d = dcpse();
    d.fallback = aniso_particles::dcpse::SupportFallback::Widen { factor: 2.0, max_rounds: 12 };
    let st = d.stencils(&set, &Derivative::gradient(), None).unwrap();
    assert!(st.diagnostics.widened.iter().any(|&(p, f)| p == 144 && f > 1.0));
    assert!(st.diagnostics.support[144] >= 7);
    let u: Vec<f64> = set.positions().iter().map(|p| 2.0 * p[0] - p[1]).collect();
    let g = st.stencils[0].apply_vec(&u).unwrap();
    assert!((g[144] - 2.0).abs() < 1e-9);
    // The caller's set keeps its metric.
    assert_eq!(set.metrics()[144].h(), 1.0 / 12.0);
}

#[test]
fn duplicate_particles() {
    let mut pts = grid_set(10).positions().to_vec();
    pts.push(pts[37]);
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(0.1).unwrap()).unwrap();
    let e = dcpse().stencils(&set, &[Derivative::dx()], None).unwrap_err();
    assert_eq!(e, Error::DuplicateParticles { first: 37, second: 100 });
}

#[test]
fn collinear_neighbourhood_is_rank_deficient() {
    let pts: Vec<[f64; 2]> = (0..40).map(|i| [i as f64 * 0.01, 0.5]).collect();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(0.05).unwrap()).unwrap();
    let e = dcpse().stencils(&set, &Derivative::gradient(), None).unwrap_err();
    assert!(matches!(e, Error::RankDeficient { particle: 0, .. }), "{e}");
}

#[test]
fn non_finite_fields() {
    let mut set = grid_set(10);
    let mut u = vec![1.0; 100];
    u[42] = f64::NAN;
    assert!(matches!(set.add_field("u", u.clone()), Err(Error::NonFinite { index: 42, .. })));
    let st = dcpse().stencils(&set, &[Derivative::dx()], None).unwrap();
    let e = st.stencils[0].apply_vec(&u).unwrap_err();
    assert!(matches!(e, Error::NonFinite { index: 42, .. }), "{e}");
}

#[test]
fn empty_and_single_particle_sets() {
    let empty = ParticleSet::<2, Iso>::new(vec![], vec![]).unwrap();
    let st = dcpse().stencils(&empty, &[Derivative::dx()], None).unwrap();
    assert_eq!(st.stencils[0].apply_vec(&[]).unwrap(), Vec::<f64>::new());
    let one = ParticleSet::with_uniform_metric(vec![[0.5, 0.5]], Iso::new(0.1).unwrap()).unwrap();
    assert!(matches!(
        dcpse().stencils(&one, &[Derivative::dx()], None),
        Err(Error::TooFewNeighbors { particle: 0, found: 0, .. })
    ));
}

#[test]
fn bad_parameters() {
    assert!(matches!(DcPse::with_radius(0, 1.0), Err(Error::InvalidParameter { .. })));
    assert!(matches!(DcPse::with_radius(2, -1.0), Err(Error::InvalidParameter { .. })));
    assert!(matches!(Profile::gaussian(f64::NAN), Err(Error::InvalidParameter { .. })));
    assert!(Derivative::<2>::partial(2, 1).is_err());
    assert!(Derivative::<2>::linear(vec![(f64::INFINITY, MultiIndex([1, 0]))]).is_err());
    assert!(dcpse().stencils(&grid_set(5), &[] as &[Derivative<2>], None).is_err());
}

/// A user's window that is negative inside the cut-off gets a typed error naming the window and
/// the particle, not a rank deficiency from the square root of a negative weight.
#[test]
fn a_negative_window_is_named() {
    #[derive(Clone, Copy, Debug)]
    struct Tent;
    impl Window for Tent {
        fn weight(&self, r2: f64) -> f64 {
            1.0 - r2 / 2.0 // negative beyond |z| = √2, inside the cut-off 2
        }
    }
    let (pts, h) = sample::distorted_grid::<2>(12, 0.0, 1.0, 0.2, 3).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    let d = DcPse::with_profile(2, Profile::new(Tent, 2.0).unwrap()).unwrap();
    match d.stencils(&set, &Derivative::gradient(), None) {
        Err(Error::InvalidParameter { name, reason }) => {
            assert_eq!(name, "window");
            assert!(reason.contains("particle"), "{reason}");
        }
        other => panic!("expected a window error, got {other:?}"),
    }
}

/// A set reordered by a permutation moves positions, metrics and fields together; an order
/// that is no permutation is refused at its first bad place (a repeat or an index past the
/// end), and a set with bad coordinates at its lowest bad particle — the same with 1 and 2
/// threads, on a small set and a large one.
#[test]
fn reorders_check_their_permutation_and_name_the_first_bad_place() {
    for side in [20, 200] {
        let (pts, h) = sample::distorted_grid::<2>(side, 0.0, 1.0, 0.3, 41).unwrap();
        let n = pts.len();
        let t = sample::random_tensors::<2>(n, h, 4.0, 42).unwrap();
        let mut set = ParticleSet::new(pts.clone(), t).unwrap();
        set.add_field("u", (0..n).map(|i| i as f64 * 0.5).collect()).unwrap();
        let order = sample::shuffled((0..n).collect::<Vec<usize>>(), 43);
        let (a, b, c) = (n / 4, n / 2, 3 * n / 4);
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let r = set.reordered(&order).unwrap();
                for i in [0, a, b, n - 1] {
                    assert_eq!(r.positions()[i], set.positions()[order[i]]);
                    assert_eq!(r.metrics()[i].frame(), set.metrics()[order[i]].frame());
                    assert_eq!(r.field("u").unwrap()[i], order[i] as f64 * 0.5);
                }
                // A repeat at place c after an index past the end at place b: b is named.
                let mut bad = order.clone();
                bad[c] = bad[a];
                let e = set.reordered(&bad).unwrap_err().to_string();
                assert!(e.contains(&format!("place {c}: particle {} appears twice", bad[a])), "{e}");
                bad[b] = n + 7;
                let e = set.reordered(&bad).unwrap_err().to_string();
                assert!(e.contains(&format!("place {b}: particle {} of a set of {n}", n + 7)), "{e}");
                // Coordinates: an infinite one at c, a NaN at b: b is named.
                let mut p = pts.clone();
                p[c][1] = f64::INFINITY;
                p[b][0] = f64::NAN;
                let e = ParticleSet::with_uniform_metric(p.clone(), Iso::new(h).unwrap()).unwrap_err();
                assert!(matches!(e, Error::NonFinite { index, .. } if index == b), "{e}");
                p[a][1] = 1e200;
                let e = ParticleSet::with_uniform_metric(p, Iso::new(h).unwrap()).unwrap_err();
                assert!(matches!(e, Error::OutOfRange { index, .. } if index == a), "{e}");
            });
        }
    }
}

/// Diagnostics put in another order: row `i` is old row `order[i]`, the widened particles
/// renamed; an order that is no permutation is refused at its first bad place.
#[test]
fn diagnostics_reorder_with_their_rows() {
    let (pts, _) = sample::distorted_grid::<2>(30, 0.0, 1.0, 0.3, 44).unwrap();
    let n = pts.len();
    let h = aniso_particles::neighbors::local_spacing(&pts).unwrap();
    let set = ParticleSet::new(pts, h.into_iter().map(|h| Iso::new(h).unwrap()).collect()).unwrap();
    // The radius rule with a support too small for some particles: the fallback widens them.
    let mut dcpse = DcPse::with_profile(2, Profile::with_expected_support(2, 9.0).unwrap()).unwrap();
    dcpse.fallback = aniso_particles::dcpse::SupportFallback::Widen { factor: 1.25, max_rounds: 30 };
    let st = dcpse.stencils(&set, &Derivative::<2>::gradient(), None).unwrap();
    let d = &st.diagnostics;
    assert!(!d.widened.is_empty(), "the test needs widened particles");
    let order = sample::shuffled((0..n).collect::<Vec<usize>>(), 45);
    let r = d.reordered(&order).unwrap();
    for i in 0..n {
        assert_eq!(r.support[i], d.support[order[i]]);
        assert_eq!(r.condition[i].to_bits(), d.condition[order[i]].to_bits());
    }
    let mut rank = vec![0; n];
    for (i, &p) in order.iter().enumerate() {
        rank[p] = i;
    }
    let mut want: Vec<(usize, f64)> = d.widened.iter().map(|&(p, f)| (rank[p], f)).collect();
    want.sort_by_key(|w| w.0);
    assert_eq!(r.widened, want);
    let mut bad = order.clone();
    bad[n - 1] = bad[3];
    let e = d.reordered(&bad).unwrap_err().to_string();
    assert!(e.contains(&format!("place {}: row {}", n - 1, bad[3])), "{e}");
}

/// The search's order refuses what it cannot order: a non-finite coordinate (the first one
/// named, in a set large enough for the cell list) and metrics of another length; a basis
/// larger than the set through `DcPse::search_order`, as `DcPse::supports` refuses it.
#[test]
fn search_order_names_the_first_bad_position() {
    use aniso_particles::neighbors::search_order;
    let mut pts = sample::uniform_random::<2>(5000, [0.0; 2], [1.0; 2], 91).unwrap();
    let m = vec![Iso::new(0.02).unwrap(); pts.len()];
    assert!(search_order(&pts, &m, 14).is_ok());
    pts[4321][1] = f64::INFINITY;
    pts[4800][0] = f64::NAN;
    match search_order(&pts, &m, 14) {
        Err(Error::NonFinite { index, .. }) => assert_eq!(index, 4321),
        other => panic!("expected a non-finite position, got {other:?}"),
    }
    assert!(matches!(search_order(&pts[..100], &m, 14), Err(Error::LengthMismatch { expected: 100, found: 5000, .. })));
    let small = ParticleSet::with_uniform_metric(pts[..4].to_vec(), Iso::new(0.5).unwrap()).unwrap();
    let d = DcPse::new(2).unwrap();
    let ops = [Derivative::<2>::dx()];
    let want = d.supports(&small, &ops, None).unwrap_err().to_string();
    assert_eq!(d.search_order(&small, &ops).unwrap_err().to_string(), want);
}

/// `DcPse::derivatives` computes in the search order, but its errors are those of the stages in
/// the set's own order: the lowest particle of the input named (a NaN of the field at 800 and at
/// 4321, whichever the search order meets first), a field of the wrong length, and a duplicated
/// particle as `DcPse::stencils` names it.
#[test]
fn derivatives_name_the_particle_in_the_inputs_order() {
    let pts = sample::uniform_random::<2>(6000, [0.0; 2], [1.0; 2], 93).unwrap();
    let set = ParticleSet::new(pts.clone(), vec![Iso::new(1.0).unwrap(); pts.len()]).unwrap();
    let d = DcPse::new(2).unwrap();
    let ops = Derivative::<2>::gradient();
    let mut u: Vec<f64> = pts.iter().map(|x| x[0] * x[1]).collect();
    assert!(d.derivatives(&set, &ops, &u, None).is_ok());
    u[4321] = f64::NAN;
    u[800] = f64::INFINITY;
    match d.derivatives(&set, &ops, &u, None) {
        Err(Error::NonFinite { index, .. }) => assert_eq!(index, 800),
        other => panic!("expected a non-finite value, got {other:?}"),
    }
    let e = d.derivatives(&set, &ops, &u[..5999], None).unwrap_err();
    assert!(matches!(e, Error::LengthMismatch { expected: 6000, found: 5999, .. }), "{e}");
    let mut dup = pts.clone();
    dup[4000] = dup[17];
    let set = ParticleSet::new(dup, vec![Iso::new(1.0).unwrap(); pts.len()]).unwrap();
    let want = d.stencils(&set, &ops, None).unwrap_err().to_string();
    let got = d.derivatives(&set, &ops, &vec![1.0; pts.len()], None).unwrap_err().to_string();
    assert_eq!(got, want);
    assert!(got.contains("17") && got.contains("4000"), "{got}");
}
