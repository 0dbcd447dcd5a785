//! Numeric CSV tables with a header line, through the `csv` crate (RFC 4180: quoted fields,
//! CRLF line ends, a byte-order mark) and `zmij` (the shortest decimal that reads back to the same
//! `f64`, in whichever of the plain and the exponent form is shorter: `1e300`, not 301 digits;
//! `84161976421887300`, not `8.41619764218873e16`). Errors name the file, the 1-based line and
//! the column.

use std::io::Write;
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
    /// The 1-based line of every data row in its file (blank lines are skipped, so rows and lines
    /// need not differ by a constant).
    pub lines: Vec<usize>,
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
    /// The 1-based file line of data row `row` (row + 2 for a table built in memory).
    pub fn line_of(&self, row: usize) -> usize {
        self.lines.get(row).copied().unwrap_or(row + 2)
    }
}

/// Parses CSV: a header line, then one row of numbers per line; blank lines are skipped. Every
/// value must be a finite number; column names must be unique and not empty. Large files without
/// quotes are split at line ends and their parts parsed in parallel (the same result).
pub fn parse_bytes(data: &[u8], file: &str) -> Result<Table> {
    let data = data.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(data);
    let parts = rayon::current_num_threads().max(1) * 4;
    if data.len() < (1 << 22) || parts == 1 || data.contains(&b'"') {
        return parse_table(data, file);
    }
    let Some((header, header_end, lines_before)) = header_of(data, file)? else {
        return parse_table(data, file);
    };
    let width = header.len();
    let mut t = Table { header, columns: vec![Vec::new(); width], lines: Vec::new() };
    let Some((rows, _)) = parse_body(&data[header_end..], file, lines_before, &mut t, 0, parts)? else {
        return parse_table(data, file);
    };
    t.truncate(rows);
    Ok(t)
}

/// The header of `data` (its first line with content), where the data rows begin, and the lines
/// up to there; `None` when the header's line holds rows too (records ended by a lone `\r`,
/// which cuts at line feeds do not see: all the rows were lost so, before).
fn header_of(data: &[u8], file: &str) -> Result<Option<(Vec<String>, usize, usize)>> {
    let mut pos = 0;
    let mut header_end = 0;
    let mut lines_before = 0;
    while pos < data.len() {
        let end = data[pos..].iter().position(|&b| b == b'\n').map_or(data.len(), |i| pos + i + 1);
        lines_before += 1;
        if !data[pos..end].iter().all(|b| b.is_ascii_whitespace()) {
            header_end = end;
            break;
        }
        pos = end;
    }
    let head = parse_table(&data[..header_end], file)?;
    Ok((head.rows() == 0).then_some((head.header, header_end, lines_before)))
}

impl Table {
    /// Keeps the first `rows` rows.
    fn truncate(&mut self, rows: usize) {
        for c in self.columns.iter_mut() {
            c.truncate(rows);
        }
        self.lines.truncate(rows);
    }

    /// Room for at least `len` rows (fresh zeros the threads that write them touch first, the
    /// rows before `keep` copied).
    fn room(&mut self, len: usize, keep: usize) {
        if self.lines.len() >= len {
            return;
        }
        let len = len.max(self.lines.len() + self.lines.len() / 4);
        for c in self.columns.iter_mut() {
            let mut v = vec![0.0; len];
            v[..keep].copy_from_slice(&c[..keep]);
            *c = v;
        }
        let mut v = vec![0; len];
        v[..keep].copy_from_slice(&self.lines[..keep]);
        self.lines = v;
    }
}

/// Parses the data lines `body` (after `lines_before` lines of the file; it ends at a line end
/// or at the end of the file) in parallel parts into the rows of `t` from row `at` on, and
/// returns the rows parsed and the line ends of `body`; `None` when a part holds more records
/// than line ends (records ended by a lone `\r`).
fn parse_body(
    body: &[u8],
    file: &str,
    lines_before: usize,
    t: &mut Table,
    at: usize,
    parts: usize,
) -> Result<Option<(usize, usize)>> {
    use rayon::prelude::*;
    // Split into parts at line ends.
    let mut cuts = vec![0];
    for i in 1..parts {
        let guess = (body.len() * i / parts).max(*cuts.last().unwrap());
        let cut = body[guess..].iter().position(|&b| b == b'\n').map_or(body.len(), |j| guess + j + 1);
        cuts.push(cut);
    }
    cuts.push(body.len());
    cuts.dedup();
    let newlines: Vec<usize> = cuts.par_windows(2).map(|w| count_newlines(&body[w[0]..w[1]])).collect();
    let mut first_line = vec![lines_before; newlines.len()];
    for i in 1..newlines.len() {
        first_line[i] = first_line[i - 1] + newlines[i - 1];
    }
    // Every part parsed straight into its place in the columns: a part has a row per line at
    // most (a line end closes a part but the last), and fewer only where lines are blank (then
    // the parts are moved together). Parts parsed into tables of their own and copied into the
    // columns afterwards touched 32 MB twice at 10⁶ rows of three columns (8 000 page faults).
    let places: Vec<usize> =
        cuts.windows(2).zip(&newlines).map(|(w, &nl)| nl + usize::from(body[w[1] - 1] != b'\n')).collect();
    let total: usize = places.iter().sum();
    t.room(at + total, at);
    let Table { header, columns, lines } = t;
    let mut parts = Vec::with_capacity(places.len());
    {
        let mut col_rest: Vec<&mut [Real]> = columns.iter_mut().map(|c| &mut c[at..at + total]).collect();
        let mut line_rest = &mut lines[at..at + total];
        for &r in &places {
            let cols: Vec<&mut [Real]> = col_rest
                .iter_mut()
                .map(|c| {
                    let (head, tail) = std::mem::take(c).split_at_mut(r);
                    *c = tail;
                    head
                })
                .collect();
            let (head, tail) = std::mem::take(&mut line_rest).split_at_mut(r);
            line_rest = tail;
            parts.push(Places { cols, lines: head, len: 0, over: false });
        }
    }
    let header: &[String] = header;
    let found: Vec<Result<Option<usize>>> = parts
        .into_par_iter()
        .zip(cuts.par_windows(2))
        .zip(&first_line)
        .map(|((mut out, w), &fl)| {
            parse_sequential(&body[w[0]..w[1]], file, fl, Some(header), &mut out)?;
            Ok(if out.over { None } else { Some(out.len) })
        })
        .collect();
    let found: Vec<Option<usize>> = found.into_iter().collect::<Result<_>>()?;
    let Some(found) = found.into_iter().collect::<Option<Vec<usize>>>() else {
        return Ok(None);
    };
    // Blank lines left room: the parts' rows moved together.
    let (mut to, mut from) = (at, at);
    for (&f, &p) in found.iter().zip(&places) {
        if to != from {
            for c in columns.iter_mut() {
                c.copy_within(from..from + f, to);
            }
            lines.copy_within(from..from + f, to);
        }
        to += f;
        from += p;
    }
    Ok(Some((to - at, newlines.iter().sum())))
}

/// Where [`parse_sequential`] puts the rows it reads.
trait Rows {
    /// Room for about `rows` rows of `width` values (a guess; more may come).
    fn start(&mut self, width: usize, rows: usize);
    /// Value `j` of the current row.
    fn value(&mut self, j: usize, v: Real);
    /// The current row, at its 1-based line, is complete.
    fn end_row(&mut self, line: usize);
}

impl Rows for Table {
    fn start(&mut self, width: usize, rows: usize) {
        self.columns = (0..width).map(|_| Vec::with_capacity(rows)).collect();
        self.lines = Vec::with_capacity(rows);
    }
    fn value(&mut self, j: usize, v: Real) {
        self.columns[j].push(v);
    }
    fn end_row(&mut self, line: usize) {
        self.lines.push(line);
    }
}

/// A part's place in the columns: room for as many rows as it has lines.
struct Places<'a> {
    cols: Vec<&'a mut [Real]>,
    lines: &'a mut [usize],
    /// Rows written.
    len: usize,
    /// Whether more rows came than there was room for (the rows past the room are dropped).
    over: bool,
}

impl Rows for Places<'_> {
    fn start(&mut self, _: usize, _: usize) {}
    fn value(&mut self, j: usize, v: Real) {
        match self.cols[j].get_mut(self.len) {
            Some(slot) => *slot = v,
            None => self.over = true,
        }
    }
    fn end_row(&mut self, line: usize) {
        match self.lines.get_mut(self.len) {
            Some(slot) => {
                *slot = line;
                self.len += 1;
            }
            None => self.over = true,
        }
    }
}

/// The line ends of `data`, counted in bytes 255 at a time (a count in `usize` was vectorized
/// two bytes to a register: 6 % of the samples of reading 10⁶ rows).
fn count_newlines(data: &[u8]) -> usize {
    data.chunks(255).map(|c| usize::from(c.iter().fold(0u8, |n, &b| n + u8::from(b == b'\n')))).sum()
}

/// Parses `data` (lines after `line_offset` lines of the file) into `out`, and returns the
/// header: with `header`, every line is a data row of that header, else the first line with
/// content is the header.
fn parse_sequential<R: Rows>(
    data: &[u8],
    file: &str,
    line_offset: usize,
    header: Option<&[String]>,
    out: &mut R,
) -> Result<Vec<String>> {
    let err = |line: usize, column: usize, reason: String| Error::Parse {
        file: file.to_string(),
        line: line + line_offset,
        column,
        reason,
    };
    // Fields are trimmed here, as slices: the reader's own trimming copies every record (it was
    // a quarter of the parse of 10⁶ rows, in allocations).
    let mut rd = ::csv::ReaderBuilder::new().has_headers(false).flexible(true).from_reader(data);
    let mut rec = ::csv::ByteRecord::new();
    let mut header: Option<Vec<String>> = header.map(|h| h.to_vec());
    if let Some(h) = &header {
        out.start(h.len(), 0);
    }
    loop {
        let more = rd.read_byte_record(&mut rec).map_err(|e| {
            let line = e.position().map_or(1, |p| p.line() as usize);
            err(line, 1, format!("malformed CSV: {e}"))
        })?;
        if !more {
            break;
        }
        // A record after blank lines starts (in the reader's positions, which count the lines)
        // at the first of them: its line is that of its first content byte.
        let (mut b, mut line) = rec.position().map_or((0, 1), |p| (p.byte() as usize, p.line() as usize));
        while b < data.len() && (data[b] == b'\n' || data[b] == b'\r') {
            line += usize::from(data[b] == b'\n');
            b += 1;
        }
        if rec.iter().all(|f| f.trim_ascii().is_empty()) {
            continue;
        }
        match &header {
            None => {
                let mut h = Vec::with_capacity(rec.len());
                for (j, f) in rec.iter().map(<[u8]>::trim_ascii).enumerate() {
                    let name =
                        std::str::from_utf8(f).map_err(|_| err(line, j + 1, "column name is not UTF-8".into()))?;
                    if name.is_empty() {
                        return Err(err(line, j + 1, "empty column name".into()));
                    }
                    if h.iter().any(|x: &String| x == name) {
                        return Err(err(line, j + 1, format!("duplicate column name `{name}`")));
                    }
                    h.push(name.to_string());
                }
                out.start(h.len(), 0);
                header = Some(h);
            }
            Some(h) => {
                if rec.len() != h.len() {
                    return Err(err(
                        line,
                        rec.len().min(h.len()) + 1,
                        format!("expected {} values, found {}", h.len(), rec.len()),
                    ));
                }
                for (j, f) in rec.iter().map(<[u8]>::trim_ascii).enumerate() {
                    let t = std::str::from_utf8(f).unwrap_or("");
                    let v: Real = t
                        .parse()
                        .map_err(|_| err(line, j + 1, format!("`{}` is not a number", String::from_utf8_lossy(f))))?;
                    if !v.is_finite() {
                        return Err(err(line, j + 1, format!("`{t}` is not finite")));
                    }
                    out.value(j, v);
                }
                out.end_row(line + line_offset);
            }
        }
    }
    header.ok_or_else(|| err(1, 1, "empty file: a header line is required".into()))
}

/// [`parse_sequential`] into a table of its own.
fn parse_table(data: &[u8], file: &str) -> Result<Table> {
    let mut t = Table { header: Vec::new(), columns: Vec::new(), lines: Vec::new() };
    t.header = parse_sequential(data, file, 0, None, &mut t)?;
    Ok(t)
}

/// Parses CSV text (see [`parse_bytes`]).
pub fn parse(text: &str, file: &str) -> Result<Table> {
    parse_bytes(text.as_bytes(), file)
}

/// Reads and parses a CSV file. A regular file of 16 MB or more is read 8 MB at a time, each
/// block parsed in parallel parts while the next is read; the others (and files whose lines
/// cannot be cut at line feeds: quotes, lone CRs) are read whole, then parsed
/// ([`parse_bytes`]). The same table either way.
pub fn read(path: &Path) -> Result<Table> {
    let io = |e: std::io::Error| Error::Io(format!("cannot read {}: {e}", path.display()));
    let name = path.display().to_string();
    if let Some(t) = read_in_blocks(path, &name).map_err(io)? {
        return t;
    }
    let data = read_bytes(path).map_err(io)?;
    parse_bytes(&data, &name)
}

/// The bytes of a block of a file read by [`read_in_blocks`].
const BLOCK: usize = 1 << 23;

/// Reads `file` on into `buf` until it is full or the file ends; the bytes read.
fn read_full(mut file: &std::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    use std::io::Read;
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// A large regular file (16 MB or more, two threads or more) parsed a block of 8 MB at a time:
/// each block, cut at its last line end, parsed in parallel parts into the columns while the
/// next block is read into a second buffer (the rest of a cut line carried over). Reading the
/// whole file first touched a buffer as large as the file (58 MB, 11 000 page faults of a 10⁶-row
/// `derive`); two blocks are reused instead. The columns are sized from the line ends of the
/// first block (fresh zeros, first touched by the threads that parse into them; grown if
/// short). `None` (the caller reads the file whole) for a smaller file or one thread, and for a
/// file the parts cannot be cut at line ends for: quotes, records ended by a lone `\r`, a line
/// longer than a block.
fn read_in_blocks(path: &Path, file_name: &str) -> std::io::Result<Option<Result<Table>>> {
    let file = std::fs::File::open(path)?;
    let meta = file.metadata()?;
    let threads = rayon::current_num_threads();
    if !meta.is_file() || meta.len() < (1 << 24) || threads < 2 {
        return Ok(None);
    }
    let parts = threads * 4;
    let (mut cur, mut next) = (vec![0u8; BLOCK], vec![0u8; BLOCK]);
    let mut filled = read_full(&file, &mut cur)?;
    let mut eof = filled < BLOCK;
    let bom = if cur[..filled].starts_with(b"\xEF\xBB\xBF") { 3 } else { 0 };
    let first = &cur[bom..filled];
    // A header that is not whole inside the first block (or an error, which the whole file's
    // parse then names): the file read whole.
    let (header, header_end, mut line_count) = match header_of(first, file_name) {
        Ok(Some(h)) if h.1 < first.len() || eof => h,
        _ => return Ok(None),
    };
    let width = header.len();
    let per_byte = count_newlines(first) as f64 / first.len() as f64;
    let guess = (per_byte * meta.len() as f64 * 1.02) as usize + 1024;
    let mut t = Table { header, columns: vec![vec![0.0; guess]; width], lines: vec![0; guess] };
    let mut start = bom + header_end;
    let mut rows = 0;
    loop {
        let data = &cur[..filled];
        if data[start..].contains(&b'"') {
            return Ok(None);
        }
        // Up to the block's last line end (all of it at the end of the file).
        let cut = if eof {
            filled
        } else {
            match data.iter().rposition(|&b| b == b'\n') {
                Some(i) if i >= start => i + 1,
                _ => return Ok(None),
            }
        };
        let carry = filled - cut;
        next[..carry].copy_from_slice(&cur[cut..filled]);
        let (body, room) = (&cur[start..cut], &mut next[carry..]);
        let (parsed, got) = rayon::join(
            || parse_body(body, file_name, line_count, &mut t, rows, parts),
            || if eof { Ok(0) } else { read_full(&file, room) },
        );
        match parsed {
            Err(e) => return Ok(Some(Err(e))),
            Ok(None) => return Ok(None),
            Ok(Some((r, nl))) => {
                rows += r;
                line_count += nl;
            }
        }
        if eof {
            break;
        }
        let got = got?;
        std::mem::swap(&mut cur, &mut next);
        filled = carry + got;
        eof = filled < BLOCK;
        start = 0;
    }
    t.truncate(rows);
    Ok(Some(Ok(t)))
}

/// A file's bytes; a large regular file is read in parts by the pool's threads at once (the
/// copy out of the page cache and the first touch of the buffer are most of a read: 42 ms for
/// a 58 MB file in one thread here). A file that is not as long as it was said to be when the
/// parts are read (it changed meanwhile) is read again in one go.
fn read_bytes(path: &Path) -> std::io::Result<Vec<u8>> {
    #[cfg(unix)]
    {
        use rayon::prelude::*;
        use std::os::unix::fs::FileExt;
        let file = std::fs::File::open(path)?;
        let meta = file.metadata()?;
        let len = meta.len() as usize;
        let threads = rayon::current_num_threads();
        if meta.is_file() && len >= (1 << 24) && threads > 1 {
            let mut data = vec![0u8; len];
            let part = len.div_ceil(threads * 4);
            let whole = data
                .par_chunks_mut(part)
                .enumerate()
                .try_for_each(|(i, chunk)| file.read_exact_at(chunk, (i * part) as u64));
            // Nothing past the length the parts were cut for.
            let mut probe = [0u8; 1];
            if whole.is_ok() && file.read_at(&mut probe, len as u64)? == 0 {
                return Ok(data);
            }
        }
    }
    std::fs::read(path)
}

/// Appends the shortest decimal that reads back to `v`, in the shorter of the plain and the
/// exponent form (plain where that takes at most six characters: `1000`, not `1e3`).
fn push_number(out: &mut Vec<u8>, buf: &mut zmij::Buffer, exp: &mut String, v: Real) {
    use std::fmt::Write as _;
    if !v.is_finite() {
        out.extend_from_slice(if v.is_nan() {
            b"NaN"
        } else if v > 0.0 {
            b"inf"
        } else {
            b"-inf"
        });
        return;
    }
    let (s, exponent) = super::shortest(buf, v);
    if !exponent.is_empty() {
        // The exponent form, with the fewest digits; a large number of few digits is shorter in
        // full (`84161976421887300`, not `8.41619764218873e16`). From 10²¹ on the plain form has
        // 22 digits or more, the exponent form at most 22 characters.
        if (1.0..1e21).contains(&v.abs()) {
            exp.clear();
            let _ = write!(exp, "{v}");
            if exp.len() < s.len() + exponent.len() {
                out.extend_from_slice(exp.as_bytes());
                return;
            }
        }
        out.extend_from_slice(s.as_bytes());
        out.extend_from_slice(exponent.as_bytes());
        return;
    }
    // zmij writes integers as `1.0`; drop the `.0` (a shorter, equally exact form).
    let s = s.strip_suffix(".0").unwrap_or(s);
    // Only zero padding, leading (`0.0000123`) or trailing (`12300000`), can be shorter with an
    // exponent: zeros between digits are digits of the exponent form too.
    if s.len() > 6 && (s.ends_with("000") || s.starts_with("0.00") || s.starts_with("-0.00")) {
        // `{:e}` is the shortest round-trip mantissa with an exponent: `1e10`, `1.5e-7`.
        exp.clear();
        let _ = write!(exp, "{v:e}");
        if exp.len() < s.len() {
            out.extend_from_slice(exp.as_bytes());
            return;
        }
    }
    out.extend_from_slice(s.as_bytes());
}

/// Writes named columns as CSV to `w`. Column names must be unique, not empty and free of
/// commas, quotes and line breaks; every column must have the same length. Columns may be owned
/// (`Vec<f64>`) or borrowed (`&[f64]`: a table's own columns written without copying them).
pub fn write_to<W: Write + ?Sized, C: AsRef<[Real]> + Sync>(w: &mut W, header: &[String], columns: &[C]) -> Result<()> {
    crate::error::check_len("columns (one per header name)", header.len(), columns.len())?;
    for (j, h) in header.iter().enumerate() {
        if h.is_empty() || h.contains([',', '"', '\n', '\r']) {
            return Err(Error::param(
                "header",
                format!("column name `{h}` is empty or holds a comma, quote or line break"),
            ));
        }
        if header[..j].contains(h) {
            return Err(Error::param("header", format!("column name `{h}` appears twice")));
        }
    }
    let n = columns.first().map_or(0, |c| c.as_ref().len());
    for (h, c) in header.iter().zip(columns) {
        crate::error::check_len(&format!("column `{h}`"), n, c.as_ref().len())?;
    }
    let io = |e: std::io::Error| Error::Io(format!("write failed: {e}"));
    w.write_all(header.join(",").as_bytes()).map_err(io)?;
    w.write_all(b"\n").map_err(io)?;
    // Rows formatted in parallel chunks, written in order a batch of chunks at a time (batches
    // of 16 chunks, not all of them at once: the disk writes the first batches while the next are
    // formatted, when the writer syncs as it goes).
    use rayon::prelude::*;
    const ROWS: usize = 16384;
    const BATCH: usize = 16;
    let chunks: Vec<usize> = (0..n.div_ceil(ROWS)).collect();
    for batch in chunks.chunks(BATCH) {
        let parts: Vec<Vec<u8>> = batch
            .par_iter()
            .map(|&c| {
                let mut out = Vec::with_capacity(ROWS * columns.len() * 20);
                let mut buf = zmij::Buffer::new();
                let mut exp = String::new();
                for i in c * ROWS..((c + 1) * ROWS).min(n) {
                    for (j, col) in columns.iter().enumerate() {
                        if j > 0 {
                            out.push(b',');
                        }
                        push_number(&mut out, &mut buf, &mut exp, col.as_ref()[i]);
                    }
                    out.push(b'\n');
                }
                out
            })
            .collect();
        for part in parts {
            w.write_all(&part).map_err(io)?;
        }
    }
    w.flush().map_err(io)
}

/// Writes named columns as CSV to the file `path` (see [`write_to`]).
pub fn write<C: AsRef<[Real]> + Sync>(path: &Path, header: &[String], columns: &[C]) -> Result<()> {
    let f = std::fs::File::create(path).map_err(|e| Error::Io(format!("cannot write {}: {e}", path.display())))?;
    let mut w = std::io::BufWriter::new(f);
    write_to(&mut w, header, columns).map_err(|e| match e {
        Error::Io(m) => Error::Io(format!("cannot write {}: {m}", path.display())),
        other => other,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The count by bytes equals a plain count, on lengths about the 255-byte blocks and on
    /// blocks of line ends only (the most a byte counter holds).
    #[test]
    fn newlines_are_counted_exactly() {
        let text: Vec<u8> = (0..3000u32).map(|i| if (i * 7919) % 11 < 3 { b'\n' } else { b'1' }).collect();
        for len in [0, 1, 254, 255, 256, 509, 510, 511, 2999, 3000] {
            let want = text[..len].iter().filter(|&&b| b == b'\n').count();
            assert_eq!(count_newlines(&text[..len]), want, "length {len}");
        }
        assert_eq!(count_newlines(&[b'\n'; 1000]), 1000);
    }

    /// The parallel parse (parts parsed into their places in the columns) equals the parse in
    /// one part on texts large enough to be cut: line ends `\n`, `\r\n`, a lone `\r`, and the
    /// two last mixed (more records than line feeds: parsed again in one go), runs of blank lines, no line end after
    /// the last row, and rows of one part fewer than its lines.
    #[test]
    fn parts_parse_into_place_as_one_part() {
        for (eol, blank_every, last_eol) in [
            ("\n", 0, true),
            ("\n", 0, false),
            ("\r\n", 37, true),
            ("\r", 0, true),
            ("\r\r", 0, true),
            ("\n", 5000, false),
        ] {
            let mut text = String::from("x , y,u");
            text += if eol == "\r\r" { "\n" } else { eol };
            let mut i = 0u64;
            while text.len() <= (1 << 22) + 4096 {
                if blank_every > 0 && i % blank_every == 3 {
                    text += eol;
                    text += "  ";
                    text += eol;
                }
                text += &format!("{},{},{}", i as f64 * 1e-3, (i as f64).sqrt(), -(i as f64 * 0.1).sin());
                // "\r\r": a row ended by a lone `\r` every other row, the others by `\n`.
                text += if eol == "\r\r" { ["\n", "\r"][(i % 2) as usize] } else { eol };
                i += 1;
            }
            if !last_eol {
                text.truncate(text.len() - eol.len());
            }
            let want = parse_table(text.as_bytes(), "t").unwrap();
            let got = parse(&text, "t").unwrap();
            assert_eq!(got.rows(), i as usize, "eol {eol:?} blank {blank_every} last {last_eol}");
            assert_eq!(got, want, "eol {eol:?} blank {blank_every} last {last_eol}");
        }
    }

    /// Rows over several batches of chunks are written in order, each as its numbers formatted
    /// one by one; the columns may be borrowed slices.
    #[test]
    fn batches_of_rows_are_written_in_order() {
        let n = 16 * 16384 + 16384 + 5;
        let a: Vec<Real> = (0..n).map(|i| i as Real * 0.25).collect();
        let b: Vec<Real> = (0..n).map(|i| (i as Real).sqrt() * -1e-7).collect();
        let mut out = Vec::new();
        write_to(&mut out, &["a".to_string(), "b".to_string()], &[a.as_slice(), b.as_slice()]).unwrap();
        let mut want = b"a,b\n".to_vec();
        let (mut buf, mut exp) = (zmij::Buffer::new(), String::new());
        for i in 0..n {
            push_number(&mut want, &mut buf, &mut exp, a[i]);
            want.push(b',');
            push_number(&mut want, &mut buf, &mut exp, b[i]);
            want.push(b'\n');
        }
        assert!(out == want, "the written rows differ from the rows formatted one by one");
    }

    /// Spaces around fields and names, CRLF line ends, blank lines, a byte-order mark and a quoted
    /// field: the values, and the 1-based line of every row and of a bad value.
    #[test]
    fn trims_fields_and_names_the_lines() {
        let text = "\u{feff} x , y \r\n\r\n 1 ,\t2.5\r\n\"3\" , -4e1 \r\n\r\n\r\n5,6\r\n";
        let t = parse(text, "t").unwrap();
        assert_eq!(t.header, ["x", "y"]);
        assert_eq!(t.columns, [vec![1.0, 3.0, 5.0], vec![2.5, -40.0, 6.0]]);
        assert_eq!(t.lines, [3, 4, 7]);
        let bad = "x,y\n\n1,2\n\n3, oops \n";
        let e = parse(bad, "bad").unwrap_err();
        assert!(matches!(e, Error::Parse { line: 5, column: 2, .. }), "{e}");
        assert!(e.to_string().contains("`oops`"), "{e}");
        let blank_name = "x, ,y\n1,2,3\n";
        assert!(matches!(parse(blank_name, "b").unwrap_err(), Error::Parse { line: 1, column: 2, .. }));
    }

    /// Numbers that zmij writes with zero padding take the exponent where that is shorter, and
    /// every number reads back exactly.
    #[test]
    fn writes_the_shortest_exact_form() {
        let v = vec![
            1e10,
            1.5e-7,
            0.000123,
            12300000.0,
            0.1,
            -2.0,
            1e300,
            123456789.0,
            1e22,
            -2.5e-300,
            5e-324,
            f64::MAX,
            -0.0,
            84161976421887300.0,
        ];
        let mut out = Vec::new();
        write_to(&mut out, &["v".to_string()], std::slice::from_ref(&v)).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(
            text,
            "v\n1e10\n1.5e-7\n1.23e-4\n1.23e7\n0.1\n-2\n1e300\n123456789\n1e22\n-2.5e-300\n5e-324\n1.7976931348623157e308\n-0\n84161976421887300\n"
        );
        let back = &parse(&text, "v").unwrap().columns[0];
        assert!(back.iter().zip(&v).all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    /// Every finite `f64` (seeded random bit patterns over all exponents, values of a unit
    /// square's coordinates, numbers of few digits at every scale) reads back to the same bits,
    /// with no exponent sign `+` and no `.0` tail, as long as the shorter of the standard
    /// library's shortest plain and exponent forms, and plain where that takes at most six
    /// characters (`1000`, not `1e3`).
    #[test]
    fn every_number_reads_back_exactly() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut v: Vec<Real> = Vec::new();
        while v.len() < 100_000 {
            let x = Real::from_bits(rng.random::<u64>());
            if x.is_finite() {
                v.push(x);
            }
        }
        v.extend((0..100_000).map(|_| rng.random::<Real>()));
        // Few digits at every scale: leading and trailing zero padding, zeros between digits.
        v.extend((0..100_000).map(|_| {
            let digits = rng.random_range(1..100_000) as Real * [1.0, -1.0][rng.random_range(0..2)];
            digits * (10.0 as Real).powi(rng.random_range(-14..22))
        }));
        let mut out = Vec::new();
        write_to(&mut out, &["v".to_string()], std::slice::from_ref(&v)).unwrap();
        let text = String::from_utf8(out).unwrap();
        for (line, x) in text.lines().skip(1).zip(&v) {
            assert!(!line.contains('+') && !line.ends_with(".0"), "{line}");
            let (fixed, exp) = (format!("{x}"), format!("{x:e}"));
            if fixed.len() <= 6 {
                assert_eq!(line, fixed, "six characters or fewer stay plain");
            } else {
                assert_eq!(line.len(), fixed.len().min(exp.len()), "{line} against {fixed} and {exp}");
            }
        }
        let back = &parse(&text, "v").unwrap().columns[0];
        assert_eq!(back.len(), v.len());
        assert!(back.iter().zip(&v).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}
