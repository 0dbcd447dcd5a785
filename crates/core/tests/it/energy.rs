//! The particle energy's gradient equals central finite differences (METHOD §6.2), 2D and 3D,
//! isotropic and anisotropic, in a box and periodic, with both pair weights; the potential has its
//! minimum at s = 1; the two weights agree on isotropic sets and the volume weight is the
//! isotropic energy of the reference space.

use aniso_particles::neighbors::PeriodicBox;
use aniso_particles::optim::Objective;
use aniso_particles::organize::{Morse, PairEnergy, PairWeight, Walls};
use aniso_particles::prelude::*;
use nalgebra::Const;
use rand::Rng;

fn check<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, domain: Option<&PeriodicBox<D>>, label: &str)
where
    Const<D>: SpaceDim<D>,
{
    for w in [PairWeight::Volume, PairWeight::Directional] {
        check_weight(set, domain, w, Walls::Free, &format!("{label}, {w:?}"));
    }
}

fn check_weight<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    domain: Option<&PeriodicBox<D>>,
    weight: PairWeight,
    walls: Walls,
    label: &str,
) where
    Const<D>: SpaceDim<D>,
{
    let morse = Morse::new(2.0).unwrap();
    let pairs = NeighborList::gather(set, 2.0 * 1.3, domain).unwrap().symmetrized().unwrap();
    assert!(pairs.is_symmetric() && pairs.nnz() > 4 * set.len(), "{label}: {} pairs", pairs.nnz());
    let mut e =
        PairEnergy::new(set.metrics(), &pairs, domain, morse, 0.3).unwrap().with_weight(weight).with_walls(walls);
    assert_eq!((e.weight(), e.walls()), (weight, walls));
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

/// The mirror-wall energy's gradient is exact too: random particles in a box (many within reach of
/// a wall, some of an edge or a corner), 2D and 3D, isotropic and anisotropic, walls on every axis
/// and on one.
#[test]
fn mirror_wall_gradient_matches_finite_differences() {
    let pts = random_points::<2>(150, 41);
    let iso: Vec<Iso> = (0..150).map(|i| Iso::new(0.05 + 0.03 * ((i * 7 % 11) as f64 / 11.0)).unwrap()).collect();
    let t = sample::random_tensors::<2>(150, 0.06, 6.0, 42).unwrap();
    let walls = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let strip = PeriodicBox::new([0.0; 2], [1.0; 2], [true, false]).unwrap();
    for w in [PairWeight::Volume, PairWeight::Directional] {
        let iso_set = ParticleSet::new(pts.clone(), iso.clone()).unwrap();
        check_weight(&iso_set, Some(&walls), w, Walls::Mirror, &format!("2D iso box, {w:?}"));
        let aniso = ParticleSet::new(pts.clone(), t.clone()).unwrap();
        check_weight(&aniso, Some(&walls), w, Walls::Mirror, &format!("2D aniso box, {w:?}"));
        check_weight(&aniso, Some(&strip), w, Walls::Mirror, &format!("2D aniso strip, {w:?}"));
    }
    let pts = random_points::<3>(200, 43);
    let t = sample::random_tensors::<3>(200, 0.13, 5.0, 44).unwrap();
    let walls = PeriodicBox::new([0.0; 3], [1.0; 3], [false; 3]).unwrap();
    let set = ParticleSet::new(pts, t).unwrap();
    check_weight(&set, Some(&walls), PairWeight::Volume, Walls::Mirror, "3D aniso box");
}

/// With mirror walls a cell-centred lattice in a box is the infinite lattice seen from inside:
/// every particle, at a wall, an edge or a corner as much as in the middle, has zero gradient (to
/// rounding) and the energy per particle of the periodic lattice. With free walls the wall layer
/// is out of equilibrium (a force normal to the wall).
#[test]
fn mirror_walls_make_a_boxed_lattice_the_periodic_one() {
    fn run<const D: usize>(n: usize)
    where
        Const<D>: SpaceDim<D>,
    {
        let h = 1.0 / n as f64;
        let pts: Vec<[f64; D]> = (0..n.pow(D as u32))
            .map(|i| std::array::from_fn(|k| ((i / n.pow(k as u32)) % n) as f64 * h + 0.5 * h))
            .collect();
        // The potential's minimum at the lattice spacing, a little compressed so the lattice is
        // under pressure (as a set is while insertion fills it).
        let metrics = vec![Iso::new(1.1 * h).unwrap(); pts.len()];
        let set = ParticleSet::new(pts.clone(), metrics.clone()).unwrap();
        let x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        let eval = |b: &PeriodicBox<D>, walls: Walls| {
            let periodic = b.periodic()[0].then_some(b);
            let list = NeighborList::gather(&set, 2.0 * 1.1 * 1.3, periodic).unwrap().symmetrized().unwrap();
            let mut e =
                PairEnergy::new(&metrics, &list, Some(b), Morse::new(2.0).unwrap(), 0.3).unwrap().with_walls(walls);
            let mut g = vec![0.0; x.len()];
            let v = e.value_and_gradient(&x, &mut g);
            (v, g)
        };
        let boxed = PeriodicBox::new([0.0; D], [1.0; D], [false; D]).unwrap();
        let torus = PeriodicBox::fully_periodic([0.0; D], [1.0; D]).unwrap();
        let (vp, gp) = eval(&torus, Walls::Free);
        let (vm, gm) = eval(&boxed, Walls::Mirror);
        let (_, gf) = eval(&boxed, Walls::Free);
        let scale = vp.abs() / pts.len() as f64 / h;
        let gmax = gm.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        assert!(gp.iter().all(|g| g.abs() <= 1e-10 * scale), "{D}D: the periodic lattice is not in equilibrium");
        assert!(gmax <= 1e-10 * scale, "{D}D mirror: largest gradient component {gmax:e} (scale {scale:e})");
        assert!((vm - vp).abs() <= 1e-10 * vp.abs(), "{D}D mirror: energy {vm} against the periodic lattice's {vp}");
        // Free walls: the layer at x_0 = h/2 feels a force normal to the wall.
        let layer: Vec<usize> =
            (0..pts.len()).filter(|&p| pts[p][0] < h && (1..D).all(|k| pts[p][k] > 0.3 && pts[p][k] < 0.7)).collect();
        assert!(!layer.is_empty());
        for &p in &layer {
            assert!(gf[p * D].abs() > 1e-3 * scale, "{D}D free: wall particle {p} has gradient {} along x", gf[p * D]);
        }
    }
    run::<2>(20);
    run::<3>(10);
}

/// The two weights give the same energy and gradient on isotropic particles (both `h_p²`), and
/// different ones on anisotropic particles; the volume weight of an affinely mapped isotropic set
/// is the isotropic energy times `(det A)^{2/D}`: in the reference space it is the isotropic energy.
#[test]
fn weights_agree_on_isotropic_sets_and_the_volume_weight_is_affine_invariant() {
    let pts = random_points::<2>(300, 11);
    let iso: Vec<Iso> = (0..300).map(|i| Iso::new(0.06 + 0.02 * ((i * 3 % 5) as f64 / 5.0)).unwrap()).collect();
    let pairs = |p: &[[f64; 2]], m: &[Iso]| {
        NeighborList::gather(&ParticleSet::new(p.to_vec(), m.to_vec()).unwrap(), 2.6, None)
            .unwrap()
            .symmetrized()
            .unwrap()
    };
    let list = pairs(&pts, &iso);
    let x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
    let eval = |w: PairWeight, metrics: &[Tensor<2>], x: &[f64], list: &NeighborList| {
        let mut e = PairEnergy::new(metrics, list, None, Morse::new(2.0).unwrap(), 0.3).unwrap().with_weight(w);
        let mut g = vec![0.0; x.len()];
        let v = e.value_and_gradient(x, &mut g);
        (v, g)
    };
    let as_tensors: Vec<Tensor<2>> = iso.iter().map(|m| Tensor::<2>::isotropic(m.h()).unwrap()).collect();
    let (va, ga) = eval(PairWeight::Volume, &as_tensors, &x, &list);
    let (vb, gb) = eval(PairWeight::Directional, &as_tensors, &x, &list);
    assert!(va != 0.0 && (va - vb).abs() <= 1e-12 * va.abs(), "iso: {va} against {vb}");
    assert!(ga.iter().zip(&gb).all(|(a, b)| (a - b).abs() <= 1e-9 * (1.0 + a.abs())), "iso gradients differ");
    // Map by A = [[3, 1], [0, 0.5]] (det 1.5): positions x ↦ A x, tensors h I ↦ h A.
    let a = nalgebra::Matrix2::new(3.0, 1.0, 0.0, 0.5);
    let mapped: Vec<[f64; 2]> = pts.iter().map(|p| (a * nalgebra::Vector2::new(p[0], p[1])).into()).collect();
    let xm: Vec<f64> = mapped.iter().flat_map(|p| p.iter().copied()).collect();
    let aat = (a * a.transpose()).try_inverse().unwrap();
    let tm: Vec<Tensor<2>> = iso.iter().map(|m| Tensor::<2>::from_metric(aat / (m.h() * m.h())).unwrap()).collect();
    let (vm, _) = eval(PairWeight::Volume, &tm, &xm, &list);
    assert!((vm - 1.5 * va).abs() <= 1e-10 * va.abs(), "volume weight: {vm} against 1.5 × {va}");
    let (vd, _) = eval(PairWeight::Directional, &tm, &xm, &list);
    assert!(
        (vd - 1.5 * va).abs() > 1e-3 * va.abs(),
        "the directional weight is not affine invariant: {vd} against {}",
        1.5 * va
    );
}

/// The cause of the anisotropic runs' churn, on a scene without walls or metric gradients: a
/// periodic set of ellipses 5:1 at the density `N* = 15` asks for (a jittered lattice of spacing
/// 0.83 in the metric, no pair closer than 0.53). Minimizing the directional energy (METHOD Eq. 27)
/// compresses pairs along the short axis below the removal bound 1/2; the volume weight, the
/// isotropic energy of the reference space, keeps every pair above it.
#[test]
fn the_directional_weight_pushes_short_axis_pairs_below_the_removal_bound_and_the_volume_weight_does_not() {
    use aniso_particles::optim::{Backtracking, Lbfgs, MinimizeOptions, minimize};
    let (nx, ny) = (120, 24);
    let metric =
        Tensor::<2>::from_axes([nalgebra::Vector2::new(1.0, 0.0), nalgebra::Vector2::new(0.0, 1.0)], [0.01, 0.05])
            .unwrap();
    let mut rng = crate::common::rng(5);
    // ±0.15 in the metric, in lattice cells of the axis.
    let mut jitter = |axis: f64, n: usize| 0.15 * axis * n as f64 * (2.0 * rng.random::<f64>() - 1.0);
    let pts: Vec<[f64; 2]> = (0..nx * ny)
        .map(|i| {
            let (ix, iy) = ((i % nx) as f64, (i / nx) as f64);
            [(ix + 0.5 + jitter(0.01, nx)) / nx as f64, (iy + 0.5 + jitter(0.05, ny)) / ny as f64]
        })
        .collect();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let metrics = vec![metric; pts.len()];
    let close = |pts: &[[f64; 2]]| {
        let set = ParticleSet::new(pts.to_vec(), metrics.clone()).unwrap();
        NeighborList::gather(&set, 0.5, Some(&domain)).unwrap().nnz()
    };
    assert_eq!(close(&pts), 0, "the start has close pairs");
    let mut closed = Vec::new();
    for weight in [PairWeight::Directional, PairWeight::Volume] {
        let mut x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        for _ in 0..6 {
            let now: Vec<[f64; 2]> = x.chunks(2).map(|c| [c[0], c[1]]).collect();
            let set = ParticleSet::new(now, metrics.clone()).unwrap();
            let pairs = NeighborList::gather(&set, 2.6, Some(&domain)).unwrap().symmetrized().unwrap();
            let mut e = PairEnergy::new(&metrics, &pairs, Some(&domain), Morse::new(2.0).unwrap(), 0.3)
                .unwrap()
                .with_weight(weight);
            let opts = MinimizeOptions { max_iterations: 10, gradient_tolerance: 1e-14, value_tolerance: 0.0 };
            minimize(&mut Lbfgs::new(Backtracking::default()), &mut e, &mut x, &opts).unwrap();
        }
        let now: Vec<[f64; 2]> = x.chunks(2).map(|c| [c[0], c[1]]).collect();
        closed.push(close(&now));
    }
    assert!(closed[0] > 0, "directional: no pair below the removal bound");
    assert_eq!(closed[1], 0, "volume: {} pairs below the removal bound", closed[1]);
}

/// The energy the organizer's convergence test reads: on a uniform isotropic set it is the
/// volume-weighted energy divided by `h²` and by the number of ordered pairs of the list (every
/// pair counts alike), and it is unchanged, to rounding, when positions and tensors are mapped by
/// the same linear map (it lives in the reference space), where the weighted energy scales by
/// `det A`.
#[test]
fn the_reference_energy_is_the_mean_pair_energy_and_affine_invariant() {
    let n = 400;
    let pts = random_points::<2>(n, 23);
    let h = 0.07;
    let metrics = vec![Tensor::<2>::isotropic(h).unwrap(); n];
    let list = NeighborList::gather(&ParticleSet::new(pts.clone(), metrics.clone()).unwrap(), 2.6, None)
        .unwrap()
        .symmetrized()
        .unwrap();
    let x: Vec<f64> = pts.iter().flat_map(|p| p.iter().copied()).collect();
    let mut e = PairEnergy::new(&metrics, &list, None, Morse::new(2.0).unwrap(), 0.3).unwrap();
    let mut g = vec![0.0; x.len()];
    let weighted = e.value_and_gradient(&x, &mut g);
    let reference = e.reference_energy(&x);
    let expect = weighted / (h * h * list.nnz() as f64);
    assert!(reference != 0.0 && (reference - expect).abs() <= 1e-12 * expect.abs(), "{reference} against {expect}");
    // Map by A = [[0.4, 2], [-1, 1.5]]: positions x ↦ A x, tensors h I ↦ h A.
    let a = nalgebra::Matrix2::new(0.4, 2.0, -1.0, 1.5);
    let xm: Vec<f64> =
        pts.iter().flat_map(|p| (a * nalgebra::Vector2::new(p[0], p[1])).iter().copied().collect::<Vec<_>>()).collect();
    let aat = (a * a.transpose()).try_inverse().unwrap();
    let tm = vec![Tensor::<2>::from_metric(aat / (h * h)).unwrap(); n];
    let mut em = PairEnergy::new(&tm, &list, None, Morse::new(2.0).unwrap(), 0.3).unwrap();
    let mapped = em.reference_energy(&xm);
    assert!((mapped - reference).abs() <= 1e-10 * reference.abs(), "mapped {mapped} against {reference}");
    let wm = em.value_and_gradient(&xm, &mut g);
    let det = a.determinant();
    assert!((wm - det * weighted).abs() <= 1e-9 * weighted.abs(), "weighted {wm} against {det} × {weighted}");
}
