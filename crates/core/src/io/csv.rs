//! Numeric CSV tables with a header line. Errors name the file, line and column.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{Error, Result};
use crate::space::Real;

/// A numeric table: named columns of equal length.
#[derive(Clone, Debug, PartialEq)]
pub struct Table {
    /// Column names, in file order.
    pub header: Vec<String>,
    /// Column values.
    pub columns: Vec<Vec<Real>>,
}

impl Table {
    /// Number of data rows.
    pub fn rows(&self) -> usize {
        self.columns.first().map_or(0, |c| c.len())
    }
    /// A column by name.
    pub fn column(&self, name: &str) -> Option<&[Real]> {
        self.header.iter().position(|h| h == name).map(|i| self.columns[i].as_slice())
    }
}

/// Parses CSV text: a header line, then one row of numbers per line; blank lines are skipped.
/// Every value must be a finite number.
pub fn parse(text: &str, file: &str) -> Result<Table> {
    let err =
        |line: usize, column: usize, reason: String| Error::Parse { file: file.to_string(), line, column, reason };
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (hl, header_line) = lines.next().ok_or_else(|| err(1, 1, "empty file: a header line is required".into()))?;
    let header: Vec<String> =
        header_line.split(',').map(|s| s.trim().trim_start_matches('\u{feff}').to_string()).collect();
    for (j, h) in header.iter().enumerate() {
        if h.is_empty() {
            return Err(err(hl + 1, j + 1, "empty column name".into()));
        }
        if header[..j].contains(h) {
            return Err(err(hl + 1, j + 1, format!("duplicate column name `{h}`")));
        }
    }
    let mut columns = vec![Vec::new(); header.len()];
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != header.len() {
            return Err(err(
                i + 1,
                fields.len().min(header.len()) + 1,
                format!("expected {} values, found {}", header.len(), fields.len()),
            ));
        }
        for (j, f) in fields.iter().enumerate() {
            let t = f.trim();
            let v: Real = t.parse().map_err(|_| err(i + 1, j + 1, format!("`{t}` is not a number")))?;
            if !v.is_finite() {
                return Err(err(i + 1, j + 1, format!("`{t}` is not finite")));
            }
            columns[j].push(v);
        }
    }
    Ok(Table { header, columns })
}

/// Reads and parses a CSV file.
pub fn read(path: &Path) -> Result<Table> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    parse(&text, &path.display().to_string())
}

/// Writes named columns as CSV (shortest round-trip decimal representation).
pub fn write(path: &Path, header: &[String], columns: &[Vec<Real>]) -> Result<()> {
    let n = columns.first().map_or(0, |c| c.len());
    let mut s = header.join(",");
    s.push('\n');
    for i in 0..n {
        for (j, c) in columns.iter().enumerate() {
            if j > 0 {
                s.push(',');
            }
            let _ = write!(s, "{}", c[i]);
        }
        s.push('\n');
    }
    std::fs::write(path, s).map_err(|e| Error::Io(format!("cannot write {}: {e}", path.display())))
}
