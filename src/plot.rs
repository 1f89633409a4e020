//! PNG line plots at the edge of the library (DESIGN.md §7 "Plots"): PSDs, Bode curves, time
//! series, sweeps. `plotters` with its bitmap backend and an embedded DejaVu Sans font
//! (`assets/fonts`), so no system font library is needed. Files are written atomically.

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

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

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
        register();
        let err = |m: String| PlotError {
            file: path.display().to_string(),
            message: m,
        };
        // The image encoder picks the format from the extension: the temporary name ends in .png.
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let tmp = path.with_file_name(format!(".{name}.partial.png"));
        {
            let root = BitMapBackend::new(&tmp, self.size).into_drawing_area();
            root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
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
            let mut builder = ChartBuilder::on(&root);
            builder
                .caption(&self.title, ("sans-serif", 24))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(70);
            macro_rules! draw {
                ($chart:expr) => {{
                    let mut chart = $chart.map_err(|e| err(e.to_string()))?;
                    chart
                        .configure_mesh()
                        .x_desc(&self.x_label)
                        .y_desc(&self.y_label)
                        .label_style(("sans-serif", 14))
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
                (true, false) => draw!(builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1)),
                (false, true) => draw!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())),
                (true, true) => {
                    draw!(builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale()))
                }
            }
            root.present().map_err(|e| err(e.to_string()))?;
        }
        std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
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
    }
}
