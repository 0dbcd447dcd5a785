//! Monitors: a field, its DC-PSE gradient (and Hessian) → the target resolution tensor `D(x_p)`
//! of every particle (METHOD §5). `D`'s columns are the axes, their lengths the target spacing
//! along each; it is returned as the particle's metric type (`Iso` spacing or `Tensor` with
//! `T = D`), which the self-organizer then uses for neighbourhoods (`|D_p⁻¹(x_p − x_q)| < r*`),
//! the pair energy and the DC-PSE kernels.
//!
//! - [`Isotropic`]: METHOD Eq. 10 and the neighbourhood minimum of Eq. 11.
//! - [`GradientAligned`]: the paper's anisotropic monitor (Eqs. 20–25 with METHOD's corrections):
//!   axes from the gradient, lengths from the gradient and the largest neighbouring gradient
//!   components along the other axes, a cap on the anisotropy ratio, clamping to
//!   `[Dmin, Dmax]`, a fall-back where the gradient vanishes or (3D) is parallel to `e_z`, and the
//!   neighbourhood correction of §4.1.3 (made precise in METHOD).
//! - [`HessianMetric`]: axes and lengths `c/√|λ_j|` from the eigen-decomposition of the DC-PSE
//!   Hessian (metric-based adaptation; beyond the paper, its 4th stated limitation), with the same
//!   cap, clamp and neighbourhood correction.
//! - [`ErrorTarget`]: an accuracy instead of a spacing (METHOD §9): axes and lengths at which
//!   the leading error term of an order-`r` gradient meets a tolerance.
//! - [`FnMonitor`]: any closure.
//!
//! The neighbourhood of `p` used by the monitors is `{q : |D̃_p⁻¹(x_p − x_q)| ≤ r*}` with `p`'s
//! provisional (pre-correction) tensor `D̃_p`, `p` itself included.

use nalgebra::Const;

mod error_target;
pub use error_target::{ErrorTarget, lattice_constant};

use crate::error::{Error, Result, check_len};
use crate::metric::{Iso, Kernel, Tensor};
use crate::neighbors::{NeighborList, PeriodicBox};
use crate::particles::ParticleSet;
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// A field sampled on particles, with its DC-PSE derivatives.
#[derive(Clone, Copy, Debug)]
pub struct FieldSample<'a, const D: usize> {
    /// Particle positions.
    pub positions: &'a [[Real; D]],
    /// Field values.
    pub values: &'a [Real],
    /// The gradient at every particle.
    pub gradient: &'a [[Real; D]],
    /// The Hessian at every particle, when the monitor asked for it.
    pub hessian: Option<&'a [Matrix<D>]>,
    /// The domain (periodic axes use the minimum image).
    pub domain: Option<&'a PeriodicBox<D>>,
    /// The particles' smoothing tensors (their current kernels), when the caller has them: a
    /// monitor that estimates derivatives of its own shapes their supports with them.
    pub smoothing: Option<&'a [Matrix<D>]>,
}

/// Turns a field into a target resolution per particle.
pub trait Monitor<const D: usize>
where
    Const<D>: SpaceDim<D>,
{
    /// The metric type the monitor produces.
    type Metric: Kernel<D>;
    /// Whether [`FieldSample::hessian`] must be provided.
    fn needs_hessian(&self) -> bool {
        false
    }
    /// The target resolution tensor of every particle.
    fn resolution(&self, sample: &FieldSample<'_, D>) -> Result<Vec<Self::Metric>>;
    /// The spacing bounds `(Dmin, Dmax)` the monitor keeps to.
    fn bounds(&self) -> (Real, Real);
}

/// The spacing bounds and neighbourhood size shared by the built-in monitors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Resolution {
    /// Smallest spacing `Dmin`.
    pub dmin: Real,
    /// Largest spacing `Dmax`.
    pub dmax: Real,
    /// Neighbourhood radius in units of spacing, `r*`.
    pub r_star: Real,
    /// Which vicinity the neighbourhood rules (Eq. 11 and §4.1.3) take their minimum over.
    pub vicinity: Vicinity,
    /// The field's scale `S`: the monitors read `u / S` (its gradient `∇u / S`, its Hessian
    /// `H / S`), so that the resolution does not depend on the field's units. `1` (the default)
    /// is the paper's Eq. 10 as written, for fields of range about 1 on domains of size about 1;
    /// the command-line tool takes the field's range.
    pub field_scale: Real,
}

/// The vicinity of a particle in the neighbourhood rules of the monitors (Eq. 11, §4.1.3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Vicinity {
    /// The paper's: `r*` times the *provisional* (pointwise) resolution `D̃_p`. Where `D̃_p` is
    /// coarse the vicinity is wide (`2 Dmax`), so the finest resolution anywhere within `2 Dmax`
    /// spreads over it: on the Burgers case at `t = 0.126/Re` it triples the particle demand
    /// `∫ 1/det D` (3 003 against 968 pointwise, the paper's reported ~1 000).
    #[default]
    Provisional,
    /// Self-consistent: after the paper's pass, the minimum is taken again over `r*` times the
    /// *corrected* resolution, the reach the particle's kernel will actually have. Every particle
    /// still has no coarser resolution than the provisional one of any particle within its
    /// first-pass vicinity's reach of its corrected kernel.
    Corrected,
}

impl Resolution {
    /// Validated bounds: `0 < Dmin ≤ Dmax`, `r* > 0`.
    pub fn new(dmin: Real, dmax: Real, r_star: Real) -> Result<Self> {
        if !(dmin > 0.0 && dmin.is_finite()) {
            return Err(Error::param("dmin", format!("must be positive and finite, got {dmin}")));
        }
        if !(dmax >= dmin && dmax.is_finite()) {
            return Err(Error::param("dmax", format!("must be finite and at least dmin = {dmin}, got {dmax}")));
        }
        if !(r_star > 0.0 && r_star.is_finite()) {
            return Err(Error::param("r_star", format!("must be positive and finite, got {r_star}")));
        }
        Ok(Resolution { dmin, dmax, r_star, vicinity: Vicinity::Provisional, field_scale: 1.0 })
    }
    /// The same bounds with the field scale `S > 0` (see [`Resolution::field_scale`]).
    pub fn with_field_scale(mut self, s: Real) -> Result<Self> {
        if !(s > 0.0 && s.is_finite()) {
            return Err(Error::param("field_scale", format!("must be positive and finite, got {s}")));
        }
        self.field_scale = s;
        Ok(self)
    }
    fn clamp(&self, h: Real) -> Real {
        h.clamp(self.dmin, self.dmax)
    }
    /// `max(Dmin, Dmax / √(1 + (g/S)²))` (METHOD Eq. 10, `g` a gradient norm or component of
    /// the field, `S` the [field scale](Resolution::field_scale)).
    pub fn spacing(&self, g: Real) -> Real {
        let g = g / self.field_scale;
        self.clamp(self.dmax / (1.0 + g * g).sqrt())
    }
    fn check(&self) -> Result<()> {
        if !(self.field_scale > 0.0 && self.field_scale.is_finite()) {
            return Err(Error::param("field_scale", format!("must be positive and finite, got {}", self.field_scale)));
        }
        Ok(())
    }
}

fn check_sample<const D: usize>(s: &FieldSample<'_, D>) -> Result<()> {
    let n = s.positions.len();
    check_len("field values", n, s.values.len())?;
    check_len("gradient", n, s.gradient.len())?;
    if let Some(t) = s.smoothing {
        check_len("smoothing tensors", n, t.len())?;
    }
    if let Some(h) = s.hessian {
        check_len("hessian", n, h.len())?;
    }
    for (i, g) in s.gradient.iter().enumerate() {
        if let Some(v) = g.iter().find(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: "gradient".into(), index: i, value: *v });
        }
    }
    Ok(())
}

/// The neighbourhood lists `{q : |D̃_p⁻¹(x_p − x_q)| ≤ r*}` for provisional tensors.
fn neighbourhoods<const D: usize, M: Kernel<D>>(
    positions: &[[Real; D]],
    provisional: &[M],
    r_star: Real,
    domain: Option<&PeriodicBox<D>>,
) -> Result<NeighborList>
where
    Const<D>: SpaceDim<D>,
{
    let set = ParticleSet::new(positions.to_vec(), provisional.to_vec())?;
    NeighborList::gather(&set, r_star * (1.0 + 1e-12), domain)
}

/// The isotropic monitor (METHOD Eqs. 10–11): `D̃(x) = max(Dmin, Dmax / √(1 + |∇u|²))`, then
/// `D_p = min{ D̃(x_q) : |x_q − x_p| ≤ D̃(x_p) r* }`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Isotropic {
    /// Bounds and neighbourhood size.
    pub resolution: Resolution,
}

impl<const D: usize> Monitor<D> for Isotropic
where
    Const<D>: SpaceDim<D>,
{
    type Metric = Iso;
    fn resolution(&self, s: &FieldSample<'_, D>) -> Result<Vec<Iso>> {
        check_sample(s)?;
        self.resolution.check()?;
        let r = &self.resolution;
        let tilde: Vec<Iso> =
            s.gradient.iter().map(|g| Iso::new(r.spacing(Vector::<D>::from(*g).norm()))).collect::<Result<_>>()?;
        iso_neighbourhood_min(s, &tilde, r)
    }
    fn bounds(&self) -> (Real, Real) {
        (self.resolution.dmin, self.resolution.dmax)
    }
}

/// Eq. 11 over the vicinity `r`'s rule asks for.
fn iso_neighbourhood_min<const D: usize>(s: &FieldSample<'_, D>, tilde: &[Iso], r: &Resolution) -> Result<Vec<Iso>>
where
    Const<D>: SpaceDim<D>,
{
    let pass = |radius: &[Iso]| -> Result<Vec<Iso>> {
        let list = neighbourhoods(s.positions, radius, r.r_star, s.domain)?;
        (0..tilde.len())
            .map(|p| Iso::new(list.row(p).iter().map(|&q| tilde[q as usize].h()).fold(tilde[p].h(), Real::min)))
            .collect()
    };
    let first = pass(tilde)?;
    match r.vicinity {
        Vicinity::Provisional => Ok(first),
        Vicinity::Corrected => pass(&first),
    }
}

/// An orthonormal completion of the unit vector `d1`: `D − 1` unit vectors orthogonal to it
/// and to each other.
fn completion<const D: usize>(d1: &Vector<D>) -> Vec<Vector<D>> {
    let mut out: Vec<Vector<D>> = Vec::with_capacity(D - 1);
    // Start from the coordinate axes least aligned with d1.
    let mut axes: Vec<usize> = (0..D).collect();
    axes.sort_by(|&a, &b| d1[a].abs().total_cmp(&d1[b].abs()));
    for &k in &axes {
        if out.len() == D - 1 {
            break;
        }
        let mut v = Vector::<D>::zeros();
        v[k] = 1.0;
        v -= d1 * d1.dot(&v);
        for u in &out {
            v -= u * u.dot(&v);
        }
        let n = v.norm();
        if n > 1e-6 {
            out.push(v / n);
        }
    }
    out
}

/// Caps the ratio of longest to shortest length at `cap` and clamps to the bounds.
fn cap_lengths(lengths: &mut [Real], cap: Real, r: &Resolution) {
    let hmin = lengths.iter().cloned().fold(Real::INFINITY, Real::min);
    for l in lengths.iter_mut() {
        *l = r.clamp(l.min(cap * hmin));
    }
}

/// METHOD §5's neighbourhood correction: with `p*` the member of `p`'s neighbourhood with the
/// shortest smallest axis, keep `p*`'s smallest axis; along each other axis `e_j` of `p*` take the
/// smallest extent `|D̃_qᵀ e_j|` of any neighbour's ellipsoid; clamp and cap.
fn neighbourhood_correction<const D: usize>(
    tilde: &[Tensor<D>],
    list: &NeighborList,
    cap: Real,
    r: &Resolution,
) -> Result<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    (0..tilde.len())
        .map(|p| {
            let members = || std::iter::once(p).chain(list.row(p).iter().map(|&q| q as usize));
            let star = members().min_by(|&a, &b| tilde[a].min_axis().total_cmp(&tilde[b].min_axis())).unwrap_or(p);
            let (len, dirs) = tilde[star].axes();
            let mut lengths = len;
            for j in 0..D - 1 {
                let e = dirs[j];
                lengths[j] =
                    members().map(|q| (tilde[q].smoothing_tensor().transpose() * e).norm()).fold(len[j], Real::min);
            }
            cap_lengths(&mut lengths, cap, r);
            Tensor::from_axes(dirs, lengths).map_err(|e| e.at_particle(p))
        })
        .collect()
}

/// The paper's gradient-aligned anisotropic monitor (METHOD §5, Eqs. 20–25).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GradientAligned {
    /// Bounds and neighbourhood size.
    pub resolution: Resolution,
    /// Largest ratio of longest to shortest axis (the original code used 5).
    pub max_anisotropy: Real,
    /// Gradients below this norm count as vanishing (isotropic `Dmax` there, before the
    /// neighbourhood correction).
    pub gradient_floor: Real,
}

impl GradientAligned {
    /// The monitor with an anisotropy cap; gradients below `1e-8` count as zero.
    pub fn new(resolution: Resolution, max_anisotropy: Real) -> Result<Self> {
        if !(max_anisotropy >= 1.0 && max_anisotropy.is_finite()) {
            return Err(Error::param("max_anisotropy", format!("must be at least 1, got {max_anisotropy}")));
        }
        Ok(GradientAligned { resolution, max_anisotropy, gradient_floor: 1e-8 })
    }
}

impl<const D: usize> Monitor<D> for GradientAligned
where
    Const<D>: SpaceDim<D>,
{
    type Metric = Tensor<D>;
    fn resolution(&self, s: &FieldSample<'_, D>) -> Result<Vec<Tensor<D>>> {
        check_sample(s)?;
        self.resolution.check()?;
        let r = &self.resolution;
        let grads: Vec<Vector<D>> = s.gradient.iter().map(|g| Vector::<D>::from(*g)).collect();
        // Provisional isotropic neighbourhoods for the ν_j maxima (METHOD Eq. 23).
        let iso: Vec<Iso> = grads.iter().map(|g| Iso::new(r.spacing(g.norm()))).collect::<Result<_>>()?;
        let iso_list = match r.vicinity {
            Vicinity::Provisional => neighbourhoods(s.positions, &iso, r.r_star, s.domain)?,
            Vicinity::Corrected => {
                neighbourhoods(s.positions, &iso_neighbourhood_min(s, &iso, r)?, r.r_star, s.domain)?
            }
        };
        let tilde: Vec<Tensor<D>> = (0..grads.len())
            .map(|p| {
                let g = grads[p];
                let gn = g.norm();
                if gn <= self.gradient_floor {
                    return Tensor::isotropic(r.dmax).map_err(|e| e.at_particle(p));
                }
                let d1 = g / gn;
                let mut dirs: Vec<Vector<D>> = vec![d1];
                // d2 = (−u_y, u_x[, 0]) (Eq. 21); d3 = d1 × d2 (Eq. 25); orthonormal completion
                // where (u_x, u_y) vanishes (∇u ∥ e_z in 3D).
                let mut d2 = Vector::<D>::zeros();
                d2[0] = -g[1];
                d2[1] = g[0];
                if d2.norm() > 1e-8 * gn {
                    d2 /= d2.norm();
                    let mut rest = vec![d2];
                    if D == 3 {
                        let mut d3 = Vector::<D>::zeros();
                        d3[0] = d1[1] * d2[2] - d1[2] * d2[1];
                        d3[1] = d1[2] * d2[0] - d1[0] * d2[2];
                        d3[2] = d1[0] * d2[1] - d1[1] * d2[0];
                        rest.push(d3 / d3.norm());
                    }
                    dirs.extend(rest);
                } else {
                    dirs.extend(completion(&d1));
                }
                let mut lengths = vec![r.spacing(gn)];
                for d in &dirs[1..] {
                    let nu = std::iter::once(p)
                        .chain(iso_list.row(p).iter().map(|&q| q as usize))
                        .map(|q| grads[q].dot(d).abs())
                        .fold(0.0, Real::max);
                    lengths.push(r.spacing(nu));
                }
                cap_lengths(&mut lengths, self.max_anisotropy, r);
                let dirs: [Vector<D>; D] = std::array::from_fn(|j| dirs[j]);
                let lengths: [Real; D] = std::array::from_fn(|j| lengths[j]);
                Tensor::from_axes(dirs, lengths).map_err(|e| e.at_particle(p))
            })
            .collect::<Result<_>>()?;
        corrected(s, &tilde, self.max_anisotropy, r)
    }
    fn bounds(&self) -> (Real, Real) {
        (self.resolution.dmin, self.resolution.dmax)
    }
}

/// The neighbourhood correction over the vicinity `r`'s rule asks for.
fn corrected<const D: usize>(
    s: &FieldSample<'_, D>,
    tilde: &[Tensor<D>],
    cap: Real,
    r: &Resolution,
) -> Result<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    let list = neighbourhoods(s.positions, tilde, r.r_star, s.domain)?;
    let first = neighbourhood_correction(tilde, &list, cap, r)?;
    match r.vicinity {
        Vicinity::Provisional => Ok(first),
        Vicinity::Corrected => {
            let list = neighbourhoods(s.positions, &first, r.r_star, s.domain)?;
            neighbourhood_correction(tilde, &list, cap, r)
        }
    }
}

/// Metric-based anisotropic adaptation from the DC-PSE Hessian `H = R Λ Rᵀ`: lengths
/// `clamp(c / √|λ_j|, Dmin, Dmax)` along the eigenvectors, capped, then the neighbourhood
/// correction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HessianMetric {
    /// Bounds and neighbourhood size.
    pub resolution: Resolution,
    /// The accuracy constant `c` (smaller: finer).
    pub c: Real,
    /// Largest ratio of longest to shortest axis.
    pub max_anisotropy: Real,
}

impl HessianMetric {
    /// The monitor with accuracy constant `c > 0` and anisotropy cap `≥ 1`.
    pub fn new(resolution: Resolution, c: Real, max_anisotropy: Real) -> Result<Self> {
        if !(c > 0.0 && c.is_finite()) {
            return Err(Error::param("c", format!("must be positive and finite, got {c}")));
        }
        if !(max_anisotropy >= 1.0 && max_anisotropy.is_finite()) {
            return Err(Error::param("max_anisotropy", format!("must be at least 1, got {max_anisotropy}")));
        }
        Ok(HessianMetric { resolution, c, max_anisotropy })
    }
}

impl<const D: usize> Monitor<D> for HessianMetric
where
    Const<D>: SpaceDim<D>,
{
    type Metric = Tensor<D>;
    fn needs_hessian(&self) -> bool {
        true
    }
    fn resolution(&self, s: &FieldSample<'_, D>) -> Result<Vec<Tensor<D>>> {
        check_sample(s)?;
        self.resolution.check()?;
        if !(self.c > 0.0 && self.c.is_finite()) {
            return Err(Error::param("c", format!("must be positive and finite, got {}", self.c)));
        }
        if !(self.max_anisotropy >= 1.0 && self.max_anisotropy.is_finite()) {
            return Err(Error::param("max_anisotropy", format!("must be at least 1, got {}", self.max_anisotropy)));
        }
        let hess = s.hessian.ok_or_else(|| Error::param("hessian", "the Hessian monitor needs the Hessian"))?;
        let r = &self.resolution;
        let tilde: Vec<Tensor<D>> = hess
            .iter()
            .enumerate()
            .map(|(p, h)| {
                if let Some(v) = h.iter().find(|v| !v.is_finite()) {
                    return Err(Error::NonFinite { what: "hessian".into(), index: p, value: *v });
                }
                let (vals, vecs) = <Const<D> as SpaceDim<D>>::symmetric_eigen(&(0.5 * (h + h.transpose())));
                let mut lengths: [Real; D] = std::array::from_fn(|j| {
                    if vals[j] == 0.0 { r.dmax } else { self.c / (vals[j].abs() / r.field_scale).sqrt() }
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

/// A monitor from a closure `Fn(&FieldSample) -> Result<Vec<M>>`, with the bounds it keeps to.
pub struct FnMonitor<F> {
    /// The closure.
    pub f: F,
    /// `(Dmin, Dmax)`.
    pub bounds: (Real, Real),
    /// Whether the closure reads the Hessian.
    pub needs_hessian: bool,
}

impl<const D: usize, M: Kernel<D>, F> Monitor<D> for FnMonitor<F>
where
    Const<D>: SpaceDim<D>,
    F: Fn(&FieldSample<'_, D>) -> Result<Vec<M>>,
{
    type Metric = M;
    fn needs_hessian(&self) -> bool {
        self.needs_hessian
    }
    fn resolution(&self, s: &FieldSample<'_, D>) -> Result<Vec<M>> {
        let out = (self.f)(s)?;
        check_len("monitor output (one metric per particle)", s.positions.len(), out.len())?;
        Ok(out)
    }
    fn bounds(&self) -> (Real, Real) {
        self.bounds
    }
}
