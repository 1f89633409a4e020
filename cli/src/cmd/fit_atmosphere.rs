//! `gravity-ft fit-atmosphere`: the AR(30) atmosphere model, its innovation variance and the
//! asymptotic Kalman gain of every baseline from a table of pseudo-open-loop phases (DESIGN.md §4,
//! §10). The numerics are in `gravity_ft::ident::atmosphere_fit`, the table reader in
//! `gravity_ft::io::table`. Besides the FITS product, a Parquet (or CSV) copy of its table is
//! written next to it, streamed and atomic through `gravity_ft::io::columnar` (DESIGN.md §7).

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use gravity_ft::geometry::BASELINE_NAMES;
use gravity_ft::ident::ar_fit::ArMethod;
use gravity_ft::ident::atmosphere_fit::{fit_atmosphere, product_table, AtmosphereFitConfig};
use gravity_ft::io::columnar::{ColumnSpec, ColumnValues, TableFormat, TableWriter};
use gravity_ft::io::fits::{write_tables, ColumnData, Table};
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
    /// Exposure of a night log (0-based)
    #[arg(long, value_name = "N")]
    pub exposure: Option<usize>,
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
    table: &'a Path,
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
    let format = TableFormat::from(args.format);
    let table_path = args.output.with_extension(format.extension());
    if table_path == args.output {
        bail!(
            "{}: the FITS product must not have the extension of its table copy (.{})",
            args.output.display(),
            format.extension()
        );
    }
    if !args.force && table_path.exists() {
        bail!("{} exists; use --force to overwrite", table_path.display());
    }
    let table = if is_recording(&args.input) {
        recording_pol(args)?
    } else {
        read_baseline_table(&args.input, args.lambda0_um)?
    };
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
    let product = product_table(&fit);
    // The copy goes to a temporary file first and appears only once the FITS product is written.
    let (specs, values) = columnar_copy(&product);
    let mut copy = TableWriter::create(&table_path, format, specs, args.force)?;
    copy.write_batch(&values)?;
    write_tables(&args.output, &ph, &[product], args.force)
        .with_context(|| format!("writing {}", args.output.display()))?;
    copy.finish()?;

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
    let _ = writeln!(
        h,
        "  wrote {} and {}",
        args.output.display(),
        table_path.display()
    );
    output::human(&h);
    if global.json {
        output::json(&Summary {
            command: "fit-atmosphere",
            input: &args.input,
            output: &args.output,
            table: &table_path,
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

/// The FITS product table as flat columns: names in lower case, a cell of `k > 1` values as `k`
/// columns `name_1`…`name_k`; integers (16 to 64 bits) as i64, floats as f64, logicals as bool,
/// complex values as two f64 columns `name_re`/`name_im` (split the same way).
pub fn columnar_copy(table: &Table) -> (Vec<ColumnSpec>, Vec<ColumnValues>) {
    let mut specs = Vec::new();
    let mut values = Vec::new();
    for c in &table.columns {
        let name = c.name.to_lowercase();
        let repeat = c.data.repeat();
        let ints = |v: Vec<i64>| vec![(name.clone(), ColumnValues::I64(v))];
        let floats = |v: Vec<f64>| vec![(name.clone(), ColumnValues::F64(v))];
        let complex = |re: Vec<f64>, im: Vec<f64>| {
            vec![
                (format!("{name}_re"), ColumnValues::F64(re)),
                (format!("{name}_im"), ColumnValues::F64(im)),
            ]
        };
        let flat: Vec<(String, ColumnValues)> = match &c.data {
            ColumnData::F64 { values: v, .. } => floats(v.clone()),
            ColumnData::F32 { values: v, .. } => floats(v.iter().map(|&x| f64::from(x)).collect()),
            ColumnData::I16 { values: v, .. } => ints(v.iter().map(|&x| i64::from(x)).collect()),
            ColumnData::I32 { values: v, .. } => ints(v.iter().map(|&x| i64::from(x)).collect()),
            ColumnData::I64 { values: v, .. } => ints(v.clone()),
            ColumnData::Bool { values: v, .. } => {
                vec![(name.clone(), ColumnValues::Bool(v.clone()))]
            }
            ColumnData::C32 { values: v, .. } => complex(
                v.iter().map(|z| f64::from(z.re)).collect(),
                v.iter().map(|z| f64::from(z.im)).collect(),
            ),
            ColumnData::C64 { values: v, .. } => complex(
                v.iter().map(|z| z.re).collect(),
                v.iter().map(|z| z.im).collect(),
            ),
            ColumnData::Str { values: v, .. } => vec![(
                name.clone(),
                ColumnValues::Str(v.iter().map(|x| x.trim_end().to_string()).collect()),
            )],
        };
        for (base, all) in flat {
            if repeat == 1 {
                specs.push(spec_like(&base, &all));
                values.push(all);
                continue;
            }
            for k in 0..repeat {
                let pick = |n: usize| (k..n).step_by(repeat);
                let part = match &all {
                    ColumnValues::F64(v) => {
                        ColumnValues::F64(pick(v.len()).map(|i| v[i]).collect())
                    }
                    ColumnValues::I64(v) => {
                        ColumnValues::I64(pick(v.len()).map(|i| v[i]).collect())
                    }
                    ColumnValues::Bool(v) => {
                        ColumnValues::Bool(pick(v.len()).map(|i| v[i]).collect())
                    }
                    ColumnValues::Str(v) => {
                        ColumnValues::Str(pick(v.len()).map(|i| v[i].clone()).collect())
                    }
                };
                let col = format!("{base}_{}", k + 1);
                specs.push(spec_like(&col, &part));
                values.push(part);
            }
        }
    }
    (specs, values)
}

/// The spec of a column named `name` holding `v`.
fn spec_like(name: &str, v: &ColumnValues) -> ColumnSpec {
    ColumnSpec {
        name: name.to_string(),
        kind: v.kind(),
    }
}

/// A FITS exposure or an MCAP night log (rather than a table).
fn is_recording(path: &Path) -> bool {
    let name = path.to_string_lossy().to_ascii_lowercase();
    [".fits", ".fit", ".mcap"].iter().any(|e| name.ends_with(e))
}

/// POL (rad) and measured phase variance of a recording, through the core as `replay` computes
/// them (gravity_ft::replay, Eq. "eq:atm").
fn recording_pol(args: &FitAtmosphereArgs) -> Result<gravity_ft::io::table::BaselineTable> {
    use gravity_ft::geometry::N_BASE;
    use gravity_ft::replay::{run, DitRecord, ReplayObserver, ReplaySetup};
    let (Some(p2vm), Some(piezo)) = (&args.p2vm, &args.piezo) else {
        bail!(
            "{} is a recording: its POL needs --p2vm and --piezo (or give replay's pol.parquet)",
            args.input.display()
        );
    };
    let mut rec = gravity_ft::io::open_recording(&args.input, args.exposure)
        .with_context(|| format!("opening {}", args.input.display()))?;
    let setup = gravity_ft::products::replay::setup(
        &gravity_ft::products::replay::CoreInputs {
            p2vm,
            piezo,
            ar: None,
            dark: args.dark.as_deref(),
            initial_state: None,
            config: None,
            gain: None,
            exposure: args
                .exposure
                .or_else(|| gravity_ft::io::is_mcap(&args.input).then_some(0)),
        },
        rec.as_mut(),
    )?;
    for n in &setup.notes {
        output::human(&format!("note: {n}\n"));
    }
    struct Collect {
        time: Vec<f64>,
        pol: [Vec<f64>; N_BASE],
        var: [Vec<f64>; N_BASE],
    }
    impl ReplayObserver for Collect {
        fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
            self.time.push(d.time_us as f64 * 1e-6);
            for b in 0..N_BASE {
                self.pol[b].push(d.pol.pol[b]);
                self.var[b].push(d.telemetry.var_phi[b]);
            }
            Ok(())
        }
    }
    let mut c = Collect {
        time: vec![],
        pol: Default::default(),
        var: Default::default(),
    };
    let stats = run(
        rec.as_mut(),
        ReplaySetup {
            config: setup.config,
            instrument: setup.instrument,
            initial_state: None,
            frames: None,
            pol_taps: Some(setup.pol_taps),
        },
        &mut c,
        &mut |_, _| {},
    )
    .with_context(|| format!("computing the POL of {}", args.input.display()))?;
    if !stats.pol_available {
        bail!(
            "{}: no PIEZO_DL_OFFSET in OPDC, the POL cannot be computed",
            args.input.display()
        );
    }
    Ok(gravity_ft::io::table::BaselineTable {
        time_s: c.time,
        phase_rad: c.pol,
        noise_var: Some(c.var),
        columns: std::array::from_fn(|b| {
            format!("pol_{}", gravity_ft::geometry::BASELINE_NAMES[b])
        }),
        from_um: false,
    })
}
