//! # Past one machine: distributed particle sets
//!
//! Every rank runs the same program on its share of the particles (SPMD). The stages:
//!
//! 1. [`Decomposition::balanced`]: one box per rank by recursive coordinate bisection, balanced
//!    by particle count, found with global counts only (no rank gathers the particles).
//! 2. [`migrate`]: every particle, with its fields, goes to the rank whose box holds it; a rank
//!    owns its particles sorted by global number. The same call moves particles that crossed a
//!    face after a step, and re-balances after a new decomposition.
//! 3. [`LocalSet::with_ghosts`]: a rank receives the particles of other ranks within its ghost
//!    width of its box (Euclidean distance, through periodic images).
//! 4. [`stencils`]: the rows of the owned particles, on owned particles plus ghosts. **The ghost
//!    rule is set in the metric**: a support is the ellipsoid `|G_p (x − x_p)| ≤ R_p` (METHOD §3,
//!    §8), whose farthest point is `ρ_p = R_p λ_max(T_p)` from `x_p` (`λ_max` the longest
//!    semi-axis, [`Kernel::extent`](crate::metric::Kernel::extent)); a rank's width is
//!    the largest `ρ_p` of its owned particles, so anisotropic supports get ghosts as far as
//!    their long axes reach, and no farther along their short ones than that bound. With
//!    supports by count `R_p` is found by the search itself: a search among the owned particles
//!    alone bounds it from above, and the final supports are checked against the width.
//!    The rows equal those of one process holding every particle (the same supports, the same
//!    moment systems: to rounding in the order of the sums).
//! 5. [`apply`]: ghost values refreshed by one neighbour exchange ([`LocalSet::refresh`]), then
//!    the rank's rows; [`gather`] collects a field on rank 0 in global order for output.
//! 6. [`DistPairEnergy`]: the pair energy of self-organization (METHOD §6.2) as an objective
//!    over the owned positions, ghost positions refreshed at every evaluation, so that any
//!    minimizer of [`optim`](crate::optim) relaxes a distributed set with the steps of one
//!    process (to rounding). Its ghost rule is in the metric too: a pair is in the list when
//!    either particle's metric puts the other within the list's reach `ρ = r* (1 + skin)`, so
//!    the width is `ρ` times the longest semi-axis of any particle ([`pair_ghost_width`]).
//!    [`relax`] is the organizer's relaxation stage on the ranks.
//! 7. [`organize`]: the whole of self-organization on the ranks (the monitor on a ghost layer of
//!    the old set, removal and insertion decided consistently at the faces, the relaxation,
//!    migration after it, termination on global sums); see its module docs for the ghost rules.
//! 8. [`burgers`]: Burgers time stepping on the ranks (the Laplacian rebuilt at every stage,
//!    the step the smallest over the ranks, migration after every step, self-organization by a
//!    [`DistReorganizer`] on its schedule, the decomposition re-balanced after it where the
//!    shares have drifted apart).
//!
//! Transport is the [`Comm`] trait: [`Solo`] (one process), [`threads`] (ranks as threads of one
//! process: what the library's own tests run on), and with the `mpi` feature `MpiComm`
//! (rsmpi over the system's MPI). A failure on one rank reaches every rank at the same step
//! ([`Comm::agree`]), as [`Error::OnRank`](crate::Error::OnRank) on the others, so that no rank
//! is left waiting. The single-process code paths carry no MPI type.

mod comm;
mod decomposition;
mod energy;
mod evolve;
mod local;
#[cfg(feature = "mpi")]
mod mpi;
mod organize;

pub use comm::{Comm, Solo, Threads, threads};
pub use decomposition::Decomposition;
pub use energy::{DistPairEnergy, pair_ghost_width, relax};
pub use evolve::{DistEvolved, DistReorganizer, REBALANCE_ABOVE, burgers};
pub use local::{LocalSet, Owned, apply, gather, gather_set, leading_term, migrate, rebalance, stencils};
#[cfg(feature = "mpi")]
pub use mpi::MpiComm;
pub use organize::{DistOrganized, organize};

use crate::space::Real;

/// A metric as a fixed number of reals, so that it can travel to another rank and come back
/// bitwise the same.
pub trait Pack: Sized {
    /// The number of reals.
    const WORDS: usize;
    /// Appends the metric's reals to `out`.
    fn pack(&self, out: &mut Vec<Real>);
    /// The metric from its reals (`WORDS` of them, as [`Pack::pack`] wrote them).
    fn unpack(words: &[Real]) -> Self;
}
