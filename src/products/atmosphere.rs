//! What `fit-atmosphere` writes (DESIGN.md §4, §10): the FITS product of the AR(30) atmosphere
//! model, its innovation variance and the asymptotic Kalman gain of every baseline (`ar.fits`),
//! its table copy (Parquet or CSV, streamed and atomic through `crate::io::columnar`), and the
//! summary. The numerics are in `crate::ident::atmosphere_fit`, the table reader in
//! `crate::io::table`; a recording as input goes through the core as [`super::replay`] sets it
//! up. In the library with the other products so that a batch fits models the way the command
//! does; the CLI parses flags and prints.

use super::error::{bail, Context, Result};
use super::identity::TableIdentity;
use super::provenance::Provenance;
use crate::geometry::BASELINE_NAMES;
use crate::ident::ar_fit::ArMethod;
use crate::ident::atmosphere_fit::{fit_atmosphere, product_table, AtmosphereFitConfig};
use crate::io::columnar::{
    read_metadata, ColumnKind, ColumnSpec, ColumnValues, TableFormat, TableWriter,
};
use crate::io::fits::{write_tables, ColumnData, Table};
use crate::io::table::read_baseline_table;
use crate::io::{Header, KeyValue};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Everything one fit needs: the options of `gravity-ft fit-atmosphere`, by the names of its
/// flags.
#[derive(Debug, Clone)]
pub struct AtmosphereJob {
    /// Table of phases (CSV or Parquet, e.g. replay's pol.parquet), or a recording (.fits,
    /// .mcap) whose POL is computed through the core (needs `p2vm` and `piezo`).
    pub input: PathBuf,
    /// P2VM product, for a recording as input.
    pub p2vm: Option<PathBuf>,
    /// Piezo model (identify-piezo), for a recording as input.
    pub piezo: Option<PathBuf>,
    /// Dark instead of the P2VM's, for a recording as input.
    pub dark: Option<PathBuf>,
    /// Exposure of a night log (0-based).
    pub exposure: Option<usize>,
    /// Output product (FITS); the table copy gets the same stem.
    pub output: PathBuf,
    /// Format of the table copy.
    pub format: TableFormat,
    /// AR estimator.
    pub method: ArMethod,
    /// Window length (s); 0 fits the whole series once.
    pub window: f64,
    /// Window step (s).
    pub step: f64,
    /// Measurement-noise variance Σ_w (rad²) instead of the var_* columns.
    pub noise_var: Option<f64>,
    /// Sampling rate (Hz) instead of the one from `time`.
    pub rate: Option<f64>,
    /// Prediction horizon (DIT); `None`: 3 at ≥ 600 Hz, else 2.
    pub n_dit: Option<usize>,
    /// Wavelength converting pol_* (µm) to rad.
    pub lambda0_um: f64,
    /// Overwrite existing products.
    pub force: bool,
    /// The command line that asked for the fit, recorded in the product's header.
    pub command_line: Vec<String>,
}

impl AtmosphereJob {
    /// A job with the CLI's defaults for everything but the input and the product.
    pub fn new(input: PathBuf, output: PathBuf) -> AtmosphereJob {
        AtmosphereJob {
            input,
            p2vm: None,
            piezo: None,
            dark: None,
            exposure: None,
            output,
            format: TableFormat::Parquet,
            method: ArMethod::Burg,
            window: 40.0,
            step: 5.0,
            noise_var: None,
            rate: None,
            n_dit: None,
            lambda0_um: 2.2,
            force: false,
            command_line: vec![],
        }
    }
}

/// The model of one baseline in the last window.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineSummary {
    /// Baseline.
    pub baseline: &'static str,
    /// AR(29) coefficients of the differenced phase.
    pub p: Vec<f64>,
    /// AR(30) coefficients of the phase.
    pub v: Vec<f64>,
    /// Innovation variance σ_v² (rad²).
    pub sigma2: f64,
    /// Measurement-noise variance Σ_w (rad²).
    pub noise_var: f64,
    /// Asymptotic Kalman gain.
    pub kalman_gain: Vec<f64>,
    /// One-step prediction error RMS (rad).
    pub pred1_rms: f64,
    /// n_DIT-step prediction error RMS (rad).
    pub predn_rms: f64,
    /// n_DIT-step persistence error RMS (rad).
    pub persist_rms: f64,
    /// Model PSD against the data's, log-RMS (dex).
    pub psd_log_rms: f64,
}

/// What `fit-atmosphere` reports (`--json`: serialized as is; the text:
/// [`Summary::human_text`]).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// `"fit-atmosphere"`.
    pub command: &'static str,
    /// The table or recording fitted.
    pub input: PathBuf,
    /// The FITS product.
    pub output: PathBuf,
    /// Its table copy.
    pub table: PathBuf,
    /// Sampling rate (Hz).
    pub rate_hz: f64,
    /// Prediction horizon (DIT).
    pub n_dit: usize,
    /// Windows fitted.
    pub windows: usize,
    /// Samples per window.
    pub window_samples: usize,
    /// AR estimator.
    pub method: ArMethod,
    /// Last window, per baseline.
    pub baselines: Vec<BaselineSummary>,
    /// The text, made with the figures of the fit that the JSON leaves out.
    #[serde(skip)]
    human: String,
}

impl Summary {
    /// The human-readable summary.
    pub fn human_text(&self) -> String {
        self.human.clone()
    }
}

/// Fit the atmosphere model of `job.input` and write the product and its table copy: what
/// `gravity-ft fit-atmosphere` does, without printing. The setup's notes of a recording as
/// input go to `note` as they come (before the fit, which can take a while).
pub fn run(job: &AtmosphereJob, note: &mut dyn FnMut(&str)) -> Result<Summary> {
    if !job.input.exists() {
        bail!("{}: no such file", job.input.display());
    }
    if !job.force && job.output.exists() {
        bail!("{} exists; use --force to overwrite", job.output.display());
    }
    let format = job.format;
    let table_path = job.output.with_extension(format.extension());
    if table_path == job.output {
        bail!(
            "{}: the FITS product must not have the extension of its table copy (.{})",
            job.output.display(),
            format.extension()
        );
    }
    if !job.force && table_path.exists() {
        bail!("{} exists; use --force to overwrite", table_path.display());
    }
    let (table, identity, input_catg) = if is_recording(&job.input) {
        recording_pol(job, note)?
    } else {
        // A table of ours (replay's pol.parquet) says what exposure it is of: the model
        // inherits it; a plain table says nothing.
        let metadata = read_metadata(&job.input).unwrap_or_default();
        (
            read_baseline_table(&job.input, job.lambda0_um)?,
            TableIdentity::of_metadata(&metadata),
            super::provenance::TABLE_CATG.to_string(),
        )
    };
    let cfg = AtmosphereFitConfig {
        method: job.method,
        window_s: job.window,
        step_s: job.step,
        noise_var: job.noise_var,
        rate_hz: job.rate,
        n_dit: job.n_dit,
    };
    let fit = fit_atmosphere(
        &table.time_s,
        &table.phase_rad,
        table.noise_var.as_ref(),
        &cfg,
    )
    .with_context(|| format!("fit-atmosphere {}", job.input.display()))?;

    let mut ph = Header::default();
    let s = |x: &str| KeyValue::Str(x.to_string());
    ph.set("ORIGIN", s("gravity-ft fit-atmosphere"), "");
    let opt =
        |v: Option<f64>, absent: &str| v.map_or_else(|| absent.to_string(), |x| x.to_string());
    let mut prov = Provenance::new("fit-atmosphere", &job.command_line)
        .with_raw(&job.input, job.exposure, &input_catg)
        .with_param(
            "method",
            match job.method {
                ArMethod::Burg => "burg",
                ArMethod::YuleWalker => "yule-walker",
            },
        )
        .with_param("window", job.window)
        .with_param("step", job.step)
        .with_param("noise-var", opt(job.noise_var, "measured"))
        .with_param("rate", opt(job.rate, "header"))
        .with_param(
            "n-dit",
            job.n_dit
                .map_or_else(|| "rate".to_string(), |n| n.to_string()),
        )
        .with_param("lambda0-um", job.lambda0_um);
    if is_recording(&job.input) {
        for (path, catg) in [
            (job.p2vm.as_ref(), "P2VM"),
            (job.piezo.as_ref(), "PIEZO_FIT"),
            (job.dark.as_ref(), super::provenance::DARK_CATG),
        ] {
            if let Some(path) = path {
                prov = prov.with_cal(path, catg);
            }
        }
    }
    prov.apply(&mut ph, "AR_FIT")?;
    let product = product_table(&fit);
    // The copy goes to a temporary file first and appears only once the FITS product is written.
    let (specs, values) = table_copy(&product);
    let mut copy = TableWriter::create(&table_path, format, specs, job.force)?;
    copy.set_metadata(identity.metadata("ar"));
    copy.write_batch(&values)?;
    write_tables(&job.output, &ph, &[product], job.force)
        .with_context(|| format!("writing {}", job.output.display()))?;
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
        job.input.display(),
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
        job.output.display(),
        table_path.display()
    );
    Ok(Summary {
        command: "fit-atmosphere",
        input: job.input.clone(),
        output: job.output.clone(),
        table: table_path,
        rate_hz: fit.rate_hz,
        n_dit: fit.n_dit,
        windows: fit.n_windows,
        window_samples: fit.window_samples,
        method: fit.method,
        baselines: last,
        human: h,
    })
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

/// The table copy of the `AR_FIT` table: [`columnar_copy`], with `WINDOW` as `fit_window`
/// (`window` is a reserved word of SQL: `SELECT window FROM` is a DuckDB parser error) and
/// `BASELINE` as the integer `12` … `34` that every table product holds (docs/formats.md).
fn table_copy(product: &Table) -> (Vec<ColumnSpec>, Vec<ColumnValues>) {
    let (mut specs, mut values) = columnar_copy(product);
    for (spec, v) in specs.iter_mut().zip(values.iter_mut()) {
        match (spec.name.as_str(), &*v) {
            ("window", _) => spec.name = "fit_window".into(),
            ("baseline", ColumnValues::Str(names)) => {
                let numbers = names
                    .iter()
                    .map(|n| n.trim().parse::<i64>().unwrap_or(-1))
                    .collect();
                *v = ColumnValues::I64(numbers);
                spec.kind = ColumnKind::I64;
            }
            _ => {}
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
/// them (crate::replay, Eq. "eq:atm").
fn recording_pol(
    job: &AtmosphereJob,
    note: &mut dyn FnMut(&str),
) -> Result<(crate::io::table::BaselineTable, TableIdentity, String)> {
    use crate::geometry::N_BASE;
    use crate::replay::{run, DitRecord, ReplayObserver, ReplaySetup};
    let (Some(p2vm), Some(piezo)) = (&job.p2vm, &job.piezo) else {
        bail!(
            "{} is a recording: its POL needs --p2vm and --piezo (or give replay's pol.parquet)",
            job.input.display()
        );
    };
    let mut rec = crate::io::open_recording(&job.input, job.exposure)
        .with_context(|| format!("opening {}", job.input.display()))?;
    let setup = super::replay::setup(
        &super::replay::CoreInputs {
            p2vm,
            piezo,
            ar: None,
            dark: job.dark.as_deref(),
            initial_state: None,
            config: None,
            gain: None,
            exposure: job
                .exposure
                .or_else(|| crate::io::is_mcap(&job.input).then_some(0)),
            p2vm_max_age_days: super::replay::DEFAULT_P2VM_MAX_AGE_DAYS,
        },
        rec.as_mut(),
    )?;
    for n in &setup.notes {
        note(n);
    }
    let catg = super::provenance::raw_catg(rec.header());
    let identity = TableIdentity::of_recording(
        rec.as_ref(),
        &crate::io::ExposureSource {
            path: job.input.clone(),
            // A night log of one exposure opens without --exposure: exposure 0, as the batch
            // names it.
            exposure: job
                .exposure
                .or_else(|| crate::io::is_mcap(&job.input).then_some(0)),
        },
        &setup.config,
    );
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
    .with_context(|| format!("computing the POL of {}", job.input.display()))?;
    if !stats.pol_available {
        bail!(
            "{}: no PIEZO_DL_OFFSET in OPDC, the POL cannot be computed",
            job.input.display()
        );
    }
    Ok((
        crate::io::table::BaselineTable {
            time_s: c.time,
            phase_rad: c.pol,
            noise_var: Some(c.var),
            columns: std::array::from_fn(|b| format!("pol_{}", crate::geometry::BASELINE_NAMES[b])),
            from_um: false,
        },
        identity,
        catg,
    ))
}
