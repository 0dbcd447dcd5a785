//! The pair potential and the particle energy (METHOD §6.1–6.2).
//!
//! The generalized Morse potential `V(s) = 0.8 · 2.5^{1 − 5s} − 2.5^{−4s}` has its minimum at
//! `s = 1`. It is truncated at `s_c` (default `r* = 2`) with the shifted-force correction
//! `V_c(s) = V(s) − V(s_c) − (s − s_c) V'(s_c)`, so the energy is C¹ when pairs enter or leave
//! the cut-off.
//!
//! For particles `p, q` with `r = x_p − x_q` and `p`'s target resolution tensor `D_p` (frozen
//! during a minimization; `M = D_p⁻¹`): `s = |M r|`, `V_pq = w_pq V_c(s)`, and the energy is
//! `W = Σ_p Σ_{q ≠ p} V_pq`. The weight `w_pq` is one of ([`PairWeight`]):
//!
//! - **`Volume`** (the default): `w_p = (det D_p)^{2/D}`, the squared side of the cube of `p`'s
//!   cell volume, the same for every direction. In `p`'s reference space the energy is then the
//!   isotropic one, so the pressure that insertion builds up (the `N*` neighbours ask for a
//!   denser set than the potential's equilibrium) is spread evenly over `p`'s axes. The gradient
//!   is `∂V_pq/∂r = w_p V_c'(s) Mᵀ M r / s`.
//! - **`Directional`** (METHOD Eq. 27, the paper's): `ℓ = |r| / s`, `p`'s length scale towards
//!   `q`, and `w_pq = ℓ²`. A pair along the short axis then costs `(short/long)²` of one along the
//!   long axis at the same `s`, so the pressure goes into the short axes: measured on the 2D
//!   ridge (gradient-aligned monitor, cap 5), each minimization pushes 6–40 pairs of *old*
//!   particles, almost all along the short axis, below the removal bound 1/2 (to 0.40–0.50 in both
//!   metrics), removal deletes them, insertion refills the holes, and no run ends: the first of
//!   the three causes of the anisotropic runs' `Cycling` (see the README, *Stopping*). The exact
//!   gradient is
//!   `∂V_pq/∂r = 2 ℓ V_c(s) ∂ℓ/∂r + ℓ² V_c'(s) Mᵀ M r / s`,
//!   `∂ℓ/∂r = r / (|r| s) − |r| Mᵀ M r / s³`; the paper's Eqs. 29–30 drop the `∂ℓ/∂r` term,
//!   which is zero only for isotropic tensors.
//!
//! **Walls** ([`Walls`]). With [`Walls::Free`] (the paper's) a particle at a wall has neighbours on
//! one side only, and the potential's attractive tail (`V' > 0` for `1 < s < s_c`) pulls the free
//! surface inwards like a droplet's: measured on the 3D column (isotropic, Dmax 0.35), 62 of the 72
//! particles short of neighbours after 15 outer iterations sat within `h/2` of a wall, the wall
//! layer at 1.15× its neighbour need and the interior at 2.1–2.4×, and insertion refilled the
//! wall layer in every iteration. With [`Walls::Mirror`] a particle `p` within `s_c` half-widths
//! of a wall (`|x_p,k − w| < s_c |row_k(D_p)|`, the reach of its potential's ellipse along axis `k`)
//! also sees the mirror images across that wall (and across every combination of the walls it is
//! near, for a corner) of itself and of its list neighbours, `x̃_q = R x_q + 2w e_k`, with its
//! own metric: `W += Σ_p Σ_images Σ_{q ∈ N(p) ∪ {p}} w_p V_c(|D_p⁻¹(x_p − x̃_q)|)`, so that it
//! feels the interior's pressure from both sides; its own image keeps it about half a spacing
//! from the wall. The gradient is exact for this energy: `∂/∂x_p` of `p`'s own terms is
//! `∂V/∂r` (`(I − R) ∂V/∂r` for its own image), and a term of a neighbour `j` in which `p` is the
//! mirrored particle gives `−R ∂V_j/∂r`, evaluated locally at `p` from `j`'s position and metric.
//! The images are those of the list's neighbours: a mirrored particle that is not in `p`'s list
//! is beyond `p`'s reach but for a tilted ellipse, where the skin covers it. The organizer uses
//! `Mirror` in 3D and `Free` in 2D by default (measured in
//! [`OrganizeOptions::walls`](super::OrganizeOptions::walls)); the energy's own default is `Free`.
//!
//! For isotropic tensors both weights are `h_p²` and the energies agree. Every particle evaluates
//! both `V_pq` and `V_qp` of its pairs (on the symmetrized list), so its gradient is computed
//! locally, in parallel, and the value is summed in a fixed order: the result does not depend on
//! the thread count.

use nalgebra::Const;
use rayon::prelude::*;

use crate::error::{Error, Result, check_len};
use crate::metric::Kernel;
use crate::neighbors::{NeighborList, PeriodicBox};
use crate::optim::Objective;
use crate::space::{Real, SpaceDim, Vector};

/// A pair potential `V(s)` of the reference distance `s` (METHOD §6.1), truncated at its
/// cut-off `s_c`: what the particle energy ([`PairEnergy`]) and the organizer sum over pairs.
///
/// The contract, which the organizer's insertion and removal rules rely on: the minimum (the
/// equilibrium spacing of a pair) is at `s = 1`; `V` and `V'` are continuous and vanish at
/// and beyond `s_c` (a shifted-force truncation does this), so the energy is C¹ as pairs cross
/// the cut-off; `V` is finite at `s = 0`. [`Morse`] is the built-in one; the organizer takes
/// another through
/// [`SelfOrganizer::with_potential`](super::SelfOrganizer::with_potential).
///
/// ```
/// use aniso_particles::organize::PairPotential;
///
/// /// `V(s) = (1 − s)² (s_c − s)²`: zero at the equilibrium `s = 1` and, with its slope, at `s_c`.
/// #[derive(Clone, Copy, Debug)]
/// struct DoubleWell { cutoff: f64 }
/// impl PairPotential for DoubleWell {
///     fn truncated(&self, cutoff: f64) -> aniso_particles::Result<Self> { Ok(DoubleWell { cutoff }) }
///     fn cutoff(&self) -> f64 { self.cutoff }
///     fn eval(&self, s: f64) -> (f64, f64) {
///         if s >= self.cutoff { return (0.0, 0.0); }
///         let (a, b) = (1.0 - s, self.cutoff - s);
///         (a * a * b * b, -2.0 * a * b * (a + b))
///     }
/// }
/// let p = DoubleWell { cutoff: 2.0 }.truncated(1.75)?;
/// // The slope against a central difference, and the minimum at 1.
/// let (s, e) = (1.3, 1e-6);
/// let fd = (p.eval(s + e).0 - p.eval(s - e).0) / (2.0 * e);
/// assert!((fd - p.eval(s).1).abs() < 1e-8);
/// assert!(p.eval(1.0) == (0.0, 0.0) && p.eval(0.9).0 > 0.0 && p.eval(1.1).0 > 0.0);
/// # Ok::<(), aniso_particles::Error>(())
/// ```
pub trait PairPotential: Copy + Send + Sync + std::fmt::Debug + 'static {
    /// The same potential truncated at `cutoff` (`s_c > 1`); the organizer calls it with
    /// [`OrganizeOptions::potential_cutoff`](super::OrganizeOptions::potential_cutoff).
    fn truncated(&self, cutoff: Real) -> Result<Self>;
    /// The cut-off `s_c`.
    fn cutoff(&self) -> Real;
    /// `(V(s), V'(s))`; zero beyond the cut-off.
    fn eval(&self, s: Real) -> (Real, Real);
}

impl PairPotential for Morse {
    fn truncated(&self, cutoff: Real) -> Result<Self> {
        Morse::new(cutoff)
    }
    #[inline]
    fn cutoff(&self) -> Real {
        self.cutoff
    }
    #[inline]
    fn eval(&self, s: Real) -> (Real, Real) {
        Morse::eval(self, s)
    }
}

/// The truncated, shifted-force generalized Morse potential.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Morse {
    cutoff: Real,
    v_c: Real,
    dv_c: Real,
}

const LN25: Real = 0.916_290_731_874_155; // ln 2.5

fn raw(s: Real) -> (Real, Real) {
    let a = 0.8 * (LN25 * (1.0 - 5.0 * s)).exp();
    let b = (-4.0 * LN25 * s).exp();
    (a - b, -5.0 * LN25 * a + 4.0 * LN25 * b)
}

impl Morse {
    /// The potential truncated at `s_c > 1`.
    pub fn new(cutoff: Real) -> Result<Self> {
        if !(cutoff > 1.0 && cutoff.is_finite()) {
            return Err(Error::param("potential cutoff", format!("must exceed 1 (the minimum), got {cutoff}")));
        }
        let (v_c, dv_c) = raw(cutoff);
        Ok(Morse { cutoff, v_c, dv_c })
    }
    /// The cut-off `s_c`.
    pub fn cutoff(&self) -> Real {
        self.cutoff
    }
    /// `(V_c(s), V_c'(s))`; zero beyond the cut-off.
    #[inline]
    pub fn eval(&self, s: Real) -> (Real, Real) {
        if s >= self.cutoff {
            return (0.0, 0.0);
        }
        let (v, dv) = raw(s);
        (v - self.v_c - (s - self.cutoff) * self.dv_c, dv - self.dv_c)
    }
    /// The untruncated `V(s)`.
    pub fn untruncated(s: Real) -> Real {
        raw(s).0
    }
}

/// How a pair's energy is weighted (see the [module docs](self)).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PairWeight {
    /// `w_p = (det D_p)^{2/D}`, the same in every direction of `p`'s ellipse.
    #[default]
    Volume,
    /// `w_pq = ℓ²`, `ℓ = |r| / |D_p⁻¹ r|` (METHOD Eq. 27, the paper's).
    Directional,
}

/// How the energy treats the walls of the box (see the [module docs](self)).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Walls {
    /// No wall term (the paper's): the set's surface at a wall is free, and the potential's
    /// attractive tail draws it inwards.
    #[default]
    Free,
    /// Particles near a wall also see the mirror images of themselves and their neighbours across
    /// it, as if the set went on beyond the wall.
    Mirror,
}

/// The particle energy `W(x)` for frozen per-particle target tensors, as an [`Objective`] over
/// the flat positions `[x_0, y_0, (z_0,) x_1, …]`.
pub struct PairEnergy<'a, const D: usize, M, P = Morse> {
    metrics: &'a [M],
    pairs: &'a NeighborList,
    domain: Option<&'a PeriodicBox<D>>,
    potential: P,
    max_move: Real,
    /// `w_p` per particle for [`PairWeight::Volume`]; empty for [`PairWeight::Directional`].
    volume: Vec<Real>,
    weight: PairWeight,
    walls: Walls,
    /// `s_c |row_k(D_p)|` per particle and axis with [`Walls::Mirror`] (empty otherwise).
    reach: Vec<[Real; D]>,
    /// The largest of `reach` per axis.
    max_reach: [Real; D],
    /// The particles whose terms count (every one when empty): a rank's owned particles, its
    /// ghosts being there only as their neighbours.
    rows: Vec<bool>,
}

impl<'a, const D: usize, M: Kernel<D>, P: PairPotential> PairEnergy<'a, D, M, P>
where
    Const<D>: SpaceDim<D>,
{
    /// The energy with target tensors `metrics` (the smoothing tensor of each is `D_p`), a
    /// symmetric pair list (see [`NeighborList::symmetrized`]; build it with a skin beyond the
    /// cut-off so that pairs entering during the minimization are present), an optional domain
    /// (walls project, periodic axes wrap and use the minimum image), and the largest move of a
    /// particle per step as a fraction of its shortest axis. Pairs are weighted by
    /// [`PairWeight::Volume`]; see [`with_weight`](Self::with_weight).
    pub fn new(
        metrics: &'a [M],
        pairs: &'a NeighborList,
        domain: Option<&'a PeriodicBox<D>>,
        potential: P,
        max_move: Real,
    ) -> Result<Self> {
        check_len("pair list rows", metrics.len(), pairs.len())?;
        check_len("pair list sources", metrics.len(), pairs.n_sources())?;
        if !(max_move > 0.0) {
            return Err(Error::param("max_move", format!("must be positive, got {max_move}")));
        }
        let mut e = PairEnergy {
            metrics,
            pairs,
            domain,
            potential,
            max_move,
            volume: Vec::new(),
            weight: PairWeight::Volume,
            walls: Walls::Free,
            reach: Vec::new(),
            max_reach: [0.0; D],
            rows: Vec::new(),
        };
        e.set_volume_weights();
        Ok(e)
    }

    /// The energy with pairs weighted by `weight`.
    pub fn with_weight(mut self, weight: PairWeight) -> Self {
        self.weight = weight;
        match weight {
            PairWeight::Volume => self.set_volume_weights(),
            PairWeight::Directional => self.volume = Vec::new(),
        }
        self
    }

    /// The weight in use.
    pub fn weight(&self) -> PairWeight {
        self.weight
    }

    /// The energy with the wall rule `walls` ([`Walls::Free`] by default; without a domain, or
    /// in a fully periodic one, there are no walls and the rule changes nothing).
    pub fn with_walls(mut self, walls: Walls) -> Self {
        self.walls = walls;
        self.reach = Vec::new();
        self.max_reach = [0.0; D];
        if walls == Walls::Mirror {
            let c = self.potential.cutoff();
            self.reach = self
                .metrics
                .iter()
                .map(|m| {
                    let hw = m.half_widths();
                    std::array::from_fn(|k| c * hw[k])
                })
                .collect();
            for r in &self.reach {
                for k in 0..D {
                    self.max_reach[k] = self.max_reach[k].max(r[k]);
                }
            }
        }
        self
    }

    /// The wall rule in use.
    pub fn walls(&self) -> Walls {
        self.walls
    }

    /// The energy of the terms of the particles marked in `rows` only (value, gradient and
    /// reference energy; the others' gradient is zero): a rank's share of a distributed energy.
    pub(crate) fn with_rows(mut self, rows: Vec<bool>) -> Self {
        self.rows = rows;
        self
    }

    /// The largest move per step, as a fraction of a particle's shortest axis.
    pub(crate) fn max_move(&self) -> Real {
        self.max_move
    }

    #[inline]
    fn counts(&self, p: usize) -> bool {
        self.rows.is_empty() || self.rows[p]
    }

    /// Calls `f(reflected, wall)` for every mirror image of the walls within `p`'s reach at `xp`
    /// (see the [module docs](self)): `reflected[k]` says whether axis `k` is reflected, across
    /// the plane `x_k = wall[k]`. Up to `3^D − 1` images (a wall, an edge, a corner; both walls of
    /// an axis in a box thinner than the reach, never combined with each other).
    #[inline]
    fn for_each_wall_image(&self, p: usize, xp: &[Real], f: impl FnMut(&[bool; D], &[Real; D])) {
        if self.walls == Walls::Mirror {
            self.images_within(xp, &self.reach[p], f);
        }
    }

    /// Whether a particle at `xp` can take part in any mirror term: within the largest reach of
    /// a wall (a neighbour's image term needs `p` within the neighbour's reach).
    #[inline]
    fn near_a_wall(&self, xp: &[Real]) -> bool {
        let mut any = false;
        self.images_within(xp, &self.max_reach, |_, _| any = true);
        any
    }

    fn images_within(&self, xp: &[Real], reach: &[Real; D], mut f: impl FnMut(&[bool; D], &[Real; D])) {
        let Some(b) = self.domain else { return };
        let (lo, hi, per) = (b.lo(), b.hi(), b.periodic());
        // Per axis: bit 1 the low wall, bit 2 the high wall, set if within reach.
        let mut near = [0u8; D];
        let mut any = false;
        for k in 0..D {
            if !per[k] {
                let reach = reach[k];
                if xp[k] - lo[k] < reach {
                    near[k] |= 1;
                }
                if hi[k] - xp[k] < reach {
                    near[k] |= 2;
                }
                any |= near[k] != 0;
            }
        }
        if !any {
            return;
        }
        let combos = 3usize.pow(D as u32);
        for code in 1..combos {
            let mut reflected = [false; D];
            let mut wall = [0.0; D];
            let mut ok = true;
            let mut rest = code;
            for k in 0..D {
                let choice = rest % 3;
                rest /= 3;
                match choice {
                    1 if near[k] & 1 != 0 => {
                        reflected[k] = true;
                        wall[k] = lo[k];
                    }
                    2 if near[k] & 2 != 0 => {
                        reflected[k] = true;
                        wall[k] = hi[k];
                    }
                    0 => {}
                    _ => ok = false,
                }
            }
            if ok {
                f(&reflected, &wall);
            }
        }
    }

    /// `x_p − x̃_q`, `x̃_q` the image of `xq` under `(reflected, wall)`.
    #[inline]
    fn mirror_displacement(&self, xp: &[Real], xq: &[Real], reflected: &[bool; D], wall: &[Real; D]) -> Vector<D> {
        let img: [Real; D] = std::array::from_fn(|k| if reflected[k] { 2.0 * wall[k] - xq[k] } else { xq[k] });
        self.displacement(xp, &img)
    }

    /// The energy per pair in the reference space, `(1/P) Σ_p Σ_q V(|D_p⁻¹(x_p − x_q)|)` over
    /// the `P` ordered pairs of the list (unweighted: every pair counts alike, whatever its
    /// particles' size), at the flat positions `x`. The weighted energy is dominated by the
    /// coarsest particles (`w_p = (det D_p)^{2/D}`); this one measures the arrangement of all of
    /// them, and is what the organizer's energy test reads.
    pub fn reference_energy(&self, x: &[Real]) -> Real {
        let (e, n) = self.reference_parts(x);
        e / n.max(1) as Real
    }

    /// The sum and the number of terms of [`PairEnergy::reference_energy`].
    pub(crate) fn reference_parts(&self, x: &[Real]) -> (Real, usize) {
        let parts: Vec<(Real, usize)> = (0..self.metrics.len())
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|p| {
                if !self.counts(p) {
                    return (0.0, 0);
                }
                let xp = &x[p * D..(p + 1) * D];
                let mut e = 0.0;
                let value = |r: &Vector<D>| {
                    let s = self.metrics[p].to_reference(r).norm();
                    if s < self.potential.cutoff() { self.potential.eval(s).0 } else { 0.0 }
                };
                for &q in self.pairs.row(p) {
                    let q = q as usize;
                    e += value(&self.displacement(xp, &x[q * D..(q + 1) * D]));
                }
                let mut n = self.pairs.row(p).len();
                self.for_each_wall_image(p, xp, |refl, wall| {
                    e += value(&self.mirror_displacement(xp, xp, refl, wall));
                    for &q in self.pairs.row(p) {
                        let q = q as usize;
                        e += value(&self.mirror_displacement(xp, &x[q * D..(q + 1) * D], refl, wall));
                    }
                    n += 1 + self.pairs.row(p).len();
                });
                (e, n)
            })
            .collect();
        parts.iter().fold((0.0, 0usize), |a, b| (a.0 + b.0, a.1 + b.1))
    }

    fn set_volume_weights(&mut self) {
        self.volume = self
            .metrics
            .iter()
            .map(|m| <Const<D> as SpaceDim<D>>::determinant(&m.smoothing_tensor()).abs().powf(2.0 / D as Real))
            .collect();
    }

    /// `(V_pq, ∂V_pq/∂r)` for `r = x_p − x_q` seen with `p`'s metric.
    #[inline]
    fn pair(&self, p: usize, r: &Vector<D>) -> (Real, Vector<D>) {
        let m = &self.metrics[p];
        let z = m.to_reference(r);
        let s = z.norm();
        if s >= self.potential.cutoff() {
            return (0.0, Vector::<D>::zeros());
        }
        let rn = r.norm();
        let volume = self.volume.get(p).copied();
        if rn == 0.0 || s == 0.0 {
            // Coincident particles: the value of the limit (along the shortest axis for the
            // directional weight), no force.
            let l = m.min_axis();
            return (volume.unwrap_or(l * l) * self.potential.eval(0.0).0, Vector::<D>::zeros());
        }
        let (v, dv) = self.potential.eval(s);
        if let Some(w) = volume {
            return (w * v, m.frame().transpose() * z * (w * dv / s));
        }
        let l = rn / s;
        let mtmr = m.frame().transpose() * z; // Mᵀ M r
        let ds = mtmr / s;
        let dl = r / (rn * s) - mtmr * (rn / (s * s * s));
        (l * l * v, dl * (2.0 * l * v) + ds * (l * l * dv))
    }

    fn displacement(&self, xp: &[Real], xq: &[Real]) -> Vector<D> {
        let mut dx: [Real; D] = std::array::from_fn(|k| xp[k] - xq[k]);
        if let Some(b) = self.domain {
            dx = b.min_image(dx);
        }
        Vector::<D>::from(dx)
    }
}

const CHUNK: usize = 512;

impl<const D: usize, M: Kernel<D>, P: PairPotential> Objective for PairEnergy<'_, D, M, P>
where
    Const<D>: SpaceDim<D>,
{
    fn dim(&self) -> usize {
        self.metrics.len() * D
    }

    fn value_and_gradient(&mut self, x: &[Real], g: &mut [Real]) -> Real {
        let this = &*self;
        let parts: Vec<Real> = g
            .par_chunks_mut(CHUNK * D)
            .enumerate()
            .map(|(c, gc)| {
                let mut e = 0.0;
                for (i, gp) in gc.chunks_mut(D).enumerate() {
                    let p = c * CHUNK + i;
                    if !this.counts(p) {
                        gp.fill(0.0);
                        continue;
                    }
                    let xp = &x[p * D..(p + 1) * D];
                    let mut acc = Vector::<D>::zeros();
                    for &q in this.pairs.row(p) {
                        let q = q as usize;
                        let r = this.displacement(xp, &x[q * D..(q + 1) * D]);
                        let (v, dv) = this.pair(p, &r);
                        // V_qp uses q's metric and r_qp = −r, so ∂V_qp/∂x_p = −∂V_qp/∂r_qp.
                        let (_, dv_q) = this.pair(q, &(-r));
                        e += v;
                        acc += dv - dv_q;
                    }
                    if this.walls == Walls::Mirror && this.near_a_wall(xp) {
                        // p's own terms with the images of itself and its neighbours.
                        this.for_each_wall_image(p, xp, |refl, wall| {
                            let (v, dv) = this.pair(p, &this.mirror_displacement(xp, xp, refl, wall));
                            e += v;
                            for k in 0..D {
                                if refl[k] {
                                    acc[k] += 2.0 * dv[k];
                                }
                            }
                            for &q in this.pairs.row(p) {
                                let q = q as usize;
                                let (v, dv) =
                                    this.pair(p, &this.mirror_displacement(xp, &x[q * D..(q + 1) * D], refl, wall));
                                e += v;
                                acc += dv;
                            }
                        });
                        // The neighbours' terms in which p is the mirrored particle: −R ∂V_q/∂r.
                        for &q in this.pairs.row(p) {
                            let q = q as usize;
                            let xq = &x[q * D..(q + 1) * D];
                            this.for_each_wall_image(q, xq, |refl, wall| {
                                let (_, dv) = this.pair(q, &this.mirror_displacement(xq, xp, refl, wall));
                                for k in 0..D {
                                    acc[k] -= if refl[k] { -dv[k] } else { dv[k] };
                                }
                            });
                        }
                    }
                    gp.copy_from_slice(acc.as_slice());
                }
                e
            })
            .collect();
        parts.iter().sum()
    }

    fn max_step(&self, _x: &[Real], d: &[Real]) -> Real {
        let mut a = Real::INFINITY;
        for (p, dp) in d.chunks(D).enumerate() {
            let n = dp.iter().map(|v| v * v).sum::<Real>().sqrt();
            if n > 0.0 {
                a = a.min(self.max_move * self.metrics[p].min_axis() / n);
            }
        }
        a
    }

    fn project(&self, x: &mut [Real]) {
        if let Some(b) = self.domain {
            let (lo, hi, per) = (b.lo(), b.hi(), b.periodic());
            for xp in x.chunks_mut(D) {
                let mut pt: [Real; D] = std::array::from_fn(|k| xp[k]);
                pt = b.wrap(pt);
                for k in 0..D {
                    if !per[k] {
                        pt[k] = pt[k].clamp(lo[k], hi[k]);
                    }
                }
                xp.copy_from_slice(&pt);
            }
        }
    }
}
