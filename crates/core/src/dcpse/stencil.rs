//! Stencils: the *result* of an approximation, precomputed sparse weights sharing one
//! [`NeighborList`] (CSR) plus a diagonal, and their application as a parallel, deterministic
//! sparse matrix–vector product.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use crate::error::{Error, Result, check_len};
use crate::neighbors::{NeighborList, SupportStats};
use crate::space::Real;
use crate::spare::Spare;

const APPLY_CHUNK: usize = 1024;

/// Precomputed weights of one operator: `(Q u)_p = d_p u_p + Σ_{q ∈ N(p)} K_pq u_q`.
///
/// Within one set the stencil is square and has a diagonal; across two sets (interpolation from
/// a source set to a target set) it is rectangular and has none.
#[derive(Clone, Debug)]
pub struct Stencil {
    name: String,
    list: Arc<NeighborList>,
    weights: Vec<Real>,
    diag: Option<Vec<Real>>,
    /// The particle of every row when the rows are some of the set's particles (the diagonal of
    /// row `i` multiplies `u[rows_of[i]]`); `None`: row `p` is particle `p`.
    rows_of: Option<Arc<[u32]>>,
}

impl Stencil {
    pub(crate) fn new(name: String, list: Arc<NeighborList>, weights: Vec<Real>, diag: Option<Vec<Real>>) -> Self {
        debug_assert_eq!(weights.len(), list.nnz());
        Stencil { name, list, weights, diag, rows_of: None }
    }
    /// The list, the weights and the diagonal, for [`Spare::keep`](crate::spare::Spare::keep).
    pub(crate) fn into_parts(self) -> (Arc<NeighborList>, Vec<Real>, Option<Vec<Real>>) {
        (self.list, self.weights, self.diag)
    }
    pub(crate) fn set_rows_of(&mut self, rows_of: Arc<[u32]>) {
        debug_assert_eq!(rows_of.len(), self.rows());
        self.rows_of = Some(rows_of);
    }
    /// The particle of every row, when the stencil was built for some particles of a set only
    /// ([`DcPse::stencils_of`](super::DcPse::stencils_of)); `None` when row `p` is particle `p`.
    pub fn rows_of(&self) -> Option<&[u32]> {
        self.rows_of.as_deref()
    }
    /// The operator's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The shared neighbour list.
    pub fn neighbors(&self) -> &Arc<NeighborList> {
        &self.list
    }
    /// The off-diagonal weights, aligned with the neighbour list's indices.
    pub fn weights(&self) -> &[Real] {
        &self.weights
    }
    /// The diagonal (square stencils only).
    pub fn diagonal(&self) -> Option<&[Real]> {
        self.diag.as_deref()
    }
    /// Number of rows (target particles).
    pub fn rows(&self) -> usize {
        self.list.len()
    }
    /// Number of columns (source particles).
    pub fn cols(&self) -> usize {
        self.list.n_sources()
    }

    /// `out = Q u`: a sparse mat-vec, parallel over fixed row chunks, each row summed in a fixed
    /// order, so the result is bitwise the same for any thread count. Fails on wrong lengths, and
    /// on a non-finite input value that reaches the output (naming the source particle).
    pub fn apply(&self, u: &[Real], out: &mut [Real]) -> Result<()> {
        check_len("input field (one value per source particle)", self.cols(), u.len())?;
        check_len("output (one value per target particle)", self.rows(), out.len())?;
        let offsets = self.list.offsets();
        let idx = self.list.indices();
        let w = &self.weights;
        let diag = self.diag.as_deref();
        let rows_of = self.rows_of.as_deref();
        let bad = AtomicBool::new(false);
        out.par_chunks_mut(APPLY_CHUNK).enumerate().for_each(|(c, o)| {
            let base = c * APPLY_CHUNK;
            let mut ok = true;
            for (i, v) in o.iter_mut().enumerate() {
                let p = base + i;
                let mut s = match (diag, rows_of) {
                    (Some(d), None) => d[p] * u[p],
                    (Some(d), Some(r)) => d[p] * u[r[p] as usize],
                    (None, _) => 0.0,
                };
                let (a, b) = (offsets[p], offsets[p + 1]);
                for (wk, &q) in w[a..b].iter().zip(&idx[a..b]) {
                    s += wk * u[q as usize];
                }
                ok &= s.is_finite();
                *v = s;
            }
            if !ok {
                bad.store(true, Ordering::Relaxed);
            }
        });
        if bad.load(Ordering::Relaxed) {
            let i = u.iter().position(|v| !v.is_finite());
            return Err(match i {
                Some(i) => {
                    Error::NonFinite { what: format!("input of stencil `{}`", self.name), index: i, value: u[i] }
                }
                None => {
                    let p = out.iter().position(|v| !v.is_finite()).unwrap_or(0);
                    Error::NonFinite {
                        what: format!("output of stencil `{}` (overflow)", self.name),
                        index: p,
                        value: out[p],
                    }
                }
            });
        }
        Ok(())
    }

    /// `Q u` into a new vector.
    pub fn apply_vec(&self, u: &[Real]) -> Result<Vec<Real>> {
        let mut out = vec![0.0; self.rows()];
        self.apply(u, &mut out)?;
        Ok(out)
    }

    /// The stencil as a CSR matrix, with the diagonal merged in at its sorted position.
    pub fn to_csr(&self) -> CsrMatrix {
        let n = self.rows();
        let mut row_offsets = Vec::with_capacity(n + 1);
        let mut col_indices = Vec::with_capacity(self.weights.len() + n);
        let mut values = Vec::with_capacity(self.weights.len() + n);
        row_offsets.push(0);
        let offsets = self.list.offsets();
        for p in 0..n {
            let (a, b) = (offsets[p], offsets[p + 1]);
            let col = self.rows_of.as_ref().map_or(p, |r| r[p] as usize);
            let mut diag_pending = self.diag.as_ref().map(|d| d[p]);
            for k in a..b {
                let q = self.list.indices()[k] as usize;
                if let Some(d) = diag_pending
                    && q > col
                {
                    col_indices.push(col);
                    values.push(d);
                    diag_pending = None;
                }
                col_indices.push(q);
                values.push(self.weights[k]);
            }
            if let Some(d) = diag_pending {
                col_indices.push(col);
                values.push(d);
            }
            row_offsets.push(col_indices.len());
        }
        CsrMatrix { nrows: n, ncols: self.cols(), row_offsets, col_indices, values }
    }

    /// Heap bytes of the weights and diagonal (the shared list not counted).
    pub fn bytes(&self) -> usize {
        (self.weights.len() + self.diag.as_ref().map_or(0, |d| d.len())) * std::mem::size_of::<Real>()
    }
}

/// A sparse matrix in compressed sparse row form, for export to other solvers.
#[derive(Clone, Debug, PartialEq)]
pub struct CsrMatrix {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// Row `i` occupies `row_offsets[i]..row_offsets[i + 1]`.
    pub row_offsets: Vec<usize>,
    /// Column index of every stored entry (sorted within a row).
    pub col_indices: Vec<usize>,
    /// Value of every stored entry.
    pub values: Vec<Real>,
}

impl CsrMatrix {
    /// `A x`, sequentially (a reference for tests).
    pub fn mul_vec(&self, x: &[Real]) -> Result<Vec<Real>> {
        check_len("vector", self.ncols, x.len())?;
        Ok((0..self.nrows)
            .map(|i| {
                (self.row_offsets[i]..self.row_offsets[i + 1]).map(|k| self.values[k] * x[self.col_indices[k]]).sum()
            })
            .collect())
    }
}

/// Per-particle diagnostics of stencil construction.
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostics {
    /// Neighbours used by every particle's stencil.
    pub support: Vec<u32>,
    /// 1-norm condition estimate of every particle's weighted Vandermonde factor (the largest over
    /// the bases built for it).
    pub condition: Vec<Real>,
    /// Per operator, the residual moments `M_α = Σ_q K_pq (x_q − x_p)^α` of every particle for
    /// every `|α| = K` ([`Diagnostics::moment_degree`]), `α` in the order of
    /// [`of_degree`](super::of_degree), row by row (`n × binom(K + D − 1, D − 1)` numbers; `NaN`
    /// for a particle whose order a fallback lowered); empty unless built with
    /// [`Quality::Moments`](super::Quality::Moments) (METHOD §9).
    pub moments: Vec<Vec<Real>>,
    /// Per operator, the degree `K = |β| + r` of its residual moments (the first degree its
    /// stencils do not reproduce).
    pub moment_degree: Vec<usize>,
    /// The radius of every particle's support in its own reference units (`|G_p dx| ≤ R_p`): the
    /// kernel's cut-off sits there (METHOD §8). The cut-off `r_c` in the radius rule.
    pub radius: Vec<Real>,
    /// Basis size of every basis built (distinct operator degrees), largest first.
    pub basis_sizes: Vec<usize>,
    /// Particles whose support was widened by the opt-in fallback, with the factor applied to
    /// their metric.
    pub widened: Vec<(usize, Real)>,
    /// Particles whose stencil was built at a lower order by
    /// [`SupportFallback::WidenThenLower`](super::SupportFallback::WidenThenLower), with that order.
    pub lowered: Vec<(usize, usize)>,
}

/// A summary of [`Diagnostics`].
#[derive(Clone, Debug, PartialEq)]
pub struct DiagnosticsSummary {
    /// Support sizes.
    pub support: SupportStats,
    /// The largest condition estimate.
    pub cond_max: Real,
    /// The median condition estimate.
    pub cond_median: Real,
    /// The particles with the largest condition estimates, worst first: `(particle, condition)`.
    pub worst: Vec<(usize, Real)>,
}

impl Diagnostics {
    /// The diagnostics with their rows in another order: row `i` of the result is row
    /// `order[i]` of these (support, condition, moments, radius), and the rows named in
    /// `widened` and `lowered` renamed. What a caller that built its stencils on a reordered set
    /// ([`ParticleSet::reordered`](crate::particles::ParticleSet::reordered)) does to report
    /// them in its own order. Fails unless `order` is a permutation of the rows.
    pub fn reordered(&self, order: &[usize]) -> Result<Self> {
        let n = self.support.len();
        check_len("order (one index per row)", n, order.len())?;
        if let Some((i, _)) = crate::particles::first_misplaced(order, n) {
            return Err(Error::param("order", format!("place {i}: row {} is out of range or repeated", order[i])));
        }
        let src: Vec<u32> = order.par_iter().with_min_len(4096).map(|&p| p as u32).collect();
        // The new place of an old row, only for the few rows widened or lowered.
        let mut to = Vec::new();
        if !(self.widened.is_empty() && self.lowered.is_empty()) {
            to = vec![0; n];
            for (i, &p) in order.iter().enumerate() {
                to[p] = i;
            }
        }
        Ok(self.rows_moved(&src, |s| to[s]))
    }

    /// Row `r` from row `src[r]`, row `s` named `to(s)` (inverse permutations).
    fn rows_moved(&self, src: &[u32], to: impl Fn(usize) -> usize) -> Self {
        let n = src.len();
        let by_row = |v: &[Real]| -> Vec<Real> { src.par_iter().map(|&s| v[s as usize]).collect() };
        let per_row = |v: &[Real]| -> Vec<Real> {
            match v.len().checked_div(n) {
                Some(w) if w > 0 => {
                    let mut out = vec![0.0; v.len()];
                    out.par_chunks_mut(w)
                        .zip(src.par_iter())
                        .for_each(|(o, &s)| o.copy_from_slice(&v[s as usize * w..(s as usize + 1) * w]));
                    out
                }
                _ => v.to_vec(),
            }
        };
        let mut widened: Vec<(usize, Real)> = self.widened.iter().map(|&(s, f)| (to(s), f)).collect();
        widened.sort_by_key(|w| w.0);
        let mut lowered: Vec<(usize, usize)> = self.lowered.iter().map(|&(s, o)| (to(s), o)).collect();
        lowered.sort_by_key(|l| l.0);
        Diagnostics {
            support: src.par_iter().map(|&s| self.support[s as usize]).collect(),
            condition: by_row(&self.condition),
            moments: self.moments.iter().map(|m| per_row(m)).collect(),
            moment_degree: self.moment_degree.clone(),
            radius: if self.radius.len() == n { by_row(&self.radius) } else { self.radius.clone() },
            basis_sizes: self.basis_sizes.clone(),
            widened,
            lowered,
        }
    }

    /// Support statistics, condition extremes and the `k` worst-conditioned particles.
    pub fn summary(&self, k: usize) -> DiagnosticsSummary {
        let n = self.support.len();
        let support = if n == 0 {
            SupportStats { min: 0, mean: 0.0, max: 0 }
        } else {
            SupportStats {
                min: *self.support.iter().min().unwrap() as usize,
                mean: self.support.iter().map(|&s| s as Real).sum::<Real>() / n as Real,
                max: *self.support.iter().max().unwrap() as usize,
            }
        };
        // Largest condition first, ties by particle. Selections, not a sort (a full sort of 10⁶
        // estimates took a tenth of a second, serially): the median among the values themselves
        // (selected on their indices it was 10–18 ms of a 10⁶-particle `derive`), a few worst in
        // one pass.
        let cmp = |a: &usize, b: &usize| self.condition[*b].total_cmp(&self.condition[*a]).then(a.cmp(b));
        let cond_median = if n == 0 {
            0.0
        } else {
            let mut values = self.condition.clone();
            *values.select_nth_unstable_by(n / 2, |a, b| b.total_cmp(a)).1
        };
        let k = k.min(n);
        let worst: Vec<usize> = if k <= 32 {
            // The k worst so far, worst first; a particle enters where it is worse than the last.
            let mut worst: Vec<usize> = Vec::with_capacity(k + 1);
            for i in 0..n {
                if worst.len() < k || worst.last().is_some_and(|l| cmp(&i, l).is_lt()) {
                    let at = worst.partition_point(|w| cmp(w, &i).is_lt());
                    worst.insert(at, i);
                    worst.truncate(k);
                }
            }
            worst
        } else {
            let mut order: Vec<usize> = (0..n).collect();
            if k < n {
                order.select_nth_unstable_by(k - 1, cmp);
            }
            let mut worst = order[..k].to_vec();
            worst.sort_unstable_by(cmp);
            worst
        };
        let cond_max = self.condition.iter().copied().max_by(Real::total_cmp).unwrap_or(0.0);
        DiagnosticsSummary {
            support,
            cond_max,
            cond_median,
            worst: worst.iter().map(|&i| (i, self.condition[i])).collect(),
        }
    }
}

/// Stencils of several operators built together on one neighbour list.
#[derive(Clone, Debug)]
pub struct StencilSet {
    /// One stencil per requested operator, in request order.
    pub stencils: Vec<Stencil>,
    /// Per-particle diagnostics.
    pub diagnostics: Diagnostics,
}

impl StencilSet {
    /// The same stencils on `list`, a list equal to this set's except in the rows `rows` (sorted):
    /// row `rows[i]` takes row `i` of `sub` (built on those rows of `list`), or zeros with an
    /// infinite condition when `i` is in the sorted `failed`.
    pub(crate) fn merged(
        self,
        list: Arc<NeighborList>,
        rows: &[usize],
        sub: &StencilSet,
        failed: &[usize],
        spare: &mut Spare,
    ) -> Self {
        let n = list.len();
        let mut pos: Vec<Option<usize>> = vec![None; n];
        for (i, &p) in rows.iter().enumerate() {
            pos[p] = Some(i);
        }
        let StencilSet { stencils: old_stencils, mut diagnostics } = self;
        let mut stencils = Vec::with_capacity(old_stencils.len());
        for (s, t) in old_stencils.into_iter().zip(&sub.stencils) {
            let Stencil { name, list: old_list, weights: old_weights, diag: mut d, rows_of } = s;
            let (old, new, sub_off) = (old_list.offsets(), list.offsets(), t.list.offsets());
            let mut w = spare.reals(list.nnz());
            for p in 0..n {
                let dst = &mut w[new[p]..new[p + 1]];
                match pos[p] {
                    None => dst.copy_from_slice(&old_weights[old[p]..old[p + 1]]),
                    Some(i) if failed.binary_search(&i).is_err() => {
                        dst.copy_from_slice(&t.weights[sub_off[i]..sub_off[i + 1]]);
                        if let (Some(d), Some(e)) = (d.as_mut(), t.diag.as_ref()) {
                            d[p] = e[i];
                        }
                    }
                    Some(_) => {
                        if let Some(d) = d.as_mut() {
                            d[p] = 0.0;
                        }
                    }
                }
            }
            // The replaced weights and list go back to the spare (the list once its last
            // stencil lets go of it).
            spare.keep_reals(old_weights);
            spare.keep_list(old_list);
            stencils.push(Stencil { name, list: Arc::clone(&list), weights: w, diag: d, rows_of });
        }
        for (i, &p) in rows.iter().enumerate() {
            diagnostics.support[p] = sub.diagnostics.support[i];
            diagnostics.condition[p] = sub.diagnostics.condition[i];
            for (m, sm) in diagnostics.moments.iter_mut().zip(&sub.diagnostics.moments) {
                if m.is_empty() {
                    continue;
                }
                let w = m.len() / n;
                let row = &mut m[p * w..(p + 1) * w];
                // A row built at a lower order has moments of a lower degree: not comparable.
                match sm.len().checked_div(rows.len()) {
                    Some(sw) if sw == w => row.copy_from_slice(&sm[i * w..(i + 1) * w]),
                    _ => row.fill(Real::NAN),
                }
            }
            diagnostics.radius[p] = sub.diagnostics.radius[i];
        }
        StencilSet { stencils, diagnostics }
    }

    /// The same stencils with row `s` moved to row `to[s]` (a permutation), diagnostics
    /// included; a row-to-particle map that becomes the identity is dropped. In parallel over
    /// fixed chunks of rows.
    pub(crate) fn rows_permuted(self, to: &[usize], spare: &mut Spare) -> Self {
        let mut src = vec![0u32; to.len()];
        for (s, &t) in to.iter().enumerate() {
            src[t] = s as u32;
        }
        // The stencils sharing a list are moved together, their weights with its rows.
        let mut stencils: Vec<Option<Stencil>> = vec![None; self.stencils.len()];
        for (i, st) in self.stencils.iter().enumerate() {
            if stencils[i].is_some() {
                continue;
            }
            let members: Vec<usize> =
                (i..self.stencils.len()).filter(|&j| Arc::ptr_eq(&self.stencils[j].list, &st.list)).collect();
            let values: Vec<&[Real]> = members.iter().map(|&j| self.stencils[j].weights.as_slice()).collect();
            let (list, weights) = st.list.rows_from(&src, &values, spare);
            let list = Arc::new(list);
            for (&j, w) in members.iter().zip(weights) {
                let old = &self.stencils[j];
                let rows_of: Option<Arc<[u32]>> = old.rows_of.as_ref().and_then(|r| {
                    let moved: Vec<u32> = src.iter().map(|&s| r[s as usize]).collect();
                    (!moved.iter().enumerate().all(|(i, &p)| p as usize == i)).then(|| moved.into())
                });
                let diag = old.diag.as_deref().map(|d| {
                    let mut out = spare.reals(src.len());
                    out.par_iter_mut().zip(src.par_iter()).for_each(|(o, &s)| *o = d[s as usize]);
                    out
                });
                stencils[j] =
                    Some(Stencil { name: old.name.clone(), list: Arc::clone(&list), weights: w, diag, rows_of });
            }
        }
        let diagnostics = self.diagnostics.rows_moved(&src, |s| to[s]);
        // The rows in their old places go back to the spare.
        for s in self.stencils {
            let (list, weights, diag) = s.into_parts();
            spare.keep_reals(weights);
            if let Some(d) = diag {
                spare.keep_reals(d);
            }
            spare.keep_list(list);
        }
        StencilSet { stencils: stencils.into_iter().map(|s| s.expect("every stencil moved")).collect(), diagnostics }
    }

    /// The same stencils with the rows `rows` (sorted) replaced by the rows of `sub` (built for
    /// those rows, on the same columns), diagnostics included.
    pub(crate) fn with_rows(self, rows: &[usize], sub: &StencilSet) -> Result<Self> {
        let Some(first) = self.stencils.first() else { return Ok(self) };
        let sub_rows: Vec<Vec<u32>> = match sub.stencils.first() {
            Some(t) => (0..rows.len()).map(|i| t.list.row(i).to_vec()).collect(),
            None => return Ok(self),
        };
        let list = Arc::new(first.list.with_rows_replaced(rows, &sub_rows)?);
        let mut out = self.merged(list, rows, sub, &[], &mut Spare::default());
        let replaced = |p: &usize| rows.binary_search(p).is_ok();
        let d = &mut out.diagnostics;
        d.widened.retain(|(p, _)| !replaced(p));
        d.widened.extend(sub.diagnostics.widened.iter().map(|&(i, f)| (rows[i], f)));
        d.widened.sort_by_key(|w| w.0);
        d.lowered.retain(|(p, _)| !replaced(p));
        d.lowered.extend(sub.diagnostics.lowered.iter().map(|&(i, o)| (rows[i], o)));
        d.lowered.sort_by_key(|l| l.0);
        Ok(out)
    }

    /// The same stencils with their columns renumbered by `map` (old column → new, increasing
    /// on the columns any row uses, so that every row keeps its order) into `n_cols` columns.
    pub(crate) fn renumbered(&self, map: &[u32], n_cols: usize) -> Result<Self> {
        let mut lists: Vec<(*const NeighborList, Arc<NeighborList>)> = Vec::new();
        let mut stencils = Vec::with_capacity(self.stencils.len());
        for s in &self.stencils {
            let key = Arc::as_ptr(&s.list);
            let list = match lists.iter().find(|(k, _)| *k == key) {
                Some((_, l)) => Arc::clone(l),
                None => {
                    let rows: Vec<Vec<u32>> =
                        (0..s.list.len()).map(|p| s.list.row(p).iter().map(|&q| map[q as usize]).collect()).collect();
                    let l = Arc::new(NeighborList::from_rows(&rows, n_cols)?);
                    lists.push((key, Arc::clone(&l)));
                    l
                }
            };
            let rows_of = s.rows_of.as_ref().map(|r| r.iter().map(|&p| map[p as usize]).collect());
            stencils.push(Stencil {
                name: s.name.clone(),
                list,
                weights: s.weights.clone(),
                diag: s.diag.clone(),
                rows_of,
            });
        }
        Ok(StencilSet { stencils, diagnostics: self.diagnostics.clone() })
    }

    /// Applies every stencil to `u`, one output vector per operator.
    pub fn apply_all(&self, u: &[Real]) -> Result<Vec<Vec<Real>>> {
        self.stencils.iter().map(|s| s.apply_vec(u)).collect()
    }
}
