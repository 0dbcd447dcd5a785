//! Reading and writing files: CSV tables (file in, file out, for users of other languages), VTK
//! PolyData, the mesh world's metric fields (GMF `.mesh`/`.sol`, [`gmf`]) and, behind the `plots`
//! feature, PNG and SVG plots.

pub mod csv;
pub mod gmf;
#[cfg(feature = "plots")]
pub mod plot;
pub mod vtk;

use crate::space::Real;

/// The shortest decimal that reads back to `v` (`zmij`: `0.1`, `1.5e-7`, `1e22`, integers as
/// `3.0`; NaN and infinities as `NaN`, `inf`, `-inf`), as two pieces to write one after the
/// other: zmij's exponent sign `e+22` is dropped (`e22`), the form every writer here has kept.
pub(crate) fn shortest(buf: &mut zmij::Buffer, v: Real) -> (&str, &str) {
    let s = buf.format(v);
    // A `+` is only ever the exponent's sign, and an exponent has one to three digits: three
    // places to look at, not a scan (a scan of every number took as long as zmij's digits).
    let b = s.as_bytes();
    let n = b.len();
    match (2..=4).find(|&k| n > k && b[n - k] == b'+') {
        Some(k) => (&s[..n - k], &s[n - k + 1..]),
        None => (s, ""),
    }
}
