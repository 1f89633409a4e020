//! The results figures of the paper's Sect. "sec:results", drawn from a report's tables
//! (DESIGN.md §11 "Report"): photons against K (Fig. "fig:Photons"), S/N against photons per DIT
//! (Fig. "fig:SNR"), residual OPD against S/N (Fig. "fig:OPDrms_snr"), and residual, S/N and
//! tracking through each night. Pure functions from rows to [`crate::plot`] figures; the theory
//! curves come from [`crate::sensitivity`], the same closed forms `gravity-ft sensitivity`
//! prints.

use crate::plot::{snr_noise_curve, Panel, PanelFigure, ScatterChart, Series};
use crate::sensitivity::{SensitivityParams, Telescope};

/// One exposure as the figures need it.
#[derive(Debug, Clone, PartialEq)]
pub struct ExposurePoint {
    /// Night (`YYYY-MM-DD`).
    pub night: String,
    /// `UT` or `AT`.
    pub telescope: String,
    /// Frame rate (Hz).
    pub rate_hz: f64,
    /// K magnitude (`ESO FT ROBJ MAG`; NaN when unknown).
    pub kmag: f64,
    /// Photons per telescope per second detected (mean over the four telescopes).
    pub photons_per_s: f64,
    /// Mean tracking ratio over the six baselines.
    pub tracking_ratio: f64,
    /// MJD of the start.
    pub mjd_obs: f64,
}

/// One exposure and baseline as the figures need it.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselinePoint {
    /// Night.
    pub night: String,
    /// Baseline (`12`…`34`).
    pub baseline: i64,
    /// Frame rate (Hz).
    pub rate_hz: f64,
    /// `UT` or `AT`.
    pub telescope: String,
    /// Photons per DIT of the baseline's two telescopes (mean).
    pub photons_per_dit: f64,
    /// Median S/N per DIT.
    pub median_snr: f64,
    /// Residual OPD RMS (nm, raw: measurement noise included, as the paper plots it).
    pub rms_nm: f64,
    /// Tracking ratio.
    pub tracking_ratio: f64,
    /// MJD of the exposure's start.
    pub mjd_obs: f64,
}

fn telescope_of(name: &str) -> Option<Telescope> {
    match name {
        "UT" => Some(Telescope::Ut),
        "AT" => Some(Telescope::At),
        _ => None,
    }
}

/// Adds `points` as a group labelled `name (count)`.
fn push_group(c: &mut ScatterChart, name: &str, points: Vec<(f64, f64)>) {
    c.groups.push(Series {
        label: format!("{name} ({})", points.len()),
        points,
    });
}

/// The smallest and largest x of the chart's points, None without any.
fn x_extent(c: &ScatterChart) -> Option<(f64, f64)> {
    let xs = c.groups.iter().flat_map(|g| g.points.iter().map(|p| p.0));
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    lo.is_finite().then_some((lo, hi))
}

/// The tracking ratio above which an exposure enters Fig. "fig:Photons" (DESIGN.md §11).
pub const PHOTONS_MIN_TRACKING: f64 = 0.8;

/// Fig. "fig:Photons": photons per telescope per second against K, ATs and UTs apart, exposures
/// tracked more than 80 % of the time, with the 1 % total-transmission line of each telescope
/// type (`sensitivity`'s photon rate at K = 0, 909 Hz parameters; the rate does not enter the
/// photon budget).
pub fn photons_vs_k(points: &[ExposurePoint]) -> ScatterChart {
    let mut c = ScatterChart::new(
        "Photons detected per telescope (tracking > 80 %)",
        "K magnitude",
        "photons per telescope per second",
    );
    c.log_x = false;
    for kind in ["AT", "UT"] {
        let pts: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| p.telescope == kind && p.tracking_ratio > PHOTONS_MIN_TRACKING)
            .map(|p| (p.kmag, p.photons_per_s))
            .filter(|p| p.0.is_finite() && p.1 > 0.0)
            .collect();
        push_group(&mut c, &format!("{kind}s"), pts);
    }
    if let Some((kmin, kmax)) = x_extent(&c) {
        for kind in ["AT", "UT"] {
            let Some(t) = telescope_of(kind) else {
                continue;
            };
            let n0 = SensitivityParams::new(t, 909.0).photon_rate_k0();
            let line = (0..=20)
                .map(|i| {
                    let k = kmin - 0.5 + (kmax - kmin + 1.0) * f64::from(i) / 20.0;
                    (k, n0 * 10f64.powf(-0.4 * k))
                })
                .collect();
            c.curves.push(Series {
                label: format!("1 % transmission, {kind}"),
                points: line,
            });
            c.curve_style.push(Some((usize::from(kind == "UT"), true)));
        }
    }
    c
}

/// σ_sky (ADU) of the paper's theory curves at a frame rate (DESIGN.md §11: 4, 5, 8 ADU at 909,
/// 303, 97 Hz), as [`crate::sensitivity::default_sigma_sky_adu`] gives it.
fn sensitivity_for(telescope: Telescope, rate_hz: f64) -> SensitivityParams {
    SensitivityParams::new(telescope, rate_hz)
}

/// Fig. "fig:SNR": S/N per DIT against photons per telescope per DIT, one group per frame
/// rate, with `sensitivity`'s curves (photon and sky noise, σ_sky of the rate; and photon noise
/// only) for each rate present and the line S/N = 1.5 (the tracking limit). Theory curves are
/// the AT's: the S/N per photon does not depend on the telescope's size.
pub fn snr_vs_photons(points: &[BaselinePoint]) -> ScatterChart {
    let mut c = ScatterChart::new(
        "S/N per DIT against photons per telescope per DIT",
        "photons per telescope per DIT",
        "S/N per DIT",
    );
    let mut rates: Vec<f64> = points.iter().map(|p| p.rate_hz).collect();
    rates.sort_by(|a, b| b.total_cmp(a));
    rates.dedup_by(|a, b| (*a - *b).abs() < 0.5);
    for &r in &rates {
        let pts: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| (p.rate_hz - r).abs() < 0.5)
            .map(|p| (p.photons_per_dit, p.median_snr))
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
            .collect();
        push_group(&mut c, &format!("{r:.0} Hz"), pts);
    }
    if let Some((nmin, nmax)) = x_extent(&c) {
        let (lo, hi) = ((nmin / 3.0).ln(), (nmax * 3.0).ln());
        let grid: Vec<f64> = (0..48)
            .map(|i| (lo + (hi - lo) * f64::from(i) / 47.0).exp())
            .collect();
        for (g, &r) in rates.iter().enumerate() {
            let p = sensitivity_for(Telescope::At, r);
            let noise = p.noise();
            let (sky, _) = p.sigma_sky();
            c.curves.push(Series {
                label: format!("theory {r:.0} Hz, σ_sky = {sky} ADU"),
                points: grid.iter().map(|&n| (n, noise.snr(n))).collect(),
            });
            c.curve_style.push(Some((g, false)));
            c.curves.push(Series {
                label: format!("photon noise only, {r:.0} Hz"),
                points: grid
                    .iter()
                    .map(|&n| (n, noise.snr_photon_only(n)))
                    .collect(),
            });
            c.curve_style.push(Some((g, true)));
        }
        c.curves.push(Series {
            label: "S/N = 1.5".into(),
            points: vec![(grid[0], 1.5), (grid[grid.len() - 1], 1.5)],
        });
        c.curve_style.push(None);
    }
    c
}

/// Fig. "fig:OPDrms_snr": residual OPD RMS of each exposure and baseline against its S/N, ATs
/// and UTs apart, with the measurement term `λ0/(2π S/N)`.
pub fn residual_vs_snr(points: &[BaselinePoint], lambda0_um: f64) -> ScatterChart {
    let mut c = ScatterChart::new(
        "Residual OPD against S/N (each exposure and baseline)",
        "median S/N per DIT",
        "residual OPD RMS (nm)",
    );
    for kind in ["AT", "UT"] {
        let pts: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| p.telescope == kind)
            .map(|p| (p.median_snr, p.rms_nm))
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
            .collect();
        push_group(&mut c, &format!("{kind}s"), pts);
    }
    if let Some((smin, smax)) = x_extent(&c) {
        c.curves
            .push(snr_noise_curve(lambda0_um, smin / 1.5, smax * 1.5));
    }
    c
}

/// Residual, S/N and tracking through a night: one panel each, one curve per baseline over
/// the night's exposures (hours since the night's first exposure).
pub fn night_figure(night: &str, points: &[BaselinePoint]) -> PanelFigure {
    let t0 = points
        .iter()
        .map(|p| p.mjd_obs)
        .filter(|m| m.is_finite())
        .fold(f64::INFINITY, f64::min);
    let mut residual = Panel::new("residual OPD RMS (nm)", false);
    let mut snr = Panel::new("median S/N per DIT", true);
    let mut tracking = Panel::new("tracking ratio (%)", false);
    tracking.h_lines.push((80.0, "80 %".into()));
    for b in crate::geometry::BASELINES.iter() {
        let code = ((b.0 + 1) * 10 + b.1 + 1) as i64;
        let mut pts: Vec<&BaselinePoint> = points.iter().filter(|p| p.baseline == code).collect();
        pts.sort_by(|a, b| a.mjd_obs.total_cmp(&b.mjd_obs));
        let hours = |p: &BaselinePoint| (p.mjd_obs - t0) * 24.0;
        let label = code.to_string();
        residual = residual.with_series(&label, pts.iter().map(|p| (hours(p), p.rms_nm)).collect());
        snr = snr.with_series(
            &label,
            pts.iter().map(|p| (hours(p), p.median_snr)).collect(),
        );
        tracking = tracking.with_series(
            &label,
            pts.iter()
                .map(|p| (hours(p), 100.0 * p.tracking_ratio))
                .collect(),
        );
    }
    let mut f = PanelFigure::new(
        &format!("Night {night}: residual, S/N and tracking per baseline"),
        "hours since the night's first exposure",
    );
    f.panels = vec![residual, snr, tracking];
    f.size = (1100, 1000);
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bp(rate: f64, n: f64, snr: f64) -> BaselinePoint {
        BaselinePoint {
            night: "2026-12-13".into(),
            baseline: 12,
            rate_hz: rate,
            telescope: "AT".into(),
            photons_per_dit: n,
            median_snr: snr,
            rms_nm: 100.0,
            tracking_ratio: 1.0,
            mjd_obs: 61388.0,
        }
    }

    #[test]
    fn photons_line_falls_by_0_4_dex_per_magnitude() {
        let p = |k: f64, t: &str| ExposurePoint {
            night: "n".into(),
            telescope: t.into(),
            rate_hz: 909.0,
            kmag: k,
            photons_per_s: 1e6,
            tracking_ratio: if k > 9.0 { 0.5 } else { 1.0 },
            mjd_obs: 0.0,
        };
        let c = photons_vs_k(&[p(5.0, "AT"), p(7.0, "UT"), p(9.5, "AT")]);
        // The poorly tracked exposure is left out.
        assert_eq!(c.groups[0].points.len(), 1);
        assert_eq!(c.groups[1].points.len(), 1);
        for line in &c.curves {
            let (a, b) = (line.points[0], line.points[line.points.len() - 1]);
            let slope = (b.1.log10() - a.1.log10()) / (b.0 - a.0);
            assert!((slope + 0.4).abs() < 1e-12, "{slope}");
        }
        // UT over AT: the collecting areas, (8 / 1.8)².
        let ratio = c.curves[1].points[0].1 / c.curves[0].points[0].1;
        assert!((ratio - (8.0f64 / 1.8).powi(2)).abs() < 1e-9, "{ratio}");
    }

    #[test]
    fn snr_theory_per_rate_and_groups() {
        let c = snr_vs_photons(&[
            bp(909.0, 100.0, 10.0),
            bp(303.0, 300.0, 20.0),
            bp(909.0, 50.0, 5.0),
        ]);
        assert_eq!(c.groups.len(), 2);
        assert_eq!(c.groups[0].points.len(), 2);
        // Two curves per rate and the S/N = 1.5 line.
        assert_eq!(c.curves.len(), 5);
        // The photon-only curve is above the one with sky noise.
        for (a, b) in c.curves[0].points.iter().zip(&c.curves[1].points) {
            assert!(b.1 >= a.1);
        }
    }
}
