//! Nonlinear conjugate gradients, Polak–Ribière+ (`β = max(0, gᵀ(g − g₋)/g₋ᵀg₋)`), restarted
//! with steepest descent every `restart` iterations and whenever `d` is not a descent direction.

use super::{Driver, LineSearch, MinimizeOptions, MinimizeReport, Minimizer, Objective, dot};
use crate::error::Result;
use crate::observe::Observer;
use crate::space::Real;

/// Polak–Ribière+ conjugate gradients with line search `L`.
#[derive(Clone, Debug, Default)]
pub struct NonlinearCg<L> {
    /// The line search (a strong-Wolfe search with `c₂ = 0.1` suits CG best).
    pub line_search: L,
    /// Restart period (0: the number of variables).
    pub restart: usize,
}

impl<L: LineSearch> NonlinearCg<L> {
    /// PR+ CG with the given line search, restarting every `n` iterations.
    pub fn new(line_search: L) -> Self {
        NonlinearCg { line_search, restart: 0 }
    }
}

impl<L: LineSearch> Minimizer for NonlinearCg<L> {
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [Real],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport> {
        let period = if self.restart == 0 { objective.dim().max(1) } else { self.restart };
        Driver { objective, observer, options }.run(
            x,
            &mut self.line_search,
            |st, d| {
                let gg_prev = dot(st.g_prev, st.g_prev);
                let restart = st.iteration == 1 || (st.iteration - 1) % period == 0 || gg_prev == 0.0;
                let beta = if restart {
                    0.0
                } else {
                    let num: Real = st.g.iter().zip(st.g_prev).map(|(g, gp)| g * (g - gp)).sum();
                    (num / gg_prev).max(0.0)
                };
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
        "nonlinear CG (PR+)"
    }
}
