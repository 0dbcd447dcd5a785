//! Minimizers and line searches on functions with known minima: Rosenbrock (2 and 10
//! variables) and ill-conditioned quadratics; monotone decrease; typed refusals.

use std::ops::ControlFlow;

use aniso_particles::observe::Event;
use aniso_particles::optim::*;

struct Rosenbrock(usize);

impl Objective for Rosenbrock {
    fn dim(&self) -> usize {
        self.0
    }
    fn value_and_gradient(&mut self, x: &[f64], g: &mut [f64]) -> f64 {
        g.fill(0.0);
        let mut f = 0.0;
        for i in 0..self.0 - 1 {
            let (a, b) = (x[i + 1] - x[i] * x[i], 1.0 - x[i]);
            f += 100.0 * a * a + b * b;
            g[i] += -400.0 * a * x[i] - 2.0 * b;
            g[i + 1] += 200.0 * a;
        }
        f
    }
}

/// `½ Σ λ_i x_i²` with eigenvalues log-spaced from 1 to `cond`, rotated by a fixed permutation
/// of sign patterns so that coordinates couple (`x ↦ Hx` with a Householder reflection).
struct Quadratic {
    lambda: Vec<f64>,
    v: Vec<f64>,
}

impl Quadratic {
    fn new(n: usize, cond: f64) -> Self {
        let lambda = (0..n).map(|i| cond.powf(i as f64 / (n - 1) as f64)).collect();
        let mut v: Vec<f64> = (0..n).map(|i| ((i * 7 + 3) % 11) as f64 - 5.0).collect();
        let nv = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        v.iter_mut().for_each(|a| *a /= nv);
        Quadratic { lambda, v }
    }
    fn reflect(&self, x: &[f64]) -> Vec<f64> {
        let d: f64 = x.iter().zip(&self.v).map(|(a, b)| a * b).sum();
        x.iter().zip(&self.v).map(|(a, b)| a - 2.0 * d * b).collect()
    }
}

impl Objective for Quadratic {
    fn dim(&self) -> usize {
        self.lambda.len()
    }
    fn value_and_gradient(&mut self, x: &[f64], g: &mut [f64]) -> f64 {
        let y = self.reflect(x);
        let hy: Vec<f64> = y.iter().zip(&self.lambda).map(|(a, l)| a * l).collect();
        g.copy_from_slice(&self.reflect(&hy));
        0.5 * y.iter().zip(&hy).map(|(a, b)| a * b).sum::<f64>()
    }
}

fn run<M: Minimizer, O: Objective>(m: &mut M, o: &mut O, x: &mut [f64], iters: usize) -> (MinimizeReport, Vec<f64>) {
    let opts = MinimizeOptions { max_iterations: iters, gradient_tolerance: 1e-10, value_tolerance: 0.0 };
    let mut values = Vec::new();
    let mut obs = |e: &Event| {
        if let Event::Iteration(i) = e {
            values.push(i.value);
        }
        ControlFlow::Continue(())
    };
    let r = m.minimize(o, x, &opts, &mut obs).unwrap();
    (r, values)
}

fn assert_monotone(values: &[f64], label: &str) {
    assert!(values.windows(2).all(|w| w[1] <= w[0]), "{label}: energy increased");
}

#[test]
fn rosenbrock_quasi_newton_and_cg() {
    for n in [2, 10] {
        let start = || (0..n).map(|i| if i % 2 == 0 { -1.2 } else { 1.0 }).collect::<Vec<f64>>();
        type Case = Box<dyn Fn(&mut Vec<f64>) -> (MinimizeReport, Vec<f64>)>;
        let cases: Vec<(&str, Case)> = vec![
            ("bfgs+wolfe", Box::new(move |x| run(&mut Bfgs::new(StrongWolfe::default()), &mut Rosenbrock(n), x, 2000))),
            (
                "lbfgs+wolfe",
                Box::new(move |x| run(&mut Lbfgs::new(StrongWolfe::default()), &mut Rosenbrock(n), x, 2000)),
            ),
            (
                "lbfgs+armijo",
                Box::new(move |x| run(&mut Lbfgs::new(Backtracking::default()), &mut Rosenbrock(n), x, 4000)),
            ),
            (
                "cg+wolfe",
                Box::new(move |x| run(&mut NonlinearCg::new(StrongWolfe::for_cg()), &mut Rosenbrock(n), x, 20000)),
            ),
        ];
        for (label, f) in cases {
            let mut x = start();
            let (r, values) = f(&mut x);
            let err = x.iter().map(|v| (v - 1.0).abs()).fold(0.0, f64::max);
            assert!(err < 1e-5, "{label} n={n}: {r:?}, x error {err:e}");
            assert_monotone(&values, label);
        }
    }
}

#[test]
fn ill_conditioned_quadratics() {
    let n = 50;
    let x0: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin() + 0.5).collect();
    // CG and quasi-Newton methods on condition 10⁴.
    let mut x = x0.clone();
    let (r, v) = run(&mut NonlinearCg::new(StrongWolfe::for_cg()), &mut Quadratic::new(n, 1e4), &mut x, 2000);
    assert!(x.iter().all(|v| v.abs() < 1e-6), "cg: {r:?}");
    assert_monotone(&v, "cg");
    let mut x = x0.clone();
    let (r, v) = run(&mut Lbfgs::new(StrongWolfe::default()), &mut Quadratic::new(n, 1e4), &mut x, 2000);
    assert!(x.iter().all(|v| v.abs() < 1e-6), "lbfgs: {r:?}");
    assert_monotone(&v, "lbfgs");
    let mut x = x0.clone();
    let (r, v) = run(&mut Bfgs::new(StrongWolfe::default()), &mut Quadratic::new(n, 1e4), &mut x, 2000);
    assert!(x.iter().all(|v| v.abs() < 1e-6), "bfgs: {r:?}");
    assert_monotone(&v, "bfgs");
    // Steepest descent on condition 100 (its rate is (κ−1)/(κ+1) per step).
    let mut x = x0.clone();
    let (r, v) = run(&mut SteepestDescent::new(Backtracking::default()), &mut Quadratic::new(n, 100.0), &mut x, 20000);
    assert!(x.iter().all(|v| v.abs() < 1e-6), "sd: {r:?}");
    assert_monotone(&v, "sd");
}

#[test]
fn bfgs_refuses_what_does_not_fit() {
    let mut b = Bfgs::new(StrongWolfe::default());
    b.max_bytes = 1000;
    let mut x = vec![0.0; 20];
    let e = minimize(&mut b, &mut Rosenbrock(20), &mut x, &MinimizeOptions::default()).unwrap_err();
    assert!(e.to_string().contains("L-BFGS"), "{e}");
}

#[test]
fn observer_stops_and_bad_start() {
    let mut x = vec![-1.2, 1.0];
    let mut stop = |e: &Event| {
        if matches!(e, Event::Iteration(i) if i.iteration == 3) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let r = Lbfgs::new(StrongWolfe::default())
        .minimize(&mut Rosenbrock(2), &mut x, &MinimizeOptions::default(), &mut stop)
        .unwrap();
    assert_eq!((r.termination, r.iterations), (Termination::Stopped, 3));
    let mut bad = vec![f64::NAN, 1.0];
    assert!(
        minimize(&mut Lbfgs::new(StrongWolfe::default()), &mut Rosenbrock(2), &mut bad, &MinimizeOptions::default())
            .is_err()
    );
    let mut short = vec![1.0];
    assert!(
        minimize(&mut Lbfgs::new(StrongWolfe::default()), &mut Rosenbrock(2), &mut short, &MinimizeOptions::default())
            .is_err()
    );
}

/// Every β rule of nonlinear CG minimizes an ill-conditioned quadratic (condition 10³) with a
/// strong-Wolfe search, monotonically, and reports its own name.
#[test]
fn every_cg_beta_rule_converges() {
    fn check<B: BetaRule>(rule: B) {
        let n = 50;
        let mut x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin() + 0.5).collect();
        let mut cg = NonlinearCg::with_rule(StrongWolfe::for_cg(), rule);
        let name = cg.name();
        let (r, v) = run(&mut cg, &mut Quadratic::new(n, 1e3), &mut x, 5000);
        assert!(x.iter().all(|v| v.abs() < 1e-6), "{name}: {r:?}");
        assert_monotone(&v, name);
    }
    check(PolakRibierePlus);
    check(FletcherReeves);
    check(HestenesStiefelPlus);
    check(DaiYuan);
}

/// A user's minimizer written against the public driver: a diagonally scaled steepest descent
/// (the direction rule only), which inherits the start checks, the steepest-descent fallback,
/// the line search and the observer's events.
#[test]
fn a_user_minimizer_on_the_public_driver() {
    struct Scaled<L> {
        line: L,
        scale: Vec<f64>,
    }
    impl<L: LineSearch> Minimizer for Scaled<L> {
        fn minimize<O: Objective, Obs: aniso_particles::observe::Observer>(
            &mut self,
            objective: &mut O,
            x: &mut [f64],
            options: &MinimizeOptions,
            observer: &mut Obs,
        ) -> aniso_particles::Result<MinimizeReport> {
            let scale = self.scale.clone();
            Driver { objective, observer, options }.run(
                x,
                &mut self.line,
                |st: &State<'_>, d: &mut [f64]| {
                    for ((di, gi), si) in d.iter_mut().zip(st.g).zip(&scale) {
                        *di = -gi * si;
                    }
                },
                // Newton-like scaling: the unit step is the natural first trial.
                |_, _, _, _| 1.0,
            )
        }
        fn reset(&mut self) {}
        fn name(&self) -> &'static str {
            "scaled SD"
        }
    }
    // On a diagonal quadratic, scaling by the inverse diagonal is Newton's method: a handful of
    // iterations, against thousands for plain steepest descent at condition 10⁴.
    let n = 20;
    let diag: Vec<f64> = (0..n).map(|i| 10f64.powf(4.0 * i as f64 / (n - 1) as f64)).collect();
    struct Diagonal(Vec<f64>);
    impl Objective for Diagonal {
        fn dim(&self) -> usize {
            self.0.len()
        }
        fn value_and_gradient(&mut self, x: &[f64], g: &mut [f64]) -> f64 {
            let mut f = 0.0;
            for i in 0..x.len() {
                g[i] = self.0[i] * x[i];
                f += 0.5 * self.0[i] * x[i] * x[i];
            }
            f
        }
    }
    let mut m = Scaled { line: Backtracking::default(), scale: diag.iter().map(|d| 1.0 / d).collect() };
    let mut x = vec![1.0; n];
    let (r, v) = run(&mut m, &mut Diagonal(diag), &mut x, 100);
    assert!(x.iter().all(|v| v.abs() < 1e-8), "{r:?}");
    assert!(r.iterations <= 5, "{} iterations", r.iterations);
    assert_monotone(&v, "scaled SD");
    assert!(dot(&[1.0, 2.0], &[3.0, 4.0]) == 11.0 && norm(&[3.0, 4.0]) == 5.0);
}

/// A minimizer that breaks the contract (no step cap, no projection) is caught by the
/// organizer's relaxation with an error naming a particle; the built-in ones pass the same check.
#[test]
fn relaxation_checks_the_minimizer_contract() {
    use aniso_particles::optim::{
        Backtracking, Lbfgs, MinimizeOptions, MinimizeReport, Minimizer, Objective, Termination,
    };
    use aniso_particles::organize::{Morse, OrganizeOptions, stages};
    use aniso_particles::prelude::{PeriodicBox, Tensor, sample};
    /// Ten plain gradient steps of length `scale`, ignoring max_step and project.
    struct Reckless(f64);
    impl Minimizer for Reckless {
        fn minimize<O: Objective, Obs: aniso_particles::observe::Observer>(
            &mut self,
            objective: &mut O,
            x: &mut [f64],
            options: &MinimizeOptions,
            _observer: &mut Obs,
        ) -> aniso_particles::Result<MinimizeReport> {
            let mut g = vec![0.0; x.len()];
            let mut f = 0.0;
            for _ in 0..options.max_iterations {
                f = objective.value_and_gradient(x, &mut g);
                let n = aniso_particles::optim::norm(&g).max(1e-300);
                for (x, g) in x.iter_mut().zip(&g) {
                    *x -= self.0 * g / n;
                }
            }
            Ok(MinimizeReport {
                iterations: options.max_iterations,
                evaluations: options.max_iterations,
                value: f,
                gradient_norm: 0.0,
                termination: Termination::MaxIterations,
            })
        }
        fn reset(&mut self) {}
        fn name(&self) -> &'static str {
            "reckless"
        }
    }
    let (pts, h) = sample::distorted_grid::<2>(20, 0.0, 1.0, 0.3, 2).unwrap();
    let metrics = vec![Tensor::isotropic(h).unwrap(); pts.len()];
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let o = OrganizeOptions::new(domain);
    let morse = Morse::new(2.0).unwrap();
    for scale in [0.5, 5.0] {
        let mut pos = pts.clone();
        let err =
            stages::relax(&mut Reckless(scale), morse, &mut pos, &metrics, &o, 5, &mut ()).unwrap_err().to_string();
        assert!(err.contains("particle") && (err.contains("max_step") || err.contains("project")), "{scale}: {err}");
    }
    let mut pos = pts.clone();
    let r =
        stages::relax(&mut Lbfgs::new(Backtracking::default()), morse, &mut pos, &metrics, &o, 40, &mut ()).unwrap();
    assert!(r.steps >= 5);
}
