//! Limited-memory BFGS: the last `memory` pairs `(s, y)` with positive curvature, applied by
//! the two-loop recursion with initial scaling `γ = sᵀy / yᵀy`.

use std::collections::VecDeque;

use super::{Driver, LineSearch, MinimizeOptions, MinimizeReport, Minimizer, Objective};
use crate::error::Result;
use crate::observe::Observer;
use crate::space::Real;

/// L-BFGS with line search `L`.
#[derive(Clone, Debug)]
pub struct Lbfgs<L> {
    /// The line search.
    pub line_search: L,
    /// Number of stored pairs.
    pub memory: usize,
    pairs: VecDeque<(Vec<Real>, Vec<Real>, Real)>,
}

impl<L: LineSearch> Lbfgs<L> {
    /// L-BFGS with the given line search and 10 stored pairs.
    pub fn new(line_search: L) -> Self {
        Lbfgs { line_search, memory: 10, pairs: VecDeque::new() }
    }
}

impl<L: LineSearch + Default> Default for Lbfgs<L> {
    fn default() -> Self {
        Self::new(L::default())
    }
}

impl<L: LineSearch> Minimizer for Lbfgs<L> {
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [Real],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport> {
        let n = objective.dim();
        if self.pairs.front().is_some_and(|p| p.0.len() != n) {
            self.pairs.clear();
        }
        let memory = self.memory.max(1);
        let Lbfgs { line_search, pairs, .. } = self;
        let mut alpha = vec![0.0; memory];
        Driver { objective, observer, options }.run(
            x,
            line_search,
            |st, d| {
                if st.iteration > 1 {
                    let sy = st.dot(st.s, st.y);
                    if sy > 1e-12 * (st.dot(st.s, st.s) * st.dot(st.y, st.y)).sqrt() {
                        let (mut s, mut y) = if pairs.len() == memory {
                            let (s, y, _) = pairs.pop_front().expect("full");
                            (s, y)
                        } else {
                            (vec![0.0; n], vec![0.0; n])
                        };
                        s.copy_from_slice(st.s);
                        y.copy_from_slice(st.y);
                        pairs.push_back((s, y, 1.0 / sy));
                    }
                }
                for (di, gi) in d.iter_mut().zip(st.g) {
                    *di = -gi;
                }
                for (k, (s, y, rho)) in pairs.iter().enumerate().rev() {
                    let a = rho * st.dot(s, d);
                    alpha[k] = a;
                    d.iter_mut().zip(y).for_each(|(di, yi)| *di -= a * yi);
                }
                if let Some((s, y, _)) = pairs.back() {
                    let gamma = st.dot(s, y) / st.dot(y, y);
                    d.iter_mut().for_each(|v| *v *= gamma);
                }
                for (k, (s, y, rho)) in pairs.iter().enumerate() {
                    let b = rho * st.dot(y, d);
                    let a = alpha[k];
                    d.iter_mut().zip(s).for_each(|(di, si)| *di += (a - b) * si);
                }
            },
            |it, _, gd, _| if it == 1 { 1.0 / (-gd).sqrt().max(1e-300) } else { 1.0 },
        )
    }
    fn reset(&mut self) {
        self.pairs.clear();
    }
    fn name(&self) -> &'static str {
        "L-BFGS"
    }
}
