//! The crate's error type. Every failure on user data names the particle (or parameter) and the
//! numbers that made it fail, so that the caller can act on it.

/// Errors returned by the library.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Two arrays that must have one entry per particle differ in length.
    #[error("length mismatch for {what}: expected {expected}, found {found}")]
    LengthMismatch {
        /// What was being checked.
        what: String,
        /// The expected length.
        expected: usize,
        /// The length found.
        found: usize,
    },
    /// A coordinate, field value, tensor entry or parameter is NaN or infinite.
    #[error("non-finite value in {what} at index {index}: {value}")]
    NonFinite {
        /// What held the value ("position", "field u", "tensor", …).
        what: String,
        /// The particle (or entry) index.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// A value beyond the range the library computes with (squares would overflow).
    #[error(
        "{what} of particle {index}: {value:e} is beyond ±{limit:e}, where squared distances overflow (rescale the data)"
    )]
    OutOfRange {
        /// What held the value ("position", …).
        what: String,
        /// The particle.
        index: usize,
        /// The value.
        value: f64,
        /// The largest magnitude accepted.
        limit: f64,
    },
    /// A smoothing tensor or metric that does not define a proper ellipsoid.
    #[error("invalid metric{}: {reason}", fmt_particle(*particle))]
    InvalidMetric {
        /// The particle, when the metric belongs to one.
        particle: Option<usize>,
        /// Why the metric was rejected.
        reason: String,
    },
    /// A parameter outside its admissible range.
    #[error("invalid parameter `{name}`: {reason}")]
    InvalidParameter {
        /// The parameter's name.
        name: String,
        /// Why it was rejected.
        reason: String,
    },
    /// A particle has fewer neighbours than the operator's basis has monomials.
    #[error("particle {particle}: found {found} neighbours, need at least {needed} for a basis of {needed} monomials")]
    TooFewNeighbors {
        /// The particle.
        particle: usize,
        /// Neighbours found.
        found: usize,
        /// Neighbours needed (the basis size).
        needed: usize,
    },
    /// The weighted Vandermonde system of a particle is numerically rank deficient.
    #[error(
        "particle {particle}: moment system is rank deficient (condition estimate {condition:.3e} with {support} neighbours); neighbours may be collinear or coplanar"
    )]
    RankDeficient {
        /// The particle.
        particle: usize,
        /// The 1-norm condition estimate of the triangular factor.
        condition: f64,
        /// The number of neighbours used.
        support: usize,
    },
    /// A time step fell below the configured bound (the run stops instead of crawling).
    #[error(
        "step {step} at t = {t:e}: the time step {dt:e} fell below the bound {min_dt:e} (set by particle {particle}); the resolution or the velocity has collapsed"
    )]
    StepCollapsed {
        /// The step that would have been taken.
        step: usize,
        /// The time reached.
        t: f64,
        /// The step size the limits allowed.
        dt: f64,
        /// The bound.
        min_dt: f64,
        /// The particle whose limit set the step.
        particle: usize,
    },
    /// A run would create more particles than its bound allows.
    #[error("{what}: {requested} particles, more than the bound of {limit} ({why})")]
    TooManyParticles {
        /// What asked for them ("the monitor's demand", "outer iteration 17", …).
        what: String,
        /// The particles asked for (or reached).
        requested: usize,
        /// The bound.
        limit: usize,
        /// Where the bound comes from.
        why: String,
    },
    /// Two particles share a position.
    #[error("particles {first} and {second} have the same position")]
    DuplicateParticles {
        /// One of the particles.
        first: usize,
        /// The other one.
        second: usize,
    },
    /// An unknown field name.
    #[error("no field named `{0}`")]
    UnknownField(String),
    /// A field with that name exists already.
    #[error("a field named `{0}` exists already")]
    DuplicateField(String),
    /// Reading or writing a file failed.
    #[error("{0}")]
    Io(String),
    /// Another rank of a distributed run failed (its own error, as it printed it): every rank
    /// stops at the same step ([`dist::Comm::agree`](crate::dist::Comm::agree)).
    #[error("rank {rank}: {message}")]
    OnRank {
        /// The lowest rank that failed.
        rank: usize,
        /// Its error.
        message: String,
    },
    /// A malformed input file.
    #[error("{file}: line {line}, column {column}: {reason}")]
    Parse {
        /// The file name.
        file: String,
        /// The 1-based line.
        line: usize,
        /// The 1-based column.
        column: usize,
        /// What is wrong.
        reason: String,
    },
}

fn fmt_particle(p: Option<usize>) -> String {
    p.map(|p| format!(" of particle {p}")).unwrap_or_default()
}

impl Error {
    /// An [`Error::InvalidParameter`] naming the parameter and the reason.
    pub fn param(name: &str, reason: impl Into<String>) -> Self {
        Error::InvalidParameter { name: name.to_string(), reason: reason.into() }
    }
    /// An [`Error::InvalidMetric`], of a particle or not.
    pub fn metric(particle: Option<usize>, reason: impl Into<String>) -> Self {
        Error::InvalidMetric { particle, reason: reason.into() }
    }
    /// The particle the error names, if it names one (for bindings that attach it to their own
    /// exception type; a duplicate pair gives its first particle).
    pub fn particle(&self) -> Option<usize> {
        match self {
            Error::NonFinite { index, .. } | Error::OutOfRange { index, .. } => Some(*index),
            Error::InvalidMetric { particle, .. } => *particle,
            Error::TooFewNeighbors { particle, .. }
            | Error::RankDeficient { particle, .. }
            | Error::StepCollapsed { particle, .. } => Some(*particle),
            Error::DuplicateParticles { first, .. } => Some(*first),
            _ => None,
        }
    }
    /// The same error with a local particle index `i` replaced by `map[i]` (for errors raised on
    /// a subset of a set's particles).
    pub(crate) fn renumber(self, map: &[usize]) -> Self {
        let at = |i: usize| map.get(i).copied().unwrap_or(i);
        match self {
            Error::TooFewNeighbors { particle, found, needed } => {
                Error::TooFewNeighbors { particle: at(particle), found, needed }
            }
            Error::RankDeficient { particle, condition, support } => {
                Error::RankDeficient { particle: at(particle), condition, support }
            }
            other => other,
        }
    }
    /// The same error with every particle index `i` replaced by `ids[i]`: what a rank does with an
    /// error raised on its local particles (owned, then ghosts), `ids` their global numbers.
    pub(crate) fn globalized(self, ids: &[u64]) -> Self {
        let at = |i: usize| ids.get(i).map_or(i, |&g| g as usize);
        match self {
            Error::NonFinite { what, index, value } => Error::NonFinite { what, index: at(index), value },
            Error::OutOfRange { what, index, value, limit } => {
                Error::OutOfRange { what, index: at(index), value, limit }
            }
            Error::InvalidMetric { particle, reason } => Error::InvalidMetric { particle: particle.map(at), reason },
            Error::TooFewNeighbors { particle, found, needed } => {
                Error::TooFewNeighbors { particle: at(particle), found, needed }
            }
            Error::RankDeficient { particle, condition, support } => {
                Error::RankDeficient { particle: at(particle), condition, support }
            }
            Error::StepCollapsed { step, t, dt, min_dt, particle } => {
                Error::StepCollapsed { step, t, dt, min_dt, particle: at(particle) }
            }
            Error::DuplicateParticles { first, second } => {
                let (a, b) = (at(first), at(second));
                Error::DuplicateParticles { first: a.min(b), second: a.max(b) }
            }
            other => other,
        }
    }
    /// The same error with a particle index attached (used when a metric is validated inside a set).
    pub fn at_particle(self, p: usize) -> Self {
        match self {
            Error::InvalidMetric { reason, .. } => Error::InvalidMetric { particle: Some(p), reason },
            Error::NonFinite { what, value, .. } => Error::NonFinite { what, index: p, value },
            other => other,
        }
    }
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Checks that `len == expected`, naming `what` otherwise.
pub(crate) fn check_len(what: &str, expected: usize, len: usize) -> Result<()> {
    if expected == len { Ok(()) } else { Err(Error::LengthMismatch { what: what.to_string(), expected, found: len }) }
}

/// Checks that every value is finite, naming the first one that is not.
pub(crate) fn check_finite(what: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::NonFinite { what: what.to_string(), index: i, value: values[i] }),
    }
}
