//! Shared helpers: random polynomials with analytic derivatives, point sets, metrics.

use aniso_particles::dcpse::of_degree;
use aniso_particles::prelude::*;
use rand::{Rng, SeedableRng};

/// The tests' seeded generator.
pub fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

/// A polynomial `Σ c_γ x^γ`.
pub struct Poly<const D: usize> {
    pub terms: Vec<(f64, MultiIndex<D>)>,
}

impl<const D: usize> Poly<D> {
    /// All monomials of degree ≤ `degree` with coefficients uniform in [−1, 1].
    pub fn random(degree: usize, seed: u64) -> Self {
        let mut r = rng(seed);
        let terms = (0..=degree).flat_map(of_degree::<D>).map(|g| (r.random_range(-1.0..1.0), g)).collect();
        Poly { terms }
    }
    pub fn eval(&self, x: &[f64; D]) -> f64 {
        self.terms.iter().map(|(c, g)| c * g.monomial(x)).sum()
    }
    /// `∂^β p (x)`.
    pub fn derivative(&self, beta: &MultiIndex<D>, x: &[f64; D]) -> f64 {
        let mut s = 0.0;
        for (c, g) in &self.terms {
            if (0..D).any(|k| g.0[k] < beta.0[k]) {
                continue;
            }
            let mut coef = *c;
            let mut rest = [0u8; D];
            for k in 0..D {
                for j in 0..beta.0[k] {
                    coef *= (g.0[k] - j) as f64;
                }
                rest[k] = g.0[k] - beta.0[k];
            }
            s += coef * MultiIndex(rest).monomial(x);
        }
        s
    }
    /// `Σ_t c_t ∂^{β_t} p (x)` for an operator.
    pub fn apply_op(&self, op: &Derivative<D>, x: &[f64; D]) -> f64 {
        op.terms().iter().map(|(c, b)| c * self.derivative(b, x)).sum()
    }
}

/// Largest absolute error relative to the largest exact value over the selected rows.
pub fn rel_max_error(approx: &[f64], exact: &[f64], rows: &[usize]) -> f64 {
    let scale = rows.iter().map(|&i| exact[i].abs()).fold(0.0, f64::max).max(1e-300);
    rows.iter().map(|&i| (approx[i] - exact[i]).abs()).fold(0.0, f64::max) / scale
}

/// `n` uniform random points in `[0, 1]^D` (seeded).
pub fn random_points<const D: usize>(n: usize, seed: u64) -> Vec<[f64; D]> {
    use rand::Rng;
    let mut r = rng(seed);
    (0..n).map(|_| std::array::from_fn(|_| r.random::<f64>())).collect()
}
