//! The particle energy's gradient equals central finite differences (METHOD §6.2), 2D and 3D,
//! isotropic and anisotropic, in a box and periodic; the potential has its minimum at s = 1.

use aniso_particles::neighbors::PeriodicBox;
use aniso_particles::optim::Objective;
use aniso_particles::organize::{Morse, PairEnergy};
use aniso_particles::prelude::*;
use nalgebra::Const;
use rand::Rng;

fn check<const D: usize, M: LocalMetric<D>>(set: &ParticleSet<D, M>, domain: Option<&PeriodicBox<D>>, label: &str)
where
    Const<D>: SpaceDim<D>,
{
    let morse = Morse::new(2.0).unwrap();
    let pairs = NeighborList::gather(set, 2.0 * 1.3, domain).unwrap().symmetrized().unwrap();
    assert!(pairs.is_symmetric() && pairs.nnz() > 4 * set.len(), "{label}: {} pairs", pairs.nnz());
    let mut e = PairEnergy::new(set.metrics(), &pairs, domain, morse, 0.3).unwrap();
    let x: Vec<f64> = set.positions().iter().flat_map(|p| p.iter().copied()).collect();
    let mut g = vec![0.0; x.len()];
    let w = e.value_and_gradient(&x, &mut g);
    assert!(w.is_finite());
    let mut fd = vec![0.0; x.len()];
    let mut scratch = vec![0.0; x.len()];
    let h = 1e-7;
    for i in 0..x.len() {
        let mut xp = x.clone();
        xp[i] += h;
        let fp = e.value_and_gradient(&xp, &mut scratch);
        xp[i] -= 2.0 * h;
        let fm = e.value_and_gradient(&xp, &mut scratch);
        fd[i] = (fp - fm) / (2.0 * h);
    }
    let diff = g.iter().zip(&fd).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    let gn = g.iter().map(|a| a * a).sum::<f64>().sqrt();
    assert!(diff <= 1e-6 * gn, "{label}: |g − g_fd| / |g| = {:e}", diff / gn);
}

fn random_points<const D: usize>(n: usize, seed: u64) -> Vec<[f64; D]> {
    let mut r = crate::common::rng(seed);
    (0..n).map(|_| std::array::from_fn(|_| r.random::<f64>())).collect()
}

#[test]
fn potential_shape() {
    let m = Morse::new(2.0).unwrap();
    assert!((Morse::untruncated(0.0) - 1.0).abs() < 1e-12);
    assert!((Morse::untruncated(1.0) + 0.2 * 2.5f64.powi(-4)).abs() < 1e-12);
    // Minimum of the untruncated potential at s = 1: V'(1) = 0.
    let d = (Morse::untruncated(1.0 + 1e-6) - Morse::untruncated(1.0 - 1e-6)) / 2e-6;
    assert!(d.abs() < 1e-9, "V'(1) = {d}");
    // Shifted force: value and slope vanish at the cut-off.
    let (v, dv) = m.eval(2.0 - 1e-9);
    assert!(v.abs() < 1e-9 && dv.abs() < 1e-8);
    assert!(Morse::new(1.0).is_err() && Morse::new(f64::NAN).is_err());
}

#[test]
fn gradient_matches_finite_differences_2d() {
    let pts = random_points::<2>(150, 1);
    let iso: Vec<Iso> = (0..150).map(|i| Iso::new(0.05 + 0.03 * ((i * 7 % 11) as f64 / 11.0)).unwrap()).collect();
    check(&ParticleSet::new(pts.clone(), iso).unwrap(), None, "2D iso");
    let t = sample::random_tensors::<2>(150, 0.06, 6.0, 2).unwrap();
    check(&ParticleSet::new(pts.clone(), t.clone()).unwrap(), None, "2D aniso");
    let b = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    check(&ParticleSet::new(pts, t).unwrap(), Some(&b), "2D aniso periodic");
}

#[test]
fn gradient_matches_finite_differences_3d() {
    let pts = random_points::<3>(200, 3);
    let iso: Vec<Iso> = (0..200).map(|i| Iso::new(0.12 + 0.05 * ((i * 5 % 7) as f64 / 7.0)).unwrap()).collect();
    check(&ParticleSet::new(pts.clone(), iso).unwrap(), None, "3D iso");
    let t = sample::random_tensors::<3>(200, 0.13, 5.0, 4).unwrap();
    check(&ParticleSet::new(pts, t).unwrap(), None, "3D aniso");
}
