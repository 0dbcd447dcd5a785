//! Inputs: point tables (x, y[, z] and fields) and smoothing tensors, read from CSV with the
//! file, line and column of anything wrong; and the names of the particles in messages.

use std::path::{Path, PathBuf};

use aniso_particles::io::csv::{self, Table};
use aniso_particles::prelude::*;
use nalgebra::Const;
use rayon::prelude::*;

use crate::budget::Budget;

/// The coordinate columns.
pub const AXES: [&str; 3] = ["x", "y", "z"];

/// Reads a CSV table after checking its size against the budget (the text and its parsed
/// columns, about three times the file).
pub fn read_table(path: &Path, budget: &Budget) -> Result<Table, String> {
    let size = std::fs::metadata(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?.len();
    budget.check(&format!("reading {}", path.display()), 3.0 * size as f64)?;
    csv::read(path).map_err(|e| e.to_string())
}

/// The dimension of a point table: 2 with columns x, y; 3 with x, y, z.
pub fn dimension(table: &Table, path: &Path) -> Result<usize, String> {
    let has = |c: &str| table.header.iter().any(|h| h == c);
    match (has("x"), has("y"), has("z")) {
        (true, true, false) => Ok(2),
        (true, true, true) => Ok(3),
        _ => Err(format!(
            "{}: the header must name the coordinate columns x and y (and z in 3D); it has {}",
            path.display(),
            table.header.join(",")
        )),
    }
}

/// The names of tensor columns: every entry `tij` row by row, or the upper triangle.
pub fn tensor_columns(d: usize) -> (Vec<String>, Vec<String>) {
    let full = (0..d).flat_map(|i| (0..d).map(move |j| format!("t{i}{j}"))).collect();
    let upper = (0..d).flat_map(|i| (i..d).map(move |j| format!("t{i}{j}"))).collect();
    (full, upper)
}

/// Whether a column holds a tensor entry (`t` followed by two axis digits).
pub fn is_tensor_column(name: &str, d: usize) -> bool {
    let b = name.as_bytes();
    b.len() == 3
        && b[0] == b't'
        && (b[1] as char).to_digit(10).is_some_and(|i| (i as usize) < d)
        && (b[2] as char).to_digit(10).is_some_and(|j| (j as usize) < d)
}

/// A point table, typed.
pub struct Points<const D: usize> {
    /// The file.
    pub path: PathBuf,
    /// Its table (fields and lines).
    pub table: Table,
    /// Positions.
    pub positions: Vec<[f64; D]>,
}

impl<const D: usize> Points<D>
where
    Const<D>: SpaceDim<D>,
{
    /// The positions of a table of dimension `D`.
    pub fn new(path: &Path, table: Table) -> Result<Self, String> {
        let cols: Vec<&[f64]> = (0..D).map(|k| table.column(AXES[k]).expect("checked by dimension()")).collect();
        let positions: Vec<[f64; D]> =
            (0..table.rows()).into_par_iter().with_min_len(4096).map(|i| std::array::from_fn(|k| cols[k][i])).collect();
        Ok(Points { path: path.to_path_buf(), table, positions })
    }

    /// A field column.
    pub fn field(&self, name: &str) -> Result<&[f64], String> {
        self.table.column(name).ok_or_else(|| {
            format!("no column `{name}` in {} (columns: {})", self.path.display(), self.table.header.join(","))
        })
    }

    /// The particle `p` in words: its line in the file and its coordinates.
    pub fn describe(&self, p: usize) -> String {
        match self.positions.get(p) {
            Some(x) => {
                let c: Vec<String> = x.iter().map(|v| format!("{v}")).collect();
                format!(
                    "particle {p} (line {} of {}, at ({}))",
                    self.table.line_of(p),
                    self.path.display(),
                    c.join(", ")
                )
            }
            None => format!("particle {p}"),
        }
    }
}

/// Whether a table holds tensors: `None` without tensor columns, `Some(symmetric)` with a complete
/// set (every entry, or the upper triangle), an error with only some of them.
pub fn tensor_layout(path: &Path, table: &Table, d: usize) -> Result<Option<bool>, String> {
    let (full, upper) = tensor_columns(d);
    let has_all = |names: &[String]| names.iter().all(|c| table.column(c).is_some());
    if has_all(&full) {
        return Ok(Some(false));
    }
    if has_all(&upper) {
        return Ok(Some(true));
    }
    match table.header.iter().find(|h| is_tensor_column(h, d)) {
        None => Ok(None),
        Some(h) => Err(format!(
            "{}: column `{h}` names a tensor entry, but the tensor columns are incomplete: give {} (T row by row) or {} \
             (a symmetric T), or rename the column",
            path.display(),
            full.join(","),
            upper.join(",")
        )),
    }
}

/// The tensors of a table with `n` rows: the columns `t00 … t(D−1)(D−1)`, or the upper triangle of
/// a symmetric `T` (other columns are ignored).
pub fn read_tensors<const D: usize>(path: &Path, table: &Table, n: usize) -> Result<Vec<Tensor<D>>, String>
where
    Const<D>: SpaceDim<D>,
{
    let (full, upper) = tensor_columns(D);
    let symmetric = match tensor_layout(path, table, D)? {
        Some(s) => s,
        None => {
            return Err(format!(
                "{}: the tensor columns must be {} (T row by row) or {} (a symmetric T); the header is {}",
                path.display(),
                full.join(","),
                upper.join(","),
                table.header.join(",")
            ));
        }
    };
    if table.rows() != n {
        return Err(format!("{}: {} tensor rows for {n} particles", path.display(), table.rows()));
    }
    let col = |i: usize, j: usize| -> &[f64] {
        let (a, b) = if symmetric { (i.min(j), i.max(j)) } else { (i, j) };
        table.column(&format!("t{a}{b}")).expect("checked above")
    };
    let cols: Vec<Vec<&[f64]>> = (0..D).map(|i| (0..D).map(|j| col(i, j)).collect()).collect();
    (0..n)
        .map(|p| {
            let t = Matrix::<D>::from_fn(|i, j| cols[i][j][p]);
            Tensor::from_entries(t).map_err(|e| {
                format!(
                    "{}, line {}: the tensor of particle {p}: {}",
                    path.display(),
                    table.line_of(p),
                    strip_particle(&e)
                )
            })
        })
        .collect()
}

/// An error's message without a leading "invalid metric of particle N: " (the caller names it).
fn strip_particle(e: &Error) -> String {
    match e {
        Error::InvalidMetric { reason, .. } => reason.clone(),
        other => other.to_string(),
    }
}

/// The message of a library error raised on the particles of `pts`, with the CSV line and the
/// coordinates of every particle it names, and what the user can do.
pub fn describe<const D: usize>(e: &Error, pts: &Points<D>) -> String
where
    Const<D>: SpaceDim<D>,
{
    match e {
        Error::TooFewNeighbors { particle, found, needed } => format!(
            "{}: found {found} neighbours, its basis of {needed} monomials needs at least {needed} \
             (--widen grows such supports; a lower --order needs fewer)",
            pts.describe(*particle)
        ),
        Error::RankDeficient { particle, condition, support } => format!(
            "{}: its {support} neighbours are in a degenerate position (condition estimate {condition:.2e}: \
             collinear or coplanar) (--widen grows such supports; --min-order K lowers the order where that \
             does not help)",
            pts.describe(*particle)
        ),
        Error::DuplicateParticles { first, second } => {
            format!("{} and {} have the same position", pts.describe(*first), pts.describe(*second))
        }
        Error::InvalidMetric { particle: Some(p), reason } => format!("the tensor of {}: {reason}", pts.describe(*p)),
        Error::NonFinite { what, index, value } if what.contains("position") => {
            format!("{}: coordinate {value} is not finite", pts.describe(*index))
        }
        Error::OutOfRange { index, value, limit, .. } => format!(
            "{}: coordinate {value:e} is beyond ±{limit:e}, where squared distances overflow (rescale the data)",
            pts.describe(*index)
        ),
        other => other.to_string(),
    }
}
