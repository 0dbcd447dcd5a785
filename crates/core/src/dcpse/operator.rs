//! Operators: *what* to approximate (METHOD §4). The [`Operator`] trait is the contract a
//! builder needs, `L u(x) = Σ_t c_t(x) ∂^{β_t} u(x)`: the multi-indices `β_t` and the
//! coefficients at a target point; [`Derivative`] is the constant-coefficient implementation
//! (`∂^β`, the Laplacian, the gradient and Hessian families, linear combinations).
//!
//! Because the moment conditions are linear in the right-hand side, a particle's stencil of
//! `Σ_t c_t(x_p) ∂^{β_t}` is `Σ_t c_t(x_p)` times the stencils of the `∂^{β_t}` on the same
//! support: the coefficients enter the right-hand side and cost nothing in the factorization.
//! An operator knows how to write the right-hand side of the moment system for a particle with
//! inverse smoothing tensor `G` (METHOD Eq. 16 folded in). With reference coordinates
//! `ẑ = Ĝ (x_p − x_q)` the chain rule gives
//! `∂^β u = Σ_{m_1…m_k} Ĝ_{m_1 i_1} ⋯ Ĝ_{m_k i_k} ∂̃_{m_1} ⋯ ∂̃_{m_k} g`, `k = |β|`, where
//! `(i_1 … i_k)` lists the axes of `β` with repetition. The moment conditions are then
//! `Σ_q K_q ẑ_q^α = (−1)^k α! c_α` with `c_α` the coefficient of `∂̃^α g`. Each operator
//! precomputes the `D^k` index sequences once; a particle then costs `D^k` products of `k` entries
//! of `Ĝ`, with no allocation. Isotropic metrics (`Ĝ = s I`) take a direct path.

use std::fmt;

use super::multi_index::{Basis, MultiIndex};
use crate::error::{Error, Result};
use crate::space::{Matrix, Real};

/// A linear differential operator `L u(x) = Σ_t c_t(x) ∂^{β_t} u(x)` that DC-PSE approximates
/// (METHOD §4): [`DcPse`](super::DcPse) builds stencils for any implementation.
///
/// The multi-indices are fixed; the coefficients may vary from point to point (a
/// variable-coefficient operator such as `v(x) · ∇`). All operators of one degree `max |β_t|`
/// share one factorization per particle. A `β = 0` term is the identity (within one set it goes
/// to the stencil's diagonal). References and boxes of operators are operators, so a mixed list
/// is a `&[&dyn Operator<D>]`.
///
/// ```
/// use aniso_particles::prelude::*;
///
/// /// `x ∂u/∂y`: a coefficient that depends on the point.
/// struct XDy;
/// impl Operator<2> for XDy {
///     fn name(&self) -> &str { "x_dy" }
///     fn multi_indices(&self) -> Vec<MultiIndex<2>> { vec![MultiIndex([0, 1])] }
///     fn coefficients(&self, x: &[f64; 2], c: &mut [f64]) { c[0] = x[0]; }
/// }
/// let (points, h) = sample::distorted_grid::<2>(24, 0.0, 1.0, 0.3, 1)?;
/// let set = ParticleSet::new(points, vec![Iso::new(h)?; 24 * 24])?;
/// let u: Vec<f64> = set.positions().iter().map(|x| x[1] * x[1]).collect();
/// let st = DcPse::new(2)?.stencils(&set, &[XDy], None)?;
/// let v = st.apply_all(&u)?;
/// for (x, v) in set.positions().iter().zip(&v[0]) {
///     assert!((v - 2.0 * x[0] * x[1]).abs() < 1e-8); // exact on quadratics at order 2
/// }
/// # Ok::<(), aniso_particles::Error>(())
/// ```
pub trait Operator<const D: usize>: Sync {
    /// The name that labels the operator's stencil (an output column).
    fn name(&self) -> &str;
    /// The multi-indices `β_t` of the terms, in the order of [`Operator::coefficients`].
    fn multi_indices(&self) -> Vec<MultiIndex<D>>;
    /// Writes the coefficients `c_t(x)` at the target point `x` into `c` (one per multi-index).
    /// A non-finite coefficient is refused with an error naming the particle.
    fn coefficients(&self, x: &[Real; D], c: &mut [Real]);
    /// `true` when the coefficients are the same at every point: the builder then asks for them
    /// once instead of once per particle.
    fn is_constant(&self) -> bool {
        false
    }
    /// The degree `max |β_t|`: it sets the basis (degrees up to `degree + r − 1`).
    fn degree(&self) -> usize {
        self.multi_indices().iter().map(|b| b.degree()).max().unwrap_or(0)
    }
}

/// References and boxes of operators are operators (so a mixed list is `&[&dyn Operator<D>]` or
/// `Vec<Box<dyn Operator<D> + Send>>`).
macro_rules! forward_operator {
    ($($ty:ty where $($bound:path),*;)*) => {$(
        impl<const D: usize, T: Operator<D> + ?Sized $(+ $bound)*> Operator<D> for $ty {
            fn name(&self) -> &str {
                (**self).name()
            }
            fn multi_indices(&self) -> Vec<MultiIndex<D>> {
                (**self).multi_indices()
            }
            fn coefficients(&self, x: &[Real; D], c: &mut [Real]) {
                (**self).coefficients(x, c)
            }
            fn is_constant(&self) -> bool {
                (**self).is_constant()
            }
            fn degree(&self) -> usize {
                (**self).degree()
            }
        }
    )*};
}

forward_operator! {
    &T where ;
    Box<T> where Send;
}

/// The basis of an operator of degree `degree` at order `r` (METHOD §4.1): degrees
/// `min ..= degree + r − 1`, where the lowest degree is 1 for stencils within one set
/// (difference form `u_q − u_p`) and 0 across two sets.
pub(crate) fn basis_for<const D: usize>(name: &str, degree: usize, order: usize, within_set: bool) -> Result<Basis<D>> {
    if order == 0 {
        return Err(Error::param("order", "the order of accuracy must be at least 1"));
    }
    let hi = degree + order - 1;
    if hi > super::multi_index::MAX_DEGREE {
        return Err(Error::param(
            "order",
            format!(
                "{name} at order {order} needs a basis of degree {hi}, beyond the largest degree {} whose monomial \
                 moment system double precision resolves",
                super::multi_index::MAX_DEGREE
            ),
        ));
    }
    let lo = if within_set { 1 } else { 0 };
    Basis::graded(lo.min(hi), hi)
}

/// A constant-coefficient linear differential operator `Σ_t c_t ∂^{β_t}` (a `β = 0` term is the
/// identity): the built-in [`Operator`].
#[derive(Clone, Debug, PartialEq)]
pub struct Derivative<const D: usize> {
    terms: Vec<(Real, MultiIndex<D>)>,
    name: String,
}

impl<const D: usize> Derivative<D> {
    /// `∂^β`.
    pub fn of(beta: MultiIndex<D>) -> Self {
        Derivative { terms: vec![(1.0, beta)], name: beta.to_string() }
    }
    /// Parses a comma-separated operator list, as the command line and the Python binding take
    /// it: `dx dy dz` (first partials), `dxx dyy dxy …` (second), `lap`, `grad` (all first
    /// partials), `hess` (the `D(D+1)/2` second partials) and `d[a,b(,c)]` for any multi-index
    /// (total order at most 10; named `d_a_b`). Commas inside brackets belong to the index. The
    /// same operator twice (`dx,grad`) is refused, so that every result has one name.
    pub fn parse_list(spec: &str) -> Result<Vec<Self>> {
        let mut parts = Vec::new();
        let (mut depth, mut cur) = (0i32, String::new());
        for ch in spec.chars() {
            match ch {
                '[' => depth += 1,
                ']' => depth -= 1,
                ',' if depth == 0 => {
                    parts.push(std::mem::take(&mut cur));
                    continue;
                }
                _ => {}
            }
            cur.push(ch);
        }
        parts.push(cur);
        let axis = |c: char| "xyz".find(c).filter(|&a| a < D);
        let mut ops: Vec<Self> = Vec::new();
        for p in parts.iter().map(|p| p.trim()) {
            let shown: String = p.escape_default().collect();
            let bad = || {
                Error::param(
                    "op",
                    format!(
                        "unknown operator `{shown}` for {D}D data (use dx dy dz dxx dyy dzz dxy dxz dyz lap grad hess d[..])"
                    ),
                )
            };
            if p == "grad" {
                ops.extend(Self::gradient());
            } else if p == "hess" {
                ops.extend(Self::hessian());
            } else if p == "lap" {
                ops.push(Self::laplacian());
            } else if let Some(inner) = p.strip_prefix("d[").and_then(|s| s.strip_suffix(']')) {
                let v: Vec<u8> = inner
                    .split(',')
                    .map(|s| s.trim().parse::<u8>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| bad())?;
                if v.len() != D || v.iter().map(|&b| b as usize).sum::<usize>() > 10 {
                    return Err(Error::param(
                        "op",
                        format!("`{shown}` needs {D} entries with a total order of at most 10"),
                    ));
                }
                // A comma-free name (a CSV column, a dict key): d[2,1] → d_2_1.
                let name = format!("d_{}", v.iter().map(|b| b.to_string()).collect::<Vec<_>>().join("_"));
                ops.push(Self::of(MultiIndex(std::array::from_fn(|k| v[k]))).named(&name));
            } else if let Some(ax) = p.strip_prefix('d') {
                let chars: Vec<char> = ax.chars().collect();
                match chars.as_slice() {
                    [a] => ops.push(Self::partial(axis(*a).ok_or_else(bad)?, 1)?),
                    [a, b] => ops.push(Self::second(axis(*a).ok_or_else(bad)?, axis(*b).ok_or_else(bad)?)?),
                    _ => return Err(bad()),
                }
            } else {
                return Err(bad());
            }
        }
        for (i, op) in ops.iter().enumerate() {
            if let Some(prev) = ops[..i].iter().find(|o| o.terms() == op.terms()) {
                return Err(Error::param(
                    "op",
                    format!("operator `{}` requested twice (as `{}` and `{}`)", op.name(), prev.name(), op.name()),
                ));
            }
        }
        Ok(ops)
    }
    /// `∂^k / ∂x_axis^k`.
    pub fn partial(axis: usize, order: u8) -> Result<Self> {
        let mut op = Self::of(MultiIndex::axis(axis, order)?);
        let ax = ["x", "y", "z"][axis];
        op.name = format!("d{}", ax.repeat(order as usize));
        Ok(op)
    }
    /// `∂/∂x`.
    pub fn dx() -> Self {
        Self::partial(0, 1).expect("axis 0 exists")
    }
    /// `∂/∂y`.
    pub fn dy() -> Self {
        Self::partial(1, 1).expect("axis 1 exists in 2D and 3D")
    }
    /// `∂²/∂x²`.
    pub fn dxx() -> Self {
        Self::partial(0, 2).expect("axis 0 exists")
    }
    /// The mixed second derivative `∂²/∂x_i∂x_j` (`i = j` gives `∂²/∂x_i²`).
    pub fn second(i: usize, j: usize) -> Result<Self> {
        let mut b = MultiIndex::axis(i, 1)?;
        b = b.plus(&MultiIndex::axis(j, 1)?);
        let ax = ["x", "y", "z"];
        let mut op = Self::of(b);
        op.name = format!("d{}{}", ax[i.min(j)], ax[i.max(j)]);
        Ok(op)
    }
    /// The Laplacian `Σ_i ∂²/∂x_i²`.
    pub fn laplacian() -> Self {
        let terms = (0..D).map(|k| (1.0, MultiIndex::axis(k, 2).expect("axis exists"))).collect();
        Derivative { terms, name: "lap".into() }
    }
    /// The identity (`β = 0`): interpolation when used across two particle sets.
    pub fn interpolation() -> Self {
        Derivative { terms: vec![(1.0, MultiIndex::ZERO)], name: "interp".into() }
    }
    /// The gradient family `(∂/∂x_1, …, ∂/∂x_D)`: `D` operators of one degree, so one
    /// factorization per particle serves them all.
    pub fn gradient() -> Vec<Self> {
        (0..D).map(|k| Self::partial(k, 1).expect("axis exists")).collect()
    }
    /// The Hessian entries `∂²/∂x_i∂x_j`, `i ≤ j`, row by row.
    pub fn hessian() -> Vec<Self> {
        let mut v = Vec::new();
        for i in 0..D {
            for j in i..D {
                v.push(Self::second(i, j).expect("axes exist"));
            }
        }
        v
    }
    /// A linear combination `Σ c_t ∂^{β_t}`; fails on an empty list or a non-finite coefficient.
    pub fn linear(terms: Vec<(Real, MultiIndex<D>)>) -> Result<Self> {
        if terms.is_empty() {
            return Err(Error::param("operator", "a linear combination needs at least one term"));
        }
        if let Some((c, _)) = terms.iter().find(|(c, _)| !c.is_finite()) {
            return Err(Error::param("operator", format!("coefficient {c} is not finite")));
        }
        let name = terms.iter().map(|(c, b)| format!("{c}*{b}")).collect::<Vec<_>>().join("+");
        Ok(Derivative { terms, name })
    }
    /// `self + other`.
    pub fn plus(mut self, other: &Self) -> Self {
        self.terms.extend_from_slice(&other.terms);
        self.name = format!("{}+{}", self.name, other.name);
        self
    }
    /// `c · self`.
    pub fn scaled(mut self, c: Real) -> Self {
        for t in &mut self.terms {
            t.0 *= c;
        }
        self.name = format!("{c}*({})", self.name);
        self
    }
    /// Renames the operator (the name labels output columns).
    pub fn named(mut self, name: &str) -> Self {
        self.name = name.to_string();
        self
    }
    /// The name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The terms `(c_t, β_t)`.
    pub fn terms(&self) -> &[(Real, MultiIndex<D>)] {
        &self.terms
    }
    /// The highest derivative degree `max |β_t|`.
    pub fn degree(&self) -> usize {
        self.terms.iter().map(|(_, b)| b.degree()).max().unwrap_or(0)
    }
    /// The basis for order `r` (METHOD §4.1): degrees `min ..= degree + r − 1`, where the lowest
    /// degree is 1 for stencils within one set (difference form `u_q − u_p`) and 0 across two sets.
    pub fn basis(&self, order: usize, within_set: bool) -> Result<Basis<D>> {
        basis_for(&self.name, self.degree(), order, within_set)
    }
}

impl<const D: usize> Operator<D> for Derivative<D> {
    fn name(&self) -> &str {
        &self.name
    }
    fn multi_indices(&self) -> Vec<MultiIndex<D>> {
        self.terms.iter().map(|t| t.1).collect()
    }
    fn coefficients(&self, _x: &[Real; D], c: &mut [Real]) {
        for (c, t) in c.iter_mut().zip(&self.terms) {
            *c = t.0;
        }
    }
    fn is_constant(&self) -> bool {
        true
    }
    fn degree(&self) -> usize {
        Derivative::degree(self)
    }
}

/// Precomputes the right-hand-side program of the operator with multi-indices `betas` on `basis`
/// (coefficients are supplied per particle).
pub(crate) fn compile<const D: usize>(
    betas: &[MultiIndex<D>],
    basis: &Basis<D>,
    within_set: bool,
) -> Result<CompiledOperator> {
    if betas.is_empty() {
        return Err(Error::param("operator", "an operator needs at least one term"));
    }
    let mut identity = Vec::new();
    let mut terms = Vec::new();
    for (coef, &beta) in betas.iter().enumerate() {
        let k = beta.degree();
        if k == 0 && within_set {
            identity.push(coef);
            continue;
        }
        let axes = beta.axes();
        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
        let iso_pos = basis.position(&beta).ok_or_else(|| {
            Error::param(
                "operator",
                format!("{beta} is not in the basis of degrees {}..={}", basis.min_degree(), basis.max_degree()),
            )
        })?;
        // Every sequence (m_1 … m_k) ∈ {0…D−1}^k with its target monomial α.
        let count = D.pow(k as u32);
        let mut seqs = Vec::with_capacity(count);
        let mut flat = Vec::with_capacity(count * k);
        for code in 0..count {
            let mut rem = code;
            let mut alpha = [0u8; D];
            for _ in 0..k {
                let m = rem % D;
                rem /= D;
                alpha[m] += 1;
                flat.push(m as u8);
            }
            let a = MultiIndex(alpha);
            let pos = basis.position(&a).expect("same degree as beta");
            seqs.push((pos, a.factorial()));
        }
        terms.push(CompiledTerm { coef, sign, degree: k, axes, seqs, flat, iso_pos, iso_fact: beta.factorial() });
    }
    Ok(CompiledOperator { identity, terms, n_coef: betas.len() })
}

impl<const D: usize> fmt::Display for Derivative<D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name)
    }
}

#[derive(Clone, Debug)]
pub(crate) struct CompiledTerm {
    /// Index of the term's coefficient.
    coef: usize,
    sign: Real,
    degree: usize,
    axes: Vec<u8>,
    seqs: Vec<(usize, Real)>,
    flat: Vec<u8>,
    iso_pos: usize,
    iso_fact: Real,
}

/// The right-hand-side program of an operator on a fixed basis.
#[derive(Clone, Debug)]
pub(crate) struct CompiledOperator {
    /// The coefficients of the identity (β = 0 terms within one set): they go to the diagonal.
    identity: Vec<usize>,
    terms: Vec<CompiledTerm>,
    n_coef: usize,
}

impl CompiledOperator {
    /// The number of coefficients the operator takes.
    pub fn n_coef(&self) -> usize {
        self.n_coef
    }
    /// The identity's coefficient for the coefficients `c`.
    pub fn identity(&self, c: &[Real]) -> Real {
        self.identity.iter().fold(0.0, |a, &t| a + c[t])
    }
    /// Writes `b` for a particle whose scaled frame is `Ĝ = s I`, with coefficients `c`.
    pub fn rhs_iso(&self, s: Real, c: &[Real], b: &mut [Real]) {
        b.fill(0.0);
        for t in &self.terms {
            b[t.iso_pos] += c[t.coef] * t.sign * t.iso_fact * s.powi(t.degree as i32);
        }
    }
    /// Writes `b` for a particle with scaled frame `Ĝ` (METHOD Eq. 16 folded in), with
    /// coefficients `c`.
    pub fn rhs_tensor<const D: usize>(&self, g: &Matrix<D>, c: &[Real], b: &mut [Real]) {
        b.fill(0.0);
        for t in &self.terms {
            let k = t.degree;
            let scale = c[t.coef] * t.sign;
            for (s, &(pos, afact)) in t.seqs.iter().enumerate() {
                let ms = &t.flat[s * k..(s + 1) * k];
                let mut prod = scale * afact;
                for (m, i) in ms.iter().zip(&t.axes) {
                    prod *= g[(*m as usize, *i as usize)];
                }
                b[pos] += prod;
            }
        }
    }
}
