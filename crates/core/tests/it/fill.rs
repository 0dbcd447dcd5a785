//! The fill in the metric (METHOD §10): no two particles closer than ζ in either metric, no hole
//! wider than about one unit of the metric, about the hexagonal count, the same in the image of
//! a linear map, periodic faces respected, and the same result for the same seed; and the target
//! metric it shares with the organizer, against its definition.

use aniso_particles::organize::{FillOptions, TargetMetric, distribution_quality, metric_fill};
use aniso_particles::prelude::*;
use rand::Rng;

use crate::common::rng;

/// A fill of the constant target `met` given at `src` (each its own window).
fn fill<const D: usize, M: Kernel<D>>(
    domain: &PeriodicBox<D>,
    src: &[[f64; D]],
    met: &[M],
    opts: &FillOptions,
    max: usize,
) -> Result<(Vec<[f64; D]>, Vec<M>)>
where
    nalgebra::Const<D>: SpaceDim<D>,
{
    let periodic = domain.periodic().iter().any(|&p| p).then_some(domain);
    let target = TargetMetric::new(src, met, met, 2.0, periodic)?;
    metric_fill(domain, &target, opts, max)
}

fn min_pair<const D: usize, M: Kernel<D>>(pos: &[[f64; D]], met: &[M], domain: &PeriodicBox<D>) -> f64
where
    nalgebra::Const<D>: SpaceDim<D>,
{
    let mut m = f64::INFINITY;
    for p in 0..pos.len() {
        for q in 0..p {
            let dx = Vector::<D>::from(domain.min_image(std::array::from_fn(|k| pos[p][k] - pos[q][k])));
            m = m.min(met[p].to_reference(&dx).norm()).min(met[q].to_reference(&dx).norm());
        }
    }
    m
}

#[test]
fn uniform_metric_fill_is_separated_covering_and_near_hexagonal() {
    let h = 0.025;
    for periodic in [false, true] {
        let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [periodic; 2]).unwrap();
        let src = vec![[0.5, 0.5], [0.1, 0.9]];
        let met = vec![Iso::new(h).unwrap(); 2];
        let opts = FillOptions::default();
        let (pos, m) = fill(&domain, &src, &met, &opts, 100_000).unwrap();
        assert!(pos.iter().all(|x| x.iter().all(|c| (0.0..=1.0).contains(c))));
        let sep = min_pair(&pos, &m, &domain);
        assert!(sep >= opts.zeta * (1.0 - 1e-12), "periodic {periodic}: pair at {sep}");
        let hex = 2.0 / (3f64.sqrt() * h * h);
        let ratio = pos.len() as f64 / hex;
        assert!((0.8..1.6).contains(&ratio), "periodic {periodic}: {} particles, {ratio:.2} × hexagonal", pos.len());
        let set = ParticleSet::new(pos.clone(), m.clone()).unwrap();
        let q = distribution_quality(&set, &domain, 2.0, 5).unwrap();
        assert!(q.covering_radius < 1.05, "periodic {periodic}: hole of {} spacings", q.covering_radius);
        // Same seed, same fill.
        let (again, _) = fill(&domain, &src, &met, &opts, 100_000).unwrap();
        assert_eq!(pos, again);
    }
}

#[test]
fn anisotropic_fill_measures_alike_in_its_metric() {
    // A constant rotated 4:1 tensor: separation and covering in the metric as for the isotropic
    // fill, and the count about |Ω| / det T times the isotropic density.
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let a = 0.5f64;
    let dirs = [Vector::<2>::new(a.cos(), a.sin()), Vector::<2>::new(-a.sin(), a.cos())];
    let t = Tensor::from_axes(dirs, [0.06, 0.015]).unwrap();
    let (pos, m) = fill(&domain, &[[0.5, 0.5]], &[t], &FillOptions::default(), 100_000).unwrap();
    let sep = min_pair(&pos, &m, &domain);
    assert!(sep >= 0.85 * (1.0 - 1e-12), "pair at {sep}");
    let hex = 2.0 / (3f64.sqrt() * 0.06 * 0.015);
    let ratio = pos.len() as f64 / hex;
    assert!((0.8..1.6).contains(&ratio), "{} particles, {ratio:.2} × hexagonal", pos.len());
}

#[test]
fn fill_refuses_bad_parameters_and_honours_the_bound() {
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let met = vec![Iso::new(0.01).unwrap()];
    let bad = FillOptions { zeta: 1.2, ..FillOptions::default() };
    assert!(fill(&domain, &[[0.5, 0.5]], &met, &bad, 100_000).is_err());
    let few = FillOptions { candidates: Some(2), ..FillOptions::default() };
    assert!(fill(&domain, &[[0.5, 0.5]], &met, &few, 100_000).is_err());
    for spacing in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let bad = FillOptions { spacing: Some(spacing), ..FillOptions::default() };
        assert!(
            matches!(fill(&domain, &[[0.5, 0.5]], &met, &bad, 100_000), Err(Error::InvalidParameter { name, .. }) if name == "spacing"),
            "spacing {spacing}"
        );
    }
    assert!(matches!(
        fill(&domain, &[[0.5, 0.5]], &met, &FillOptions::default(), 500),
        Err(Error::TooManyParticles { .. })
    ));
    assert!(fill::<2, Iso>(&domain, &[], &[], &FillOptions::default(), 10).is_err());
    // The target metric refuses mismatched lengths and a bad r*.
    let two = [[0.5, 0.5], [0.2, 0.2]];
    assert!(matches!(TargetMetric::new(&two, &met, &met, 2.0, None), Err(Error::LengthMismatch { .. })));
    assert!(TargetMetric::new(&[[0.5, 0.5]], &met, &met, 0.0, None).is_err());
}

/// A random SPD target: axes rotated by a random angle, lengths in `[lo, hi]`.
fn random_tensor(r: &mut impl Rng, lo: f64, hi: f64) -> Tensor<2> {
    let a: f64 = r.random_range(0.0..std::f64::consts::PI);
    let dirs = [Vector::<2>::new(a.cos(), a.sin()), Vector::<2>::new(-a.sin(), a.cos())];
    Tensor::from_axes(dirs, [r.random_range(lo..hi), r.random_range(lo..hi)]).unwrap()
}

#[test]
fn target_metric_is_the_windowed_mean_of_its_definition() {
    // Graded windows (h over a factor of 20: several reach classes), random rotated targets,
    // walls and a periodic box: at random points (and at points near the periodic faces), the
    // metric equals the definition evaluated over every old particle (the weighted mean of
    // D_q^-T D_q^-1 over those whose window, scaled by r*, holds the point; else the nearest's).
    let mut r = rng(20261218);
    let n = 400;
    let src: Vec<[f64; 2]> = (0..n).map(|_| [r.random_range(0.0..1.0), r.random_range(0.0..1.0)]).collect();
    let windows: Vec<Iso> = (0..n).map(|_| Iso::new(0.01 * 20f64.powf(r.random_range(0.0..1.0))).unwrap()).collect();
    let targets: Vec<Tensor<2>> = (0..n).map(|_| random_tensor(&mut r, 0.005, 0.05)).collect();
    let r_star = 2.0;
    for periodic in [false, true] {
        let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [periodic; 2]).unwrap();
        let pb = periodic.then_some(&domain);
        let tm = TargetMetric::new(&src, &windows, &targets, r_star, pb).unwrap();
        let mut pts: Vec<[f64; 2]> = (0..300).map(|_| [r.random_range(0.0..1.0), r.random_range(0.0..1.0)]).collect();
        pts.extend([[0.001, 0.5], [0.999, 0.002], [0.5, 0.9995], [0.0, 0.0]]);
        let batch = tm.at_all(&pts).unwrap();
        let mut held = 0;
        for (x, got) in pts.iter().zip(&batch) {
            let mut acc = Matrix::<2>::zeros();
            let mut wsum = 0.0;
            let mut nearest = (f64::INFINITY, 0);
            for q in 0..n {
                let dx = Vector::<2>::from(domain.min_image([x[0] - src[q][0], x[1] - src[q][1]]));
                let dx = if periodic { dx } else { Vector::<2>::new(x[0] - src[q][0], x[1] - src[q][1]) };
                if dx.norm() < nearest.0 {
                    nearest = (dx.norm(), q);
                }
                let z = windows[q].to_reference(&dx).norm();
                if z < r_star {
                    let w = (-z * z).exp();
                    acc += targets[q].metric() * w;
                    wsum += w;
                }
            }
            let want = if wsum > 0.0 { acc / wsum } else { targets[nearest.1].metric() };
            held += usize::from(wsum > 0.0);
            let err = (got.metric() - want).norm() / want.norm();
            assert!(err < 1e-12, "periodic {periodic}, at {x:?}: relative difference {err:.2e}");
            assert_eq!(got.metric(), tm.at(x).unwrap().metric(), "one point and the batch differ");
        }
        assert!(held > 200, "periodic {periodic}: only {held} of {} held", pts.len());
        // Windows too small to hold any of the points: the nearest old particle's metric.
        let tiny = vec![Iso::new(1e-6).unwrap(); n];
        let far = TargetMetric::new(&src, &tiny, &targets, r_star, pb).unwrap();
        for x in pts.iter().take(50) {
            let d = |q: usize| Vector::<2>::from(domain.min_image([x[0] - src[q][0], x[1] - src[q][1]])).norm();
            let d =
                |q: usize| if periodic { d(q) } else { Vector::<2>::new(x[0] - src[q][0], x[1] - src[q][1]).norm() };
            let q = (0..n).min_by(|&a, &b| d(a).total_cmp(&d(b))).unwrap();
            assert_eq!(far.at(x).unwrap().metric(), targets[q].metric(), "periodic {periodic}, at {x:?}");
        }
    }
}

/// Insertion's clearance holds across periodic faces and corners: in a periodic unit square
/// (and a periodic cube), every candidate offered for random particles in a blob around the
/// corner (wrapped into the box, so that it meets itself across every face and diagonally), each
/// asking for one more neighbour, is at least 1/2 of a spacing from every particle, by the
/// minimum image.
#[test]
fn insertion_keeps_its_clearance_across_periodic_faces_and_corners() {
    use aniso_particles::organize::adapt::insertion_candidates;
    fn check<const D: usize>(h: f64, n: usize)
    where
        nalgebra::Const<D>: SpaceDim<D>,
    {
        let domain = PeriodicBox::new([0.0; D], [1.0; D], [true; D]).unwrap();
        let pos: Vec<[f64; D]> = crate::common::random_points::<D>(n, 91)
            .iter()
            .map(|x| domain.wrap(std::array::from_fn(|k| (x[k] - 0.5) * 4.0 * h)))
            .collect();
        let met = vec![Iso::new(h).unwrap(); n];
        let (cand, _) = insertion_candidates(&pos, &met, &vec![0; n], &vec![1; n], 2.0, &domain, 3, 1).unwrap();
        assert!(!cand.is_empty(), "{D}D: no candidate");
        for c in &cand {
            for x in &pos {
                let d = Vector::<D>::from(domain.min_image(std::array::from_fn(|k| c[k] - x[k]))).norm() / h;
                assert!(d >= 0.5 - 1e-12, "{D}D: candidate {c:?} at {d:.3} spacings from {x:?}");
            }
        }
    }
    check::<2>(0.05, 40);
    check::<3>(0.05, 150);
}

/// The 3D fill (spacing 0.95 by default), isotropic and with a constant rotated 3:2:1 tensor, in
/// a box and periodic: no pair closer than ζ·σ in either metric, no hole wider than about one
/// unit of the metric, a count near the face-centred cubic lattice's at the fill's spacing, the
/// tensor fill the isotropic one's count times `h³ / det T`, and the same result for the same seed
/// (measured: covering radius 0.81–0.94, 0.77–0.84 × the FCC count, tensor/iso 0.995–1.001).
#[test]
fn fill_3d_iso_and_tensor_is_separated_and_covering() {
    let h = 0.08;
    let opts = FillOptions::default();
    let sigma = 0.95;
    let dirs = {
        let (a, b) = (0.4f64, 0.7f64);
        let u = Vector::<3>::new(a.cos() * b.cos(), a.sin() * b.cos(), b.sin());
        let v = Vector::<3>::new(-a.sin(), a.cos(), 0.0);
        [u, v, u.cross(&v)]
    };
    let t = Tensor::from_axes(dirs, [1.5 * h, h, 0.5 * h]).unwrap();
    // The face-centred cubic count at spacing σh: √2 / (σh)³ per unit volume.
    let fcc = 2f64.sqrt() / (sigma * h).powi(3);
    for periodic in [false, true] {
        let domain = PeriodicBox::new([0.0; 3], [1.0; 3], [periodic; 3]).unwrap();
        let (pos, m) = fill(&domain, &[[0.5; 3]], &[Iso::new(h).unwrap()], &opts, 1_000_000).unwrap();
        let sep = min_pair(&pos, &m, &domain);
        assert!(sep >= opts.zeta * sigma * (1.0 - 1e-12), "iso, periodic {periodic}: pair at {sep}");
        let ratio = pos.len() as f64 / fcc;
        assert!((0.6..1.2).contains(&ratio), "iso, periodic {periodic}: {} particles, {ratio:.2} × FCC", pos.len());
        let set = ParticleSet::new(pos.clone(), m.clone()).unwrap();
        let q = distribution_quality(&set, &domain, 2.0, 5).unwrap();
        assert!(q.covering_radius < 1.0, "iso, periodic {periodic}: hole of {} spacings", q.covering_radius);
        let (tp, tm) = fill(&domain, &[[0.5; 3]], &[t], &opts, 1_000_000).unwrap();
        let sep = min_pair(&tp, &tm, &domain);
        assert!(sep >= opts.zeta * sigma * (1.0 - 1e-12), "tensor, periodic {periodic}: pair at {sep}");
        let expected = pos.len() as f64 * h.powi(3) / (1.5 * h * h * 0.5 * h);
        let tr = tp.len() as f64 / expected;
        let tset = ParticleSet::new(tp.clone(), tm).unwrap();
        let tq = distribution_quality(&tset, &domain, 2.0, 5).unwrap();
        assert!(
            (0.85..1.15).contains(&tr),
            "tensor, periodic {periodic}: {} particles, {tr:.2} × iso·h³/det T",
            tp.len()
        );
        assert!(tq.covering_radius < 1.0, "tensor, periodic {periodic}: hole of {} units", tq.covering_radius);
        let (again, _) = fill(&domain, &[[0.5; 3]], &[t], &opts, 1_000_000).unwrap();
        assert_eq!(tp, again);
    }
}
