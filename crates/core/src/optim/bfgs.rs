//! Dense BFGS: the inverse Hessian approximation `H` (n × n) is updated with every step whose
//! curvature `sᵀy` is positive, `H ← (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ`, `ρ = 1/(yᵀs)`, and
//! scaled by `sᵀy / yᵀy` before the first update. Refuses problems whose `H` would not fit in
//! `max_bytes`.

use super::{Driver, LineSearch, MinimizeOptions, MinimizeReport, Minimizer, Objective, dot};
use crate::error::{Error, Result};
use crate::observe::Observer;
use crate::space::Real;

/// Dense BFGS with line search `L`.
#[derive(Clone, Debug)]
pub struct Bfgs<L> {
    /// The line search (a strong-Wolfe search keeps `sᵀy > 0`).
    pub line_search: L,
    /// The largest inverse-Hessian storage accepted, in bytes (default 2 GiB).
    pub max_bytes: usize,
    h: Vec<Real>,
    updated: bool,
}

impl<L: LineSearch> Bfgs<L> {
    /// Dense BFGS with the given line search.
    pub fn new(line_search: L) -> Self {
        Bfgs { line_search, max_bytes: 2 << 30, h: Vec::new(), updated: false }
    }
}

impl<L: LineSearch + Default> Default for Bfgs<L> {
    fn default() -> Self {
        Self::new(L::default())
    }
}

impl<L: LineSearch> Minimizer for Bfgs<L> {
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [Real],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport> {
        let n = objective.dim();
        let bytes = n.saturating_mul(n).saturating_mul(std::mem::size_of::<Real>());
        if bytes > self.max_bytes {
            return Err(Error::param(
                "bfgs",
                format!(
                    "{n} variables need {bytes} bytes of inverse Hessian, above max_bytes = {}; use L-BFGS",
                    self.max_bytes
                ),
            ));
        }
        if self.h.len() != n * n {
            self.h = vec![0.0; n * n];
            self.updated = false;
        }
        if !self.updated {
            self.h.fill(0.0);
            for i in 0..n {
                self.h[i * n + i] = 1.0;
            }
        }
        let Bfgs { line_search, h, updated, .. } = self;
        let mut hy = vec![0.0; n];
        Driver { objective, observer, options }.run(
            x,
            line_search,
            |st, d| {
                if st.iteration > 1 {
                    let sy = st.dot(st.s, st.y);
                    let yy = st.dot(st.y, st.y);
                    if sy > 1e-12 * (st.dot(st.s, st.s) * yy).sqrt() {
                        if !*updated {
                            let scale = sy / yy;
                            h.iter_mut().for_each(|v| *v *= scale);
                            *updated = true;
                        }
                        let rho = 1.0 / sy;
                        for i in 0..n {
                            hy[i] = dot(&h[i * n..(i + 1) * n], st.y);
                        }
                        let yhy = st.dot(st.y, &hy);
                        let c = rho * rho * yhy + rho;
                        for i in 0..n {
                            let row = &mut h[i * n..(i + 1) * n];
                            for j in 0..n {
                                row[j] += c * st.s[i] * st.s[j] - rho * (hy[i] * st.s[j] + st.s[i] * hy[j]);
                            }
                        }
                    }
                }
                for i in 0..n {
                    d[i] = -dot(&h[i * n..(i + 1) * n], st.g);
                }
            },
            |it, _, gd, _| if it == 1 { 1.0 / (-gd).sqrt().max(1e-300) } else { 1.0 },
        )
    }
    fn reset(&mut self) {
        self.h.clear();
        self.updated = false;
    }
    fn name(&self) -> &'static str {
        "BFGS"
    }
}
