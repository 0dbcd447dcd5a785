//! The transport of a distributed run: the few collectives the distributed stages need, behind
//! one trait, so that the stages are written once and run on MPI ([`MpiComm`](super::MpiComm),
//! feature `mpi`), on threads of one process ([`threads`], for tests and for trying a
//! decomposition without MPI) and on one process ([`Solo`]).
//!
//! Every collective is called by every rank in the same order (the stages decide from global
//! numbers only, so they agree on the sequence); payloads are `u64` words, `f64` values travel
//! as their bits, so that what arrives is bitwise what was sent.

use std::sync::{Arc, Barrier, Mutex};

use crate::error::{Error, Result};
use crate::space::Real;

/// The collectives of a distributed run. Implementations: [`Solo`], [`Threads`], and with the
/// `mpi` feature `MpiComm`.
pub trait Comm {
    /// This rank, `0 ≤ rank < size`.
    fn rank(&self) -> usize;
    /// Number of ranks.
    fn size(&self) -> usize;
    /// Personalised all-to-all: `send[s]` goes to rank `s` (one buffer per rank, empty ones
    /// included); returns, by source rank, what every rank sent to this one.
    fn exchange(&self, send: Vec<Vec<u64>>) -> Vec<Vec<u64>>;
    /// Element-wise sum over the ranks (every rank passes the same length).
    fn sum(&self, x: &[u64]) -> Vec<u64>;
    /// Element-wise maximum over the ranks (every rank passes the same length).
    fn max(&self, x: &[Real]) -> Vec<Real>;

    /// [`Comm::exchange`] of `f64` values (sent as their bits: exact).
    fn exchange_reals(&self, send: Vec<Vec<Real>>) -> Vec<Vec<Real>> {
        let words = send.into_iter().map(|v| v.into_iter().map(Real::to_bits).collect()).collect();
        self.exchange(words).into_iter().map(|v| v.into_iter().map(Real::from_bits).collect()).collect()
    }
    /// Every rank's `x`, by rank.
    fn all_gather(&self, x: &[u64]) -> Vec<Vec<u64>> {
        self.exchange(vec![x.to_vec(); self.size()])
    }
    /// One number from every rank, by rank.
    fn all_gather_real(&self, x: Real) -> Vec<Real> {
        self.all_gather(&[x.to_bits()]).into_iter().map(|v| Real::from_bits(v[0])).collect()
    }
    /// Element-wise minimum over the ranks.
    fn min(&self, x: &[Real]) -> Vec<Real> {
        let neg: Vec<Real> = x.iter().map(|v| -v).collect();
        self.max(&neg).into_iter().map(|v| -v).collect()
    }
    /// Makes every rank see a failure of any rank: returns `r` where every rank succeeded; else
    /// the failing ranks keep their own error and the others get [`Error::OnRank`] with the
    /// lowest failing rank's message. Called after every local stage that can fail, so that no
    /// rank waits in a collective that a failed rank never reaches.
    fn agree<T>(&self, r: Result<T>) -> Result<T> {
        let mine: Vec<u64> = match &r {
            Ok(_) => Vec::new(),
            Err(e) => e.to_string().into_bytes().into_iter().map(u64::from).collect(),
        };
        let failed = self.sum(&[u64::from(r.is_err())])[0];
        if failed == 0 {
            return r;
        }
        let all = self.all_gather(&mine);
        match r {
            Err(e) => Err(e),
            Ok(_) => {
                let (rank, msg) = all.iter().enumerate().find(|(_, m)| !m.is_empty()).expect("a rank failed");
                let bytes: Vec<u8> = msg.iter().map(|&b| b as u8).collect();
                Err(Error::OnRank { rank, message: String::from_utf8_lossy(&bytes).into_owned() })
            }
        }
    }
}

/// One process, one rank: every collective is the identity.
#[derive(Clone, Copy, Debug, Default)]
pub struct Solo;

impl Comm for Solo {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn exchange(&self, send: Vec<Vec<u64>>) -> Vec<Vec<u64>> {
        send
    }
    fn sum(&self, x: &[u64]) -> Vec<u64> {
        x.to_vec()
    }
    fn max(&self, x: &[Real]) -> Vec<Real> {
        x.to_vec()
    }
}

/// One rank of [`threads`]: ranks are threads of one process that meet at a barrier.
#[derive(Clone, Debug)]
pub struct Threads {
    rank: usize,
    size: usize,
    shared: Arc<Shared>,
}

#[derive(Debug)]
struct Shared {
    barrier: Barrier,
    /// `size × size` mailboxes, `[from * size + to]`.
    mail: Mutex<Vec<Vec<u64>>>,
    words: Mutex<Vec<Vec<u64>>>,
    reals: Mutex<Vec<Vec<Real>>>,
}

/// Runs `f` on `size` ranks, each a thread of this process with its [`Threads`] communicator,
/// and returns every rank's result, by rank. The distributed stages run unchanged; rayon's
/// pool is shared by the ranks. A rank that panics leaves the others waiting: the stages report
/// failures through [`Comm::agree`] instead.
pub fn threads<R: Send>(size: usize, f: impl Fn(&Threads) -> R + Sync) -> Vec<R> {
    assert!(size > 0, "at least one rank");
    let shared = Arc::new(Shared {
        barrier: Barrier::new(size),
        mail: Mutex::new(vec![Vec::new(); size * size]),
        words: Mutex::new(vec![Vec::new(); size]),
        reals: Mutex::new(vec![Vec::new(); size]),
    });
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..size)
            .map(|rank| {
                let comm = Threads { rank, size, shared: Arc::clone(&shared) };
                let f = &f;
                s.spawn(move || f(&comm))
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("a rank panicked")).collect()
    })
}

impl Comm for Threads {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn exchange(&self, send: Vec<Vec<u64>>) -> Vec<Vec<u64>> {
        assert_eq!(send.len(), self.size, "one buffer per rank");
        {
            let mut mail = self.shared.mail.lock().expect("mailboxes");
            for (to, buf) in send.into_iter().enumerate() {
                mail[self.rank * self.size + to] = buf;
            }
        }
        self.shared.barrier.wait();
        let got = {
            let mut mail = self.shared.mail.lock().expect("mailboxes");
            (0..self.size).map(|from| std::mem::take(&mut mail[from * self.size + self.rank])).collect()
        };
        self.shared.barrier.wait();
        got
    }
    fn sum(&self, x: &[u64]) -> Vec<u64> {
        self.reduce(&self.shared.words, x, |a, b| a + b)
    }
    fn max(&self, x: &[Real]) -> Vec<Real> {
        self.reduce(&self.shared.reals, x, Real::max)
    }
}

impl Threads {
    /// Element-wise `op` over every rank's `x`, in rank order.
    fn reduce<T: Copy>(&self, slots: &Mutex<Vec<Vec<T>>>, x: &[T], op: impl Fn(T, T) -> T) -> Vec<T> {
        slots.lock().expect("reduction")[self.rank] = x.to_vec();
        self.shared.barrier.wait();
        let out = {
            let all = slots.lock().expect("reduction");
            (0..x.len()).map(|i| all.iter().skip(1).fold(all[0][i], |a, v| op(a, v[i]))).collect()
        };
        self.shared.barrier.wait();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_exchange_and_reduce() {
        let out = threads(3, |c| {
            let send: Vec<Vec<u64>> = (0..c.size()).map(|to| vec![(10 * c.rank() + to) as u64]).collect();
            let got = c.exchange(send);
            let s = c.sum(&[c.rank() as u64, 1]);
            let m = c.max(&[c.rank() as f64, -(c.rank() as f64)]);
            (got, s, m)
        });
        for (rank, (got, s, m)) in out.into_iter().enumerate() {
            let expect: Vec<Vec<u64>> = (0..3).map(|from| vec![(10 * from + rank) as u64]).collect();
            assert_eq!(got, expect);
            assert_eq!(s, vec![3, 3]);
            assert_eq!(m, vec![2.0, 0.0]);
        }
    }

    #[test]
    fn agree_stops_every_rank() {
        let out = threads(3, |c| {
            let r: Result<()> = if c.rank() == 1 { Err(Error::param("x", "bad on rank 1")) } else { Ok(()) };
            c.agree(r)
        });
        assert!(matches!(&out[1], Err(Error::InvalidParameter { .. })));
        for r in [&out[0], &out[2]] {
            match r {
                Err(Error::OnRank { rank: 1, message }) => assert!(message.contains("bad on rank 1")),
                other => panic!("expected the error of rank 1, got {other:?}"),
            }
        }
    }
}
