//! Explicit Runge–Kutta schemes for `dy/dt = f(t, y)` on a flat state vector.
//!
//! A scheme of `s` stages with Butcher tableau `(a, b, c)` advances `y_n` by
//! `k_i = f(t_n + c_i Δt, y_n + Δt Σ_{j<i} a_ij k_j)`, `y_{n+1} = y_n + Δt Σ_i b_i k_i`.
//! Forward Euler (order 1), Heun's method (the explicit trapezoidal rule, order 2) and the
//! classical fourth-order method are provided; their orders are measured in the tests on a
//! problem with an exact solution. The first stage is evaluated separately
//! ([`RungeKutta::first_stage`]), so that a caller can choose `Δt` from it (the velocity sets the
//! advection limit) without evaluating `f` twice.

use crate::error::{Error, Result};
use crate::space::Real;

/// An explicit Runge–Kutta scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scheme {
    /// Forward Euler, order 1.
    Euler,
    /// Heun's method (explicit trapezoidal rule), order 2.
    Rk2,
    /// The classical four-stage method, order 4.
    Rk4,
}

impl Scheme {
    /// The design order of accuracy.
    pub fn order(self) -> usize {
        match self {
            Scheme::Euler => 1,
            Scheme::Rk2 => 2,
            Scheme::Rk4 => 4,
        }
    }

    /// Number of stages (evaluations of `f` per step).
    pub fn stages(self) -> usize {
        self.tableau().1.len()
    }

    /// The half-width of the stability interval on the negative real axis (`Δt λ ≥ −β` is stable
    /// for a real eigenvalue `λ < 0`): 2 for Euler and Heun, 2.785 for RK4.
    pub fn real_stability(self) -> Real {
        match self {
            Scheme::Euler | Scheme::Rk2 => 2.0,
            Scheme::Rk4 => 2.785,
        }
    }

    /// `(a, b, c)`: `a` row by row below the diagonal.
    fn tableau(self) -> (&'static [&'static [Real]], &'static [Real], &'static [Real]) {
        match self {
            Scheme::Euler => (&[&[]], &[1.0], &[0.0]),
            Scheme::Rk2 => (&[&[], &[1.0]], &[0.5, 0.5], &[0.0, 1.0]),
            Scheme::Rk4 => (
                &[&[], &[0.5], &[0.0, 0.5], &[0.0, 0.0, 1.0]],
                &[1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
                &[0.0, 0.5, 0.5, 1.0],
            ),
        }
    }

    /// Parses `euler`, `rk2` or `rk4`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "euler" => Ok(Scheme::Euler),
            "rk2" => Ok(Scheme::Rk2),
            "rk4" => Ok(Scheme::Rk4),
            _ => Err(Error::param("scheme", format!("expected euler, rk2 or rk4, got `{s}`"))),
        }
    }
}

/// A Runge–Kutta integrator with its stage storage (allocated once per state size).
#[derive(Clone, Debug)]
pub struct RungeKutta {
    scheme: Scheme,
    k: Vec<Vec<Real>>,
    stage: Vec<Real>,
    first_ready: bool,
}

impl RungeKutta {
    /// An integrator for `scheme`.
    pub fn new(scheme: Scheme) -> Self {
        RungeKutta { scheme, k: Vec::new(), stage: Vec::new(), first_ready: false }
    }

    /// The scheme.
    pub fn scheme(&self) -> Scheme {
        self.scheme
    }

    fn ensure(&mut self, n: usize) {
        if self.stage.len() != n || self.k.len() != self.scheme.stages() {
            self.k = vec![vec![0.0; n]; self.scheme.stages()];
            self.stage = vec![0.0; n];
        }
    }

    /// Evaluates the first stage `k_1 = f(t, y)` and returns it; the next [`RungeKutta::step`]
    /// on the same `y` and `t` reuses it.
    pub fn first_stage<F>(&mut self, y: &[Real], t: Real, f: &mut F) -> Result<&[Real]>
    where
        F: FnMut(Real, &[Real], &mut [Real]) -> Result<()>,
    {
        self.ensure(y.len());
        f(t, y, &mut self.k[0])?;
        self.first_ready = true;
        Ok(&self.k[0])
    }

    /// Advances `y` from `t` by `dt`. Fails on a non-finite `dt`; `y` is left unchanged when `f`
    /// fails.
    pub fn step<F>(&mut self, y: &mut [Real], t: Real, dt: Real, f: &mut F) -> Result<()>
    where
        F: FnMut(Real, &[Real], &mut [Real]) -> Result<()>,
    {
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(Error::param("dt", format!("must be positive and finite, got {dt}")));
        }
        if !self.first_ready || self.stage.len() != y.len() {
            self.first_stage(y, t, f)?;
        }
        self.first_ready = false;
        let (a, b, c) = self.scheme.tableau();
        for i in 1..b.len() {
            self.stage.copy_from_slice(y);
            for (j, &aij) in a[i].iter().enumerate() {
                if aij != 0.0 {
                    for (s, k) in self.stage.iter_mut().zip(&self.k[j]) {
                        *s += dt * aij * k;
                    }
                }
            }
            f(t + c[i] * dt, &self.stage, &mut self.k[i])?;
        }
        for (i, &bi) in b.iter().enumerate() {
            for (v, k) in y.iter_mut().zip(&self.k[i]) {
                *v += dt * bi * k;
            }
        }
        Ok(())
    }
}
