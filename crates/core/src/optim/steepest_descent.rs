//! Steepest descent: `d = −g`; the first trial step is twice the last accepted one
//! (METHOD §6.5), the very first one moves the variables by a unit distance.

use super::{Driver, LineSearch, MinimizeOptions, MinimizeReport, Minimizer, Objective};
use crate::error::Result;
use crate::observe::Observer;
use crate::space::Real;

/// Steepest descent with line search `L`.
#[derive(Clone, Debug, Default)]
pub struct SteepestDescent<L> {
    /// The line search.
    pub line_search: L,
}

impl<L: LineSearch> SteepestDescent<L> {
    /// Steepest descent with the given line search.
    pub fn new(line_search: L) -> Self {
        SteepestDescent { line_search }
    }
}

impl<L: LineSearch> Minimizer for SteepestDescent<L> {
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [Real],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport> {
        Driver { objective, observer, options }.run(
            x,
            &mut self.line_search,
            |st, d| {
                for (di, gi) in d.iter_mut().zip(st.g) {
                    *di = -gi;
                }
            },
            |it, last, gd, _| if it == 1 || last <= 0.0 { 1.0 / (-gd).sqrt().max(1e-300) } else { 2.0 * last },
        )
    }
    fn reset(&mut self) {}
    fn name(&self) -> &'static str {
        "steepest descent"
    }
}
