//! [`Comm`] over MPI (rsmpi, the `mpi` feature).

use mpi::collective::SystemOperation;
use mpi::datatype::{Partition, PartitionMut};
use mpi::environment::Universe;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;

use super::comm::Comm;
use crate::error::{Error, Result};
use crate::space::Real;

/// The world communicator of an MPI run. Holds the MPI environment: MPI is finalized when it is
/// dropped, once per process.
pub struct MpiComm {
    world: SimpleCommunicator,
    rank: usize,
    size: usize,
    _universe: Universe,
}

impl MpiComm {
    /// Initializes MPI (single-threaded calls: only the thread that made it calls MPI; rayon's
    /// workers never do). Fails if MPI was initialized before in this process. Started without
    /// `mpirun`, it is a world of one rank.
    pub fn initialize() -> Result<Self> {
        let universe =
            mpi::initialize().ok_or_else(|| Error::Io("MPI was initialized already in this process".into()))?;
        let world = universe.world();
        let (rank, size) = (world.rank() as usize, world.size() as usize);
        Ok(MpiComm { world, rank, size, _universe: universe })
    }
}

impl std::fmt::Debug for MpiComm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MpiComm {{ rank: {}, size: {} }}", self.rank, self.size)
    }
}

/// Counts and displacements of a concatenation of buffers, as MPI counts.
fn layout(lens: impl Iterator<Item = usize>) -> (Vec<mpi::Count>, Vec<mpi::Count>) {
    let counts: Vec<mpi::Count> =
        lens.map(|l| mpi::Count::try_from(l).expect("a message of fewer than 2³¹ words")).collect();
    let mut displs = Vec::with_capacity(counts.len());
    let mut at: mpi::Count = 0;
    for &c in &counts {
        displs.push(at);
        at = at.checked_add(c).expect("fewer than 2³¹ words per exchange and rank");
    }
    (counts, displs)
}

impl Comm for MpiComm {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn exchange(&self, send: Vec<Vec<u64>>) -> Vec<Vec<u64>> {
        assert_eq!(send.len(), self.size, "one buffer per rank");
        let (scounts, sdispls) = layout(send.iter().map(Vec::len));
        let mut rcounts = vec![0 as mpi::Count; self.size];
        self.world.all_to_all_into(&scounts[..], &mut rcounts[..]);
        let (rcounts, rdispls) = layout(rcounts.iter().map(|&c| c as usize));
        let flat: Vec<u64> = send.concat();
        let total = rcounts.iter().map(|&c| c as usize).sum();
        let mut recv = vec![0u64; total];
        {
            let s = Partition::new(&flat[..], &scounts[..], &sdispls[..]);
            let mut r = PartitionMut::new(&mut recv[..], &rcounts[..], &rdispls[..]);
            self.world.all_to_all_varcount_into(&s, &mut r);
        }
        rcounts.iter().zip(&rdispls).map(|(&c, &d)| recv[d as usize..(d + c) as usize].to_vec()).collect()
    }
    fn sum(&self, x: &[u64]) -> Vec<u64> {
        let mut out = vec![0u64; x.len()];
        self.world.all_reduce_into(x, &mut out[..], SystemOperation::sum());
        out
    }
    fn max(&self, x: &[Real]) -> Vec<Real> {
        let mut out = vec![0.0; x.len()];
        self.world.all_reduce_into(x, &mut out[..], SystemOperation::max());
        out
    }
}
