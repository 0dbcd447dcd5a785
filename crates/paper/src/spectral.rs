//! An independent reference solver for the 2D Burgers case (METHOD §7.4): pseudo-spectral on a
//! uniform `n × n` Fourier grid of the doubly periodic unit square.
//!
//! The equation `∂u/∂t + Re u (∂u/∂x + ∂u/∂y) = Δu` is written in conservation form,
//! `∂û/∂t = −Re i(k_x + k_y) (u²/2)^ − |k|² û`, with `k = 2π m`. The product `u²` is formed on
//! the grid and its transform truncated by the 2/3 rule (modes `|m_x|, |m_y| > n/3` are zero),
//! which removes the aliasing of the quadratic term exactly. The diffusion is integrated exactly
//! by an integrating factor `e^{|k|² t}` and the rest by the classical RK4 (IF-RK4), so the
//! only time-step restriction is the advective one, `Δt ≤ c / (Re max|u| (k_x + k_y)_max)`.
//! The solution is a trigonometric polynomial; [`SpectralSolution::eval`] evaluates it exactly at
//! any point (no interpolation error). Its accuracy is measured by refinement
//! ([`SpectralBurgers::refinement_study`]), never assumed.

use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::f64::consts::TAU;
use std::sync::Arc;

use aniso_particles::error::{Error, Result};
use aniso_particles::space::Real;

type C = Complex<Real>;

/// The pseudo-spectral solver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpectralBurgers {
    /// Grid points per axis (even, at least 8).
    pub n: usize,
    /// The Reynolds number `Re` (0 gives the heat equation).
    pub re: Real,
    /// Advective CFL number `c` of the step `Δt = c / (Re max|u| · 2 k_max)` (default 0.5).
    pub cfl: Real,
}

/// A solution: its Fourier coefficients and grid values at the final time.
#[derive(Clone, Debug)]
pub struct SpectralSolution {
    n: usize,
    /// Fourier coefficients (unnormalized forward transform), row-major `[m_y][m_x]`.
    modes: Vec<C>,
    /// Grid values `u(i/n, j/n)`, row-major `[j][i]`.
    values: Vec<Real>,
    /// The final time.
    pub t: Real,
    /// Time steps taken.
    pub steps: usize,
}

struct Fft2 {
    n: usize,
    forward: Arc<dyn Fft<Real>>,
    inverse: Arc<dyn Fft<Real>>,
}

impl Fft2 {
    fn new(n: usize) -> Self {
        let mut planner = FftPlanner::new();
        Fft2 { n, forward: planner.plan_fft_forward(n), inverse: planner.plan_fft_inverse(n) }
    }
    fn rows(&self, buf: &mut [C], forward: bool) {
        let fft = if forward { &self.forward } else { &self.inverse };
        // Rows are independent: the result does not depend on how they are split over threads.
        buf.par_chunks_mut(self.n * 16).for_each(|rows| fft.process(rows));
    }
    fn transpose(&self, buf: &mut [C]) {
        let n = self.n;
        for i in 0..n {
            for j in i + 1..n {
                buf.swap(i * n + j, j * n + i);
            }
        }
    }
    /// Unnormalized 2D transform in place.
    fn apply(&self, buf: &mut [C], forward: bool) {
        self.rows(buf, forward);
        self.transpose(buf);
        self.rows(buf, forward);
        self.transpose(buf);
    }
}

/// Signed mode number of index `i` on an `n`-point grid.
fn mode(i: usize, n: usize) -> i64 {
    if i < n / 2 { i as i64 } else { i as i64 - n as i64 }
}

impl SpectralBurgers {
    /// A solver on an `n × n` grid at Reynolds number `re`.
    pub fn new(n: usize, re: Real) -> Result<Self> {
        if n < 8 || !n.is_multiple_of(2) {
            return Err(Error::param("n", format!("grid size must be even and at least 8, got {n}")));
        }
        if !(re >= 0.0 && re.is_finite()) {
            return Err(Error::param("re", format!("must be finite and non-negative, got {re}")));
        }
        Ok(SpectralBurgers { n, re, cfl: 0.5 })
    }

    fn kept(&self, m: i64) -> bool {
        3 * m.unsigned_abs() as usize <= self.n
    }

    /// Integrates from `u0` (sampled on the grid, then truncated to the kept modes) to `t_end`.
    pub fn solve(&self, u0: impl Fn(Real, Real) -> Real + Sync, t_end: Real) -> Result<SpectralSolution> {
        if !(self.cfl > 0.0 && self.cfl.is_finite()) {
            return Err(Error::param("cfl", format!("must be positive, got {}", self.cfl)));
        }
        if !(t_end >= 0.0 && t_end.is_finite()) {
            return Err(Error::param("t_end", format!("must be finite and non-negative, got {t_end}")));
        }
        let n = self.n;
        let fft = Fft2::new(n);
        let h = 1.0 / n as Real;
        let mut uh: Vec<C> = (0..n * n)
            .into_par_iter()
            .map(|idx| {
                let v = u0((idx % n) as Real * h, (idx / n) as Real * h);
                C::new(v, 0.0)
            })
            .collect();
        if let Some(i) = uh.iter().position(|v| !v.re.is_finite()) {
            return Err(Error::NonFinite { what: "initial condition on the grid".into(), index: i, value: uh[i].re });
        }
        fft.apply(&mut uh, true);
        // Wave numbers, the dealiasing mask and |k|².
        let k: Vec<Real> = (0..n).map(|i| TAU * mode(i, n) as Real).collect();
        let keep: Vec<bool> = (0..n).map(|i| self.kept(mode(i, n))).collect();
        let k2: Vec<Real> = (0..n * n).map(|idx| k[idx % n].powi(2) + k[idx / n].powi(2)).collect();
        for (idx, v) in uh.iter_mut().enumerate() {
            if !(keep[idx % n] && keep[idx / n]) {
                *v = C::new(0.0, 0.0);
            }
        }
        let k_max = k.iter().zip(&keep).filter(|(_, k)| **k).fold(0.0 as Real, |a, (k, _)| a.max(k.abs()));
        let norm = 1.0 / (n * n) as Real;
        let re = self.re;
        // N(û) = −Re i (k_x + k_y) (u²/2)^, dealiased; returns max|u| on the grid.
        let mut work = vec![C::new(0.0, 0.0); n * n];
        let mut nonlinear = |v: &[C], out: &mut [C]| -> Real {
            work.copy_from_slice(v);
            fft.apply(&mut work, false);
            let mut umax: Real = 0.0;
            for w in work.iter_mut() {
                let u = w.re * norm;
                umax = umax.max(u.abs());
                *w = C::new(0.5 * u * u, 0.0);
            }
            fft.apply(&mut work, true);
            for (idx, (o, w)) in out.iter_mut().zip(&work).enumerate() {
                let (ix, iy) = (idx % n, idx / n);
                *o = if keep[ix] && keep[iy] { C::new(0.0, -re * (k[ix] + k[iy])) * w } else { C::new(0.0, 0.0) };
            }
            umax
        };
        let (mut a, mut b, mut c, mut d) = (
            vec![C::new(0.0, 0.0); n * n],
            vec![C::new(0.0, 0.0); n * n],
            vec![C::new(0.0, 0.0); n * n],
            vec![C::new(0.0, 0.0); n * n],
        );
        let mut stage = vec![C::new(0.0, 0.0); n * n];
        let mut t = 0.0;
        let mut steps = 0;
        while t < t_end {
            let umax = nonlinear(&uh, &mut a);
            let dt_adv = if re * umax > 0.0 { self.cfl / (re * umax * 2.0 * k_max) } else { Real::INFINITY };
            // Without advection, one step: the integrating factor is exact for the heat equation.
            let dt = dt_adv.min(t_end - t);
            if !(dt > 0.0) {
                break;
            }
            let e: Vec<Real> = k2.iter().map(|&kk| (-0.5 * kk * dt).exp()).collect();
            // IF-RK4 with E = e^{−|k|² Δt/2}.
            for i in 0..n * n {
                stage[i] = e[i] * (uh[i] + 0.5 * dt * a[i]);
            }
            nonlinear(&stage, &mut b);
            for i in 0..n * n {
                stage[i] = e[i] * uh[i] + 0.5 * dt * b[i];
            }
            nonlinear(&stage, &mut c);
            for i in 0..n * n {
                stage[i] = e[i] * e[i] * uh[i] + dt * e[i] * c[i];
            }
            nonlinear(&stage, &mut d);
            for i in 0..n * n {
                let e2 = e[i] * e[i];
                uh[i] = e2 * uh[i] + dt / 6.0 * (e2 * a[i] + 2.0 * e[i] * (b[i] + c[i]) + d[i]);
            }
            t += dt;
            steps += 1;
            if steps > 10_000_000 {
                return Err(Error::param("t_end", "more than 10⁷ reference steps: the step size collapsed"));
            }
        }
        let mut grid = uh.clone();
        fft.apply(&mut grid, false);
        let values: Vec<Real> = grid.iter().map(|v| v.re * norm).collect();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: "reference solution on the grid".into(), index: i, value: values[i] });
        }
        Ok(SpectralSolution { n, modes: uh, values, t: t_end, steps })
    }

    /// Solves at `n`, `2n` and `4n` and returns the largest differences `(|u_n − u_2n|,
    /// |u_2n − u_4n|)` over `points`, with the finest solution. Spectral convergence makes the
    /// second difference much smaller than the first once the grid resolves the solution.
    pub fn refinement_study(
        &self,
        u0: impl Fn(Real, Real) -> Real + Sync + Copy,
        t_end: Real,
        points: &[[Real; 2]],
    ) -> Result<(Real, Real, SpectralSolution)> {
        let sols = [1, 2, 4]
            .iter()
            .map(|&f| SpectralBurgers { n: self.n * f, ..*self }.solve(u0, t_end))
            .collect::<Result<Vec<_>>>()?;
        let vals: Vec<Vec<Real>> = sols.iter().map(|s| s.eval_many(points)).collect();
        let diff = |a: &[Real], b: &[Real]| a.iter().zip(b).fold(0.0 as Real, |m, (x, y)| m.max((x - y).abs()));
        let (d1, d2) = (diff(&vals[0], &vals[1]), diff(&vals[1], &vals[2]));
        Ok((d1, d2, sols.into_iter().nth(2).expect("three solutions")))
    }
}

impl SpectralSolution {
    /// Grid points per axis.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Grid values `u(i/n, j/n)`, row-major (`j` the row).
    pub fn grid_values(&self) -> &[Real] {
        &self.values
    }
    /// The largest `|u|` on the grid.
    pub fn max_abs(&self) -> Real {
        self.values.iter().fold(0.0, |a, v| a.max(v.abs()))
    }

    /// The solution at any point (its Fourier series summed exactly over the kept modes; periodic).
    pub fn eval(&self, x: [Real; 2]) -> Real {
        let n = self.n;
        let kept: Vec<usize> = (0..n).filter(|&i| 3 * mode(i, n).unsigned_abs() as usize <= n).collect();
        let ex: Vec<C> = kept.iter().map(|&i| C::from_polar(1.0, TAU * mode(i, n) as Real * x[0])).collect();
        let mut sum = C::new(0.0, 0.0);
        for &iy in &kept {
            let ey = C::from_polar(1.0, TAU * mode(iy, n) as Real * x[1]);
            let row = &self.modes[iy * n..(iy + 1) * n];
            let mut s = C::new(0.0, 0.0);
            for (&ix, e) in kept.iter().zip(&ex) {
                s += row[ix] * e;
            }
            sum += s * ey;
        }
        sum.re / (n * n) as Real
    }

    /// [`SpectralSolution::eval`] at many points, in parallel.
    pub fn eval_many(&self, points: &[[Real; 2]]) -> Vec<Real> {
        points.par_iter().map(|&p| self.eval(p)).collect()
    }
}
