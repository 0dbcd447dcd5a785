//! Self-organization on the ranks: [`organize`] is [`SelfOrganizer::run`] with every stage
//! distributed (METHOD §6.4, Algorithm 1).
//!
//! - **Old set** (the data): the derivatives by distributed stencils ([`stencils`](super::stencils)),
//!   then the monitor on the rank's old particles plus a ghost layer of width
//!   `w_old = 1.5 r* (Dmax + λ_old)` (`λ_old` the longest semi-axis of the old kernels): the
//!   built-in monitors' vicinities reach `r* Dmax` (Eq. 11 and §4.1.3), the target metric's
//!   windows `r* λ_old` (METHOD §6.5), so the owned particles' targets are those of one process;
//!   the ghosts' targets are then refreshed from their owners. The [`TargetMetric`] of the rank is
//!   built on that layer, and a new particle in the rank's box finds every old particle whose
//!   window holds it.
//! - **Removal** (Eq. 26) is one-shot: a particle's fate is a function of the particles within
//!   `(r* + 1/2) λ_max` of it (its close pairs and their nearest neighbours, `λ_max` the longest
//!   semi-axis of any new particle), so every rank decides its owned particles on ghosts of that
//!   width, and the two ranks of a pair across a face decide alike: no pair survives, no particle
//!   is removed twice. The tie-breaking priority is drawn for the particle's position.
//! - **Insertion**: the holes of the rank's short particles are sought on ghosts of width
//!   `(ρ + 1) λ_max`, `ρ = max(0.975 r*, 1.6)`: a candidate lies within `ρ` of its mother in
//!   her metric, and its clearance is taken over the particles within `max(λ_p, λ_max/2)` of it
//!   (every particle that can see it closer than 1/2; the neighbour count needs `r* λ`, less). One process then keeps the candidates in the mothers' order,
//!   each unless it is within the removal bound of an earlier kept one: a chain that crosses faces.
//!   (Mothers are ordered by a hash of their positions, in one process too.) On the ranks, every
//!   candidate goes to the ranks within `(ρ + 1) λ_max` of it, and each rank
//!   decides what it can: a candidate is dropped when an earlier close candidate is kept, kept
//!   when every earlier close one is dropped, and otherwise waits for the decisions of the other
//!   ranks (one exchange per round). The earliest undecided candidate is always decidable, so the
//!   rounds end, and the result is that of one process in the same order: no two new particles
//!   within the removal bound across a face. The new particles migrate to the rank whose box holds
//!   them, and global numbers are reassigned (each rank a consecutive range, in rank order).
//! - **Relaxation** is [`relax`](super::relax); the particles that crossed a face migrate after it.
//! - **Termination** reads global sums (insertions, removals, short particles, the energy per pair
//!   in the reference space): every rank takes the same branch.
//! - **Fields** are carried by DC-PSE interpolation from the old particles of the rank and its
//!   ghost layer.
//!
//! Random draws are keyed by the particles' positions, not their numbers (in one process too),
//! so the decisions do not depend on the decomposition: a run on `K` ranks takes the steps of one
//! process up to the rounding of sums taken in another order (the minimizer's inner products,
//! the energy), which can flip a close decision late in a run. Measured: see the tests
//! (`it/distributed.rs`) and BENCHMARKS. **Balance**: once the targets are known, every old
//! particle asks for `det T_old / det T_target` new ones (the demand's terms); where the ranks'
//! shares of that demand are apart by more than [`REBALANCE_ABOVE`](super::REBALANCE_ABOVE), the
//! boxes are cut again by those weights ([`Decomposition::balanced_weighted`]) and the old set
//! migrates to them with its fields and targets before anything is created, so the new set comes
//! out balanced ([`DistOrganized::decomposition`] is the one it lives in). The decomposition then
//! stays during the run (the old set's ghost layer is built once). The fill start ([`StartRule::Fill`]) fills every rank's box on its own (walls at the
//! box's faces), and the first removal and insertion passes mend the seams.

use std::time::Instant;

use nalgebra::Const;

use super::Pack;
use super::comm::Comm;
use super::decomposition::Decomposition;
use super::energy::pair_ghost_width;
use super::local::{LocalSet, migrate, pack_records, unpack_records};
use crate::dcpse::SupportFallback;
use crate::error::{Error, Result, check_len};
use crate::kernel::Window;
use crate::metric::Kernel;
use crate::monitor::Monitor;
use crate::neighbors::{CellList, NeighborList, PeriodicBox};
use crate::observe::{Event, Observer};
use crate::optim::Minimizer;
use crate::organize::adapt::{
    candidate_reach, earlier_close, hole_candidates, needed_neighbors, position_key, removal_mask,
};
use crate::organize::stages::{self, Adaptation, FieldDerivatives, OuterLoop, periodic_of};
use crate::organize::{
    OrganizeOptions, OrganizeTermination, Organized, PairPotential, SelfOrganizer, StartRule, TargetMetric, Timings,
};
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};

/// What [`organize`] returns on every rank.
#[derive(Clone, Debug)]
pub struct DistOrganized<const D: usize, M> {
    /// The rank's share as one process's result: [`Organized::set`] holds the new particles
    /// this rank owns (in the boxes of the decomposition given) with every field of the old set
    /// carried over; the history, termination, descent steps, short particles, demand and bound
    /// are those of the whole run (the same on every rank); the timings this rank's clock.
    pub organized: Organized<D, M>,
    /// The global number of every owned particle, in the set's order: `0..total` over the
    /// ranks, each rank a consecutive range, in rank order.
    pub ids: Vec<u64>,
    /// The new particles on all ranks.
    pub total: usize,
    /// The decomposition the new particles live in: the one given, or, where the demand was
    /// out of balance in it, the one balanced by the demand (module docs).
    pub decomposition: Decomposition<D>,
}

impl<const D: usize, M: Kernel<D> + Pack> DistOrganized<D, M>
where
    Const<D>: SpaceDim<D>,
{
    /// The owned particles as a [`LocalSet`] (no ghosts), for the distributed stages that follow
    /// ([`stencils`](super::stencils), [`relax`](super::relax), another [`organize`]).
    pub fn local(&self, ranks: usize) -> Result<LocalSet<D, M>> {
        let set = &self.organized.set;
        LocalSet::owned_only(set.positions().to_vec(), set.metrics().to_vec(), self.ids.clone(), ranks)
    }
}

/// [`SelfOrganizer::run`] on the ranks: every rank passes the old particles it owns (`old`,
/// from [`migrate`] with `dec`; ghosts, if any, are ignored) and their fields (`fields`: name
/// and one value per owned particle, the same names in the same order on every rank), and
/// `field`, the one the monitor reads. Returns on every rank its share of the new set with the
/// fields carried over, and the run's report. Errors reach every rank ([`Comm::agree`]) and name
/// particles by their global numbers.
pub fn organize<C, const D: usize, M0, Mon, Min, P, W, Obs>(
    comm: &C,
    organizer: &mut SelfOrganizer<D, Mon, Min, P, W>,
    dec: &Decomposition<D>,
    old: &LocalSet<D, M0>,
    fields: &[(&str, &[Real])],
    field: &str,
    observer: &mut Obs,
) -> Result<DistOrganized<D, Mon::Metric>>
where
    Const<D>: SpaceDim<D>,
    C: Comm,
    M0: Kernel<D> + Pack,
    Mon: Monitor<D>,
    Mon::Metric: Pack,
    Min: Minimizer,
    P: PairPotential,
    W: Window,
    Obs: Observer,
{
    let t_total = Instant::now();
    let mut timings = Timings::default();
    let o = organizer.options;
    let periodic = periodic_of(&o);
    let old = owned_only(comm, old.owned_positions(), old.owned_metrics(), old.owned_ids())?;
    let old_ids = old.owned_ids();
    let n_old = old.owned();
    comm.agree(organizer.validate_options().and_then(|_| {
        fields.iter().try_for_each(|(name, v)| check_len(&format!("values of field {name}"), n_old, v.len()))?;
        organizer.check_in_box(&old.owned_positions(), |i| old_ids[i])
    }))?;
    let u = comm.agree(
        fields.iter().find(|(n, _)| *n == field).map(|(_, v)| *v).ok_or_else(|| Error::UnknownField(field.into())),
    )?;
    let total_old = comm.sum(&[n_old as u64])[0] as usize;
    comm.agree(match total_old {
        0 => Err(Error::param("particles", "the start set is empty")),
        _ => Ok(()),
    })?;

    // 1. Derivatives on the old set.
    let t = Instant::now();
    let mut dcpse = comm.agree(organizer.dcpse(o.order))?;
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
    let hessian = organizer.monitor.needs_hessian();
    let ops = stages::derivative_ops::<D>(hessian);
    let (sl, st) = super::stencils(comm, &dcpse, dec, &old, &ops)?;
    let rows: Vec<Vec<Real>> = st.stencils.iter().map(|s| super::apply(comm, &sl, s, u)).collect::<Result<_>>()?;
    timings.derivatives = t.elapsed().as_secs_f64();

    // 2. The monitor on the old set with a ghost layer that holds its vicinities and the
    // target metric's windows; the ghosts' targets are then their owners'.
    let t = Instant::now();
    let (_, dmax) = organizer.monitor.bounds();
    let lambda_old = pair_ghost_width(comm, &old.owned_metrics(), 1.0);
    let wide = old.with_ghosts(comm, dec, 1.5 * o.r_star * (dmax + lambda_old))?;
    let k = ops.len();
    let flat: Vec<Real> = (0..n_old).flat_map(|p| rows.iter().map(move |r| r[p])).collect();
    let all = wide.refresh_blocks(comm, &flat, k)?;
    let n_wide = wide.set().len();
    let rows_wide: Vec<Vec<Real>> = (0..k).map(|j| (0..n_wide).map(|l| all[l * k + j]).collect()).collect();
    let d = FieldDerivatives::<D>::from_rows(&rows_wide, n_wide, hessian);
    let u_wide = wide.refresh(comm, u)?;
    let target_wide =
        stages::target_resolution(&organizer.monitor, wide.set(), &u_wide, &d.gradient, d.hessian.as_deref(), periodic)
            .map_err(|e| e.globalized(wide.ids()));
    let target_wide = comm.agree(target_wide)?;
    let d_own: Vec<Mon::Metric> = wide.owned_indices().iter().map(|&l| target_wide[l]).collect();
    let own_old = comm.agree(ParticleSet::new(old.owned_positions(), old.owned_metrics()))?;
    let asks = stages::demand_terms(&own_old, &d_own);
    let shares = comm.all_gather_real(asks.iter().sum());
    let demand: Real = shares.iter().sum();
    let (max_particles, why) = stages::particle_bound(&o, demand, total_old)?;
    // 2b. Balance by the demand: where the boxes' shares of the new particles (each old particle
    // asks for det T_old / det T_target of them) are apart by more than `REBALANCE_ABOVE`, the
    // boxes are cut again by those weights and the old set migrates to them with its fields and
    // targets (its ghost layer built again), so that every rank creates and moves about as many
    // new particles as the others.
    let most = shares.iter().copied().fold(0.0, Real::max);
    let balanced = (comm.size() > 1 && most > super::REBALANCE_ABOVE * demand / comm.size() as Real)
        .then(|| -> Result<_> {
            let nd = Decomposition::balanced_weighted(comm, &old.owned_positions(), &asks, dec.periodic())?;
            let w = <Mon::Metric as Pack>::WORDS;
            let mut words = Vec::with_capacity(n_old * w);
            for m in &d_own {
                m.pack(&mut words);
            }
            let packed: Vec<Vec<Real>> = (0..w).map(|j| (0..n_old).map(|i| words[i * w + j]).collect()).collect();
            let cols: Vec<&[Real]> = fields.iter().map(|(_, v)| *v).chain(packed.iter().map(Vec::as_slice)).collect();
            let moved = migrate(comm, &nd, &old.owned_positions(), &old.owned_metrics(), &old_ids, &cols)?;
            let nf = fields.len();
            let n = moved.local.owned();
            let d_own: Vec<Mon::Metric> = (0..n)
                .map(|i| <Mon::Metric as Pack>::unpack(&(0..w).map(|j| moved.fields[nf + j][i]).collect::<Vec<_>>()))
                .collect();
            let values: Vec<Vec<Real>> = moved.fields[..nf].to_vec();
            Ok((nd, moved.local, d_own, values))
        })
        .transpose()?;
    let (dec, old, d_own, wide, moved_fields) = match balanced {
        Some((nd, moved, d_own, values)) => {
            let wide = moved.with_ghosts(comm, &nd, 1.5 * o.r_star * (dmax + lambda_old))?;
            (std::borrow::Cow::Owned(nd), moved, d_own, wide, Some(values))
        }
        None => (std::borrow::Cow::Borrowed(dec), old, d_own, wide, None),
    };
    let dec: &Decomposition<D> = &dec;
    let fields: Vec<(&str, &[Real])> = match &moved_fields {
        Some(values) => fields.iter().zip(values).map(|((name, _), v)| (*name, v.as_slice())).collect(),
        None => fields.to_vec(),
    };
    let old_ids = old.owned_ids();
    let d_old = refreshed_metrics(comm, &wide, &d_own)?;
    timings.monitor = t.elapsed().as_secs_f64();

    // 3. The start: the old set coarsened to 0.9 target spacings, or a fill of every rank's box.
    let t = Instant::now();
    let target =
        comm.agree(TargetMetric::new(wide.set().positions(), wide.set().metrics(), &d_old, o.r_star, periodic))?;
    let mut cur = match o.start {
        StartRule::Coarsened => {
            let mut cur = owned_only(comm, old.owned_positions(), d_own, old_ids)?;
            for round in 0..20u64 {
                let removed;
                (cur, removed) = remove_close(comm, dec, &cur, &o, 0.9, u64::MAX - round)?;
                if removed == 0 {
                    break;
                }
            }
            cur
        }
        // Every rank fills its own box (walls at its faces but the periodic axes it spans
        // whole), keeps what it owns, and the seams are left to removal and insertion.
        StartRule::Fill(f) => {
            let (mut lo, mut hi) = dec.boxes()[comm.rank()];
            let (dlo, dhi) = dec.domain();
            // The outer boxes reach the walls (the decomposition spans the particles).
            for k in 0..D {
                if lo[k] <= dlo[k] {
                    lo[k] = lo[k].min(o.domain.lo()[k]);
                }
                if hi[k] >= dhi[k] {
                    hi[k] = hi[k].max(o.domain.hi()[k]);
                }
            }
            let per: [bool; D] = std::array::from_fn(|k| {
                o.domain.periodic()[k] && lo[k] <= o.domain.lo()[k] && hi[k] >= o.domain.hi()[k]
            });
            let filled = PeriodicBox::new(lo, hi, per)
                .and_then(|b| crate::organize::metric_fill(&b, &target, &f, max_particles));
            let (pos, met) = comm.agree(filled)?;
            let (pos, met): (Vec<_>, Vec<_>) =
                pos.into_iter().zip(met).filter(|(x, _)| dec.owner(x) == comm.rank()).unzip();
            let ids = consecutive_ids(comm, pos.len());
            owned_only(comm, pos, met, ids)?
        }
    };
    timings.adapt += t.elapsed().as_secs_f64();

    // 4. Outer iterations: adapt, re-target, relax, migrate.
    let potential = comm.agree(organizer.potential.truncated(o.potential_cutoff))?;
    let mut outer = OuterLoop::new(&o);
    let mut termination = OrganizeTermination::MaxIterations;
    let mut last_ids = Vec::new();
    for it in 1..=o.max_outer {
        let t = Instant::now();
        let removed;
        (cur, removed) = remove_close(comm, dec, &cur, &o, 0.5, it as u64)?;
        let ins;
        (cur, ins) = insert(comm, dec, &cur, &o, it as u64)?;
        let a = Adaptation { removed, inserted: ins.inserted, ..ins };
        let total = comm.sum(&[cur.owned() as u64])[0] as usize;
        timings.adapt += t.elapsed().as_secs_f64();
        if total > max_particles {
            return Err(Error::TooManyParticles {
                what: format!("insertion at outer iteration {it} (the demand is {demand:.0})"),
                requested: total,
                limit: max_particles,
                why: why.clone(),
            });
        }
        if let Some(info) = outer.converged(it, total, &a) {
            termination = OrganizeTermination::Converged;
            if let Some(info) = info {
                let _ = observer.observe(&Event::Outer(info));
            }
            break;
        }
        let t = Instant::now();
        let met = target.at_all(&cur.owned_positions()).map_err(|e| e.globalized(&cur.owned_ids()));
        let met = comm.agree(met)?;
        cur = owned_only(comm, cur.owned_positions(), met, cur.owned_ids())?;
        timings.metric_interpolation += t.elapsed().as_secs_f64();
        let t = Instant::now();
        // The minimizer's memory holds for the same particles in the same order: one process
        // keeps it while the count stays; a rank whose owned particles changed (a migration, an
        // insertion balanced by a removal) starts afresh, and every rank with it (the memory's
        // length is a rank's share, and the steps are collective).
        let ids = cur.owned_ids();
        let changed = outer.count_changed(total) || ids != last_ids;
        if comm.sum(&[u64::from(changed)])[0] > 0 {
            organizer.minimizer.reset();
        }
        last_ids = ids;
        let (moved, r) =
            super::relax(comm, dec, &cur, &mut organizer.minimizer, potential, &o, outer.steps_now, observer)?;
        cur = migrate(comm, dec, &moved, &cur.owned_metrics(), &cur.owned_ids(), &[])?.local;
        timings.minimize += t.elapsed().as_secs_f64();
        let info = outer.record(it, total, &a, &r);
        let stop = r.stopped || observer.observe(&Event::Outer(info)).is_break();
        if comm.sum(&[u64::from(stop)])[0] > 0 {
            termination = OrganizeTermination::Stopped;
            break;
        }
        if outer.advance(&a, &r, &o) {
            termination = OrganizeTermination::Cycling;
            break;
        }
    }

    // 5. Final passes without moving anything.
    let t = Instant::now();
    let settled = matches!(termination, OrganizeTermination::Converged | OrganizeTermination::Stopped);
    for round in 0..8u64 {
        (cur, _) = remove_close(comm, dec, &cur, &o, 0.5, round)?;
        if settled {
            break;
        }
        let ins;
        (cur, ins) = insert(comm, dec, &cur, &o, (o.max_outer as u64 + 1) * 1000 + round)?;
        if ins.inserted == 0 {
            break;
        }
    }
    let ids = consecutive_ids(comm, cur.owned());
    cur = owned_only(comm, cur.owned_positions(), cur.owned_metrics(), ids)?;
    let total = comm.sum(&[cur.owned() as u64])[0] as usize;
    timings.adapt += t.elapsed().as_secs_f64();

    // 6. Fields from the old set (the rank's and its ghost layer) to the new.
    let t = Instant::now();
    let own_pos = cur.owned_positions();
    let own_met = cur.owned_metrics();
    let interp = crate::organize::driver::interpolation_stencil(
        organizer.window,
        &own_pos,
        &own_met,
        wide.set().positions(),
        o.interpolation_order,
        o.r_star,
        periodic,
    );
    let interp = comm.agree(interp)?;
    let mut set = comm.agree(ParticleSet::new(own_pos, own_met))?;
    for (name, v) in fields {
        let all = wide.refresh(comm, v)?;
        let carried = comm.agree(interp.apply_vec(&all))?;
        comm.agree(set.add_field(name, carried))?;
    }
    timings.field_interpolation = t.elapsed().as_secs_f64();
    let short = short_of_neighbors(comm, dec, &cur, &o)?;
    if termination == OrganizeTermination::Converged && short > 0 {
        termination = OrganizeTermination::ShortOfNeighbors;
    }
    timings.total = t_total.elapsed().as_secs_f64();
    let organized = Organized {
        set,
        history: outer.history,
        termination,
        descent_steps: outer.steps,
        short,
        demand,
        max_particles,
        timings,
    };
    Ok(DistOrganized { organized, ids: cur.owned_ids(), total, decomposition: dec.clone() })
}

/// The metrics of every particle of `local` (owned and ghosts) from those of its owned ones,
/// `own` (one exchange, bitwise).
fn refreshed_metrics<C: Comm, const D: usize, M0: Kernel<D> + Pack, M: Pack + Copy>(
    comm: &C,
    local: &LocalSet<D, M0>,
    own: &[M],
) -> Result<Vec<M>>
where
    Const<D>: SpaceDim<D>,
{
    let mut words = Vec::with_capacity(own.len() * M::WORDS);
    for m in own {
        m.pack(&mut words);
    }
    let all = local.refresh_blocks(comm, &words, M::WORDS)?;
    Ok(all.chunks_exact(M::WORDS).map(M::unpack).collect())
}

/// [`LocalSet::owned_only`] on every rank, a failure on one reaching all.
fn owned_only<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    positions: Vec<[Real; D]>,
    metrics: Vec<M>,
    ids: Vec<u64>,
) -> Result<LocalSet<D, M>>
where
    Const<D>: SpaceDim<D>,
{
    comm.agree(LocalSet::owned_only(positions, metrics, ids, comm.size()))
}

/// Global numbers for `n` owned particles: a consecutive range per rank, in rank order.
fn consecutive_ids<C: Comm>(comm: &C, n: usize) -> Vec<u64> {
    let counts = comm.all_gather(&[n as u64]);
    let offset: u64 = counts[..comm.rank()].iter().map(|c| c[0]).sum();
    (offset..offset + n as u64).collect()
}

/// The longest semi-axis of the owned particles of every rank.
fn longest_axis<C: Comm, const D: usize, M: Kernel<D> + Pack>(comm: &C, set: &LocalSet<D, M>) -> Real
where
    Const<D>: SpaceDim<D>,
{
    pair_ghost_width(comm, &set.owned_metrics(), 1.0)
}

/// One removal pass on the ranks (Eq. 26 at `threshold` target spacings): every rank decides
/// its owned particles on ghosts of width `(r* + threshold) λ_max`. Returns the owned particles
/// kept (no ghosts) and the number removed on all ranks.
fn remove_close<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    dec: &Decomposition<D>,
    cur: &LocalSet<D, M>,
    o: &OrganizeOptions<D>,
    threshold: Real,
    tag: u64,
) -> Result<(LocalSet<D, M>, usize)>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    let width = (o.r_star + threshold) * longest_axis(comm, cur);
    let local = cur.with_ghosts(comm, dec, width)?;
    let close = NeighborList::gather(local.set(), threshold, periodic).and_then(|l| l.symmetrized());
    let close = comm.agree(close.map_err(|e| e.globalized(local.ids())))?;
    if comm.sum(&[close.nnz() as u64])[0] == 0 {
        let same = owned_only(comm, cur.owned_positions(), cur.owned_metrics(), cur.owned_ids())?;
        return Ok((same, 0));
    }
    let nn =
        comm.agree(NeighborList::gather(local.set(), o.r_star, periodic).map_err(|e| e.globalized(local.ids())))?;
    let (pos, met, ids) = (local.set().positions(), local.set().metrics(), local.ids());
    let keep = removal_mask(pos, met, &nn, &close, periodic, o.seed, tag);
    let kept: Vec<usize> = local.owned_indices().iter().copied().filter(|&l| keep[l]).collect();
    let removed = comm.sum(&[(local.owned() - kept.len()) as u64])[0] as usize;
    let set = owned_only(
        comm,
        kept.iter().map(|&l| pos[l]).collect(),
        kept.iter().map(|&l| met[l]).collect(),
        kept.iter().map(|&l| ids[l]).collect(),
    )?;
    Ok((set, removed))
}

/// One insertion pass on the ranks (module docs): the owned particles and the new ones, migrated
/// to their owners and renumbered; the adaptation's counts over all ranks (`removed` 0).
fn insert<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    dec: &Decomposition<D>,
    cur: &LocalSet<D, M>,
    o: &OrganizeOptions<D>,
    iteration: u64,
) -> Result<(LocalSet<D, M>, Adaptation)>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    let lambda = longest_axis(comm, cur);
    let t = Instant::now();
    // The clearance of a candidate looks at the particles within `λ_p` of it.
    let reach = candidate_reach(o.r_star);
    let local = cur.with_ghosts(comm, dec, (reach + 1.0).max(o.r_star) * lambda * (1.0 + 1e-6))?;
    let nn = NeighborList::gather(local.set(), o.r_star, periodic).map_err(|e| e.globalized(local.ids()));
    let nn = comm.agree(nn)?;
    let list_seconds = t.elapsed().as_secs_f64();
    let counts: Vec<usize> = nn.support_sizes().collect();
    // Only the owned particles ask: the ghosts' owners serve them.
    let (own_pos, own_met) = (cur.owned_positions(), cur.owned_metrics());
    let own_need = needed_neighbors(&own_pos, &own_met, o.r_star, o.n_star, o.n_abs, &o.domain);
    let mut need = vec![0; local.set().len()];
    for (&l, &n) in local.owned_indices().iter().zip(&own_need) {
        need[l] = n;
    }
    let own_counts: Vec<usize> = local.owned_indices().iter().map(|&l| counts[l]).collect();
    let short = own_counts.iter().zip(&own_need).filter(|(c, n)| c < n).count();
    let fewest = own_counts.iter().copied().min().map_or(Real::INFINITY, |c| c as Real);
    let (pos, met) = (local.set().positions(), local.set().metrics());
    let cands = hole_candidates(pos, met, &counts, &need, o.r_star, &o.domain, o.seed, iteration, lambda);
    let cands = comm.agree(cands)?;
    let c_pos: Vec<[Real; D]> = cands.iter().map(|c| c.0).collect();
    let c_met: Vec<M> = cands.iter().map(|c| met[c.1]).collect();
    let mothers: Vec<u64> = cands.iter().map(|c| position_key(&pos[c.1])).collect();
    let kept = accept_across_ranks(comm, dec, &c_pos, &c_met, &mothers, &o.domain, lambda, (reach + 1.0) * lambda)?;
    let (mut p, mut m) = (own_pos, own_met);
    for ((x, mt), k) in c_pos.into_iter().zip(c_met).zip(&kept) {
        if *k {
            p.push(x);
            m.push(mt);
        }
    }
    let inserted = comm.sum(&[kept.iter().filter(|k| **k).count() as u64])[0] as usize;
    let new_ids = consecutive_ids(comm, p.len());
    let moved = migrate(comm, dec, &p, &m, &new_ids, &[])?.local;
    let sums = comm.sum(&[short as u64]);
    let fewest = comm.min(&[fewest])[0];
    let a = Adaptation {
        removed: 0,
        inserted,
        min_neighbors: if fewest.is_finite() { fewest as usize } else { 0 },
        short: sums[0] as usize,
        list_seconds,
    };
    Ok((moved, a))
}

/// Which of this rank's insertion candidates (positions `pos`, metrics `met`, their mothers'
/// position keys `mothers`) are kept: what one process decides over every rank's candidates in
/// the order of the mothers' keys (module docs).
/// Every candidate goes to the ranks within `reach` of it.
#[allow(clippy::too_many_arguments)]
fn accept_across_ranks<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    dec: &Decomposition<D>,
    pos: &[[Real; D]],
    met: &[M],
    mothers: &[u64],
    domain: &PeriodicBox<D>,
    lam_max: Real,
    reach: Real,
) -> Result<Vec<bool>>
where
    Const<D>: SpaceDim<D>,
{
    const UNKNOWN: u64 = 0;
    const KEPT: u64 = 1;
    const DROPPED: u64 = 2;
    let me = comm.rank();
    let mut sends: Vec<Vec<u32>> = vec![Vec::new(); comm.size()];
    for (i, x) in pos.iter().enumerate() {
        for (s, send) in sends.iter_mut().enumerate() {
            if s != me && dec.distance_to(s, x) <= reach {
                send.push(i as u32);
            }
        }
    }
    let got = comm.exchange(sends.iter().map(|idx| pack_records(idx, pos, met, mothers, &[])).collect());
    let (mut p, mut m, mut g) = (pos.to_vec(), met.to_vec(), mothers.to_vec());
    let mut from = vec![pos.len()];
    for words in &got {
        comm.agree(unpack_records(words, 0, &mut p, &mut m, &mut g, &mut []))?;
        from.push(g.len());
    }
    // In the mothers' order: the order of one process.
    let mut order: Vec<usize> = (0..g.len()).collect();
    order.sort_unstable_by_key(|&i| g[i]);
    let mut slot = vec![0usize; g.len()];
    for (s, &i) in order.iter().enumerate() {
        slot[i] = s;
    }
    let ps: Vec<[Real; D]> = order.iter().map(|&i| p[i]).collect();
    let ms: Vec<M> = order.iter().map(|&i| m[i]).collect();
    let cell = ms.iter().map(|m| m.extent()).fold(0.0, Real::max).max(Real::MIN_POSITIVE);
    let grid = comm.agree(CellList::with_cell_size(&ps, cell))?;
    let mut state = vec![UNKNOWN; ps.len()];
    let mut mine: Vec<usize> = (0..pos.len()).map(|i| slot[i]).collect();
    mine.sort_unstable();
    loop {
        for &i in &mine {
            if state[i] != UNKNOWN {
                continue;
            }
            if earlier_close(&grid, &ps, &ms, domain, lam_max, i, |j| state[j] == KEPT) {
                state[i] = DROPPED;
            } else if !earlier_close(&grid, &ps, &ms, domain, lam_max, i, |j| state[j] == UNKNOWN) {
                state[i] = KEPT;
            }
        }
        let open = mine.iter().filter(|&&i| state[i] == UNKNOWN).count();
        if comm.sum(&[open as u64])[0] == 0 {
            break;
        }
        // Tell the ranks that hold our candidates what became of them.
        let told =
            comm.exchange(sends.iter().map(|idx| idx.iter().map(|&i| state[slot[i as usize]]).collect()).collect());
        for (s, states) in told.iter().enumerate() {
            comm.agree(check_len("insertion decisions (one per candidate sent)", from[s + 1] - from[s], states.len()))?;
            for (k, &v) in states.iter().enumerate() {
                state[slot[from[s] + k]] = v;
            }
        }
    }
    Ok((0..pos.len()).map(|i| state[slot[i]] == KEPT).collect())
}

/// The particles of all ranks with fewer neighbours (within `r*` in their metric) than they need.
fn short_of_neighbors<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    dec: &Decomposition<D>,
    cur: &LocalSet<D, M>,
    o: &OrganizeOptions<D>,
) -> Result<usize>
where
    Const<D>: SpaceDim<D>,
{
    let local = cur.with_ghosts(comm, dec, o.r_star * longest_axis(comm, cur))?;
    let nn = NeighborList::gather(local.set(), o.r_star, periodic_of(o)).map_err(|e| e.globalized(local.ids()));
    let nn = comm.agree(nn)?;
    let counts: Vec<usize> = nn.support_sizes().collect();
    let need = needed_neighbors(&cur.owned_positions(), &cur.owned_metrics(), o.r_star, o.n_star, o.n_abs, &o.domain);
    let short = local.owned_indices().iter().zip(&need).filter(|&(&l, &n)| counts[l] < n).count();
    Ok(comm.sum(&[short as u64])[0] as usize)
}
