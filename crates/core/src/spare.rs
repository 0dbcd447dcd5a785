//! Buffers kept from stencil sets no longer needed, for the next build to fill.
//!
//! A time stepper or an organizer rebuilds its stencils at every stage on particles that have
//! moved. A fresh build asks the allocator for its large arrays anew (the neighbour indices and
//! one weight array per operator: 60 and 120 MB at 10⁶ particles in 2D), and glibc maps every
//! array above 32 MB afresh and returns it to the system when it is freed, so every build
//! touches new pages: 0.075 page faults per particle at 10⁶. [`Spare::keep`] takes a stencil set
//! apart into its buffers, and [`DcPse::stencils_reusing`](crate::dcpse::DcPse::stencils_reusing)
//! fills them again (zeroed first, in parallel): the steady state of such a loop touches no new
//! memory (measured by `cargo run --release --example throughput`: 0.0667 → 0.0001 page faults
//! per particle and build at 90 000 particles). The built-in time-stepping models
//! ([`Burgers`](crate::evolve::Burgers), [`AdvectionDiffusion`](crate::evolve::AdvectionDiffusion))
//! hold a spare of their own.
//!
//! Not covered yet: the radius rule's search (`NeighborList::gather` allocates its list afresh;
//! its arrays still end in the spare, which keeps at most 32 buffers of a kind, the smallest
//! dropped first) and the distributed builds of [`crate::dist`].
//!
//! ```
//! use aniso_particles::prelude::*;
//! use aniso_particles::spare::Spare;
//!
//! let (points, _) = sample::distorted_grid::<2>(40, 0.0, 1.0, 0.3, 5)?;
//! let dcpse = DcPse::new(2)?;
//! let mut spare = Spare::new();
//! let mut set = ParticleSet::new(points, vec![Iso::new(1.0)?; 1600])?;
//! for step in 0..3 {
//!     let st = dcpse.stencils_reusing(&set, &[Derivative::laplacian()], None, &mut spare)?;
//!     // … apply the stencils, move the particles …
//!     spare.keep(st);
//!     let moved = set.positions().iter().map(|x| [x[0] + 1e-4 * step as f64, x[1]]).collect();
//!     set = ParticleSet::new(moved, vec![Iso::new(1.0)?; 1600])?;
//! }
//! assert!(spare.bytes() > 0);
//! # Ok::<(), aniso_particles::Error>(())
//! ```

use rayon::prelude::*;

use crate::dcpse::StencilSet;
use crate::neighbors::NeighborList;
use crate::space::Real;

/// Buffers kept for the next build: what [`Spare::keep`] took from stencil sets, until a build
/// takes them back or the spare is dropped or [cleared](Spare::clear).
///
/// A build draws, for each array it needs, the smallest kept buffer large enough (a fresh one
/// when there is none), so a loop that keeps every set it is done with reaches a steady state in
/// which it allocates nothing. Cloning a spare gives an empty one: the buffers are scratch, not
/// part of a value (a model that holds a spare stays cheap to clone, and two models compare equal
/// whatever their spares hold).
#[derive(Debug, Default)]
pub struct Spare {
    reals: Vec<Vec<Real>>,
    u32s: Vec<Vec<u32>>,
    usizes: Vec<Vec<usize>>,
}

impl Clone for Spare {
    fn clone(&self) -> Self {
        Spare::default()
    }
}

impl PartialEq for Spare {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// The position of the smallest buffer of `pool` with room for `cap` elements.
fn best<T>(pool: &[Vec<T>], cap: usize) -> Option<usize> {
    pool.iter().enumerate().filter(|(_, v)| v.capacity() >= cap).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i)
}

/// `len` zeros: in the smallest kept buffer that holds them, zeroed in parallel chunks (memory the
/// process has touched already), or in a fresh one zeroed by the allocator.
fn zeros<T: Copy + Default + Send + Sync>(pool: &mut Vec<Vec<T>>, len: usize) -> Vec<T> {
    match best(pool, len) {
        Some(i) => {
            let mut v = pool.swap_remove(i);
            v.truncate(len);
            v.par_chunks_mut(1 << 16).for_each(|c| c.fill(T::default()));
            v.resize(len, T::default());
            v
        }
        None => vec![T::default(); len],
    }
}

/// At most this many buffers of a kind are kept (the smallest go first): a caller that keeps
/// more than its builds take cannot make a spare grow without bound.
const MAX_KEPT: usize = 32;

/// Adds `v` to `pool` (nothing for a buffer without capacity), dropping the smallest buffer when
/// the pool is full.
fn keep<T>(pool: &mut Vec<Vec<T>>, v: Vec<T>) {
    if v.capacity() == 0 {
        return;
    }
    pool.push(v);
    if pool.len() > MAX_KEPT
        && let Some((i, _)) = pool.iter().enumerate().min_by_key(|(_, v)| v.capacity())
    {
        pool.swap_remove(i);
    }
}

/// An empty buffer with room for `cap` elements.
fn room<T>(pool: &mut Vec<Vec<T>>, cap: usize) -> Vec<T> {
    match best(pool, cap) {
        Some(i) => {
            let mut v = pool.swap_remove(i);
            v.clear();
            v
        }
        None => Vec::with_capacity(cap),
    }
}

impl Spare {
    /// An empty spare.
    pub fn new() -> Self {
        Spare::default()
    }

    /// Keeps the buffers of `st`: its weights and diagonals, its neighbour list when no other
    /// stencil set shares it, and the per-particle arrays of its diagnostics.
    pub fn keep(&mut self, st: StencilSet) {
        let StencilSet { stencils, diagnostics } = st;
        let mut lists = Vec::with_capacity(stencils.len());
        for s in stencils {
            let (list, weights, diag) = s.into_parts();
            self.keep_reals(weights);
            if let Some(d) = diag {
                self.keep_reals(d);
            }
            lists.push(list);
        }
        // The stencils of a set share one list: the last reference is the one that unwraps.
        for list in lists {
            self.keep_list(list);
        }
        keep(&mut self.u32s, diagnostics.support);
        self.keep_reals(diagnostics.condition);
        self.keep_reals(diagnostics.radius);
        for m in diagnostics.moments {
            self.keep_reals(m);
        }
    }

    /// Heap bytes held.
    pub fn bytes(&self) -> usize {
        self.reals.iter().map(|v| v.capacity() * size_of::<Real>()).sum::<usize>()
            + self.u32s.iter().map(|v| v.capacity() * size_of::<u32>()).sum::<usize>()
            + self.usizes.iter().map(|v| v.capacity() * size_of::<usize>()).sum::<usize>()
    }

    /// Frees every buffer held.
    pub fn clear(&mut self) {
        *self = Spare::default();
    }

    /// `len` zeros.
    pub(crate) fn reals(&mut self, len: usize) -> Vec<Real> {
        zeros(&mut self.reals, len)
    }

    /// `len` zeros.
    pub(crate) fn u32s(&mut self, len: usize) -> Vec<u32> {
        zeros(&mut self.u32s, len)
    }

    /// An empty buffer with room for `cap` numbers.
    pub(crate) fn real_room(&mut self, cap: usize) -> Vec<Real> {
        room(&mut self.reals, cap)
    }

    /// An empty buffer with room for `cap` indices.
    pub(crate) fn u32_room(&mut self, cap: usize) -> Vec<u32> {
        room(&mut self.u32s, cap)
    }

    /// Keeps one buffer of numbers.
    pub(crate) fn keep_reals(&mut self, v: Vec<Real>) {
        keep(&mut self.reals, v);
    }

    /// Keeps the arrays of `list` when nothing else refers to it.
    pub(crate) fn keep_list(&mut self, list: std::sync::Arc<NeighborList>) {
        if let Ok(l) = std::sync::Arc::try_unwrap(list) {
            let (offsets, indices) = l.into_parts();
            keep(&mut self.usizes, offsets);
            keep(&mut self.u32s, indices);
        }
    }

    /// An empty buffer with room for `cap` offsets.
    pub(crate) fn usize_room(&mut self, cap: usize) -> Vec<usize> {
        room(&mut self.usizes, cap)
    }
}
