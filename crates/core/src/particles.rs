//! Particle sets: positions, one local metric per particle, and named scalar fields, stored as a
//! structure of arrays. The metric type is a type parameter, so an isotropic set
//! (`ParticleSet<D, Iso>`) stores one scalar per particle and never a tensor.

use nalgebra::Const;

use crate::error::{Error, Result, check_finite, check_len};
use crate::metric::Kernel;
use crate::space::{Real, SpaceDim};

/// Checks that every coordinate is finite and within ±[`LENGTH_RANGE`](crate::metric::LENGTH_RANGE)`.1`,
/// where squared distances cannot overflow.
fn check_positions<const D: usize>(positions: &[[Real; D]]) -> Result<()> {
    let hi = crate::metric::LENGTH_RANGE.1;
    for (i, p) in positions.iter().enumerate() {
        if let Some(v) = p.iter().find(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: "position".into(), index: i, value: *v });
        }
        if let Some(v) = p.iter().find(|v| v.abs() > hi) {
            return Err(Error::OutOfRange { what: "position".into(), index: i, value: *v, limit: hi });
        }
    }
    Ok(())
}

/// The first place of `order` whose entry is `n` or more (`(place, true)`) or repeats an
/// earlier one (`(place, false)`); `None` for a permutation of `0..n`.
pub(crate) fn first_misplaced(order: &[usize], n: usize) -> Option<(usize, bool)> {
    let mut seen = vec![false; n];
    for (i, &p) in order.iter().enumerate() {
        match seen.get_mut(p) {
            Some(s) if !*s => *s = true,
            Some(_) => return Some((i, false)),
            None => return Some((i, true)),
        }
    }
    None
}

/// A set of particles in `D` dimensions with metric type `M`.
#[derive(Clone, Debug)]
pub struct ParticleSet<const D: usize, M> {
    positions: Vec<[Real; D]>,
    metrics: Vec<M>,
    fields: Vec<(String, Vec<Real>)>,
}

impl<const D: usize, M: Kernel<D>> ParticleSet<D, M>
where
    Const<D>: SpaceDim<D>,
{
    /// A set from positions and one metric per particle. Fails on a length mismatch or a
    /// non-finite coordinate (naming the particle).
    pub fn new(positions: Vec<[Real; D]>, metrics: Vec<M>) -> Result<Self> {
        check_len("metrics (one per particle)", positions.len(), metrics.len())?;
        check_positions(&positions)?;
        Ok(ParticleSet { positions, metrics, fields: Vec::new() })
    }

    /// A set in which every particle has the same metric.
    pub fn with_uniform_metric(positions: Vec<[Real; D]>, metric: M) -> Result<Self> {
        let n = positions.len();
        Self::new(positions, vec![metric; n])
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    /// `true` for an empty set.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    /// The positions.
    pub fn positions(&self) -> &[[Real; D]] {
        &self.positions
    }
    /// The per-particle metrics.
    pub fn metrics(&self) -> &[M] {
        &self.metrics
    }
    /// Replaces the metrics (one per particle).
    pub fn set_metrics(&mut self, metrics: Vec<M>) -> Result<()> {
        check_len("metrics (one per particle)", self.len(), metrics.len())?;
        self.metrics = metrics;
        Ok(())
    }

    /// Replaces the positions (one per particle); fails on a length mismatch or a non-finite
    /// coordinate, leaving the set unchanged.
    pub fn set_positions(&mut self, positions: Vec<[Real; D]>) -> Result<()> {
        check_len("positions (one per particle)", self.len(), positions.len())?;
        check_positions(&positions)?;
        self.positions = positions;
        Ok(())
    }

    /// Replaces the values of an existing field; fails on an unknown name, a length mismatch or a
    /// non-finite value (naming the particle), leaving the set unchanged.
    pub fn set_field(&mut self, name: &str, values: Vec<Real>) -> Result<()> {
        let i = self.fields.iter().position(|(n, _)| n == name).ok_or_else(|| Error::UnknownField(name.to_string()))?;
        check_len(&format!("field `{name}`"), self.len(), values.len())?;
        check_finite(&format!("field `{name}`"), &values)?;
        self.fields[i].1 = values;
        Ok(())
    }

    /// Adds a named field; fails on a duplicate name, a length mismatch or a non-finite value.
    pub fn add_field(&mut self, name: &str, values: Vec<Real>) -> Result<()> {
        if self.fields.iter().any(|(n, _)| n == name) {
            return Err(Error::DuplicateField(name.to_string()));
        }
        check_len(&format!("field `{name}`"), self.len(), values.len())?;
        check_finite(&format!("field `{name}`"), &values)?;
        self.fields.push((name.to_string(), values));
        Ok(())
    }
    /// A field by name.
    pub fn field(&self, name: &str) -> Result<&[Real]> {
        self.fields
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
            .ok_or_else(|| Error::UnknownField(name.to_string()))
    }
    /// The names of the fields, in the order they were added.
    pub fn field_names(&self) -> impl Iterator<Item = &str> {
        self.fields.iter().map(|(n, _)| n.as_str())
    }
    /// Removes and returns a field.
    pub fn take_field(&mut self, name: &str) -> Result<Vec<Real>> {
        let i = self.fields.iter().position(|(n, _)| n == name).ok_or_else(|| Error::UnknownField(name.to_string()))?;
        Ok(self.fields.remove(i).1)
    }

    /// The set with its particles in another order: particle `i` of the result is particle
    /// `order[i]` of this one (positions, metrics and fields). Fails unless `order` is a
    /// permutation of the particles. With [`curve_order`](crate::neighbors::curve_order), the
    /// order searches and builds use internally: on a set so ordered they skip their own
    /// reordering and read neighbours from nearby memory.
    pub fn reordered(&self, order: &[usize]) -> Result<Self> {
        use rayon::prelude::*;
        check_len("order (one index per particle)", self.len(), order.len())?;
        match first_misplaced(order, self.len()) {
            Some((i, false)) => {
                return Err(Error::param("order", format!("place {i}: particle {} appears twice", order[i])));
            }
            Some((i, true)) => {
                return Err(Error::param(
                    "order",
                    format!("place {i}: particle {} of a set of {}", order[i], self.len()),
                ));
            }
            None => {}
        }
        // The gathers in parallel.
        let pick = |v: &[Real]| order.par_iter().with_min_len(4096).map(|&p| v[p]).collect::<Vec<Real>>();
        let mut out = self.gathered(order);
        out.fields = self.fields.iter().map(|(n, v)| (n.clone(), pick(v))).collect();
        Ok(out)
    }

    /// The positions and metrics of the particles `order` (a permutation, unchecked), without the
    /// fields: the shape a search or a build reads.
    pub(crate) fn gathered(&self, order: &[usize]) -> Self {
        use rayon::prelude::*;
        debug_assert_eq!(order.len(), self.len());
        ParticleSet {
            positions: order.par_iter().with_min_len(4096).map(|&p| self.positions[p]).collect(),
            metrics: order.par_iter().with_min_len(4096).map(|&p| self.metrics[p]).collect(),
            fields: Vec::new(),
        }
    }

    /// Bytes of heap memory held per particle by positions and metrics (fields excluded).
    pub fn bytes_per_particle() -> usize {
        std::mem::size_of::<[Real; D]>() + std::mem::size_of::<M>()
    }
}
