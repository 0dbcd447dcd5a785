//! User operators through the `Operator` trait: a variable-coefficient operator's stencil row of
//! particle p is Σ_t c_t(x_p) times the rows of the constant ∂^{β_t} on the same support (the
//! moment conditions are linear in the right-hand side, METHOD §4), so both sides are built and
//! compared to 1e-12; exactness on polynomials follows; mixed lists of trait objects; a
//! non-finite coefficient is a typed error naming the particle.

use aniso_particles::prelude::*;

use crate::common::Poly;

/// `Σ_t c_t(x) ∂^{β_t}` with coefficients from a closure.
struct Variable<const D: usize, F> {
    betas: Vec<MultiIndex<D>>,
    coef: F,
}

impl<const D: usize, F: Fn(&[f64; D], usize) -> f64 + Sync> Operator<D> for Variable<D, F> {
    fn name(&self) -> &str {
        "variable"
    }
    fn multi_indices(&self) -> Vec<MultiIndex<D>> {
        self.betas.clone()
    }
    fn coefficients(&self, x: &[f64; D], c: &mut [f64]) {
        for (t, c) in c.iter_mut().enumerate() {
            *c = (self.coef)(x, t);
        }
    }
}

/// Compares the variable operator's stencils with the combination of its constant parts, row
/// by row and diagonal by diagonal, and checks exactness on a polynomial of the design degree.
fn check<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, betas: Vec<MultiIndex<D>>)
where
    Const<D>: SpaceDim<D>,
{
    let coef = |x: &[f64; D], t: usize| 1.0 + (t as f64 + 1.0) * x[0] - 0.5 * x[D - 1] * x[D - 1];
    let op = Variable { betas: betas.clone(), coef };
    let dcpse = DcPse::new(2).unwrap();
    let var = dcpse.stencils(set, &[&op], None).unwrap();
    let parts: Vec<Derivative<D>> = betas.iter().map(|&b| Derivative::of(b)).collect();
    let fixed = dcpse.stencils(set, &parts, None).unwrap();
    let v = &var.stencils[0];
    assert_eq!(v.neighbors().offsets(), fixed.stencils[0].neighbors().offsets(), "same supports");
    let offsets = v.neighbors().offsets();
    let mut worst: f64 = 0.0;
    for (p, x) in set.positions().iter().enumerate() {
        for k in offsets[p]..offsets[p + 1] {
            let want: f64 = (0..betas.len()).map(|t| coef(x, t) * fixed.stencils[t].weights()[k]).sum();
            let scale = (0..betas.len()).map(|t| (coef(x, t) * fixed.stencils[t].weights()[k]).abs()).sum::<f64>();
            worst = worst.max((v.weights()[k] - want).abs() / scale.max(1e-300));
        }
    }
    let (vd, fd) = (v.diagonal().unwrap(), fixed.stencils.iter().map(|s| s.diagonal().unwrap()).collect::<Vec<_>>());
    for (p, x) in set.positions().iter().enumerate() {
        let want: f64 = (0..betas.len()).map(|t| coef(x, t) * fd[t][p]).sum();
        let scale = (0..betas.len()).map(|t| (coef(x, t) * fd[t][p]).abs()).sum::<f64>();
        worst = worst.max((vd[p] - want).abs() / scale.max(1e-300));
    }
    assert!(worst < 1e-12, "{D}D: weights differ from the combination by {worst:e} (relative)");
    // Exact on polynomials of degree max|β| + r − 1 (order r = 2).
    let deg = betas.iter().map(|b| b.degree()).max().unwrap() + 1;
    let poly = Poly::<D>::random(deg, 5);
    let u: Vec<f64> = set.positions().iter().map(|x| poly.eval(x)).collect();
    let got = v.apply_vec(&u).unwrap();
    let mut err: f64 = 0.0;
    let mut size: f64 = 0.0;
    for (p, x) in set.positions().iter().enumerate() {
        let exact: f64 =
            betas.iter().enumerate().map(|(t, &b)| coef(x, t) * poly.apply_op(&Derivative::of(b), x)).sum();
        err = err.max((got[p] - exact).abs());
        size = size.max(exact.abs());
    }
    assert!(err < 1e-9 * size.max(1.0), "{D}D: error {err:e} on a degree-{deg} polynomial (max {size:e})");
}

#[test]
fn variable_coefficients_2d_iso_and_tensor() {
    let (pts, h) = sample::distorted_grid::<2>(16, -0.5, 0.7, 0.3, 3).unwrap();
    let betas = vec![MultiIndex([1, 0]), MultiIndex([0, 1]), MultiIndex([0, 0])];
    let iso = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h).unwrap()).unwrap();
    check(&iso, betas.clone());
    let tensors = sample::random_tensors::<2>(pts.len(), h, 4.0, 9).unwrap();
    check(&ParticleSet::new(pts, tensors).unwrap(), betas);
}

#[test]
fn variable_coefficients_3d_tensor_second_order() {
    let (pts, h) = sample::distorted_grid::<3>(8, 0.0, 1.0, 0.3, 4).unwrap();
    let tensors = sample::random_tensors::<3>(pts.len(), h, 3.0, 2).unwrap();
    let set = ParticleSet::new(pts, tensors).unwrap();
    // A diffusion-like operator a(x) ∂xx + b(x) ∂yz (one degree: one factorization).
    check(&set, vec![MultiIndex([2, 0, 0]), MultiIndex([0, 1, 1])]);
}

#[test]
fn mixed_list_of_trait_objects() {
    let (pts, h) = sample::distorted_grid::<2>(12, 0.0, 1.0, 0.3, 8).unwrap();
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    let var = Variable { betas: vec![MultiIndex([0, 1])], coef: |x: &[f64; 2], _| x[0] };
    let dx = Derivative::<2>::dx();
    let ops: Vec<&dyn Operator<2>> = vec![&dx, &var];
    let st = DcPse::new(2).unwrap().stencils(&set, &ops, None).unwrap();
    assert_eq!(st.stencils[0].name(), "dx");
    assert_eq!(st.stencils[1].name(), "variable");
    let u: Vec<f64> = set.positions().iter().map(|x| x[0] * x[1]).collect();
    let out = st.apply_all(&u).unwrap();
    for (p, x) in set.positions().iter().enumerate() {
        assert!((out[0][p] - x[1]).abs() < 1e-10, "∂x(xy) at {p}");
        assert!((out[1][p] - x[0] * x[0]).abs() < 1e-10, "x ∂y(xy) at {p}");
    }
}

#[test]
fn non_finite_coefficient_names_the_particle() {
    let (pts, h) = sample::distorted_grid::<2>(10, 0.0, 1.0, 0.2, 1).unwrap();
    let target = pts[37];
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).unwrap()).unwrap();
    let op = Variable {
        betas: vec![MultiIndex([1, 0])],
        coef: move |x: &[f64; 2], _| if *x == target { f64::NAN } else { 1.0 },
    };
    let err = DcPse::new(2).unwrap().stencils(&set, &[op], None).unwrap_err().to_string();
    assert!(err.contains("particle 37") && err.contains("not finite"), "{err}");
    let empty = Variable { betas: vec![], coef: |_: &[f64; 2], _| 1.0 };
    assert!(DcPse::new(2).unwrap().stencils(&set, &[empty], None).is_err());
}
