//! Minimization: objectives, line searches and minimizers, composed at compile time
//! (`Lbfgs<StrongWolfe>`, `SteepestDescent<Backtracking>`, …).
//!
//! An [`Objective`] evaluates value and gradient in one fused call over flat `&[f64]` variables
//! (for particles: the positions). It may restrict steps ([`Objective::max_step`], e.g. a particle
//! moves at most a fraction of its shortest axis), project trial points onto a feasible set
//! ([`Objective::project`], e.g. a box) and define the inner product of its variables
//! ([`Objective::dot`], e.g. a sum over the ranks of a distributed run, where each rank holds its
//! own particles' positions: every minimizer and line search measures with it). A
//! [`LineSearch`] finds an acceptable step along a descent direction; a [`Minimizer`] chooses the
//! directions. Every accepted step lowers the objective (sufficient decrease), so minimizers are
//! monotone.

mod bfgs;
mod lbfgs;
mod line_search;
mod nonlinear_cg;
mod steepest_descent;

pub use bfgs::Bfgs;
pub use lbfgs::Lbfgs;
pub use line_search::{Backtracking, LineSearch, LineSearchResult, StrongWolfe};
pub use nonlinear_cg::{BetaRule, DaiYuan, FletcherReeves, HestenesStiefelPlus, NonlinearCg, PolakRibierePlus};
pub use steepest_descent::SteepestDescent;

use crate::error::{Error, Result};
use crate::observe::{Event, IterationInfo, Observer};
use crate::space::Real;

/// A differentiable objective over flat variables.
pub trait Objective {
    /// Number of variables.
    fn dim(&self) -> usize;
    /// Writes the gradient at `x` into `g` and returns the value.
    fn value_and_gradient(&mut self, x: &[Real], g: &mut [Real]) -> Real;
    /// The largest step `α` allowed along `d` from `x` (default: unbounded).
    fn max_step(&self, _x: &[Real], _d: &[Real]) -> Real {
        Real::INFINITY
    }
    /// Projects a trial point onto the feasible set (default: none).
    fn project(&self, _x: &mut [Real]) {}
    /// The inner product of the variables' space (default: `aᵀb`, [`dot`]). Every minimizer and
    /// line search of this module measures gradients, steps and directions with it, so an
    /// objective whose variables are spread over the ranks of a distributed run sums over the
    /// ranks here (in a fixed order: every rank then takes the same steps and stops at the same
    /// iteration). Only [`Bfgs`], whose dense inverse Hessian couples every pair of variables,
    /// also multiplies rows of its matrix with plain [`dot`].
    fn dot(&self, a: &[Real], b: &[Real]) -> Real {
        dot(a, b)
    }
}

/// Why a minimization stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Termination {
    /// `|g| ≤ gradient_tolerance · max(1, |g₀|)`.
    GradientTolerance,
    /// The relative decrease of the value in one step fell below `value_tolerance`.
    ValueTolerance,
    /// `max_iterations` reached.
    MaxIterations,
    /// No step satisfying the line search's conditions was found (the point is kept).
    LineSearchFailed,
    /// The observer asked to stop.
    Stopped,
}

/// Options shared by every minimizer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MinimizeOptions {
    /// Most iterations.
    pub max_iterations: usize,
    /// Relative gradient tolerance.
    pub gradient_tolerance: Real,
    /// Relative value-decrease tolerance per step.
    pub value_tolerance: Real,
}

impl Default for MinimizeOptions {
    fn default() -> Self {
        MinimizeOptions { max_iterations: 1000, gradient_tolerance: 1e-8, value_tolerance: 1e-14 }
    }
}

/// The outcome of a minimization.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MinimizeReport {
    /// Iterations taken.
    pub iterations: usize,
    /// Objective evaluations.
    pub evaluations: usize,
    /// Final value.
    pub value: Real,
    /// Final gradient norm.
    pub gradient_norm: Real,
    /// Why it stopped.
    pub termination: Termination,
}

/// A minimizer: chooses search directions, delegates step lengths to its line search.
pub trait Minimizer {
    /// Minimizes from `x` (updated in place).
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [Real],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport>;
    /// Forgets curvature and step history (call when the number of variables changes).
    fn reset(&mut self);
    /// A short name for tables.
    fn name(&self) -> &'static str;
}

/// `aᵀb`.
pub fn dot(a: &[Real], b: &[Real]) -> Real {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `|a|₂`.
pub fn norm(a: &[Real]) -> Real {
    dot(a, a).sqrt()
}

/// The loop every minimizer shares, public so that a user's minimizer is a direction rule and a
/// first-step guess, not a copy of the loop: [`Driver::run`] checks the start, asks the rule for
/// a direction (falling back to steepest descent where it is not a descent direction), caps the
/// step by [`Objective::max_step`], lets the line search (which calls [`Objective::project`])
/// find the step, reports every iteration to the observer ([`Event::Iteration`](crate::observe::Event))
/// and stops on the tolerances of [`MinimizeOptions`] or when the observer asks. Honouring
/// `max_step`, `project` and the objective's inner product ([`Objective::dot`], which a
/// direction rule reads as [`State::dot`]) is the contract of every [`Minimizer`]; the driver
/// keeps it.
pub struct Driver<'a, O, Obs> {
    /// The objective.
    pub objective: &'a mut O,
    /// Sees every iteration.
    pub observer: &'a mut Obs,
    /// Tolerances and the iteration cap.
    pub options: &'a MinimizeOptions,
}

/// What a direction rule sees at iteration `iteration` (from 1).
pub struct State<'a> {
    /// The gradient at the current point.
    pub g: &'a [Real],
    /// The gradient at the previous point (zeros at iteration 1).
    pub g_prev: &'a [Real],
    /// The previous direction (zeros at iteration 1).
    pub d_prev: &'a [Real],
    /// The previous step `x − x₋` (zeros at iteration 1).
    pub s: &'a [Real],
    /// The previous gradient change `g − g₋` (zeros at iteration 1).
    pub y: &'a [Real],
    /// The iteration, from 1.
    pub iteration: usize,
    /// The objective's inner product ([`Objective::dot`]).
    inner: &'a dyn Fn(&[Real], &[Real]) -> Real,
}

impl State<'_> {
    /// `aᵀb` in the objective's inner product ([`Objective::dot`]): what a direction rule uses,
    /// so that it holds for variables spread over the ranks of a distributed run.
    pub fn dot(&self, a: &[Real], b: &[Real]) -> Real {
        (self.inner)(a, b)
    }
    /// `|a|` in the objective's inner product.
    pub fn norm(&self, a: &[Real]) -> Real {
        self.dot(a, a).sqrt()
    }
}

impl<O: Objective, Obs: Observer> Driver<'_, O, Obs> {
    /// Runs the loop from `x` (updated in place) with a direction rule `dir(state, d)` (fills
    /// `d`) and a line search; `alpha_guess(iteration, last_alpha, gᵀd, previous gᵀd)` gives the
    /// first trial step (capped by `max_step`).
    pub fn run<L: LineSearch>(
        &mut self,
        x: &mut [Real],
        line: &mut L,
        mut dir: impl FnMut(&State<'_>, &mut [Real]),
        mut alpha_guess: impl FnMut(usize, Real, Real, Real) -> Real,
    ) -> Result<MinimizeReport> {
        let n = self.objective.dim();
        if x.len() != n {
            return Err(Error::LengthMismatch { what: "variables".into(), expected: n, found: x.len() });
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: "start point".into(), index: i, value: x[i] });
        }
        let mut g = vec![0.0; n];
        let mut f = self.objective.value_and_gradient(x, &mut g);
        let mut evaluations = 1;
        if !f.is_finite() || g.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: "objective at the start point".into(), index: 0, value: f });
        }
        let norm_of = |o: &O, v: &[Real]| o.dot(v, v).sqrt();
        let g0 = norm_of(self.objective, &g).max(1.0);
        let (mut g_prev, mut d_prev, mut s, mut y) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let mut d = vec![0.0; n];
        let mut x_new = vec![0.0; n];
        let mut g_new = vec![0.0; n];
        let mut last_alpha = 0.0;
        let mut gd_prev = 0.0;
        let mut iteration = 0;
        let termination = loop {
            let gn = norm_of(self.objective, &g);
            if gn <= self.options.gradient_tolerance * g0 {
                break Termination::GradientTolerance;
            }
            if iteration >= self.options.max_iterations {
                break Termination::MaxIterations;
            }
            iteration += 1;
            {
                let o: &O = self.objective;
                let inner = |a: &[Real], b: &[Real]| o.dot(a, b);
                dir(&State { g: &g, g_prev: &g_prev, d_prev: &d_prev, s: &s, y: &y, iteration, inner: &inner }, &mut d);
            }
            let mut gd = self.objective.dot(&g, &d);
            if !(gd < 0.0) || d.iter().any(|v| !v.is_finite()) {
                // Not a descent direction: fall back to steepest descent.
                for (di, gi) in d.iter_mut().zip(&g) {
                    *di = -gi;
                }
                gd = -gn * gn;
            }
            let alpha_max = self.objective.max_step(x, &d);
            let alpha0 = alpha_guess(iteration, last_alpha, gd, gd_prev).min(alpha_max);
            let mut res = line.search(self.objective, x, f, &g, &d, alpha0, alpha_max, &mut x_new, &mut g_new);
            evaluations += res.evaluations;
            if !res.accepted && gd != -gn * gn {
                // The method's direction failed: try steepest descent once before giving up.
                for (di, gi) in d.iter_mut().zip(&g) {
                    *di = -gi;
                }
                gd = -gn * gn;
                let alpha_max = self.objective.max_step(x, &d);
                let alpha0 = (1.0 / gn).min(alpha_max);
                res = line.search(self.objective, x, f, &g, &d, alpha0, alpha_max, &mut x_new, &mut g_new);
                evaluations += res.evaluations;
            }
            if !res.accepted {
                break Termination::LineSearchFailed;
            }
            for i in 0..n {
                s[i] = x_new[i] - x[i];
                y[i] = g_new[i] - g[i];
            }
            g_prev.copy_from_slice(&g);
            d_prev.copy_from_slice(&d);
            x.copy_from_slice(&x_new);
            g.copy_from_slice(&g_new);
            let f_old = f;
            f = res.value;
            last_alpha = res.alpha;
            gd_prev = gd;
            let info = IterationInfo {
                iteration,
                value: f,
                gradient_norm: norm_of(self.objective, &g),
                step: res.alpha,
                evaluations,
            };
            if self.observer.observe(&Event::Iteration(info)).is_break() {
                break Termination::Stopped;
            }
            if (f_old - f).abs() <= self.options.value_tolerance * f_old.abs().max(Real::MIN_POSITIVE) {
                break Termination::ValueTolerance;
            }
        };
        let gradient_norm = norm_of(self.objective, &g);
        Ok(MinimizeReport { iterations: iteration, evaluations, value: f, gradient_norm, termination })
    }
}

/// Runs `minimizer` without an observer.
pub fn minimize<M: Minimizer, O: Objective>(
    minimizer: &mut M,
    objective: &mut O,
    x: &mut [Real],
    options: &MinimizeOptions,
) -> Result<MinimizeReport> {
    minimizer.minimize(objective, x, options, &mut ())
}
