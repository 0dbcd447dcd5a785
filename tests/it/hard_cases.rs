//! Hard cases: extreme anisotropy, exactly-determined stencils, large offsets and extreme scales,
//! particles pushed at the walls, and bitwise determinism of the energy. Each case states what it
//! expects: an accurate result (a bound) or a typed error naming the particle.

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::optim::{Backtracking, LineSearch, Objective};
use aniso_particles::organize::{Morse, PairEnergy};
use aniso_particles::prelude::*;

/// Max relative error of the order-2 gradient of a random quadratic on `set`.
fn gradient_exactness<M: LocalMetric<2>>(set: &ParticleSet<2, M>, support: f64, widen: bool) -> Result<f64> {
    let mut d = DcPse::with_kernel(2, Kernel::with_expected_support(2, support)?)?;
    if widen {
        d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 30 };
    }
    let st = d.stencils(set, &Operator::gradient(), None)?;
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
    let d = DcPse::new(2, 1.0).unwrap();
    // Only particle 0's row is checked: a list with every other row given the far cluster.
    let rows: Vec<Vec<u32>> =
        (0..set.len())
            .map(|p| {
                if p == 0 { list.row(0).to_vec() } else { (0..set.len() as u32).filter(|&q| q as usize != p).collect() }
            })
            .collect();
    let list = std::sync::Arc::new(NeighborList::from_rows(&rows, set.len()).unwrap());
    let st = d.stencils_on(&set, list, &Operator::gradient(), None).unwrap();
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
    let mut d = DcPse::with_kernel(2, Kernel::with_expected_support(2, 20.0).unwrap()).unwrap();
    d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 20 };
    let st = d.stencils(&set, &Operator::gradient(), None).unwrap();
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
    let mut d = DcPse::with_kernel(2, Kernel::with_expected_support(2, 24.0).unwrap()).unwrap();
    d.fallback = SupportFallback::Widen { factor: 1.5, max_rounds: 20 };
    let parts = |set: &ParticleSet<2, Tensor<2>>, u: &[f64]| {
        let st = d.stencils(set, &[Operator::laplacian(), Operator::dx()], None).unwrap();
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
