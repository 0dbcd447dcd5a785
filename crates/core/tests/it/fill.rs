//! The fill in the metric (METHOD §10): no two particles closer than ζ in either metric, no hole
//! wider than about one unit of the metric, about the hexagonal count, the same in the image of
//! a linear map, periodic faces respected, and the same result for the same seed.

use aniso_particles::organize::{FillOptions, distribution_quality, metric_fill};
use aniso_particles::prelude::*;

fn min_pair<const D: usize, M: LocalMetric<D>>(pos: &[[f64; D]], met: &[M], domain: &PeriodicBox<D>) -> f64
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
        let (pos, m) = metric_fill(&domain, &src, &met, &opts, 100_000).unwrap();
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
        let (again, _) = metric_fill(&domain, &src, &met, &opts, 100_000).unwrap();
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
    let (pos, m) = metric_fill(&domain, &[[0.5, 0.5]], &[t], &FillOptions::default(), 100_000).unwrap();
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
    assert!(metric_fill(&domain, &[[0.5, 0.5]], &met, &bad, 100_000).is_err());
    let few = FillOptions { candidates: Some(2), ..FillOptions::default() };
    assert!(metric_fill(&domain, &[[0.5, 0.5]], &met, &few, 100_000).is_err());
    assert!(matches!(
        metric_fill(&domain, &[[0.5, 0.5]], &met, &FillOptions::default(), 500),
        Err(Error::TooManyParticles { .. })
    ));
    assert!(metric_fill::<2, Iso>(&domain, &[], &[], &FillOptions::default(), 10).is_err());
}
