//! Hard cases: extreme anisotropy, exactly-determined stencils, large offsets and extreme scales,
//! particles pushed at the walls, and bitwise determinism of the energy. Each case states what it
//! expects: an accurate result (a bound) or a typed error naming the particle.

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::monitor::{FieldSample, GradientAligned, Monitor, Resolution};
use aniso_particles::neighbors::local_spacing;
use aniso_particles::optim::{Backtracking, LineSearch, Objective};
use aniso_particles::organize::{Morse, PairEnergy};
use aniso_particles::prelude::*;
use rand::Rng;

/// Max relative error of the order-2 gradient of a random quadratic on `set`.
fn gradient_exactness<M: Kernel<2>>(set: &ParticleSet<2, M>, support: f64, widen: bool) -> Result<f64> {
    let mut d = DcPse::with_profile(2, Profile::with_expected_support(2, support)?)?;
    if widen {
        d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 30 };
    }
    let st = d.stencils(set, &Derivative::gradient(), None)?;
    let (a, b, c, e) = (0.7, -1.3, 0.4, 2.1);
    let u: Vec<f64> =
        set.positions().iter().map(|p| a * p[0] * p[0] + b * p[0] * p[1] + c * p[1] * p[1] + e * p[0]).collect();
    let gx = st.stencils[0].apply_vec(&u)?;
    let mut worst: f64 = 0.0;
    let mut scale: f64 = 0.0;
    for (p, g) in set.positions().iter().zip(&gx) {
        let exact = 2.0 * a * p[0] + b * p[1] + e;
        worst = worst.max((g - exact).abs());
        scale = scale.max(exact.abs());
    }
    Ok(worst / scale)
}

/// Anisotropy 1, 10, 100: exact to 1e-8. Anisotropy 1000 (a needle 1000 times longer than wide):
/// either exact, after the opt-in fallback widens the needles, or a typed error naming a particle.
#[test]
fn anisotropy_ratios_up_to_1000() {
    let (pts, h) = sample::distorted_grid::<2>(30, 0.0, 1.0, 0.25, 1).unwrap();
    for ratio in [1.0, 10.0, 100.0] {
        let t = sample::random_tensors::<2>(pts.len(), 1.5 * h, ratio, 2).unwrap();
        let set = ParticleSet::new(pts.clone(), t).unwrap();
        let err = gradient_exactness(&set, 20.0, true).unwrap();
        assert!(err < 1e-8, "ratio {ratio}: relative error {err:e}");
    }
    let t = sample::random_tensors::<2>(pts.len(), 1.5 * h, 1000.0, 3).unwrap();
    let set = ParticleSet::new(pts.clone(), t).unwrap();
    match gradient_exactness(&set, 20.0, false) {
        Ok(err) => assert!(err < 1e-6, "ratio 1000 without fallback: {err:e}"),
        Err(Error::TooFewNeighbors { .. }) | Err(Error::RankDeficient { .. }) => {}
        Err(e) => panic!("unexpected error {e}"),
    }
    let err = gradient_exactness(&set, 20.0, true).unwrap();
    assert!(err < 1e-6, "ratio 1000 with the widening fallback: {err:e}");
}

/// A particle with exactly as many neighbours as monomials (a square moment system): still exact.
#[test]
fn exactly_the_basis_size_of_neighbours() {
    // Particle 0 at the origin, five neighbours in general position within the cut-off, all
    // others far away; order-2 gradient, basis of 5 monomials.
    let mut pts = vec![[0.0, 0.0], [0.3, 0.05], [-0.2, 0.25], [0.1, -0.3], [-0.25, -0.15], [0.05, 0.2]];
    for i in 0..40 {
        pts.push([5.0 + 0.1 * (i % 7) as f64, 5.0 + 0.13 * (i / 7) as f64]);
    }
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(0.4).unwrap()).unwrap();
    let list = NeighborList::gather(&set, 1.0, None).unwrap();
    assert_eq!(list.row(0).len(), 5);
    let d = DcPse::with_radius(2, 1.0).unwrap();
    // Only particle 0's row is checked: a list with every other row given the far cluster.
    let rows: Vec<Vec<u32>> =
        (0..set.len())
            .map(|p| {
                if p == 0 { list.row(0).to_vec() } else { (0..set.len() as u32).filter(|&q| q as usize != p).collect() }
            })
            .collect();
    let list = std::sync::Arc::new(NeighborList::from_rows(&rows, set.len()).unwrap());
    let st = d.stencils_on(&set, list, &Derivative::gradient(), None).unwrap();
    let u: Vec<f64> = set.positions().iter().map(|p| 3.0 * p[0] - p[1] + p[0] * p[1] + 0.5 * p[1] * p[1]).collect();
    let g = st.apply_all(&u).unwrap();
    assert!((g[0][0] - 3.0).abs() < 1e-10 && (g[1][0] + 1.0).abs() < 1e-10, "{} {}", g[0][0], g[1][0]);
}

/// Coordinates offset by 10⁶ with spacing 10⁻³: the reference coordinates are differences, so
/// the gradient of a quadratic stays exact to rounding in the differences (about 10⁻⁷ relative).
#[test]
fn large_offsets() {
    let (pts, h) = sample::distorted_grid::<2>(20, 0.0, 0.02, 0.25, 4).unwrap();
    let shifted: Vec<[f64; 2]> = pts.iter().map(|p| [p[0] + 1e6, p[1] - 1e6]).collect();
    let set = ParticleSet::with_uniform_metric(shifted.clone(), Iso::new(h).unwrap()).unwrap();
    let mut d = DcPse::with_profile(2, Profile::with_expected_support(2, 20.0).unwrap()).unwrap();
    d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 20 };
    let st = d.stencils(&set, &Derivative::gradient(), None).unwrap();
    // u = (x − 10⁶)² + 3 (y + 10⁶) evaluated in local coordinates, as a user with offset data would.
    let u: Vec<f64> = pts.iter().map(|p| p[0] * p[0] + 3.0 * p[1]).collect();
    let g = st.apply_all(&u).unwrap();
    for (i, p) in pts.iter().enumerate() {
        assert!((g[0][i] - 2.0 * p[0]).abs() < 1e-6 * 2.0 * 0.02 + 1e-6, "dx at {i}: {}", g[0][i]);
        assert!((g[1][i] - 3.0).abs() < 3e-6, "dy at {i}: {}", g[1][i]);
    }
}

/// Spacings of 10⁻⁹ and 10⁶: DC-PSE is scale invariant, so the scaled derivative of the same
/// polynomial agrees with the unit-spacing one to rounding.
#[test]
fn extreme_spacings_are_scale_invariant() {
    let (pts, h) = sample::distorted_grid::<2>(15, 0.0, 1.0, 0.25, 5).unwrap();
    let t = sample::random_tensors::<2>(pts.len(), 1.5 * h, 5.0, 6).unwrap();
    let mut d = DcPse::with_profile(2, Profile::with_expected_support(2, 24.0).unwrap()).unwrap();
    d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 20 };
    let parts = |set: &ParticleSet<2, Tensor<2>>, u: &[f64]| {
        let st = d.stencils(set, &[Derivative::laplacian(), Derivative::dx()], None).unwrap();
        (st.stencils[0].apply_vec(u).unwrap(), st.stencils[1].apply_vec(u).unwrap())
    };
    let set = ParticleSet::new(pts.clone(), t.clone()).unwrap();
    let u: Vec<f64> = pts.iter().map(|p| (p[0] * 2.0).sin() * p[1]).collect();
    let (lap1, dx1) = parts(&set, &u);
    for s in [1e-9, 1e6] {
        let sp: Vec<[f64; 2]> = pts.iter().map(|p| [p[0] * s, p[1] * s]).collect();
        let st: Vec<Tensor<2>> = t.iter().map(|m| m.scaled(s)).collect();
        let set = ParticleSet::new(sp, st).unwrap();
        // The same field on the scaled points: ∂x scales as 1/s, the Laplacian as 1/s².
        let (lap, dx) = parts(&set, &u);
        for i in 0..pts.len() {
            let (a, b) = (lap[i] * s * s, dx[i] * s);
            assert!(
                (a - lap1[i]).abs() <= 1e-7 * (1.0 + lap1[i].abs()),
                "×{s:e}, particle {i}: lap {a} vs {}",
                lap1[i]
            );
            assert!((b - dx1[i]).abs() <= 1e-7 * (1.0 + dx1[i].abs()), "×{s:e}, particle {i}: dx {b} vs {}", dx1[i]);
        }
    }
}

/// A huge step out of the box: the line search's trial points are projected, so every accepted
/// point lies in the box (walls) and nothing is NaN.
#[test]
fn particles_pushed_out_of_the_box_are_projected() {
    let (pts, h) = sample::distorted_grid::<2>(12, 0.0, 1.0, 0.2, 7).unwrap();
    let metrics = vec![Iso::new(h).unwrap(); pts.len()];
    let set = ParticleSet::new(pts.clone(), metrics.clone()).unwrap();
    let pairs = NeighborList::gather(&set, 2.6, None).unwrap().symmetrized().unwrap();
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let mut e = PairEnergy::new(&metrics, &pairs, Some(&domain), Morse::new(2.0).unwrap(), 1e9).unwrap();
    let x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
    let mut g = vec![0.0; x.len()];
    let f0 = e.value_and_gradient(&x, &mut g);
    // A direction that pushes every particle 10 box lengths to the right.
    let d: Vec<f64> = (0..x.len()).map(|i| if i % 2 == 0 { 10.0 } else { 0.0 }).collect();
    let (mut xn, mut gn) = (vec![0.0; x.len()], vec![0.0; x.len()]);
    let r = Backtracking::default().search(&mut e, &x, f0, &g, &d, 1.0, f64::INFINITY, &mut xn, &mut gn);
    assert!(xn.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)), "a trial point left the box");
    if r.accepted {
        assert!(r.value < f0);
    }
}

/// The energy and its gradient are bitwise identical with 1 and 2 threads.
#[test]
fn energy_is_deterministic_across_thread_counts() {
    let run = |threads| {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| {
            let (pts, h) = sample::distorted_grid::<3>(14, 0.0, 1.0, 0.3, 8).unwrap();
            let t = sample::random_tensors::<3>(pts.len(), 1.1 * h, 4.0, 9).unwrap();
            let set = ParticleSet::new(pts.clone(), t.clone()).unwrap();
            let pairs = NeighborList::gather(&set, 2.6, None).unwrap().symmetrized().unwrap();
            let mut e = PairEnergy::new(&t, &pairs, None, Morse::new(2.0).unwrap(), 0.3).unwrap();
            let x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
            let mut g = vec![0.0; x.len()];
            let f = e.value_and_gradient(&x, &mut g);
            (f.to_bits(), g.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
        })
    };
    assert!(run(1) == run(2), "energy differs between 1 and 2 threads");
}

/// The fallback chain widen → lower the order → fail, on a lattice whose cut-off reaches only the
/// four axis neighbours (too few for the 5 monomials of an order-2 gradient, enough for the 2 of
/// order 1).
#[test]
fn widen_then_lower_the_order_then_fail() {
    let n = 12;
    let pts: Vec<[f64; 2]> = (0..n * n).map(|i| [(i % n) as f64, (i / n) as f64]).collect();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(1.0).unwrap()).unwrap();
    let mut d = DcPse::with_radius(2, 1.2).unwrap();
    let linear: Vec<f64> = set.positions().iter().map(|p| 2.0 * p[0] - 3.0 * p[1] + 1.0).collect();
    let quad: Vec<f64> = set.positions().iter().map(|p| p[0] * p[0] + p[0] * p[1]).collect();

    // No widening allowed and no lowering: the typed error of the first particle.
    d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 0 };
    let e = d.stencils(&set, &Derivative::gradient(), None).unwrap_err();
    assert!(matches!(e, Error::TooFewNeighbors { particle: 0, found: 2, needed: 5 }), "{e}");

    // No widening, lowering to order 1: every particle lowered, exact on linear fields.
    d.fallback = SupportFallback::WidenThenLower { factor: 1.5, max_rounds: 0, min_order: 1 };
    let st = d.stencils(&set, &Derivative::gradient(), None).unwrap();
    assert_eq!(st.diagnostics.lowered.len(), set.len());
    assert!(st.diagnostics.lowered.iter().all(|&(_, o)| o == 1));
    let g = st.apply_all(&linear).unwrap();
    assert!(g[0].iter().all(|v| (v - 2.0).abs() < 1e-12) && g[1].iter().all(|v| (v + 3.0).abs() < 1e-12));

    // Widening first: nothing needs lowering, and the stencils are order 2 (exact on quadratics).
    d.fallback = SupportFallback::WidenThenLower { factor: 1.5, max_rounds: 4, min_order: 1 };
    let st = d.stencils(&set, &Derivative::gradient(), None).unwrap();
    assert!(st.diagnostics.lowered.is_empty() && !st.diagnostics.widened.is_empty());
    let gx = st.stencils[0].apply_vec(&quad).unwrap();
    for (p, v) in set.positions().iter().zip(&gx) {
        assert!((v - (2.0 * p[0] + p[1])).abs() < 1e-8, "{p:?}: {v}");
    }

    // A Laplacian (degree 2) cannot be lowered below what 4 neighbours support at order 1 (the 5
    // monomials of degrees 1–2): the error names the lowest particle after lowering fails.
    d.fallback = SupportFallback::WidenThenLower { factor: 1.5, max_rounds: 0, min_order: 1 };
    let e = d.stencils(&set, &[Derivative::laplacian()], None).unwrap_err();
    assert!(matches!(e, Error::TooFewNeighbors { particle: 0, .. }), "{e}");
    // A bad min_order is a parameter error.
    d.fallback = SupportFallback::WidenThenLower { factor: 1.5, max_rounds: 0, min_order: 3 };
    assert!(matches!(d.stencils(&set, &Derivative::gradient(), None), Err(Error::InvalidParameter { .. })));
}

/// Nearly collinear neighbourhoods (a line with random transverse jitter ε times the spacing):
/// accurate while the condition estimate stays below the bound, a typed `RankDeficient` naming the
/// particle past it; never a silent loss of accuracy.
#[test]
fn nearly_collinear_neighbourhoods() {
    let mut r = crate::common::rng(4);
    let jitter: Vec<f64> = (0..60).map(|_| r.random::<f64>() - 0.5).collect();
    let mut outcomes = Vec::new();
    for eps in [1.0, 1e-2, 1e-4, 1e-7, 0.0] {
        let pts: Vec<[f64; 2]> = (0..60).map(|i| [i as f64 * 0.01, 0.5 + 0.01 * eps * jitter[i]]).collect();
        let set = ParticleSet::with_uniform_metric(pts, Iso::new(0.04).unwrap()).unwrap();
        let d = DcPse::with_radius(2, 2.5).unwrap();
        match d.stencils(&set, &Derivative::gradient(), None) {
            Ok(st) => {
                let u: Vec<f64> = set.positions().iter().map(|p| p[0] * p[0] + 3.0 * p[1]).collect();
                let g = st.apply_all(&u).unwrap();
                let cond = st.diagnostics.summary(1).cond_max;
                assert!(cond <= d.max_condition);
                // Rounding in the solve grows with the condition number.
                let tol = (1e-15 * cond).max(1e-10);
                let worst = set
                    .positions()
                    .iter()
                    .zip(g[0].iter().zip(&g[1]))
                    .fold(0.0f64, |a, (p, (gx, gy))| a.max((gx - 2.0 * p[0]).abs()).max((gy - 3.0).abs()));
                println!("ε {eps:e}: accurate, worst error {worst:.1e}, cond {cond:.2e}");
                assert!(worst < tol, "ε {eps}: {worst:e} > {tol:e}");
                outcomes.push(true);
            }
            Err(Error::RankDeficient { particle, condition, .. }) => {
                println!("ε {eps:e}: RankDeficient at particle {particle}, cond {condition:.2e}");
                assert!(condition.is_nan() || condition > d.max_condition, "ε {eps}");
                outcomes.push(false);
            }
            Err(e) => panic!("ε {eps}: unexpected {e}"),
        }
    }
    // Jitter of the spacing's size is benign; exactly collinear is always the typed error.
    assert!(outcomes[0] && !outcomes[4], "{outcomes:?}");
}

/// Clustered particles: a lattice of spacing 0.05 where ten nodes are replaced by tight clusters of
/// 8 particles (spread 10⁻⁶), each particle with its smoothing length from its local spacing and the
/// opt-in widening. Cluster members see their mates, lattice particles see clusters as near
/// duplicates; the order-2 gradient stays exact on quadratics to the rounding the 10⁻⁶-wide
/// moment systems allow (differences of coordinates near 1 lose 6 digits).
#[test]
fn clustered_particles() {
    let mut r = crate::common::rng(9);
    let mut pts = Vec::new();
    for i in 0..400 {
        let c = [0.05 * (i % 20) as f64, 0.05 * (i / 20) as f64];
        if i % 41 == 7 {
            for _ in 0..8 {
                pts.push([c[0] + 1e-6 * r.random::<f64>(), c[1] + 1e-6 * r.random::<f64>()]);
            }
        } else {
            pts.push(c);
        }
    }
    let h = local_spacing(&pts).unwrap();
    let set = ParticleSet::new(pts, h.iter().map(|&h| Iso::new(h).unwrap()).collect()).unwrap();
    let mut d = DcPse::with_profile(2, Profile::with_expected_support(2, 20.0).unwrap()).unwrap();
    d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 20 };
    let st = d.stencils(&set, &Derivative::gradient(), None).unwrap();
    let cond = st.diagnostics.summary(1).cond_max;
    let u: Vec<f64> = set.positions().iter().map(|p| p[0] * p[0] - p[0] * p[1]).collect();
    let g = st.stencils[0].apply_vec(&u).unwrap();
    let worst = set.positions().iter().zip(&g).fold(0.0f64, |a, (p, v)| a.max((v - (2.0 * p[0] - p[1])).abs()));
    println!("clusters: worst error {worst:.2e}, cond {cond:.2e}, {} widened", st.diagnostics.widened.len());
    assert!(worst < 1e-7, "worst {worst:e}, cond {cond:e}");
}

/// A gradient that flips sign across a ridge gives the same tensor on both sides: the monitor
/// depends on the direction of ∇u only up to sign (Eqs. 20–25), so a ridge has no seam.
#[test]
fn gradient_sign_flip_gives_the_same_tensor() {
    let res = Resolution::new(0.001, 0.2, 2.0).unwrap();
    let pts: Vec<[f64; 2]> = (0..50).map(|i| [0.02 * i as f64, 0.3]).collect();
    let grad: Vec<[f64; 2]> = (0..50).map(|i| [3.0 + 0.1 * i as f64, -1.0 - 0.05 * i as f64]).collect();
    let flipped: Vec<[f64; 2]> = grad.iter().map(|g| [-g[0], -g[1]]).collect();
    let vals = vec![1.0; pts.len()];
    let s =
        FieldSample { positions: &pts, values: &vals, gradient: &grad, hessian: None, domain: None, smoothing: None };
    let m = GradientAligned::new(res, 10.0).unwrap();
    let a = m.resolution(&s).unwrap();
    let b = m.resolution(&FieldSample { gradient: &flipped, ..s }).unwrap();
    for (x, y) in a.iter().zip(&b) {
        let (tx, ty) = (x.smoothing_tensor(), y.smoothing_tensor());
        // Axes may flip sign; the metric T Tᵀ may not.
        assert!((tx * tx.transpose() - ty * ty.transpose()).norm() <= 1e-14 * (tx * tx.transpose()).norm());
    }
}
