//! `aniso-particles`: the library as a file-in, file-out command-line tool.
//!
//! ```text
//! aniso-particles derive --points P.csv --field u --op dx --order 2 --out O.csv
//!                        [--tensors T.csv] [--spacing H] [--support N] [--widen] [--report R.json]
//! ```
//! Every failure prints a message and exits with code 2.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::io::csv;
use aniso_particles::kernel::default_support;
use aniso_particles::neighbors::local_spacing;
use aniso_particles::prelude::*;
use nalgebra::Const;

const USAGE: &str = "usage:
  aniso-particles derive --points P.csv --field u --op OP --out O.csv [--order R]
                         [--tensors T.csv] [--spacing H] [--support N] [--widen] [--report R.json]

  --points   CSV with a header: columns x,y (2D) or x,y,z (3D) and named fields
  --field    the field to differentiate
  --op       dx dy dz dxx dyy dzz dxy dxz dyz lap grad, or a multi-index such as d[2,1]
             (several, comma-separated: --op dx,dyy)
  --order    order of accuracy r >= 1 (default 2)
  --tensors  CSV, one row per particle: the smoothing tensor T row by row (t00,t01,t10,t11 in
             2D, nine columns in 3D); its columns are the ellipse axes, of the order of the spacing
  --spacing  isotropic kernel width (default: each particle's local spacing)
  --support  target neighbour count that sets the cut-off (default: max(2.5 m, 12|24), m = basis size)
  --widen    widen the support of particles with too few neighbours instead of failing
  --report   JSON with n, dim, op, order, timings_s, support, cond_max

  The output CSV has one column per operator, named as given (d[2,1] becomes d_2_1).";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match std::panic::catch_unwind(|| run(&args)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(msg)) => {
            eprintln!("aniso-particles: {msg}");
            ExitCode::from(2)
        }
        Err(_) => {
            eprintln!("aniso-particles: internal error (please report it with the input that caused it)");
            ExitCode::from(2)
        }
    }
}

struct Options {
    flags: HashMap<String, String>,
    switches: Vec<String>,
}

impl Options {
    fn parse(args: &[String], known: &[&str], known_switches: &[&str]) -> Result<Self, String> {
        let mut flags = HashMap::new();
        let mut switches = Vec::new();
        let mut it = args.iter();
        while let Some(a) = it.next() {
            let key = a.strip_prefix("--").ok_or_else(|| format!("unexpected argument `{a}`\n{USAGE}"))?;
            if known_switches.contains(&key) {
                switches.push(key.to_string());
                continue;
            }
            if !known.contains(&key) {
                return Err(format!("unknown option `--{key}`\n{USAGE}"));
            }
            let v = it.next().ok_or_else(|| format!("option `--{key}` needs a value"))?;
            if flags.insert(key.to_string(), v.clone()).is_some() {
                return Err(format!("option `--{key}` given twice"));
            }
        }
        Ok(Options { flags, switches })
    }
    fn get(&self, k: &str) -> Option<&str> {
        self.flags.get(k).map(|s| s.as_str())
    }
    fn need(&self, k: &str) -> Result<&str, String> {
        self.get(k).ok_or_else(|| format!("missing `--{k}`\n{USAGE}"))
    }
    fn number(&self, k: &str) -> Result<Option<f64>, String> {
        match self.get(k) {
            None => Ok(None),
            Some(v) => match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(Some(x)),
                _ => Err(format!("`--{k}` must be a positive number, got `{v}`")),
            },
        }
    }
}

fn run(args: &[String]) -> Result<(), String> {
    match args.first().map(|s| s.as_str()) {
        Some("derive") => derive(&args[1..]),
        Some("-h") | Some("--help") | Some("help") => {
            println!("{USAGE}");
            Ok(())
        }
        Some(c) => Err(format!("unknown command `{c}`\n{USAGE}")),
        None => Err(USAGE.to_string()),
    }
}

fn derive(args: &[String]) -> Result<(), String> {
    let o = Options::parse(
        args,
        &["points", "field", "op", "order", "out", "tensors", "spacing", "support", "report"],
        &["widen"],
    )?;
    let points = PathBuf::from(o.need("points")?);
    let table = csv::read(&points).map_err(|e| e.to_string())?;
    let has = |c: &str| table.header.iter().any(|h| h == c);
    if !has("x") || !has("y") {
        return Err(format!("{}: the header must name columns x and y (and z in 3D)", points.display()));
    }
    if has("z") { derive_dim::<3>(&o, &table) } else { derive_dim::<2>(&o, &table) }
}

fn parse_ops<const D: usize>(spec: &str) -> Result<Vec<Operator<D>>, String>
where
    Const<D>: SpaceDim<D>,
{
    let mut ops = Vec::new();
    // Split on commas outside brackets.
    let mut depth = 0;
    let mut cur = String::new();
    let mut parts = Vec::new();
    for ch in spec.chars() {
        match ch {
            '[' => depth += 1,
            ']' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(ch);
    }
    parts.push(cur);
    let axis = |c: char| "xyz".find(c).filter(|&a| a < D);
    for p in parts.iter().map(|p| p.trim()) {
        let bad =
            || format!("unknown operator `{p}` for {D}D data (use dx dy dz dxx dyy dzz dxy dxz dyz lap grad d[..])");
        if p == "grad" {
            ops.extend(Operator::<D>::gradient());
        } else if p == "lap" {
            ops.push(Operator::laplacian());
        } else if let Some(inner) = p.strip_prefix("d[").and_then(|s| s.strip_suffix(']')) {
            let v: Vec<u8> =
                inner.split(',').map(|s| s.trim().parse::<u8>()).collect::<Result<_, _>>().map_err(|_| bad())?;
            if v.len() != D || v.iter().map(|&b| b as usize).sum::<usize>() > 12 {
                return Err(format!("`{p}` needs {D} entries with a total order of at most 12"));
            }
            // A comma-free column name for the output CSV: d[2,1] → d_2_1.
            let name = format!("d_{}", v.iter().map(|b| b.to_string()).collect::<Vec<_>>().join("_"));
            ops.push(Operator::derivative(MultiIndex(std::array::from_fn(|k| v[k]))).named(&name));
        } else if let Some(ax) = p.strip_prefix('d') {
            let chars: Vec<char> = ax.chars().collect();
            match chars.as_slice() {
                [a] => ops.push(Operator::partial(axis(*a).ok_or_else(bad)?, 1).map_err(|e| e.to_string())?),
                [a, b] => {
                    let (i, j) = (axis(*a).ok_or_else(bad)?, axis(*b).ok_or_else(bad)?);
                    ops.push(Operator::second(i, j).map_err(|e| e.to_string())?.named(p));
                }
                _ => return Err(bad()),
            }
        } else {
            return Err(bad());
        }
    }
    Ok(ops)
}

fn derive_dim<const D: usize>(o: &Options, table: &csv::Table) -> Result<(), String>
where
    Const<D>: SpaceDim<D>,
{
    let t_total = Instant::now();
    let names = ["x", "y", "z"];
    let cols: Vec<&[f64]> = (0..D).map(|k| table.column(names[k]).expect("checked")).collect();
    let n = table.rows();
    let positions: Vec<[f64; D]> = (0..n).map(|i| std::array::from_fn(|k| cols[k][i])).collect();
    let field_name = o.need("field")?;
    let u = table
        .column(field_name)
        .ok_or_else(|| format!("no column `{field_name}` in the points file (columns: {})", table.header.join(",")))?
        .to_vec();
    let ops = parse_ops::<D>(o.need("op")?)?;
    let order = match o.get("order") {
        None => 2,
        Some(v) => v
            .parse::<usize>()
            .ok()
            .filter(|&r| (1..=8).contains(&r))
            .ok_or_else(|| format!("`--order` must be an integer from 1 to 8, got `{v}`"))?,
    };
    let out = PathBuf::from(o.need("out")?);
    let m = ops
        .iter()
        .map(|op| op.basis(order, true).map(|b| b.len()))
        .collect::<Result<Vec<_>>>()
        .map_err(|e| e.to_string())?;
    let m = m.into_iter().max().unwrap_or(1);
    let support = match o.get("support") {
        None => default_support(D, m),
        Some(_) => o.number("support")?.expect("present"),
    };
    let mut dcpse = DcPse::with_kernel(order, Kernel::with_expected_support(D, support).map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    if o.switches.iter().any(|s| s == "widen") {
        dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 30 };
    }
    let result = match o.get("tensors") {
        Some(path) => {
            let path = PathBuf::from(path);
            if o.get("spacing").is_some() {
                return Err("give either `--tensors` or `--spacing`, not both".into());
            }
            let tt = csv::read(&path).map_err(|e| e.to_string())?;
            if tt.columns.len() != D * D {
                return Err(format!(
                    "{}: expected {} tensor columns, found {}",
                    path.display(),
                    D * D,
                    tt.columns.len()
                ));
            }
            if tt.rows() != n {
                return Err(format!("{}: {} tensor rows for {n} particles", path.display(), tt.rows()));
            }
            let metrics = (0..n)
                .map(|i| {
                    let t = Matrix::<D>::from_fn(|r, c| tt.columns[r * D + c][i]);
                    Tensor::from_matrix(t)
                        .map_err(|e| format!("{} (data row {}): {}", path.display(), i + 1, e.at_particle(i)))
                })
                .collect::<Result<Vec<_>, String>>()?;
            compute(&dcpse, ParticleSet::new(positions, metrics).map_err(|e| e.to_string())?, &u, &ops)?
        }
        None => {
            let metrics = match o.number("spacing")? {
                Some(h) => vec![Iso::new(h).map_err(|e| e.to_string())?; n],
                None => local_spacing(&positions)
                    .map_err(|e| e.to_string())?
                    .into_iter()
                    .map(Iso::new)
                    .collect::<Result<Vec<_>>>()
                    .map_err(|e| e.to_string())?,
            };
            compute(&dcpse, ParticleSet::new(positions, metrics).map_err(|e| e.to_string())?, &u, &ops)?
        }
    };
    let header: Vec<String> = ops.iter().map(|op| op.name().to_string()).collect();
    csv::write(&out, &header, &result.columns).map_err(|e| e.to_string())?;
    let total = t_total.elapsed().as_secs_f64();
    if let Some(r) = o.get("report") {
        let s = result.summary;
        let json = format!(
            "{{\n  \"n\": {n},\n  \"dim\": {D},\n  \"op\": \"{}\",\n  \"order\": {order},\n  \"timings_s\": {{\"neighbors\": {:.6}, \"stencil\": {:.6}, \"apply\": {:.6}, \"total\": {total:.6}}},\n  \"support\": {{\"min\": {}, \"mean\": {:.3}, \"max\": {}}},\n  \"cond_max\": {:.6e},\n  \"widened\": {}\n}}\n",
            o.need("op")?.replace('\\', "\\\\").replace('"', "\\\""),
            result.t_neighbors,
            result.t_stencil,
            result.t_apply,
            s.support.min,
            s.support.mean,
            s.support.max,
            s.cond_max,
            result.widened
        );
        std::fs::write(r, json).map_err(|e| format!("cannot write {r}: {e}"))?;
    }
    Ok(())
}

struct Computed {
    columns: Vec<Vec<f64>>,
    summary: aniso_particles::dcpse::DiagnosticsSummary,
    widened: usize,
    t_neighbors: f64,
    t_stencil: f64,
    t_apply: f64,
}

fn compute<const D: usize, M: LocalMetric<D>>(
    dcpse: &DcPse,
    set: ParticleSet<D, M>,
    u: &[f64],
    ops: &[Operator<D>],
) -> Result<Computed, String>
where
    Const<D>: SpaceDim<D>,
{
    let s = |e: Error| e.to_string();
    let t0 = Instant::now();
    let (st, t_neighbors, t_stencil) = if matches!(dcpse.fallback, SupportFallback::Fail) {
        let list = Arc::new(NeighborList::gather(&set, dcpse.kernel.cutoff(), None).map_err(s)?);
        let t1 = Instant::now();
        let st = dcpse.stencils_on(&set, list, ops, None).map_err(s)?;
        (st, (t1 - t0).as_secs_f64(), t1.elapsed().as_secs_f64())
    } else {
        // The fallback interleaves searches and builds; report them together as "stencil".
        let st = dcpse.stencils(&set, ops, None).map_err(s)?;
        (st, 0.0, t0.elapsed().as_secs_f64())
    };
    let t2 = Instant::now();
    let columns = st.apply_all(u).map_err(s)?;
    let t_apply = t2.elapsed().as_secs_f64();
    Ok(Computed {
        columns,
        summary: st.diagnostics.summary(0),
        widened: st.diagnostics.widened.len(),
        t_neighbors,
        t_stencil,
        t_apply,
    })
}
