//! Nonlinear conjugate gradients `d = −g + β d₋` with the β rule as a type parameter
//! ([`BetaRule`]: Polak–Ribière+ by default, Fletcher–Reeves, Hestenes–Stiefel+, Dai–Yuan;
//! Nocedal & Wright §5.2), restarted with steepest descent every `restart` iterations, whenever
//! β is not finite, and whenever `d` is not a descent direction.

use std::fmt::Debug;

use super::{Driver, LineSearch, MinimizeOptions, MinimizeReport, Minimizer, Objective, State};
use crate::error::Result;
use crate::observe::Observer;
use crate::space::Real;

/// The β of a nonlinear CG step from the gradient `g`, the previous gradient `g₋`, their
/// difference `y = g − g₋` and the previous direction `d₋` (a non-finite β restarts with
/// steepest descent), in the objective's inner product ([`State::dot`]).
pub trait BetaRule: Copy + Debug + Default {
    /// `β` from `st.g`, `st.g_prev`, `st.y` and `st.d_prev`.
    fn beta(&self, st: &State<'_>) -> Real;
    /// The method's name.
    fn name(&self) -> &'static str;
}

/// Polak–Ribière+: `β = max(0, gᵀ(g − g₋) / g₋ᵀg₋)` (the default: restarts itself where the
/// directions lose conjugacy).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PolakRibierePlus;

impl BetaRule for PolakRibierePlus {
    fn beta(&self, st: &State<'_>) -> Real {
        (st.dot(st.g, st.y) / st.dot(st.g_prev, st.g_prev)).max(0.0)
    }
    fn name(&self) -> &'static str {
        "nonlinear CG (PR+)"
    }
}

/// Fletcher–Reeves: `β = gᵀg / g₋ᵀg₋` (global convergence with a strong-Wolfe search of `c₂ < ½`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FletcherReeves;

impl BetaRule for FletcherReeves {
    fn beta(&self, st: &State<'_>) -> Real {
        st.dot(st.g, st.g) / st.dot(st.g_prev, st.g_prev)
    }
    fn name(&self) -> &'static str {
        "nonlinear CG (FR)"
    }
}

/// Hestenes–Stiefel+: `β = max(0, gᵀ(g − g₋) / d₋ᵀ(g − g₋))`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HestenesStiefelPlus;

impl BetaRule for HestenesStiefelPlus {
    fn beta(&self, st: &State<'_>) -> Real {
        (st.dot(st.g, st.y) / st.dot(st.d_prev, st.y)).max(0.0)
    }
    fn name(&self) -> &'static str {
        "nonlinear CG (HS+)"
    }
}

/// Dai–Yuan: `β = gᵀg / d₋ᵀ(g − g₋)` (a descent direction under any Wolfe search).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DaiYuan;

impl BetaRule for DaiYuan {
    fn beta(&self, st: &State<'_>) -> Real {
        st.dot(st.g, st.g) / st.dot(st.d_prev, st.y)
    }
    fn name(&self) -> &'static str {
        "nonlinear CG (DY)"
    }
}

/// Nonlinear conjugate gradients with line search `L` and β rule `B`.
#[derive(Clone, Debug, Default)]
pub struct NonlinearCg<L, B = PolakRibierePlus> {
    /// The line search (a strong-Wolfe search with `c₂ = 0.1` suits CG best).
    pub line_search: L,
    /// Restart period (0: the number of variables).
    pub restart: usize,
    /// The β rule.
    pub rule: B,
}

impl<L: LineSearch> NonlinearCg<L, PolakRibierePlus> {
    /// PR+ CG with the given line search, restarting every `n` iterations.
    pub fn new(line_search: L) -> Self {
        NonlinearCg { line_search, restart: 0, rule: PolakRibierePlus }
    }
}

impl<L: LineSearch, B: BetaRule> NonlinearCg<L, B> {
    /// CG with the given line search and β rule.
    pub fn with_rule(line_search: L, rule: B) -> Self {
        NonlinearCg { line_search, restart: 0, rule }
    }
}

impl<L: LineSearch, B: BetaRule> Minimizer for NonlinearCg<L, B> {
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [Real],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport> {
        let period = if self.restart == 0 { objective.dim().max(1) } else { self.restart };
        let rule = self.rule;
        Driver { objective, observer, options }.run(
            x,
            &mut self.line_search,
            |st, d| {
                let gg_prev = st.dot(st.g_prev, st.g_prev);
                let restart = st.iteration == 1 || (st.iteration - 1) % period == 0 || gg_prev == 0.0;
                let beta = if restart { 0.0 } else { rule.beta(st) };
                let beta = if beta.is_finite() { beta } else { 0.0 };
                for ((di, gi), dp) in d.iter_mut().zip(st.g).zip(st.d_prev) {
                    *di = -gi + beta * dp;
                }
            },
            // Nocedal & Wright (3.60): keep the first-order change of the last step.
            |it, last, gd, gd_prev| {
                if it == 1 || last <= 0.0 {
                    1.0 / (-gd).sqrt().max(1e-300)
                } else {
                    (last * gd_prev / gd).min(4.0 * last)
                }
            },
        )
    }
    fn reset(&mut self) {}
    fn name(&self) -> &'static str {
        self.rule.name()
    }
}
