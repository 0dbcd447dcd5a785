//! Property-based tests (proptest) over random particle sets, tensors and multi-indices:
//! polynomial exactness, symmetric neighbour lists, and finite-difference checks of the energy.

use aniso_particles::dcpse::{SupportFallback, of_degree};
use aniso_particles::optim::Objective;
use aniso_particles::organize::{Morse, PairEnergy};
use aniso_particles::prelude::*;
use proptest::prelude::*;

use crate::common::Poly;

proptest! {
    // A fixed seed (the same cases on every run and machine) and no regression files written into
    // the repository.
    #![proptest_config(ProptestConfig {
        cases: 24,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261212),
        failure_persistence: None,
        .. ProptestConfig::default()
    })]

    /// Any derivative of degree 1–3 at any order 1–3 reproduces polynomials of degree |β| + r − 1,
    /// on random distorted sets with random tensors.
    #[test]
    fn exactness_for_random_operators(seed in 0u64..10_000, deg in 1usize..=3, which in 0usize..10, order in 1usize..=3, ratio in 1.0f64..8.0) {
        let betas = of_degree::<2>(deg);
        let beta = betas[which % betas.len()];
        let (pts, h) = sample::distorted_grid::<2>(14, 0.0, 1.0, 0.3, seed).unwrap();
        let t = sample::random_tensors::<2>(pts.len(), 1.2 * h, ratio, seed + 1).unwrap();
        let set = ParticleSet::new(pts, t).unwrap();
        let op = Derivative::of(beta);
        let m = op.basis(order, true).unwrap().len();
        let mut d = DcPse::with_profile(order, Profile::with_expected_support(2, 2.5 * m as f64 + 8.0).unwrap()).unwrap();
        d.fallback = SupportFallback::Widen { factor: 1.3, max_rounds: 30 };
        let st = d.stencils(&set, std::slice::from_ref(&op), None).unwrap();
        let poly = Poly::<2>::random(deg + order - 1, seed + 2);
        let u: Vec<f64> = set.positions().iter().map(|x| poly.eval(x)).collect();
        let exact: Vec<f64> = set.positions().iter().map(|x| poly.derivative(&beta, x)).collect();
        let got = st.stencils[0].apply_vec(&u).unwrap();
        let scale = exact.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(1.0);
        let err = got.iter().zip(&exact).fold(0.0f64, |a, (g, e)| a.max((g - e).abs())) / scale;
        prop_assert!(err < 1e-8, "{beta} order {order}: {err:e}");
    }

    /// Symmetric lists are symmetric and contained in the gather list, for random metrics.
    #[test]
    fn symmetric_lists(seed in 0u64..10_000, ratio in 1.0f64..20.0, cutoff in 0.5f64..3.0) {
        let (pts, h) = sample::distorted_grid::<2>(16, 0.0, 1.0, 0.45, seed).unwrap();
        let t = sample::random_tensors::<2>(pts.len(), h, ratio, seed + 7).unwrap();
        let set = ParticleSet::new(pts, t).unwrap();
        let s = NeighborList::symmetric(&set, cutoff, None).unwrap();
        let g = NeighborList::gather(&set, cutoff, None).unwrap();
        prop_assert!(s.is_symmetric());
        for p in 0..set.len() {
            prop_assert!(s.row(p).iter().all(|q| g.row(p).binary_search(q).is_ok()));
        }
        let u = g.symmetrized().unwrap();
        prop_assert!(u.is_symmetric() && u.nnz() >= g.nnz());
    }

    /// The energy gradient equals central differences on random sets and tensors (3 random
    /// coordinates checked per case).
    #[test]
    fn energy_gradient(seed in 0u64..10_000, ratio in 1.0f64..6.0) {
        let (pts, h) = sample::distorted_grid::<2>(10, 0.0, 1.0, 0.45, seed).unwrap();
        let t = sample::random_tensors::<2>(pts.len(), 1.1 * h, ratio, seed + 3).unwrap();
        let set = ParticleSet::new(pts.clone(), t.clone()).unwrap();
        let pairs = NeighborList::gather(&set, 2.6, None).unwrap().symmetrized().unwrap();
        let mut e = PairEnergy::new(&t, &pairs, None, Morse::new(2.0).unwrap(), 0.3).unwrap();
        let x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        let mut g = vec![0.0; x.len()];
        e.value_and_gradient(&x, &mut g);
        let gmax = g.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let mut scratch = vec![0.0; x.len()];
        for k in 0..3 {
            let i = ((seed as usize).wrapping_mul(2654435761) + 97 * k) % x.len();
            let mut xp = x.clone();
            xp[i] += 1e-7;
            let fp = e.value_and_gradient(&xp, &mut scratch);
            xp[i] -= 2e-7;
            let fm = e.value_and_gradient(&xp, &mut scratch);
            let fd = (fp - fm) / 2e-7;
            prop_assert!((fd - g[i]).abs() <= 1e-6 * gmax.max(1e-12), "coordinate {i}: {fd} vs {}", g[i]);
        }
    }
}
