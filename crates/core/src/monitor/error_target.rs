//! A monitor that asks for an accuracy instead of a spacing (METHOD §9).
//!
//! An order-`r` DC-PSE derivative of degree `|β| = 1` (the gradient) is exact on polynomials of
//! degree `< K = 1 + r`; its leading error term is `E_p = Σ_{|α|=K} (1/α!) ∂^α u · M_{p,α}`, and
//! with kernels of lengths `ℓ_j` along axes `e_j` the moments scale as `ℓ^r`. [`ErrorTarget`]
//! estimates the `K`-th derivatives of the field on the current particles (DC-PSE of order
//! [`DERIVATIVE_ORDER`](crate::dcpse::estimate::DERIVATIVE_ORDER), supports by count), measures
//! their strength along every direction by the contraction
//!
//! `A_ab = Σ_{i₂…i_K} (∂^K u)_{a i₂…i_K} (∂^K u)_{b i₂…i_K}`
//!
//! (for a field varying along one axis, `A = (∂^K u)² e eᵀ`), and sets each axis of the target
//! along an eigenvector of `A` with length
//!
//! `ℓ_j = (ε · max|∇u| / (c · √λ_j))^{1/r}`,
//!
//! so that the model error `c ℓ_j^r √λ_j` is the tolerance along every axis; lengths are bounded
//! by `Dmin`, `Dmax` and the anisotropy cap, then smoothed by the neighbourhood correction of the
//! other monitors. The constant `c` is the operator's own: [`lattice_constant`] measures it on a
//! jittered lattice, and [`organize_to_tolerance`](crate::organize::tolerance::organize_to_tolerance)
//! calibrates it from the error estimates of the organized set, round after round.

use nalgebra::Const;

use super::{FieldSample, Monitor, Resolution, cap_lengths, check_sample, corrected};
use crate::dcpse::estimate::DERIVATIVE_ORDER;
use crate::dcpse::{DcPse, Derivative, MultiIndex, of_degree};
use crate::error::{Error, Result};
use crate::kernel::Window;
use crate::metric::{Iso, Tensor};
use crate::particles::ParticleSet;
use crate::sample;
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// The error-targeting monitor: per particle the tensor at which the leading error term of an
/// order-`r` gradient equals `tolerance · max|∇u|` along every axis (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ErrorTarget {
    /// Bounds `Dmin`, `Dmax` and the neighbourhood size `r*` of the correction.
    pub resolution: Resolution,
    /// The relative error `ε` asked for (against `max |∇u|`).
    pub tolerance: Real,
    /// The order `r` of the gradient whose error is targeted.
    pub order: usize,
    /// The error constant `c` of the model `c ℓ^r |∂^K u|` (see [`lattice_constant`]).
    pub constant: Real,
    /// Largest ratio of longest to shortest axis.
    pub max_anisotropy: Real,
}

impl ErrorTarget {
    /// The monitor for tolerance `ε ∈ (0, 1)`, gradient order `r ≥ 1`, error constant `c > 0` and
    /// anisotropy cap `≥ 1`.
    pub fn new(
        resolution: Resolution,
        tolerance: Real,
        order: usize,
        constant: Real,
        max_anisotropy: Real,
    ) -> Result<Self> {
        let m = ErrorTarget { resolution, tolerance, order, constant, max_anisotropy };
        m.check()?;
        Ok(m)
    }

    fn check(&self) -> Result<()> {
        self.resolution.check()?;
        if !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return Err(Error::param("tolerance", format!("must be in (0, 1), got {}", self.tolerance)));
        }
        if !(1..=6).contains(&self.order) {
            return Err(Error::param("order", format!("must be between 1 and 6, got {}", self.order)));
        }
        if !(self.constant > 0.0 && self.constant.is_finite()) {
            return Err(Error::param("constant", format!("must be positive and finite, got {}", self.constant)));
        }
        if !(self.max_anisotropy >= 1.0 && self.max_anisotropy.is_finite()) {
            return Err(Error::param("max_anisotropy", format!("must be at least 1, got {}", self.max_anisotropy)));
        }
        Ok(())
    }

    /// The `K`-th derivatives (`K = r + 1`) of `u` at every particle, one vector per multi-index
    /// of [`of_degree`]`(K)`.
    fn derivatives<const D: usize>(&self, s: &FieldSample<'_, D>) -> Result<(Vec<MultiIndex<D>>, Vec<Vec<Real>>)>
    where
        Const<D>: SpaceDim<D>,
    {
        let alphas = of_degree::<D>(self.order + 1);
        let ops: Vec<Derivative<D>> = alphas.iter().map(|a| Derivative::of(*a)).collect();
        let dcpse = DcPse::new(DERIVATIVE_ORDER)?;
        // Supports by count, shaped by the particles' own kernels where the sample has them
        // (else round: the metric gives only their shape, so a unit length serves).
        let st = match s.smoothing {
            Some(t) => {
                let metrics: Vec<Tensor<D>> = t
                    .iter()
                    .enumerate()
                    .map(|(p, m)| Tensor::from_matrix(*m).map_err(|e| e.at_particle(p)))
                    .collect::<Result<_>>()?;
                dcpse.stencils(&ParticleSet::new(s.positions.to_vec(), metrics)?, &ops, s.domain)?
            }
            None => dcpse.stencils(
                &ParticleSet::with_uniform_metric(s.positions.to_vec(), Iso::new(1.0)?)?,
                &ops,
                s.domain,
            )?,
        };
        Ok((alphas, st.apply_all(s.values)?))
    }
}

/// The strength matrix `A` of a symmetric `K`-tensor given by its distinct entries `d[α]`
/// (`α` over [`of_degree`]`(K)`): `A_ab = Σ_{|γ| = K−1} (K−1)!/γ! · ∂^{γ+e_a} u · ∂^{γ+e_b} u`.
fn strength<const D: usize>(alphas: &[MultiIndex<D>], d: &[Real], gammas: &[(MultiIndex<D>, Real)]) -> Matrix<D>
where
    Const<D>: SpaceDim<D>,
{
    let mut a = Matrix::<D>::zeros();
    let find = |m: &MultiIndex<D>| alphas.iter().position(|x| x == m).expect("every γ + e_a has degree K");
    for (g, w) in gammas {
        let t: [Real; D] = std::array::from_fn(|k| {
            let mut e = [0u8; D];
            e[k] = 1;
            d[find(&g.plus(&MultiIndex(e)))]
        });
        for i in 0..D {
            for j in 0..D {
                a[(i, j)] += w * t[i] * t[j];
            }
        }
    }
    a
}

impl<const D: usize> Monitor<D> for ErrorTarget
where
    Const<D>: SpaceDim<D>,
{
    type Metric = Tensor<D>;
    fn resolution(&self, s: &FieldSample<'_, D>) -> Result<Vec<Tensor<D>>> {
        check_sample(s)?;
        self.check()?;
        let r = &self.resolution;
        let gmax = s.gradient.iter().map(|g| Vector::<D>::from(*g).norm()).fold(0.0, Real::max);
        if gmax == 0.0 {
            return s.positions.iter().map(|_| Tensor::isotropic(r.dmax)).collect();
        }
        let eps = self.tolerance * gmax;
        let (alphas, d) = self.derivatives(s)?;
        let k = self.order + 1;
        let fact = |n: usize| (1..=n).map(|i| i as Real).product::<Real>();
        let gammas: Vec<(MultiIndex<D>, Real)> =
            of_degree::<D>(k - 1).into_iter().map(|g| (g, fact(k - 1) / g.factorial())).collect();
        let inv_r = 1.0 / self.order as Real;
        let mut entries = vec![0.0; alphas.len()];
        let tilde: Vec<Tensor<D>> = (0..s.positions.len())
            .map(|p| {
                for (e, col) in entries.iter_mut().zip(&d) {
                    *e = col[p];
                }
                if let Some(v) = entries.iter().find(|v| !v.is_finite()) {
                    return Err(Error::NonFinite { what: "estimated derivatives".into(), index: p, value: *v });
                }
                let a = strength(&alphas, &entries, &gammas);
                let (vals, vecs) = <Const<D> as SpaceDim<D>>::symmetric_eigen(&a);
                let mut lengths: [Real; D] = std::array::from_fn(|j| {
                    let g = vals[j].max(0.0).sqrt();
                    if g == 0.0 { r.dmax } else { (eps / (self.constant * g)).powf(inv_r) }
                });
                cap_lengths(&mut lengths, self.max_anisotropy, r);
                let dirs: [Vector<D>; D] = std::array::from_fn(|j| vecs.column(j).into_owned());
                Tensor::from_axes(dirs, lengths).map_err(|e| e.at_particle(p))
            })
            .collect::<Result<_>>()?;
        corrected(s, &tilde, self.max_anisotropy, r)
    }
    fn bounds(&self) -> (Real, Real) {
        (self.resolution.dmin, self.resolution.dmax)
    }
}

/// The error constant `c` of an order-`r` gradient built by `dcpse` (its support rule, window and
/// cut-off): the median over the interior particles of a jittered lattice (spacing `h`, jitter
/// ±0.25 h, seeded) of `|∂₀u − (∂₀u)_h| / h^r` for `u = x₀^K / K!` (`K = r + 1`, so `∂^K u = 1`
/// along `e₀` and the error is exactly the leading term). Kernels are one spacing wide.
pub fn lattice_constant<const D: usize, W: Window>(dcpse: &DcPse<W>) -> Result<Real>
where
    Const<D>: SpaceDim<D>,
{
    let r = dcpse.order;
    let k = r + 1;
    let n = if D == 2 { 21 } else { 11 };
    let (pts, h) = sample::distorted_grid::<D>(n, 0.0, 1.0, 0.25, 17)?;
    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h)?)?;
    let mut d = *dcpse;
    d.quality = crate::dcpse::Quality::ConditionOnly;
    let st = d.stencils(&set, &[Derivative::of(MultiIndex::axis(0, 1)?)], None)?;
    let kf: Real = (1..=k).map(|i| i as Real).product();
    let u: Vec<Real> = set.positions().iter().map(|x| (x[0] - 0.5).powi(k as i32) / kf).collect();
    let du = st.stencils[0].apply_vec(&u)?;
    let mut errs: Vec<Real> = set
        .positions()
        .iter()
        .zip(&du)
        .filter(|(x, _)| x.iter().all(|c| (c - 0.5).abs() < 0.3))
        .map(|(x, v)| (v - (x[0] - 0.5).powi(r as i32) / (kf / k as Real)).abs() / h.powi(r as i32))
        .collect();
    errs.sort_by(Real::total_cmp);
    let c = errs.get(errs.len() / 2).copied().unwrap_or(0.0);
    if !(c > 0.0 && c.is_finite()) {
        return Err(Error::param("dcpse", format!("no error constant measurable on a lattice (got {c})")));
    }
    Ok(c)
}
