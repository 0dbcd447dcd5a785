//! A rank's particles (owned, then ghosts), migration, ghost exchange and distributed stencils.

use nalgebra::Const;

use super::Pack;
use super::comm::Comm;
use super::decomposition::Decomposition;
use crate::dcpse::{DcPse, Operator, Stencil, StencilSet, Support};
use crate::error::{Error, Result, check_len};
use crate::kernel::Window;
use crate::metric::Kernel;
use crate::neighbors::{AutoSearch, CountRule, NeighborList, PeriodicBox};
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};

/// A rank's particles: the ones it owns and the ghosts its neighbours sent, together sorted by
/// global number (so that every support lists its neighbours in the order one process holding
/// all particles would: the same sums, bitwise), with the plan that refreshes the ghosts'
/// values. Fields on the owned particles are given and returned in the owned particles' order
/// (increasing global number).
#[derive(Clone, Debug)]
pub struct LocalSet<const D: usize, M> {
    set: ParticleSet<D, M>,
    ids: Vec<u64>,
    /// The local index of every owned particle, increasing.
    owned: Vec<usize>,
    /// Per rank: the owned particles it holds as ghosts (their positions among the owned).
    sends: Vec<Vec<u32>>,
    /// Per rank: the local index of every ghost that came from it, in its sending order.
    recv: Vec<Vec<u32>>,
    /// The ghost width of every rank.
    width: Vec<Real>,
    /// The builds [`stencils`] needed (1: the first width held every support).
    rounds: usize,
}

/// Particles after [`migrate`]: what a rank owns, with its fields.
#[derive(Clone, Debug)]
pub struct Owned<const D: usize, M> {
    /// Owned particles only (no ghosts yet).
    pub local: LocalSet<D, M>,
    /// The fields that travelled with them, in the order given, one value per owned particle.
    pub fields: Vec<Vec<Real>>,
}

impl<const D: usize, M: Kernel<D> + Pack> LocalSet<D, M>
where
    Const<D>: SpaceDim<D>,
{
    /// The particles this rank owns (no ghosts), given sorted by `ids` or not (they are sorted
    /// here). Fails on a length mismatch, a repeated number or a bad position.
    pub fn owned_only(positions: Vec<[Real; D]>, metrics: Vec<M>, ids: Vec<u64>, ranks: usize) -> Result<Self> {
        check_len("global numbers (one per particle)", positions.len(), ids.len())?;
        check_len("metrics (one per particle)", positions.len(), metrics.len())?;
        let mut order: Vec<usize> = (0..ids.len()).collect();
        order.sort_unstable_by_key(|&i| ids[i]);
        if let Some(w) = order.windows(2).find(|w| ids[w[0]] == ids[w[1]]) {
            return Err(Error::param("ids", format!("global number {} given twice", ids[w[0]])));
        }
        let ids: Vec<u64> = order.iter().map(|&i| ids[i]).collect();
        let positions: Vec<[Real; D]> = order.iter().map(|&i| positions[i]).collect();
        let metrics: Vec<M> = order.iter().map(|&i| metrics[i]).collect();
        let set = ParticleSet::new(positions, metrics).map_err(|e| e.globalized(&ids))?;
        let owned = (0..ids.len()).collect();
        Ok(LocalSet {
            set,
            ids,
            owned,
            sends: vec![Vec::new(); ranks],
            recv: vec![Vec::new(); ranks],
            width: vec![0.0; ranks],
            rounds: 0,
        })
    }

    /// All local particles (owned and ghosts, by global number) as one set.
    pub fn set(&self) -> &ParticleSet<D, M> {
        &self.set
    }
    /// The number of owned particles.
    pub fn owned(&self) -> usize {
        self.owned.len()
    }
    /// The index in [`LocalSet::set`] of every owned particle, increasing.
    pub fn owned_indices(&self) -> &[usize] {
        &self.owned
    }
    /// The global numbers of the owned particles, in their order.
    pub fn owned_ids(&self) -> Vec<u64> {
        self.owned.iter().map(|&i| self.ids[i]).collect()
    }
    /// The number of ghosts.
    pub fn ghosts(&self) -> usize {
        self.set.len() - self.owned.len()
    }
    /// The global number of every local particle.
    pub fn ids(&self) -> &[u64] {
        &self.ids
    }
    /// The ghost width of every rank (0 before [`LocalSet::with_ghosts`]).
    pub fn widths(&self) -> &[Real] {
        &self.width
    }
    /// How many builds [`stencils`] took (1 when its first width, from a sample of the
    /// supports, held every support; each later build is of the rows that reached past the
    /// ghosts only; 0 before it ran).
    pub fn rounds(&self) -> usize {
        self.rounds
    }
    /// The owned particles' positions, in their order.
    pub fn owned_positions(&self) -> Vec<[Real; D]> {
        self.owned.iter().map(|&i| self.set.positions()[i]).collect()
    }
    /// The owned particles' metrics, in their order.
    pub fn owned_metrics(&self) -> Vec<M> {
        self.owned.iter().map(|&i| self.set.metrics()[i]).collect()
    }

    /// The same owned particles with the ghosts of ghost width `width` (this rank's; every
    /// rank passes its own): rank `s` receives every particle within Euclidean distance
    /// `width_s` of its box ([`Decomposition::distance_to`], through periodic images). Any
    /// ghosts this set had are dropped first.
    pub fn with_ghosts<C: Comm>(&self, comm: &C, dec: &Decomposition<D>, width: Real) -> Result<Self> {
        comm.agree(if width.is_nan() || width < 0.0 {
            Err(Error::param("ghost width", format!("must be non-negative, got {width}")))
        } else {
            Ok(())
        })?;
        let width = comm.all_gather_real(width);
        let me = comm.rank();
        let (pos, met, own_ids) = (self.owned_positions(), self.owned_metrics(), self.owned_ids());
        let mut sends: Vec<Vec<u32>> = vec![Vec::new(); comm.size()];
        for (i, x) in pos.iter().enumerate() {
            for (s, send) in sends.iter_mut().enumerate() {
                if s != me && dec.distance_to(s, x) <= width[s] {
                    send.push(i as u32);
                }
            }
        }
        let packed: Vec<Vec<u64>> = sends.iter().map(|idx| pack_records(idx, &pos, &met, &own_ids, &[])).collect();
        let got = comm.exchange(packed);
        let (mut positions, mut metrics, mut ids) = (pos, met, own_ids);
        let n_own = ids.len();
        // Where every received record starts: the ghosts of rank s are records from[s]..from[s + 1].
        let mut from = vec![n_own];
        for words in &got {
            unpack_records(words, 0, &mut positions, &mut metrics, &mut ids, &mut [])?;
            from.push(ids.len());
        }
        // All sorted by global number; a number met twice is a particle sent by two ranks.
        let mut order: Vec<usize> = (0..ids.len()).collect();
        order.sort_unstable_by_key(|&i| ids[i]);
        let dup = order.windows(2).find(|w| ids[w[0]] == ids[w[1]]).map(|w| ids[w[0]]);
        comm.agree(match dup {
            Some(g) => Err(Error::param("ghosts", format!("particle {g} arrived twice (owned by two ranks?)"))),
            None => Ok(()),
        })?;
        let mut local_of = vec![0u32; ids.len()];
        for (l, &i) in order.iter().enumerate() {
            local_of[i] = l as u32;
        }
        let owned: Vec<usize> = (0..n_own).map(|i| local_of[i] as usize).collect();
        let recv: Vec<Vec<u32>> = (0..comm.size()).map(|s| local_of[from[s]..from[s + 1]].to_vec()).collect();
        let ids: Vec<u64> = order.iter().map(|&i| ids[i]).collect();
        let set = ParticleSet::new(
            order.iter().map(|&i| positions[i]).collect(),
            order.iter().map(|&i| metrics[i]).collect(),
        )
        .map_err(|e| e.globalized(&ids));
        let set = comm.agree(set)?;
        Ok(LocalSet { set, ids, owned, sends, recv, width, rounds: 0 })
    }

    /// Drops the ghosts that no row of `built` uses (the width bounds the supports' reach from
    /// above; the rows say what they reach) and renumbers the stencils' columns to match: the
    /// ghost layer a rank keeps, and refreshes at every apply, is the union of its supports.
    fn trimmed<C: Comm>(self, comm: &C, built: StencilSet) -> Result<(Self, StencilSet)> {
        let mut used = vec![false; self.set.len()];
        for &l in &self.owned {
            used[l] = true;
        }
        for s in &built.stencils {
            for &q in s.neighbors().indices() {
                used[q as usize] = true;
            }
        }
        // Tell every sender which of its ghosts are kept.
        let keep: Vec<Vec<u64>> =
            self.recv.iter().map(|r| r.iter().map(|&l| u64::from(used[l as usize])).collect()).collect();
        let kept_by = comm.exchange(keep);
        let sends: Vec<Vec<u32>> = self
            .sends
            .iter()
            .zip(&kept_by)
            .map(|(idx, k)| idx.iter().zip(k).filter(|(_, k)| **k == 1).map(|(i, _)| *i).collect())
            .collect();
        let mut map = vec![u32::MAX; self.set.len()];
        let mut next = 0u32;
        for (l, u) in used.iter().enumerate() {
            if *u {
                map[l] = next;
                next += 1;
            }
        }
        let keep_idx: Vec<usize> = (0..self.set.len()).filter(|&l| used[l]).collect();
        let set = ParticleSet::new(
            keep_idx.iter().map(|&l| self.set.positions()[l]).collect(),
            keep_idx.iter().map(|&l| self.set.metrics()[l]).collect(),
        )?;
        let recv = self
            .recv
            .iter()
            .map(|r| r.iter().filter(|&&l| used[l as usize]).map(|&l| map[l as usize]).collect())
            .collect();
        let trimmed = LocalSet {
            set,
            ids: keep_idx.iter().map(|&l| self.ids[l]).collect(),
            owned: self.owned.iter().map(|&l| map[l] as usize).collect(),
            sends,
            recv,
            width: self.width,
            rounds: self.rounds,
        };
        let st = built.renumbered(&map, next as usize)?;
        Ok((trimmed, st))
    }

    /// The values of a field on every local particle from its values on the owned ones: the
    /// owned values, then the ghosts' (one exchange with the neighbours).
    pub fn refresh<C: Comm>(&self, comm: &C, owned_values: &[Real]) -> Result<Vec<Real>> {
        self.refresh_blocks(comm, owned_values, 1)
    }

    /// [`LocalSet::refresh`] of `k` values per particle (`owned_values[k i .. k (i + 1)]` those
    /// of owned particle `i`; positions are `k = D`), in one exchange.
    pub fn refresh_blocks<C: Comm>(&self, comm: &C, owned_values: &[Real], k: usize) -> Result<Vec<Real>> {
        comm.agree(check_len("field values (k per owned particle)", self.owned.len() * k, owned_values.len()))?;
        let send: Vec<Vec<Real>> = self
            .sends
            .iter()
            .map(|idx| {
                idx.iter().flat_map(|&i| owned_values[i as usize * k..(i as usize + 1) * k].iter().copied()).collect()
            })
            .collect();
        let got = comm.exchange_reals(send);
        let mut all = vec![0.0; self.set.len() * k];
        for (i, &l) in self.owned.iter().enumerate() {
            all[l * k..(l + 1) * k].copy_from_slice(&owned_values[i * k..(i + 1) * k]);
        }
        for (s, v) in got.into_iter().enumerate() {
            if v.len() != self.recv[s].len() * k {
                return Err(Error::param(
                    "ghost exchange",
                    format!("rank {s} sent {} values, expected {}", v.len(), self.recv[s].len() * k),
                ));
            }
            for (&l, x) in self.recv[s].iter().zip(v.chunks(k)) {
                all[l as usize * k..(l as usize + 1) * k].copy_from_slice(x);
            }
        }
        Ok(all)
    }
}

/// Sends every particle to the rank whose box holds it, with its fields (`fields[j][i]` the
/// `j`-th field of the `i`-th particle given). Every rank passes its share (any share: all of the
/// particles on one rank, a file's lines split by rank, or last step's owned particles after
/// they moved) and gets back what it owns, sorted by global number.
pub fn migrate<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    dec: &Decomposition<D>,
    positions: &[[Real; D]],
    metrics: &[M],
    ids: &[u64],
    fields: &[&[Real]],
) -> Result<Owned<D, M>>
where
    Const<D>: SpaceDim<D>,
{
    let lens = check_len("metrics (one per particle)", positions.len(), metrics.len())
        .and_then(|_| check_len("global numbers (one per particle)", positions.len(), ids.len()))
        .and_then(|_| {
            fields.iter().try_for_each(|f| check_len("field values (one per particle)", positions.len(), f.len()))
        });
    comm.agree(lens)?;
    comm.agree(match comm.sum(&[fields.len() as u64]).first() {
        Some(&n) if n == (fields.len() * comm.size()) as u64 => Ok(()),
        _ => Err(Error::param("fields", "every rank must pass the same number of fields")),
    })?;
    let mut by_rank: Vec<Vec<u32>> = vec![Vec::new(); comm.size()];
    for (i, x) in positions.iter().enumerate() {
        by_rank[dec.owner(x)].push(i as u32);
    }
    let packed: Vec<Vec<u64>> = by_rank.iter().map(|idx| pack_records(idx, positions, metrics, ids, fields)).collect();
    let got = comm.exchange(packed);
    let (mut p, mut m, mut g) = (Vec::new(), Vec::new(), Vec::new());
    let mut f: Vec<Vec<Real>> = vec![Vec::new(); fields.len()];
    for words in &got {
        unpack_records(words, fields.len(), &mut p, &mut m, &mut g, &mut f)?;
    }
    // Sorted by global number, the fields with them.
    let mut order: Vec<usize> = (0..g.len()).collect();
    order.sort_unstable_by_key(|&i| g[i]);
    let fields = f.iter().map(|col| order.iter().map(|&i| col[i]).collect()).collect();
    let local = LocalSet::owned_only(p, m, g, comm.size());
    Ok(Owned { local: comm.agree(local)?, fields })
}

/// Records of `[id, position, metric, fields]`, as words.
pub(super) fn pack_records<const D: usize, M: Pack>(
    idx: &[u32],
    pos: &[[Real; D]],
    met: &[M],
    ids: &[u64],
    fields: &[&[Real]],
) -> Vec<u64> {
    let mut words = Vec::with_capacity(idx.len() * (1 + D + M::WORDS + fields.len()));
    let mut scratch = Vec::with_capacity(M::WORDS);
    for &i in idx {
        let i = i as usize;
        words.push(ids[i]);
        words.extend(pos[i].iter().map(|v| v.to_bits()));
        scratch.clear();
        met[i].pack(&mut scratch);
        words.extend(scratch.iter().map(|v| v.to_bits()));
        words.extend(fields.iter().map(|f| f[i].to_bits()));
    }
    words
}

/// Appends the records in `words`; returns how many there were.
pub(super) fn unpack_records<const D: usize, M: Pack>(
    words: &[u64],
    n_fields: usize,
    pos: &mut Vec<[Real; D]>,
    met: &mut Vec<M>,
    ids: &mut Vec<u64>,
    fields: &mut [Vec<Real>],
) -> Result<usize> {
    let len = 1 + D + M::WORDS + n_fields;
    if !words.len().is_multiple_of(len) {
        return Err(Error::param("records", format!("{} words are not records of {len}", words.len())));
    }
    let mut scratch = vec![0.0; M::WORDS];
    for r in words.chunks_exact(len) {
        ids.push(r[0]);
        pos.push(std::array::from_fn(|k| Real::from_bits(r[1 + k])));
        for (s, w) in scratch.iter_mut().zip(&r[1 + D..1 + D + M::WORDS]) {
            *s = Real::from_bits(*w);
        }
        met.push(M::unpack(&scratch));
        for (f, w) in fields.iter_mut().zip(&r[1 + D + M::WORDS..]) {
            f.push(Real::from_bits(*w));
        }
    }
    Ok(words.len() / len)
}

/// The Euclidean reach of particle `p`'s support: its radius in reference units times the
/// longest semi-axis of its metric, the radius of the smallest ball about `x_p` that holds
/// the support's ellipsoid.
fn reach<const D: usize, M: Kernel<D>>(metric: &M, radius: Real) -> Real
where
    Const<D>: SpaceDim<D>,
{
    radius * metric.extent()
}

/// Owned particles whose supports set a rank's first ghost width (supports by count).
const WIDTH_SAMPLE: usize = 2048;
/// The margin on the sample's largest reach.
const WIDTH_MARGIN: Real = 1.25;

/// Stencils of `ops` for a rank's owned particles, built on the owned particles and ghosts.
///
/// The ghost rule (in the metric): particle `p`'s support lies in the ellipsoid
/// `|G_p (x − x_p)| ≤ R_p`, inside the ball of radius `ρ_p = R_p · λ_max(T_p)` about `x_p`; a rank
/// whose ghosts reach `w ≥ max_p ρ_p` past its box holds every particle of every owned
/// support, and then builds the same rows as one process holding all particles. `R_p` is the
/// cut-off `r_c` in the radius rule, known before the search; with supports by count it is the
/// `k`-th neighbour's distance, found by the search itself: a sample of the owned particles
/// (2048) searched among the owned alone bounds their `R_p` from above (a subset's `k`-th nearest
/// is no nearer), `w` is 1.25 times their largest reach, and the final supports are checked
/// against `w`: a support computed on too few ghosts is never nearer than the true one, so one
/// that fits inside `w` (or touches no other rank's box) is the true one; where one does not,
/// `w` grows to 1.25 times its reach and only those rows are built again, on the wider ghosts.
/// The
/// width is each rank's own, so a rank of fine particles does not pay for another's coarse ones.
///
/// Returns the rank's particles with their ghosts and the stencils (rows: the owned particles
/// in their order; columns: all local particles). Errors name particles by their global
/// numbers; the diagnostics are by row. The fallback policy applies (its widened supports are
/// checked against the ghosts like the others).
pub fn stencils<C: Comm, const D: usize, M: Kernel<D> + Pack, W: Window, O: Operator<D>>(
    comm: &C,
    dcpse: &DcPse<W>,
    dec: &Decomposition<D>,
    owned: &LocalSet<D, M>,
    ops: &[O],
) -> Result<(LocalSet<D, M>, StencilSet)>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = dec.periodic();
    let n_own = owned.owned();
    let k = comm.agree(dcpse.support_count(ops))?;
    let own_set = ParticleSet::new(owned.owned_positions(), owned.owned_metrics())?;
    // The first width: the radius rule's reach, or the owned-only supports' (an upper bound).
    let first = match (dcpse.support, k) {
        // One rank holds every particle: no ghosts, nothing to check.
        _ if comm.size() == 1 => Ok(Real::INFINITY),
        (Support::Radius, _) | (_, None) => {
            let rc = dcpse.profile.cutoff();
            Ok(own_set.metrics().iter().map(|m| reach(m, rc)).fold(0.0, Real::max))
        }
        // A sample of the owned particles searched among the owned alone (a subset's k-th
        // nearest is no nearer), without periodic images (fewer candidates: no nearer either;
        // and a bound past half the period, which a thin box of anisotropic particles gives, is
        // no error of the true supports): their largest reach, with a margin, is the first
        // width; a support the sample missed that reaches farther is caught by the check below.
        (Support::Count { tie, .. }, Some(k)) if n_own > k => {
            let step = n_own.div_ceil(WIDTH_SAMPLE).max(1);
            let ids: Vec<usize> = (0..n_own).step_by(step).collect();
            let mets: Vec<M> = ids.iter().map(|&i| own_set.metrics()[i]).collect();
            AutoSearch::for_count(own_set.positions(), &mets, |i| own_set.positions()[ids[i]], k)
                .and_then(|search| {
                    NeighborList::by_count_subset(&search, &own_set, &ids, &mets, CountRule { k, tie }, None)
                })
                .map(|c| WIDTH_MARGIN * c.radius.iter().zip(&mets).map(|(&r, m)| reach(m, r)).fold(0.0, Real::max))
        }
        // Too few owned particles for one support: ghosts from the whole domain.
        _ => Ok(Real::INFINITY),
    };
    let mut width = comm.agree(first.map_err(|e| e.globalized(&owned.owned_ids())))?;
    let mut local = owned.with_ghosts(comm, dec, width)?;
    let built =
        dcpse.stencils_of(local.set(), local.owned_indices(), ops, periodic).map_err(|e| e.globalized(local.ids()));
    let mut built = comm.agree(built)?;
    let me = comm.rank();
    for round in 1..=ROUNDS {
        // Rows whose support may reach a particle this rank does not hold: farther than the
        // width, and into another rank's box.
        let rho = |i: usize| reach(&local.set().metrics()[local.owned[i]], built.diagnostics.radius[i]);
        let far: Vec<usize> = (0..n_own)
            .filter(|&i| {
                let (r, x) = (rho(i), &local.set().positions()[local.owned[i]]);
                r > width && (0..comm.size()).any(|s| s != me && dec.distance_to(s, x) < r)
            })
            .collect();
        if comm.sum(&[far.len() as u64])[0] == 0 {
            local.rounds = round;
            return local.trimmed(comm, built);
        }
        if round == ROUNDS {
            break;
        }
        // Wider ghosts where rows reach farther; only those rows are built again (the others
        // are already those of one process), and every column renumbered into the wider set.
        if let Some(r) = far.iter().map(|&i| rho(i)).reduce(Real::max) {
            width = WIDTH_MARGIN * r;
        }
        let wider = owned.with_ghosts(comm, dec, width)?;
        let sub = match far.is_empty() {
            true => Ok(None),
            false => {
                let targets: Vec<usize> = far.iter().map(|&i| wider.owned[i]).collect();
                dcpse.stencils_of(wider.set(), &targets, ops, periodic).map(Some).map_err(|e| e.globalized(wider.ids()))
            }
        };
        let sub = comm.agree(sub)?;
        let map = positions_in(local.ids(), wider.ids());
        let moved = built.renumbered(&map, wider.set.len())?;
        built = match sub {
            Some(sub) => moved.with_rows(&far, &sub)?,
            None => moved,
        };
        local = wider;
    }
    Err(Error::param("ghost width", format!("supports still reach past the ghosts after {ROUNDS} builds")))
}

/// Most builds of [`stencils`] (the first, then the rows that reached past the ghosts).
const ROUNDS: usize = 6;

/// The position in `all` (sorted) of every number of `some` (sorted, a subset of `all`).
fn positions_in(some: &[u64], all: &[u64]) -> Vec<u32> {
    let mut out = Vec::with_capacity(some.len());
    let mut j = 0;
    for &g in some {
        while all[j] != g {
            j += 1;
        }
        out.push(j as u32);
    }
    out
}

/// `Q u` on the owned particles of a distributed stencil: refreshes the ghosts' values of `u`
/// (one exchange), then the rank's rows.
pub fn apply<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    local: &LocalSet<D, M>,
    stencil: &Stencil,
    owned_values: &[Real],
) -> Result<Vec<Real>>
where
    Const<D>: SpaceDim<D>,
{
    let all = local.refresh(comm, owned_values)?;
    comm.agree(stencil.apply_vec(&all).map_err(|e| e.globalized(local.ids())))
}

/// A new decomposition balanced on the particles the ranks own now, and every owned particle
/// with its `fields` (one value per owned particle each) moved to its new owner: what a run does
/// after insertion and removal have left some ranks with more particles than others. The
/// decomposition is [`Decomposition::balanced`] on the owned positions (the same on every rank,
/// counts within one particle of the mean where positions are distinct); global numbers, metrics
/// and field values travel unchanged.
pub fn rebalance<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    owned: &LocalSet<D, M>,
    fields: &[&[Real]],
    periodic: Option<&PeriodicBox<D>>,
) -> Result<(Decomposition<D>, Owned<D, M>)>
where
    Const<D>: SpaceDim<D>,
{
    let (pos, met, ids) = (owned.owned_positions(), owned.owned_metrics(), owned.owned_ids());
    let dec = Decomposition::balanced(comm, &pos, periodic)?;
    let moved = migrate(comm, &dec, &pos, &met, &ids, fields)?;
    Ok((dec, moved))
}

/// The leading error term of every owned row of `stencils` for the field `u` (owned values):
/// [`estimate::leading_term`](crate::dcpse::estimate::leading_term) on the ranks. `stencils` are
/// those [`stencils`] built with [`Quality::Moments`](crate::dcpse::Quality::Moments) for the
/// owned particles of `owned` (rows in owned order); the `K`-th derivatives come from
/// distributed stencils of their own, so every number is bitwise that of one process.
pub fn leading_term<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    dec: &Decomposition<D>,
    owned: &LocalSet<D, M>,
    stencils: &StencilSet,
    u: &[Real],
) -> Result<Vec<Vec<Real>>>
where
    Const<D>: SpaceDim<D>,
{
    use crate::dcpse::estimate::{check_moments, combine, derivative_estimator};
    let rows = owned.owned();
    comm.agree(
        check_len("field values (one per owned particle)", rows, u.len())
            .and_then(|_| match stencils.stencils.first() {
                Some(s) => check_len("stencil rows (one per owned particle)", rows, s.rows()),
                None => Ok(()),
            })
            .and_then(|_| check_moments(stencils, rows)),
    )?;
    let d = comm.agree(derivative_estimator())?;
    combine(&stencils.diagnostics, rows, |ops| {
        let (local, st) = self::stencils(comm, &d, dec, owned, ops)?;
        st.stencils.iter().map(|s| apply(comm, &local, s, u)).collect()
    })
}

/// Gathers one value per owned particle onto rank 0, in global order: `Some(values)` there
/// (indexed by global number, `n` of them), `None` elsewhere. Fails where the numbers are not
/// `0..n`, each once.
pub fn gather<C: Comm>(comm: &C, ids: &[u64], values: &[Real], n: usize) -> Result<Option<Vec<Real>>> {
    comm.agree(check_len("values (one per owned particle)", ids.len(), values.len()))?;
    let mut send = vec![Vec::new(); comm.size()];
    send[0] = ids.iter().zip(values).flat_map(|(&i, v)| [i, v.to_bits()]).collect();
    let got = comm.exchange(send);
    let out = if comm.rank() == 0 {
        let mut out = vec![Real::NAN; n];
        let mut seen = vec![false; n];
        let mut bad = None;
        for w in got.iter().flat_map(|v| v.chunks_exact(2)) {
            let i = w[0] as usize;
            if i >= n || seen[i] {
                bad = Some(i);
                break;
            }
            seen[i] = true;
            out[i] = Real::from_bits(w[1]);
        }
        let missing = seen.iter().position(|s| !s);
        match (bad, missing) {
            (Some(i), _) => Err(Error::param("ids", format!("global number {i} repeated or not below {n}"))),
            (None, Some(i)) => Err(Error::param("ids", format!("no rank holds particle {i}"))),
            (None, None) => Ok(Some(out)),
        }
    } else {
        Ok(None)
    };
    comm.agree(out)
}

/// Gathers the ranks' particles onto rank 0 as one set in global order: every rank passes the
/// particles it owns (`set`: positions, metrics and fields, the same field names in the same
/// order on every rank) and their global numbers `ids` (`0..n` over the ranks, each once).
/// `Some(set)` on rank 0 (particle `i` is global number `i`; metrics travel as their [`Pack`]
/// words, so they arrive bitwise), `None` elsewhere.
pub fn gather_set<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    comm: &C,
    set: &ParticleSet<D, M>,
    ids: &[u64],
    n: usize,
) -> Result<Option<ParticleSet<D, M>>>
where
    Const<D>: SpaceDim<D>,
{
    let (p, m) = (set.positions(), set.metrics());
    let w = M::WORDS;
    let mut words = Vec::with_capacity(m.len() * w);
    for mm in m {
        mm.pack(&mut words);
    }
    let names: Vec<&str> = set.field_names().collect();
    let mut columns: Vec<Vec<Real>> = (0..D).map(|k| p.iter().map(|x| x[k]).collect()).collect();
    columns.extend((0..w).map(|j| (0..m.len()).map(|i| words[i * w + j]).collect()));
    for name in &names {
        columns.push(set.field(name)?.to_vec());
    }
    let mut gathered = Vec::with_capacity(columns.len());
    for col in &columns {
        gathered.push(gather(comm, ids, col, n)?);
    }
    let Some(g) = gathered.into_iter().collect::<Option<Vec<Vec<Real>>>>() else {
        return Ok(None);
    };
    let positions: Vec<[Real; D]> = (0..n).map(|i| std::array::from_fn(|k| g[k][i])).collect();
    let metrics: Vec<M> = (0..n).map(|i| M::unpack(&(0..w).map(|j| g[D + j][i]).collect::<Vec<_>>())).collect();
    let mut all = ParticleSet::new(positions, metrics)?;
    for (k, name) in names.iter().enumerate() {
        all.add_field(name, g[D + w + k].clone())?;
    }
    Ok(Some(all))
}
