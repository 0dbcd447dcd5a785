//! Error estimates of stencils from their residual moments (METHOD §9).
//!
//! An operator of order `r` is exact on polynomials of degree `< K = |β| + r`; Taylor expansion
//! about `x_p` leaves the leading error term
//! `E_p = Σ_{|α| = K} (1/α!) ∂^α u(x_p) · M_{p,α}`, `M_{p,α} = Σ_q K_pq (x_q − x_p)^α`,
//! with the moments from the stencil's own weights ([`Quality::Moments`]). [`leading_term`]
//! estimates the `K`-th derivatives of the field by DC-PSE of order [`DERIVATIVE_ORDER`] on the
//! same particles (supports by count, default kernel) and returns `E_p` per operator and particle. Measured on
//! random point clouds with random tensors (the `estimate` section of the `supports` example):
//! with the exact derivatives, `E_p` is the true error to within 2 % at the 10th–90th percentile
//! of the particles; the estimated derivatives add their own `O(h²)` relative error.

use nalgebra::Const;

use super::approximation::{DcPse, Quality};
use super::multi_index::{MultiIndex, of_degree};
use super::operator::Derivative;
use super::stencil::{Diagnostics, StencilSet};
use crate::error::{Error, Result, check_len};
use crate::metric::Kernel;
use crate::neighbors::PeriodicBox;
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};

/// The order of the DC-PSE estimates of the `K`-th derivatives (METHOD §9: order 1 or 2
/// suffices; order 1 costs a third of order 2, whose basis is one degree higher, and the
/// estimates keep their median ratio to the true error within 10 % on the test clouds).
pub const DERIVATIVE_ORDER: usize = 1;

/// The leading error term `E_p` (signed, in the operator's units) of every stencil of `stencils`
/// (built on `set` with [`Quality::Moments`]) for the field `u`, one vector per operator. The
/// `K`-th derivatives are estimated by DC-PSE of order [`DERIVATIVE_ORDER`]; a particle whose
/// moments are not available (a fallback lowered its order) gets `NaN`. On the ranks of a
/// distributed run, [`dist::leading_term`](crate::dist::leading_term) gives the same numbers.
pub fn leading_term<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    stencils: &StencilSet,
    u: &[Real],
    periodic: Option<&PeriodicBox<D>>,
) -> Result<Vec<Vec<Real>>>
where
    Const<D>: SpaceDim<D>,
{
    let n = set.len();
    check_len("field (one value per particle)", n, u.len())?;
    check_moments(stencils, n)?;
    let d = derivative_estimator()?;
    combine(&stencils.diagnostics, n, |ops| d.stencils(set, ops, periodic)?.apply_all(u))
}

/// The DC-PSE that estimates the `K`-th derivatives: order [`DERIVATIVE_ORDER`], default
/// supports, no moments of its own.
pub(crate) fn derivative_estimator() -> Result<DcPse> {
    let mut d = DcPse::new(DERIVATIVE_ORDER)?;
    d.quality = Quality::ConditionOnly;
    Ok(d)
}

/// `stencils` (of `rows` rows) carry the moments an estimate needs.
pub(crate) fn check_moments(stencils: &StencilSet, rows: usize) -> Result<()> {
    let diag = &stencils.diagnostics;
    if diag.moments.len() != stencils.stencils.len() || (rows > 0 && diag.moments.iter().any(|m| m.is_empty())) {
        return Err(Error::param("stencils", "build them with Quality::Moments to estimate their errors"));
    }
    Ok(())
}

/// `E_p` for the `rows` rows of `diag` from `derive(ops)`, the values of the operators `ops`
/// (every `∂^α` of one degree `K`, in the order of [`of_degree`]) at those rows.
pub(crate) fn combine<const D: usize>(
    diag: &Diagnostics,
    rows: usize,
    mut derive: impl FnMut(&[Derivative<D>]) -> Result<Vec<Vec<Real>>>,
) -> Result<Vec<Vec<Real>>> {
    // The K-th derivatives for every distinct K, estimated once each.
    let mut degrees: Vec<usize> = diag.moment_degree.clone();
    degrees.sort_unstable();
    degrees.dedup();
    let mut derivs: Vec<(usize, Vec<MultiIndex<D>>, Vec<Vec<Real>>)> = Vec::new();
    for &k in &degrees {
        let alphas = of_degree::<D>(k);
        let ops: Vec<Derivative<D>> = alphas.iter().map(|a| Derivative::of(*a)).collect();
        derivs.push((k, alphas, derive(&ops)?));
    }
    Ok(diag
        .moments
        .iter()
        .zip(&diag.moment_degree)
        .map(|(m, &k)| {
            let (_, alphas, d) = derivs.iter().find(|e| e.0 == k).expect("every degree estimated");
            let w = alphas.len();
            let inv: Vec<Real> = alphas.iter().map(|a| 1.0 / a.factorial()).collect();
            (0..rows).map(|p| (0..w).map(|j| d[j][p] * inv[j] * m[p * w + j]).sum()).collect()
        })
        .collect())
}
