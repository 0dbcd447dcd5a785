//! The DC-PSE approximation: *how* weights are computed (METHOD §4.2–4.4).
//!
//! For particle `p` with neighbours `q ∈ N(p)`, scaled reference coordinates
//! `ẑ_q = G_p (x_p − x_q) / r_c` (so `|ẑ| < 1`), window weights `w_q = φ(|z_q|²)^{1/2}` and the
//! graded basis `B` of [`Operator::basis`], the weighted Vandermonde matrix is
//! `B_{qγ} = w_q ẑ_q^γ`. The moment conditions `Bᵀ y = b` are solved for their minimum-norm
//! solution `y = Q R⁻ᵀ b` by a Householder QR of `B` (never the normal equations; METHOD §4.2),
//! and the stencil weights are `K_pq = w_q y_q`. Within one set the difference form
//! `Q u_p = Σ_q K_pq (u_q − u_p)` is used (basis degrees `1 ..= |β| + r − 1`); across two sets
//! the sum form `Σ_q K_pq u_q` (degrees `0 ..= |β| + r − 1`), which for `β = 0` is interpolation
//! (METHOD §4.4). The physical-space transform (METHOD Eq. 16) is folded into `b`, so one
//! factorization per particle and basis serves every operator of the same degree.
//!
//! An operator of order `r` reproduces the `β`-th derivative of every polynomial of degree
//! `≤ |β| + r − 1` exactly (up to rounding) and converges as `O(h^r)` for kernels scaled with `h`.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Const;
use rayon::prelude::*;

use super::operator::{CompiledOperator, Operator};
use super::qr;
use super::stencil::{Diagnostics, Stencil, StencilSet};
use crate::error::{Error, Result, check_len};
use crate::kernel::{Gaussian, Kernel, Window, default_support};
use crate::metric::LocalMetric;
use crate::neighbors::{AutoSearch, NeighborList, PeriodicBox, Rule};
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim, Vector};

const BUILD_CHUNK: usize = 128;

/// The DC-PSE method of order `r` with a kernel (window and cut-off).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DcPse<W: Window = Gaussian> {
    /// Order of accuracy `r ≥ 1`.
    pub order: usize,
    /// Window and cut-off.
    pub kernel: Kernel<W>,
    /// A particle whose condition estimate exceeds this is reported as rank deficient.
    pub max_condition: Real,
    /// What [`DcPse::stencils`] does for a particle with too few neighbours.
    pub fallback: SupportFallback,
}

/// The policy for particles whose neighbourhood is too small for the basis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SupportFallback {
    /// Fail with [`Error::TooFewNeighbors`] naming the particle (the default).
    Fail,
    /// Opt-in: scale the metric of every particle with fewer than `m + 2` neighbours (`m` the
    /// largest basis size, METHOD §6.5) by `factor` and search again, up to `max_rounds` times;
    /// then fail. The widened particles and their factors are reported in
    /// [`Diagnostics::widened`]; the caller's particle set is not changed.
    Widen {
        /// Growth factor per round (> 1).
        factor: Real,
        /// Most rounds.
        max_rounds: usize,
    },
    /// Opt-in: widen as [`SupportFallback::Widen`]; a particle whose system is still short or
    /// rank deficient after `max_rounds` gets the stencil of the next lower order on its widened
    /// neighbourhood, down to `min_order`; then the call fails with the error of the lowest
    /// particle left. The particles and the order each got are reported in
    /// [`Diagnostics::lowered`]: their weights are accurate to `O(h^order)` only.
    WidenThenLower {
        /// Growth factor per round (> 1).
        factor: Real,
        /// Most widening rounds.
        max_rounds: usize,
        /// The lowest order accepted (`1 ≤ min_order ≤ order`).
        min_order: usize,
    },
}

impl DcPse<Gaussian> {
    /// Order `r` with a Gaussian kernel of cut-off `r_c`.
    pub fn new(order: usize, cutoff: Real) -> Result<Self> {
        DcPse::with_kernel(order, Kernel::gaussian(cutoff)?)
    }

    /// Order `r` for the operators `ops`: a Gaussian kernel whose cut-off encloses about
    /// [`default_support`]`(D, m)` particles, `m` the largest basis of `ops` at this order
    /// (METHOD §6.5). The fallback is [`SupportFallback::Fail`]; set it as needed.
    pub fn for_operators<const D: usize>(order: usize, ops: &[Operator<D>]) -> Result<Self>
    where
        Const<D>: SpaceDim<D>,
    {
        let m = ops.iter().map(|o| o.basis(order, true).map(|b| b.len())).collect::<Result<Vec<_>>>()?;
        let m = m.into_iter().max().ok_or_else(|| Error::param("operators", "no operator requested"))?;
        DcPse::with_kernel(order, Kernel::with_expected_support(D, default_support(D, m))?)
    }
}

impl<W: Window> DcPse<W> {
    /// Order `r` with the given kernel.
    pub fn with_kernel(order: usize, kernel: Kernel<W>) -> Result<Self> {
        if order == 0 || order > 8 {
            return Err(Error::param("order", format!("must be between 1 and 8, got {order}")));
        }
        Ok(DcPse { order, kernel, max_condition: 1e10, fallback: SupportFallback::Fail })
    }

    /// Builds the gather neighbour list with the kernel's cut-off and the stencils of `ops`.
    pub fn stencils<const D: usize, M: LocalMetric<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[Operator<D>],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        let rc = self.kernel.cutoff();
        let (factor, max_rounds, min_order) = match self.fallback {
            SupportFallback::Fail => {
                let list = Arc::new(NeighborList::gather(set, rc, periodic)?);
                return self.stencils_on(set, list, ops, periodic);
            }
            SupportFallback::Widen { factor, max_rounds } => (factor, max_rounds, self.order),
            SupportFallback::WidenThenLower { factor, max_rounds, min_order } => {
                if min_order == 0 || min_order > self.order {
                    return Err(Error::param(
                        "fallback min_order",
                        format!("must be between 1 and the order {}, got {min_order}", self.order),
                    ));
                }
                (factor, max_rounds, min_order)
            }
        };
        if !(factor > 1.0 && factor.is_finite()) {
            return Err(Error::param("fallback factor", format!("must exceed 1, got {factor}")));
        }
        let need = ops
            .iter()
            .map(|o| o.basis(self.order, true).map(|b| b.len()))
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .max()
            .unwrap_or(0)
            + 2;
        // Search once; then re-query only the particles that are short, with a growing metric.
        let tree = AutoSearch::for_queries(set.positions(), set.metrics(), rc)?;
        let mut list = NeighborList::within_set(&tree, set, rc, periodic, Rule::Gather)?;
        let mut metrics = set.metrics().to_vec();
        let mut scale = vec![1.0; set.len()];
        let reachable = need.min(set.len().saturating_sub(1));
        let mut short: Vec<usize> = (0..list.len()).filter(|&p| list.row(p).len() < reachable).collect();
        for _ in 0..max_rounds {
            if short.is_empty() {
                break;
            }
            let grown: Vec<M> = short.iter().map(|&p| metrics[p].scaled(factor)).collect();
            let rows = NeighborList::gather_subset(&tree, set, &short, &grown, rc, periodic)?;
            list = list.with_rows_replaced(&short, &rows)?;
            for (&p, m) in short.iter().zip(grown) {
                metrics[p] = m;
                scale[p] *= factor;
            }
            short.retain(|&p| list.row(p).len() < reachable);
        }
        // Particles whose moment system is still rank deficient (collinear or coplanar
        // neighbours) are widened too, round by round; what remains fails with its error.
        let mut rounds = 0;
        let lowering = min_order < self.order;
        let (mut out, mut left) = loop {
            let last = rounds >= max_rounds;
            let (st, failed) = self.assemble(
                set.positions(),
                &metrics,
                set.positions(),
                Arc::new(list.clone()),
                ops,
                true,
                periodic,
                !last || lowering,
            )?;
            if failed.is_empty() || last {
                break (st, failed);
            }
            let grown: Vec<M> = failed.iter().map(|&p| metrics[p].scaled(factor)).collect();
            let rows = NeighborList::gather_subset(&tree, set, &failed, &grown, rc, periodic)?;
            list = list.with_rows_replaced(&failed, &rows)?;
            for (&p, m) in failed.iter().zip(grown) {
                metrics[p] = m;
                scale[p] *= factor;
            }
            rounds += 1;
        };
        // Lower the order of what is left, one order at a time, on the widened neighbourhoods.
        let mut order = self.order;
        while !left.is_empty() {
            order -= 1;
            let last = order == min_order;
            let lower = DcPse { order, ..*self };
            let rows: Vec<Vec<u32>> = left.iter().map(|&p| list.row(p).to_vec()).collect();
            let sub_list = Arc::new(NeighborList::from_rows(&rows, set.len())?);
            let targets: Vec<[Real; D]> = left.iter().map(|&p| set.positions()[p]).collect();
            let sub_metrics: Vec<M> = left.iter().map(|&p| metrics[p]).collect();
            let (st, failed) = lower
                .assemble(&targets, &sub_metrics, set.positions(), sub_list, ops, true, periodic, !last)
                .map_err(|e| e.renumber(&left))?;
            out.splice_rows(&left, &st, &failed);
            out.diagnostics.lowered.extend(
                left.iter().enumerate().filter(|(i, _)| failed.binary_search(i).is_err()).map(|(_, &p)| (p, order)),
            );
            left = failed.iter().map(|&i| left[i]).collect();
        }
        out.diagnostics.lowered.sort_unstable();
        out.diagnostics.widened = scale.iter().enumerate().filter(|(_, s)| **s > 1.0).map(|(p, s)| (p, *s)).collect();
        Ok(out)
    }

    /// Stencils of `ops` within one set on a given neighbour list (one row per particle).
    pub fn stencils_on<const D: usize, M: LocalMetric<D>>(
        &self,
        set: &ParticleSet<D, M>,
        list: Arc<NeighborList>,
        ops: &[Operator<D>],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("neighbour list rows", set.len(), list.len())?;
        check_len("neighbour list sources", set.len(), list.n_sources())?;
        Ok(self.assemble(set.positions(), set.metrics(), set.positions(), list, ops, true, periodic, false)?.0)
    }

    /// Rectangular stencils evaluating `ops` at target points (with their own metrics) from the
    /// values on `sources`; with [`Operator::interpolation`] this is DC-PSE interpolation
    /// (METHOD §4.4). Builds the cross-set list with the kernel's cut-off.
    pub fn cross_stencils<const D: usize, M: LocalMetric<D>>(
        &self,
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        ops: &[Operator<D>],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        let list = Arc::new(NeighborList::cross(targets, target_metrics, sources, self.kernel.cutoff(), periodic)?);
        self.cross_stencils_on(targets, target_metrics, sources, list, ops, periodic)
    }

    /// Rectangular stencils on a given cross-set list.
    pub fn cross_stencils_on<const D: usize, M: LocalMetric<D>>(
        &self,
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        list: Arc<NeighborList>,
        ops: &[Operator<D>],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("target metrics", targets.len(), target_metrics.len())?;
        check_len("neighbour list rows", targets.len(), list.len())?;
        check_len("neighbour list sources", sources.len(), list.n_sources())?;
        Ok(self.assemble(targets, target_metrics, sources, list, ops, false, periodic, false)?.0)
    }

    fn assemble<const D: usize, M: LocalMetric<D>>(
        &self,
        targets: &[[Real; D]],
        metrics: &[M],
        sources: &[[Real; D]],
        list: Arc<NeighborList>,
        ops: &[Operator<D>],
        within_set: bool,
        periodic: Option<&PeriodicBox<D>>,
        collect_failures: bool,
    ) -> Result<(StencilSet, Vec<usize>)>
    where
        Const<D>: SpaceDim<D>,
    {
        if ops.is_empty() {
            return Err(Error::param("operators", "no operator requested"));
        }
        if self.max_condition.is_nan() || self.max_condition <= 1.0 {
            return Err(Error::param("max_condition", format!("must exceed 1, got {}", self.max_condition)));
        }
        // One basis per distinct degree; the operators of a degree share its factorization.
        let mut degrees: Vec<usize> = ops.iter().map(|o| o.degree()).collect();
        degrees.sort_unstable();
        degrees.dedup();
        degrees.reverse();
        let mut groups = Vec::new();
        for &deg in &degrees {
            let members: Vec<usize> = (0..ops.len()).filter(|&i| ops[i].degree() == deg).collect();
            let basis = ops[members[0]].basis(self.order, within_set)?;
            let compiled: Vec<CompiledOperator> =
                members.iter().map(|&i| ops[i].compile(&basis, within_set)).collect::<Result<_>>()?;
            groups.push((basis, members, compiled));
        }
        let basis_sizes: Vec<usize> = groups.iter().map(|g| g.0.len()).collect();
        let m_max = basis_sizes.iter().copied().max().unwrap_or(0);
        let n = targets.len();
        let offsets = list.offsets();
        let indices = list.indices();
        let rc = self.kernel.cutoff();
        let window = *self.kernel.window();

        // Outputs are allocated once and split into one disjoint slice per chunk of particles,
        // so every chunk writes its rows in place (no per-chunk buffers, no concatenation).
        let n_chunks = n.div_ceil(BUILD_CHUNK);
        let n_diag = if within_set { ops.len() } else { 0 };
        // Touched once here, sequentially: first-touch page faults from several threads into
        // one fresh allocation contend in the kernel (measured: 30 % slower on 2 threads).
        let touched = |len: usize| {
            let mut v = Vec::with_capacity(len);
            v.resize(len, 0.0);
            v
        };
        let mut weights: Vec<Vec<Real>> = (0..ops.len()).map(|_| touched(list.nnz())).collect();
        let mut diag: Vec<Vec<Real>> = (0..n_diag).map(|_| touched(n)).collect();
        let mut support = vec![0u32; n];
        let mut condition = vec![0.0; n];
        struct Out<'a> {
            weights: Vec<&'a mut [Real]>,
            diag: Vec<&'a mut [Real]>,
            support: &'a mut [u32],
            condition: &'a mut [Real],
        }
        let mut outs: Vec<Out<'_>> = Vec::with_capacity(n_chunks);
        {
            let mut w_rest: Vec<&mut [Real]> = weights.iter_mut().map(|w| w.as_mut_slice()).collect();
            let mut d_rest: Vec<&mut [Real]> = diag.iter_mut().map(|d| d.as_mut_slice()).collect();
            let mut s_rest = support.as_mut_slice();
            let mut c_rest = condition.as_mut_slice();
            for c in 0..n_chunks {
                let (lo, hi) = (c * BUILD_CHUNK, ((c + 1) * BUILD_CHUNK).min(n));
                let nnz = offsets[hi] - offsets[lo];
                let mut w_chunk = Vec::with_capacity(ops.len());
                for r in w_rest.iter_mut() {
                    let (head, tail) = std::mem::take(r).split_at_mut(nnz);
                    w_chunk.push(head);
                    *r = tail;
                }
                let mut d_chunk = Vec::with_capacity(n_diag);
                for r in d_rest.iter_mut() {
                    let (head, tail) = std::mem::take(r).split_at_mut(hi - lo);
                    d_chunk.push(head);
                    *r = tail;
                }
                let (sh, st) = std::mem::take(&mut s_rest).split_at_mut(hi - lo);
                let (ch, ct) = std::mem::take(&mut c_rest).split_at_mut(hi - lo);
                s_rest = st;
                c_rest = ct;
                outs.push(Out { weights: w_chunk, diag: d_chunk, support: sh, condition: ch });
            }
        }

        // The lowest failing particle so far; the reported error is always the lowest one,
        // whatever the thread count.
        let first_fail = AtomicUsize::new(usize::MAX);
        let fail = |p: usize, e: Error| {
            first_fail.fetch_min(p, Ordering::Relaxed);
            Err(e)
        };
        let results: Vec<Result<Vec<usize>>> = outs
            .into_par_iter()
            .enumerate()
            .map(|(c, mut out)| {
                let range = c * BUILD_CHUNK..((c + 1) * BUILD_CHUNK).min(n);
                let base = offsets[range.start];
                let mut bmat: Vec<Real> = Vec::new();
                let mut wq: Vec<Real> = Vec::new();
                let mut zs: Vec<[Real; D]> = Vec::new();
                let mut mono = vec![0.0; m_max];
                let mut tau = vec![0.0; m_max];
                let mut rdiag = vec![0.0; m_max];
                let mut rhs = vec![0.0; m_max];
                let mut cbuf = vec![0.0; m_max];
                let mut work = vec![0.0; m_max];
                let mut y: Vec<Real> = Vec::new();
                let mut failed: Vec<usize> = Vec::new();
                'particles: for p in range.clone() {
                    // A particle before this one failed: nothing here can be the first error.
                    if p > first_fail.load(Ordering::Relaxed) {
                        break;
                    }
                    let (r0, r1) = (offsets[p], offsets[p + 1]);
                    let row = &indices[r0..r1];
                    let nq = row.len();
                    let g_hat = metrics[p].frame() / rc;
                    let xp = targets[p];
                    zs.clear();
                    wq.clear();
                    for &q in row {
                        let xq = &sources[q as usize];
                        let mut dx: [Real; D] = std::array::from_fn(|k| xp[k] - xq[k]);
                        if let Some(b) = periodic {
                            dx = b.min_image(dx);
                        }
                        if within_set && dx.iter().all(|&v| v == 0.0) {
                            let (a, b) = (p.min(q as usize), p.max(q as usize));
                            return fail(p, Error::DuplicateParticles { first: a, second: b });
                        }
                        let z: Vector<D> = g_hat * Vector::<D>::from(dx);
                        wq.push(window.weight(rc * rc * z.norm_squared()).sqrt());
                        zs.push(z.into());
                    }
                    let mut cond_p: Real = 0.0;
                    y.resize(nq, 0.0);
                    for (basis, members, compiled) in &groups {
                        let m = basis.len();
                        if nq < m {
                            if collect_failures {
                                failed.push(p);
                                out.support[p - range.start] = nq as u32;
                                out.condition[p - range.start] = Real::INFINITY;
                                continue 'particles;
                            }
                            return fail(p, Error::TooFewNeighbors { particle: p, found: nq, needed: m });
                        }
                        bmat.resize(nq * m, 0.0);
                        for (i, z) in zs.iter().enumerate() {
                            basis.eval_into(z, &mut mono[..m]);
                            for j in 0..m {
                                bmat[j * nq + i] = wq[i] * mono[j];
                            }
                        }
                        qr::factorize(&mut bmat, nq, m, &mut tau, &mut rdiag);
                        let cond = qr::condition(&bmat, nq, m, &rdiag, &mut work);
                        if cond.is_nan() || cond > self.max_condition {
                            if collect_failures {
                                failed.push(p);
                                out.support[p - range.start] = nq as u32;
                                out.condition[p - range.start] = Real::INFINITY;
                                continue 'particles;
                            }
                            return fail(p, Error::RankDeficient { particle: p, condition: cond, support: nq });
                        }
                        cond_p = cond_p.max(cond);
                        for (&op_i, cop) in members.iter().zip(compiled) {
                            if M::ISOTROPIC {
                                cop.rhs_iso(g_hat[(0, 0)], &mut rhs[..m]);
                            } else {
                                cop.rhs_tensor(&g_hat, &mut rhs[..m]);
                            }
                            qr::min_norm_solve(&bmat, nq, m, &tau, &rdiag, &rhs[..m], &mut cbuf, &mut y);
                            let wout = &mut out.weights[op_i][r0 - base..r1 - base];
                            let mut sum = 0.0;
                            for ((w, &wi), &yi) in wout.iter_mut().zip(&wq).zip(&y) {
                                *w = wi * yi;
                                sum += *w;
                            }
                            if within_set {
                                out.diag[op_i][p - range.start] = cop.identity - sum;
                            }
                        }
                    }
                    out.support[p - range.start] = nq as u32;
                    out.condition[p - range.start] = cond_p;
                }
                Ok(failed)
            })
            .collect();
        let mut failed = Vec::new();
        for r in results {
            failed.extend(r?);
        }
        let mut diag_iter = diag.into_iter();
        let stencils = ops
            .iter()
            .zip(weights)
            .map(|(op, w)| {
                let d = if within_set { diag_iter.next() } else { None };
                Stencil::new(op.name().to_string(), Arc::clone(&list), w, d)
            })
            .collect();
        Ok((
            StencilSet {
                stencils,
                diagnostics: Diagnostics { support, condition, basis_sizes, widened: Vec::new(), lowered: Vec::new() },
            },
            failed,
        ))
    }
}
