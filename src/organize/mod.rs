//! Particle self-organization (METHOD §6): the pair potential and energy, insertion and
//! removal, and the driver of Algorithm 1.

pub mod potential;

pub use potential::{Morse, PairEnergy};
