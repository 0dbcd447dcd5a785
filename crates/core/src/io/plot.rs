//! Log-log plots as PNG and SVG (plotters), with an embedded font (DejaVu Sans, see
//! `assets/fonts/LICENSE-DejaVu.txt`) so that text renders on a machine without system fonts.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

use crate::error::{Error, Result};
use crate::space::Matrix;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn ensure_font() {
    REGISTER.call_once(|| {
        // The embedded font is valid; a failure here would only lose text, never panic.
        let _ = register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One line of a plot.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// `(x, y)` points; non-positive values are skipped on log axes.
    pub points: Vec<(f64, f64)>,
    /// Dashed reference lines (for example a slope guide) are drawn thinner without markers.
    pub reference: bool,
}

const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Writes `stem.png` and `stem.svg`: a log-log plot of the series. Returns both paths.
pub fn loglog(stem: &Path, title: &str, xlabel: &str, ylabel: &str, series: &[Series]) -> Result<(PathBuf, PathBuf)> {
    ensure_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let size = (960, 680);
    draw(BitMapBackend::new(&png, size).into_drawing_area(), title, xlabel, ylabel, series)?;
    draw(SVGBackend::new(&svg, size).into_drawing_area(), title, xlabel, ylabel, series)?;
    Ok((png, svg))
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[Series],
) -> Result<()> {
    let e = |x: String| Error::Io(format!("plot: {x}"));
    let pts: Vec<(f64, f64)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|&(x, y)| x > 0.0 && y > 0.0).collect();
    if pts.is_empty() {
        return Err(e("no positive points to draw on log axes".into()));
    }
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in &pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    let (x0, x1, y0, y1) = (x0 / 1.3, x1 * 1.3, y0 / 2.0, y1 * 2.0);
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(18)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
        .map_err(|x| e(x.to_string()))?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc(ylabel)
        .x_label_formatter(&|v| format!("{v:.1e}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|x| e(x.to_string()))?;
    for (i, s) in series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let p: Vec<(f64, f64)> = s.points.iter().copied().filter(|&(x, y)| x > 0.0 && y > 0.0).collect();
        let width = if s.reference { 1 } else { 2 };
        chart
            .draw_series(LineSeries::new(p.clone(), color.stroke_width(width)))
            .map_err(|x| e(x.to_string()))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2)));
        if !s.reference {
            chart.draw_series(p.iter().map(|&q| Circle::new(q, 3, color.filled()))).map_err(|x| e(x.to_string()))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(("sans-serif", 13))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))?;
    Ok(())
}

/// Writes `stem.png` and `stem.svg`: 2D particles as dots coloured by `values` (blue → red), and,
/// when given, the ellipse `{x_p + T_p y : |y| ≤ scale}` of each particle's tensor (the paper's
/// Figs. 7 and 9). Returns both paths.
pub fn particles_2d(
    stem: &Path,
    title: &str,
    positions: &[[f64; 2]],
    values: &[f64],
    tensors: Option<&[Matrix<2>]>,
    scale: f64,
    bounds: ([f64; 2], [f64; 2]),
) -> Result<(PathBuf, PathBuf)> {
    ensure_font();
    if values.len() != positions.len() || tensors.is_some_and(|t| t.len() != positions.len()) {
        return Err(Error::LengthMismatch { what: "plot data".into(), expected: positions.len(), found: values.len() });
    }
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let size = (900, 940);
    draw_particles(
        BitMapBackend::new(&png, size).into_drawing_area(),
        title,
        positions,
        values,
        tensors,
        scale,
        bounds,
    )?;
    draw_particles(SVGBackend::new(&svg, size).into_drawing_area(), title, positions, values, tensors, scale, bounds)?;
    Ok((png, svg))
}

fn color_of(t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    // A blue–white–red diverging map.
    let (r, g, b) = if t < 0.5 {
        let s = t / 0.5;
        (59.0 + s * (221.0 - 59.0), 76.0 + s * (221.0 - 76.0), 192.0 + s * (221.0 - 192.0))
    } else {
        let s = (t - 0.5) / 0.5;
        (221.0 + s * (180.0 - 221.0), 221.0 - s * (221.0 - 4.0), 221.0 - s * (221.0 - 38.0))
    };
    RGBColor(r as u8, g as u8, b as u8)
}

fn draw_particles<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    positions: &[[f64; 2]],
    values: &[f64],
    tensors: Option<&[Matrix<2>]>,
    scale: f64,
    bounds: ([f64; 2], [f64; 2]),
) -> Result<()> {
    let e = |x: String| Error::Io(format!("plot: {x}"));
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let (lo, hi) = bounds;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(lo[0]..hi[0], lo[1]..hi[1])
        .map_err(|x| e(x.to_string()))?;
    chart.configure_mesh().disable_mesh().label_style(("sans-serif", 13)).draw().map_err(|x| e(x.to_string()))?;
    let (vmin, vmax) = values.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let span = if vmax > vmin { vmax - vmin } else { 1.0 };
    if let Some(ts) = tensors {
        let ell = ts.iter().zip(positions).map(|(t, p)| {
            let pts: Vec<(f64, f64)> = (0..=24)
                .map(|k| {
                    let a = k as f64 * std::f64::consts::TAU / 24.0;
                    let (c, s) = (a.cos() * scale, a.sin() * scale);
                    (p[0] + t[(0, 0)] * c + t[(0, 1)] * s, p[1] + t[(1, 0)] * c + t[(1, 1)] * s)
                })
                .collect();
            PathElement::new(pts, RGBColor(120, 120, 120).stroke_width(1))
        });
        chart.draw_series(ell).map_err(|x| e(x.to_string()))?;
    }
    let dots =
        positions.iter().zip(values).map(|(p, v)| Circle::new((p[0], p[1]), 2, color_of((v - vmin) / span).filled()));
    chart.draw_series(dots).map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))?;
    Ok(())
}
