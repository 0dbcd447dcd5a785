//! The integration-test crate: every test compares with mathematics (exactness on polynomials,
//! convergence rates, brute-force neighbour lists, bitwise determinism, typed errors).

mod bad_input;
mod common;
mod determinism;
mod distributed;
mod energy;
mod error_target;
mod exactness;
mod fill;
mod hard_cases;
mod io;
mod neighbors;
mod operators;
mod optim;
mod properties;
mod quality;
mod wall_need;
