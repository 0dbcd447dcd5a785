//! Exactness: an operator of order r reproduces ∂^β of every polynomial of degree ≤ |β| + r − 1
//! (METHOD §4.1), on distorted point sets, isotropic and with random rotated tensors of
//! anisotropy up to 10, in 2D and 3D, including the 3D anisotropic Hessian.

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::kernel::default_support;
use aniso_particles::prelude::*;
use nalgebra::Const;

use crate::common::{Poly, rel_max_error};

const TOL: f64 = 1e-9;

fn check_ops<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, ops: &[Derivative<D>], order: usize, label: &str)
where
    Const<D>: SpaceDim<D>,
{
    let m = ops.iter().map(|o| o.basis(order, true).unwrap().len()).max().unwrap();
    let mut dcpse =
        DcPse::with_profile(order, Profile::with_expected_support(D, default_support(D, m)).unwrap()).unwrap();
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
    let st = dcpse.stencils(set, ops, None).unwrap();
    let all: Vec<usize> = (0..set.len()).collect();
    for (op, stencil) in ops.iter().zip(&st.stencils) {
        let degree = op.degree() + order - 1;
        let poly = Poly::<D>::random(degree, 11 + degree as u64);
        let u: Vec<f64> = set.positions().iter().map(|x| poly.eval(x)).collect();
        let exact: Vec<f64> = set.positions().iter().map(|x| poly.apply_op(op, x)).collect();
        let approx = stencil.apply_vec(&u).unwrap();
        let err = rel_max_error(&approx, &exact, &all);
        assert!(err < TOL, "{label}: {} order {order} on degree {degree}: relative error {err:e}", op.name());
    }
}

fn ops_2d() -> Vec<Derivative<2>> {
    let mut v = Derivative::<2>::gradient();
    v.extend(Derivative::<2>::hessian());
    v.push(Derivative::laplacian());
    v.push(Derivative::of(MultiIndex([2, 1])));
    v.push(
        Derivative::linear(vec![(2.0, MultiIndex([1, 0])), (-0.5, MultiIndex([0, 2])), (3.0, MultiIndex([0, 0]))])
            .unwrap(),
    );
    v
}

fn ops_3d() -> Vec<Derivative<3>> {
    let mut v = Derivative::<3>::gradient();
    v.extend(Derivative::<3>::hessian());
    v.push(Derivative::laplacian());
    v
}

#[test]
fn exact_2d_isotropic() {
    let (pts, h) = sample::distorted_grid::<2>(14, -0.3, 0.9, 0.3, 1).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    for order in 1..=3 {
        check_ops(&set, &ops_2d(), order, "2D iso");
    }
}

#[test]
fn exact_2d_anisotropic_ratio_10() {
    let (pts, h) = sample::distorted_grid::<2>(16, -0.3, 0.9, 0.3, 2).unwrap();
    let tensors = sample::random_tensors::<2>(pts.len(), h, 10.0, 3).unwrap();
    assert!(tensors.iter().any(|t| t.anisotropy() > 5.0));
    let set = ParticleSet::new(pts, tensors).unwrap();
    for order in 1..=3 {
        check_ops(&set, &ops_2d(), order, "2D aniso");
    }
}

#[test]
fn exact_3d_isotropic() {
    let (pts, h) = sample::distorted_grid::<3>(8, 0.1, 1.3, 0.3, 4).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    for order in 1..=3 {
        check_ops(&set, &ops_3d(), order, "3D iso");
    }
}

#[test]
fn exact_3d_anisotropic_hessian_ratio_10() {
    let (pts, h) = sample::distorted_grid::<3>(9, 0.1, 1.3, 0.3, 5).unwrap();
    let tensors = sample::random_tensors::<3>(pts.len(), h, 10.0, 6).unwrap();
    let set = ParticleSet::new(pts, tensors).unwrap();
    for order in 1..=3 {
        check_ops(&set, &ops_3d(), order, "3D aniso");
    }
    // A third-order mixed derivative as well.
    check_ops(&set, &[Derivative::of(MultiIndex([1, 1, 1]))], 2, "3D aniso d[1,1,1]");
}

/// Rectangular stencils: interpolation (β = 0) reproduces polynomials of degree ≤ r − 1 and a
/// cross-set derivative reproduces ∂^β of degree ≤ |β| + r − 1, at targets that are not particles.
#[test]
fn exact_cross_set_interpolation_and_derivative() {
    let (src, h) = sample::distorted_grid::<2>(24, 0.0, 1.0, 0.3, 7).unwrap();
    let (tgt, _) = sample::distorted_grid::<2>(9, 0.2, 0.8, 0.45, 8).unwrap();
    let tmetrics = sample::random_tensors::<2>(tgt.len(), 1.3 * h, 4.0, 9).unwrap();
    for order in 1..=3 {
        let ops = [Derivative::interpolation(), Derivative::dx(), Derivative::second(0, 1).unwrap()];
        let dcpse = DcPse::with_profile(order, Profile::with_expected_support(2, 40.0).unwrap()).unwrap();
        let st = dcpse.cross_stencils(&tgt, &tmetrics, &src, &ops, None).unwrap();
        let all: Vec<usize> = (0..tgt.len()).collect();
        for (op, s) in ops.iter().zip(&st.stencils) {
            assert!(s.diagonal().is_none());
            let degree = op.degree() + order - 1;
            let poly = Poly::<2>::random(degree, 40 + degree as u64);
            let u: Vec<f64> = src.iter().map(|x| poly.eval(x)).collect();
            let exact: Vec<f64> = tgt.iter().map(|x| poly.apply_op(op, x)).collect();
            let err = rel_max_error(&s.apply_vec(&u).unwrap(), &exact, &all);
            assert!(err < TOL, "cross-set {} order {order}: {err:e}", op.name());
        }
    }
}

/// The exported CSR matrix is the same linear map as `apply`.
#[test]
fn csr_export_matches_apply() {
    let (pts, h) = sample::distorted_grid::<2>(20, 0.0, 1.0, 0.25, 12).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    let mut dcpse = DcPse::with_profile(2, Profile::with_expected_support(2, 24.0).unwrap()).unwrap();
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    let st = dcpse.stencils(&set, &[Derivative::laplacian()], None).unwrap();
    let u: Vec<f64> = set.positions().iter().map(|p| (3.0 * p[0]).sin() + p[1] * p[1]).collect();
    let a = st.stencils[0].apply_vec(&u).unwrap();
    let csr = st.stencils[0].to_csr();
    assert_eq!(csr.nrows, set.len());
    assert_eq!(csr.values.len(), st.stencils[0].weights().len() + set.len());
    for i in 0..csr.nrows {
        let row = &csr.col_indices[csr.row_offsets[i]..csr.row_offsets[i + 1]];
        assert!(row.windows(2).all(|w| w[0] < w[1]), "row {i} not sorted");
    }
    let b = csr.mul_vec(&u).unwrap();
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        // Only the summation order differs: bound by the row's absolute sum.
        let abs_sum: f64 = (csr.row_offsets[i]..csr.row_offsets[i + 1])
            .map(|k| csr.values[k].abs() * u[csr.col_indices[k]].abs())
            .sum();
        assert!((x - y).abs() <= 1e-14 * abs_sum, "row {i}: {x} vs {y}");
    }
}

/// Diagnostics: support sizes match the list, condition estimates are finite and ≥ 1.
#[test]
fn diagnostics_are_reported() {
    let (pts, h) = sample::distorted_grid::<2>(20, 0.0, 1.0, 0.25, 13).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    let dcpse = DcPse::with_profile(2, Profile::with_expected_support(2, 20.0).unwrap()).unwrap();
    let st = dcpse.stencils(&set, &Derivative::gradient(), None).unwrap();
    let list = st.stencils[0].neighbors();
    let sizes: Vec<u32> = list.support_sizes().map(|s| s as u32).collect();
    assert_eq!(st.diagnostics.support, sizes);
    let s = st.diagnostics.summary(3);
    assert!(s.cond_max.is_finite() && s.cond_median >= 1.0 && s.cond_max >= s.cond_median);
    assert_eq!(s.worst.len(), 3);
    assert_eq!(s.worst[0].1, s.cond_max);
    assert_eq!(st.diagnostics.basis_sizes, vec![5]);
}
