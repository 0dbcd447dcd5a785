//! The particle energy of self-organization (METHOD §6.2) over particles spread over ranks.
//!
//! The variables of rank `r` are the positions of the particles it owns. Its ghosts are the
//! particles of other ranks within the pair list's reach of its box; their positions are
//! refreshed from their owners at every evaluation (one exchange of `D` values per ghost), so a
//! rank evaluates the terms of its owned particles exactly as one process holding every
//! particle would: `V_pq` with `p`'s metric and `V_qp` with `q`'s for every pair of its list
//! (ghost or not), and the mirror terms at walls. The value is the sum of the ranks' shares in
//! rank order, the inner product ([`Objective::dot`]) sums over the ranks, the largest step is
//! the smallest over the ranks: every rank's minimizer takes the same steps, and the iterates
//! are those of one process to rounding (the sums' order differs).
//!
//! The ghost rule, in the metric: a pair `(p, q)` is in the list when `|G_p (x_p − x_q)|` or
//! `|G_q (x_p − x_q)|` is below the list's reach `ρ = r* (1 + skin)`, so `q` is within
//! `ρ · max(λ_max(T_p), λ_max(T_q))` of `p` (Euclidean): [`pair_ghost_width`] is `ρ` times the
//! longest semi-axis over every rank's particles. As in one process, the list is built once
//! per relaxation and stays valid while no particle moves more than half the skin.

use std::time::Instant;

use nalgebra::Const;

use super::Pack;
use super::comm::Comm;
use super::decomposition::Decomposition;
use super::local::LocalSet;
use crate::error::{Error, Result, check_len};
use crate::metric::Kernel;
use crate::neighbors::{NeighborList, PeriodicBox};
use crate::observe::Observer;
use crate::optim::{Minimizer, Objective, dot};
use crate::organize::stages::{Relaxation, check_contract, largest_move, minimize_in_chunks, periodic_of};
use crate::organize::{Morse, OrganizeOptions, PairEnergy, PairPotential, PairWeight, Walls};
use crate::space::{Real, SpaceDim};

/// The ghost width every rank needs for a pair list of reach `reach` (in each particle's
/// metric) on the owned particles `metrics` of every rank: `reach` times the longest semi-axis
/// over all ranks.
pub fn pair_ghost_width<C: Comm, const D: usize, M: Kernel<D>>(comm: &C, metrics: &[M], reach: Real) -> Real
where
    Const<D>: SpaceDim<D>,
{
    let longest = metrics.iter().map(|m| m.extent()).fold(0.0, Real::max);
    reach * comm.max(&[longest])[0]
}

/// The pair energy of the particles a rank owns, as an [`Objective`] over their flat positions
/// (owned order, as [`LocalSet::owned_positions`]), its ghosts' positions refreshed from their
/// owners at every evaluation; value, inner product and largest step taken over the ranks.
pub struct DistPairEnergy<'a, C, const D: usize, M, P = Morse> {
    comm: &'a C,
    local: &'a LocalSet<D, M>,
    energy: PairEnergy<'a, D, M, P>,
    /// The local flat positions (owned and ghosts) of the last evaluation.
    x: Vec<Real>,
    g: Vec<Real>,
    error: Option<Error>,
}

impl<'a, C: Comm, const D: usize, M: Kernel<D> + Pack, P: PairPotential> DistPairEnergy<'a, C, D, M, P>
where
    Const<D>: SpaceDim<D>,
{
    /// The energy of `local`'s owned particles (with ghosts of at least [`pair_ghost_width`])
    /// for the symmetric pair list `pairs` over `local.set()` (see
    /// [`NeighborList::symmetrized`]), the box `domain`, the potential and the largest move; as
    /// [`PairEnergy::new`] on one process (volume weights, free walls; see
    /// [`with_weight`](Self::with_weight) and [`with_walls`](Self::with_walls)).
    pub fn new(
        comm: &'a C,
        local: &'a LocalSet<D, M>,
        pairs: &'a NeighborList,
        domain: Option<&'a PeriodicBox<D>>,
        potential: P,
        max_move: Real,
    ) -> Result<Self> {
        let energy = comm.agree(PairEnergy::new(local.set().metrics(), pairs, domain, potential, max_move))?;
        let mut rows = vec![false; local.set().len()];
        for &l in local.owned_indices() {
            rows[l] = true;
        }
        let energy = energy.with_rows(rows);
        let n = local.set().len() * D;
        Ok(DistPairEnergy { comm, local, energy, x: vec![0.0; n], g: vec![0.0; n], error: None })
    }

    /// The energy with pairs weighted by `weight` ([`PairEnergy::with_weight`]).
    pub fn with_weight(mut self, weight: PairWeight) -> Self {
        self.energy = self.energy.with_weight(weight);
        self
    }

    /// The energy with the wall rule `walls` ([`PairEnergy::with_walls`]).
    pub fn with_walls(mut self, walls: Walls) -> Self {
        self.energy = self.energy.with_walls(walls);
        self
    }

    /// The first failure of a ghost exchange during the evaluations (the value was `NaN`
    /// then, which stops the minimizer), if any.
    pub fn take_error(&mut self) -> Option<Error> {
        self.error.take()
    }

    /// The energy per pair in the reference space over every rank's terms (as
    /// [`PairEnergy::reference_energy`] of one process) at the owned positions `x`.
    pub fn reference_energy(&mut self, x: &[Real]) -> Result<Real> {
        self.gather(x)?;
        let (e, n) = self.energy.reference_parts(&self.x);
        let e: Real = self.comm.all_gather_real(e).iter().sum();
        let n = self.comm.sum(&[n as u64])[0];
        Ok(e / n.max(1) as Real)
    }

    fn total(&self, v: Real) -> Real {
        self.comm.all_gather_real(v).iter().sum()
    }

    /// The local positions from the owned ones: the owned, then the ghosts' from their owners.
    fn gather(&mut self, x: &[Real]) -> Result<()> {
        check_len("positions (D per owned particle)", self.local.owned() * D, x.len())?;
        self.x = self.local.refresh_blocks(self.comm, x, D)?;
        Ok(())
    }
}

impl<C: Comm, const D: usize, M: Kernel<D> + Pack, P: PairPotential> Objective for DistPairEnergy<'_, C, D, M, P>
where
    Const<D>: SpaceDim<D>,
{
    fn dim(&self) -> usize {
        self.local.owned() * D
    }

    fn value_and_gradient(&mut self, x: &[Real], g: &mut [Real]) -> Real {
        if let Err(e) = self.gather(x) {
            self.error.get_or_insert(e);
            return Real::NAN;
        }
        let mut gl = std::mem::take(&mut self.g);
        let mut mine = self.energy.value_and_gradient(&self.x, &mut gl);
        for (i, &l) in self.local.owned_indices().iter().enumerate() {
            g[i * D..(i + 1) * D].copy_from_slice(&gl[l * D..(l + 1) * D]);
        }
        self.g = gl;
        // A non-finite gradient entry makes the value non-finite on every rank, so that every
        // rank's minimizer rejects the point (its own checks of the gradient are local).
        if g.iter().any(|v| !v.is_finite()) {
            mine = Real::NAN;
        }
        self.total(mine)
    }

    fn max_step(&self, _x: &[Real], d: &[Real]) -> Real {
        let metrics = self.local.set().metrics();
        let mut a = Real::INFINITY;
        for (&l, dp) in self.local.owned_indices().iter().zip(d.chunks(D)) {
            let n = dp.iter().map(|v| v * v).sum::<Real>().sqrt();
            if n > 0.0 {
                a = a.min(self.energy.max_move() * metrics[l].min_axis() / n);
            }
        }
        self.comm.min(&[a])[0]
    }

    fn project(&self, x: &mut [Real]) {
        self.energy.project(x)
    }

    fn dot(&self, a: &[Real], b: &[Real]) -> Real {
        self.total(dot(a, b))
    }
}

/// Stage 4b of self-organization on the ranks ([`stages::relax`](crate::organize::stages::relax)
/// distributed): ghosts of the pair list's reach around `owned` (its own ghosts, if any, are
/// dropped first), the symmetric pair list over owned particles and ghosts, then `minimizer` on
/// [`DistPairEnergy`] with the metrics frozen: `o.steps_per_outer` steps, then more in chunks of
/// that size up to `max_steps` while no particle of any rank has moved half the list's skin.
/// Returns the owned particles' new positions (owned order) and what the relaxation did (the same
/// numbers on every rank). Particles that crossed a face stay with their rank until the caller
/// [`migrate`](super::migrate)s them.
#[allow(clippy::too_many_arguments)]
pub fn relax<C: Comm, const D: usize, M: Kernel<D> + Pack, Min: Minimizer, P: PairPotential, Obs: Observer>(
    comm: &C,
    dec: &Decomposition<D>,
    owned: &LocalSet<D, M>,
    minimizer: &mut Min,
    potential: P,
    o: &OrganizeOptions<D>,
    max_steps: usize,
    observer: &mut Obs,
) -> Result<(Vec<[Real; D]>, Relaxation)>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    let t = Instant::now();
    let reach = o.r_star * (1.0 + o.skin);
    let width = pair_ghost_width(comm, &owned.owned_metrics(), reach);
    let local = owned.with_ghosts(comm, dec, width)?;
    let pairs = comm.agree(NeighborList::gather(local.set(), reach, periodic).and_then(|l| l.symmetrized()))?;
    let list_seconds = t.elapsed().as_secs_f64();
    let mut energy = DistPairEnergy::new(comm, &local, &pairs, Some(&o.domain), potential, o.max_move)?
        .with_weight(o.pair_weight)
        .with_walls(o.walls);
    let start = local.owned_positions();
    let own_metrics = local.owned_metrics();
    let mut x: Vec<Real> = start.iter().flat_map(|p| p.iter().copied()).collect();
    let (rep, taken) = comm.agree(minimize_in_chunks(minimizer, &mut energy, &mut x, o, max_steps, observer, |x| {
        comm.max(&[largest_move(x, &start, &own_metrics, periodic)])[0]
    }))?;
    comm.agree(energy.take_error().map_or(Ok(()), Err))?;
    comm.agree(check_contract(&x, &start, &own_metrics, o, taken))?;
    let reference_energy = energy.reference_energy(&x)?;
    let moved = x.chunks(D).map(|c| std::array::from_fn(|k| c[k])).collect();
    Ok((moved, Relaxation::of(&rep, taken, reference_energy, list_seconds)))
}
