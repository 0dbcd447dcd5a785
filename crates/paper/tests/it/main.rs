//! Experiment-level tests: the paper's cases at test size (operator convergence, self-organization
//! of the ridge, Lagrangian time stepping and the Burgers case against its reference), each
//! compared with mathematics (design orders, exactness, bounds that follow from the method).

mod clouds;
mod convergence;
mod evolve;
mod organize;
