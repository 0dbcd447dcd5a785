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

use nalgebra::Const;
use rayon::prelude::*;

use super::operator::{CompiledOperator, Operator};
use super::qr;
use super::stencil::{Diagnostics, Stencil, StencilSet};
use crate::error::{Error, Result, check_len};
use crate::kernel::{Gaussian, Kernel, Window};
use crate::metric::LocalMetric;
use crate::neighbors::{NeighborList, PeriodicBox};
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
}

impl DcPse<Gaussian> {
    /// Order `r` with a Gaussian kernel of cut-off `r_c`.
    pub fn new(order: usize, cutoff: Real) -> Result<Self> {
        DcPse::with_kernel(order, Kernel::gaussian(cutoff)?)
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
        let SupportFallback::Widen { factor, max_rounds } = self.fallback else {
            let list = Arc::new(NeighborList::gather(set, rc, periodic)?);
            return self.stencils_on(set, list, ops, periodic);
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
        let mut work = set.clone();
        let mut scale = vec![1.0; set.len()];
        let mut list = NeighborList::gather(&work, rc, periodic)?;
        for _ in 0..max_rounds {
            let short: Vec<usize> = (0..list.len()).filter(|&p| list.row(p).len() < need).collect();
            if short.is_empty() || short.len() == set.len() && list.nnz() == set.len() * (set.len() - 1) {
                break;
            }
            let mut metrics = work.metrics().to_vec();
            for &p in &short {
                metrics[p] = metrics[p].scaled(factor);
                scale[p] *= factor;
            }
            work.set_metrics(metrics)?;
            list = NeighborList::gather(&work, rc, periodic)?;
        }
        let mut out =
            self.assemble(work.positions(), work.metrics(), work.positions(), Arc::new(list), ops, true, periodic)?;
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
        self.assemble(set.positions(), set.metrics(), set.positions(), list, ops, true, periodic)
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
        self.assemble(targets, target_metrics, sources, list, ops, false, periodic)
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
    ) -> Result<StencilSet>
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

        struct Chunk {
            weights: Vec<Vec<Real>>,
            diag: Vec<Vec<Real>>,
            support: Vec<u32>,
            condition: Vec<Real>,
        }

        let chunks: Vec<Result<Chunk>> = (0..n.div_ceil(BUILD_CHUNK))
            .into_par_iter()
            .map(|c| {
                let range = c * BUILD_CHUNK..((c + 1) * BUILD_CHUNK).min(n);
                let nnz = offsets[range.end] - offsets[range.start];
                let mut out = Chunk {
                    weights: vec![Vec::with_capacity(nnz); ops.len()],
                    diag: vec![Vec::with_capacity(range.len()); if within_set { ops.len() } else { 0 }],
                    support: Vec::with_capacity(range.len()),
                    condition: Vec::with_capacity(range.len()),
                };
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
                for p in range {
                    let row = &indices[offsets[p]..offsets[p + 1]];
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
                            return Err(Error::DuplicateParticles {
                                first: p.min(q as usize),
                                second: p.max(q as usize),
                            });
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
                            return Err(Error::TooFewNeighbors { particle: p, found: nq, needed: m });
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
                            return Err(Error::RankDeficient { particle: p, condition: cond, support: nq });
                        }
                        cond_p = cond_p.max(cond);
                        for (op_i, cop) in members.iter().zip(compiled) {
                            if M::ISOTROPIC {
                                cop.rhs_iso(g_hat[(0, 0)], &mut rhs[..m]);
                            } else {
                                cop.rhs_tensor(&g_hat, &mut rhs[..m]);
                            }
                            qr::min_norm_solve(&bmat, nq, m, &tau, &rdiag, &rhs[..m], &mut cbuf, &mut y);
                            let wout = &mut out.weights[*op_i];
                            let mut sum = 0.0;
                            for i in 0..nq {
                                let k = wq[i] * y[i];
                                sum += k;
                                wout.push(k);
                            }
                            if within_set {
                                out.diag[*op_i].push(cop.identity - sum);
                            }
                        }
                    }
                    out.support.push(nq as u32);
                    out.condition.push(cond_p);
                }
                Ok(out)
            })
            .collect();

        let mut weights: Vec<Vec<Real>> = vec![Vec::with_capacity(list.nnz()); ops.len()];
        let mut diag: Vec<Vec<Real>> = vec![Vec::with_capacity(n); if within_set { ops.len() } else { 0 }];
        let mut support = Vec::with_capacity(n);
        let mut condition = Vec::with_capacity(n);
        for chunk in chunks {
            let chunk = chunk?;
            for (w, cw) in weights.iter_mut().zip(&chunk.weights) {
                w.extend_from_slice(cw);
            }
            for (d, cd) in diag.iter_mut().zip(&chunk.diag) {
                d.extend_from_slice(cd);
            }
            support.extend_from_slice(&chunk.support);
            condition.extend_from_slice(&chunk.condition);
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
        Ok(StencilSet { stencils, diagnostics: Diagnostics { support, condition, basis_sizes, widened: Vec::new() } })
    }
}
