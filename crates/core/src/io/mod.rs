//! Reading and writing files: CSV tables (file in, file out, for users of other languages), VTK
//! PolyData, the mesh world's metric fields (GMF `.mesh`/`.sol`, [`gmf`]) and, behind the `plots`
//! feature, PNG and SVG plots.

pub mod csv;
pub mod gmf;
#[cfg(feature = "plots")]
pub mod plot;
pub mod vtk;
