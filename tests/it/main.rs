//! The integration-test crate: every test compares with mathematics (exactness on polynomials,
//! convergence rates, brute-force neighbour lists, bitwise determinism, typed errors).

mod bad_input;
mod cli;
mod common;
mod convergence;
mod determinism;
mod energy;
mod evolve;
mod exactness;
mod hard_cases;
mod neighbors;
mod optim;
mod organize;
mod properties;
