//! The command line, declared with clap: `aniso-particles --help` and `aniso-particles CMD --help`
//! print usage and exit 0; an unknown or malformed option exits 2.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// Adaptive-resolution particle methods with anisotropic kernels (Häcki & Sbalzarini): DC-PSE
/// derivatives on any point cloud, self-organizing particles, the paper's 2D Burgers case.
///
/// Every failure prints a message naming the cause (the option, or the particle with its CSV line
/// and coordinates) and exits with code 2. Outputs are written only when the whole command has
/// succeeded: nothing of a failed run remains, and no input is ever overwritten.
#[derive(Debug, Parser)]
#[command(name = "aniso-particles", version, propagate_version = true)]
pub struct Cli {
    /// Largest memory the run may allocate (bytes, or with a suffix K, M, G, T). Default: half of
    /// the machine's memory. Estimated before every large allocation; exceeding it is an error.
    #[arg(long, global = true, value_name = "SIZE", value_parser = crate::budget::parse_size)]
    pub max_memory: Option<u64>,
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Derivatives of a field sampled on a point cloud (CSV in, CSV out, JSON report).
    Derive(DeriveArgs),
    /// Self-organize particles to a field: a distribution adapted to it (Algorithm 1).
    Organize(OrganizeArgs),
    /// The paper's 2D Burgers case, scored against a pseudo-spectral reference.
    Burgers(BurgersArgs),
}

/// `derive`.
#[derive(Debug, Args)]
#[command(
    allow_negative_numbers = true,
    after_help = "\
Supports: by default every particle's stencil uses the k nearest particles (k = 2m + 4 for a
basis of m monomials, METHOD §8), measured in its own metric (the ellipse of --tensors, else a
circle), and its kernel is scaled to that support: no spacing to supply, corners and clusters
included. --cutoff (with --spacing or --tensors) selects the fixed-radius rule instead.

Tensors: --tensors names a CSV whose columns t00,t01,... give the smoothing tensor T of every
particle row by row (other columns are ignored, so the output of `organize` reads back): either
all D² entries (T's columns are the ellipse's semi-axes, or T is symmetric positive definite) or
the upper triangle t00,t01,t11 (3D: t00,t01,t02,t11,t12,t22) of a symmetric T.

Metric: --metric reads the mesh world's metric M = T⁻ᵀT⁻¹ (eigenvalues 1/h²): a GMF .sol
(SolAtVertices, symmetric tensor in lower-triangular order) with one metric per particle, or with
a .mesh of the same name beside it whose vertices carry the metric (interpolated onto the
particles); or a .vtp whose points carry a `metric` array (9 components, or 6 as XX,YY,ZZ,XY,YZ,XZ).

Output: x, y[, z] and one column per operator, named as given (d[2,1] becomes d_2_1)."
)]
pub struct DeriveArgs {
    /// CSV with a header: columns x,y (2D) or x,y,z (3D) and named fields.
    #[arg(long, value_name = "P.csv")]
    pub points: PathBuf,
    /// The field to differentiate (a column of --points).
    #[arg(long)]
    pub field: String,
    /// Operators, comma-separated: dx dy dz dxx dyy dzz dxy dxz dyz lap grad hess, or a
    /// multi-index such as d[2,1].
    #[arg(long, value_name = "OPS")]
    pub op: String,
    /// Output CSV.
    #[arg(long, value_name = "O.csv")]
    pub out: PathBuf,
    /// Order of accuracy r (1 to 8).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=8))]
    pub order: u8,
    /// Smoothing tensors per particle (see below).
    #[arg(long, value_name = "T.csv")]
    pub tensors: Option<PathBuf>,
    /// The particles' tensors from a mesh-world metric field instead (see below).
    #[arg(long, value_name = "M.sol|M.vtp", conflicts_with_all = ["tensors", "spacing"])]
    pub metric: Option<PathBuf>,
    /// Neighbours per support (the count rule; default 2m + 4).
    #[arg(long, value_name = "K", conflicts_with = "cutoff")]
    pub support: Option<usize>,
    /// The fixed-radius rule: neighbours within CUTOFF kernel widths (the kernel width is
    /// --spacing, the tensors, or each particle's local spacing).
    #[arg(long, value_name = "CUTOFF")]
    pub cutoff: Option<f64>,
    /// Isotropic kernel width for the radius rule (implies it).
    #[arg(long, value_name = "H", conflicts_with = "tensors")]
    pub spacing: Option<f64>,
    /// Grow the support of particles whose stencil cannot be built further (up to 30 rounds of
    /// ×1.25; by default a rank-deficient support grows ×1.5 up to four times, then fails).
    #[arg(long)]
    pub widen: bool,
    /// With --widen: particles still failing get a lower order, down to K (reported as
    /// `lowered`).
    #[arg(long, value_name = "K", requires = "widen")]
    pub min_order: Option<usize>,
    /// A particle whose estimated error (METHOD §9: the stencil's residual moments with DC-PSE
    /// estimates of the next derivatives) exceeds this many times the median over its own support,
    /// 1 % of the largest estimate and 1000 times the rounding in its own value (ε Σ |w| |u|), is
    /// reported as suspect.
    #[arg(long, value_name = "F", default_value_t = 10.0)]
    pub suspect_factor: f64,
    /// Estimate every particle's error whatever the size (by default up to 200 000 particles,
    /// where the estimate costs about as much as the derivatives; beyond, it costs 3–4 times),
    /// and add one column per operator with it (`err_<op>`).
    #[arg(long, conflicts_with = "no_estimates")]
    pub estimates: bool,
    /// Skip the error estimates and the suspects.
    #[arg(long)]
    pub no_estimates: bool,
    /// JSON report: timings, supports, condition, estimated errors, suspects, warnings.
    #[arg(long, value_name = "R.json")]
    pub report: Option<PathBuf>,
    /// Also write the particles with the field, the derivatives, the support sizes and the
    /// tensors as VTK PolyData: a .vtp; on K ranks a .pvtp with one .vtp piece per rank beside it
    /// (NAME_0.vtp, …).
    #[arg(long, value_name = "V.vtp|V.pvtp")]
    pub vtp: Option<PathBuf>,
    /// Run on K ranks as threads of this process: the distributed path that `mpirun -n K` runs
    /// over MPI (the `mpi` build), for trying a decomposition without MPI. The outputs are those
    /// of one process (bitwise), error estimates and suspects included.
    #[arg(long, value_name = "K")]
    pub ranks: Option<usize>,
}

/// The start of `organize`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Case {
    /// The paper's u = exp(−50 (x − 0.5)²) on [0,1]² from a 40 × 40 lattice.
    Ridge2d,
}

/// A monitor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MonitorArg {
    /// Isotropic (Eqs. 10–11).
    Iso,
    /// Gradient-aligned anisotropic (Eqs. 20–25).
    Aniso,
    /// Axes and lengths c/√|λ| from the Hessian.
    Hessian,
}

/// Where a self-organization starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum StartArg {
    /// The start particles, coarsened where denser than the target.
    Coarsened,
    /// A fill in the target metric.
    Fill,
}

/// How the pair energy weights a pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PairWeightArg {
    /// (det D_p)^{2/D}, the same in every direction (settles).
    Volume,
    /// The paper's (|r|/s)² (METHOD Eq. 27; anisotropic runs cycle).
    Directional,
}

/// How the pair energy treats the box's walls.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum WallsArg {
    /// No wall term (the paper's; the 2D default).
    Free,
    /// Mirror images of the particles near a wall (the 3D default).
    Mirror,
}

/// A minimizer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MinimizerArg {
    /// Steepest descent.
    Sd,
    /// Nonlinear conjugate gradients (PR+).
    Cg,
    /// Dense BFGS (small sets).
    Bfgs,
    /// Limited-memory BFGS.
    Lbfgs,
}

/// `organize`.
#[derive(Debug, Args)]
#[command(
    allow_negative_numbers = true,
    after_help = "\
The monitors see the field divided by its range (max − min), or by --field-scale: the particle
count does not depend on the field's units. With --tolerance EPS the run meets an accuracy
instead (the report lists every round: error constant, N, estimated max error). The run stops with an error, before it inserts
anything, when the monitor's demand (the particles its target spacing asks for) exceeds
--max-particles (default: 4 times the demand plus twice the start count).

Output CSV: x,y[,z], every field, and the target tensor T row by row (t00,t01,...): it reads
back as --points and as --tensors."
)]
pub struct OrganizeArgs {
    /// A built-in start set and field.
    #[arg(long, value_enum, conflicts_with_all = ["points", "field", "box"], required_unless_present = "points")]
    pub case: Option<Case>,
    /// Start particles: x,y[,z] and fields (t00,... columns, if present, are their tensors; else
    /// each particle's local spacing).
    #[arg(long, value_name = "P.csv", requires = "field")]
    pub points: Option<PathBuf>,
    /// The field the particles adapt to (a column of --points).
    #[arg(long)]
    pub field: Option<String>,
    /// The start particles' tensors from a metric field (.sol, with or without a .mesh beside it,
    /// or .vtp; as `derive --metric`) instead of t00,... columns or the local spacing.
    #[arg(long, value_name = "M.sol|M.vtp", requires = "points")]
    pub metric: Option<PathBuf>,
    /// The domain lo,hi per axis (default: the points' bounding box). It may not reach beyond the
    /// data (the field would be extrapolated there).
    #[arg(long = "box", value_name = "LO,HI,...", allow_hyphen_values = true)]
    pub domain: Option<String>,
    /// Periodic on every axis (needs --box, or --case).
    #[arg(long)]
    pub periodic: bool,
    /// Largest spacing Dmax.
    #[arg(long)]
    pub dmax: f64,
    /// Smallest spacing Dmin.
    #[arg(long, default_value_t = 0.001)]
    pub dmin: f64,
    /// The monitor.
    #[arg(long, value_enum, default_value_t = MonitorArg::Aniso)]
    pub monitor: MonitorArg,
    /// Ask for an accuracy instead: the relative max error EPS (against max |∇u|) of the order-2
    /// DC-PSE gradient on the organized particles. Rounds of organize → estimate → re-target
    /// (METHOD §9) with the error-target monitor; --dmin and --dmax stay as bounds.
    #[arg(long, value_name = "EPS", conflicts_with_all = ["monitor", "c", "field_scale"])]
    pub tolerance: Option<f64>,
    /// The minimizer.
    #[arg(long, value_enum, default_value_t = MinimizerArg::Lbfgs)]
    pub minimizer: MinimizerArg,
    /// Largest ratio of longest to shortest axis (≥ 1; aniso, hessian and --tolerance; default 5).
    #[arg(long, value_name = "CAP")]
    pub max_anisotropy: Option<f64>,
    /// The Hessian monitor's accuracy constant (lengths c/√|λ|; default Dmax).
    #[arg(long)]
    pub c: Option<f64>,
    /// The field's scale for the monitors (default: its range).
    #[arg(long, value_name = "S")]
    pub field_scale: Option<f64>,
    /// Most particles the run may create (default: 4 × the monitor's demand + 2 × the start).
    #[arg(long, value_name = "N")]
    pub max_particles: Option<usize>,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Most outer iterations.
    #[arg(long, value_name = "K")]
    pub max_outer: Option<usize>,
    /// Where the new set starts: a fill of the box at unit spacing in the target metric (METHOD
    /// §10; the default), or the start particles coarsened to the target (the paper's). On data
    /// that no test made the fill settles where the coarsened start does not (3 300 clustered
    /// random points of a circular front, Dmax 0.08: iso, aniso and Hessian Converged from the
    /// fill, Cycling or short from the coarsened points).
    #[arg(long, value_enum, default_value_t = StartArg::Fill)]
    pub start: StartArg,
    /// How the pair energy weights a pair: by each particle's cell volume, or by the paper's
    /// directional length (|r|/s)², with which anisotropic runs keep inserting and removing.
    #[arg(long, value_enum, default_value_t = PairWeightArg::Volume)]
    pub pair_weight: PairWeightArg,
    /// How the pair energy treats non-periodic walls (default: free in 2D, mirror in 3D, where
    /// free walls let the set's edges contract and insertion refill them).
    #[arg(long, value_enum)]
    pub walls: Option<WallsArg>,
    /// Output CSV.
    #[arg(long, value_name = "O.csv")]
    pub out: Option<PathBuf>,
    /// VTK PolyData for ParaView: fields, smoothing_tensor (Tensor Glyph), neighbors; on K MPI
    /// ranks a .pvtp with one .vtp piece per rank beside it (NAME_0.vtp, …; no neighbors).
    #[arg(long, value_name = "V.vtp|V.pvtp")]
    pub vtk: Option<PathBuf>,
    /// JSON report: n, errors (cases with a known gradient), timings, iterations, termination.
    #[arg(long, value_name = "R.json")]
    pub report: Option<PathBuf>,
    /// One line per outer iteration on standard error.
    #[arg(long)]
    pub progress: bool,
}

/// An RK scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SchemeArg {
    /// Forward Euler.
    Euler,
    /// Heun's RK2.
    Rk2,
    /// Classical RK4.
    Rk4,
}

/// A vicinity rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum VicinityArg {
    /// r* times the corrected spacing.
    Corrected,
    /// The paper's: r* times the provisional spacing (Eq. 11).
    Paper,
}

/// `burgers`.
#[derive(Debug, Args)]
#[command(
    allow_negative_numbers = true,
    after_help = "\
du/dt + Re v.grad u = lap u, v = (u, u), u0 = cos 2πx cos 2πy, doubly periodic [0,1]², to
--t-end (default 0.126/Re), scored against a pseudo-spectral reference on --reference-n² points."
)]
pub struct BurgersArgs {
    /// Reynolds number (≥ 0).
    #[arg(long, default_value_t = 100.0)]
    pub re: f64,
    /// The monitor.
    #[arg(long, value_enum, default_value_t = MonitorArg::Aniso)]
    pub monitor: MonitorArg,
    /// Organize to the relative max gradient error EPS instead (the error-target monitor, at the
    /// start and at every re-organization; METHOD §9); --dmin and --dmax stay as bounds.
    #[arg(long, value_name = "EPS", conflicts_with_all = ["monitor", "c"])]
    pub tolerance: Option<f64>,
    /// End time (default 0.126/Re).
    #[arg(long)]
    pub t_end: Option<f64>,
    /// Largest spacing (below 0.25: the neighbourhood 2 Dmax stays within half the period).
    #[arg(long, default_value_t = 0.15)]
    pub dmax: f64,
    /// Smallest spacing.
    #[arg(long, default_value_t = 0.01)]
    pub dmin: f64,
    /// Largest ratio of longest to shortest axis (aniso and hessian; default 5).
    #[arg(long, value_name = "CAP")]
    pub max_anisotropy: Option<f64>,
    /// The Hessian monitor's accuracy constant (default Dmax).
    #[arg(long)]
    pub c: Option<f64>,
    /// Time integrator.
    #[arg(long, value_enum, default_value_t = SchemeArg::Rk4)]
    pub scheme: SchemeArg,
    /// Self-organize every this many steps.
    #[arg(long, default_value_t = 5)]
    pub reorganize_every: usize,
    /// Reference grid points per axis (a power of two, at least 8).
    #[arg(long, default_value_t = 256)]
    pub reference_n: usize,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The monitors' neighbourhood rule.
    #[arg(long, value_enum, default_value_t = VicinityArg::Corrected)]
    pub vicinity: VicinityArg,
    /// Where the first self-organization's new set starts: a fill in the target metric (the
    /// default), or the 40 × 40 lattice carrying u0, coarsened (the paper's). Later ones start from
    /// the set they re-organize.
    #[arg(long, value_enum, default_value_t = StartArg::Fill)]
    pub start: StartArg,
    /// Most particles the run may create (default: 4 × the monitor's demand + 2 × the start).
    #[arg(long, value_name = "N")]
    pub max_particles: Option<usize>,
    /// VTK PolyData every --vtk-every steps and at the end, with a .pvd series (on K MPI ranks:
    /// one .vtp piece per rank under a .pvtp per snapshot).
    #[arg(long, value_name = "DIR")]
    pub vtk_dir: Option<PathBuf>,
    /// Steps between VTK files (0: first and last only).
    #[arg(long, default_value_t = 10)]
    pub vtk_every: usize,
    /// Fig. 9 pictures (PNG and SVG) of the initial and final particles.
    #[arg(long, value_name = "DIR")]
    pub png: Option<PathBuf>,
    /// JSON report: n, n_history, errors, steps, reorganizations, timings.
    #[arg(long, value_name = "R.json")]
    pub report: Option<PathBuf>,
    /// One line per step on standard error.
    #[arg(long)]
    pub progress: bool,
}
