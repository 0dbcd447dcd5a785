//! Built-in Lagrangian models.
//!
//! - [`AdvectionDiffusion`]: `∂u/∂t + c·∇u = κ Δu` with a constant velocity `c`; along the
//!   particle paths `dx/dt = c`, `du/dt = κ Δu`. Its exact solutions (a Fourier mode decaying as
//!   `e^{−κ|k|² t}` and travelling with `c`) test time integrators and periodic boundaries.
//! - [`Burgers`]: METHOD §7.4 (paper Eq. 31), `∂u/∂t + Re v·∇u = Δu` with `v = (u, …, u)`;
//!   along the paths `dx/dt = Re (u, …, u)`, `du/dt = Δu`.
//!
//! Both discretize `Δ` by a DC-PSE Laplacian (METHOD §4) rebuilt at every stage on the particles'
//! own metrics (into the buffers of the stage before: [`crate::spare`]), with the opt-in widening fallback for particles the flow has left short of
//! neighbours (their count is reported as a distortion measure), and report the Gershgorin bound
//! of the Laplacian's spectral radius that sets the diffusion limit of the time step.

use nalgebra::Const;

use super::lagrangian::{LagrangianModel, RateInfo, check_rate_lengths};
use crate::dcpse::{DcPse, Derivative, Stencil, SupportFallback};
use crate::error::{Error, Result};
use crate::metric::Kernel;
use crate::neighbors::PeriodicBox;
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};
use crate::spare::Spare;

/// The DC-PSE Laplacian of order `order` with the library's default support and the widening
/// fallback.
pub fn laplacian_method<const D: usize>(order: usize) -> Result<DcPse>
where
    Const<D>: SpaceDim<D>,
{
    let mut d = DcPse::new(order)?;
    d.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
    Ok(d)
}

/// The Gershgorin bound `max_p (|L_pp| + Σ_q |L_pq|)` of a square stencil's spectral radius.
pub fn gershgorin(stencil: &Stencil) -> Real {
    let off = stencil.neighbors().offsets();
    let w = stencil.weights();
    let diag = stencil.diagonal();
    (0..stencil.rows())
        .map(|p| diag.map_or(0.0, |d| d[p].abs()) + w[off[p]..off[p + 1]].iter().map(|x| x.abs()).sum::<Real>())
        .fold(0.0, Real::max)
}

/// `κ Δu` at the particles of `set` into `out`.
/// The stencils are built into the buffers of the previous stage's (`spare`), and given back.
fn diffusion<const D: usize, M: Kernel<D>>(
    dcpse: &DcPse,
    set: &ParticleSet<D, M>,
    u: &[Real],
    kappa: Real,
    periodic: Option<&PeriodicBox<D>>,
    out: &mut [Real],
    spare: &mut Spare,
) -> Result<RateInfo>
where
    Const<D>: SpaceDim<D>,
{
    let st = dcpse.stencils_reusing(set, &[Derivative::laplacian()], periodic, spare)?;
    st.stencils[0].apply(u, out)?;
    for v in out.iter_mut() {
        *v *= kappa;
    }
    let s = st.diagnostics.summary(0);
    let info = RateInfo {
        min_support: s.support.min,
        widened: st.diagnostics.widened.len(),
        stiffness: kappa * gershgorin(&st.stencils[0]),
    };
    spare.keep(st);
    Ok(info)
}

/// `∂u/∂t + c·∇u = κ Δu` (field `u`).
#[derive(Clone, Debug, PartialEq)]
pub struct AdvectionDiffusion<const D: usize> {
    /// The constant velocity `c`.
    pub velocity: [Real; D],
    /// The diffusivity `κ ≥ 0`.
    pub kappa: Real,
    /// The DC-PSE method of the Laplacian.
    pub dcpse: DcPse,
    /// The buffers of the last stage's stencils, which the next stage's fill.
    pub spare: Spare,
}

impl<const D: usize> AdvectionDiffusion<D>
where
    Const<D>: SpaceDim<D>,
{
    /// The model with an order-2 Laplacian.
    pub fn new(velocity: [Real; D], kappa: Real) -> Result<Self> {
        if !(kappa >= 0.0 && kappa.is_finite()) || velocity.iter().any(|v| !v.is_finite()) {
            return Err(Error::param("advection-diffusion", "need a finite velocity and κ ≥ 0"));
        }
        Ok(AdvectionDiffusion { velocity, kappa, dcpse: laplacian_method::<D>(2)?, spare: Spare::new() })
    }
}

impl<const D: usize> LagrangianModel<D> for AdvectionDiffusion<D>
where
    Const<D>: SpaceDim<D>,
{
    fn fields(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn rates<M: Kernel<D>>(
        &mut self,
        set: &ParticleSet<D, M>,
        fields: &[&[Real]],
        periodic: Option<&PeriodicBox<D>>,
        velocity: &mut [Real],
        rates: &mut [Real],
    ) -> Result<RateInfo> {
        check_rate_lengths::<D>(set.len(), 1, velocity, rates)?;
        for v in velocity.chunks_mut(D) {
            v.copy_from_slice(&self.velocity);
        }
        if self.kappa == 0.0 {
            rates.fill(0.0);
            return Ok(RateInfo::default());
        }
        diffusion(&self.dcpse, set, fields[0], self.kappa, periodic, rates, &mut self.spare)
    }
}

/// The Burgers equation `∂u/∂t + Re v·∇u = Δu`, `v = (u, …, u)` (field `u`).
#[derive(Clone, Debug, PartialEq)]
pub struct Burgers {
    /// The Reynolds number.
    pub re: Real,
    /// The DC-PSE method of the Laplacian.
    pub dcpse: DcPse,
    /// The buffers of the last stage's stencils, which the next stage's fill.
    pub spare: Spare,
}

impl Burgers {
    /// The model with an order-2 Laplacian in `D` dimensions.
    pub fn new<const D: usize>(re: Real) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        if !(re >= 0.0 && re.is_finite()) {
            return Err(Error::param("re", format!("must be finite and non-negative, got {re}")));
        }
        Ok(Burgers { re, dcpse: laplacian_method::<D>(2)?, spare: Spare::new() })
    }
}

impl<const D: usize> LagrangianModel<D> for Burgers
where
    Const<D>: SpaceDim<D>,
{
    fn fields(&self) -> Vec<String> {
        vec!["u".into()]
    }
    fn rates<M: Kernel<D>>(
        &mut self,
        set: &ParticleSet<D, M>,
        fields: &[&[Real]],
        periodic: Option<&PeriodicBox<D>>,
        velocity: &mut [Real],
        rates: &mut [Real],
    ) -> Result<RateInfo> {
        check_rate_lengths::<D>(set.len(), 1, velocity, rates)?;
        let u = fields[0];
        for (v, &up) in velocity.chunks_mut(D).zip(u) {
            v.fill(self.re * up);
        }
        diffusion(&self.dcpse, set, u, 1.0, periodic, rates, &mut self.spare)
    }
}
