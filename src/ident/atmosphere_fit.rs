//! `fit-atmosphere` (DESIGN.md §4 "AR(30) from AR(29)", "Asymptotic Kalman gain", §10): the
//! AR(30) phase model `v_1..v_30` of every baseline, fitted in sliding windows on pseudo-open-loop
//! phases, with its innovation variance σ_v², the asymptotic Kalman gain for a measurement-noise
//! variance Σ_w, the prediction error of the model against persistence and its PSD against the
//! data's Welch PSD.
//!
//! NaN samples: within a window, the longest NaN-free run of each baseline is fitted (NaNs split
//! the series; the other runs are skipped). A run shorter than the model needs is an error naming
//! the baseline and window.

use crate::analysis::psd::Welch;
use crate::geometry::{BASELINE_NAMES, N_BASE};
use crate::ident::ar::predict_first;
use crate::ident::ar_fit::{fit_atmosphere_model, ArFitError, ArMethod};
use crate::ident::riccati::kalman_gain_ar;
use std::f64::consts::PI;

/// Samples a window needs beyond the order: 30 for the state, a few hundred to fit 29 taps.
pub const MIN_SAMPLES: usize = 200;

/// Options of the fit.
#[derive(Debug, Clone, PartialEq)]
pub struct AtmosphereFitConfig {
    /// Burg (default) or Yule-Walker.
    pub method: ArMethod,
    /// Window length (s); 0 fits the whole series once.
    pub window_s: f64,
    /// Window step (s).
    pub step_s: f64,
    /// Σ_w (rad²) for every baseline, instead of the median of the `var_*` columns.
    pub noise_var: Option<f64>,
    /// Sampling rate (Hz); `None`: from the median time step.
    pub rate_hz: Option<f64>,
    /// Prediction horizon; `None`: 3 at ≥ 600 Hz, 2 below (the core's default).
    pub n_dit: Option<usize>,
}

impl Default for AtmosphereFitConfig {
    fn default() -> Self {
        AtmosphereFitConfig {
            method: ArMethod::Burg,
            window_s: 40.0,
            step_s: 5.0,
            noise_var: None,
            rate_hz: None,
            n_dit: None,
        }
    }
}

/// Why the fit failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AtmosphereFitError {
    /// Bad options or time axis.
    #[error("{0}")]
    Invalid(String),
    /// A baseline's window cannot be fitted.
    #[error("baseline {baseline}, window {window}: {source}")]
    Fit {
        /// Baseline name.
        baseline: String,
        /// Window index.
        window: usize,
        /// Cause.
        source: ArFitError,
    },
    /// No noise variance.
    #[error("no measurement-noise variance: give --noise-var or var_12…var_34 columns")]
    NoNoise,
    /// The Riccati equation failed.
    #[error("baseline {baseline}, window {window}: Kalman gain: {message}")]
    Riccati {
        /// Baseline name.
        baseline: String,
        /// Window index.
        window: usize,
        /// Cause.
        message: String,
    },
}

/// One baseline in one window.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WindowFit {
    /// Window index.
    pub window: usize,
    /// Time of the first sample of the window (s).
    pub t_start: f64,
    /// Time of the last sample of the window (s).
    pub t_end: f64,
    /// Baseline index (canonical order).
    pub baseline: usize,
    /// Samples fitted.
    pub n_samples: usize,
    /// AR(29) of the differences.
    pub p: Vec<f64>,
    /// AR(30) of the phase, `Σ v = 1`.
    pub v: Vec<f64>,
    /// σ_v² (rad²).
    pub sigma2: f64,
    /// Σ_w (rad²).
    pub noise_var: f64,
    /// Asymptotic Kalman gain (30).
    pub gain: Vec<f64>,
    /// RMS error (rad) of the model's one-step prediction.
    pub pred1_rms: f64,
    /// RMS error (rad) of the model's n_DIT-step prediction.
    pub predn_rms: f64,
    /// RMS error (rad) of persistence ("last value") at one step.
    pub persist1_rms: f64,
    /// RMS error (rad) of persistence at n_DIT steps.
    pub persist_rms: f64,
    /// RMS of log10(model PSD / Welch PSD) over 1 Hz … 0.4 f_s (dex).
    pub psd_log_rms: f64,
    /// Model / data power in the bands of [`PSD_BANDS_HZ`].
    pub psd_band_ratio: Vec<f64>,
}

/// Bands (Hz) where the model's and the data's power are compared.
pub const PSD_BANDS_HZ: [(f64, f64); 4] =
    [(1.0, 10.0), (10.0, 50.0), (50.0, 150.0), (150.0, 400.0)];

/// The whole fit.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AtmosphereFit {
    /// Sampling rate (Hz).
    pub rate_hz: f64,
    /// Prediction horizon.
    pub n_dit: usize,
    /// Window length (samples).
    pub window_samples: usize,
    /// Step (samples).
    pub step_samples: usize,
    /// Windows.
    pub n_windows: usize,
    /// Method.
    pub method: ArMethod,
    /// Window-major, baseline-minor.
    pub rows: Vec<WindowFit>,
}

impl AtmosphereFit {
    /// The rows of the last window, one per baseline.
    pub fn last_window(&self) -> Vec<&WindowFit> {
        let w = self.n_windows.saturating_sub(1);
        self.rows.iter().filter(|r| r.window == w).collect()
    }
}

/// The model PSD of `Φ_n = Σ v_k Φ_{n−k} + e_n` (one-sided, rad²/Hz) at `f`.
pub fn model_psd(v: &[f64], sigma2: f64, fs: f64, f: f64) -> f64 {
    let (mut re, mut im) = (1.0, 0.0);
    for (k, vk) in v.iter().enumerate() {
        let a = -2.0 * PI * f * (k + 1) as f64 / fs;
        re -= vk * a.cos();
        im -= vk * a.sin();
    }
    2.0 * sigma2 / fs / (re * re + im * im)
}

/// Prediction-error RMS (model 1-step, model h-step, persistence 1-step, persistence h-step).
pub fn prediction_rms(v: &[f64], x: &[f64], h: usize) -> (f64, f64, f64, f64) {
    let n = v.len();
    let mut state: Vec<f64> = vec![0.0; n];
    let (mut s1, mut sn, mut q1, mut qn, mut c) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for t in (n - 1)..x.len().saturating_sub(h) {
        for (i, s) in state.iter_mut().enumerate() {
            *s = x[t - i];
        }
        let e1 = predict_first(v, &state, 1) - x[t + 1];
        let en = predict_first(v, &state, h) - x[t + h];
        s1 += e1 * e1;
        sn += en * en;
        q1 += (x[t + 1] - x[t]).powi(2);
        qn += (x[t + h] - x[t]).powi(2);
        c += 1;
    }
    let c = c.max(1) as f64;
    (
        (s1 / c).sqrt(),
        (sn / c).sqrt(),
        (q1 / c).sqrt(),
        (qn / c).sqrt(),
    )
}

fn longest_finite_run(x: &[f64]) -> (usize, usize) {
    let (mut best, mut start) = ((0, 0), 0);
    for i in 0..=x.len() {
        if i == x.len() || !x[i].is_finite() {
            if i - start > best.1 - best.0 {
                best = (start, i);
            }
            start = i + 1;
        }
    }
    best
}

fn median(mut x: Vec<f64>) -> Option<f64> {
    x.retain(|v| v.is_finite());
    if x.is_empty() {
        return None;
    }
    x.sort_by(f64::total_cmp);
    Some(x[x.len() / 2])
}

/// Fits every baseline in every window.
///
/// # Errors
/// [`AtmosphereFitError`] for bad options, too short / constant / NaN-only windows, a missing
/// noise variance or a failing Riccati solution.
pub fn fit_atmosphere(
    time_s: &[f64],
    phase_rad: &[Vec<f64>; N_BASE],
    noise_var: Option<&[Vec<f64>; N_BASE]>,
    cfg: &AtmosphereFitConfig,
) -> Result<AtmosphereFit, AtmosphereFitError> {
    let inv = |m: String| AtmosphereFitError::Invalid(m);
    let n = time_s.len();
    if phase_rad.iter().any(|p| p.len() != n) {
        return Err(inv(
            "baseline columns and time have different lengths".into()
        ));
    }
    let rate_hz = match cfg.rate_hz {
        Some(r) if r.is_finite() && r > 0.0 => r,
        Some(r) => return Err(inv(format!("--rate {r}: must be > 0"))),
        None => {
            let dt = median(time_s.windows(2).map(|w| w[1] - w[0]).collect())
                .filter(|d| *d > 0.0)
                .ok_or_else(|| inv("cannot derive the rate from `time`: give --rate".into()))?;
            1.0 / dt
        }
    };
    let n_dit = cfg
        .n_dit
        .unwrap_or(if rate_hz >= 600.0 { 3 } else { 2 })
        .max(1);
    if !(cfg.window_s >= 0.0 && cfg.step_s > 0.0) {
        return Err(inv("--window must be ≥ 0 and --step > 0".into()));
    }
    let (window, step) = if cfg.window_s == 0.0 {
        (n, n.max(1))
    } else {
        let w = (cfg.window_s * rate_hz).round() as usize;
        if w > n {
            return Err(inv(format!(
                "--window {} s is {w} samples, the series has {n}: use --window 0 or a shorter window",
                cfg.window_s
            )));
        }
        (w, ((cfg.step_s * rate_hz).round() as usize).max(1))
    };
    if window < MIN_SAMPLES {
        return Err(inv(format!(
            "{window} samples per window: at least {MIN_SAMPLES} needed for the AR(30) fit"
        )));
    }
    let n_windows = (n - window) / step + 1;
    let mut rows = Vec::with_capacity(n_windows * N_BASE);
    let mut welch =
        Welch::new(rate_hz, 1024.min(window)).map_err(|e| inv(format!("Welch PSD: {e}")))?;
    let freqs = welch.frequencies();
    for w in 0..n_windows {
        let lo = w * step;
        let hi = lo + window;
        for b in 0..N_BASE {
            let name = BASELINE_NAMES[b].to_string();
            let (s, e) = longest_finite_run(&phase_rad[b][lo..hi]);
            let x = &phase_rad[b][lo + s..lo + e];
            if x.len() < MIN_SAMPLES {
                return Err(AtmosphereFitError::Fit {
                    baseline: name,
                    window: w,
                    source: ArFitError::TooShort {
                        n: x.len(),
                        min: MIN_SAMPLES,
                    },
                });
            }
            let model =
                fit_atmosphere_model(x, cfg.method).map_err(|source| AtmosphereFitError::Fit {
                    baseline: name.clone(),
                    window: w,
                    source,
                })?;
            let nv = match (cfg.noise_var, noise_var) {
                (Some(v), _) => v,
                (None, Some(vars)) => median(vars[b][lo..hi].to_vec())
                    .ok_or_else(|| inv(format!("var_{name}: no finite value in window {w}")))?,
                (None, None) => return Err(AtmosphereFitError::NoNoise),
            };
            let gain = kalman_gain_ar(&model.v, model.sigma_v2, nv)
                .map_err(|e| AtmosphereFitError::Riccati {
                    baseline: name.clone(),
                    window: w,
                    message: e.to_string(),
                })?
                .gain;
            let (pred1_rms, predn_rms, persist1_rms, persist_rms) =
                prediction_rms(&model.v, x, n_dit);
            let (mut psd_log_rms, mut psd_band_ratio) =
                (f64::NAN, vec![f64::NAN; PSD_BANDS_HZ.len()]);
            if let Ok(psd) = welch.psd(x) {
                let mut acc = (0.0, 0usize);
                let mut bands = vec![(0.0, 0.0); PSD_BANDS_HZ.len()];
                for (f, d) in freqs.iter().zip(&psd.density) {
                    let m = model_psd(&model.v, model.sigma_v2, rate_hz, *f);
                    if *f >= 1.0 && *f <= 0.4 * rate_hz && *d > 0.0 && m > 0.0 {
                        acc.0 += (m / d).log10().powi(2);
                        acc.1 += 1;
                    }
                    for (k, (a, z)) in PSD_BANDS_HZ.iter().enumerate() {
                        if f >= a && f < z {
                            bands[k].0 += m;
                            bands[k].1 += d;
                        }
                    }
                }
                if acc.1 > 0 {
                    psd_log_rms = (acc.0 / acc.1 as f64).sqrt();
                }
                psd_band_ratio = bands
                    .iter()
                    .map(|(m, d)| if *d > 0.0 { m / d } else { f64::NAN })
                    .collect();
            }
            rows.push(WindowFit {
                window: w,
                t_start: time_s[lo],
                t_end: time_s[hi - 1],
                baseline: b,
                n_samples: x.len(),
                p: model.diff_fit.coefficients.clone(),
                v: model.v,
                sigma2: model.sigma_v2,
                noise_var: nv,
                gain,
                pred1_rms,
                predn_rms,
                persist1_rms,
                persist_rms,
                psd_log_rms,
                psd_band_ratio,
            });
        }
    }
    Ok(AtmosphereFit {
        rate_hz,
        n_dit,
        window_samples: window,
        step_samples: step,
        n_windows,
        method: cfg.method,
        rows,
    })
}

/// The FITS table `AR_FIT` of the product: one row per window and baseline.
pub fn product_table(fit: &AtmosphereFit) -> crate::io::fits::Table {
    use crate::io::fits::{Column, ColumnData, Table};
    let r = &fit.rows;
    let f = |v: Vec<f64>, repeat: usize| ColumnData::F64 { values: v, repeat };
    let col1 = |g: &dyn Fn(&WindowFit) -> f64| f(r.iter().map(g).collect(), 1);
    let coln = |g: &dyn Fn(&WindowFit) -> &Vec<f64>, k: usize| {
        f(r.iter().flat_map(|w| g(w).iter().copied()).collect(), k)
    };
    let mut t = Table::new("AR_FIT")
        .with_column(Column::new(
            "WINDOW",
            "",
            ColumnData::I32 {
                values: r.iter().map(|w| w.window as i32).collect(),
                repeat: 1,
            },
        ))
        .with_column(Column::new("T_START", "s", col1(&|w| w.t_start)))
        .with_column(Column::new("T_END", "s", col1(&|w| w.t_end)))
        .with_column(Column::new(
            "BASELINE",
            "",
            ColumnData::Str {
                values: r
                    .iter()
                    .map(|w| BASELINE_NAMES[w.baseline].to_string())
                    .collect(),
                width: 2,
            },
        ))
        .with_column(Column::new("P", "", coln(&|w| &w.p, 29)))
        .with_column(Column::new("V", "", coln(&|w| &w.v, 30)))
        .with_column(Column::new("SIGMA2", "rad2", col1(&|w| w.sigma2)))
        .with_column(Column::new("NOISE_VAR", "rad2", col1(&|w| w.noise_var)))
        .with_column(Column::new("GAIN", "", coln(&|w| &w.gain, 30)))
        .with_column(Column::new("PRED1_RMS", "rad", col1(&|w| w.pred1_rms)))
        .with_column(Column::new("PREDN_RMS", "rad", col1(&|w| w.predn_rms)))
        .with_column(Column::new(
            "PERSIST1_RMS",
            "rad",
            col1(&|w| w.persist1_rms),
        ))
        .with_column(Column::new("PERSIST_RMS", "rad", col1(&|w| w.persist_rms)))
        .with_column(Column::new("PSD_LOGRMS", "dex", col1(&|w| w.psd_log_rms)))
        .with_column(Column::new(
            "PSD_BAND_RATIO",
            "",
            coln(&|w| &w.psd_band_ratio, PSD_BANDS_HZ.len()),
        ));
    t.set_keyword(
        "NDIT",
        crate::io::KeyValue::Int(fit.n_dit as i64),
        "prediction horizon of PREDN_RMS, PERSIST_RMS",
    );
    t.set_keyword("RATE", crate::io::KeyValue::Float(fit.rate_hz), "[Hz]");
    t
}
/// The PD model of an `AR_FIT` product for the core: per baseline the AR(30) row `v`, the
/// innovation variance σ_v², the measured-noise variance σ_w² and the asymptotic Kalman gain of
/// the product's last window (the model the product recommends for what follows).
#[derive(Debug, Clone, PartialEq)]
pub struct ArModel {
    /// v_1..v_30 per baseline.
    pub v: Vec<Vec<f64>>,
    /// σ_v² per baseline (rad²).
    pub sigma2: Vec<f64>,
    /// σ_w² per baseline (rad²).
    pub noise_var: Vec<f64>,
    /// Kalman gain (30) per baseline.
    pub gain: Vec<Vec<f64>>,
}

/// Read the last window of each baseline of an `AR_FIT` product (`fit-atmosphere -o`).
///
/// # Errors
/// Missing table or column, a baseline without a window, a row of the wrong length, naming
/// the file.
pub fn load_ar(path: &std::path::Path) -> Result<ArModel, crate::io::IoError> {
    use crate::io::IoError;
    let t = crate::io::fits::read_table(path, "AR_FIT")?;
    let missing = |c: &str| IoError::content(path, "AR_FIT", Some(c), "missing column");
    let names = t
        .column("BASELINE")
        .and_then(|c| c.strings())
        .ok_or_else(|| missing("BASELINE"))?
        .to_vec();
    let window = t.f64_values("WINDOW").ok_or_else(|| missing("WINDOW"))?.0;
    let mut last: [Option<(f64, usize)>; N_BASE] = [None; N_BASE];
    for (row, name) in names.iter().enumerate() {
        let Some(b) = BASELINE_NAMES.iter().position(|n| *n == name.trim()) else {
            return Err(IoError::content(
                path,
                "AR_FIT",
                Some("BASELINE"),
                format!("row {}: unknown baseline {name:?}", row + 1),
            ));
        };
        if last[b].is_none_or(|(w, _)| window[row] >= w) {
            last[b] = Some((window[row], row));
        }
    }
    let mut m = ArModel {
        v: vec![],
        sigma2: vec![],
        noise_var: vec![],
        gain: vec![],
    };
    for b in 0..N_BASE {
        let Some((_, row)) = last[b] else {
            return Err(IoError::content(
                path,
                "AR_FIT",
                Some("BASELINE"),
                format!("no window for baseline {}", BASELINE_NAMES[b]),
            ));
        };
        let get = |c: &str, len: usize| -> Result<Vec<f64>, IoError> {
            let v = t.row_f64(c, row).ok_or_else(|| missing(c))?;
            if v.len() != len {
                return Err(IoError::content(
                    path,
                    "AR_FIT",
                    Some(c),
                    format!("{} values per row, expected {len}", v.len()),
                ));
            }
            Ok(v)
        };
        m.v.push(get("V", 30)?);
        m.gain.push(get("GAIN", 30)?);
        m.sigma2.push(get("SIGMA2", 1)?[0]);
        m.noise_var.push(get("NOISE_VAR", 1)?[0]);
    }
    Ok(m)
}
