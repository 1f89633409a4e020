//! The plots of `replay` (DESIGN.md §7 "Plots"): POL and residual PSDs with their reverse
//! cumulative RMS (Fig. "fig:PSDgc"), time series of phase delay, group delay, S/N, flux,
//! commands and state (Fig. "fig:loss"), and the residual of each science frame against its S/N
//! with the measurement limit λ/(2π S/N) (Fig. "fig:OPDrms_snr").
//! In the library with the other products, so that a batch draws the same figures as `replay`.

use super::error::{Context, Result};
use crate::analysis::psd::Psd;
use crate::analysis::residuals::ResidualRow;
use crate::geometry::{BASELINE_NAMES, N_BASE, N_TEL};
use crate::plot::{psd_figure, snr_noise_curve, Panel, PanelFigure, ScatterChart, Series};
use std::path::Path;

/// The decimated per-DIT series.
pub struct PlotSeries<'a> {
    /// Time (s).
    pub time_s: &'a [f64],
    /// Φ (rad).
    pub phi: &'a [[f64; N_BASE]],
    /// R·Ψ as OPD (µm).
    pub gd_um: &'a [[f64; N_BASE]],
    /// S/N.
    pub snr: &'a [[f64; N_BASE]],
    /// Flux per beam (ADU).
    pub flux: &'a [[f64; N_TEL]],
    /// Piezo command per beam (µm of OPD).
    pub u_um: &'a [[f64; N_TEL]],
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

/// `psd.png`, when every baseline has both spectra; returns its file name. Like the other
/// figures, it is skipped rather than drawn empty when there is no data.
pub fn write_psd(dir: &Path, psd_pol: &[Psd], psd_res: &[Psd]) -> Result<Option<String>> {
    if psd_pol.len() == N_BASE && psd_res.len() == N_BASE {
        // A baseline without a spectrum (NaN: every segment held a DIT without POL) is left
        // out of the figure; with none at all there is no figure (the summary notes why).
        let drawable = |p: &Psd| {
            p.frequency_hz
                .iter()
                .zip(&p.density)
                .any(|(&f, &d)| f > 0.0 && d.is_finite() && d > 0.0)
        };
        let curves: Vec<(String, &Psd)> = (0..N_BASE)
            .flat_map(|b| {
                [
                    (format!("{} POL", BASELINE_NAMES[b]), &psd_pol[b]),
                    (format!("{} residual", BASELINE_NAMES[b]), &psd_res[b]),
                ]
            })
            .filter(|(_, p)| drawable(p))
            .collect();
        if !curves.iter().any(|(l, _)| l.ends_with("POL")) {
            return Ok(None);
        }
        let fig = psd_figure("Pseudo-open-loop and residual OPD", &curves);
        fig.write_png(&dir.join("psd.png")).context("psd.png")?;
        return Ok(Some("psd.png".into()));
    }
    Ok(None)
}

/// `timeseries.png`, when there are DITs.
pub fn write_timeseries(dir: &Path, s: &PlotSeries) -> Result<Option<String>> {
    if !s.time_s.is_empty() {
        let tel = ["1", "2", "3", "4"];
        let mut fig = PanelFigure::new("Replay time series", "time (s)");
        fig.size = (1100, 1300);
        fig.panels.push(panel(
            "phase delay Φ (rad)",
            false,
            s.time_s,
            s.phi,
            &BASELINE_NAMES,
        ));
        fig.panels.push(panel(
            "group delay R·Ψ (µm)",
            false,
            s.time_s,
            s.gd_um,
            &BASELINE_NAMES,
        ));
        fig.panels.push(panel(
            "S/N per DIT",
            false,
            s.time_s,
            s.snr,
            &BASELINE_NAMES,
        ));
        fig.panels
            .push(panel("flux (ADU)", false, s.time_s, s.flux, &tel));
        fig.panels.push(panel(
            "piezo command (µm OPD)",
            false,
            s.time_s,
            s.u_um,
            &tel,
        ));
        fig.panels.push(
            Panel::new("state (0 idle, 1 search, 2 track)", false).with_series(
                "state",
                s.time_s
                    .iter()
                    .copied()
                    .zip(s.state.iter().copied())
                    .collect(),
            ),
        );
        fig.write_png(&dir.join("timeseries.png"))
            .context("timeseries.png")?;
        return Ok(Some("timeseries.png".into()));
    }
    Ok(None)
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
