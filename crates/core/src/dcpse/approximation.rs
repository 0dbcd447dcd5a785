//! The DC-PSE approximation: *how* weights are computed (METHOD §4.2–4.4).
//!
//! For particle `p` with neighbours `q ∈ N(p)`, scaled reference coordinates
//! `ẑ_q = G_p (x_p − x_q) / r_c` (so `|ẑ| < 1`), window weights `w_q = φ(|z_q|²)^{1/2}` and the
//! graded basis `B` of [`Derivative::basis`](super::Derivative::basis), the weighted Vandermonde matrix is
//! `B_{qγ} = w_q ẑ_q^γ`. The moment conditions `Bᵀ y = b` are solved for their minimum-norm
//! solution `y = Q R⁻ᵀ b` by a Householder QR of `B` (never the normal equations; METHOD §4.2),
//! and the stencil weights are `K_pq = w_q y_q`. Within one set the difference form
//! `Q u_p = Σ_q K_pq (u_q − u_p)` is used (basis degrees `1 ..= |β| + r − 1`); across two sets
//! the sum form `Σ_q K_pq u_q` (degrees `0 ..= |β| + r − 1`), which for `β = 0` is interpolation
//! (METHOD §4.4). The physical-space transform (METHOD Eq. 16) is folded into `b`, so one
//! factorization per particle and basis serves every operator of the same degree.
//!
//! The systems of consecutive particles are factorized and solved four at a time, side by side
//! (each padded with zero rows to the longest), which gives the same numbers as one at a time;
//! the residual moments ([`Quality::Moments`]) are computed one particle at a time.
//!
//! An operator of order `r` reproduces the `β`-th derivative of every polynomial of degree
//! `≤ |β| + r − 1` exactly (up to rounding) and converges as `O(h^r)` for kernels scaled with `h`.

use std::cell::OnceCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use nalgebra::Const;
use rayon::prelude::*;

use super::multi_index::Basis;
use super::operator::{CompiledOperator, Operator, basis_for, compile};
use super::qr;
use super::stencil::{Diagnostics, Stencil, StencilSet};
use crate::error::{Error, Result, check_len};
use crate::kernel::{DEFAULT_CUTOFF, Gaussian, Profile, Window, default_count};
use crate::metric::Kernel;
use crate::neighbors::{
    AutoSearch, CellList, CountRule, CountedList, NeighborList, PeriodicBox, SPATIAL_MIN, spatial_order,
};
use crate::particles::ParticleSet;
use crate::space::{Matrix, Real, SpaceDim, Vector};
use crate::spare::Spare;

const BUILD_CHUNK: usize = 128;

/// Rows per block of [`DcPse::values_from`]: the stencils of one block (about 4 MB of weights
/// for a 2D order-2 gradient) are applied and their buffers refilled by the next block, so a
/// set's weights never exist at once.
const VALUE_BLOCK: usize = 1 << 15;

/// Seconds spent in the two stages of [`DcPse::values_searched`], summed over its waves.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Searching the supports.
    pub search: f64,
    /// Building the stencils and applying them.
    pub build: f64,
}

/// The values and diagnostics of blocks of rows, appended block after block (and a block's
/// target indices, reused).
struct Accumulated {
    values: Vec<Vec<Real>>,
    diag: Diagnostics,
    targets: Vec<usize>,
}

impl Accumulated {
    /// `n` rows of `n_ops` operators, every block written into its place (zeroed memory that the
    /// allocator maps as it is first written, by the threads that write it: appended block after
    /// block by one thread, the first touch of the values and diagnostics of 10⁶ particles was
    /// 20 ms of the build).
    fn new(n: usize, n_ops: usize) -> Self {
        Accumulated {
            values: (0..n_ops).map(|_| vec![0.0; n]).collect(),
            diag: Diagnostics {
                support: vec![0; n],
                condition: vec![0.0; n],
                moments: vec![Vec::new(); n_ops],
                moment_degree: Vec::new(),
                radius: vec![0.0; n],
                basis_sizes: Vec::new(),
                widened: Vec::new(),
                lowered: Vec::new(),
            },
            targets: Vec::new(),
        }
    }
}

/// `dst.copy_from_slice(src)` by the pool's threads, in parts of 4096 (the first touch of
/// fresh pages shared between them).
fn copy_in_parallel<T: Copy + Send + Sync>(dst: &mut [T], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "a block's rows");
    dst.par_chunks_mut(4096).zip(src.par_chunks(4096)).for_each(|(d, s)| d.copy_from_slice(s));
}

/// A particle prepared for its systems: its neighbours in reference coordinates `ẑ_q`, their row
/// weights `w_q`, its scaled frame `Ĝ_p`, and (for the residual moments) `x_q − x_p`.
struct Prep<const D: usize> {
    p: usize,
    zs: Vec<[Real; D]>,
    wq: Vec<Real>,
    dxs: Vec<[Real; D]>,
    g_hat: Matrix<D>,
}

/// The search structure of the fallback's re-queries over a whole set: by radius, or by count
/// with the rule of the build.
enum ReSearch<const D: usize> {
    Radius(AutoSearch<D>),
    Count(AutoSearch<D>, CountRule),
}

/// The reusable scratch of one particle's systems.
struct Scratch {
    bmat: Vec<Real>,
    tau: Vec<Real>,
    rdiag: Vec<Real>,
    rhs: Vec<Real>,
    cbuf: Vec<Real>,
    work: Vec<Real>,
    y: Vec<Real>,
    res_mono: Vec<Real>,
    one: Vec<Real>,
    coef: Vec<Real>,
    ident: Vec<Real>,
}

/// The reusable scratch of [`qr::LANES`] particles' systems side by side.
struct LaneScratch {
    /// The batch's reference coordinates (`D` entries per row) and row weights, lane by lane.
    z: Vec<qr::Lanes>,
    w: Vec<qr::Lanes>,
    b: Vec<qr::Lanes>,
    tau: Vec<qr::Lanes>,
    rdiag: Vec<qr::Lanes>,
    work: Vec<qr::Lanes>,
    rhs: Vec<qr::Lanes>,
    c: Vec<qr::Lanes>,
    y: Vec<qr::Lanes>,
    ident: Vec<qr::Lanes>,
}

/// The DC-PSE method of order `r`: a kernel (window and cut-off), a support rule, a condition
/// bound and a fallback policy.
///
/// The default ([`DcPse::new`]) chooses every particle's support by count in its own metric
/// (METHOD §8, [`Support::Count`]) and scales its kernel so that the window's cut-off sits on the
/// support's edge: it works on any point cloud (corners, clusters, strips, random points) with
/// no spacing to supply. [`Support::Radius`] is the fixed-radius rule `|G_p dx| < r_c` with the
/// particle's metric as the kernel width.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DcPse<W: Window = Gaussian> {
    /// Order of accuracy `r ≥ 1`.
    pub order: usize,
    /// Window and cut-off `r_c`: the window is evaluated at `r_c · |z| / R_p`, `R_p` the support
    /// radius, so `r_c` is the support's edge in kernel widths.
    pub profile: Profile<W>,
    /// How each particle's support is chosen.
    pub support: Support,
    /// A particle whose condition estimate exceeds this is reported as rank deficient.
    pub max_condition: Real,
    /// What [`DcPse::stencils`] does for a particle whose support cannot determine its stencil.
    pub fallback: SupportFallback,
    /// Which per-particle quality measures the build computes (the residual moments by default).
    pub quality: Quality,
}

/// Per-particle quality measures a build computes besides the condition estimate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Quality {
    /// The condition estimate only (the fastest build; the default).
    #[default]
    ConditionOnly,
    /// Also the residual moments of every stencil ([`Diagnostics::moments`], METHOD §9): for the
    /// first degree `K = |β| + r` the stencil does not reproduce, `M_α = Σ_q K_pq (x_q − x_p)^α`
    /// for every `|α| = K`. With estimates of the `K`-th derivatives of a field they give the
    /// leading term of each particle's error ([`estimate::leading_term`](super::estimate)),
    /// which flags what the condition estimate misses (neighbours squeezed into a thin band, a
    /// one-sided support across an elongated kernel). Costs one pass over each support per
    /// operator and `binom(K + D − 1, D − 1)` numbers per particle and operator.
    Moments,
}

/// How a particle's support (the neighbours its stencil uses) is chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Support {
    /// By count, in the particle's own metric (METHOD §8): the `neighbors` nearest others
    /// (measured by `|G_p (x_q − x_p)|`) and every near-tie within a relative `tie`. The metric
    /// gives the support its shape (axes and their ratios); the count gives its size.
    /// `neighbors: None` takes [`default_count`] for the largest basis of the operators.
    Count {
        /// Neighbours per support (`None`: [`default_count`]).
        neighbors: Option<usize>,
        /// Relative tie margin `δ` (the support reaches `(1 + δ) ρ_k`).
        tie: Real,
    },
    /// The radius rule: `q` is a neighbour of `p` iff `|G_p (x_p − x_q)| < r_c`, with `r_c` the
    /// kernel's cut-off; the metric sets both the support and the kernel width.
    Radius,
}

impl Support {
    /// The default tie margin of count-based supports.
    pub const TIE: Real = 0.02;
    /// The default: by count, [`default_count`] neighbours, tie margin [`Support::TIE`].
    pub const fn count() -> Self {
        Support::Count { neighbors: None, tie: Self::TIE }
    }
    /// By count with `k` neighbours.
    pub const fn neighbors(k: usize) -> Self {
        Support::Count { neighbors: Some(k), tie: Self::TIE }
    }
}

impl Default for Support {
    fn default() -> Self {
        Support::count()
    }
}

/// The policy for particles whose support cannot determine their stencil (too few neighbours in
/// the radius rule; neighbours in a degenerate position in either rule).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SupportFallback {
    /// Fail with the particle's error ([`Error::TooFewNeighbors`], [`Error::RankDeficient`]).
    Fail,
    /// Opt-in: grow the support of every failing particle by `factor` (the radius in the radius
    /// rule; the neighbour count in the count rule) and build again, up to `max_rounds` times;
    /// then fail. In the radius rule a particle with fewer than `m + 2` neighbours (`m` the largest
    /// basis size, METHOD §6.5) is widened before its first build. The widened particles and
    /// their factors are reported in [`Diagnostics::widened`]; the caller's particles are not
    /// changed.
    Widen {
        /// Growth factor per round (> 1).
        factor: Real,
        /// Most rounds.
        max_rounds: usize,
    },
    /// Opt-in: widen as [`SupportFallback::Widen`]; a particle whose system is still short or
    /// rank deficient after `max_rounds` gets the stencil of the next lower order on its widened
    /// support, down to `min_order`; then the call fails with the error of the lowest particle
    /// left. The particles and the order each got are reported in [`Diagnostics::lowered`]: their
    /// weights are accurate to `O(h^order)` only.
    WidenThenLower {
        /// Growth factor per round (> 1).
        factor: Real,
        /// Most widening rounds.
        max_rounds: usize,
        /// The lowest order accepted (`1 ≤ min_order ≤ order`).
        min_order: usize,
    },
}

/// Whether stencils are built within one set (difference form, with a diagonal) or from a
/// source set to target points (sum form, rectangular).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Form {
    WithinSet,
    Cross,
}

/// What the assembly does with a particle whose system it cannot solve.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum OnFailure {
    /// Return the error of the lowest such particle.
    Stop,
    /// Leave its row zero and report it.
    Collect,
}

/// The targets of an assembly: positions and metrics, and their indices in the set when they are
/// a subset of it (errors name those).
struct Targets<'a, const D: usize, M> {
    positions: &'a [[Real; D]],
    metrics: &'a [M],
    ids: Option<&'a [usize]>,
}

/// Every particle's support: the list and the radius `R_p` (in `p`'s reference units) on which
/// its kernel's cut-off sits.
struct Supports {
    list: Arc<NeighborList>,
    radius: Vec<Real>,
}

impl DcPse<Gaussian> {
    /// Order `r` with the defaults: a Gaussian window with cut-off [`DEFAULT_CUTOFF`] kernel
    /// widths at the support's edge, supports by count ([`Support::count`]), and
    /// [`DcPse::DEFAULT_FALLBACK`] for the few particles whose nearest neighbours cannot
    /// determine the basis (on a lattice wall the nearest `2m + 4` points can lie on too few
    /// lattice lines for a degree-4 basis); they are reported in [`Diagnostics::widened`].
    pub fn new(order: usize) -> Result<Self> {
        let mut d = DcPse::with_profile(order, Profile::gaussian(DEFAULT_CUTOFF)?)?;
        d.support = Support::count();
        d.fallback = Self::DEFAULT_FALLBACK;
        Ok(d)
    }

    /// The fallback of [`DcPse::new`]: a particle whose moment system is rank deficient gets
    /// 1.5 times the neighbours, up to four times (at most about 5× the count); then the call
    /// fails with its error.
    pub const DEFAULT_FALLBACK: SupportFallback = SupportFallback::Widen { factor: 1.5, max_rounds: 4 };

    /// Order `r` with the radius rule: neighbours within `cutoff` in each particle's metric,
    /// Gaussian window.
    pub fn with_radius(order: usize, cutoff: Real) -> Result<Self> {
        DcPse::with_profile(order, Profile::gaussian(cutoff)?)
    }
}

impl<W: Window> DcPse<W> {
    /// Order `r` with the given kernel and the radius rule ([`Support::Radius`]); set
    /// [`DcPse::support`] for supports by count.
    pub fn with_profile(order: usize, profile: Profile<W>) -> Result<Self> {
        if order == 0 || order > 8 {
            return Err(Error::param("order", format!("must be between 1 and 8, got {order}")));
        }
        Ok(DcPse {
            order,
            profile,
            support: Support::Radius,
            max_condition: 1e10,
            fallback: SupportFallback::Fail,
            quality: Quality::ConditionOnly,
        })
    }

    /// The same method with another support rule.
    pub fn with_support(mut self, support: Support) -> Self {
        self.support = support;
        self
    }

    /// The largest basis size of `ops` at this order (within one set or across two).
    fn largest_basis<const D: usize, O: Operator<D>>(&self, ops: &[O], form: Form) -> Result<usize>
    where
        Const<D>: SpaceDim<D>,
    {
        if ops.is_empty() {
            return Err(Error::param("operators", "no operator requested"));
        }
        let mut m = 0;
        for o in ops {
            m = m.max(basis_for::<D>(o.name(), o.degree(), self.order, form == Form::WithinSet)?.len());
        }
        Ok(m)
    }

    /// The neighbour count `k` of count-based supports for `ops` (`None` in the radius rule).
    pub(crate) fn support_count<const D: usize, O: Operator<D>>(&self, ops: &[O]) -> Result<Option<usize>>
    where
        Const<D>: SpaceDim<D>,
    {
        let m = self.largest_basis(ops, Form::WithinSet)?;
        Ok(self.count_rule::<D>(m, usize::MAX, 1)?.map(|r| r.k))
    }

    /// The neighbour count of count-based supports for a largest basis of `m` monomials among
    /// `available` candidate neighbours (`N − 1` within one set, `N` across two). Checked before
    /// any search: a basis larger than what the set can determine is refused at once; with a
    /// fallback, a default count beyond the set takes every other particle.
    fn count_rule<const D: usize>(&self, m: usize, available: usize, targets: usize) -> Result<Option<CountRule>>
    where
        Const<D>: SpaceDim<D>,
    {
        // Every particle is short when the basis exceeds the set: the lowest one is reported, at
        // once, before any search.
        if m > available && targets > 0 {
            return Err(Error::TooFewNeighbors { particle: 0, found: available, needed: m });
        }
        match self.support {
            Support::Radius => Ok(None),
            Support::Count { neighbors, tie } => {
                let mut k = neighbors.unwrap_or_else(|| default_count(D, m));
                if k < m {
                    return Err(Error::param(
                        "neighbors",
                        format!("a support of {k} neighbours cannot determine a basis of {m} monomials"),
                    ));
                }
                if k > available && targets > 0 {
                    if self.fallback == SupportFallback::Fail {
                        return Err(Error::param(
                            "neighbors",
                            format!("a support of {k} neighbours needs more than the {available} particles available"),
                        ));
                    }
                    k = available;
                }
                Ok(Some(CountRule { k, tie }))
            }
        }
    }

    fn fallback_params(&self) -> Result<Option<(Real, usize, usize)>> {
        let (factor, max_rounds, min_order) = match self.fallback {
            SupportFallback::Fail => return Ok(None),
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
        Ok(Some((factor, max_rounds, min_order)))
    }

    /// The order of the particles in which the search of [`DcPse::supports`] for `ops` visits
    /// them ([`search_order`](crate::neighbors::search_order) with this approximation's
    /// neighbour count; the curve's order, [`curve_order`](crate::neighbors::curve_order), in
    /// the radius rule): `order[i]` is the particle to put at place `i`. A caller that
    /// reorders its set so once
    /// ([`ParticleSet::reordered`](crate::particles::ParticleSet::reordered)) and computes on
    /// it gets the same stencils (to rounding), faster; `aniso-particles derive` does so and
    /// puts its per-particle results back. Fails as [`DcPse::supports`] does on a basis larger
    /// than the set, and on a non-finite position.
    pub fn search_order<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
    ) -> Result<Vec<usize>>
    where
        Const<D>: SpaceDim<D>,
    {
        Ok(self.search_order_in(set, ops, false)?.0)
    }

    /// [`DcPse::search_order`] with the search's cell list over the set put in that order
    /// ([`search_order_with_cells`](crate::neighbors::search_order_with_cells); `None` in the
    /// radius rule and where the search takes a kd-tree or the curve): what
    /// [`DcPse::values_searched_with`] takes for the reordered set, saving its search the binning
    /// of the set a second time.
    #[allow(clippy::type_complexity)]
    pub fn search_order_with_cells<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
    ) -> Result<(Vec<usize>, Option<CellList<D>>)>
    where
        Const<D>: SpaceDim<D>,
    {
        self.search_order_in(set, ops, true)
    }

    /// The search order of `set` for `ops`, and with `keep` the cell list put in that order.
    #[allow(clippy::type_complexity)]
    fn search_order_in<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        keep: bool,
    ) -> Result<(Vec<usize>, Option<CellList<D>>)>
    where
        Const<D>: SpaceDim<D>,
    {
        let m = self.largest_basis(ops, Form::WithinSet)?;
        match self.count_rule::<D>(m, set.len().saturating_sub(1), set.len())? {
            Some(rule) => crate::neighbors::search_order_in(set.positions(), set.metrics(), rule.k, keep),
            None => Ok((crate::neighbors::curve_order(set.positions()), None)),
        }
    }

    /// The derivatives `ops` of the field `u` (one value per particle of `set`): one column per
    /// operator, in the order of `ops`, each in the particles' order. The values of
    /// [`DcPse::stencils`] then [`StencilSet::apply_all`] (to rounding: a sum visits the
    /// neighbours in another order), for a caller that needs the values, not the stencils. The
    /// set is searched, built and applied in its search order ([`DcPse::search_order`]), and only
    /// the values are put back: neighbours sit in nearby memory, the search finds every row in
    /// order, the stencils are never permuted, and neither they nor the supports are ever held
    /// whole ([`DcPse::values_searched`]).
    /// Measured against the two stages (∂x, order 2, circles; 10⁶ particles in 2D, 3·10⁵ in 3D;
    /// medians of 5 in one run, before the blocks of `values_from`): 0.64× the time on a
    /// shuffled jittered grid, 0.70× on uniform random points, 0.79× on a shuffled jittered 3D
    /// grid, 0.82× on 3D clusters, 0.94× on a jittered grid given row by row. The fields of `set`
    /// are not copied. Where any error arises (a stencil that cannot be
    /// built, a non-finite value of `u`), the run repeats in the set's own order, so that the
    /// error names the lowest particle as [`DcPse::stencils`] names it; that costs the build twice.
    pub fn derivatives<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        u: &[Real],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<Vec<Vec<Real>>>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("field (one value per particle)", set.len(), u.len())?;
        let in_place = || self.stencils(set, ops, periodic)?.apply_all(u);
        let values = |s: &ParticleSet<D, M>, v: &[Real], cells| {
            Ok::<_, Error>(self.values_searched_with(s, ops, v, periodic, cells)?.0)
        };
        let (order, cells) = match self.search_order_with_cells(set, ops) {
            Ok(found) => found,
            Err(_) => return in_place(),
        };
        if order.iter().enumerate().all(|(i, &p)| i == p) {
            return values(set, u, cells).or_else(|_| in_place());
        }
        let sorted = set.gathered(&order);
        let us: Vec<Real> = order.par_iter().with_min_len(4096).map(|&p| u[p]).collect();
        let Ok(columns) = values(&sorted, &us, cells) else {
            return in_place();
        };
        Ok(columns
            .into_iter()
            .map(|c| {
                let mut back = vec![0.0; c.len()];
                for (&p, v) in order.iter().zip(c) {
                    back[p] = v;
                }
                back
            })
            .collect())
    }

    /// The values of the stencils [`DcPse::stencils_from`] builds on `supports`, applied to the
    /// field `u` (one column per operator, in the order of `ops`), with the stencils'
    /// diagnostics: what a caller that needs the derivatives and not the stencils asks for
    /// ([`DcPse::derivatives`] calls it on the set in its search order). Sets of more than
    /// 32 768 particles are built and applied in blocks of that many rows, each block's stencils
    /// given back to a spare that the next block fills: the weights of the whole set (120 MB for
    /// a 2D order-2 gradient of 10⁶ particles, first touched page by page) are never allocated,
    /// and a block's weights are read by the apply while they are still in the cache. Every row
    /// is the row [`DcPse::stencils_from`] builds (a row depends on its own support only; the
    /// fallback's re-queries share one search structure over the set), so the values are those
    /// of [`StencilSet::apply_all`] on its stencils, bit for bit, and so are the diagnostics.
    /// The set is taken in its given order: one whose order is not local (see
    /// [`DcPse::search_order`]) is built, but slower than by [`DcPse::stencils_from`].
    pub fn values_from<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        supports: CountedList,
        ops: &[O],
        u: &[Real],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<(Vec<Vec<Real>>, Diagnostics)>
    where
        Const<D>: SpaceDim<D>,
    {
        let n = set.len();
        check_len("field (one value per particle)", n, u.len())?;
        check_len("support rows (one per particle)", n, supports.list.len())?;
        check_len("support radii (one per particle)", n, supports.radius.len())?;
        if n <= VALUE_BLOCK {
            let st = self.stencils_from(set, supports, ops, periodic)?;
            let values = st.apply_all(u)?;
            return Ok((values, st.diagnostics));
        }
        let mut spare = Spare::default();
        let search = OnceCell::new();
        let mut acc = Accumulated::new(n, ops.len());
        for lo in (0..n).step_by(VALUE_BLOCK) {
            let hi = (lo + VALUE_BLOCK).min(n);
            let mut radius = spare.real_room(hi - lo);
            radius.extend_from_slice(&supports.radius[lo..hi]);
            let block = CountedList { list: supports.list.rows_range(lo, hi, &mut spare), radius };
            self.block_values(set, lo, block, ops, u, periodic, &search, &mut spare, &mut acc)?;
        }
        Ok((acc.values, acc.diag))
    }

    /// The rows `lo..lo + block.len()` of [`DcPse::values_from`]: built on `block`, applied to
    /// `u`, their values and diagnostics appended to `acc`, their buffers given back to `spare`.
    #[allow(clippy::too_many_arguments)]
    fn block_values<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        lo: usize,
        block: CountedList,
        ops: &[O],
        u: &[Real],
        periodic: Option<&PeriodicBox<D>>,
        search: &OnceCell<ReSearch<D>>,
        spare: &mut Spare,
        acc: &mut Accumulated,
    ) -> Result<()>
    where
        Const<D>: SpaceDim<D>,
    {
        let hi = lo + block.list.len();
        acc.targets.clear();
        acc.targets.extend(lo..hi);
        let st = self.rows_from(set, Some(&acc.targets), block, ops, periodic, search, spare)?;
        for (all, s) in acc.values.iter_mut().zip(&st.stencils) {
            s.apply(u, &mut all[lo..hi])?;
        }
        let (diag, d) = (&mut acc.diag, &st.diagnostics);
        copy_in_parallel(&mut diag.support[lo..hi], &d.support);
        copy_in_parallel(&mut diag.condition[lo..hi], &d.condition);
        copy_in_parallel(&mut diag.radius[lo..hi], &d.radius);
        for (all, m) in diag.moments.iter_mut().zip(&d.moments) {
            all.extend_from_slice(m);
        }
        if lo == 0 {
            diag.moment_degree.clone_from(&d.moment_degree);
            diag.basis_sizes.clone_from(&d.basis_sizes);
        }
        diag.widened.extend(d.widened.iter().map(|&(p, f)| (p + lo, f)));
        diag.lowered.extend(d.lowered.iter().map(|&(p, o)| (p + lo, o)));
        spare.keep(st);
        Ok(())
    }

    /// [`DcPse::supports`] then [`DcPse::values_from`] in one pass, with the seconds each stage
    /// took: the supports are searched a wave of rows at a time, and every wave is built and
    /// applied while its rows are in the cache, so the neighbour list of the whole set is never
    /// held (`aniso-particles derive`, ∂x at order 2 on 10⁶ 2D particles: peak RSS 251 → 185 MB,
    /// page faults 90 500 → 82 000 against the two stages on the same waves of the search). The same
    /// values and diagnostics as the two stages, bit for bit. The set is searched in its given
    /// order: put it in its search order ([`DcPse::search_order`]) first. Where any error
    /// arises, the two stages run instead, so that the error is theirs.
    pub fn values_searched<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        u: &[Real],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<(Vec<Vec<Real>>, Diagnostics, StageTimes)>
    where
        Const<D>: SpaceDim<D>,
    {
        self.values_searched_with(set, ops, u, periodic, None)
    }

    /// [`DcPse::values_searched`] through `cells`, a cell list over the positions of `set` in
    /// their order (as [`DcPse::search_order_with_cells`] gives it for the set put in its search
    /// order), instead of one it bins itself; the same values and diagnostics. Fails when `cells`
    /// is not over the set's positions in their order.
    pub fn values_searched_with<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        u: &[Real],
        periodic: Option<&PeriodicBox<D>>,
        cells: Option<CellList<D>>,
    ) -> Result<(Vec<Vec<Real>>, Diagnostics, StageTimes)>
    where
        Const<D>: SpaceDim<D>,
    {
        if let Some(cl) = &cells
            && !(cl.in_order() && cl.sorted().1 == set.positions())
        {
            return Err(Error::param(
                "cells",
                format!("the cell list is not over the {} positions of the set in their order", set.len()),
            ));
        }
        let n = set.len();
        let stages = || {
            let t = Instant::now();
            let supports = self.supports(set, ops, periodic)?;
            let search = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let (values, diag) = self.values_from(set, supports, ops, u, periodic)?;
            Ok((values, diag, StageTimes { search, build: t.elapsed().as_secs_f64() }))
        };
        let rule =
            self.largest_basis(ops, Form::WithinSet).and_then(|m| self.count_rule::<D>(m, n.saturating_sub(1), n));
        let Ok(Some(rule)) = rule else {
            return stages();
        };
        if n <= VALUE_BLOCK || u.len() != n {
            return stages();
        }
        let t = Instant::now();
        let mut build = 0.0;
        let mut spare = Spare::default();
        let search = OnceCell::new();
        let mut acc = Accumulated::new(n, ops.len());
        let fused = NeighborList::by_count_waves(set, rule, periodic, cells, |lo, wave| {
            let t = Instant::now();
            let block = wave.to_list(n, &mut spare);
            let r = self.block_values(set, lo, block, ops, u, periodic, &search, &mut spare, &mut acc);
            build += t.elapsed().as_secs_f64();
            r
        });
        if fused.is_err() {
            return stages();
        }
        let search = t.elapsed().as_secs_f64() - build;
        Ok((acc.values, acc.diag, StageTimes { search, build }))
    }

    /// The supports [`DcPse::stencils`] builds `ops` on (before any fallback grows some): every
    /// particle's neighbour list and the radius `R_p` (in its reference units) on which its
    /// kernel's cut-off sits. A stage of its own: for users who need only the neighbourhoods, and
    /// for timing the search apart from the build ([`DcPse::stencils_from`]).
    pub fn supports<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        self.supports_in(set, ops, periodic, &mut Spare::default())
    }

    /// [`DcPse::supports`] with the large arrays of the list drawn from `spare`.
    fn supports_in<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
        spare: &mut Spare,
    ) -> Result<CountedList>
    where
        Const<D>: SpaceDim<D>,
    {
        let m = self.largest_basis(ops, Form::WithinSet)?;
        match self.count_rule::<D>(m, set.len().saturating_sub(1), set.len())? {
            None => {
                let rc = self.profile.cutoff();
                let list = NeighborList::gather(set, rc, periodic)?;
                let mut radius = spare.real_room(list.len());
                radius.resize(list.len(), rc);
                Ok(CountedList { radius, list })
            }
            Some(rule) => NeighborList::by_count_in(set, rule, periodic, None, spare),
        }
    }

    /// Builds every particle's support by the support rule, and the stencils of `ops`
    /// ([`DcPse::supports`], then [`DcPse::stencils_from`]).
    pub fn stencils<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        self.stencils_reusing(set, ops, periodic, &mut Spare::default())
    }

    /// [`DcPse::stencils`] filling the buffers `spare` holds (from stencil sets given back with
    /// [`Spare::keep`]) instead of fresh memory: the same stencils, without the page faults of a
    /// fresh build's large arrays. For a time stepper or an organizer that rebuilds at every stage
    /// ([`crate::spare`]).
    pub fn stencils_reusing<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
        spare: &mut Spare,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        if let Some(st) = self.stencils_along_curve(set, ops, periodic, spare) {
            return Ok(st);
        }
        let supports = self.supports_in(set, ops, periodic, spare)?;
        self.stencils_from_in(set, supports, ops, periodic, spare)
    }

    /// The supports by count and the stencils of a set whose order is not local, both along one
    /// space-filling curve: the curve computed once, the list searched in its order and built on
    /// as it is (the two stages apart put the rows back in the particles' order and gather them
    /// again: measured 0.19 s of a 1.25 s build of 10⁶ shuffled 2D points), the stencils put in
    /// the particles' order once at the end. The rows and weights are those of
    /// [`DcPse::supports`] then [`DcPse::stencils_from`] bit for bit (a row does not depend on
    /// the order the particles are visited in). `None` where that path does not apply (the
    /// radius rule, small or local sets) or meets any error: the two stages then run and report
    /// the error of the lowest particle (an error costs the search and the build twice).
    fn stencils_along_curve<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
        spare: &mut Spare,
    ) -> Option<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        let n = set.len();
        if n < SPATIAL_MIN {
            return None;
        }
        let m = self.largest_basis(ops, Form::WithinSet).ok()?;
        let rule = self.count_rule::<D>(m, n - 1, n).ok()??;
        let order = spatial_order(set.positions())?;
        let along = NeighborList::by_count_in(set, rule, periodic, Some(&order), spare).ok()?;
        let st = self.rows_from(set, Some(&order), along, ops, periodic, &OnceCell::new(), spare).ok()?;
        Some(st.rows_permuted(&order, spare))
    }

    /// The stencils of `ops` on given supports (from [`DcPse::supports`], or any list with the
    /// radius of every row), with the fallback policy for particles whose system cannot be solved.
    pub fn stencils_from<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        supports: CountedList,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        self.stencils_from_in(set, supports, ops, periodic, &mut Spare::default())
    }

    /// [`DcPse::stencils_from`] with the large arrays drawn from `spare`.
    fn stencils_from_in<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        supports: CountedList,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
        spare: &mut Spare,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("support rows (one per particle)", set.len(), supports.list.len())?;
        let n = set.len();
        // Rows built in an order along a space-filling curve, so that consecutive systems read
        // nearby particles (measured: the build of 10⁶ random points 2× faster than in their
        // given order), unless the given order is local already; every row is the same whatever
        // the order. An error is that of the lowest particle: where the curve's order meets one,
        // the build runs in the given order.
        if n >= SPATIAL_MIN
            && supports.list.n_sources() == n
            && supports.radius.len() == n
            && let Some(order) = spatial_order(set.positions())
        {
            let permuted = CountedList {
                list: supports.list.rows_in(&order, spare),
                radius: order.iter().map(|&p| supports.radius[p]).collect(),
            };
            if let Ok(st) = self.rows_from(set, Some(&order), permuted, ops, periodic, &OnceCell::new(), spare) {
                spare.keep_list(Arc::new(supports.list));
                return Ok(st.rows_permuted(&order, spare));
            }
        }
        self.rows_from(set, None, supports, ops, periodic, &OnceCell::new(), spare)
    }

    /// The stencils of the particles `targets` of `set` (row `i` is particle `targets[i]`; `None`:
    /// every particle) on their given supports (columns: the whole set), with the fallback
    /// policy.
    fn rows_from<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        targets: Option<&[usize]>,
        supports: CountedList,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
        search: &OnceCell<ReSearch<D>>,
        spare: &mut Spare,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        // `rows` targets among `n` sources (all of the set); `at(i)` is row `i`'s particle.
        let (n, rows) = (set.len(), supports.list.len());
        check_len("support rows (one per target)", targets.map_or(n, <[usize]>::len), rows)?;
        let at = |i: usize| targets.map_or(i, |t| t[i]);
        check_len("support sources", n, supports.list.n_sources())?;
        check_len("support radii (one per row)", rows, supports.radius.len())?;
        let m = self.largest_basis(ops, Form::WithinSet)?;
        let rule = self.count_rule::<D>(m, n.saturating_sub(1), rows)?;
        let fallback = self.fallback_params()?;
        let rc = self.profile.cutoff();
        let mut sup = Supports { list: Arc::new(supports.list), radius: supports.radius };
        // Targets that are a range of the set (the blocks of `values_from`) are read in place.
        let range =
            targets.filter(|t| !t.is_empty() && t.windows(2).all(|w| w[1] == w[0] + 1)).map(|t| t[0]..t[0] + t.len());
        let (t_pos, t_met): (Vec<[Real; D]>, Vec<M>) = match (targets, &range) {
            (Some(t), None) => {
                (t.iter().map(|&p| set.positions()[p]).collect(), t.iter().map(|&p| set.metrics()[p]).collect())
            }
            _ => (Vec::new(), Vec::new()),
        };
        let all = match (targets, range) {
            (Some(_), Some(r)) => {
                Targets { positions: &set.positions()[r.clone()], metrics: &set.metrics()[r], ids: targets }
            }
            (Some(_), None) => Targets { positions: &t_pos, metrics: &t_met, ids: targets },
            (None, _) => Targets { positions: set.positions(), metrics: set.metrics(), ids: None },
        };
        let finish = |mut st: StencilSet| {
            if let Some(t) = targets {
                let rows_of: Arc<[u32]> = t.iter().map(|&p| p as u32).collect();
                for s in &mut st.stencils {
                    s.set_rows_of(Arc::clone(&rows_of));
                }
            }
            st
        };
        let Some((factor, max_rounds, min_order)) = fallback else {
            let mut st =
                self.assemble(&all, &sup, set.positions(), ops, Form::WithinSet, periodic, OnFailure::Stop, spare)?.0;
            spare.keep_reals(std::mem::replace(&mut st.diagnostics.radius, sup.radius));
            return Ok(finish(st));
        };
        // The search structure for re-queries, built once, when the first particle needs one
        // (a set whose every system solves needs none: building it anyway was 5 % of the build
        // of 10⁶ particles); widening re-queries only the particles it grows. A caller that
        // builds a set's rows block by block passes the same cell to every block.
        let search_structure = || -> Result<&ReSearch<D>> {
            if let Some(s) = search.get() {
                return Ok(s);
            }
            let s = match rule {
                None => ReSearch::Radius(AutoSearch::for_queries(set.positions(), set.metrics(), rc)?),
                Some(r) => ReSearch::Count(
                    AutoSearch::for_count(set.positions(), set.metrics(), |i| set.positions()[i], r.k)?,
                    r,
                ),
            };
            Ok(search.get_or_init(|| s))
        };
        // Grows the supports of `ids` (sorted) by `factor`: the radius, or the neighbour count.
        let mut scale = vec![1.0; rows];
        let grow = |sup: &mut Supports, ids: &[usize], scale: &mut [Real], spare: &mut Spare| -> Result<()> {
            let mut rows = vec![Vec::new(); ids.len()];
            let mut radii = vec![0.0; ids.len()];
            match search_structure()? {
                ReSearch::Radius(s) => {
                    let grown: Vec<M> = ids.iter().map(|&p| set.metrics()[at(p)].scaled(scale[p] * factor)).collect();
                    let particles: Vec<usize> = ids.iter().map(|&p| at(p)).collect();
                    rows = NeighborList::gather_subset(s, set, &particles, &grown, rc, periodic)?;
                    // A metric scaled by f with cut-off r_c is the metric with radius f r_c.
                    for (i, &p) in ids.iter().enumerate() {
                        radii[i] = rc * scale[p] * factor;
                    }
                }
                ReSearch::Count(s, r) => {
                    // One search per distinct count (ids that entered the fallback in different
                    // rounds have grown by different factors).
                    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
                    for (i, &p) in ids.iter().enumerate() {
                        let k = ((r.k as Real * scale[p] * factor).ceil() as usize).clamp(r.k, n - 1);
                        match groups.iter_mut().find(|g| g.0 == k) {
                            Some(g) => g.1.push(i),
                            None => groups.push((k, vec![i])),
                        }
                    }
                    for (k, members) in groups {
                        let sub: Vec<usize> = members.iter().map(|&i| at(ids[i])).collect();
                        let mets: Vec<M> = sub.iter().map(|&p| set.metrics()[p]).collect();
                        let c =
                            NeighborList::by_count_subset(s, set, &sub, &mets, CountRule { k, tie: r.tie }, periodic)?;
                        for (j, &i) in members.iter().enumerate() {
                            rows[i] = c.list.row(j).to_vec();
                            radii[i] = c.radius[j];
                        }
                    }
                }
            }
            sup.list = Arc::new(sup.list.with_rows_replaced_in(ids, &rows, spare)?);
            for (i, &p) in ids.iter().enumerate() {
                sup.radius[p] = radii[i];
                scale[p] *= factor;
            }
            Ok(())
        };
        // In the radius rule, particles short of m + 2 neighbours are widened before the build.
        if rule.is_none() {
            let reachable = (m + 2).min(n.saturating_sub(1));
            for _ in 0..max_rounds {
                let short: Vec<usize> = (0..rows).filter(|&p| sup.list.row(p).len() < reachable).collect();
                if short.is_empty() {
                    break;
                }
                grow(&mut sup, &short, &mut scale, spare)?;
            }
        }
        // Build; grow what failed and build those rows again, round by round; then lower their
        // order one step at a time on the grown supports.
        let (mut out, mut left) =
            self.assemble(&all, &sup, set.positions(), ops, Form::WithinSet, periodic, OnFailure::Collect, spare)?;
        let mut order = self.order;
        let mut round = 0;
        while !left.is_empty() {
            if round < max_rounds {
                round += 1;
                grow(&mut sup, &left, &mut scale, spare)?;
            } else if order > min_order {
                order -= 1;
            } else {
                // Nothing left to try: the error of the lowest particle left.
                let ids = [at(left[0])];
                let one = Supports {
                    list: Arc::new(NeighborList::from_rows(&[sup.list.row(left[0]).to_vec()], n)?),
                    radius: vec![sup.radius[left[0]]],
                };
                let t = Targets {
                    positions: &[set.positions()[ids[0]]],
                    metrics: &[set.metrics()[ids[0]]],
                    ids: Some(&ids),
                };
                DcPse { order, ..*self }.assemble(
                    &t,
                    &one,
                    set.positions(),
                    ops,
                    Form::WithinSet,
                    periodic,
                    OnFailure::Stop,
                    &mut Spare::default(),
                )?;
                return Err(Error::param("fallback", format!("particle {}: no stencil after widening", ids[0])));
            }
            let rows: Vec<Vec<u32>> = left.iter().map(|&p| sup.list.row(p).to_vec()).collect();
            let sub = Supports {
                list: Arc::new(NeighborList::from_rows(&rows, n)?),
                radius: left.iter().map(|&p| sup.radius[p]).collect(),
            };
            let positions: Vec<[Real; D]> = left.iter().map(|&p| set.positions()[at(p)]).collect();
            let metrics: Vec<M> = left.iter().map(|&p| set.metrics()[at(p)]).collect();
            let left_ids: Vec<usize> = left.iter().map(|&p| at(p)).collect();
            let t = Targets { positions: &positions, metrics: &metrics, ids: Some(&left_ids) };
            let (st, failed) = DcPse { order, ..*self }.assemble(
                &t,
                &sub,
                set.positions(),
                ops,
                Form::WithinSet,
                periodic,
                OnFailure::Collect,
                &mut Spare::default(),
            )?;
            out = out.merged(Arc::clone(&sup.list), &left, &st, &failed, spare);
            if order < self.order {
                out.diagnostics.lowered.extend(
                    left.iter().enumerate().filter(|(i, _)| failed.binary_search(i).is_err()).map(|(_, &p)| (p, order)),
                );
            }
            left = failed.iter().map(|&i| left[i]).collect();
        }
        out.diagnostics.lowered.sort_unstable();
        out.diagnostics.widened = scale.iter().enumerate().filter(|(_, s)| **s > 1.0).map(|(p, s)| (p, *s)).collect();
        spare.keep_reals(std::mem::replace(&mut out.diagnostics.radius, sup.radius));
        Ok(finish(out))
    }

    /// Stencils of `ops` within one set on a given neighbour list (one row per particle). In the
    /// radius rule the kernel is the metric's; with supports by count each row's kernel is scaled
    /// to the row: `R_p = (1 + δ) max_q |G_p (x_p − x_q)|`.
    pub fn stencils_on<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        list: Arc<NeighborList>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("neighbour list rows", set.len(), list.len())?;
        check_len("neighbour list sources", set.len(), list.n_sources())?;
        let radius = self.row_radii(set.positions(), set.metrics(), set.positions(), &list, periodic);
        let sup = Supports { list, radius };
        let t = Targets { positions: set.positions(), metrics: set.metrics(), ids: None };
        let mut st = self
            .assemble(
                &t,
                &sup,
                set.positions(),
                ops,
                Form::WithinSet,
                periodic,
                OnFailure::Stop,
                &mut Spare::default(),
            )?
            .0;
        st.diagnostics.radius = sup.radius;
        Ok(st)
    }

    /// Stencils of the particles `targets` of `set` only (sorted, distinct), their supports
    /// searched among all of `set`: row `i` is particle `targets[i]`, the columns are the whole
    /// set, and [`Stencil::apply`] takes a field on the whole set ([`Stencil::rows_of`] says
    /// which particle each row is). What a rank of a distributed run builds: the rows of the
    /// particles it owns, on its own particles and the ghosts of its neighbours
    /// ([`dist`](crate::dist)). Rows, supports and weights are bitwise those that
    /// [`DcPse::stencils`] gives these particles in a set that holds every particle their
    /// supports reach, numbered in the same order. The fallback policy applies, its widened
    /// supports searched among all of `set` as well: a caller that holds only the particles
    /// near its rows checks every row's radius ([`Diagnostics::radius`]) against what it holds,
    /// as [`dist::stencils`](crate::dist::stencils) does. Diagnostics are by row.
    pub fn stencils_of<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        targets: &[usize],
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        if let Some(w) = targets.windows(2).find(|w| w[0] >= w[1]) {
            return Err(Error::param("targets", format!("must be sorted and distinct: {} before {}", w[0], w[1])));
        }
        if let Some(&p) = targets.last().filter(|&&p| p >= set.len()) {
            return Err(Error::param("targets", format!("particle {p} of a set of {}", set.len())));
        }
        let m = self.largest_basis(ops, Form::WithinSet)?;
        // Built along a space-filling curve (as in [`DcPse::stencils_from`]), rows put back after.
        let at: Vec<[Real; D]> = if targets.len() >= SPATIAL_MIN {
            targets.iter().map(|&p| set.positions()[p]).collect()
        } else {
            Vec::new()
        };
        if targets.len() >= SPATIAL_MIN
            && let Some(seq) = spatial_order(&at)
        {
            let ordered: Vec<usize> = seq.iter().map(|&i| targets[i]).collect();
            if let Ok(st) = self.rows_of_targets(set, &ordered, m, ops, periodic) {
                return Ok(st.rows_permuted(&seq, &mut Spare::default()));
            }
        }
        self.rows_of_targets(set, targets, m, ops, periodic)
    }

    /// [`DcPse::stencils_of`] for targets in any order (distinct), row `i` for `targets[i]`.
    fn rows_of_targets<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        set: &ParticleSet<D, M>,
        targets: &[usize],
        m: usize,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        let metrics: Vec<M> = targets.iter().map(|&p| set.metrics()[p]).collect();
        let supports = match self.count_rule::<D>(m, set.len().saturating_sub(1), targets.len())? {
            None => {
                let rc = self.profile.cutoff();
                let search = AutoSearch::for_queries(set.positions(), &metrics, rc)?;
                let r = NeighborList::gather_subset(&search, set, targets, &metrics, rc, periodic)?;
                CountedList { list: NeighborList::from_rows(&r, set.len())?, radius: vec![rc; targets.len()] }
            }
            Some(rule) => {
                let search = AutoSearch::for_count(set.positions(), &metrics, |i| set.positions()[targets[i]], rule.k)?;
                NeighborList::by_count_subset(&search, set, targets, &metrics, rule, periodic)?
            }
        };
        self.rows_from(set, Some(targets), supports, ops, periodic, &OnceCell::new(), &mut Spare::default())
    }

    /// The kernel radius of every row of a given list: `r_c` in the radius rule, the row's
    /// farthest reference distance (times `1 + δ`) with supports by count.
    fn row_radii<const D: usize, M: Kernel<D>>(
        &self,
        targets: &[[Real; D]],
        metrics: &[M],
        sources: &[[Real; D]],
        list: &NeighborList,
        periodic: Option<&PeriodicBox<D>>,
    ) -> Vec<Real>
    where
        Const<D>: SpaceDim<D>,
    {
        match self.support {
            Support::Radius => vec![self.profile.cutoff(); list.len()],
            Support::Count { tie, .. } => (0..list.len())
                .map(|p| {
                    let far = list
                        .row(p)
                        .iter()
                        .map(|&q| {
                            let mut dx: [Real; D] = std::array::from_fn(|k| targets[p][k] - sources[q as usize][k]);
                            if let Some(b) = periodic {
                                dx = b.min_image(dx);
                            }
                            metrics[p].to_reference(&Vector::<D>::from(dx)).norm()
                        })
                        .fold(0.0, Real::max);
                    if far > 0.0 { far * (1.0 + tie) } else { 1.0 }
                })
                .collect(),
        }
    }

    /// Rectangular stencils evaluating `ops` at target points (with their own metrics) from the
    /// values on `sources`; with [`Derivative::interpolation`](super::Derivative::interpolation) this is DC-PSE interpolation
    /// (METHOD §4.4). The supports follow the support rule (by count: the nearest sources in each
    /// target's metric).
    pub fn cross_stencils<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("target metrics", targets.len(), target_metrics.len())?;
        let m = self.largest_basis(ops, Form::Cross)?;
        let sup = match self.count_rule::<D>(m, sources.len(), targets.len())? {
            None => {
                let rc = self.profile.cutoff();
                let list = NeighborList::cross(targets, target_metrics, sources, rc, periodic)?;
                Supports { radius: vec![rc; list.len()], list: Arc::new(list) }
            }
            Some(rule) => {
                let c = NeighborList::cross_by_count(targets, target_metrics, sources, rule, periodic)?;
                Supports { list: Arc::new(c.list), radius: c.radius }
            }
        };
        let t = Targets { positions: targets, metrics: target_metrics, ids: None };
        let mut st =
            self.assemble(&t, &sup, sources, ops, Form::Cross, periodic, OnFailure::Stop, &mut Spare::default())?.0;
        st.diagnostics.radius = sup.radius;
        Ok(st)
    }

    /// Rectangular stencils on a given cross-set list (kernel radii as in [`DcPse::stencils_on`]).
    pub fn cross_stencils_on<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        targets: &[[Real; D]],
        target_metrics: &[M],
        sources: &[[Real; D]],
        list: Arc<NeighborList>,
        ops: &[O],
        periodic: Option<&PeriodicBox<D>>,
    ) -> Result<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        check_len("target metrics", targets.len(), target_metrics.len())?;
        check_len("neighbour list rows", targets.len(), list.len())?;
        check_len("neighbour list sources", sources.len(), list.n_sources())?;
        let radius = self.row_radii(targets, target_metrics, sources, &list, periodic);
        let sup = Supports { list, radius };
        let t = Targets { positions: targets, metrics: target_metrics, ids: None };
        let mut st =
            self.assemble(&t, &sup, sources, ops, Form::Cross, periodic, OnFailure::Stop, &mut Spare::default())?.0;
        st.diagnostics.radius = sup.radius;
        Ok(st)
    }

    /// Builds the stencils of `ops` for `targets` on their supports. Returns the stencil set and,
    /// with [`OnFailure::Collect`], the (local, sorted) indices of the targets whose system could
    /// not be solved (their rows are zero).
    #[allow(clippy::too_many_arguments)]
    fn assemble<const D: usize, M: Kernel<D>, O: Operator<D>>(
        &self,
        targets: &Targets<'_, D, M>,
        sup: &Supports,
        sources: &[[Real; D]],
        ops: &[O],
        form: Form,
        periodic: Option<&PeriodicBox<D>>,
        on_failure: OnFailure,
        spare: &mut Spare,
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
        let within_set = form == Form::WithinSet;
        let collect_failures = on_failure == OnFailure::Collect;
        // One basis per distinct degree; the operators of a degree share its factorization.
        let mut degrees: Vec<usize> = ops.iter().map(|o| o.degree()).collect();
        degrees.sort_unstable();
        degrees.dedup();
        degrees.reverse();
        let mut groups = Vec::new();
        for &deg in &degrees {
            let members: Vec<usize> = (0..ops.len()).filter(|&i| ops[i].degree() == deg).collect();
            let basis = basis_for::<D>(ops[members[0]].name(), deg, self.order, within_set)?;
            let compiled: Vec<CompiledOperator> = members
                .iter()
                .map(|&i| {
                    compile(&ops[i].multi_indices(), &basis, within_set)
                        .map_err(|e| Error::param("operator", format!("{}: {e}", ops[i].name())))
                })
                .collect::<Result<_>>()?;
            // The first degree the stencils do not reproduce: its moments are the leading error
            // term (METHOD §9).
            let residual = Basis::<D>::graded(basis.max_degree() + 1, basis.max_degree() + 1)?;
            let k_res = basis.max_degree() + 1;
            groups.push((basis, members, compiled, residual, k_res, deg));
        }
        // The coefficients of constant operators, asked for once; variable ones per particle.
        let n_coef: Vec<usize> = ops.iter().map(|o| o.multi_indices().len()).collect();
        let mut constant: Vec<Option<Vec<Real>>> = Vec::with_capacity(ops.len());
        for (i, o) in ops.iter().enumerate() {
            constant.push(if o.is_constant() {
                let mut c = vec![0.0; n_coef[i]];
                o.coefficients(&[0.0; D], &mut c);
                if let Some(v) = c.iter().find(|v| !v.is_finite()) {
                    return Err(Error::param("operator", format!("{}: coefficient {v} is not finite", o.name())));
                }
                Some(c)
            } else {
                None
            });
        }
        let coef_max = n_coef.iter().copied().max().unwrap_or(0);
        let check = self.quality == Quality::Moments;
        let mr_max = groups.iter().map(|g| g.3.len()).max().unwrap_or(0);
        let basis_sizes: Vec<usize> = groups.iter().map(|g| g.0.len()).collect();
        let m_max = basis_sizes.iter().copied().max().unwrap_or(0);
        let Targets { positions: targets, metrics, ids } = *targets;
        let global = |p: usize| ids.map_or(p, |ids| ids[p]);
        let list = &sup.list;
        let n = targets.len();
        check_len("supports", n, list.len())?;
        check_len("support radii", n, sup.radius.len())?;
        let offsets = list.offsets();
        let indices = list.indices();
        let rc = self.profile.cutoff();
        let rc2 = rc * rc;
        let window = *self.profile.window();

        // Outputs are allocated once and split into one disjoint slice per chunk of particles,
        // so every chunk writes its rows in place (no per-chunk buffers, no concatenation).
        let n_chunks = n.div_ceil(BUILD_CHUNK);
        let n_diag = if within_set { ops.len() } else { 0 };
        // From the spare when it holds buffers (zeroed in parallel), else zeroed by the allocator
        // (fresh pages, first touched by the threads that write them: measured 0.58 → 0.56 s for
        // the 2-thread build of 10⁶ particles against touching them here sequentially).
        let mut weights: Vec<Vec<Real>> = (0..ops.len()).map(|_| spare.reals(list.nnz())).collect();
        let mut diag: Vec<Vec<Real>> = (0..n_diag).map(|_| spare.reals(n)).collect();
        let mut support = spare.u32s(n);
        let mut condition = spare.reals(n);
        // Per operator: n × (number of degree-K monomials) moments, row by row.
        let mr_of: Vec<usize> = {
            let mut v = vec![0; ops.len()];
            for g in &groups {
                for &i in &g.1 {
                    v[i] = g.3.len();
                }
            }
            v
        };
        let mut moments: Vec<Vec<Real>> =
            (0..ops.len()).map(|i| if check { vec![0.0; n * mr_of[i]] } else { Vec::new() }).collect();
        struct Out<'a> {
            weights: Vec<&'a mut [Real]>,
            diag: Vec<&'a mut [Real]>,
            support: &'a mut [u32],
            condition: &'a mut [Real],
            moments: Vec<&'a mut [Real]>,
        }
        let mut outs: Vec<Out<'_>> = Vec::with_capacity(n_chunks);
        {
            let mut w_rest: Vec<&mut [Real]> = weights.iter_mut().map(|w| w.as_mut_slice()).collect();
            let mut d_rest: Vec<&mut [Real]> = diag.iter_mut().map(|d| d.as_mut_slice()).collect();
            let mut s_rest = support.as_mut_slice();
            let mut c_rest = condition.as_mut_slice();
            let mut m_rest: Vec<&mut [Real]> = moments.iter_mut().map(|m| m.as_mut_slice()).collect();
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
                let mut m_chunk = Vec::with_capacity(ops.len());
                for (i, r) in m_rest.iter_mut().enumerate() {
                    let len = if check { (hi - lo) * mr_of[i] } else { 0 };
                    let (head, tail) = std::mem::take(r).split_at_mut(len);
                    m_chunk.push(head);
                    *r = tail;
                }
                s_rest = st;
                c_rest = ct;
                outs.push(Out { weights: w_chunk, diag: d_chunk, support: sh, condition: ch, moments: m_chunk });
            }
        }

        // The lowest failing particle so far; the reported error is always the lowest one,
        // whatever the thread count.
        let first_fail = AtomicUsize::new(usize::MAX);
        let fail = |p: usize, e: Error| -> Error {
            first_fail.fetch_min(p, Ordering::Relaxed);
            e
        };
        let max_condition = self.max_condition;
        // Step 1 of a particle: its neighbours in reference coordinates and their row weights.
        let prepare = |p: usize, pr: &mut Prep<D>| -> Result<()> {
            let row = &indices[offsets[p]..offsets[p + 1]];
            // Reference coordinates scaled to the support: |ẑ| ≤ 1 on it, and the window reaches
            // its cut-off r_c on the support's edge.
            pr.p = p;
            pr.g_hat = metrics[p].frame() / sup.radius[p];
            let g_iso = pr.g_hat[(0, 0)];
            let xp = targets[p];
            pr.zs.clear();
            pr.wq.clear();
            pr.dxs.clear();
            for &q in row {
                let xq = &sources[q as usize];
                let mut dx: [Real; D] = std::array::from_fn(|k| xp[k] - xq[k]);
                if let Some(b) = periodic {
                    dx = b.min_image(dx);
                }
                if within_set && dx.iter().all(|&v| v == 0.0) {
                    let gp = global(p);
                    let (a, b) = (gp.min(q as usize), gp.max(q as usize));
                    return Err(Error::DuplicateParticles { first: a, second: b });
                }
                let z: [Real; D] = if M::ISOTROPIC {
                    std::array::from_fn(|k| dx[k] * g_iso)
                } else {
                    (pr.g_hat * Vector::<D>::from(dx)).into()
                };
                let z2: Real = z.iter().map(|v| v * v).sum();
                let w = window.sqrt_weight(rc2 * z2);
                // A user's window that goes negative (or NaN) inside the cut-off cannot weight a
                // least-squares row: say so, instead of a rank deficiency.
                if !(w >= 0.0 && w.is_finite()) {
                    return Err(Error::param(
                        "window",
                        format!(
                            "particle {}: √φ = {w} at squared reference distance {:.6e} of neighbour {q}; a window must be finite and non-negative up to the cut-off",
                            global(p),
                            rc2 * z2
                        ),
                    ));
                }
                pr.wq.push(w);
                pr.zs.push(z);
                if check {
                    pr.dxs.push(std::array::from_fn(|k| -dx[k]));
                }
            }
            Ok(())
        };
        // Step 2 of one particle: its systems factorized and solved, its rows written.
        let finish_one =
            |pr: &Prep<D>, out: &mut Out<'_>, s: &mut Scratch, failed: &mut Vec<usize>, lo: usize| -> Result<()> {
                let p = pr.p;
                let nq = pr.wq.len();
                let (r0, r1) = (offsets[p], offsets[p + 1]);
                let base = offsets[lo];
                let lp = p - lo;
                let g_iso = pr.g_hat[(0, 0)];
                let xp = targets[p];
                let mut cond_p: Real = 0.0;
                for (basis, members, compiled, res_basis, _, _) in &groups {
                    let m = basis.len();
                    s.bmat.resize(nq * m, 0.0);
                    basis.weighted_columns(&pr.zs, &pr.wq, &mut s.bmat);
                    qr::factorize(&mut s.bmat, nq, m, &mut s.tau, &mut s.rdiag);
                    let cond = qr::condition(&s.bmat, nq, m, &s.rdiag, &mut s.work);
                    if cond.is_nan() || cond > max_condition {
                        if collect_failures {
                            failed.push(p);
                            out.support[lp] = nq as u32;
                            out.condition[lp] = Real::INFINITY;
                            return Ok(());
                        }
                        return Err(fail(
                            p,
                            Error::RankDeficient { particle: global(p), condition: cond, support: nq },
                        ));
                    }
                    cond_p = cond_p.max(cond);
                    // The residual monomials (x_q − x_p)^α at every neighbour, shared by the group's
                    // operators.
                    let mr = res_basis.len();
                    if check {
                        s.res_mono.resize(nq * mr, 0.0);
                        for (i, d) in pr.dxs.iter().enumerate() {
                            res_basis.eval_into(d, &mut s.one[..mr]);
                            s.res_mono[i * mr..(i + 1) * mr].copy_from_slice(&s.one[..mr]);
                        }
                    }
                    // Every operator of the group from one pass over the reflectors.
                    let nr = members.len();
                    s.rhs.resize(m * nr, 0.0);
                    s.cbuf.resize(m * nr, 0.0);
                    s.y.resize(nq * nr, 0.0);
                    s.ident.resize(nr, 0.0);
                    for (r, (&op_i, cop)) in members.iter().zip(compiled).enumerate() {
                        let c: &[Real] = match &constant[op_i] {
                            Some(c) => c,
                            None => {
                                let c = &mut s.coef[..cop.n_coef()];
                                ops[op_i].coefficients(&xp, c);
                                if let Some(v) = c.iter().find(|v| !v.is_finite()) {
                                    return Err(fail(
                                        p,
                                        Error::param(
                                            "operator",
                                            format!(
                                                "{}: coefficient {v} at particle {} is not finite",
                                                ops[op_i].name(),
                                                global(p)
                                            ),
                                        ),
                                    ));
                                }
                                c
                            }
                        };
                        s.ident[r] = cop.identity(c);
                        if M::ISOTROPIC {
                            cop.rhs_iso(g_iso, c, &mut s.rhs[r * m..(r + 1) * m]);
                        } else {
                            cop.rhs_tensor(&pr.g_hat, c, &mut s.rhs[r * m..(r + 1) * m]);
                        }
                    }
                    qr::min_norm_solve_many(&s.bmat, nq, m, &s.tau, &s.rdiag, &s.rhs, nr, &mut s.cbuf, &mut s.y);
                    for (r, &op_i) in members.iter().enumerate() {
                        let yr = &s.y[r * nq..(r + 1) * nq];
                        let wout = &mut out.weights[op_i][r0 - base..r1 - base];
                        let mut sum = 0.0;
                        for ((w, &wi), &yi) in wout.iter_mut().zip(&pr.wq).zip(yr) {
                            *w = wi * yi;
                            sum += *w;
                        }
                        if within_set {
                            out.diag[op_i][lp] = s.ident[r] - sum;
                        }
                        if check {
                            // M_α = Σ_q K_pq (x_q − x_p)^α for |α| = K (METHOD §9).
                            let mo = &mut out.moments[op_i][lp * mr..(lp + 1) * mr];
                            mo.fill(0.0);
                            for (i, &w) in wout.iter().enumerate() {
                                for (o, &v) in mo.iter_mut().zip(&s.res_mono[i * mr..(i + 1) * mr]) {
                                    *o += w * v;
                                }
                            }
                        }
                    }
                }
                out.support[lp] = nq as u32;
                out.condition[lp] = cond_p;
                Ok(())
            };
        // Step 2 of up to LANES particles side by side (`qr::factorize_lanes`): the same numbers
        // as `finish_one`, each system padded with zero rows to the longest. Returns false, having
        // written nothing it would not write again, when a particle needs `finish_one`'s handling
        // (a condition above the bound, a coefficient that is not finite).
        let finish_lanes =
            |preps: &[Prep<D>], out: &mut Out<'_>, s: &mut Scratch, sl: &mut LaneScratch, lo: usize| -> bool {
                let k = preps.len();
                let rows = preps.iter().map(|pr| pr.wq.len()).max().unwrap_or(0);
                let base = offsets[lo];
                let mut cond_p: qr::Lanes = [0.0; qr::LANES];
                // Unused lanes repeat the first system (their results are dropped).
                let pad = |v: &mut [qr::Lanes]| {
                    for e in v.iter_mut() {
                        for l in k..qr::LANES {
                            e[l] = e[0];
                        }
                    }
                };
                // The batch's coordinates and weights side by side (unused lanes repeat the
                // first system, shorter ones end in zero rows): the weighted monomials are then
                // computed for all lanes at once.
                sl.z.clear();
                sl.z.resize(rows * D, [0.0; qr::LANES]);
                sl.w.clear();
                sl.w.resize(rows, [0.0; qr::LANES]);
                for l in 0..qr::LANES {
                    let pr = &preps[if l < k { l } else { 0 }];
                    for (i, (z, &w)) in pr.zs.iter().zip(&pr.wq).enumerate() {
                        for a in 0..D {
                            sl.z[i * D + a][l] = z[a];
                        }
                        sl.w[i][l] = w;
                    }
                }
                for (basis, members, compiled, _, _, _) in &groups {
                    let m = basis.len();
                    sl.b.resize(rows * m, [0.0; qr::LANES]);
                    if !basis.weighted_columns_lanes(&sl.z, &sl.w, &mut sl.b) {
                        sl.b.clear();
                        sl.b.resize(rows * m, [0.0; qr::LANES]);
                        for (l, pr) in preps.iter().enumerate() {
                            let nq = pr.wq.len();
                            s.bmat.resize(nq * m, 0.0);
                            basis.weighted_columns(&pr.zs, &pr.wq, &mut s.bmat);
                            for j in 0..m {
                                let lane = sl.b[j * rows..j * rows + nq].iter_mut();
                                for (e, &v) in lane.zip(&s.bmat[j * nq..(j + 1) * nq]) {
                                    e[l] = v;
                                }
                            }
                        }
                        pad(&mut sl.b);
                    }
                    qr::factorize_lanes(&mut sl.b, rows, m, &mut sl.tau, &mut sl.rdiag);
                    let cond = qr::condition_lanes(&sl.b, rows, m, &sl.rdiag, &mut sl.work);
                    for l in 0..k {
                        if cond[l].is_nan() || cond[l] > max_condition {
                            return false;
                        }
                        cond_p[l] = cond_p[l].max(cond[l]);
                    }
                    let nr = members.len();
                    sl.rhs.clear();
                    sl.rhs.resize(m * nr, [0.0; qr::LANES]);
                    sl.c.resize(m * nr, [0.0; qr::LANES]);
                    sl.y.resize(rows * nr, [0.0; qr::LANES]);
                    sl.ident.resize(nr, [0.0; qr::LANES]);
                    s.rhs.resize(m.max(s.rhs.len()), 0.0);
                    for (l, pr) in preps.iter().enumerate() {
                        let xp = targets[pr.p];
                        for (r, (&op_i, cop)) in members.iter().zip(compiled).enumerate() {
                            let c: &[Real] = match &constant[op_i] {
                                Some(c) => c,
                                None => {
                                    let c = &mut s.coef[..cop.n_coef()];
                                    ops[op_i].coefficients(&xp, c);
                                    if c.iter().any(|v| !v.is_finite()) {
                                        return false;
                                    }
                                    c
                                }
                            };
                            sl.ident[r][l] = cop.identity(c);
                            let b1 = &mut s.rhs[..m];
                            if M::ISOTROPIC {
                                cop.rhs_iso(pr.g_hat[(0, 0)], c, b1);
                            } else {
                                cop.rhs_tensor(&pr.g_hat, c, b1);
                            }
                            for (j, &v) in b1.iter().enumerate() {
                                sl.rhs[r * m + j][l] = v;
                            }
                        }
                    }
                    pad(&mut sl.rhs);
                    qr::min_norm_solve_many_lanes(
                        &sl.b, rows, m, &sl.tau, &sl.rdiag, &sl.rhs, nr, &mut sl.c, &mut sl.y,
                    );
                    for (l, pr) in preps.iter().enumerate() {
                        let p = pr.p;
                        let (r0, r1) = (offsets[p], offsets[p + 1]);
                        for (r, &op_i) in members.iter().enumerate() {
                            let wout = &mut out.weights[op_i][r0 - base..r1 - base];
                            let yr = &sl.y[r * rows..r * rows + wout.len()];
                            let mut sum = 0.0;
                            for ((w, &wi), yi) in wout.iter_mut().zip(&pr.wq).zip(yr) {
                                *w = wi * yi[l];
                                sum += *w;
                            }
                            if within_set {
                                out.diag[op_i][p - lo] = sl.ident[r][l] - sum;
                            }
                        }
                    }
                }
                for (l, pr) in preps.iter().enumerate() {
                    out.support[pr.p - lo] = pr.wq.len() as u32;
                    out.condition[pr.p - lo] = cond_p[l];
                }
                true
            };
        // The residual moments need every particle's own pass; the rest goes side by side.
        let lanes = !check;
        let m_first = groups[0].0.len();
        let mk = || {
            let s = Scratch {
                bmat: Vec::new(),
                tau: vec![0.0; m_max],
                rdiag: vec![0.0; m_max],
                rhs: Vec::new(),
                cbuf: Vec::new(),
                work: vec![0.0; m_max],
                y: Vec::new(),
                res_mono: Vec::new(),
                one: vec![0.0; mr_max],
                coef: vec![0.0; coef_max],
                ident: Vec::new(),
            };
            let sl = LaneScratch {
                z: Vec::new(),
                w: Vec::new(),
                b: Vec::new(),
                tau: vec![[0.0; qr::LANES]; m_max],
                rdiag: vec![[0.0; qr::LANES]; m_max],
                work: vec![[0.0; qr::LANES]; m_max],
                rhs: Vec::new(),
                c: Vec::new(),
                y: Vec::new(),
                ident: Vec::new(),
            };
            let preps: Vec<Prep<D>> = (0..qr::LANES)
                .map(|_| Prep { p: 0, zs: Vec::new(), wq: Vec::new(), dxs: Vec::new(), g_hat: Matrix::<D>::zeros() })
                .collect();
            (s, sl, preps)
        };
        let results: Vec<Result<Vec<usize>>> = outs
            .into_par_iter()
            .enumerate()
            // The scratch kept from chunk to chunk: made once per task that rayon splits off (a
            // few per thread), not once per chunk of 128 particles. What a particle computes
            // does not depend on what its scratch held before (the chunks reuse it already).
            .map_init(mk, |(s, sl, preps), (c, mut out)| {
                let range = c * BUILD_CHUNK..((c + 1) * BUILD_CHUNK).min(n);
                let lo = range.start;
                let mut failed: Vec<usize> = Vec::new();
                let mut p = lo;
                while p < range.end {
                    // A particle before this one failed: nothing here can be the first error.
                    if p > first_fail.load(Ordering::Relaxed) {
                        break;
                    }
                    // Up to LANES particles prepared; one that cannot be is the last of the batch.
                    let mut k = 0;
                    let mut stop: Option<(usize, Error)> = None;
                    while k < qr::LANES && p < range.end && stop.is_none() {
                        match prepare(p, &mut preps[k]) {
                            Err(e) => stop = Some((p, e)),
                            Ok(()) => {
                                let nq = preps[k].wq.len();
                                // The first group has the largest basis (degrees descending).
                                if nq < m_first {
                                    if collect_failures {
                                        failed.push(p);
                                        out.support[p - lo] = nq as u32;
                                        out.condition[p - lo] = Real::INFINITY;
                                    } else {
                                        let e =
                                            Error::TooFewNeighbors { particle: global(p), found: nq, needed: m_first };
                                        stop = Some((p, e));
                                    }
                                } else {
                                    k += 1;
                                }
                            }
                        }
                        p += 1;
                    }
                    // The batch's particles precede the one that stopped it: theirs are the
                    // lower errors.
                    if !(lanes && k > 1 && finish_lanes(&preps[..k], &mut out, s, sl, lo)) {
                        for pr in &preps[..k] {
                            finish_one(pr, &mut out, s, &mut failed, lo)?;
                        }
                    }
                    if let Some((pe, e)) = stop {
                        return Err(fail(pe, e));
                    }
                }
                failed.sort_unstable();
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
                Stencil::new(op.name().to_string(), Arc::clone(list), w, d)
            })
            .collect();
        Ok((
            StencilSet {
                stencils,
                diagnostics: Diagnostics {
                    support,
                    condition,
                    moments,
                    moment_degree: {
                        let mut v = vec![0; ops.len()];
                        for g in &groups {
                            for &i in &g.1 {
                                v[i] = g.4;
                            }
                        }
                        v
                    },
                    radius: {
                        let mut r = spare.real_room(sup.radius.len());
                        r.extend_from_slice(&sup.radius);
                        r
                    },
                    basis_sizes,
                    widened: Vec::new(),
                    lowered: Vec::new(),
                },
            },
            failed,
        ))
    }
}
