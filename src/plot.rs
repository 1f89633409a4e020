//! PNG line plots at the edge of the library (DESIGN.md §7 "Plots"): PSDs, Bode curves, time
//! series, sweeps. `plotters` with its bitmap backend and an embedded DejaVu Sans font
//! (`assets/fonts`), so no system font library is needed. Files are written atomically (a
//! temporary file in the same directory, then a rename; removed on failure).
//!
//! - [`LineChart`]: one panel of curves.
//! - [`PanelFigure`]: stacked [`Panel`]s sharing the x axis — the PSD + reverse cumulative RMS
//!   figure of Fig. "fig:PSDgc" ([`psd_figure`]) and the time series of PD/GD/S/N/flux/commands of
//!   Fig. "fig:loss". Long series are decimated for drawing by [`decimate_min_max`] (first, last,
//!   minimum and maximum per pixel column, so spikes survive): 272 700 DITs draw in a fraction of
//!   a second.
//! - [`ScatterChart`]: points per group with reference curves — OPD residual vs S/N of Fig.
//!   "fig:OPDrms_snr" with [`snr_noise_curve`], `λ/(2π S/N)`.
//!
//! The new figures return an error (never panic) for empty data, no finite point in a panel, or a
//! zero size.

use crate::analysis::psd::{Integration, Psd};
use plotters::coord::combinators::WithKeyPoints;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};
use std::path::Path;
use std::sync::Once;

/// One curve of a plot.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Points (x, y); non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
}

/// A line chart.
#[derive(Debug, Clone)]
pub struct LineChart {
    /// Title.
    pub title: String,
    /// Label of the x axis (with units).
    pub x_label: String,
    /// Label of the y axis (with units).
    pub y_label: String,
    /// Logarithmic x axis.
    pub log_x: bool,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// Curves.
    pub series: Vec<Series>,
    /// Horizontal reference lines (value, label).
    pub h_lines: Vec<(f64, String)>,
    /// Size in pixels.
    pub size: (u32, u32),
}

/// An error drawing or writing a plot.
#[derive(Debug, thiserror::Error)]
#[error("plot {file}: {message}")]
pub struct PlotError {
    /// The file.
    pub file: String,
    /// What went wrong.
    pub message: String,
}

static FONT: Once = Once::new();

fn register() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
        // The font is embedded and valid; a failure would only lose the text.
        let _ = register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// The colours of curves, in order: one per baseline (12, 13, 14, 23, 24, 34), all distinct,
/// so that a figure never shows two baselines alike (a palette that repeats does).
pub const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// The label of an axis tick: an integer value without a decimal point ("20000", not
/// "20000.0", which reads as a measured precision the axis does not have), others in their
/// shortest form after rounding to 12 significant digits (0.3, not 0.30000000000000004), in
/// exponent form below 10⁻⁴ and from 10⁷.
pub fn tick_label(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    // Rounded to 12 significant digits: tick positions computed as k·step carry rounding.
    let r: f64 = format!("{v:.11e}").parse().unwrap_or(v);
    let a = r.abs();
    if !(1e-4..1e7).contains(&a) {
        return format!("{r:e}");
    }
    format!("{r}")
}

/// [`tick_label`] on an axis from `lo` to `hi`: on a linear axis the value is first rounded to
/// 10⁻⁸ of the axis' span, so that a tick at zero computed as a sum of steps (2.1e-16) reads
/// "0".
fn axis_label(v: f64, log: bool, lo: f64, hi: f64) -> String {
    let span = (hi - lo).abs();
    if log || !(span.is_finite() && span > 0.0) {
        return tick_label(v);
    }
    let q = 10f64.powi(span.log10().floor() as i32 - 8);
    tick_label((v / q).round() * q)
}

fn range(values: impl Iterator<Item = f64>, log: bool) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return if log { (1e-3, 1.0) } else { (0.0, 1.0) };
    }
    if hi <= lo {
        let d = if log {
            lo * 0.5
        } else {
            lo.abs().max(1.0) * 0.1
        };
        return (lo - d, hi + d);
    }
    if log {
        (lo / 1.2, hi * 1.2)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

impl LineChart {
    /// A chart with default size (900 × 600).
    pub fn new(title: &str, x_label: &str, y_label: &str) -> LineChart {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            log_x: false,
            log_y: false,
            series: vec![],
            h_lines: vec![],
            size: (900, 600),
        }
    }

    /// Draw into a PNG at `path` (written to a temporary file, then renamed).
    pub fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        write_png_atomic(path, self.size, |root| {
            let err = |m: String| m;
            let xs = self
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.0));
            let ys = self
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.1))
                .chain(self.h_lines.iter().map(|h| h.0));
            let (x0, x1) = range(xs, self.log_x);
            let (y0, y1) = range(ys, self.log_y);
            let mut builder = ChartBuilder::on(root);
            builder
                .caption(&self.title, ("sans-serif", 24))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(70);
            macro_rules! draw {
                ($chart:expr) => {{
                    let mut chart = $chart.map_err(|e| err(e.to_string()))?;
                    let fx = |v: &f64| axis_label(*v, self.log_x, x0, x1);
                    let fy = |v: &f64| axis_label(*v, self.log_y, y0, y1);
                    chart
                        .configure_mesh()
                        .x_desc(&self.x_label)
                        .y_desc(&self.y_label)
                        .label_style(("sans-serif", 14))
                        .x_label_formatter(&fx)
                        .y_label_formatter(&fy)
                        .draw()
                        .map_err(|e| err(e.to_string()))?;
                    for (k, s) in self.series.iter().enumerate() {
                        let c = COLOURS[k % COLOURS.len()];
                        let pts: Vec<(f64, f64)> = s
                            .points
                            .iter()
                            .copied()
                            .filter(|(x, y)| {
                                x.is_finite()
                                    && y.is_finite()
                                    && (!self.log_x || *x > 0.0)
                                    && (!self.log_y || *y > 0.0)
                            })
                            .collect();
                        chart
                            .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                            .map_err(|e| err(e.to_string()))?
                            .label(s.label.clone())
                            .legend(move |(x, y)| {
                                PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                            });
                    }
                    for (v, label) in &self.h_lines {
                        let v = *v;
                        chart
                            .draw_series(LineSeries::new(vec![(x0, v), (x1, v)], BLACK.mix(0.5)))
                            .map_err(|e| err(e.to_string()))?
                            .label(label.clone())
                            .legend(|(x, y)| {
                                PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.5))
                            });
                    }
                    chart
                        .configure_series_labels()
                        .background_style(WHITE.mix(0.8))
                        .border_style(BLACK)
                        .label_font(("sans-serif", 14))
                        .draw()
                        .map_err(|e| err(e.to_string()))?;
                }};
            }
            match (self.log_x, self.log_y) {
                (false, false) => draw!(builder.build_cartesian_2d(x0..x1, y0..y1)),
                (true, false) => draw!(builder.build_cartesian_2d(log_axis(x0, x1), y0..y1)),
                (false, true) => draw!(builder.build_cartesian_2d(x0..x1, log_axis(y0, y1))),
                (true, true) => {
                    draw!(builder.build_cartesian_2d(log_axis(x0, x1), log_axis(y0, y1)))
                }
            }
            Ok(())
        })
    }
}

/// One panel of a [`PanelFigure`]: its own y axis, curves and reference lines.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Label of the y axis (with units).
    pub y_label: String,
    /// Logarithmic y axis (non-positive values are not drawn).
    pub log_y: bool,
    /// Curves (non-finite points are skipped).
    pub series: Vec<Series>,
    /// Horizontal reference lines (value, label).
    pub h_lines: Vec<(f64, String)>,
}

impl Panel {
    /// An empty panel.
    pub fn new(y_label: &str, log_y: bool) -> Panel {
        Panel {
            y_label: y_label.into(),
            log_y,
            series: vec![],
            h_lines: vec![],
        }
    }

    /// Adds a curve.
    pub fn with_series(mut self, label: &str, points: Vec<(f64, f64)>) -> Panel {
        self.series.push(Series {
            label: label.into(),
            points,
        });
        self
    }
}

/// Stacked panels sharing one x axis (Fig. "fig:PSDgc": PSD over reverse cumulative RMS; Fig.
/// "fig:loss": PD, GD, S/N, flux, commands over time).
#[derive(Debug, Clone)]
pub struct PanelFigure {
    /// Title.
    pub title: String,
    /// Label of the shared x axis (with units), under the last panel.
    pub x_label: String,
    /// Logarithmic x axis (non-positive x not drawn).
    pub log_x: bool,
    /// Panels, top to bottom, of equal height.
    pub panels: Vec<Panel>,
    /// Size in pixels.
    pub size: (u32, u32),
}

/// Points of several groups (one colour each) with reference curves (OPD residual vs S/N, Fig.
/// "fig:OPDrms_snr").
#[derive(Debug, Clone)]
pub struct ScatterChart {
    /// Title.
    pub title: String,
    /// Label of the x axis (with units).
    pub x_label: String,
    /// Label of the y axis (with units).
    pub y_label: String,
    /// Logarithmic x axis.
    pub log_x: bool,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// Point groups (e.g. one per baseline); non-finite points are skipped.
    pub groups: Vec<Series>,
    /// Reference curves drawn as grey/black lines (e.g. [`snr_noise_curve`]).
    pub curves: Vec<Series>,
    /// Per curve, the group whose colour it takes (a theory curve drawn with its points), and
    /// whether it is drawn light (a secondary curve of the same group); absent or `None`:
    /// grey/black.
    pub curve_style: Vec<Option<(usize, bool)>>,
    /// Size in pixels.
    pub size: (u32, u32),
}

/// Reduces a series to at most four points per pixel column of the x range `[x0, x1]` (linear or
/// logarithmic): the first, the minimum, the maximum and the last point of each column, in their
/// original order. A line through them covers the same pixels' vertical extent as the full series,
/// so spikes stay visible. Non-finite points (and, with `log_x`, non-positive x) are dropped;
/// a series of at most `4 × columns` points is returned as it is (filtered). Points are expected in
/// increasing x (a time series); others are grouped by runs of the same column.
pub fn decimate_min_max(
    points: &[(f64, f64)],
    x0: f64,
    x1: f64,
    log_x: bool,
    columns: usize,
) -> Vec<(f64, f64)> {
    let valid = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!log_x || x > 0.0);
    let ok_range = x0.is_finite() && x1 > x0 && (!log_x || x0 > 0.0);
    if columns == 0 || !ok_range || points.len() <= 4 * columns {
        return points.iter().copied().filter(valid).collect();
    }
    let (a, b) = if log_x { (x0.ln(), x1.ln()) } else { (x0, x1) };
    let col = |x: f64| {
        let u = if log_x { x.ln() } else { x };
        let c = ((u - a) / (b - a) * columns as f64).floor();
        c.clamp(0.0, (columns - 1) as f64) as usize
    };
    let mut out = Vec::with_capacity(4 * columns + 4);
    // (column, first, min, max, last) as (index, point).
    type Pt = (usize, (f64, f64));
    let mut cur: Option<(usize, Pt, Pt, Pt, Pt)> = None;
    let flush = |out: &mut Vec<(f64, f64)>, c: &(usize, Pt, Pt, Pt, Pt)| {
        let mut four = [c.1, c.2, c.3, c.4];
        four.sort_by_key(|p| p.0);
        let mut last = usize::MAX;
        for (i, p) in four {
            if i != last {
                out.push(p);
                last = i;
            }
        }
    };
    for (i, &p) in points.iter().enumerate().filter(|(_, p)| valid(p)) {
        let c = col(p.0);
        match &mut cur {
            Some(st) if st.0 == c => {
                if p.1 < (st.2).1 .1 {
                    st.2 = (i, p);
                }
                if p.1 > (st.3).1 .1 {
                    st.3 = (i, p);
                }
                st.4 = (i, p);
            }
            _ => {
                if let Some(st) = &cur {
                    flush(&mut out, st);
                }
                cur = Some((c, (i, p), (i, p), (i, p), (i, p)));
            }
        }
    }
    if let Some(st) = &cur {
        flush(&mut out, st);
    }
    out
}

/// The measurement-noise limit of Fig. "fig:OPDrms_snr", `λ/(2π S/N)` in nm for `λ` in µm, at 64
/// log-spaced S/N from `snr_min` to `snr_max` (both > 0; an empty series otherwise).
pub fn snr_noise_curve(lambda_um: f64, snr_min: f64, snr_max: f64) -> Series {
    let label = format!("λ/(2π S/N), λ = {lambda_um} µm");
    if !(snr_min > 0.0 && snr_max > snr_min && snr_max.is_finite() && lambda_um.is_finite()) {
        return Series {
            label,
            points: vec![],
        };
    }
    let n = 64;
    let (a, b) = (snr_min.ln(), snr_max.ln());
    let points = (0..n)
        .map(|k| {
            let snr = (a + (b - a) * k as f64 / (n - 1) as f64).exp();
            (snr, 1e3 * lambda_um / (2.0 * std::f64::consts::PI * snr))
        })
        .collect();
    Series { label, points }
}

/// The figure of Fig. "fig:PSDgc" for PSDs of OPD in µm: top panel the PSDs (µm²/Hz, log-log),
/// bottom panel their reverse cumulative RMS `sqrt(∫_f^{f_max} PSD df)` (trapezoid, in nm), one
/// curve per `(label, psd)` (e.g. `"12 POL"`, `"12 residual"`). Default size 1000 × 900.
pub fn psd_figure(title: &str, curves: &[(String, &Psd)]) -> PanelFigure {
    let mut top = Panel::new("PSD (µm²/Hz)", true);
    let mut bottom = Panel::new("reverse cumulative RMS (nm)", true);
    for (label, psd) in curves {
        let f = &psd.frequency_hz;
        top.series.push(Series {
            label: label.clone(),
            points: f.iter().copied().zip(psd.density.iter().copied()).collect(),
        });
        let cum = psd.reverse_cumulative_rms(Integration::Trapezoid);
        bottom.series.push(Series {
            label: label.clone(),
            points: f.iter().copied().zip(cum.iter().map(|c| 1e3 * c)).collect(),
        });
    }
    PanelFigure {
        title: title.into(),
        x_label: "frequency (Hz)".into(),
        log_x: true,
        panels: vec![top, bottom],
        size: (1000, 900),
    }
}

/// The range of the valid values, None when there is none.
/// A logarithmic axis over `[lo, hi]` with tick labels at 1, 2, 5 × 10ᵏ (every 10ᵏ above three
/// decades, every digit below one) and light grid lines at the other digits: plotters' own log
/// axis labels only powers of ten, so an axis within one decade (the S/N of an exposure) had
/// no label at all.
fn log_axis(lo: f64, hi: f64) -> WithKeyPoints<LogCoord<f64>> {
    let (key, light) = log_ticks(lo, hi);
    (lo..hi)
        .log_scale()
        .with_key_points(key)
        .with_light_points(light)
}

/// Tick values (labelled, light) of [`log_axis`].
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let decades = (hi / lo).log10();
    let labelled: &[f64] = if decades > 3.0 {
        &[1.0]
    } else if decades > 1.0 {
        &[1.0, 2.0, 5.0]
    } else {
        &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    };
    let (mut key, mut light) = (vec![], vec![]);
    let (k0, k1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    // d·10ᵏ as the nearest double of the decimal (0.3, not 3 × 0.1 = 0.30000000000000004), so
    // that labels print as written.
    let scaled = |d: f64, k: i32| {
        if k >= 0 {
            d * 10f64.powi(k)
        } else {
            d / 10f64.powi(-k)
        }
    };
    for k in k0..=k1 {
        for d in 1..10 {
            let v = scaled(d as f64, k);
            if v < lo || v > hi {
                continue;
            }
            if labelled.contains(&(d as f64)) {
                key.push(v);
            } else if decades <= 6.0 {
                light.push(v);
            }
        }
    }
    if key.len() < 2 {
        // Narrower than from one digit to the next: five points, two significant digits, the
        // repeats dropped.
        key = (0..5)
            .map(|i| {
                let v = lo * (hi / lo).powf(i as f64 / 4.0);
                let k = v.log10().floor() as i32 - 1;
                scaled((v / scaled(1.0, k)).round(), k)
            })
            .filter(|v| (lo..=hi).contains(v))
            .collect();
        key.dedup();
        light.clear();
    }
    (key, light)
}

fn finite_range(values: impl Iterator<Item = f64>, log: bool) -> Option<(f64, f64)> {
    let v: Vec<f64> = values
        .filter(|v| v.is_finite() && (!log || *v > 0.0))
        .collect();
    if v.is_empty() {
        None
    } else {
        Some(range(v.into_iter(), log))
    }
}

/// Draws with `draw` into an RGB buffer, encodes it as a PNG into a temporary file next to
/// `path`, then renames it; the temporary file is removed on failure.
///
/// The PNG is encoded here rather than by plotters' image encoder, with one filter for every
/// row (Paeth) instead of trying the five filters on each, and fast deflate: 40 % fewer
/// instructions for the figures of a replay (callgrind), files of the same size. (Zlib's
/// default deflate halves the files for ten times the work.)
fn write_png_atomic(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<(), String>,
) -> Result<(), PlotError> {
    register();
    let err = |m: String| PlotError {
        file: path.display().to_string(),
        message: m,
    };
    if size.0 < 100 || size.1 < 100 {
        return Err(err(format!(
            "size {}×{} too small (at least 100×100 pixels)",
            size.0, size.1
        )));
    }
    let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| e.to_string())
            .and_then(|_| draw(&root))
            .and_then(|_| root.present().map_err(|e| e.to_string()))
            .map_err(err)?;
    }
    let target = crate::io::atomic::AtomicFile::new(path, true).map_err(|e| err(e.message))?;
    encode_png(target.tmp(), size, &rgb).map_err(err)?;
    target.commit().map_err(|e| err(e.message))
}

/// An 8-bit RGB image as a PNG file.
fn encode_png(file: &Path, size: (u32, u32), rgb: &[u8]) -> Result<(), String> {
    let out = std::fs::File::create(file).map_err(|e| e.to_string())?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(out), size.0, size.1);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    enc.set_filter(png::FilterType::Paeth);
    enc.set_adaptive_filter(png::AdaptiveFilterType::NonAdaptive);
    let mut w = enc.write_header().map_err(|e| e.to_string())?;
    w.write_image_data(rgb).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())
}

/// The runs of drawable points of a series (under the axes' log settings) between points that
/// cannot be drawn (NaN: no data there).
fn runs(points: &[(f64, f64)], log_x: bool, log_y: bool) -> Vec<Vec<(f64, f64)>> {
    let ok = |&(x, y): &(f64, f64)| {
        x.is_finite() && y.is_finite() && (!log_x || x > 0.0) && (!log_y || y > 0.0)
    };
    let mut out: Vec<Vec<(f64, f64)>> = vec![];
    let mut cur = vec![];
    for p in points {
        if ok(p) {
            cur.push(*p);
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// The drawable points of a series under the axes' log settings.
fn drawable(points: &[(f64, f64)], log_x: bool, log_y: bool) -> Vec<(f64, f64)> {
    points
        .iter()
        .copied()
        .filter(|(x, y)| {
            x.is_finite() && y.is_finite() && (!log_x || *x > 0.0) && (!log_y || *y > 0.0)
        })
        .collect()
}

impl PanelFigure {
    /// A figure without panels, default size 1000 × 900, linear x.
    pub fn new(title: &str, x_label: &str) -> PanelFigure {
        PanelFigure {
            title: title.into(),
            x_label: x_label.into(),
            log_x: false,
            panels: vec![],
            size: (1000, 900),
        }
    }

    /// Draws into a PNG at `path` (atomically).
    ///
    /// # Errors
    /// [`PlotError`] for no panel, a panel without any finite (and, on log axes, positive) point,
    /// a size below 100 × 100, or a drawing/writing failure.
    pub fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        let err = |m: String| PlotError {
            file: path.display().to_string(),
            message: m,
        };
        if self.panels.is_empty() {
            return Err(err("figure has no panel".into()));
        }
        // Drawable points per panel and series, the shared x range, each panel's y range.
        let mut pts: Vec<Vec<Vec<(f64, f64)>>> = Vec::with_capacity(self.panels.len());
        for (k, p) in self.panels.iter().enumerate() {
            let v: Vec<Vec<(f64, f64)>> = p
                .series
                .iter()
                .map(|s| drawable(&s.points, self.log_x, p.log_y))
                .collect();
            if v.iter().all(|s| s.is_empty()) {
                return Err(err(format!(
                    "panel {k} ({}) has no finite{} point",
                    p.y_label,
                    if p.log_y || self.log_x {
                        " positive"
                    } else {
                        ""
                    }
                )));
            }
            pts.push(v);
        }
        let (x0, x1) = finite_range(pts.iter().flatten().flatten().map(|p| p.0), self.log_x)
            .ok_or_else(|| err("no finite x value".into()))?;
        let columns = self.size.0 as usize;
        // Each series as its runs between missing points (a POL without OPDC rows, a residual
        // while untracked), decimated: a line across a gap would draw data that do not exist.
        let pts: Vec<Vec<Runs>> = self
            .panels
            .iter()
            .map(|panel| {
                panel
                    .series
                    .iter()
                    .map(|s| {
                        runs(&s.points, self.log_x, panel.log_y)
                            .iter()
                            .map(|r| decimate_min_max(r, x0, x1, self.log_x, columns))
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let mut y_ranges = Vec::with_capacity(self.panels.len());
        for (p, v) in self.panels.iter().zip(&pts) {
            let ys = v
                .iter()
                .flatten()
                .flatten()
                .map(|q| q.1)
                .chain(p.h_lines.iter().map(|h| h.0));
            y_ranges.push(finite_range(ys, p.log_y).unwrap_or((1.0, 10.0)));
        }
        let n = self.panels.len();
        write_png_atomic(path, self.size, |root| {
            let root = root
                .titled(&self.title, ("sans-serif", 22))
                .map_err(|e| e.to_string())?;
            let areas = root.split_evenly((n, 1));
            for (k, ((panel, area), v)) in self.panels.iter().zip(&areas).zip(&pts).enumerate() {
                let last = k + 1 == n;
                let (y0, y1) = y_ranges[k];
                // The legend in a column of its own right of the data, never over them.
                let (w, _) = area.dim_in_pixel();
                let (area, legend_area) = area.split_horizontally(w as i32 - LEGEND_WIDTH);
                let mut builder = ChartBuilder::on(&area);
                builder
                    .margin(8)
                    .x_label_area_size(if last { 45 } else { 25 })
                    .y_label_area_size(80);
                // Integer values (a state code) get integer ticks only.
                let integers = integer_ticks(v.iter().flatten().flatten().map(|q| q.1));
                macro_rules! draw {
                    ($chart:expr) => {
                        draw!($chart, 10)
                    };
                    ($chart:expr, $y_labels:expr) => {{
                        let mut chart = $chart.map_err(|e| e.to_string())?;
                        let fx = |v: &f64| axis_label(*v, self.log_x, x0, x1);
                        let fy = |v: &f64| axis_label(*v, panel.log_y, y0, y1);
                        let mut mesh = chart.configure_mesh();
                        mesh.y_desc(&panel.y_label)
                            .y_labels($y_labels)
                            .label_style(("sans-serif", 13))
                            .x_label_formatter(&fx)
                            .y_label_formatter(&fy);
                        if last {
                            mesh.x_desc(&self.x_label);
                        }
                        mesh.draw().map_err(|e| e.to_string())?;
                        for (j, series) in v.iter().enumerate() {
                            let c = COLOURS[j % COLOURS.len()];
                            for p in series {
                                chart
                                    .draw_series(LineSeries::new(
                                        p.iter().copied(),
                                        c.stroke_width(1),
                                    ))
                                    .map_err(|e| e.to_string())?;
                            }
                        }
                        for (hv, _) in &panel.h_lines {
                            let hv = *hv;
                            if !(hv.is_finite() && (!panel.log_y || hv > 0.0)) {
                                continue;
                            }
                            chart
                                .draw_series(LineSeries::new(
                                    vec![(x0, hv), (x1, hv)],
                                    BLACK.mix(0.5),
                                ))
                                .map_err(|e| e.to_string())?;
                        }
                    }};
                }
                match (self.log_x, panel.log_y, integers) {
                    (false, false, Some(key)) => {
                        // Unit steps: as many labels as integers, a quarter unit of margin.
                        let (a, b) = (key[0] - 0.25, key[key.len() - 1] + 0.25);
                        draw!(builder.build_cartesian_2d(x0..x1, a..b), key.len())
                    }
                    (false, false, None) => draw!(builder.build_cartesian_2d(x0..x1, y0..y1)),
                    (true, false, _) => {
                        draw!(builder.build_cartesian_2d(log_axis(x0, x1), y0..y1))
                    }
                    (false, true, _) => {
                        draw!(builder.build_cartesian_2d(x0..x1, log_axis(y0, y1)))
                    }
                    (true, true, _) => {
                        draw!(builder.build_cartesian_2d(log_axis(x0, x1), log_axis(y0, y1)))
                    }
                }
                let mut entries: Vec<LegendEntry> = panel
                    .series
                    .iter()
                    .enumerate()
                    .map(|(j, s)| LegendEntry::line(&s.label, COLOURS[j % COLOURS.len()]))
                    .collect();
                entries.extend(panel.h_lines.iter().map(|(_, l)| LegendEntry {
                    label: l.clone(),
                    colour: RGBColor(128, 128, 128),
                    dashed: false,
                }));
                draw_legend(&legend_area, &entries, 8)?;
            }
            Ok(())
        })
    }
}

/// A series as its runs of drawable points.
type Runs = Vec<Vec<(f64, f64)>>;

/// Pixels right of each panel of a [`PanelFigure`] for its legend.
const LEGEND_WIDTH: i32 = 150;

/// Integer tick positions for values that are all integers over at most 10 units (a state
/// code), None otherwise (plotters' own ticks, which would label 0.5 steps of a state).
fn integer_ticks(values: impl Iterator<Item = f64>) -> Option<Vec<f64>> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        if v.fract() != 0.0 {
            return None;
        }
        lo = lo.min(v);
        hi = hi.max(v);
    }
    (lo.is_finite() && hi - lo <= 10.0).then(|| {
        let (lo, hi) = (lo as i64, hi as i64);
        (lo..=hi.max(lo + 1)).map(|k| k as f64).collect()
    })
}

/// One entry of a legend drawn outside the data.
#[derive(Debug, Clone)]
pub struct LegendEntry {
    /// Text.
    pub label: String,
    /// Colour of the line.
    pub colour: RGBColor,
    /// Dashed (a reference line) or solid (data).
    pub dashed: bool,
}

impl LegendEntry {
    fn line(label: &str, colour: RGBColor) -> LegendEntry {
        LegendEntry {
            label: label.into(),
            colour,
            dashed: false,
        }
    }
}

/// Draws `entries` one under the other from the top left of `area` (which holds no data).
fn draw_legend(
    area: &DrawingArea<BitMapBackend, Shift>,
    entries: &[LegendEntry],
    top: i32,
) -> Result<(), String> {
    for (i, e) in entries.iter().enumerate() {
        let y = top + 8 + 18 * i as i32;
        legend_mark(area, (4, y), e)?;
        area.draw(&Text::new(
            e.label.clone(),
            (34, y - 7),
            ("sans-serif", 13).into_font(),
        ))
        .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// The line of a legend entry, 24 pixels long from `at`.
fn legend_mark(
    area: &DrawingArea<BitMapBackend, Shift>,
    at: (i32, i32),
    e: &LegendEntry,
) -> Result<(), String> {
    let (x, y) = at;
    let style = e.colour.stroke_width(2);
    let segments: Vec<(i32, i32)> = if e.dashed {
        vec![(0, 6), (9, 15), (18, 24)]
    } else {
        vec![(0, 24)]
    };
    for (a, b) in segments {
        area.draw(&PathElement::new(vec![(x + a, y), (x + b, y)], style))
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// One curve of a [`GridFigure`] panel, with its style.
#[derive(Debug, Clone)]
pub struct Curve {
    /// Legend text (the figure's legend lists each label once).
    pub label: String,
    /// Points (x, y); non-finite (and, on log axes, non-positive) points are skipped.
    pub points: Vec<(f64, f64)>,
    /// Colour.
    pub colour: RGBColor,
    /// Dashed: a reference (f⁻², a noise floor), not data.
    pub dashed: bool,
    /// A reference does not widen the axes: it is drawn where it falls within the data's range.
    pub reference: bool,
}

/// One panel of a [`GridFigure`].
#[derive(Debug, Clone)]
pub struct GridPanel {
    /// Title above the panel (e.g. the baseline).
    pub title: String,
    /// Curves.
    pub curves: Vec<Curve>,
}

/// Panels in a grid of rows × columns that share their axes' kind and labels, with one legend
/// for the figure in a strip under the title, outside every panel's data: the PSDs of the six
/// baselines, one panel each (a single panel of twelve curves cannot be read).
#[derive(Debug, Clone)]
pub struct GridFigure {
    /// Title.
    pub title: String,
    /// Label of the x axes (with units).
    pub x_label: String,
    /// Label of the y axes (with units).
    pub y_label: String,
    /// Logarithmic x axes.
    pub log_x: bool,
    /// Logarithmic y axes.
    pub log_y: bool,
    /// The x range of every panel (e.g. from 1/segment to the Nyquist frequency); None: the
    /// data's.
    pub x_range: Option<(f64, f64)>,
    /// Columns of the grid (rows follow from the panel count).
    pub columns: usize,
    /// Panels, row by row.
    pub panels: Vec<GridPanel>,
    /// Size in pixels.
    pub size: (u32, u32),
}

impl GridFigure {
    /// (rows, columns) of the grid.
    pub fn grid(&self) -> (usize, usize) {
        let c = self.columns.max(1);
        (self.panels.len().div_ceil(c), c)
    }

    /// The figure's legend: each label once, in the order of first appearance.
    pub fn legend(&self) -> Vec<LegendEntry> {
        let mut out: Vec<LegendEntry> = vec![];
        for c in self.panels.iter().flat_map(|p| &p.curves) {
            if !out.iter().any(|e| e.label == c.label) {
                out.push(LegendEntry {
                    label: c.label.clone(),
                    colour: c.colour,
                    dashed: c.dashed,
                });
            }
        }
        out
    }

    /// Draws into a PNG at `path` (atomically).
    ///
    /// # Errors
    /// [`PlotError`] for no panel, a panel without a drawable data point, a size below
    /// 100 × 100, or a drawing/writing failure.
    pub fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        let err = |m: String| PlotError {
            file: path.display().to_string(),
            message: m,
        };
        if self.panels.is_empty() {
            return Err(err("figure has no panel".into()));
        }
        let mut ranges = vec![];
        for (k, p) in self.panels.iter().enumerate() {
            let data: Vec<(f64, f64)> = p
                .curves
                .iter()
                .filter(|c| !c.reference)
                .flat_map(|c| drawable(&c.points, self.log_x, self.log_y))
                .filter(|q| self.x_range.is_none_or(|(a, b)| q.0 >= a && q.0 <= b))
                .collect();
            if data.is_empty() {
                return Err(err(format!("panel {k} ({}) has no point to draw", p.title)));
            }
            let x = match self.x_range {
                Some(r) => r,
                None => finite_range(data.iter().map(|q| q.0), self.log_x)
                    .ok_or_else(|| err("no finite x value".into()))?,
            };
            let y = finite_range(data.iter().map(|q| q.1), self.log_y)
                .ok_or_else(|| err("no finite y value".into()))?;
            ranges.push((x, y));
        }
        let (rows, cols) = self.grid();
        let legend = self.legend();
        write_png_atomic(path, self.size, |root| {
            let root = root
                .titled(&self.title, ("sans-serif", 22))
                .map_err(|e| e.to_string())?;
            // The legend's strip: entries side by side, wrapped in rows of four.
            let per_row = 4;
            let strip = 10 + 20 * legend.len().div_ceil(per_row) as i32;
            let (legend_area, grid) = root.split_vertically(strip);
            let (w, _) = legend_area.dim_in_pixel();
            let col_w = (w as i32 - 20) / per_row as i32;
            for (i, e) in legend.iter().enumerate() {
                let x = 20 + col_w * (i % per_row) as i32;
                let y = 10 + 20 * (i / per_row) as i32;
                legend_mark(&legend_area, (x, y), e)?;
                legend_area
                    .draw(&Text::new(
                        e.label.clone(),
                        (x + 30, y - 7),
                        ("sans-serif", 14).into_font(),
                    ))
                    .map_err(|e| e.to_string())?;
            }
            let areas = grid.split_evenly((rows, cols));
            for ((panel, area), &((x0, x1), (y0, y1))) in
                self.panels.iter().zip(&areas).zip(&ranges)
            {
                let mut builder = ChartBuilder::on(area);
                builder
                    .caption(&panel.title, ("sans-serif", 16))
                    .margin(10)
                    .x_label_area_size(40)
                    .y_label_area_size(70);
                macro_rules! draw {
                    ($chart:expr) => {{
                        let mut chart = $chart.map_err(|e| e.to_string())?;
                        let fx = |v: &f64| axis_label(*v, self.log_x, x0, x1);
                        let fy = |v: &f64| axis_label(*v, self.log_y, y0, y1);
                        chart
                            .configure_mesh()
                            .x_desc(&self.x_label)
                            .y_desc(&self.y_label)
                            .label_style(("sans-serif", 12))
                            .x_label_formatter(&fx)
                            .y_label_formatter(&fy)
                            .draw()
                            .map_err(|e| e.to_string())?;
                        for c in &panel.curves {
                            let inside = |q: &(f64, f64)| {
                                q.0 >= x0 && q.0 <= x1 && (!c.reference || (q.1 >= y0 && q.1 <= y1))
                            };
                            let pts: Vec<(f64, f64)> = drawable(&c.points, self.log_x, self.log_y)
                                .into_iter()
                                .filter(inside)
                                .collect();
                            // One pixel wide: plotters joins thicker lines with unlimited
                            // miters, which draw a noisy spectrum's sharp dips as spikes far
                            // beyond the data (and out of the panel).
                            let style = c.colour.stroke_width(1);
                            if c.dashed {
                                chart
                                    .draw_series(DashedLineSeries::new(pts, 6, 4, style))
                                    .map_err(|e| e.to_string())?;
                            } else {
                                chart
                                    .draw_series(LineSeries::new(pts, style))
                                    .map_err(|e| e.to_string())?;
                            }
                        }
                    }};
                }
                match (self.log_x, self.log_y) {
                    (false, false) => draw!(builder.build_cartesian_2d(x0..x1, y0..y1)),
                    (true, false) => draw!(builder.build_cartesian_2d(log_axis(x0, x1), y0..y1)),
                    (false, true) => draw!(builder.build_cartesian_2d(x0..x1, log_axis(y0, y1))),
                    (true, true) => {
                        draw!(builder.build_cartesian_2d(log_axis(x0, x1), log_axis(y0, y1)))
                    }
                }
            }
            Ok(())
        })
    }
}

impl ScatterChart {
    fn curve_colour(&self, k: usize) -> RGBAColor {
        match self.curve_style.get(k).copied().flatten() {
            Some((g, light)) => COLOURS[g % COLOURS.len()].mix(if light { 0.45 } else { 1.0 }),
            None if k.is_multiple_of(2) => BLACK.mix(0.8),
            None => BLACK.mix(0.4),
        }
    }

    fn curve_legend_colour(&self, k: usize) -> RGBColor {
        let blend = |c: RGBColor, a: f64| {
            let m = |x: u8| (f64::from(x) * a + 255.0 * (1.0 - a)).round() as u8;
            RGBColor(m(c.0), m(c.1), m(c.2))
        };
        match self.curve_style.get(k).copied().flatten() {
            Some((g, light)) => blend(COLOURS[g % COLOURS.len()], if light { 0.45 } else { 1.0 }),
            None if k.is_multiple_of(2) => RGBColor(51, 51, 51),
            None => RGBColor(153, 153, 153),
        }
    }

    /// A log-log chart without points, default size 900 × 700.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> ScatterChart {
        ScatterChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            log_x: true,
            log_y: true,
            groups: vec![],
            curves: vec![],
            curve_style: vec![],
            size: (900, 700),
        }
    }

    /// Draws into a PNG at `path` (atomically). The axes' ranges cover the points and the
    /// reference curves.
    ///
    /// # Errors
    /// [`PlotError`] when no group has a finite (and, on log axes, positive) point, for a size
    /// below 100 × 100, or a drawing/writing failure.
    pub fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        let err = |m: String| PlotError {
            file: path.display().to_string(),
            message: m,
        };
        let groups: Vec<Vec<(f64, f64)>> = self
            .groups
            .iter()
            .map(|g| drawable(&g.points, self.log_x, self.log_y))
            .collect();
        if groups.iter().all(|g| g.is_empty()) {
            return Err(err("scatter chart has no finite point to draw".into()));
        }
        let curves: Vec<Vec<(f64, f64)>> = self
            .curves
            .iter()
            .map(|g| drawable(&g.points, self.log_x, self.log_y))
            .collect();
        let all = || groups.iter().chain(&curves).flatten();
        let (x0, x1) = finite_range(all().map(|p| p.0), self.log_x)
            .ok_or_else(|| err("no finite x value".into()))?;
        let (y0, y1) = finite_range(all().map(|p| p.1), self.log_y)
            .ok_or_else(|| err("no finite y value".into()))?;
        write_png_atomic(path, self.size, |root| {
            // The legend in a column right of the data: the points of an exposure cluster
            // where a legend in a corner would hide them.
            let (w, _) = root.dim_in_pixel();
            let (area, legend_area) = root.split_horizontally(w as i32 - 230);
            let mut builder = ChartBuilder::on(&area);
            builder
                .caption(&self.title, ("sans-serif", 22))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(80);
            macro_rules! draw {
                ($chart:expr) => {{
                    let mut chart = $chart.map_err(|e| e.to_string())?;
                    let fx = |v: &f64| axis_label(*v, self.log_x, x0, x1);
                    let fy = |v: &f64| axis_label(*v, self.log_y, y0, y1);
                    chart
                        .configure_mesh()
                        .x_desc(&self.x_label)
                        .y_desc(&self.y_label)
                        .label_style(("sans-serif", 14))
                        .x_label_formatter(&fx)
                        .y_label_formatter(&fy)
                        .draw()
                        .map_err(|e| e.to_string())?;
                    for (k, (g, p)) in self.groups.iter().zip(&groups).enumerate() {
                        let c = COLOURS[k % COLOURS.len()];
                        chart
                            .draw_series(p.iter().map(|&q| Circle::new(q, 3, c.filled())))
                            .map_err(|e| e.to_string())?
                            .label(g.label.clone())
                            .legend(move |(x, y)| Circle::new((x + 10, y), 3, c.filled()));
                    }
                    for (k, (g, p)) in self.curves.iter().zip(&curves).enumerate() {
                        let c = self.curve_colour(k);
                        chart
                            .draw_series(LineSeries::new(p.iter().copied(), c.stroke_width(2)))
                            .map_err(|e| e.to_string())?
                            .label(g.label.clone())
                            .legend(move |(x, y)| {
                                PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                            });
                    }
                }};
            }
            match (self.log_x, self.log_y) {
                (false, false) => draw!(builder.build_cartesian_2d(x0..x1, y0..y1)),
                (true, false) => draw!(builder.build_cartesian_2d(log_axis(x0, x1), y0..y1)),
                (false, true) => draw!(builder.build_cartesian_2d(x0..x1, log_axis(y0, y1))),
                (true, true) => {
                    draw!(builder.build_cartesian_2d(log_axis(x0, x1), log_axis(y0, y1)))
                }
            }
            let mut entries: Vec<LegendEntry> = self
                .groups
                .iter()
                .enumerate()
                .map(|(k, g)| LegendEntry::line(&g.label, COLOURS[k % COLOURS.len()]))
                .collect();
            entries.extend(self.curves.iter().enumerate().map(|(k, g)| LegendEntry {
                label: g.label.clone(),
                colour: self.curve_legend_colour(k),
                dashed: false,
            }));
            draw_legend(&legend_area, &entries, 50)?;
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_of_the_expected_size() {
        let dir = std::env::temp_dir().join(format!("gft-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.png");
        let mut c = LineChart::new("test", "f (Hz)", "PSD (µm²/Hz)");
        c.log_x = true;
        c.log_y = true;
        c.series.push(Series {
            label: "f⁻²".into(),
            points: (1..100).map(|k| (k as f64, 1.0 / (k * k) as f64)).collect(),
        });
        c.h_lines.push((0.01, "level".into()));
        c.write_png(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // IHDR width and height (big-endian at bytes 16..24).
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert_eq!((w, h), (900, 600));
        assert!(bytes.len() > 10_000, "an empty plot");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The encoder's file decodes to the RGB pixels it was given (every filter type and row
    /// boundary exercised by a noisy image), and a file that cannot be created is an error.
    #[test]
    fn encoded_png_decodes_to_the_pixels() {
        let dir = tmp_dir("encode");
        let size = (123u32, 45u32);
        let rgb: Vec<u8> = (0..size.0 * size.1 * 3)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        let path = dir.join("x.png");
        encode_png(&path, size, &rgb).unwrap();
        let decoder = png::Decoder::new(std::fs::File::open(&path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0u8; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), size);
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&buf[..info.buffer_size()], &rgb[..]);
        assert!(encode_png(&dir.join("no/such/dir.png"), size, &rgb).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Log-axis ticks: every digit within a decade, 1-2-5 up to three decades, powers of ten
    /// beyond (without light lines past six), and up to five rounded points inside a range
    /// narrower than one digit step.
    #[test]
    fn log_ticks_label_every_range() {
        let (key, light) = log_ticks(14.0, 60.0);
        assert_eq!(key, vec![20.0, 30.0, 40.0, 50.0, 60.0]);
        assert!(light.is_empty());
        let (key, light) = log_ticks(0.3, 200.0);
        assert_eq!(
            key,
            vec![0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0]
        );
        assert!(light.contains(&3.0) && light.contains(&0.3) && !light.contains(&2.0));
        let (key, light) = log_ticks(1e-9, 30.0);
        assert_eq!(key.len(), 11);
        assert!(key
            .iter()
            .all(|v| (v.log10() - v.log10().round()).abs() < 1e-12));
        assert!(light.is_empty());
        let (key, _) = log_ticks(14.0, 16.0);
        assert_eq!(key, vec![14.0, 15.0, 16.0]);
        assert!(key.iter().all(|v| (14.0..=16.0).contains(v)), "{key:?}");
        let (key, _) = log_ticks(0.31, 0.34);
        assert_eq!(format!("{key:?}"), "[0.31, 0.32, 0.33, 0.34]");
    }

    fn png_size(path: &Path) -> (u32, u32) {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        (w, h)
    }

    fn tmp_dir(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("gft-plot-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Fig. "fig:PSDgc", Fig. "fig:loss" (4 panels × 6 series × 272 700 DITs, decimated) and Fig.
    /// "fig:OPDrms_snr": PNGs of the requested sizes, no temporary file left.
    #[test]
    fn replay_figures_are_pngs_of_the_requested_size() {
        let dir = tmp_dir("replay");
        let f: Vec<f64> = (0..=2048).map(|k| k as f64 * 909.0 / 4096.0).collect();
        let pol = Psd {
            frequency_hz: f.clone(),
            density: f.iter().map(|&v| 1.0 / (v * v + 0.01)).collect(),
        };
        let res = Psd {
            frequency_hz: f.clone(),
            density: f
                .iter()
                .zip(&pol.density)
                .map(|(&v, p)| p * v * v / (v * v + 169.0))
                .collect(),
        };
        let mut fig = psd_figure(
            "PSD",
            &[
                ("12 POL".to_string(), &pol),
                ("12 residual".to_string(), &res),
            ],
        );
        fig.size = (800, 700);
        let p = dir.join("psd.png");
        fig.write_png(&p).unwrap();
        assert_eq!(png_size(&p), (800, 700));

        let n = 272_700;
        let t: Vec<f64> = (0..n).map(|k| k as f64 / 909.0).collect();
        let mut ts = PanelFigure::new("time series", "time (s)");
        for (name, scale) in [
            ("PD (rad)", 1.0),
            ("GD (rad)", 2.0),
            ("S/N", 10.0),
            ("flux", 1e3),
        ] {
            let mut panel = Panel::new(name, false);
            for b in 0..6 {
                let pts = t
                    .iter()
                    .enumerate()
                    .map(|(k, &x)| (x, scale * ((k as f64 * 0.001 * (b + 1) as f64).sin())))
                    .collect();
                panel = panel.with_series(&format!("{}", b + 1), pts);
            }
            ts.panels.push(panel);
        }
        ts.size = (1200, 1000);
        let p = dir.join("ts.png");
        let t0 = std::time::Instant::now();
        ts.write_png(&p).unwrap();
        eprintln!(
            "time series of 4 × 6 × {n} points drawn in {:?}",
            t0.elapsed()
        );
        assert_eq!(png_size(&p), (1200, 1000));

        let mut sc = ScatterChart::new("OPD residual vs S/N", "S/N", "OPD residual (nm)");
        for b in 0..6 {
            sc.groups.push(Series {
                label: format!("{}", b + 1),
                points: (1..20)
                    .map(|k| (k as f64, 80.0 + 350.0 / k as f64 + b as f64))
                    .chain([(f64::NAN, 1.0), (-1.0, 5.0)])
                    .collect(),
            });
        }
        sc.curves.push(snr_noise_curve(2.2, 1.0, 30.0));
        sc.size = (640, 480);
        let p = dir.join("snr.png");
        sc.write_png(&p).unwrap();
        assert_eq!(png_size(&p), (640, 480));
        let left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains("partial"))
            .collect();
        assert!(left.is_empty(), "temporary files left");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Empty data, no finite point, no positive point on a log axis, a zero size: errors, no file.
    #[test]
    fn empty_or_non_finite_data_is_an_error() {
        let dir = tmp_dir("empty");
        let p = dir.join("x.png");
        assert!(PanelFigure::new("t", "x").write_png(&p).is_err());
        let mut fig = PanelFigure::new("t", "x");
        fig.panels.push(
            Panel::new("y", false).with_series("nan", vec![(f64::NAN, 1.0), (1.0, f64::INFINITY)]),
        );
        let e = fig.write_png(&p).unwrap_err();
        assert!(e.message.contains("panel 0"), "{e}");
        let mut fig = PanelFigure::new("t", "x");
        fig.panels
            .push(Panel::new("y", true).with_series("neg", vec![(0.0, -1.0), (1.0, 0.0)]));
        assert!(fig.write_png(&p).is_err());
        let mut fig = PanelFigure::new("t", "x");
        fig.panels.push(Panel::new("y", false));
        assert!(fig.write_png(&p).is_err(), "a panel without series");
        assert!(ScatterChart::new("t", "x", "y").write_png(&p).is_err());
        let mut sc = ScatterChart::new("t", "x", "y");
        sc.groups.push(Series {
            label: "neg".into(),
            points: vec![(-1.0, 2.0), (3.0, 0.0)],
        });
        assert!(sc.write_png(&p).is_err(), "no positive point on log axes");
        sc.groups[0].points.push((1.0, 1.0));
        sc.size = (0, 0);
        assert!(sc.write_png(&p).is_err());
        assert!(!p.exists());
        assert!(snr_noise_curve(2.2, 0.0, 10.0).points.is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Tick labels: integers without a decimal point, decimals as written, tiny sums of steps
    /// as zero on a linear axis.
    #[test]
    fn tick_labels_read_as_written() {
        assert_eq!(tick_label(20000.0), "20000");
        assert_eq!(tick_label(0.5), "0.5");
        assert_eq!(tick_label(-3.0), "-3");
        assert_eq!(tick_label(0.1 + 0.2), "0.3");
        assert_eq!(tick_label(-0.0), "0");
        assert_eq!(tick_label(1e-5), "1e-5");
        assert_eq!(tick_label(2e7), "2e7");
        assert_eq!(axis_label(2.0816681711721685e-16, false, -0.6, 0.6), "0");
        assert_eq!(axis_label(0.2 + 0.1, false, -0.6, 0.6), "0.3");
        assert_eq!(axis_label(1e-9, true, 1e-10, 1.0), "1e-9");
        assert_eq!(
            integer_ticks([1.0, 2.0, 2.0].into_iter()),
            Some(vec![1.0, 2.0])
        );
        assert_eq!(integer_ticks([0.0, 0.5].into_iter()), None);
    }

    /// The baselines' colours are all distinct (a palette that repeats drew two baselines
    /// alike), and a series is drawn as its runs between missing points.
    #[test]
    fn colours_are_distinct_and_gaps_are_not_bridged() {
        for i in 0..COLOURS.len() {
            for j in 0..i {
                assert_ne!(COLOURS[i], COLOURS[j], "colours {i} and {j}");
            }
        }
        let r = runs(
            &[
                (0.0, 1.0),
                (1.0, f64::NAN),
                (2.0, 3.0),
                (3.0, 4.0),
                (4.0, f64::NAN),
            ],
            false,
            false,
        );
        assert_eq!(r, vec![vec![(0.0, 1.0)], vec![(2.0, 3.0), (3.0, 4.0)]]);
    }

    /// A grid of six panels is 3 × 2, its legend lists each label once, and its PNG has the
    /// requested size; a panel without data is an error.
    #[test]
    fn grid_figure_layout_and_size() {
        let dir = tmp_dir("grid");
        let curve = |label: &str, c: RGBColor, reference: bool| Curve {
            label: label.into(),
            points: (1..200).map(|k| (k as f64, 1.0 / (k * k) as f64)).collect(),
            colour: c,
            dashed: reference,
            reference,
        };
        let panels: Vec<GridPanel> = (0..6)
            .map(|b| GridPanel {
                title: format!("baseline {b}"),
                curves: vec![
                    curve("POL", COLOURS[0], false),
                    curve("residual", COLOURS[3], false),
                    curve("∝ f⁻²", RGBColor(0, 0, 0), true),
                ],
            })
            .collect();
        let mut fig = GridFigure {
            title: "t".into(),
            x_label: "frequency (Hz)".into(),
            y_label: "PSD (µm²/Hz)".into(),
            log_x: true,
            log_y: true,
            x_range: Some((1.0, 199.0)),
            columns: 2,
            panels,
            size: (900, 1000),
        };
        assert_eq!(fig.grid(), (3, 2));
        let labels: Vec<String> = fig.legend().into_iter().map(|e| e.label).collect();
        assert_eq!(labels, ["POL", "residual", "∝ f⁻²"]);
        let p = dir.join("grid.png");
        fig.write_png(&p).unwrap();
        assert_eq!(png_size(&p), (900, 1000));
        fig.panels.truncate(5);
        assert_eq!(fig.grid(), (3, 2));
        fig.panels[4].curves.retain(|c| c.reference);
        assert!(fig.write_png(&p).is_err(), "a panel with only a reference");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Min/max decimation keeps the extremes of every pixel column (spikes survive) and at most
    /// four points per column, in their original order.
    #[test]
    fn decimation_keeps_spikes() {
        let n = 272_700;
        let mut pts: Vec<(f64, f64)> = (0..n)
            .map(|k| (k as f64, (k as f64 * 0.01).sin()))
            .collect();
        pts[100_000].1 = 50.0;
        pts[200_001].1 = -70.0;
        pts[5].1 = f64::NAN;
        let d = decimate_min_max(&pts, 0.0, (n - 1) as f64, false, 1000);
        assert!(d.len() <= 4 * 1000 && d.len() > 1000, "{}", d.len());
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0), "order kept");
        assert!(d.contains(&(100_000.0, 50.0)) && d.contains(&(200_001.0, -70.0)));
        // Per column, the decimated extremes equal the full series' extremes.
        for c in [0usize, 366, 733, 999] {
            let in_col = |x: f64| ((x / (n - 1) as f64 * 1000.0).floor() as usize).min(999) == c;
            let full: Vec<f64> = pts
                .iter()
                .filter(|p| p.1.is_finite() && in_col(p.0))
                .map(|p| p.1)
                .collect();
            let dec: Vec<f64> = d.iter().filter(|p| in_col(p.0)).map(|p| p.1).collect();
            let mx = |v: &[f64]| v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let mn = |v: &[f64]| v.iter().cloned().fold(f64::INFINITY, f64::min);
            assert_eq!((mx(&full), mn(&full)), (mx(&dec), mn(&dec)), "column {c}");
        }
        // Short series pass through (filtered).
        assert_eq!(decimate_min_max(&pts[..10], 0.0, 9.0, false, 1000).len(), 9);
    }
}
