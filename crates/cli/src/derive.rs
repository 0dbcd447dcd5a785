//! `derive`: DC-PSE derivatives of a field on a point cloud.

use std::time::Instant;

use std::path::PathBuf;

use aniso_particles::dcpse::{Diagnostics, Quality, Support, SupportFallback, estimate};
use aniso_particles::dist::Pack;
use aniso_particles::io::{csv, vtk};
use aniso_particles::kernel::{Profile, default_support};
use aniso_particles::neighbors::{CellList, local_spacing};
use aniso_particles::prelude::*;
use nalgebra::Const;
use rayon::prelude::*;
use serde::Serialize;

use crate::args::DeriveArgs;
use crate::budget::Budget;
use crate::input::{self, AXES, Points};
use crate::output::Outputs;
use crate::ranks::{self, Ranks};

#[derive(Serialize)]
struct Timings {
    read: f64,
    /// Distributed runs: decomposition and migration.
    #[serde(skip_serializing_if = "Option::is_none")]
    distribute: Option<f64>,
    /// Distributed runs: gathering onto rank 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    gather: Option<f64>,
    neighbors: f64,
    stencil: f64,
    apply: f64,
    estimate: f64,
    write: f64,
    total: f64,
}

#[derive(Serialize)]
struct SupportRule {
    rule: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    neighbors: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    tie: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    cutoff: Option<f64>,
}

#[derive(Serialize)]
struct SupportStats {
    min: usize,
    mean: f64,
    max: usize,
}

#[derive(Serialize, Clone)]
struct Located {
    particle: usize,
    line: usize,
    position: Vec<f64>,
    value: f64,
}

#[derive(Serialize)]
struct OpEstimate {
    op: String,
    max: f64,
    median: f64,
    max_relative: f64,
    worst: Located,
}

#[derive(Serialize)]
struct Suspects {
    count: usize,
    factor: f64,
    first: Vec<Located>,
}

/// Particles up to which `derive` estimates errors by default.
pub const ESTIMATE_LIMIT: usize = 200_000;

/// How a distributed run split the particles.
#[derive(Serialize)]
struct Distributed {
    ranks: usize,
    owned_min: usize,
    owned_max: usize,
    ghosts: usize,
    /// Ghosts over particles: the share of the work a rank repeats for its neighbours' data.
    ghost_fraction: f64,
}

#[derive(Serialize)]
struct Report {
    n: usize,
    dim: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    distributed: Option<Distributed>,
    op: Vec<String>,
    order: u8,
    support_rule: SupportRule,
    timings_s: Timings,
    support: SupportStats,
    cond_max: f64,
    worst_condition: Located,
    widened: usize,
    lowered: usize,
    estimates: &'static str,
    estimated_error: Vec<OpEstimate>,
    suspect: Suspects,
    warnings: Vec<String>,
}

/// How far rounding moves an estimated error at a particle: `ε (Σ_q |w_pq| |u_q| + |d_p| |u_p|)`
/// for every row `p < rows` of `s` (`abs_u`: `|u|` at the stencil's columns, the row's own value
/// at `p`), the size of the rounding in the operator's own value there. The estimates of a field
/// that the operator differentiates exactly (a polynomial of degree below its order) are of that
/// size, and so are the neighbours' they are compared with: an estimate under
/// [`ROUNDING_FLOOR`] times it is no suspect, whatever its neighbours'.
pub(crate) fn rounding_level(s: &Stencil, abs_u: &[f64], rows: usize) -> Vec<f64> {
    let list = s.neighbors();
    let (w, diag) = (s.weights(), s.diagonal());
    let mut at = 0;
    (0..rows)
        .map(|p| {
            let row = list.row(p);
            let off: f64 = row.iter().zip(&w[at..at + row.len()]).map(|(&q, wq)| wq.abs() * abs_u[q as usize]).sum();
            at += row.len();
            f64::EPSILON * (off + diag.map_or(0.0, |d| d[p].abs() * abs_u[p]))
        })
        .collect()
}

/// Estimated errors below this many times their particle's [`rounding_level`] are rounding, not
/// suspects. Measured with ∂x, ∂y and Δ at order 2 on 30 000 uniform random points with the
/// corners, two clusters, a thin strip, and the first with random tensors:
/// - for u = x² − 3xy + 2y² + x, which the operators differentiate exactly, the estimates the
///   neighbourhood rule flagged (58 to 754 particles) came to at most 17 times the level;
/// - for sin 3x cos 2y, the suspects came to at least 5.7·10⁷ times it.
pub(crate) const ROUNDING_FLOOR: f64 = 1e3;

/// The median of a slice (sorted copy; 0 for an empty one).
pub(crate) fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    let k = s.len() / 2;
    *s.select_nth_unstable_by(k, |a, b| a.total_cmp(b)).1
}

/// Runs `derive` (on `ranks`: one process, threads, or the ranks of an MPI run).
pub fn run(a: &DeriveArgs, budget: &Budget, ranks: &Ranks) -> Result<(), String> {
    let ranks = match (a.ranks, ranks) {
        (Some(_), Ranks::Threads(_)) | (None, _) => ranks,
        (Some(k), Ranks::One) if k >= 1 => &Ranks::Threads(k),
        (Some(_), Ranks::One) => return Err("--ranks must be at least 1".into()),
        #[cfg(feature = "mpi")]
        (Some(_), Ranks::Mpi(_)) => return Err("--ranks runs ranks as threads: not inside an MPI run".into()),
    };
    let t_total = Instant::now();
    let mut out = Outputs::new();
    out.input("--points", &a.points)?;
    if let Some(t) = &a.tensors {
        out.input("--tensors", t)?;
    }
    if let Some(m) = &a.metric {
        out.input("--metric", m)?;
    }
    out.output("--out", &a.out)?;
    if let Some(r) = &a.report {
        out.output("--report", r)?;
    }
    if let Some(v) = &a.vtp {
        for (i, p) in vtp_paths(v, ranks.size())?.iter().enumerate() {
            out.output(if i == 0 { "--vtp" } else { "--vtp (a piece)" }, p)?;
        }
    }
    if let Some(s) = a.spacing
        && !(s.is_finite() && s > 0.0)
    {
        return Err(format!("--spacing must be positive and finite, got {s}"));
    }
    if let Some(c) = a.cutoff
        && !(c.is_finite() && c > 0.0)
    {
        return Err(format!("--cutoff must be positive and finite, got {c}"));
    }
    if !(a.suspect_factor.is_finite() && a.suspect_factor > 1.0) {
        return Err(format!("--suspect-factor must exceed 1, got {}", a.suspect_factor));
    }
    let t = Instant::now();
    let table = input::read_table(&a.points, budget)?;
    let dim = input::dimension(&table, &a.points)?;
    let read = t.elapsed().as_secs_f64();
    if dim == 3 {
        derive_dim::<3>(a, budget, ranks, table, read, out, t_total)
    } else {
        derive_dim::<2>(a, budget, ranks, table, read, out, t_total)
    }
}

/// The files `--vtp` writes: the file itself on one rank; on `K` ranks the `.pvtp` first, then
/// one piece per rank beside it (`NAME_0.vtp`, …).
fn vtp_paths(v: &std::path::Path, k: usize) -> Result<Vec<PathBuf>, String> {
    match k {
        1 if v.extension().and_then(|e| e.to_str()) != Some("vtp") => {
            Err(format!("--vtp {}: a single process writes a .vtp", v.display()))
        }
        _ => piece_paths("--vtp", v, k),
    }
}

/// The files of a VTK option `label` with path `v` on `k` ranks: `v` itself on one; on more the
/// `.pvtp` first, then one piece per rank beside it (`NAME_0.vtp`, …); refused unless `v` is a
/// `.pvtp` there.
pub fn piece_paths(label: &str, v: &std::path::Path, k: usize) -> Result<Vec<PathBuf>, String> {
    let ext = v.extension().and_then(|e| e.to_str()).unwrap_or("");
    match (k, ext) {
        (1, _) => Ok(vec![v.to_path_buf()]),
        (_, "pvtp") => {
            let stem = v.file_stem().and_then(|s| s.to_str()).unwrap_or("piece");
            let mut out = vec![v.to_path_buf()];
            out.extend((0..k).map(|r| v.with_file_name(format!("{stem}_{r}.vtp"))));
            Ok(out)
        }
        _ => Err(format!(
            "{label} {}: a run on {k} ranks writes a .pvtp (one .vtp piece per rank beside it)",
            v.display()
        )),
    }
}

fn derive_dim<const D: usize>(
    a: &DeriveArgs,
    budget: &Budget,
    ranks: &Ranks,
    table: csv::Table,
    mut t_read: f64,
    mut outputs: Outputs,
    t_total: Instant,
) -> Result<(), String>
where
    Const<D>: SpaceDim<D>,
{
    let pts = Points::<D>::new(&a.points, table)?;
    let n = pts.positions.len();
    let u = pts.field(&a.field)?;
    if AXES[..D].contains(&a.field.as_str()) {
        return Err(format!("--field {} is a coordinate column", a.field));
    }
    let ops = Derivative::<D>::parse_list(&a.op).map_err(|e| e.to_string())?;
    let order = a.order as usize;
    let m = ops
        .iter()
        .map(|op| op.basis(order, true).map(|b| b.len()))
        .collect::<Result<Vec<_>>>()
        .map_err(|e| e.to_string())?;
    let m = m.into_iter().max().unwrap_or(1);
    let mut warnings = Vec::new();

    // The method: supports by count (default) or the radius rule.
    let radius_rule = a.cutoff.is_some() || a.spacing.is_some();
    let mut dcpse = if radius_rule {
        let cutoff = match a.cutoff {
            Some(c) => c,
            None => (default_support(D, m) / <Const<D> as SpaceDim<D>>::UNIT_BALL_VOLUME).powf(1.0 / D as f64),
        };
        DcPse::with_profile(order, Profile::gaussian(cutoff).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?
    } else {
        let mut d = DcPse::new(order).map_err(|e| e.to_string())?;
        if let Some(k) = a.support {
            d.support = Support::neighbors(k);
        }
        d
    };
    let estimate = a.estimates || (!a.no_estimates && n <= ESTIMATE_LIMIT);
    if estimate {
        dcpse.quality = Quality::Moments;
    }
    dcpse.fallback = match (a.widen, a.min_order) {
        (false, _) => dcpse.fallback,
        (true, None) => SupportFallback::Widen { factor: 1.25, max_rounds: 30 },
        (true, Some(min_order)) => SupportFallback::WidenThenLower { factor: 1.25, max_rounds: 30, min_order },
    };
    let k_expected = match dcpse.support {
        Support::Count { neighbors, .. } => neighbors.unwrap_or_else(|| aniso_particles::kernel::default_count(D, m)),
        Support::Radius => default_support(D, m).ceil() as usize,
    };
    if n >= 2 && k_expected > n - 1 && !a.widen && !radius_rule {
        return Err(format!(
            "a support of {k_expected} neighbours needs more than the {} other particles of {} (--support K with K < {n}, or --widen to take them all)",
            n - 1,
            a.points.display()
        ));
    }

    // Metrics: the tensors' shape, or a circle; the radius rule also needs their size.
    let t = Instant::now();
    let tensors = match (&a.tensors, &a.metric) {
        (Some(path), _) => {
            let tt = if path == &a.points { None } else { Some(input::read_table(path, budget)?) };
            Some(input::read_tensors::<D>(path, tt.as_ref().unwrap_or(&pts.table), n)?)
        }
        (None, Some(path)) => Some(
            aniso_particles::io::gmf::read_metric_for::<D>(path, &pts.positions)
                .map_err(|e| input::describe(&e, &pts))?,
        ),
        (None, None) => None,
    };
    t_read += t.elapsed().as_secs_f64();
    // The data's median spacing, for the warnings of the radius rule.
    let data_spacing = || -> Result<f64, String> {
        Ok(median(&local_spacing(&pts.positions).map_err(|e| input::describe(&e, &pts))?))
    };
    let widths = |set_widths: &[f64], what: &str, warnings: &mut Vec<String>| -> Result<(), String> {
        let h = data_spacing()?;
        let w = median(set_widths);
        if w > 4.0 * h || w < 0.25 * h {
            warnings.push(format!(
                "{what} ({w:.3e} median) is {:.1}× the data's median spacing {h:.3e}: with the radius rule every support \
                 holds about {:.0} particles (the count rule, without --cutoff or --spacing, needs no width)",
                w / h,
                (<Const<D> as SpaceDim<D>>::UNIT_BALL_VOLUME * (dcpse.profile.cutoff() * w / h).powi(D as i32)).min(n as f64)
            ));
        }
        Ok(())
    };
    // Memory: supports (indices), weights per operator, moments, outputs.
    let k_mem = if radius_rule { k_expected.max(m + 2) } else { k_expected } as f64;
    let mr = ops
        .iter()
        .map(|o| o.degree() + order)
        .map(|kk| aniso_particles::dcpse::of_degree::<D>(kk).len())
        .sum::<usize>();
    let per = k_mem * (4.0 + 8.0 * ops.len() as f64) + 8.0 * (mr as f64 + 4.0 * ops.len() as f64 + D as f64 + 8.0);
    budget.check(
        &format!("stencils of {} operators on {n} particles with about {k_mem:.0} neighbours each", ops.len()),
        per * n as f64,
    )?;

    let names: Vec<String> = ops.iter().map(|o| o.name().to_string()).collect();
    let built = match tensors {
        Some(t) => {
            if radius_rule {
                widths(&t.iter().map(|m| m.extent()).collect::<Vec<_>>(), "the tensors' longest axis", &mut warnings)?;
            }
            let set = ParticleSet::new(pts.positions.clone(), t).map_err(|e| input::describe(&e, &pts))?;
            build(ranks, &dcpse, &set, &ops, &pts, u, estimate, a, &names)?
        }
        None => {
            let metrics: Vec<Iso> = match (radius_rule, a.spacing) {
                (false, _) => vec![Iso::new(1.0).expect("positive"); n],
                (true, Some(h)) => {
                    widths(&[h], "--spacing", &mut warnings)?;
                    vec![Iso::new(h).map_err(|e| e.to_string())?; n]
                }
                (true, None) => local_spacing(&pts.positions)
                    .map_err(|e| input::describe(&e, &pts))?
                    .into_iter()
                    .map(Iso::new)
                    .collect::<Result<_>>()
                    .map_err(|e| e.to_string())?,
            };
            let set = ParticleSet::new(pts.positions.clone(), metrics).map_err(|e| input::describe(&e, &pts))?;
            build(ranks, &dcpse, &set, &ops, &pts, u, estimate, a, &names)?
        }
    };
    let Built {
        stencils,
        diagnostics,
        columns,
        estimates,
        near_median,
        rounding,
        t_neighbors: t_nb,
        t_stencil: t_st,
        t_apply,
        t_estimate: t_est,
        t_distribute: t_dist,
        t_gather,
        vtp,
        distributed,
    } = built;
    // The processes of an MPI run other than rank 0 have written their piece: done.
    let (Some(columns), Some(diag)) = (columns, diagnostics) else {
        for (path, text) in &vtp {
            outputs.write_file(path, |w| w.write_all(text.as_bytes()).map_err(|e| e.to_string()))?;
        }
        ranks.agree(Ok(()))?;
        outputs.commit()?;
        return Ok(());
    };

    // Estimated errors and suspects.
    let locate = |p: usize, value: f64| Located {
        particle: p,
        line: pts.table.line_of(p),
        position: pts.positions.get(p).map_or(vec![], |x| x.to_vec()),
        value,
    };
    let mut est_report = Vec::new();
    let mut suspects: Vec<(usize, f64)> = Vec::new();
    let abs_u: Vec<f64> = u.iter().map(|v| v.abs()).collect();
    for (j, (e, col)) in estimates.iter().zip(&columns).enumerate() {
        let abs: Vec<f64> = e.iter().map(|v| v.abs()).collect();
        let med = median(&abs);
        let (worst, max) = abs
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .fold((0, 0.0), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
        let scale = col.iter().fold(0.0_f64, |a, v| a.max(v.abs())).max(f64::MIN_POSITIVE);
        est_report.push(OpEstimate {
            op: names[j].clone(),
            max,
            median: med,
            max_relative: max / scale,
            worst: locate(worst, e[worst]),
        });
        // An outlier of its own support (the field is smooth between neighbours, their errors
        // alike) among the errors that matter (at least 1 % of the largest).
        // The median over the support: from the stencils here, or as the ranks computed it.
        let mut near = Vec::new();
        let level = match (&stencils, &rounding) {
            (Some(st), _) => rounding_level(&st.stencils[j], &abs_u, abs.len()),
            (None, Some(r)) => r[j].clone(),
            (None, None) => unreachable!("estimates come with the stencils or their rounding levels"),
        };
        for (p, &v) in abs.iter().enumerate() {
            if !(v >= 0.01 * max) {
                continue;
            }
            let m = match (&stencils, &near_median) {
                (Some(st), _) => {
                    near.clear();
                    near.extend(st.stencils[j].neighbors().row(p).iter().map(|&q| abs[q as usize]));
                    median(&near)
                }
                (None, Some(m)) => m[j][p],
                (None, None) => unreachable!("estimates come with the stencils or their supports' medians"),
            };
            // Rounding is no suspect, however it compares with the neighbours' rounding.
            if v > a.suspect_factor * m && v > ROUNDING_FLOOR * level[p] {
                suspects.push((p, v / scale));
            }
        }
    }
    suspects.sort_by(|x, y| x.0.cmp(&y.0).then(y.1.total_cmp(&x.1)));
    suspects.dedup_by_key(|s| s.0);
    if !suspects.is_empty() {
        warnings.push(format!(
            "{} particles have an estimated error above {}× the median of their neighbours' (see `suspect` in the report; the first: {})",
            suspects.len(),
            a.suspect_factor,
            pts.describe(suspects[0].0)
        ));
    }

    // The output table.
    let t = Instant::now();
    let mut header: Vec<String> = AXES[..D].iter().map(|s| s.to_string()).collect();
    // The coordinates as read (the positions' own columns, not copied out of them).
    let mut cols: Vec<&[f64]> =
        AXES[..D].iter().map(|c| pts.table.column(c).expect("checked by dimension()")).collect();
    for (name, c) in names.iter().zip(&columns) {
        header.push(name.clone());
        cols.push(c);
    }
    if a.estimates {
        for (name, e) in names.iter().zip(&estimates) {
            header.push(format!("err_{name}"));
            cols.push(e);
        }
    }
    let written = outputs.write_file(&a.out, |w| csv::write_to(w, &header, &cols).map_err(|e| e.to_string()));
    let written = written.and_then(|_| {
        vtp.iter().try_for_each(|(path, text)| {
            outputs.write_file(path, |w| w.write_all(text.as_bytes()).map_err(|e| e.to_string()))
        })
    });
    ranks.agree(written)?;
    let t_write = t.elapsed().as_secs_f64();

    let s = diag.summary(1);
    let (worst_p, worst_c) = s.worst.first().copied().unwrap_or((0, 0.0));
    for w in &warnings {
        eprintln!("aniso-particles: warning: {w}");
    }
    if let Some(path) = &a.report {
        let report = Report {
            n,
            dim: D,
            distributed,
            op: names.clone(),
            order: a.order,
            support_rule: match dcpse.support {
                Support::Count { tie, .. } => SupportRule {
                    rule: "count",
                    neighbors: Some(k_expected),
                    tie: Some(tie),
                    cutoff: Some(dcpse.profile.cutoff()),
                },
                Support::Radius => {
                    SupportRule { rule: "radius", neighbors: None, tie: None, cutoff: Some(dcpse.profile.cutoff()) }
                }
            },
            timings_s: Timings {
                read: t_read,
                distribute: t_dist,
                gather: t_gather,
                neighbors: t_nb,
                stencil: t_st,
                apply: t_apply,
                estimate: t_est,
                write: t_write,
                total: t_total.elapsed().as_secs_f64(),
            },
            support: SupportStats { min: s.support.min, mean: s.support.mean, max: s.support.max },
            cond_max: s.cond_max,
            worst_condition: locate(worst_p, worst_c),
            widened: diag.widened.len(),
            lowered: diag.lowered.len(),
            estimates: match (estimate, a.no_estimates) {
                _ if ranks.size() > 1 => "skipped (distributed run: one process computes them)",
                (true, _) => "computed",
                (false, true) => "skipped (--no-estimates)",
                (false, false) => "skipped above 200000 particles (--estimates computes them)",
            },
            estimated_error: est_report,
            suspect: Suspects {
                count: suspects.len(),
                factor: a.suspect_factor,
                first: suspects.iter().take(10).map(|&(p, v)| locate(p, v)).collect(),
            },
            warnings,
        };
        let json = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n";
        outputs.write_file(path, |w| w.write_all(json.as_bytes()).map_err(|e| e.to_string()))?;
    }
    outputs.commit()?;
    Ok(())
}

/// The stencils, the derivatives, their estimated errors, and the phase times.
struct Built {
    /// The stencils (one process only).
    stencils: Option<StencilSet>,
    /// The diagnostics in input order (on the writing process).
    diagnostics: Option<Diagnostics>,
    /// One column per operator (on the writing process).
    columns: Option<Vec<Vec<f64>>>,
    estimates: Vec<Vec<f64>>,
    /// Per operator, the median of the estimated errors over every particle's support (from the
    /// ranks of a distributed run; one process reads its stencils).
    near_median: Option<Vec<Vec<f64>>>,
    /// Per operator, every particle's [`rounding_level`] (as `near_median`).
    rounding: Option<Vec<Vec<f64>>>,
    t_neighbors: f64,
    t_stencil: f64,
    t_apply: f64,
    t_estimate: f64,
    t_distribute: Option<f64>,
    t_gather: Option<f64>,
    /// The `.vtp` files this process writes: `(path, text)`.
    vtp: Vec<(PathBuf, String)>,
    distributed: Option<Distributed>,
}

/// [`build_in`] on the particles in the order the library's search visits them
/// ([`DcPse::search_order`]: cell by cell for a quasi-uniform set, else along the curve), the
/// results put back in the input's order. On that order neighbours sit in nearby memory, the
/// library skips its own reordering of every search and build (measured on 10⁶ randomly ordered
/// points, 2D gradient: search + build + apply 1.7× faster), and the search finds every row in
/// ascending order (no sort); only per-particle results move back, never the stencils. One
/// process and `K` ranks compute on the same order, so their outputs stay the same bitwise; the
/// order depends on the particles, not on their order in the input. Where an error arises, the
/// run repeats in the input's order, so that the error names the lowest particle of the input,
/// as the library reports it.
#[allow(clippy::too_many_arguments)]
fn build<const D: usize, M: Kernel<D> + Pack>(
    ranks: &Ranks,
    dcpse: &DcPse,
    set: &ParticleSet<D, M>,
    ops: &[Derivative<D>],
    pts: &Points<D>,
    u: &[f64],
    estimate: bool,
    a: &DeriveArgs,
    names: &[String],
) -> Result<Built, String>
where
    Const<D>: SpaceDim<D>,
{
    let t = Instant::now();
    // An error (a basis larger than the set) is reported by the build in the input's order.
    // The search's cell list comes along, put in that order (the search of the reordered set
    // does not bin it again).
    let (order, cells) = match dcpse.search_order_with_cells(set, ops) {
        Ok((order, cells)) if !order.iter().enumerate().all(|(i, &p)| i == p) => (order, cells),
        Ok((_, cells)) => return build_in(ranks, dcpse, set, ops, pts, u, estimate, a, names, cells),
        _ => return build_in(ranks, dcpse, set, ops, pts, u, estimate, a, names, None),
    };
    let sorted = set.reordered(&order).map_err(|e| input::describe(&e, pts))?;
    let us: Vec<f64> = order.par_iter().with_min_len(4096).map(|&p| u[p]).collect();
    let t_order = t.elapsed().as_secs_f64();
    let Ok(built) = build_in(ranks, dcpse, &sorted, ops, pts, &us, estimate, a, names, cells) else {
        return build_in(ranks, dcpse, set, ops, pts, u, estimate, a, names, None);
    };
    let t = Instant::now();
    // Where every particle went: row `rank[p]` of the results is particle `p`'s.
    let mut rank = vec![0usize; order.len()];
    for (i, &p) in order.iter().enumerate() {
        rank[p] = i;
    }
    let back = |v: &[f64]| -> Vec<f64> { rank.par_iter().with_min_len(4096).map(|&i| v[i]).collect() };
    // The median of the estimates over every particle's support, from the stencils here (what
    // the suspects need; the ranks of a distributed run computed it already).
    let near = match (&built.stencils, &built.near_median) {
        (Some(st), _) if !built.estimates.is_empty() => Some(
            built
                .estimates
                .iter()
                .zip(&st.stencils)
                .map(|(e, s)| {
                    let list = s.neighbors();
                    let mut row = Vec::new();
                    let m: Vec<f64> = (0..list.len())
                        .map(|p| {
                            row.clear();
                            row.extend(list.row(p).iter().map(|&q| e[q as usize].abs()));
                            median(&row)
                        })
                        .collect();
                    back(&m)
                })
                .collect(),
        ),
        (_, Some(m)) => Some(m.iter().map(|v| back(v)).collect()),
        _ => None,
    };
    // The rounding levels likewise, on the reordered particles' own values.
    let rounding = match (&built.stencils, &built.rounding) {
        (Some(st), _) if !built.estimates.is_empty() => {
            let abs_us: Vec<f64> = us.iter().map(|v| v.abs()).collect();
            Some(st.stencils.iter().map(|s| back(&rounding_level(s, &abs_us, s.rows()))).collect())
        }
        (_, Some(r)) => Some(r.iter().map(|v| back(v)).collect()),
        _ => None,
    };
    let diagnostics = match &built.diagnostics {
        Some(d) => Some(d.reordered(&rank).map_err(|e| e.to_string())?),
        None => None,
    };
    let columns: Option<Vec<Vec<f64>>> = built.columns.as_ref().map(|c| c.iter().map(|v| back(v)).collect());
    let estimates: Vec<Vec<f64>> = built.estimates.iter().map(|v| back(v)).collect();
    // One process writes its .vtp in the input's order too (a rank's piece keeps its own).
    let mut vtp = built.vtp;
    if ranks.size() == 1
        && let (Some(path), Some(cols), Some(diag)) = (vtp.first().map(|v| v.0.clone()), &columns, &diagnostics)
    {
        vtp = vec![(path, vtp_text(set, &a.field, u, names, cols, &diag.support)?)];
    }
    let t_back = t.elapsed().as_secs_f64();
    Ok(Built {
        stencils: None,
        diagnostics,
        columns,
        estimates,
        near_median: near,
        rounding,
        // The reordering counts with the search, putting the results back with the apply.
        t_neighbors: t_order + built.t_neighbors,
        t_apply: built.t_apply + t_back,
        vtp,
        ..built
    })
}

/// The particles with the field, the derivatives and the support sizes as VTK PolyData.
fn vtp_text<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    field: &str,
    u: &[f64],
    names: &[String],
    columns: &[Vec<f64>],
    support: &[u32],
) -> Result<String, String>
where
    Const<D>: SpaceDim<D>,
{
    let mut out = set.clone();
    let e = |e: Error| e.to_string();
    out.add_field(field, u.to_vec()).map_err(e)?;
    for (name, c) in names.iter().zip(columns) {
        out.add_field(name, c.clone()).map_err(e)?;
    }
    out.add_field("support", support.iter().map(|&x| x as f64).collect()).map_err(e)?;
    vtk::vtp_string(&out, None).map_err(e)
}

/// The stencils, derivatives and estimates of `set` on one process or on `ranks`.
#[allow(clippy::too_many_arguments)]
fn build_in<const D: usize, M: Kernel<D> + Pack>(
    ranks: &Ranks,
    dcpse: &DcPse,
    set: &ParticleSet<D, M>,
    ops: &[Derivative<D>],
    pts: &Points<D>,
    u: &[f64],
    estimate: bool,
    a: &DeriveArgs,
    names: &[String],
    cells: Option<CellList<D>>,
) -> Result<Built, String>
where
    Const<D>: SpaceDim<D>,
{
    let d = |e: Error| input::describe(&e, pts);
    let vtp_paths = match &a.vtp {
        Some(v) => vtp_paths(v, ranks.size())?,
        None => Vec::new(),
    };
    if ranks.size() > 1 {
        let job = ranks::Job { dcpse, set, ops, u, names, field: &a.field, estimate };
        let g = ranks::build(ranks, &job).map_err(|e| ranks::tagged(e, d))?;
        let mut vtp = Vec::new();
        if !vtp_paths.is_empty() {
            let vtk_text = |p: &ranks::Piece<D, M>| -> Result<String, String> {
                let mut set = p.set.clone();
                set.add_field("support", p.support.iter().map(|&x| x as f64).collect()).map_err(|e| e.to_string())?;
                vtk::vtp_string(&set, None).map_err(|e| e.to_string())
            };
            // Under MPI a process writes its own piece; with --ranks this process writes all.
            let first = if g.pieces.len() == 1 { ranks.rank() } else { 0 };
            for (i, p) in g.pieces.iter().enumerate() {
                vtp.push((vtp_paths[1 + first + i].clone(), vtk_text(p)?));
            }
            if ranks.writes() {
                let names_of =
                    |p: &PathBuf| p.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
                let fields: Vec<String> = std::iter::once(a.field.clone())
                    .chain(names.iter().cloned())
                    .chain(std::iter::once("support".to_string()))
                    .collect();
                let pieces: Vec<String> = vtp_paths[1..].iter().map(names_of).collect();
                vtp.push((vtp_paths[0].clone(), vtk::pvtp_string(&pieces, &fields, false)));
            }
        }
        let n = set.len();
        return Ok(Built {
            stencils: None,
            diagnostics: g.diagnostics,
            columns: g.columns,
            estimates: g.estimates.unwrap_or_default(),
            near_median: g.near_median,
            rounding: g.rounding,
            t_neighbors: 0.0,
            t_stencil: g.t_stencil,
            t_apply: g.t_apply,
            t_estimate: g.t_estimate,
            t_distribute: Some(g.t_distribute),
            t_gather: Some(g.t_gather),
            vtp,
            distributed: Some(Distributed {
                ranks: ranks.size(),
                owned_min: g.owned.0,
                owned_max: g.owned.1,
                ghosts: g.ghosts,
                ghost_fraction: g.ghosts as f64 / n.max(1) as f64,
            }),
        });
    }
    if !estimate {
        // Only the values and the diagnostics: searched, built and applied a wave of rows at a
        // time, neither the supports nor the stencils ever held whole (the apply counts with the
        // build).
        let (columns, diagnostics, times) = dcpse.values_searched_with(set, ops, u, None, cells).map_err(d)?;
        let (t_neighbors, t_stencil) = (times.search, times.build);
        let mut vtp = Vec::new();
        if let Some(path) = vtp_paths.first() {
            vtp.push((path.clone(), vtp_text(set, &a.field, u, names, &columns, &diagnostics.support)?));
        }
        return Ok(Built {
            stencils: None,
            diagnostics: Some(diagnostics),
            columns: Some(columns),
            estimates: Vec::new(),
            near_median: None,
            rounding: None,
            t_neighbors,
            t_stencil,
            t_apply: 0.0,
            t_estimate: 0.0,
            t_distribute: None,
            t_gather: None,
            vtp,
            distributed: None,
        });
    }
    let t = Instant::now();
    let supports = dcpse.supports(set, ops, None).map_err(d)?;
    let t_neighbors = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let stencils = dcpse.stencils_from(set, supports, ops, None).map_err(d)?;
    let t_stencil = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let columns = stencils.apply_all(u).map_err(d)?;
    let t_apply = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let estimates = if estimate { estimate::leading_term(set, &stencils, u, None).map_err(d)? } else { Vec::new() };
    let t_estimate = t.elapsed().as_secs_f64();
    let mut vtp = Vec::new();
    if let Some(path) = vtp_paths.first() {
        vtp.push((path.clone(), vtp_text(set, &a.field, u, names, &columns, &stencils.diagnostics.support)?));
    }
    let diagnostics = Some(stencils.diagnostics.clone());
    Ok(Built {
        stencils: Some(stencils),
        diagnostics,
        columns: Some(columns),
        estimates,
        near_median: None,
        rounding: None,
        t_neighbors,
        t_stencil,
        t_apply,
        t_estimate,
        t_distribute: None,
        t_gather: None,
        vtp,
        distributed: None,
    })
}
