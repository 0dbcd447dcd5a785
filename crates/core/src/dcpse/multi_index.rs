//! Multi-indices `β = (β_1 … β_D)` and graded monomial bases (METHOD §4.1).

use std::fmt;

use crate::error::{Error, Result};
use crate::space::Real;

/// A multi-index: the exponent (or derivative order) along each axis.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub struct MultiIndex<const D: usize>(pub [u8; D]);

impl<const D: usize> MultiIndex<D> {
    /// The zero multi-index (interpolation).
    pub const ZERO: Self = MultiIndex([0; D]);
    /// `|β| = Σ β_i`.
    pub fn degree(&self) -> usize {
        self.0.iter().map(|&b| b as usize).sum()
    }
    /// `β! = Π β_i!`.
    pub fn factorial(&self) -> Real {
        self.0.iter().map(|&b| (1..=b as u32).product::<u32>() as Real).product()
    }
    /// The multi-index with `order` along `axis` and zero elsewhere.
    pub fn axis(axis: usize, order: u8) -> Result<Self> {
        if axis >= D {
            return Err(Error::param("axis", format!("axis {axis} does not exist in {D}D")));
        }
        let mut b = [0; D];
        b[axis] = order;
        Ok(MultiIndex(b))
    }
    /// `self + other`.
    pub fn plus(&self, other: &Self) -> Self {
        MultiIndex(std::array::from_fn(|k| self.0[k] + other.0[k]))
    }
    /// The axes of the derivative, each repeated by its order: `d[2,1]` gives `[0, 0, 1]`.
    pub fn axes(&self) -> Vec<u8> {
        (0..D).flat_map(|k| std::iter::repeat_n(k as u8, self.0[k] as usize)).collect()
    }
    /// `z^β`.
    pub fn monomial(&self, z: &[Real; D]) -> Real {
        (0..D).map(|k| z[k].powi(self.0[k] as i32)).product()
    }
}

impl<const D: usize> fmt::Display for MultiIndex<D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "d[")?;
        for (k, b) in self.0.iter().enumerate() {
            if k > 0 {
                write!(f, ",")?;
            }
            write!(f, "{b}")?;
        }
        write!(f, "]")
    }
}

/// All multi-indices of degree exactly `k`, in graded-lexicographic order (x first).
pub fn of_degree<const D: usize>(k: usize) -> Vec<MultiIndex<D>> {
    fn rec<const D: usize>(axis: usize, left: usize, cur: &mut [u8; D], out: &mut Vec<MultiIndex<D>>) {
        if axis == D - 1 {
            cur[axis] = left as u8;
            out.push(MultiIndex(*cur));
            return;
        }
        for e in (0..=left).rev() {
            cur[axis] = e as u8;
            rec(axis + 1, left - e, cur, out);
        }
    }
    let mut out = Vec::new();
    rec(0, k, &mut [0; D], &mut out);
    out
}

/// The largest basis degree `|β| + r − 1` (a monomial basis of higher degree on `|z| ≤ 1` has a
/// moment system whose condition exceeds what double precision resolves).
pub const MAX_DEGREE: usize = 10;

/// The monomials `z^γ` with `min_degree ≤ |γ| ≤ max_degree`, graded.
#[derive(Clone, Debug, PartialEq)]
pub struct Basis<const D: usize> {
    terms: Vec<MultiIndex<D>>,
    min_degree: usize,
    max_degree: usize,
    lookup: Vec<u32>,
    /// For every term `γ`: `(parent, axis)` with `z^γ = z^{parent} · z_axis`, where `parent`
    /// indexes an earlier term, or is `u32::MAX` where the parent is the constant 1 outside the
    /// basis (`z^γ = z_axis`), or [`CONSTANT`] for the constant term itself (one product per
    /// monomial).
    recurrence: Option<Vec<(u32, u8)>>,
}

/// The parent index of a term of the recurrence that is the constant 1 (no parent, no factor).
const CONSTANT: u32 = u32::MAX - 1;

impl<const D: usize> Basis<D> {
    /// The graded basis of degrees `min_degree ..= max_degree`.
    pub fn graded(min_degree: usize, max_degree: usize) -> Result<Self> {
        if min_degree > max_degree {
            return Err(Error::param("basis", format!("min degree {min_degree} above max degree {max_degree}")));
        }
        if max_degree > 20 {
            return Err(Error::param("basis", format!("degree {max_degree} is beyond what a moment system can hold")));
        }
        let terms: Vec<_> = (min_degree..=max_degree).flat_map(of_degree::<D>).collect();
        let base = max_degree + 1;
        let mut lookup = vec![u32::MAX; base.pow(D as u32)];
        for (i, t) in terms.iter().enumerate() {
            lookup[Self::encode(t, base)] = i as u32;
        }
        let recurrence = (min_degree <= 1).then(|| {
            terms
                .iter()
                .map(|t| {
                    let Some(k) = (0..D).find(|&k| t.0[k] > 0) else {
                        return (CONSTANT, 0);
                    };
                    let mut parent = *t;
                    parent.0[k] -= 1;
                    let pi = if parent.degree() == 0 && min_degree == 1 {
                        u32::MAX
                    } else {
                        lookup[Self::encode(&parent, base)]
                    };
                    (pi, k as u8)
                })
                .collect()
        });
        Ok(Basis { terms, min_degree, max_degree, lookup, recurrence })
    }
    fn encode(t: &MultiIndex<D>, base: usize) -> usize {
        t.0.iter().fold(0, |a, &e| a * base + e as usize)
    }
    /// Number of monomials.
    pub fn len(&self) -> usize {
        self.terms.len()
    }
    /// `true` for an empty basis (never produced by [`Basis::graded`]).
    pub fn is_empty(&self) -> bool {
        self.terms.is_empty()
    }
    /// The monomials' exponents.
    pub fn terms(&self) -> &[MultiIndex<D>] {
        &self.terms
    }
    /// Lowest degree.
    pub fn min_degree(&self) -> usize {
        self.min_degree
    }
    /// Highest degree.
    pub fn max_degree(&self) -> usize {
        self.max_degree
    }
    /// Position of a monomial in the basis.
    pub fn position(&self, t: &MultiIndex<D>) -> Option<usize> {
        if t.degree() > self.max_degree || t.degree() < self.min_degree {
            return None;
        }
        let i = self.lookup[Self::encode(t, self.max_degree + 1)];
        (i != u32::MAX).then_some(i as usize)
    }
    /// The weighted Vandermonde matrix `B_{iγ} = w_i z_i^γ` in column-major order (column `γ` at
    /// `out[γ n .. (γ + 1) n]`, `n = zs.len()`): the numbers of [`Basis::eval_into`] times `w_i`,
    /// computed a column at a time from the parent column (a loop over the points, which the
    /// compiler vectorizes, in place of one call per point).
    pub(crate) fn weighted_columns(&self, zs: &[[Real; D]], w: &[Real], out: &mut [Real]) {
        let n = zs.len();
        let m = self.len();
        let out = &mut out[..n * m];
        let Some(rec) = &self.recurrence else {
            let mut mono = vec![0.0; m];
            for (i, z) in zs.iter().enumerate() {
                self.eval_into(z, &mut mono);
                for j in 0..m {
                    out[j * n + i] = w[i] * mono[j];
                }
            }
            return;
        };
        for (j, &(parent, axis)) in rec.iter().enumerate() {
            let (done, rest) = out.split_at_mut(j * n);
            let col = &mut rest[..n];
            let axis = axis as usize;
            match parent {
                CONSTANT => col.fill(1.0),
                u32::MAX => {
                    for (c, z) in col.iter_mut().zip(zs) {
                        *c = z[axis];
                    }
                }
                p => {
                    let pc = &done[p as usize * n..(p as usize + 1) * n];
                    for ((c, &v), z) in col.iter_mut().zip(pc).zip(zs) {
                        *c = v * z[axis];
                    }
                }
            }
        }
        for col in out.chunks_exact_mut(n) {
            for (c, &wi) in col.iter_mut().zip(w) {
                *c *= wi;
            }
        }
    }
    /// [`Basis::weighted_columns`] of [`LANES`](super::qr::LANES) systems side by side, for
    /// the lane-by-lane factorization (`qr::factorize_lanes`): `zs[i·D + a]` holds coordinate
    /// `a` of the `i`-th point of every lane and `w[i]` its weights; column `γ` goes to
    /// `out[γ n .. (γ + 1) n]`, `n = w.len()`. Lane by lane the very numbers of
    /// `weighted_columns` (the same products in the same order), computed for all lanes at once
    /// instead of one system at a time and then moved into the lanes. A row of zero
    /// coordinates and weight gives a row of `+0.0` (a lane's padding). Returns false, writing
    /// nothing, for a basis without the recurrence (a lowest degree above 1).
    pub(crate) fn weighted_columns_lanes(
        &self,
        zs: &[super::qr::Lanes],
        w: &[super::qr::Lanes],
        out: &mut [super::qr::Lanes],
    ) -> bool {
        use super::qr::LANES;
        let Some(rec) = &self.recurrence else {
            return false;
        };
        let n = w.len();
        let out = &mut out[..n * rec.len()];
        let zs = &zs[..n * D];
        for (j, &(parent, axis)) in rec.iter().enumerate() {
            let (done, rest) = out.split_at_mut(j * n);
            let col = &mut rest[..n];
            let axis = axis as usize;
            match parent {
                CONSTANT => col.fill([1.0; LANES]),
                u32::MAX => {
                    for (c, z) in col.iter_mut().zip(zs.chunks_exact(D)) {
                        *c = z[axis];
                    }
                }
                p => {
                    let pc = &done[p as usize * n..(p as usize + 1) * n];
                    for ((c, v), z) in col.iter_mut().zip(pc).zip(zs.chunks_exact(D)) {
                        for l in 0..LANES {
                            c[l] = v[l] * z[axis][l];
                        }
                    }
                }
            }
        }
        for col in out.chunks_exact_mut(n) {
            for (c, wi) in col.iter_mut().zip(w) {
                for l in 0..LANES {
                    c[l] *= wi[l];
                }
            }
        }
        true
    }
    /// Writes every monomial's value at `z` into `out` (length [`Basis::len`]).
    #[inline]
    pub fn eval_into(&self, z: &[Real; D], out: &mut [Real]) {
        if let Some(rec) = &self.recurrence {
            // The term's degree is read from its parent: the constant has the marker `CONSTANT`,
            // a first-degree term `u32::MAX` (computing `|γ|` for every term and neighbour was a
            // third of this function).
            let out = &mut out[..rec.len()];
            for j in 0..rec.len() {
                let (parent, axis) = rec[j];
                out[j] = match parent {
                    CONSTANT => 1.0,
                    u32::MAX => z[axis as usize],
                    p => out[p as usize] * z[axis as usize],
                };
            }
            return;
        }
        let mut pw = [[1.0; 24]; D];
        for k in 0..D {
            for e in 1..=self.max_degree {
                pw[k][e] = pw[k][e - 1] * z[k];
            }
        }
        for (o, t) in out.iter_mut().zip(&self.terms) {
            let mut v = 1.0;
            for k in 0..D {
                v *= pw[k][t.0[k] as usize];
            }
            *o = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The recurrence (bases from degree 0 or 1) and the power table (higher lowest degrees) give
    /// every monomial as `z^γ` computed directly, in 2D and 3D.
    #[test]
    fn eval_into_matches_the_monomials() {
        fn check<const D: usize>(z: [Real; D]) {
            for (lo, hi) in [(0, 0), (0, 1), (0, 4), (1, 1), (1, 3), (2, 4), (3, 3)] {
                let b = Basis::<D>::graded(lo, hi).unwrap();
                let mut out = vec![Real::NAN; b.len()];
                b.eval_into(&z, &mut out);
                for (t, v) in b.terms().iter().zip(&out) {
                    let exact = t.monomial(&z);
                    assert!((v - exact).abs() <= 1e-15 * exact.abs().max(1.0), "{t} of {lo}..{hi}: {v} vs {exact}");
                }
            }
        }
        check([0.3, -0.7]);
        check([-0.45, 0.8, 0.55]);
    }

    /// The lanes' weighted columns are, lane by lane and bit for bit, those of
    /// `weighted_columns` on each lane's own points, with `+0.0` in the zero rows that pad the
    /// shorter lanes; a basis without the recurrence declines. 2D and 3D, degrees from 0 and 1.
    #[test]
    fn weighted_columns_lanes_equal_each_lane_alone() {
        use crate::dcpse::qr::{LANES, Lanes};
        fn check<const D: usize>() {
            let mut state = 0x2545_f491_4f6c_dd1d_u64;
            let mut rnd = move || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as Real / (1u64 << 53) as Real * 2.0 - 1.0
            };
            let lens = [7, 12, 3, 9];
            let n = *lens.iter().max().unwrap();
            let pts: Vec<Vec<[Real; D]>> =
                lens.iter().map(|&l| (0..l).map(|_| std::array::from_fn(|_| rnd())).collect()).collect();
            let ws: Vec<Vec<Real>> = lens.iter().map(|&l| (0..l).map(|_| rnd().abs()).collect()).collect();
            let mut zs = vec![[0.0; LANES]; n * D];
            let mut w = vec![[0.0; LANES]; n];
            for l in 0..LANES {
                for (i, (z, &wi)) in pts[l].iter().zip(&ws[l]).enumerate() {
                    for a in 0..D {
                        zs[i * D + a][l] = z[a];
                    }
                    w[i][l] = wi;
                }
            }
            for (lo, hi) in [(0, 2), (1, 1), (1, 2), (1, 4)] {
                let b = Basis::<D>::graded(lo, hi).unwrap();
                let m = b.len();
                let mut out: Vec<Lanes> = vec![[Real::NAN; LANES]; n * m];
                assert!(b.weighted_columns_lanes(&zs, &w, &mut out), "{D}D {lo}..{hi}");
                for l in 0..LANES {
                    let nl = lens[l];
                    let mut one = vec![0.0; nl * m];
                    b.weighted_columns(&pts[l], &ws[l], &mut one);
                    for j in 0..m {
                        for i in 0..n {
                            let got = out[j * n + i][l];
                            let want = if i < nl { one[j * nl + i] } else { 0.0 };
                            assert_eq!(got.to_bits(), want.to_bits(), "{D}D {lo}..{hi}, lane {l}, column {j}, row {i}");
                        }
                    }
                }
            }
            let high = Basis::<D>::graded(2, 3).unwrap();
            let mut out = vec![[Real::NAN; LANES]; n * high.len()];
            assert!(!high.weighted_columns_lanes(&zs, &w, &mut out));
            assert!(out.iter().all(|e| e.iter().all(|v| v.is_nan())), "{D}D: nothing written");
        }
        check::<2>();
        check::<3>();
    }
}
