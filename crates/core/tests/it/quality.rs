//! Distribution quality in the metric (METHOD §10) on a case with known answers: a periodic
//! hexagonal lattice of unit spacing has separation 1, covering radius 1/√3 (mesh ratio 0.577),
//! packing density π/(2√3) and 12 neighbours within r* = 1.9 everywhere; the same lattice mapped
//! by a linear map `A`, with `T = A` at every particle, measures the same in its metric.

use aniso_particles::organize::distribution_quality;
use aniso_particles::prelude::*;

fn hexagonal(nx: usize, rows: usize) -> Vec<[f64; 2]> {
    let mut p = Vec::new();
    for j in 0..rows {
        for i in 0..nx {
            p.push([i as f64 + 0.5 * (j % 2) as f64 + 0.25, (j as f64 + 0.5) * 3f64.sqrt() / 2.0]);
        }
    }
    p
}

#[test]
fn hexagonal_lattice_has_the_known_measures() {
    let (nx, rows) = (20, 12);
    let pts = hexagonal(nx, rows);
    let hi = [nx as f64, rows as f64 * 3f64.sqrt() / 2.0];
    let domain = PeriodicBox::fully_periodic([0.0; 2], hi).unwrap();
    let set = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(1.0).unwrap()).unwrap();
    let q = distribution_quality(&set, &domain, 1.9, 3).unwrap();
    assert!((q.min_separation - 1.0).abs() < 1e-9, "{q:?}");
    let rho = 1.0 / 3f64.sqrt();
    assert!(q.covering_radius <= rho + 1e-9 && q.covering_radius > 0.97 * rho, "{q:?}");
    assert!((q.packing_density - std::f64::consts::PI / (2.0 * 3f64.sqrt())).abs() < 1e-9, "{q:?}");
    assert_eq!((q.neighbors_min, q.neighbors_max), (12, 12), "{q:?}");
    assert!(q.neighbors_cv.abs() < 1e-12);

    // The lattice mapped by A (periodic box mapped too: A diagonal keeps it a box), T = A.
    let a = Matrix::<2>::new(0.05, 0.0, 0.0, 0.03);
    let mapped: Vec<[f64; 2]> = pts.iter().map(|p| [0.05 * p[0], 0.03 * p[1]]).collect();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [0.05 * hi[0], 0.03 * hi[1]]).unwrap();
    let t = Tensor::from_matrix(a).unwrap();
    let set = ParticleSet::with_uniform_metric(mapped, t).unwrap();
    let m = distribution_quality(&set, &domain, 1.9, 3).unwrap();
    assert!((m.min_separation - 1.0).abs() < 1e-9, "{m:?}");
    assert!(m.covering_radius <= rho + 1e-9 && m.covering_radius > 0.97 * rho, "{m:?}");
    assert!((m.packing_density - q.packing_density).abs() < 1e-9, "{m:?}");
    assert_eq!((m.neighbors_min, m.neighbors_max), (12, 12));
}

#[test]
fn a_hole_raises_the_covering_radius() {
    let (nx, rows) = (20, 12);
    let mut pts = hexagonal(nx, rows);
    pts.remove(5 * nx + 7); // one interior particle gone: the hole's radius is 1
    let hi = [nx as f64, rows as f64 * 3f64.sqrt() / 2.0];
    let domain = PeriodicBox::fully_periodic([0.0; 2], hi).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(1.0).unwrap()).unwrap();
    let q = distribution_quality(&set, &domain, 1.9, 3).unwrap();
    assert!(q.covering_radius > 0.8 && q.covering_radius <= 1.0 + 1e-9, "{q:?}");
    assert!(q.mesh_ratio > 0.8);
}

/// Supports by count hold their `k` nearest also with tie margin 0 (the `k`-th at exactly the
/// support's radius is inside it, whatever the rounding of the square root).
#[test]
fn counted_supports_hold_k_with_no_tie_margin() {
    use aniso_particles::neighbors::{CountRule, NeighborList};
    let src: Vec<[f64; 2]> = (0..100).map(|i| [(i % 10) as f64 + 0.5, (i / 10) as f64 + 0.5]).collect();
    let tg: Vec<[f64; 2]> = (0..50).map(|i| [(i % 7) as f64 * 1.3 + 0.1, (i / 7) as f64 * 1.2 + 0.2]).collect();
    let unit = vec![Iso::new(1.0).unwrap(); tg.len()];
    for k in [1, 3, 7] {
        let l = NeighborList::cross_by_count(&tg, &unit, &src, CountRule { k, tie: 0.0 }, None).unwrap();
        for i in 0..tg.len() {
            assert!(l.list.row(i).len() >= k, "target {i}: {} of {k}", l.list.row(i).len());
        }
    }
}
