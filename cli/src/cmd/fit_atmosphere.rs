//! `gravity-ft fit-atmosphere`: the AR(30) atmosphere model, its innovation variance and the
//! asymptotic Kalman gain of every baseline from a table of pseudo-open-loop phases (DESIGN.md §4,
//! §10). The numerics are in `gravity_ft::ident::atmosphere_fit`, the table reader in
//! `gravity_ft::io::table`.

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use gravity_ft::geometry::BASELINE_NAMES;
use gravity_ft::ident::ar_fit::ArMethod;
use gravity_ft::ident::atmosphere_fit::{fit_atmosphere, product_table, AtmosphereFitConfig};
use gravity_ft::io::fits::write_tables;
use gravity_ft::io::table::read_baseline_table;
use gravity_ft::io::{Header, KeyValue};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Fit the AR(30) atmosphere model of each baseline (AR(29) on the differenced phase, v_1..v_30 with \
Σ v = 1, σ_v²) in sliding windows, with the asymptotic Kalman gain for the measurement-noise \
variance Σ_w (--noise-var, or the median of the var_12…var_34 columns in each window), the \
one-step and n_DIT-step prediction error against persistence and the model PSD against the \
data's Welch PSD.

INPUT is a CSV table with a `time` column (s) and columns 12,13,14,23,24,34 (phase, rad), or \
replay's layout pol_12…pol_34 (µm, converted to rad at --lambda0-um). Parquet is not read by this \
build (no polars). NaN samples split a window's series: the longest NaN-free run is fitted.

Example:
    gravity-ft fit-atmosphere pol.csv --noise-var 0.01 -o ar.fits";

/// `--method`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MethodArg {
    /// Burg.
    Burg,
    /// Yule-Walker.
    YuleWalker,
}

/// Flags of `gravity-ft fit-atmosphere`.
#[derive(Debug, Args)]
pub struct FitAtmosphereArgs {
    /// Table of phases (CSV)
    pub input: PathBuf,
    /// Output product (FITS)
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// AR estimator
    #[arg(long, value_enum, default_value = "burg")]
    pub method: MethodArg,
    /// Window length (s); 0 fits the whole series once
    #[arg(long, value_name = "S", default_value_t = 40.0)]
    pub window: f64,
    /// Window step (s)
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub step: f64,
    /// Measurement-noise variance Σ_w (rad²) instead of the var_* columns
    #[arg(long, value_name = "RAD2")]
    pub noise_var: Option<f64>,
    /// Sampling rate (Hz) instead of the one from `time`
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Prediction horizon (DIT); default 3 at ≥ 600 Hz, else 2
    #[arg(long, value_name = "N")]
    pub n_dit: Option<usize>,
    /// Wavelength converting pol_* (µm) to rad
    #[arg(long, value_name = "UM", default_value_t = 2.2)]
    pub lambda0_um: f64,
    /// Overwrite existing products
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Serialize)]
struct BaselineSummary {
    baseline: &'static str,
    p: Vec<f64>,
    v: Vec<f64>,
    sigma2: f64,
    noise_var: f64,
    kalman_gain: Vec<f64>,
    pred1_rms: f64,
    predn_rms: f64,
    persist_rms: f64,
    psd_log_rms: f64,
}

#[derive(Debug, Serialize)]
struct Summary<'a> {
    command: &'static str,
    input: &'a Path,
    output: &'a Path,
    rate_hz: f64,
    n_dit: usize,
    windows: usize,
    window_samples: usize,
    method: ArMethod,
    /// Last window, per baseline.
    baselines: Vec<BaselineSummary>,
}

/// Run `gravity-ft fit-atmosphere`.
pub fn run(args: &FitAtmosphereArgs, global: &Global) -> Result<()> {
    if !args.input.exists() {
        bail!("{}: no such file", args.input.display());
    }
    if !args.force && args.output.exists() {
        bail!("{} exists; use --force to overwrite", args.output.display());
    }
    let table = read_baseline_table(&args.input, args.lambda0_um)?;
    let cfg = AtmosphereFitConfig {
        method: match args.method {
            MethodArg::Burg => ArMethod::Burg,
            MethodArg::YuleWalker => ArMethod::YuleWalker,
        },
        window_s: args.window,
        step_s: args.step,
        noise_var: args.noise_var,
        rate_hz: args.rate,
        n_dit: args.n_dit,
    };
    let fit = fit_atmosphere(
        &table.time_s,
        &table.phase_rad,
        table.noise_var.as_ref(),
        &cfg,
    )
    .with_context(|| format!("fit-atmosphere {}", args.input.display()))?;

    let mut ph = Header::default();
    let s = |x: &str| KeyValue::Str(x.to_string());
    ph.set("ORIGIN", s("gravity-ft fit-atmosphere"), "");
    ph.set("ESO PRO CATG", s("AR_FIT"), "AR(30) atmosphere model");
    let name = args
        .input
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    ph.set("ESO PRO REC1 RAW1 NAME", s(&name), "input file");
    write_tables(&args.output, &ph, &[product_table(&fit)], args.force)
        .with_context(|| format!("writing {}", args.output.display()))?;

    let last: Vec<BaselineSummary> = fit
        .last_window()
        .into_iter()
        .map(|r| BaselineSummary {
            baseline: BASELINE_NAMES[r.baseline],
            p: r.p.clone(),
            v: r.v.clone(),
            sigma2: r.sigma2,
            noise_var: r.noise_var,
            kalman_gain: r.gain.clone(),
            pred1_rms: r.pred1_rms,
            predn_rms: r.predn_rms,
            persist_rms: r.persist_rms,
            psd_log_rms: r.psd_log_rms,
        })
        .collect();
    let mut h = String::new();
    let _ = writeln!(
        h,
        "gravity-ft fit-atmosphere: {}: {} samples at {:.2} Hz ({}), {} window(s) of {} samples, n_DIT {}",
        args.input.display(),
        table.time_s.len(),
        fit.rate_hz,
        if table.from_um { "pol_* µm → rad" } else { "rad" },
        fit.n_windows,
        fit.window_samples,
        fit.n_dit
    );
    let _ = writeln!(
        h,
        "  last window: baseline  σ_v² (rad²)  Σ_w (rad²)  gain_1  pred1/persist1 (rad)  pred{n}/persist{n} (rad)  PSD log-RMS (dex)",
        n = fit.n_dit
    );
    for r in fit.last_window() {
        let _ = writeln!(
            h,
            "    {}  {:.3e}  {:.3e}  {:.4}  {:.4}/{:.4}  {:.4}/{:.4}  {:.2}",
            BASELINE_NAMES[r.baseline],
            r.sigma2,
            r.noise_var,
            r.gain[0],
            r.pred1_rms,
            r.persist1_rms,
            r.predn_rms,
            r.persist_rms,
            r.psd_log_rms
        );
    }
    let _ = writeln!(h, "  wrote {}", args.output.display());
    output::human(&h);
    if global.json {
        output::json(&Summary {
            command: "fit-atmosphere",
            input: &args.input,
            output: &args.output,
            rate_hz: fit.rate_hz,
            n_dit: fit.n_dit,
            windows: fit.n_windows,
            window_samples: fit.window_samples,
            method: fit.method,
            baselines: last,
        })?;
    }
    Ok(())
}
