//! Reading and writing files: CSV tables (file in, file out, for users of other languages) and,
//! behind the `plots` feature, PNG and SVG plots.

pub mod csv;
#[cfg(feature = "plots")]
pub mod plot;
pub mod vtk;
