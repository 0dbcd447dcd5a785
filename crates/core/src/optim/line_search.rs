//! Line searches: backtracking with the Armijo condition, and a strong-Wolfe search
//! (bracketing and zoom with safeguarded cubic interpolation, Nocedal & Wright Alg. 3.5–3.6).

use super::Objective;
use crate::space::Real;

/// The outcome of a line search. When `accepted`, `x_new` and `g_new` hold the accepted point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineSearchResult {
    /// Whether a step was accepted.
    pub accepted: bool,
    /// The accepted step length.
    pub alpha: Real,
    /// The value at the accepted point.
    pub value: Real,
    /// Objective evaluations used.
    pub evaluations: usize,
}

/// A strategy for the step length along a descent direction.
pub trait LineSearch {
    /// Searches along `d` from `x` (value `f0`, gradient `g0`), first trying `alpha0`, never
    /// beyond `alpha_max`. Trial points are projected by the objective.
    #[allow(clippy::too_many_arguments)]
    fn search<O: Objective>(
        &mut self,
        objective: &mut O,
        x: &[Real],
        f0: Real,
        g0: &[Real],
        d: &[Real],
        alpha0: Real,
        alpha_max: Real,
        x_new: &mut [Real],
        g_new: &mut [Real],
    ) -> LineSearchResult;
}

fn trial<O: Objective>(o: &mut O, x: &[Real], d: &[Real], a: Real, x_new: &mut [Real], g_new: &mut [Real]) -> Real {
    for ((xn, xi), di) in x_new.iter_mut().zip(x).zip(d) {
        *xn = xi + a * di;
    }
    o.project(x_new);
    o.value_and_gradient(x_new, g_new)
}

/// Backtracking: halve the step until `f(x + αd) ≤ f₀ + c₁ gᵀ(x_new − x)` (Armijo).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Backtracking {
    /// Sufficient-decrease constant `c₁`.
    pub c1: Real,
    /// Factor applied to a rejected step.
    pub shrink: Real,
    /// Most evaluations.
    pub max_evaluations: usize,
}

impl Default for Backtracking {
    fn default() -> Self {
        Backtracking { c1: 1e-4, shrink: 0.5, max_evaluations: 50 }
    }
}

impl LineSearch for Backtracking {
    fn search<O: Objective>(
        &mut self,
        o: &mut O,
        x: &[Real],
        f0: Real,
        g0: &[Real],
        d: &[Real],
        alpha0: Real,
        alpha_max: Real,
        x_new: &mut [Real],
        g_new: &mut [Real],
    ) -> LineSearchResult {
        let mut a = alpha0.min(alpha_max);
        if !(a > 0.0) || !a.is_finite() {
            a = alpha_max.min(1.0);
        }
        let mut step = vec![0.0; x.len()];
        for k in 1..=self.max_evaluations {
            let f = trial(o, x, d, a, x_new, g_new);
            // Decrease predicted by the actual (possibly projected) step.
            for ((s, xn), xi) in step.iter_mut().zip(x_new.iter()).zip(x) {
                *s = xn - xi;
            }
            let pred = o.dot(g0, &step);
            let ok = if pred < 0.0 { f <= f0 + self.c1 * pred } else { f < f0 };
            if f.is_finite() && ok && g_new.iter().all(|v| v.is_finite()) {
                return LineSearchResult { accepted: true, alpha: a, value: f, evaluations: k };
            }
            a *= self.shrink;
        }
        LineSearchResult { accepted: false, alpha: 0.0, value: f0, evaluations: self.max_evaluations }
    }
}

/// A line search for the strong Wolfe conditions `f(x + αd) ≤ f₀ + c₁ α g₀ᵀd` and
/// `|g(x + αd)ᵀd| ≤ c₂ |g₀ᵀd|`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StrongWolfe {
    /// Sufficient-decrease constant `c₁`.
    pub c1: Real,
    /// Curvature constant `c₂` (0.9 for quasi-Newton, 0.1 for conjugate gradients).
    pub c2: Real,
    /// Most evaluations.
    pub max_evaluations: usize,
}

impl Default for StrongWolfe {
    fn default() -> Self {
        StrongWolfe { c1: 1e-4, c2: 0.9, max_evaluations: 40 }
    }
}

impl StrongWolfe {
    /// The usual constants for nonlinear conjugate gradients (`c₂ = 0.1`).
    pub fn for_cg() -> Self {
        StrongWolfe { c2: 0.1, ..Self::default() }
    }
}

/// Minimizer of the cubic through (a, fa, da) and (b, fb, db), safeguarded into the interval.
fn cubic_min(a: Real, fa: Real, da: Real, b: Real, fb: Real, db: Real) -> Real {
    let d1 = da + db - 3.0 * (fa - fb) / (a - b);
    let disc = d1 * d1 - da * db;
    let (lo, hi) = (a.min(b), a.max(b));
    let mid = 0.5 * (a + b);
    if disc < 0.0 {
        return mid;
    }
    let d2 = disc.sqrt() * (b - a).signum();
    let t = b - (b - a) * (db + d2 - d1) / (db - da + 2.0 * d2);
    let margin = 0.1 * (hi - lo);
    if t.is_finite() && t > lo + margin && t < hi - margin { t } else { mid }
}

impl LineSearch for StrongWolfe {
    fn search<O: Objective>(
        &mut self,
        o: &mut O,
        x: &[Real],
        f0: Real,
        g0: &[Real],
        d: &[Real],
        alpha0: Real,
        alpha_max: Real,
        x_new: &mut [Real],
        g_new: &mut [Real],
    ) -> LineSearchResult {
        let dphi0 = o.dot(g0, d);
        let fail = |evals| LineSearchResult { accepted: false, alpha: 0.0, value: f0, evaluations: evals };
        if !(dphi0 < 0.0) {
            return fail(0);
        }
        let mut evals = 0;
        let mut eval = |a: Real, x_new: &mut [Real], g_new: &mut [Real], evals: &mut usize| {
            *evals += 1;
            let f = trial(o, x, d, a, x_new, g_new);
            let dphi = o.dot(g_new, d);
            if f.is_finite() && dphi.is_finite() { (f, dphi) } else { (Real::INFINITY, Real::NAN) }
        };
        let armijo = |a: Real, f: Real| f <= f0 + self.c1 * a * dphi0;
        let curvature = |dphi: Real| dphi.abs() <= -self.c2 * dphi0;
        let mut a_prev = 0.0;
        let (mut f_prev, mut d_prev) = (f0, dphi0);
        let mut a = alpha0.min(alpha_max);
        if !(a > 0.0) || !a.is_finite() {
            a = alpha_max.min(1.0);
        }
        // Bracketing phase: (lo, hi) with lo the best point satisfying sufficient decrease.
        let (mut lo, mut hi);
        loop {
            let (f, dphi) = eval(a, x_new, g_new, &mut evals);
            if !armijo(a, f) || (evals > 1 && f >= f_prev) {
                lo = (a_prev, f_prev, d_prev);
                hi = (a, f, dphi);
                break;
            }
            if curvature(dphi) {
                return LineSearchResult { accepted: true, alpha: a, value: f, evaluations: evals };
            }
            if dphi >= 0.0 {
                lo = (a, f, dphi);
                hi = (a_prev, f_prev, d_prev);
                break;
            }
            if a >= alpha_max || evals >= self.max_evaluations {
                // Sufficient decrease holds at the cap: accept it (the cap is the objective's).
                return LineSearchResult { accepted: true, alpha: a, value: f, evaluations: evals };
            }
            a_prev = a;
            f_prev = f;
            d_prev = dphi;
            a = (2.0 * a).min(alpha_max);
        }
        // Zoom phase.
        while evals < self.max_evaluations {
            let a = if hi.1.is_finite() && hi.2.is_finite() {
                cubic_min(lo.0, lo.1, lo.2, hi.0, hi.1, hi.2)
            } else {
                0.5 * (lo.0 + hi.0)
            };
            let (f, dphi) = eval(a, x_new, g_new, &mut evals);
            if !armijo(a, f) || f >= lo.1 {
                hi = (a, f, dphi);
            } else {
                if curvature(dphi) {
                    return LineSearchResult { accepted: true, alpha: a, value: f, evaluations: evals };
                }
                if dphi * (hi.0 - lo.0) >= 0.0 {
                    hi = lo;
                }
                lo = (a, f, dphi);
            }
            if (hi.0 - lo.0).abs() <= 1e-14 * lo.0.abs().max(1e-300) {
                break;
            }
        }
        // Out of evaluations: the best sufficient-decrease point, if any, is still a descent step.
        if lo.0 > 0.0 && lo.1 < f0 {
            let (f, _) = eval(lo.0, x_new, g_new, &mut evals);
            if f < f0 {
                return LineSearchResult { accepted: true, alpha: lo.0, value: f, evaluations: evals };
            }
        }
        fail(evals)
    }
}
