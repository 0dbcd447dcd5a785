//! The error-target monitor (METHOD §9): its lengths follow the model `c ℓ^r √λ = ε max|∇u|`
//! exactly on a field whose `K`-th derivatives are constant, its axes follow the direction of
//! variation, and the lattice constant predicts the error of a finer lattice.

use aniso_particles::dcpse::{DcPse, Derivative, MultiIndex};
use aniso_particles::monitor::{ErrorTarget, FieldSample, Monitor, Resolution, lattice_constant};
use aniso_particles::prelude::*;

use crate::common::random_points;

/// `u = (x·n)³` along the unit direction `n`: ∂³u/∂n³ = 6 everywhere, no variation across.
fn check_cubic<const D: usize>(n: [f64; D])
where
    nalgebra::Const<D>: SpaceDim<D>,
{
    let pts = random_points::<D>(if D == 2 { 600 } else { 1500 }, 11);
    let dot = |x: &[f64; D]| (0..D).map(|k| x[k] * n[k]).sum::<f64>();
    let vals: Vec<f64> = pts.iter().map(|x| dot(x).powi(3)).collect();
    let grad: Vec<[f64; D]> = pts.iter().map(|x| std::array::from_fn(|k| 3.0 * dot(x).powi(2) * n[k])).collect();
    let res = Resolution::new(1e-4, 0.5, 2.0).unwrap();
    let (eps, c, cap) = (1e-2, 0.3, 5.0);
    let mon = ErrorTarget::new(res, eps, 2, c, cap).unwrap();
    let s =
        FieldSample { positions: &pts, values: &vals, gradient: &grad, hessian: None, domain: None, smoothing: None };
    let out = mon.resolution(&s).unwrap();
    let gmax = grad.iter().map(|g| Vector::<D>::from(*g).norm()).fold(0.0, f64::max);
    let short = (eps * gmax / (c * 6.0)).sqrt();
    let long = (cap * short).min(0.5);
    let nv = Vector::<D>::from(n);
    for (p, t) in out.iter().enumerate() {
        let (len, dirs) = t.axes();
        let j = (0..D).min_by(|&a, &b| len[a].total_cmp(&len[b])).unwrap();
        assert!((len[j] / short - 1.0).abs() < 1e-6, "particle {p}: short axis {} against {short}", len[j]);
        assert!(dirs[j].dot(&nv).abs() > 1.0 - 1e-8, "particle {p}: short axis not along n");
        for (k, l) in len.iter().enumerate() {
            if k != j {
                assert!((l / long - 1.0).abs() < 1e-6, "particle {p}: long axis {l} against {long}");
            }
        }
    }
}

#[test]
fn lengths_follow_the_error_model_on_constant_third_derivatives() {
    check_cubic::<2>([1.0, 0.0]);
    let a = 0.7f64;
    check_cubic::<2>([a.cos(), a.sin()]);
    let v = [0.48f64, -0.6, 0.64];
    check_cubic::<3>(v);
}

#[test]
fn lengths_scale_as_the_tolerance_to_the_power_one_over_r() {
    // Bounds that never bind and a vicinity of the particle alone (r* → 0): the lengths are
    // (ε …)^{1/r}, so 4× the tolerance gives 2× (r = 2).
    let pts = random_points::<2>(500, 3);
    let vals: Vec<f64> = pts.iter().map(|x| (3.0 * x[0]).sin() * (2.0 * x[1]).cos()).collect();
    let grad: Vec<[f64; 2]> = pts
        .iter()
        .map(|x| [3.0 * (3.0 * x[0]).cos() * (2.0 * x[1]).cos(), -2.0 * (3.0 * x[0]).sin() * (2.0 * x[1]).sin()])
        .collect();
    let res = Resolution::new(1e-9, 1e9, 1e-9).unwrap();
    let s =
        FieldSample { positions: &pts, values: &vals, gradient: &grad, hessian: None, domain: None, smoothing: None };
    let a = ErrorTarget::new(res, 1e-3, 2, 0.3, 1e6).unwrap().resolution(&s).unwrap();
    let b = ErrorTarget::new(res, 4e-3, 2, 0.3, 1e6).unwrap().resolution(&s).unwrap();
    for (p, (x, y)) in a.iter().zip(&b).enumerate() {
        let (lx, _) = x.axes();
        let (ly, _) = y.axes();
        for k in 0..2 {
            assert!((ly[k] / lx[k] - 2.0).abs() < 1e-9, "particle {p}: ratio {}", ly[k] / lx[k]);
        }
    }
}

/// The constant measured on one jittered lattice predicts the median error on a finer one
/// (the error is exactly `c h^r` on `x^K/K!`, up to the lattice's randomness).
#[test]
fn lattice_constant_predicts_the_error_of_a_finer_lattice() {
    for order in 1..=3 {
        let d = DcPse::new(order).unwrap();
        let c = lattice_constant::<2, _>(&d).unwrap();
        assert!(c > 0.0 && c.is_finite());
        let (pts, h) = sample::distorted_grid::<2>(41, 0.0, 1.0, 0.25, 5).unwrap();
        let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
        let st = d.stencils(&set, &[Derivative::of(MultiIndex::axis(0, 1).unwrap())], None).unwrap();
        let k = order + 1;
        let kf: f64 = (1..=k).map(|i| i as f64).product();
        let u: Vec<f64> = set.positions().iter().map(|x| (x[0] - 0.5).powi(k as i32) / kf).collect();
        let du = st.stencils[0].apply_vec(&u).unwrap();
        let mut e: Vec<f64> = set
            .positions()
            .iter()
            .zip(&du)
            .filter(|(x, _)| x.iter().all(|v| (v - 0.5).abs() < 0.3))
            .map(|(x, v)| (v - (x[0] - 0.5).powi(order as i32) * k as f64 / kf).abs() / h.powi(order as i32))
            .collect();
        e.sort_by(f64::total_cmp);
        let median = e[e.len() / 2];
        assert!((median / c - 1.0).abs() < 0.3, "order {order}: constant {c:.3e}, finer lattice {median:.3e}");
    }
}

#[test]
fn bad_parameters_are_refused() {
    let res = Resolution::new(1e-3, 0.1, 2.0).unwrap();
    assert!(ErrorTarget::new(res, 0.0, 2, 0.3, 5.0).is_err());
    assert!(ErrorTarget::new(res, 1.5, 2, 0.3, 5.0).is_err());
    assert!(ErrorTarget::new(res, 1e-2, 0, 0.3, 5.0).is_err());
    assert!(ErrorTarget::new(res, 1e-2, 2, f64::NAN, 5.0).is_err());
    assert!(ErrorTarget::new(res, 1e-2, 2, 0.3, 0.5).is_err());
}
