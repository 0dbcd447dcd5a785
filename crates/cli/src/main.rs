//! `aniso-particles`: the library as a file-in, file-out command-line tool.
//!
//! ```text
//! aniso-particles derive --points P.csv --field u --op dx --order 2 --out O.csv
//!                        [--tensors T.csv] [--spacing H] [--support N] [--widen] [--min-order K]
//!                        [--report R.json]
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
                         [--tensors T.csv] [--spacing H] [--support N] [--widen] [--min-order K]
                         [--report R.json]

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
  --min-order  with --widen: particles still short after widening get the stencil of a lower
             order, down to K (reported as `lowered`), before the tool fails
  --report   JSON with n, dim, op, order, timings_s, support, cond_max

  The output CSV has one column per operator, named as given (d[2,1] becomes d_2_1).

  aniso-particles organize (--case ridge2d | --points P.csv --field u [--box lo,hi,lo,hi[,lo,hi]])
                           --dmax D [--dmin 0.001] [--monitor iso|aniso|hessian]
                           [--minimizer sd|cg|bfgs|lbfgs] [--max-anisotropy 5] [--c C]
                           [--periodic] [--seed S] [--max-outer K] [--out particles.csv]
                           [--vtk particles.vtp] [--report R.json] [--progress]

  --case ridge2d  the paper's u = exp(-50 (x - 0.5)^2) on [0,1]^2 from a 40 x 40 lattice
  --points        start particles (x,y[,z] and fields); isotropic, h = local spacing
  --box           the domain (default: the points' bounding box); --periodic on every axis
  --monitor       iso (Eqs. 10-11), aniso (gradient-aligned, Eqs. 20-25), hessian (c / sqrt|lambda|)
  --out           CSV: x,y[,z], every field, the target tensor D row by row (d00,d01,...)
  --vtk           VTK PolyData for ParaView: fields, smoothing_tensor (Tensor Glyph), neighbors
  --report        JSON with n, max_error, rms_error (cases with a known gradient, else null),
                  timings_s per phase, iterations, descent_steps, short, termination

  aniso-particles burgers [--re 100] [--monitor iso|aniso|hessian] [--t-end T] [--dmax 0.15]
                          [--dmin 0.01] [--max-anisotropy 5] [--c C] [--scheme rk2|rk4|euler]
                          [--reorganize-every 5] [--reference-n 256] [--seed S] [--vicinity corrected|paper]
                          [--vtk-dir DIR] [--vtk-every K] [--png DIR] [--report R.json] [--progress]

  The paper's 2D Burgers case (du/dt + Re v.grad u = lap u, v = (u, u), u0 = cos 2pi x cos 2pi y,
  doubly periodic [0,1]^2) to --t-end (default 0.126/Re), scored against a pseudo-spectral
  reference on --reference-n^2 points.
  --vicinity the monitors' neighbourhood rule: corrected (default; r* times the corrected
             spacing) or paper (r* times the provisional spacing, Eq. 11)
  --vtk-dir  VTK PolyData every --vtk-every steps (default 10) and at the end, with a .pvd series
  --png      Fig. 9 pictures (PNG and SVG) of the initial and final particles
  --report   JSON with n, n_history, max_error, rms_error (relative to max |u_ref|), steps,
             reorganizations, timings_s per phase";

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
        Some("organize") => organize(&args[1..]),
        Some("burgers") => burgers(&args[1..]),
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
        &["points", "field", "op", "order", "out", "tensors", "spacing", "support", "report", "min-order"],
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
    let min_order = match o.get("min-order") {
        None => None,
        Some(v) => Some(v.parse::<usize>().map_err(|_| format!("--min-order: expected a whole number, got `{v}`"))?),
    };
    match (o.switches.iter().any(|s| s == "widen"), min_order) {
        (false, Some(_)) => return Err("`--min-order` needs `--widen`".into()),
        (true, None) => dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 30 },
        (true, Some(min_order)) => {
            dcpse.fallback = SupportFallback::WidenThenLower { factor: 1.25, max_rounds: 30, min_order }
        }
        (false, None) => {}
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
            "{{\n  \"n\": {n},\n  \"dim\": {D},\n  \"op\": \"{}\",\n  \"order\": {order},\n  \"timings_s\": {{\"neighbors\": {:.6}, \"stencil\": {:.6}, \"apply\": {:.6}, \"total\": {total:.6}}},\n  \"support\": {{\"min\": {}, \"mean\": {:.3}, \"max\": {}}},\n  \"cond_max\": {:.6e},\n  \"widened\": {},\n  \"lowered\": {}\n}}\n",
            o.need("op")?.replace('\\', "\\\\").replace('"', "\\\""),
            result.t_neighbors,
            result.t_stencil,
            result.t_apply,
            s.support.min,
            s.support.mean,
            s.support.max,
            s.cond_max,
            result.widened,
            result.lowered
        );
        std::fs::write(r, json).map_err(|e| format!("cannot write {r}: {e}"))?;
    }
    Ok(())
}

struct Computed {
    columns: Vec<Vec<f64>>,
    summary: aniso_particles::dcpse::DiagnosticsSummary,
    widened: usize,
    lowered: usize,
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
        lowered: st.diagnostics.lowered.len(),
        t_neighbors,
        t_stencil,
        t_apply,
    })
}

fn organize(args: &[String]) -> Result<(), String> {
    let o = Options::parse(
        args,
        &[
            "case",
            "points",
            "field",
            "box",
            "dmax",
            "dmin",
            "monitor",
            "minimizer",
            "max-anisotropy",
            "c",
            "seed",
            "max-outer",
            "out",
            "vtk",
            "report",
        ],
        &["periodic", "progress"],
    )?;
    match (o.get("case"), o.get("points")) {
        (Some(_), Some(_)) => Err("give either `--case` or `--points`, not both".into()),
        (Some("ridge2d"), None) => {
            let start = paper::experiments::ridge_start().map_err(|e| e.to_string())?;
            let exact = |x: &[f64; 2]| paper::experiments::ridge(x);
            organize_dim::<2>(&o, start, "u", ([0.0; 2], [1.0; 2]), Some(&exact))
        }
        (Some(c), None) => Err(format!("unknown case `{c}` (available: ridge2d)")),
        (None, Some(path)) => {
            let table = csv::read(std::path::Path::new(path)).map_err(|e| e.to_string())?;
            let has = |c: &str| table.header.iter().any(|h| h == c);
            if !has("x") || !has("y") {
                return Err(format!("{path}: the header must name columns x and y (and z in 3D)"));
            }
            if has("z") { organize_points::<3>(&o, &table) } else { organize_points::<2>(&o, &table) }
        }
        (None, None) => Err(format!("give `--case ridge2d` or `--points P.csv --field u`\n{USAGE}")),
    }
}

fn organize_points<const D: usize>(o: &Options, table: &csv::Table) -> Result<(), String>
where
    Const<D>: SpaceDim<D>,
{
    let names = ["x", "y", "z"];
    let n = table.rows();
    let positions: Vec<[f64; D]> =
        (0..n).map(|i| std::array::from_fn(|k| table.column(names[k]).expect("checked")[i])).collect();
    let field = o.need("field")?;
    if table.column(field).is_none() {
        return Err(format!("no column `{field}` in the points file"));
    }
    let h = local_spacing(&positions).map_err(|e| e.to_string())?;
    let metrics = h.into_iter().map(Iso::new).collect::<Result<Vec<_>>>().map_err(|e| e.to_string())?;
    let mut start = ParticleSet::new(positions.clone(), metrics).map_err(|e| e.to_string())?;
    for (name, col) in table.header.iter().zip(&table.columns) {
        if !names[..D].contains(&name.as_str()) {
            start.add_field(name, col.clone()).map_err(|e| e.to_string())?;
        }
    }
    let bounds = match o.get("box") {
        Some(b) => {
            let v: Vec<f64> = b
                .split(',')
                .map(|s| s.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|_| format!("`--box` must be {} numbers, got `{b}`", 2 * D))?;
            if v.len() != 2 * D {
                return Err(format!("`--box` must be {} numbers lo,hi per axis, got {}", 2 * D, v.len()));
            }
            (std::array::from_fn(|k| v[2 * k]), std::array::from_fn(|k| v[2 * k + 1]))
        }
        None => {
            let mut lo = [f64::INFINITY; D];
            let mut hi = [f64::NEG_INFINITY; D];
            for p in &positions {
                for k in 0..D {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            (lo, hi)
        }
    };
    organize_dim::<D>(o, start, field, bounds, None)
}

type Exact<'a, const D: usize> = Option<&'a dyn Fn(&[f64; D]) -> (f64, [f64; D])>;

fn organize_dim<const D: usize>(
    o: &Options,
    start: ParticleSet<D, Iso>,
    field: &str,
    bounds: ([f64; D], [f64; D]),
    exact: Exact<'_, D>,
) -> Result<(), String>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::monitor::{GradientAligned, HessianMetric, Isotropic, Resolution};
    use aniso_particles::optim::{Backtracking, Bfgs, Lbfgs, NonlinearCg, SteepestDescent, StrongWolfe};
    let s = |e: Error| e.to_string();
    let dmax = o.number("dmax")?.ok_or_else(|| format!("missing `--dmax`\n{USAGE}"))?;
    let dmin = o.number("dmin")?.unwrap_or(0.001);
    let res = Resolution::new(dmin, dmax, 2.0).map_err(s)?;
    let periodic = o.switches.iter().any(|x| x == "periodic");
    let domain = PeriodicBox::new(bounds.0, bounds.1, [periodic; D]).map_err(s)?;
    let mut opts = aniso_particles::organize::OrganizeOptions::new(domain);
    if let Some(v) = o.get("seed") {
        opts.seed = v.parse().map_err(|_| format!("`--seed` must be an integer, got `{v}`"))?;
    }
    if let Some(v) = o.get("max-outer") {
        opts.max_outer = v
            .parse()
            .ok()
            .filter(|&k: &usize| k > 0)
            .ok_or_else(|| format!("`--max-outer` must be a positive integer, got `{v}`"))?;
    }
    let cap = o.number("max-anisotropy")?.unwrap_or(5.0);
    let job = Job { o, start: &start, field, exact, periodic: periodic.then_some(domain) };
    let minimizer = o.get("minimizer").unwrap_or("lbfgs");
    macro_rules! with_minimizer {
        ($mon:expr) => {
            match minimizer {
                "sd" => job.run($mon, SteepestDescent::new(Backtracking::default()), opts),
                "cg" => job.run($mon, NonlinearCg::new(StrongWolfe::for_cg()), opts),
                "bfgs" => job.run($mon, Bfgs::new(StrongWolfe::default()), opts),
                "lbfgs" => job.run($mon, Lbfgs::new(Backtracking::default()), opts),
                m => Err(format!("unknown minimizer `{m}` (sd, cg, bfgs, lbfgs)")),
            }
        };
    }
    match o.get("monitor").unwrap_or("aniso") {
        "iso" => with_minimizer!(Isotropic { resolution: res }),
        "aniso" => with_minimizer!(GradientAligned::new(res, cap).map_err(s)?),
        "hessian" => {
            let c = o.number("c")?.unwrap_or(dmax);
            with_minimizer!(HessianMetric { resolution: res, c, max_anisotropy: cap })
        }
        m => Err(format!("unknown monitor `{m}` (iso, aniso, hessian)")),
    }
}

struct Job<'a, const D: usize> {
    o: &'a Options,
    start: &'a ParticleSet<D, Iso>,
    field: &'a str,
    exact: Exact<'a, D>,
    periodic: Option<PeriodicBox<D>>,
}

impl<const D: usize> Job<'_, D>
where
    Const<D>: SpaceDim<D>,
{
    fn run<Mon, Min>(
        &self,
        monitor: Mon,
        minimizer: Min,
        opts: aniso_particles::organize::OrganizeOptions<D>,
    ) -> Result<(), String>
    where
        Mon: aniso_particles::monitor::Monitor<D>,
        Min: aniso_particles::optim::Minimizer,
    {
        let s = |e: Error| e.to_string();
        let mut so = aniso_particles::organize::SelfOrganizer::new(monitor, minimizer, opts);
        let r = if self.o.switches.iter().any(|x| x == "progress") {
            so.run(self.start, self.field, &mut aniso_particles::observe::Progress::default())
        } else {
            so.run(self.start, self.field, &mut ())
        }
        .map_err(s)?;
        let errors = match self.exact {
            Some(f) => Some(paper::experiments::gradient_error(&r.set, f, 2, 2.0, self.periodic.as_ref()).map_err(s)?),
            None => None,
        };
        if let Some(out) = self.o.get("out") {
            let names = ["x", "y", "z"];
            let mut header: Vec<String> = names[..D].iter().map(|s| s.to_string()).collect();
            let mut cols: Vec<Vec<f64>> = (0..D).map(|k| r.set.positions().iter().map(|p| p[k]).collect()).collect();
            for f in r.set.field_names() {
                header.push(f.to_string());
                cols.push(r.set.field(f).map_err(s)?.to_vec());
            }
            for i in 0..D {
                for j in 0..D {
                    header.push(format!("d{i}{j}"));
                    cols.push(r.set.metrics().iter().map(|m| m.smoothing_tensor()[(i, j)]).collect());
                }
            }
            csv::write(std::path::Path::new(out), &header, &cols).map_err(s)?;
        }
        if let Some(path) = self.o.get("vtk") {
            let nn = NeighborList::gather(&r.set, 2.0, self.periodic.as_ref()).map_err(s)?;
            aniso_particles::io::vtk::write_vtp(std::path::Path::new(path), &r.set, Some(&nn)).map_err(s)?;
        }
        if let Some(path) = self.o.get("report") {
            let t = r.timings;
            let num = |v: Option<f64>| v.map_or("null".to_string(), |x| format!("{x:.6e}"));
            let json = format!(
                "{{\n  \"n\": {},\n  \"dim\": {D},\n  \"max_error\": {},\n  \"rms_error\": {},\n  \"timings_s\": {{\"derivatives\": {:.6}, \"monitor\": {:.6}, \"adapt\": {:.6}, \"lists\": {:.6}, \"metric_interpolation\": {:.6}, \"minimize\": {:.6}, \"field_interpolation\": {:.6}, \"total\": {:.6}}},\n  \"iterations\": {},\n  \"descent_steps\": {},\n  \"short\": {},\n  \"termination\": \"{:?}\"\n}}\n",
                r.set.len(),
                num(errors.map(|e| e.0)),
                num(errors.map(|e| e.1)),
                t.derivatives,
                t.monitor,
                t.adapt,
                t.lists,
                t.metric_interpolation,
                t.minimize,
                t.field_interpolation,
                t.total,
                r.history.len(),
                r.descent_steps,
                r.short,
                r.termination
            );
            std::fs::write(path, json).map_err(|e| format!("cannot write {path}: {e}"))?;
        }
        match errors {
            Some((mx, rms)) => println!(
                "N = {}, max gradient error {mx:.3e}, rms {rms:.3e}, {:.2} s, {:?}",
                r.set.len(),
                r.timings.total,
                r.termination
            ),
            None => println!("N = {}, {:.2} s, {:?}", r.set.len(), r.timings.total, r.termination),
        }
        Ok(())
    }
}

fn burgers(args: &[String]) -> Result<(), String> {
    use aniso_particles::evolve::Scheme;
    use aniso_particles::observe::Progress;
    use paper::burgers::{self, BurgersCase, BurgersOutput};
    use paper::experiments::MonitorKind;
    let o = Options::parse(
        args,
        &[
            "re",
            "monitor",
            "t-end",
            "dmax",
            "dmin",
            "max-anisotropy",
            "c",
            "scheme",
            "reorganize-every",
            "reference-n",
            "seed",
            "vicinity",
            "vtk-dir",
            "vtk-every",
            "png",
            "report",
        ],
        &["progress"],
    )?;
    let count = |k: &str, default: usize| -> Result<usize, String> {
        match o.get(k) {
            None => Ok(default),
            Some(v) => v.parse::<usize>().map_err(|_| format!("`--{k}` must be a whole number, got `{v}`")),
        }
    };
    let re = match o.get("re") {
        None => 100.0,
        Some(v) => match v.parse::<f64>() {
            Ok(x) if x.is_finite() && x >= 0.0 => x,
            _ => return Err(format!("`--re` must be a non-negative number, got `{v}`")),
        },
    };
    let cap = o.number("max-anisotropy")?.unwrap_or(5.0);
    let dmax = o.number("dmax")?.unwrap_or(0.15);
    let monitor = match o.get("monitor").unwrap_or("aniso") {
        "iso" => MonitorKind::Iso,
        "aniso" => MonitorKind::Aniso(cap),
        "hessian" => MonitorKind::Hessian { c: o.number("c")?.unwrap_or(dmax), cap },
        m => return Err(format!("`--monitor` must be iso, aniso or hessian, got `{m}`")),
    };
    let mut case = BurgersCase::paper(monitor);
    case.re = re;
    case.t_end = match o.number("t-end")? {
        Some(t) => t,
        None if re > 0.0 => 0.126 / re,
        None => return Err("`--re 0` needs `--t-end` (the default end time 0.126/Re is undefined)".into()),
    };
    case.dmax = dmax;
    case.dmin = o.number("dmin")?.unwrap_or(0.01);
    case.scheme = Scheme::parse(o.get("scheme").unwrap_or("rk4")).map_err(|e| e.to_string())?;
    case.reorganize_every = count("reorganize-every", 5)?;
    case.reference_n = count("reference-n", 256)?;
    case.seed = count("seed", 1)? as u64;
    case.vicinity = match o.get("vicinity").unwrap_or("corrected") {
        "corrected" => aniso_particles::monitor::Vicinity::Corrected,
        "paper" => aniso_particles::monitor::Vicinity::Provisional,
        v => return Err(format!("`--vicinity` must be corrected or paper, got `{v}`")),
    };
    let output = BurgersOutput {
        vtk_dir: o.get("vtk-dir").map(PathBuf::from),
        vtk_every: count("vtk-every", 10)?,
        png_dir: o.get("png").map(PathBuf::from),
    };
    let t = std::time::Instant::now();
    let reference = case.reference().map_err(|e| e.to_string())?;
    let t_reference = t.elapsed().as_secs_f64();
    let r = if o.switches.iter().any(|s| s == "progress") {
        burgers::run(&case, &reference, &output, &mut Progress::default())
    } else {
        burgers::run(&case, &reference, &output, &mut ())
    }
    .map_err(|e| e.to_string())?;
    println!(
        "burgers ({}): N = {}, {} steps, {} self-organizations, max error {:.3e}, RMS error {:.3e} (relative to max |u_ref| = {:.4}), {:.2} s",
        r.label,
        r.n,
        r.steps,
        r.reorganizations,
        r.max_error,
        r.rms_error,
        reference.max_abs(),
        r.timings.total + t_reference
    );
    if let Some(path) = o.get("report") {
        let hist: Vec<String> = r.n_history.iter().map(|(t, n)| format!("[{t:.9e}, {n}]")).collect();
        let tm = r.timings;
        let json = format!(
            "{{\n  \"n\": {},\n  \"n_history\": [{}],\n  \"max_error\": {:.6e},\n  \"rms_error\": {:.6e},\n  \"monitor\": \"{}\",\n  \"re\": {re},\n  \"t_end\": {:.9e},\n  \"steps\": {},\n  \"reorganizations\": {},\n  \"reference_n\": {},\n  \"timings_s\": {{\"reference\": {t_reference:.6}, \"initial_organize\": {:.6}, \"rates\": {:.6}, \"reorganize\": {:.6}, \"scoring\": {:.6}, \"output\": {:.6}, \"total\": {:.6}}}\n}}\n",
            r.n,
            hist.join(", "),
            r.max_error,
            r.rms_error,
            r.label,
            case.t_end,
            r.steps,
            r.reorganizations,
            case.reference_n,
            tm.initial_organize,
            tm.rates,
            tm.reorganize,
            tm.scoring,
            tm.output,
            tm.total + t_reference
        );
        std::fs::write(path, json).map_err(|e| format!("cannot write {path}: {e}"))?;
    }
    Ok(())
}
