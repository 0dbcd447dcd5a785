//! Where a command runs: one process, `K` ranks as threads of this process (`--ranks K`), or the
//! ranks of an MPI run (`mpirun -n K` with the `mpi` build). The distributed stages are the
//! library's ([`aniso_particles::dist`]); this module runs `derive`'s build on them and brings
//! the results back in the particles' input order, so that every output is the one a single
//! process writes (bitwise: the same supports, the same sums).

use std::time::Instant;

use aniso_particles::dcpse::Diagnostics;
use aniso_particles::dist::{self, Comm, Decomposition, LocalSet, Pack};
use aniso_particles::prelude::*;

use crate::derive::median;

/// Where a command runs.
pub enum Ranks {
    /// One process.
    One,
    /// `K` ranks as threads of this process.
    Threads(usize),
    /// The ranks of an MPI run.
    #[cfg(feature = "mpi")]
    Mpi(dist::MpiComm),
}

impl Ranks {
    /// Number of ranks.
    pub fn size(&self) -> usize {
        match self {
            Ranks::One => 1,
            Ranks::Threads(k) => *k,
            #[cfg(feature = "mpi")]
            Ranks::Mpi(c) => c.size(),
        }
    }
    /// This process's rank (0 but in an MPI run).
    pub fn rank(&self) -> usize {
        match self {
            #[cfg(feature = "mpi")]
            Ranks::Mpi(c) => c.rank(),
            _ => 0,
        }
    }
    /// Whether this process writes the gathered outputs (the CSV, the report): every process
    /// but the MPI ranks other than 0.
    pub fn writes(&self) -> bool {
        self.rank() == 0
    }
    /// In an MPI run, every rank sees a failure of any (so that outputs are committed by all
    /// or by none); elsewhere `r` itself.
    pub fn agree(&self, r: Result<(), String>) -> Result<(), String> {
        match self {
            #[cfg(feature = "mpi")]
            Ranks::Mpi(c) => c.agree(r.map_err(Error::Io)).map_err(|e| e.to_string()),
            _ => r,
        }
    }
}

/// Marks a message of a distributed stage that this rank's own particles caused: printed by
/// this rank, whatever its number.
const OWN: char = '\u{1}';
/// Marks a message of a distributed stage that another rank's particles caused (that rank
/// prints it): not printed here.
const ELSEWHERE: char = '\u{2}';

/// The message of an error of a distributed stage, described by `describe` where it is this
/// rank's own, and marked for [`printed`].
pub fn tagged(e: Error, describe: impl FnOnce(Error) -> String) -> String {
    match e {
        Error::OnRank { rank, message } => format!("{ELSEWHERE}rank {rank}: {message}"),
        e => format!("{OWN}{}", describe(e)),
    }
}

/// What a rank prints of a failure `msg`: its own errors of distributed stages, and rank 0 the
/// errors every rank met alike (reading, checking the arguments); nothing for an error that
/// another rank prints.
pub fn printed(msg: &str, rank: usize) -> Option<&str> {
    if let Some(m) = msg.strip_prefix(OWN) {
        Some(m)
    } else if msg.starts_with(ELSEWHERE) {
        None
    } else {
        (rank == 0).then_some(msg)
    }
}

/// One rank's owned particles and their outputs, for its `.vtp` piece.
pub struct Piece<const D: usize, M> {
    /// The owned particles (positions, metrics, and the field and derivative columns).
    pub set: ParticleSet<D, M>,
    /// Their support sizes.
    pub support: Vec<u32>,
}

/// What a distributed build brings back: on the writing process, every column and the
/// diagnostics in input order; on every rank its piece; the phase times and the ghost counts.
pub struct Gathered<const D: usize, M> {
    /// One column per operator, in input order (on the writing process only).
    pub columns: Option<Vec<Vec<f64>>>,
    /// The diagnostics in input order, as a single process has them (no moments).
    pub diagnostics: Option<Diagnostics>,
    /// Estimated errors, one column per operator (on the writing rank, when asked).
    pub estimates: Option<Vec<Vec<f64>>>,
    /// Per operator, the median estimated error over every particle's support (as `estimates`).
    pub near_median: Option<Vec<Vec<f64>>>,
    /// Per operator, every particle's rounding level ([`crate::derive::rounding_level`], as
    /// `estimates`).
    pub rounding: Option<Vec<Vec<f64>>>,
    /// Seconds estimating errors.
    pub t_estimate: f64,
    /// This process's pieces (one per rank with `--ranks`, its own under MPI).
    pub pieces: Vec<Piece<D, M>>,
    /// Seconds: decomposition and migration, stencils (search and build), apply (with the ghost
    /// refresh), gather.
    pub t_distribute: f64,
    /// Supports and stencils.
    pub t_stencil: f64,
    /// Ghost refresh and apply.
    pub t_apply: f64,
    /// Gathering onto rank 0.
    pub t_gather: f64,
    /// Owned particles of the least and the most loaded rank.
    pub owned: (usize, usize),
    /// Ghosts summed over the ranks.
    pub ghosts: usize,
}

/// What `derive` builds: `ops` of `dcpse` on `set` (every rank holds it; each keeps every `K`-th
/// particle as its share, the decomposition sends them where they belong) with the field `u`
/// (named `field`; the operators' columns named `names`).
pub struct Job<'a, const D: usize, M> {
    /// The method.
    pub dcpse: &'a DcPse,
    /// Every particle.
    pub set: &'a ParticleSet<D, M>,
    /// The operators.
    pub ops: &'a [Derivative<D>],
    /// The field.
    pub u: &'a [f64],
    /// The operators' column names.
    pub names: &'a [String],
    /// The field's name.
    pub field: &'a str,
    /// Also estimate every row's error (METHOD §9; the stencils carry their moments).
    pub estimate: bool,
}

/// Runs `job` on `ranks`.
pub fn build<const D: usize, M: Kernel<D> + Pack>(ranks: &Ranks, job: &Job<'_, D, M>) -> Result<Gathered<D, M>>
where
    Const<D>: SpaceDim<D>,
{
    match ranks {
        Ranks::One => build_on(&dist::Solo, job),
        Ranks::Threads(k) => {
            let mut out = dist::threads(*k, |c| build_on(c, job));
            // A failure: the error of the rank that met it (the others have its message only).
            if let Some(i) = out.iter().position(|r| matches!(r, Err(e) if !matches!(e, Error::OnRank { .. }))) {
                return Err(out.swap_remove(i).err().expect("an error"));
            }
            let pieces: Vec<Piece<D, M>> =
                out.iter_mut().filter_map(|r| r.as_mut().ok()).flat_map(|g| g.pieces.drain(..)).collect();
            let mut first = out.swap_remove(0)?;
            first.pieces = pieces;
            Ok(first)
        }
        #[cfg(feature = "mpi")]
        Ranks::Mpi(c) => build_on(c, job),
    }
}

fn build_on<C: Comm, const D: usize, M: Kernel<D> + Pack>(c: &C, job: &Job<'_, D, M>) -> Result<Gathered<D, M>>
where
    Const<D>: SpaceDim<D>,
{
    let Job { dcpse, set, ops, u, names, field, estimate } = *job;
    let n = set.len();
    let t = Instant::now();
    let share: Vec<usize> = (c.rank()..n).step_by(c.size()).collect();
    let pos: Vec<[f64; D]> = share.iter().map(|&i| set.positions()[i]).collect();
    let met: Vec<M> = share.iter().map(|&i| set.metrics()[i]).collect();
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let uu: Vec<f64> = share.iter().map(|&i| u[i]).collect();
    let dec = Decomposition::balanced(c, &pos, None)?;
    let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&uu])?;
    let t_distribute = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (local, st) = dist::stencils(c, dcpse, &dec, &owned.local, ops)?;
    let t_stencil = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let values: Vec<Vec<f64>> =
        st.stencils.iter().map(|s| dist::apply(c, &local, s, &owned.fields[0])).collect::<Result<_>>()?;
    let t_apply = t.elapsed().as_secs_f64();

    // Estimated errors, and their median over every owned row's support (ghosts refreshed):
    // what one process computes from its stencils, for the suspects.
    let t = Instant::now();
    let mut est_owned = Vec::new();
    let mut near_owned = Vec::new();
    let mut rounding_owned = Vec::new();
    if estimate {
        est_owned = dist::leading_term(c, &dec, &owned.local, &st, &owned.fields[0])?;
        // |u| at every local particle, ghosts included: the rounding levels of the owned rows.
        let abs_u: Vec<f64> = owned.fields[0].iter().map(|v| v.abs()).collect();
        let abs_u = local.refresh(c, &abs_u)?;
        for s in &st.stencils {
            rounding_owned.push(crate::derive::rounding_level(s, &abs_u, owned.fields[0].len()));
        }
        for (e, s) in est_owned.iter().zip(&st.stencils) {
            let abs: Vec<f64> = e.iter().map(|v| v.abs()).collect();
            let all = local.refresh(c, &abs)?;
            let list = s.neighbors();
            let mut near = Vec::new();
            near_owned.push(
                (0..abs.len())
                    .map(|i| {
                        near.clear();
                        near.extend(list.row(i).iter().map(|&q| all[q as usize]));
                        median(&near)
                    })
                    .collect::<Vec<f64>>(),
            );
        }
    }
    let t_estimate = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let own = local.owned_ids();
    let gather = |v: &[f64]| dist::gather(c, &own, v, n);
    let gather_all = |vs: &[Vec<f64>]| -> Result<Option<Vec<Vec<f64>>>> {
        let got: Vec<Option<Vec<f64>>> = vs.iter().map(|v| gather(v)).collect::<Result<_>>()?;
        Ok(if estimate { got.into_iter().collect() } else { None })
    };
    let estimates = gather_all(&est_owned)?;
    let near_median = gather_all(&near_owned)?;
    let rounding = gather_all(&rounding_owned)?;
    let columns: Vec<Option<Vec<f64>>> = values.iter().map(|v| gather(v)).collect::<Result<_>>()?;
    let d = &st.diagnostics;
    let f64s = |v: &[u32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    let support = gather(&f64s(&d.support))?;
    let condition = gather(&d.condition)?;
    let radius = gather(&d.radius)?;
    // Widened and lowered rows as per-particle columns (1 and 0 where nothing was done).
    let mut widened = vec![1.0; own.len()];
    for &(i, f) in &d.widened {
        widened[i] = f;
    }
    let mut lowered = vec![0.0; own.len()];
    for &(i, o) in &d.lowered {
        lowered[i] = o as f64;
    }
    let widened = gather(&widened)?;
    let lowered = gather(&lowered)?;
    let t_gather = t.elapsed().as_secs_f64();
    let counts = c.sum(&[local.ghosts() as u64]);
    let most = c.max(&[own.len() as f64, -(own.len() as f64)]);

    let diagnostics = match (support, condition, radius, widened, lowered) {
        (Some(s), Some(cond), Some(r), Some(w), Some(l)) => Some(Diagnostics {
            support: s.iter().map(|&x| x as u32).collect(),
            condition: cond,
            moments: vec![Vec::new(); ops.len()],
            moment_degree: d.moment_degree.clone(),
            radius: r,
            basis_sizes: d.basis_sizes.clone(),
            widened: w.iter().enumerate().filter(|(_, f)| **f > 1.0).map(|(p, f)| (p, *f)).collect(),
            lowered: l.iter().enumerate().filter(|(_, o)| **o > 0.0).map(|(p, o)| (p, *o as usize)).collect(),
        }),
        _ => None,
    };
    let piece = piece(&local, field, &owned.fields[0], names, &values, &d.support)?;
    Ok(Gathered {
        columns: columns.into_iter().collect(),
        diagnostics,
        estimates,
        near_median,
        rounding,
        t_estimate,
        pieces: vec![piece],
        t_distribute,
        t_stencil,
        t_apply,
        t_gather,
        owned: ((-most[1]) as usize, most[0] as usize),
        ghosts: counts[0] as usize,
    })
}

/// A rank's owned particles with the field and the derivatives, for its `.vtp` piece.
fn piece<const D: usize, M: Kernel<D> + Pack>(
    local: &LocalSet<D, M>,
    field: &str,
    u: &[f64],
    names: &[String],
    values: &[Vec<f64>],
    support: &[u32],
) -> Result<Piece<D, M>>
where
    Const<D>: SpaceDim<D>,
{
    let mut set = ParticleSet::new(local.owned_positions(), local.owned_metrics())?;
    set.add_field(field, u.to_vec())?;
    for (name, v) in names.iter().zip(values) {
        set.add_field(name, v.clone())?;
    }
    Ok(Piece { set, support: support.to_vec() })
}
