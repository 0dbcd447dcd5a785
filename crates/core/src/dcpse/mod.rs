//! DC-PSE operators (METHOD §4): multi-indices and bases, operators (*what*), the DC-PSE
//! approximation (*how*) and stencils (*result*).

mod approximation;
pub mod estimate;
mod multi_index;
mod operator;
mod qr;
mod stencil;

pub use approximation::{DcPse, Quality, StageTimes, Support, SupportFallback};
pub use multi_index::{Basis, MAX_DEGREE, MultiIndex, of_degree};
pub use operator::{Derivative, Operator};
pub use stencil::{CsrMatrix, Diagnostics, DiagnosticsSummary, Stencil, StencilSet};
