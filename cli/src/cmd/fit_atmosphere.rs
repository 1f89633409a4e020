//! `gravity-ft fit-atmosphere`: the AR(30) atmosphere model, its innovation variance and the
//! asymptotic Kalman gain of every baseline from a table of pseudo-open-loop phases (DESIGN.md §4,
//! §10). The numerics are in `gravity_ft::ident::atmosphere_fit`, the table reader in
//! `gravity_ft::io::table`, the products (the FITS product and, next to it, a Parquet or CSV copy
//! of its table, DESIGN.md §7) in `gravity_ft::products::atmosphere`; this module maps the flags
//! onto a job and prints the summary.

use crate::{output, Global};
use anyhow::Result;
use clap::{Args, ValueEnum};
use gravity_ft::ident::ar_fit::ArMethod;
use gravity_ft::io::columnar::TableFormat;
use gravity_ft::products::atmosphere::AtmosphereJob;
use std::path::PathBuf;

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Fit the AR(30) atmosphere model of each baseline (AR(29) on the differenced phase, v_1..v_30 with \
Σ v = 1, σ_v²) in sliding windows, with the asymptotic Kalman gain for the measurement-noise \
variance Σ_w (--noise-var, or the median of the var_12…var_34 columns in each window), the \
one-step and n_DIT-step prediction error against persistence and the model PSD against the \
data's Welch PSD.

INPUT is a table (CSV, or Parquet by the extension .parquet) with a `time` column (s) and \
columns 12,13,14,23,24,34 (phase, rad), or replay's layout pol_12…pol_34 (µm, converted to rad \
at --lambda0-um), e.g. replay's pol.parquet. NaN samples split a window's series: the longest \
NaN-free run is fitted.

Besides the FITS product (-o ar.fits) the same table is written as ar.parquet next to it \
(--format csv: ar.csv), one row per window and baseline, vector cells as one column per element \
(p_1..p_29, v_1..v_30, gain_1..gain_30, psd_band_ratio_1..); see docs/formats.md.

Example:
    gravity-ft fit-atmosphere pol.parquet --noise-var 0.01 -o ar.fits";

/// `--format` of the table copy.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FormatArg {
    /// Apache Parquet.
    Parquet,
    /// Comma-separated values.
    Csv,
}

impl From<FormatArg> for TableFormat {
    fn from(f: FormatArg) -> TableFormat {
        match f {
            FormatArg::Parquet => TableFormat::Parquet,
            FormatArg::Csv => TableFormat::Csv,
        }
    }
}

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
    /// Table of phases (CSV or Parquet, e.g. replay's pol.parquet), or a recording (.fits,
    /// .mcap) whose POL is computed through the core (needs --p2vm and --piezo)
    pub input: PathBuf,
    /// P2VM product, for a recording as INPUT
    #[arg(long, value_name = "FILE")]
    pub p2vm: Option<PathBuf>,
    /// Piezo model (identify-piezo), for a recording as INPUT
    #[arg(long, value_name = "FILE")]
    pub piezo: Option<PathBuf>,
    /// Dark instead of the P2VM's, for a recording as INPUT
    #[arg(long, value_name = "FILE")]
    pub dark: Option<PathBuf>,
    /// Exposure of a night log: an index (0-based), or a selection naming one (type=PIEZOTF)
    #[arg(long, value_name = "N")]
    pub exposure: Option<gravity_ft::io::ExposureSelection>,
    /// Output product (FITS); the table copy gets the same stem
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Format of the table copy written next to the FITS product
    #[arg(long, value_enum, default_value = "parquet")]
    pub format: FormatArg,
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

impl From<MethodArg> for ArMethod {
    fn from(m: MethodArg) -> ArMethod {
        match m {
            MethodArg::Burg => ArMethod::Burg,
            MethodArg::YuleWalker => ArMethod::YuleWalker,
        }
    }
}

impl FitAtmosphereArgs {
    /// The library's job for these flags (a night log's exposure resolved: a selection naming
    /// several is an error pointing to `batch`).
    pub fn job(&self) -> anyhow::Result<AtmosphereJob> {
        let exposure = match &self.exposure {
            Some(sel) => gravity_ft::io::selection::select_one(&self.input, Some(sel))?,
            None => None,
        };
        Ok(AtmosphereJob {
            input: self.input.clone(),
            p2vm: self.p2vm.clone(),
            piezo: self.piezo.clone(),
            dark: self.dark.clone(),
            exposure,
            output: self.output.clone(),
            format: self.format.into(),
            method: self.method.into(),
            window: self.window,
            step: self.step,
            noise_var: self.noise_var,
            rate: self.rate,
            n_dit: self.n_dit,
            lambda0_um: self.lambda0_um,
            force: self.force,
            command_line: std::env::args().collect(),
        })
    }
}

/// Run `gravity-ft fit-atmosphere`.
pub fn run(args: &FitAtmosphereArgs, global: &Global) -> Result<()> {
    let summary = gravity_ft::products::atmosphere::run(&args.job()?, &mut |n| {
        output::human(&format!("note: {n}\n"))
    })?;
    output::human(&summary.human_text());
    if global.json {
        output::json(&summary)?;
    }
    Ok(())
}
