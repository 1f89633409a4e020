//! The plots of `replay` (DESIGN.md §7 "Plots"): the POL and residual PSDs of each baseline
//! with an f⁻² reference and the measurement-noise floor (Fig. "fig:PSDgc"), time series of the
//! POL, the residual, phase delay, group delay, S/N, flux, the recorded and the re-run core's
//! piezo commands and state (Fig. "fig:loss"), and the residual of each science frame against
//! its S/N with the measurement limit λ/(2π S/N) (Fig. "fig:OPDrms_snr").
//! In the library with the other products, so that a batch draws the same figures as `replay`.

use super::error::{Context, Result};
use crate::analysis::psd::Psd;
use crate::analysis::residuals::ResidualRow;
use crate::geometry::{BASELINE_NAMES, N_BASE, N_TEL};
use crate::plot::{
    snr_noise_curve, Curve, GridFigure, GridPanel, Panel, PanelFigure, ScatterChart, Series,
    COLOURS,
};
use plotters::style::RGBColor;
use std::path::Path;

/// The decimated per-DIT series.
pub struct PlotSeries<'a> {
    /// Time (s).
    pub time_s: &'a [f64],
    /// Pseudo-open-loop OPD (µm; NaN where unavailable).
    pub pol_um: &'a [[f64; N_BASE]],
    /// Residual OPD against the recorded loop's set point (µm; NaN where not tracked).
    pub res_um: &'a [[f64; N_BASE]],
    /// Φ (rad).
    pub phi: &'a [[f64; N_BASE]],
    /// R·Ψ as OPD (µm).
    pub gd_um: &'a [[f64; N_BASE]],
    /// S/N.
    pub snr: &'a [[f64; N_BASE]],
    /// Flux per beam (ADU).
    pub flux: &'a [[f64; N_TEL]],
    /// The recorded piezo command per beam, OPDC `PIEZO_DL_OFFSET` (V; NaN without a row):
    /// what the instrument did.
    pub rec_piezo_v: &'a [[f64; N_TEL]],
    /// The re-run core's piezo command per beam (V): what this replay's core would have sent.
    pub piezo_v: &'a [[f64; N_TEL]],
    /// State code (0 IDLE, 1 SEARCHING, 2 TRACKING).
    pub state: &'a [f64],
}

fn panel<const N: usize>(
    label: &str,
    log_y: bool,
    time: &[f64],
    v: &[[f64; N]],
    names: &[&str],
) -> Panel {
    let mut p = Panel::new(label, log_y);
    for (k, name) in names.iter().enumerate().take(N) {
        p.series.push(Series {
            label: name.to_string(),
            points: time.iter().zip(v).map(|(t, x)| (*t, x[k])).collect(),
        });
    }
    p
}

/// Colour of the POL PSD in every panel of `psd.png`.
pub const POL_COLOUR: RGBColor = COLOURS[0];
/// Colour of the residual PSD in every panel of `psd.png`.
pub const RESIDUAL_COLOUR: RGBColor = COLOURS[3];

/// A density with a drawable point (positive frequency, finite positive density).
fn drawable(p: &Psd) -> bool {
    p.frequency_hz
        .iter()
        .zip(&p.density)
        .any(|(&f, &d)| f > 0.0 && d.is_finite() && d > 0.0)
}

/// The figure of `psd.png`: one panel per baseline (3 rows × 2 columns), each with the POL and
/// residual PSDs (µm²/Hz), an f⁻² reference through the POL PSD below 10 Hz (the residual's
/// where there is no POL PSD), and the measurement-noise floor `2σ²/f_s` with
/// `σ² = (λ0/2π)²⟨Var Φ⟩` (the exposure's `noise_nm` of the residual table): the one-sided PSD
/// of white noise of that variance, which the residual meets at high frequencies when the loop
/// is noise-limited. The x axes run from the lowest Welch frequency (1/segment) to Nyquist.
/// None when no baseline has a drawable spectrum; a baseline whose POL PSD is NaN (faint data,
/// a POL missing in every segment) still gets its residual, and one with neither is left out.
pub fn psd_figure(
    psd_pol: &[Psd],
    psd_res: &[Psd],
    rows: &[ResidualRow],
    rate_hz: f64,
) -> Option<GridFigure> {
    if psd_pol.len() != N_BASE || psd_res.len() != N_BASE {
        return None;
    }
    let mut panels = vec![];
    let mut f_range: Option<(f64, f64)> = None;
    for b in 0..N_BASE {
        let (pol, res) = (&psd_pol[b], &psd_res[b]);
        if !drawable(pol) && !drawable(res) {
            continue;
        }
        let points = |p: &Psd| -> Vec<(f64, f64)> {
            p.frequency_hz
                .iter()
                .copied()
                .zip(p.density.iter().copied())
                .collect()
        };
        let f = &res.frequency_hz;
        let (f_lo, f_hi) = (
            f.iter().copied().find(|&x| x > 0.0).unwrap_or(f64::NAN),
            f.last().copied().unwrap_or(f64::NAN),
        );
        if f_lo.is_finite() && f_hi > f_lo {
            f_range = Some(f_range.map_or((f_lo, f_hi), |(a, c)| (a.min(f_lo), c.max(f_hi))));
        }
        let mut curves = vec![];
        if drawable(pol) {
            curves.push(Curve {
                label: "POL".into(),
                points: points(pol),
                colour: POL_COLOUR,
                dashed: false,
                reference: false,
            });
        }
        if drawable(res) {
            curves.push(Curve {
                label: "residual".into(),
                points: points(res),
                colour: RESIDUAL_COLOUR,
                dashed: false,
                reference: false,
            });
        }
        // f⁻² through the geometric mean of PSD·f² below 10 Hz (the atmosphere's slope
        // is judged against it).
        let anchor = if drawable(pol) { pol } else { res };
        let logs: Vec<f64> = anchor
            .frequency_hz
            .iter()
            .zip(&anchor.density)
            .filter(|(&fr, &d)| fr > 0.0 && fr <= 10.0 && d.is_finite() && d > 0.0)
            .map(|(&fr, &d)| (d * fr * fr).ln())
            .collect();
        if !logs.is_empty() && f_lo.is_finite() && f_hi > f_lo {
            let a = (logs.iter().sum::<f64>() / logs.len() as f64).exp();
            let n = 64;
            curves.push(Curve {
                label: "∝ f⁻²".into(),
                points: (0..n)
                    .map(|k| {
                        let fr = f_lo * (f_hi / f_lo).powf(k as f64 / (n - 1) as f64);
                        (fr, a / (fr * fr))
                    })
                    .collect(),
                colour: RGBColor(0, 0, 0),
                dashed: true,
                reference: true,
            });
        }
        let noise_nm = rows
            .iter()
            .find(|r| r.science_frame.is_none() && r.baseline == BASELINE_NAMES[b])
            .map_or(f64::NAN, |r| r.noise_nm);
        let level = 2.0 * (1e-3 * noise_nm).powi(2) / rate_hz;
        if level.is_finite() && level > 0.0 && f_hi > f_lo {
            curves.push(Curve {
                label: "measurement noise 2σ²/fs".into(),
                points: vec![(f_lo, level), (f_hi, level)],
                colour: RGBColor(120, 120, 120),
                dashed: true,
                reference: false,
            });
        }
        panels.push(GridPanel {
            title: format!("baseline {}", BASELINE_NAMES[b]),
            curves,
        });
    }
    if panels.is_empty() {
        return None;
    }
    Some(GridFigure {
        title: "Pseudo-open-loop and residual OPD PSDs".into(),
        x_label: "frequency (Hz)".into(),
        y_label: "PSD (µm²/Hz)".into(),
        log_x: true,
        log_y: true,
        x_range: f_range,
        columns: 2,
        panels,
        size: (1200, 1300),
    })
}

/// `psd.png` ([`psd_figure`]), when some baseline has a spectrum; returns its file name. Like
/// the other figures, it is skipped rather than drawn empty when there is no data (the summary
/// notes why).
pub fn write_psd(
    dir: &Path,
    psd_pol: &[Psd],
    psd_res: &[Psd],
    rows: &[ResidualRow],
    rate_hz: f64,
) -> Result<Option<String>> {
    match psd_figure(psd_pol, psd_res, rows, rate_hz) {
        Some(fig) => {
            fig.write_png(&dir.join("psd.png")).context("psd.png")?;
            Ok(Some("psd.png".into()))
        }
        None => Ok(None),
    }
}

/// The figure of `timeseries.png`, top to bottom: the POL (µm) and the residual OPD (nm) per
/// baseline, Φ, R·Ψ, S/N, the flux per beam, the recorded piezo commands (OPDC
/// `PIEZO_DL_OFFSET`, what the instrument did) and, in a panel of their own, the re-run
/// core's (which can clip where the recorded loop did not), and the state. None without DITs.
pub fn timeseries_figure(s: &PlotSeries) -> Option<PanelFigure> {
    if s.time_s.is_empty() {
        return None;
    }
    let tel = ["T1", "T2", "T3", "T4"];
    let mut fig = PanelFigure::new("Replay time series", "time (s)");
    fig.size = (1200, 2000);
    let t = s.time_s;
    let res_nm: Vec<[f64; N_BASE]> = s.res_um.iter().map(|r| r.map(|x| 1e3 * x)).collect();
    let candidates = [
        panel("POL OPD (µm)", false, t, s.pol_um, &BASELINE_NAMES),
        panel("residual OPD (nm)", false, t, &res_nm, &BASELINE_NAMES),
        panel("phase delay Φ (rad)", false, t, s.phi, &BASELINE_NAMES),
        panel("group delay R·Ψ (µm)", false, t, s.gd_um, &BASELINE_NAMES),
        panel("S/N per DIT", false, t, s.snr, &BASELINE_NAMES),
        panel("flux (ADU)", false, t, s.flux, &tel),
        panel(
            "recorded PIEZO_DL_OFFSET (V)",
            false,
            t,
            s.rec_piezo_v,
            &["T1 recorded", "T2 recorded", "T3 recorded", "T4 recorded"],
        ),
        panel(
            "re-run core's piezo (V)",
            false,
            t,
            s.piezo_v,
            &["T1 re-run", "T2 re-run", "T3 re-run", "T4 re-run"],
        ),
        Panel::new("state (0 idle, 1 search, 2 track)", false).with_series(
            "state",
            t.iter().copied().zip(s.state.iter().copied()).collect(),
        ),
    ];
    // A panel with nothing to show (no POL without OPDC, no residual when never tracked, no
    // recorded command) is left out rather than drawn empty.
    fig.panels = candidates
        .into_iter()
        .filter(|p| {
            p.series
                .iter()
                .any(|c| c.points.iter().any(|q| q.0.is_finite() && q.1.is_finite()))
        })
        .collect();
    Some(fig)
}

/// `timeseries.png` ([`timeseries_figure`]), when there are DITs.
pub fn write_timeseries(dir: &Path, s: &PlotSeries) -> Result<Option<String>> {
    match timeseries_figure(s) {
        Some(fig) => {
            fig.write_png(&dir.join("timeseries.png"))
                .context("timeseries.png")?;
            Ok(Some("timeseries.png".into()))
        }
        None => Ok(None),
    }
}

/// `residual_vs_snr.png`, when some science frame has a finite residual.
pub fn write_residual_vs_snr(
    dir: &Path,
    rows: &[ResidualRow],
    lambda0_um: f64,
) -> Result<Option<String>> {
    let mut chart = ScatterChart::new(
        "OPD residual per science frame vs S/N",
        "median S/N per DIT",
        "residual OPD RMS (nm)",
    );
    let mut snr_range = (f64::INFINITY, 0.0f64);
    for b in 0..N_BASE {
        let points: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r.science_frame.is_some() && r.baseline == BASELINE_NAMES[b])
            .map(|r| (r.median_snr, r.rms_nm))
            .filter(|(x, y)| x.is_finite() && *x > 0.0 && y.is_finite() && *y > 0.0)
            .collect();
        for p in &points {
            snr_range.0 = snr_range.0.min(p.0);
            snr_range.1 = snr_range.1.max(p.0);
        }
        chart.groups.push(Series {
            label: BASELINE_NAMES[b].into(),
            points,
        });
    }
    if snr_range.1 > 0.0 {
        let lo = snr_range.0 / 1.5;
        let hi = (snr_range.1 * 1.5).max(lo * 2.0);
        chart.curves.push(snr_noise_curve(lambda0_um, lo, hi));
        chart
            .write_png(&dir.join("residual_vs_snr.png"))
            .context("residual_vs_snr.png")?;
        return Ok(Some("residual_vs_snr.png".into()));
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn psd(f: &[f64], d: impl Fn(f64) -> f64) -> Psd {
        Psd {
            frequency_hz: f.to_vec(),
            density: f.iter().map(|&x| d(x)).collect(),
        }
    }

    fn exposure_row(b: usize, noise_nm: f64) -> ResidualRow {
        ResidualRow {
            scope: "exposure".into(),
            science_frame: None,
            t_start_s: 0.0,
            t_end_s: 1.0,
            baseline: BASELINE_NAMES[b],
            n_dit: 909,
            n_tracked: 909,
            rms_nm: 100.0,
            rms_nm_noise_subtracted: 90.0,
            noise_nm,
            median_snr: 20.0,
            tracking_ratio: 1.0,
            fringe_jumps: 0,
            dropouts: 0,
            contrast_loss: 0.9,
            pol_rms_nm: 1000.0,
            pol_psd_slope: -2.0,
            pol_psd_amplitude: 1.0,
            cutoff_3db_hz: 20.0,
            pol_order_changes: 0,
            set_point: "STEPS",
        }
    }

    /// Six baselines: a 3 × 2 grid, POL and residual in distinct colours in every panel, the
    /// f⁻² reference and the noise floor 2σ²/fs; the x axes from 1/segment to Nyquist. Faint
    /// data (no POL PSD anywhere) still give the residual's panels; a baseline with neither
    /// spectrum is left out, and none at all is no figure.
    #[test]
    fn psd_figure_has_a_panel_per_baseline() {
        let fs = 909.0;
        let f: Vec<f64> = (0..=512).map(|k| k as f64 * fs / 1024.0).collect();
        let pol: Vec<Psd> = (0..N_BASE).map(|_| psd(&f, |x| 1.0 / (x * x))).collect();
        let res: Vec<Psd> = (0..N_BASE).map(|_| psd(&f, |x| 1e-4 / (1.0 + x))).collect();
        let rows: Vec<ResidualRow> = (0..N_BASE).map(|b| exposure_row(b, 35.0)).collect();
        let fig = psd_figure(&pol, &res, &rows, fs).unwrap();
        assert_eq!(fig.grid(), (3, 2));
        assert_eq!(fig.panels.len(), 6);
        assert_eq!(fig.x_range, Some((fs / 1024.0, fs / 2.0)));
        assert!(fig.log_x && fig.log_y);
        assert_eq!(fig.y_label, "PSD (µm²/Hz)");
        assert_ne!(POL_COLOUR, RESIDUAL_COLOUR);
        for (b, p) in fig.panels.iter().enumerate() {
            assert_eq!(p.title, format!("baseline {}", BASELINE_NAMES[b]));
            let labels: Vec<&str> = p.curves.iter().map(|c| c.label.as_str()).collect();
            assert_eq!(
                labels,
                ["POL", "residual", "∝ f⁻²", "measurement noise 2σ²/fs"]
            );
            let noise = &p.curves[3].points;
            let expected = 2.0 * 0.035f64.powi(2) / fs;
            assert!(noise
                .iter()
                .all(|q| (q.1 - expected).abs() < 1e-15 * expected));
            // The reference has the slope −2.
            let r = &p.curves[2].points;
            let slope = (r[10].1 / r[0].1).ln() / (r[10].0 / r[0].0).ln();
            assert!((slope + 2.0).abs() < 1e-9, "{slope}");
        }
        let nan: Vec<Psd> = (0..N_BASE).map(|_| psd(&f, |_| f64::NAN)).collect();
        let fig = psd_figure(&nan, &res, &rows, fs).unwrap();
        assert_eq!(fig.panels.len(), 6);
        assert!(fig.panels.iter().all(|p| p.curves[0].label == "residual"));
        let mut some = res.clone();
        some[2] = psd(&f, |_| f64::NAN);
        let fig = psd_figure(&nan, &some, &rows, fs).unwrap();
        assert_eq!(fig.panels.len(), 5);
        assert!(!fig.panels.iter().any(|p| p.title == "baseline 14"));
        assert!(psd_figure(&nan, &nan, &rows, fs).is_none());
        assert!(psd_figure(&[], &[], &rows, fs).is_none());
    }

    /// The time series: POL and residual first, the recorded and the re-run core's commands in
    /// panels of their own, labelled; a panel with no data (no OPDC) is left out.
    #[test]
    fn timeseries_tells_recorded_from_re_run_commands() {
        let t = [0.0, 0.001, 0.002];
        let b6 = [[1.0; N_BASE]; 3];
        let t4 = [[0.5; N_TEL]; 3];
        let nan4 = [[f64::NAN; N_TEL]; 3];
        let nan6 = [[f64::NAN; N_BASE]; 3];
        let state = [2.0; 3];
        let series = |rec: &[[f64; N_TEL]], pol: &[[f64; N_BASE]]| {
            timeseries_figure(&PlotSeries {
                time_s: &t,
                pol_um: pol,
                res_um: &b6,
                phi: &b6,
                gd_um: &b6,
                snr: &b6,
                flux: &t4,
                rec_piezo_v: rec,
                piezo_v: &t4,
                state: &state,
            })
            .unwrap()
        };
        let fig = series(&t4, &b6);
        let labels: Vec<&str> = fig.panels.iter().map(|p| p.y_label.as_str()).collect();
        assert_eq!(
            labels,
            [
                "POL OPD (µm)",
                "residual OPD (nm)",
                "phase delay Φ (rad)",
                "group delay R·Ψ (µm)",
                "S/N per DIT",
                "flux (ADU)",
                "recorded PIEZO_DL_OFFSET (V)",
                "re-run core's piezo (V)",
                "state (0 idle, 1 search, 2 track)",
            ]
        );
        assert_eq!(fig.panels[6].series[0].label, "T1 recorded");
        assert_eq!(fig.panels[7].series[0].label, "T1 re-run");
        assert_eq!(fig.panels[1].series[0].points[0].1, 1000.0, "nm");
        let fig = series(&nan4, &nan6);
        assert_eq!(fig.panels.len(), 7);
        assert!(!fig.panels.iter().any(|p| p.y_label.starts_with("recorded")));
        assert!(!fig.panels.iter().any(|p| p.y_label.starts_with("POL")));
    }
}
