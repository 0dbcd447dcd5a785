//! Particle self-organization (METHOD §6): the pair potential and energy, insertion and
//! removal, and the driver of Algorithm 1.

pub mod adapt;
pub mod driver;
pub mod fill;
pub mod potential;
pub mod quality;
pub mod stages;
pub mod target;
pub mod tolerance;

pub use driver::{OrganizeOptions, OrganizeTermination, Organized, ParticleLimit, SelfOrganizer, StartRule, Timings};
pub use fill::{FillOptions, metric_fill};
pub use potential::{Morse, PairEnergy, PairPotential, PairWeight, Walls};
pub use quality::{DistributionQuality, distribution_quality};
pub use target::TargetMetric;
pub use tolerance::{Round, ToleranceOptions, ToleranceOrganizer, ToleranceRun, organize_to_tolerance};
