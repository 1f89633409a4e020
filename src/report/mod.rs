//! `gravity-ft report`: the night's and the archive's tables and the paper's results figures
//! from one or more batch outputs (DESIGN.md §11 "Report"; issue "report").
//!
//! The paper's Sect. "sec:results" is archive work: photons per telescope against K magnitude
//! (Fig. "fig:Photons"), S/N per DIT against photons per DIT for the three frame rates with the
//! theoretical curves (Fig. "fig:SNR", the closed form of Eq. "eq:varPhi" in
//! [`crate::sensitivity`]), residual OPD against S/N with `λ0/(2π S/N)` (Fig.
//! "fig:OPDrms_snr"). A report reads what `batch` wrote and nothing else:
//!
//! - the manifests (`OUT/manifest.parquet`, the shards' `manifest-shard-I-of-N.parquet`),
//!   scanned lazily with polars and merged: an exposure listed by several (a whole batch and
//!   its shards, or two shards that both reached it) is taken once, `done` before `skipped`
//!   before `failed`;
//! - each replayed OBJECT's OUTDIR (`OUT/<night>/<exposure id>/`): `summary.json` (identity,
//!   photons, K magnitude, frame rate, DIT, duration), `baselines.parquet` (one row per
//!   baseline, scanned lazily over all OUTDIRs at once) and `vis.oifits` (V² and closure phases
//!   of the exposure, `INSNAME = GRAVITY_FT`).
//!
//! and writes, into the folder `REPORT` (atomically: a staging folder renamed at the end):
//! `exposures.parquet` (one row per OBJECT exposure of the manifests, replayed or not),
//! `baselines.parquet` (per exposure and baseline, with the exposure's telescope, rate and
//! photons joined), `triangles.parquet` (closure phases), `nights.parquet` (per night and
//! baseline: group-bys of the baselines), the figures as PNG and `report.html` (one page, the
//! figures embedded), and `report.json` (what `--json` prints).
//!
//! Photons per telescope are what the fringe tracker detected: the replay's flux estimates F_t
//! (P2VM outputs summed over channels, ADU per DIT) over the gain (ADU/e⁻), one photo-electron
//! per detected photon; per second at the exposure's frame rate.

pub mod figures;
pub mod html;

use crate::geometry::{BASELINES, TRIANGLES};
use crate::products::staging::Staging;
use polars::prelude::*;
use serde::Serialize;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// An error of `report`: the file and what is wrong with it.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// An input is not a batch output, or one of its files cannot be read.
    #[error("{}: {message}", path.display())]
    Input {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The output exists (without `--force`) or cannot be written.
    #[error("{}: {message}", path.display())]
    Output {
        /// The report folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A table operation failed.
    #[error("tables: {0}")]
    Polars(#[from] PolarsError),
    /// A figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

type Result<T> = std::result::Result<T, ReportError>;

/// What to report on.
#[derive(Debug, Clone)]
pub struct ReportJob {
    /// Batch outputs (`batch -o OUT`), one or several (shards of one batch, or several batches).
    pub inputs: Vec<PathBuf>,
    /// The report folder.
    pub output: PathBuf,
    /// Replace an existing report folder.
    pub force: bool,
    /// λ0 of the residual's noise curve (µm).
    pub lambda0_um: f64,
}

impl ReportJob {
    /// A report of `inputs` into `output`, λ0 = 2.2 µm.
    pub fn new(inputs: Vec<PathBuf>, output: PathBuf) -> ReportJob {
        ReportJob {
            inputs,
            output,
            force: false,
            lambda0_um: 2.2,
        }
    }
}

/// What a report covers and wrote (`report.json`, `--json`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ReportSummary {
    /// The tool and its version.
    pub tool: String,
    /// The batch outputs read.
    pub inputs: Vec<String>,
    /// Manifests merged.
    pub manifests: Vec<String>,
    /// OBJECT exposures in the manifests.
    pub exposures: usize,
    /// Of which replayed.
    pub done: usize,
    /// Skipped (no calibration set, ...).
    pub skipped: usize,
    /// Failed.
    pub failed: usize,
    /// Exposures with a QC flag (tracking below 80 %, fringe jumps).
    pub flagged: usize,
    /// Nights.
    pub nights: Vec<String>,
    /// Files written, relative to the report folder.
    pub products: Vec<String>,
    /// What the report could not use, and why.
    pub notes: Vec<String>,
}

/// One OBJECT entry of the merged manifests.
#[derive(Debug, Clone)]
struct Entry {
    out_dir: PathBuf,
    night: String,
    exposure_id: String,
    status: String,
    message: String,
}

/// Per-exposure figures read from an OUTDIR's `summary.json`.
#[derive(Debug, Clone, Default)]
struct ExposureInfo {
    target: String,
    ra_deg: f64,
    dec_deg: f64,
    mjd_obs: f64,
    date_obs: String,
    telescope: String,
    stations: String,
    rate_hz: f64,
    dit_s: f64,
    duration_s: f64,
    kmag: f64,
    photons_per_dit: [f64; 4],
    tracking_ratio: f64,
    fringe_jumps: i64,
    residual_nm: f64,
}

fn input_err(path: &Path, message: impl Into<String>) -> ReportError {
    ReportError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn plref(p: &Path) -> PlRefPath {
    PlRefPath::new(p.to_string_lossy().as_ref())
}

fn scan(paths: &[PathBuf]) -> PolarsResult<LazyFrame> {
    let args = ScanArgsParquet {
        glob: false,
        ..Default::default()
    };
    LazyFrame::scan_parquet_files(paths.iter().map(|p| plref(p)).collect(), args)
}

/// The manifests of a batch output: `manifest.parquet` and the shards'.
fn manifests_of(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| input_err(dir, format!("not readable: {e}")))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("manifest") && n.ends_with(".parquet"))
        })
        .collect();
    out.sort();
    if out.is_empty() {
        return Err(input_err(
            dir,
            "no manifest.parquet (or manifest-shard-I-of-N.parquet): not a `gravity-ft batch` output",
        ));
    }
    Ok(out)
}

/// The merged manifests' OBJECT entries, one per exposure (`done` preferred), sorted by night
/// and identity.
fn read_manifests(inputs: &[PathBuf], manifests: &mut Vec<String>) -> Result<Vec<Entry>> {
    let mut frames = Vec::new();
    for dir in inputs {
        let files = manifests_of(dir)?;
        for f in &files {
            manifests.push(f.display().to_string());
        }
        let lf = scan(&files)
            .map_err(|e| input_err(dir, format!("manifest: {e}")))?
            .select([
                col("night"),
                col("exposure_id"),
                col("role"),
                col("status"),
                col("message"),
            ])
            .with_column(lit(dir.to_string_lossy().to_string()).alias("out_dir"));
        frames.push(lf);
    }
    let rank = when(col("status").eq(lit("done")))
        .then(lit(0i32))
        .when(col("status").eq(lit("skipped")))
        .then(lit(1i32))
        .otherwise(lit(2i32));
    let df = concat(frames, UnionArgs::default())?
        .filter(col("role").eq(lit("OBJECT")))
        .with_column(rank.alias("status_rank"))
        .sort(
            ["night", "exposure_id", "status_rank"],
            SortMultipleOptions::default().with_maintain_order(true),
        )
        .unique_stable(
            Some(cols(["night", "exposure_id"])),
            UniqueKeepStrategy::First,
        )
        .collect()?;
    let s = |name: &str| strings(&df, name);
    let (night, id, status, message, out_dir) = (
        s("night")?,
        s("exposure_id")?,
        s("status")?,
        s("message")?,
        s("out_dir")?,
    );
    Ok((0..df.height())
        .map(|i| Entry {
            out_dir: PathBuf::from(&out_dir[i]),
            night: night[i].clone(),
            exposure_id: id[i].clone(),
            status: status[i].clone(),
            message: message[i].clone(),
        })
        .collect())
}

fn f(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for k in path {
        x = &x[*k];
    }
    x.as_f64().unwrap_or(f64::NAN)
}

/// A number of `summary.json`'s `identity` (its values are the metadata's strings).
fn id_num(id: &Value, key: &str) -> f64 {
    match &id[key] {
        Value::String(s) => s.trim().parse().unwrap_or(f64::NAN),
        v => v.as_f64().unwrap_or(f64::NAN),
    }
}

fn text(v: &Value, path: &[&str]) -> String {
    let mut x = v;
    for k in path {
        x = &x[*k];
    }
    x.as_str().unwrap_or("").to_string()
}

/// An OUTDIR's `summary.json`, as the report needs it.
fn read_summary(outdir: &Path) -> Result<ExposureInfo> {
    let path = outdir.join("summary.json");
    let bytes = std::fs::read(&path).map_err(|e| input_err(&path, format!("not readable: {e}")))?;
    let v: Value =
        serde_json::from_slice(&bytes).map_err(|e| input_err(&path, format!("not JSON: {e}")))?;
    let id = &v["identity"];
    let st = &v["exposure_stats"];
    let photons: [f64; 4] = std::array::from_fn(|t| {
        st["photons_per_dit"]
            .get(t)
            .and_then(Value::as_f64)
            .unwrap_or(f64::NAN)
    });
    let baselines = v["baselines"].as_array().cloned().unwrap_or_default();
    let mean = |k: &str| -> f64 {
        let xs: Vec<f64> = baselines.iter().filter_map(|b| b[k].as_f64()).collect();
        if xs.is_empty() {
            f64::NAN
        } else {
            xs.iter().sum::<f64>() / xs.len() as f64
        }
    };
    Ok(ExposureInfo {
        target: text(id, &["target"]),
        ra_deg: id_num(id, "ra_deg"),
        dec_deg: id_num(id, "dec_deg"),
        mjd_obs: id_num(id, "mjd_obs"),
        date_obs: text(id, &["date_obs"]),
        telescope: text(id, &["telescope"]),
        stations: text(id, &["stations"]),
        rate_hz: id_num(id, "rate_hz"),
        dit_s: f(st, &["dit_s"]),
        duration_s: f(st, &["duration_s"]),
        kmag: f(st, &["kmag"]),
        photons_per_dit: photons,
        tracking_ratio: mean("tracking_ratio"),
        fringe_jumps: baselines
            .iter()
            .filter_map(|b| b["fringe_jumps"].as_i64())
            .sum(),
        residual_nm: f(&v, &["exposure_residual_rms_nm"]),
    })
}

/// The exposure results' table `ext` of an OIFITS file (EXTVER 20, or 21 for the first
/// polarization), read once for all its columns.
fn exposure_table(path: &Path, ext: &str) -> Option<crate::io::fits::Table> {
    [20, 21]
        .iter()
        .find_map(|&v| crate::io::fits::read_table_version(path, ext, v).ok())
}

/// Channel means (finite values) of `column`, one per row (baseline or triangle).
fn row_means(t: &crate::io::fits::Table, column: &str) -> Option<Vec<f64>> {
    let (values, repeat) = t.f64_values(column)?;
    if repeat == 0 {
        return None;
    }
    Some(
        values
            .chunks(repeat)
            .map(|c| {
                let ok: Vec<f64> = c.iter().copied().filter(|x| x.is_finite()).collect();
                if ok.is_empty() {
                    f64::NAN
                } else {
                    ok.iter().sum::<f64>() / ok.len() as f64
                }
            })
            .collect(),
    )
}

/// Per-exposure rows of baselines or triangles gathered column by column: `night`,
/// `exposure_id`, the item's code and named float values.
struct Gathered {
    item: &'static str,
    names: &'static [&'static str],
    night: Vec<String>,
    exposure_id: Vec<String>,
    code: Vec<i64>,
    values: Vec<Vec<f64>>,
}

impl Gathered {
    fn new(item: &'static str, names: &'static [&'static str]) -> Gathered {
        Gathered {
            item,
            names,
            night: vec![],
            exposure_id: vec![],
            code: vec![],
            values: vec![vec![]; names.len()],
        }
    }

    fn push(&mut self, e: &Entry, code: i64, values: &[f64]) {
        self.night.push(e.night.clone());
        self.exposure_id.push(e.exposure_id.clone());
        self.code.push(code);
        for (column, v) in self.values.iter_mut().zip(values) {
            column.push(*v);
        }
    }

    fn frame(self) -> PolarsResult<DataFrame> {
        let n = self.code.len();
        let mut columns = vec![
            Column::new("night".into(), self.night),
            Column::new("exposure_id".into(), self.exposure_id),
            Column::new(self.item.into(), self.code),
        ];
        for (name, v) in self.names.iter().zip(self.values) {
            columns.push(Column::new((*name).into(), v));
        }
        DataFrame::new(n, columns)
    }
}

fn baseline_code(b: usize) -> i64 {
    let (i, j) = BASELINES[b];
    ((i + 1) * 10 + j + 1) as i64
}

fn triangle_code(t: usize) -> i64 {
    let (i, j, k) = TRIANGLES[t];
    ((i + 1) * 100 + (j + 1) * 10 + k + 1) as i64
}

/// Photons per DIT of a baseline's two telescopes: the mean of their columns.
fn baseline_photons_expr() -> Expr {
    let mut e = lit(f64::NAN);
    for (b, &(i, j)) in BASELINES.iter().enumerate().rev() {
        let mean = (col(format!("photons_per_dit_{}", i + 1))
            + col(format!("photons_per_dit_{}", j + 1)))
            / lit(2.0);
        e = when(col("baseline").eq(lit(baseline_code(b))))
            .then(mean)
            .otherwise(e);
    }
    e
}

/// NaN (an unknown or undefined number: a K magnitude a header lacks, an exposure not
/// replayed) as null in every float column. DuckDB's filter pushed into its scan of a polars
/// file with NaN in a column drops rows: `WHERE tracking_ratio < 0.8` found none of the nine
/// such exposures (each row's comparison was true), with or without the file's min/max
/// statistics; with nulls it finds them.
fn nan_to_null(df: &DataFrame) -> Result<DataFrame> {
    let floats: Vec<Expr> = df
        .columns()
        .iter()
        .filter(|c| c.dtype().is_float())
        .map(|c| col(c.name().clone()).fill_nan(lit(NULL)))
        .collect();
    Ok(df.clone().lazy().with_columns(floats).collect()?)
}

fn write_parquet(df: &DataFrame, path: &Path, product: &str) -> Result<()> {
    let mut df = nan_to_null(df)?;
    let file = std::fs::File::create(path).map_err(|e| ReportError::Output {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let kv = KeyValueMetadata::from_static(vec![
        ("product".into(), product.into()),
        (
            "gravity_ft_version".into(),
            env!("CARGO_PKG_VERSION").into(),
        ),
    ]);
    ParquetWriter::new(file)
        .with_key_value_metadata(Some(kv))
        .finish(&mut df)?;
    Ok(())
}

fn strings(df: &DataFrame, name: &str) -> Result<Vec<String>> {
    Ok(df
        .column(name)?
        .str()?
        .iter()
        .map(|v| v.unwrap_or("").to_string())
        .collect())
}

fn floats(df: &DataFrame, name: &str) -> Result<Vec<f64>> {
    Ok(df
        .column(name)?
        .cast(&DataType::Float64)?
        .f64()?
        .iter()
        .map(|v| v.unwrap_or(f64::NAN))
        .collect())
}

fn ints(df: &DataFrame, name: &str) -> Result<Vec<i64>> {
    Ok(df
        .column(name)?
        .cast(&DataType::Int64)?
        .i64()?
        .iter()
        .map(|v| v.unwrap_or(0))
        .collect())
}

/// Make the report (module documentation). `progress(done, total)` is called per exposure read.
pub fn run(job: &ReportJob, progress: &mut dyn FnMut(usize, usize)) -> Result<ReportSummary> {
    if job.inputs.is_empty() {
        return Err(input_err(Path::new("."), "no batch output given"));
    }
    if job.output.exists() && !job.force {
        return Err(ReportError::Output {
            path: job.output.clone(),
            message: "exists: give --force to replace it".into(),
        });
    }
    let mut manifests = Vec::new();
    let entries = read_manifests(&job.inputs, &mut manifests)?;
    let mut notes = Vec::new();

    // Per exposure: the manifest's status, and the replay's summary where it is done.
    let n = entries.len();
    let mut infos: Vec<Option<ExposureInfo>> = Vec::with_capacity(n);
    let mut baseline_files = Vec::new();
    let mut v2_rows = Gathered::new("baseline", &["mean_v2"]);
    let mut t3_rows = Gathered::new("triangle", &["t3phi_deg", "t3phi_err_deg", "t3amp"]);
    for (k, e) in entries.iter().enumerate() {
        progress(k, n);
        if e.status != "done" {
            infos.push(None);
            continue;
        }
        let outdir = e.out_dir.join(&e.night).join(&e.exposure_id);
        let info = read_summary(&outdir)?;
        let bl = outdir.join("baselines.parquet");
        if !bl.is_file() {
            return Err(input_err(
                &bl,
                "missing (the manifest says the exposure is done)",
            ));
        }
        baseline_files.push(bl);
        let vis = outdir.join("vis.oifits");
        match exposure_table(&vis, "OI_VIS2").and_then(|t| row_means(&t, "VIS2DATA")) {
            Some(v2) => {
                for (b, x) in v2.iter().take(BASELINES.len()).enumerate() {
                    v2_rows.push(e, baseline_code(b), &[*x]);
                }
            }
            None => notes.push(format!(
                "{}: no V² (vis.oifits missing or without OI_VIS2)",
                e.exposure_id
            )),
        }
        let t3 = exposure_table(&vis, "OI_T3");
        let t3_means = |c: &str| t3.as_ref().and_then(|t| row_means(t, c));
        if let (Some(phi), Some(err), Some(amp)) =
            (t3_means("T3PHI"), t3_means("T3PHIERR"), t3_means("T3AMP"))
        {
            for t in 0..TRIANGLES.len().min(phi.len()) {
                let at = |v: &[f64]| v.get(t).copied().unwrap_or(f64::NAN);
                t3_rows.push(e, triangle_code(t), &[phi[t], at(&err), at(&amp)]);
            }
        }
        infos.push(Some(info));
    }
    progress(n, n);

    // exposures.parquet
    let get = |g: &dyn Fn(&ExposureInfo) -> f64| -> Vec<f64> {
        infos
            .iter()
            .map(|i| i.as_ref().map_or(f64::NAN, g))
            .collect()
    };
    let gets = |g: &dyn Fn(&ExposureInfo) -> String| -> Vec<String> {
        infos
            .iter()
            .map(|i| i.as_ref().map_or_else(String::new, g))
            .collect()
    };
    let mut columns: Vec<Column> = vec![
        Column::new(
            "night".into(),
            entries.iter().map(|e| e.night.clone()).collect::<Vec<_>>(),
        ),
        Column::new(
            "exposure_id".into(),
            entries
                .iter()
                .map(|e| e.exposure_id.clone())
                .collect::<Vec<_>>(),
        ),
        Column::new(
            "status".into(),
            entries.iter().map(|e| e.status.clone()).collect::<Vec<_>>(),
        ),
        Column::new(
            "message".into(),
            entries
                .iter()
                .map(|e| e.message.clone())
                .collect::<Vec<_>>(),
        ),
        Column::new("target".into(), gets(&|i| i.target.clone())),
        Column::new("ra_deg".into(), get(&|i| i.ra_deg)),
        Column::new("dec_deg".into(), get(&|i| i.dec_deg)),
        Column::new("mjd_obs".into(), get(&|i| i.mjd_obs)),
        Column::new("date_obs".into(), gets(&|i| i.date_obs.clone())),
        Column::new("telescope".into(), gets(&|i| i.telescope.clone())),
        Column::new("stations".into(), gets(&|i| i.stations.clone())),
        Column::new("rate_hz".into(), get(&|i| i.rate_hz)),
        Column::new("dit_s".into(), get(&|i| i.dit_s)),
        Column::new("duration_s".into(), get(&|i| i.duration_s)),
        Column::new("kmag".into(), get(&|i| i.kmag)),
    ];
    for t in 0..4 {
        columns.push(Column::new(
            format!("photons_per_dit_{}", t + 1).into(),
            get(&|i| i.photons_per_dit[t]),
        ));
    }
    for t in 0..4 {
        columns.push(Column::new(
            format!("photons_per_s_{}", t + 1).into(),
            get(&|i| i.photons_per_dit[t] * i.rate_hz),
        ));
    }
    columns.push(Column::new(
        "photons_per_dit".into(),
        get(&|i| i.photons_per_dit.iter().sum::<f64>() / 4.0),
    ));
    columns.push(Column::new(
        "photons_per_s".into(),
        get(&|i| i.photons_per_dit.iter().sum::<f64>() / 4.0 * i.rate_hz),
    ));
    columns.push(Column::new(
        "tracking_ratio".into(),
        get(&|i| i.tracking_ratio),
    ));
    columns.push(Column::new(
        "fringe_jumps".into(),
        infos
            .iter()
            .map(|i| i.as_ref().map_or(0, |i| i.fringe_jumps))
            .collect::<Vec<i64>>(),
    ));
    columns.push(Column::new(
        "residual_rms_nm".into(),
        get(&|i| i.residual_nm),
    ));
    let qc_tracking: Vec<bool> = infos
        .iter()
        .map(|i| {
            i.as_ref()
                .is_some_and(|i| i.tracking_ratio.is_nan() || i.tracking_ratio < 0.8)
        })
        .collect();
    let qc_jumps: Vec<bool> = infos
        .iter()
        .map(|i| i.as_ref().is_some_and(|i| i.fringe_jumps > 0))
        .collect();
    columns.push(Column::new(
        "qc_tracking_below_80".into(),
        qc_tracking.clone(),
    ));
    columns.push(Column::new("qc_fringe_jumps".into(), qc_jumps.clone()));
    let exposures = DataFrame::new(n, columns)?;

    // baselines.parquet: every OUTDIR's table at once, with the exposure's context joined.
    let context = exposures.clone().lazy().select([
        col("night"),
        col("exposure_id"),
        col("telescope"),
        col("rate_hz"),
        col("kmag"),
        col("mjd_obs"),
        col("photons_per_dit_1"),
        col("photons_per_dit_2"),
        col("photons_per_dit_3"),
        col("photons_per_dit_4"),
    ]);
    let v2 = v2_rows.frame()?;
    let keys = [col("night"), col("exposure_id")];
    let mut baselines = if baseline_files.is_empty() {
        notes
            .push("no replayed exposure: the baseline, triangle and night tables are empty".into());
        None
    } else {
        Some(
            scan(&baseline_files)?
                .join(
                    context,
                    keys.clone(),
                    keys.clone(),
                    JoinArgs::new(JoinType::Left),
                )
                .join(
                    v2.lazy(),
                    [col("night"), col("exposure_id"), col("baseline")],
                    [col("night"), col("exposure_id"), col("baseline")],
                    JoinArgs::new(JoinType::Left),
                )
                .with_column(baseline_photons_expr().alias("photons_per_dit"))
                .select([all()
                    .exclude_cols([
                        "photons_per_dit_1",
                        "photons_per_dit_2",
                        "photons_per_dit_3",
                        "photons_per_dit_4",
                    ])
                    .as_expr()])
                .sort(
                    ["night", "exposure_id", "baseline"],
                    SortMultipleOptions::default(),
                )
                .collect()?,
        )
    };
    if let Some(b) = baselines.as_mut() {
        // Fig. "fig:SNR"'s curve at each point: the S/N `sensitivity` expects for the
        // baseline's photons at its rate (photon and sky noise, V = 1).
        let (tel, rate, ph) = (
            strings(b, "telescope")?,
            floats(b, "rate_hz")?,
            floats(b, "photons_per_dit")?,
        );
        let theory: Vec<f64> = (0..b.height())
            .map(|k| {
                let t = match tel[k].as_str() {
                    "UT" => crate::sensitivity::Telescope::Ut,
                    "AT" => crate::sensitivity::Telescope::At,
                    _ => return f64::NAN,
                };
                if !(rate[k] > 0.0 && ph[k] > 0.0) {
                    return f64::NAN;
                }
                crate::sensitivity::SensitivityParams::new(t, rate[k])
                    .noise()
                    .snr(ph[k])
            })
            .collect();
        b.with_column(Column::new("snr_theory".into(), theory))?;
    }
    let triangles = t3_rows.frame()?;
    // nights.parquet: per night and baseline.
    let nights = match &baselines {
        Some(b) => Some(
            b.clone()
                .lazy()
                .group_by_stable([col("night"), col("telescope"), col("baseline")])
                .agg([
                    len().cast(DataType::Int64).alias("exposures"),
                    col("rms_nm").median().alias("median_rms_nm"),
                    col("rms_nm_noise_subtracted")
                        .median()
                        .alias("median_rms_nm_noise_subtracted"),
                    col("median_snr").median().alias("median_snr"),
                    col("tracking_ratio").mean().alias("mean_tracking_ratio"),
                    col("fringe_jumps").sum().alias("fringe_jumps"),
                    col("mean_v2").mean().alias("mean_v2"),
                ])
                .sort(["night", "baseline"], SortMultipleOptions::default())
                .collect()?,
        ),
        None => None,
    };

    // Write everything into a staging folder, renamed into place at the end.
    let inputs: Vec<&Path> = job.inputs.iter().map(PathBuf::as_path).collect();
    let staging =
        Staging::with_marker(&job.output, job.force, &inputs, "report.json").map_err(|e| {
            ReportError::Output {
                path: job.output.clone(),
                message: e.to_string(),
            }
        })?;
    let dir = staging.dir().to_path_buf();
    let mut products = vec![];
    write_parquet(
        &exposures,
        &dir.join("exposures.parquet"),
        "report_exposures",
    )?;
    products.push("exposures.parquet".to_string());
    if let Some(b) = baselines.as_ref() {
        write_parquet(b, &dir.join("baselines.parquet"), "report_baselines")?;
        products.push("baselines.parquet".into());
    }
    write_parquet(
        &triangles,
        &dir.join("triangles.parquet"),
        "report_triangles",
    )?;
    products.push("triangles.parquet".into());
    if let Some(ni) = nights.as_ref() {
        write_parquet(ni, &dir.join("nights.parquet"), "report_nights")?;
        products.push("nights.parquet".into());
    }

    // Figures.
    let nights_list: Vec<String> = {
        let mut v: Vec<String> = entries.iter().map(|e| e.night.clone()).collect();
        v.dedup();
        v
    };
    let exp_points: Vec<figures::ExposurePoint> = entries
        .iter()
        .zip(&infos)
        .filter_map(|(e, i)| {
            i.as_ref().map(|i| figures::ExposurePoint {
                night: e.night.clone(),
                telescope: i.telescope.clone(),
                rate_hz: i.rate_hz,
                kmag: i.kmag,
                photons_per_s: i.photons_per_dit.iter().sum::<f64>() / 4.0 * i.rate_hz,
                tracking_ratio: i.tracking_ratio,
                mjd_obs: i.mjd_obs,
            })
        })
        .collect();
    let bl_points: Vec<figures::BaselinePoint> = match &baselines {
        Some(b) => {
            let (night, tel) = (strings(b, "night")?, strings(b, "telescope")?);
            let (base, rate, ph, snr, rms, tr, mjd) = (
                ints(b, "baseline")?,
                floats(b, "rate_hz")?,
                floats(b, "photons_per_dit")?,
                floats(b, "median_snr")?,
                floats(b, "rms_nm")?,
                floats(b, "tracking_ratio")?,
                floats(b, "mjd_obs")?,
            );
            (0..b.height())
                .map(|k| figures::BaselinePoint {
                    night: night[k].clone(),
                    baseline: base[k],
                    rate_hz: rate[k],
                    telescope: tel[k].clone(),
                    photons_per_dit: ph[k],
                    median_snr: snr[k],
                    rms_nm: rms[k],
                    tracking_ratio: tr[k],
                    mjd_obs: mjd[k],
                })
                .collect()
        }
        None => vec![],
    };
    let mut figs: Vec<html::Figure> = vec![];
    let mut draw =
        |name: &str, caption: &str, r: std::result::Result<(), crate::plot::PlotError>| {
            let path = dir.join(name);
            let name = name.to_string();
            match r {
                Ok(()) => match std::fs::read(&path) {
                    Ok(png) => {
                        products.push(name.clone());
                        figs.push(html::Figure {
                            caption: caption.into(),
                            file: name.clone(),
                            png,
                        });
                    }
                    Err(e) => notes.push(format!("{name}: {e}")),
                },
                Err(e) => notes.push(format!("{name} not drawn: {e}")),
            }
        };
    draw(
        "plots/photons_vs_k.png",
        "Photons per telescope per second against K (Fig. \"fig:Photons\")",
        figures::photons_vs_k(&exp_points).write_png(&dir.join("plots/photons_vs_k.png")),
    );
    draw(
        "plots/snr_vs_photons.png",
        "S/N per DIT against photons per telescope per DIT (Fig. \"fig:SNR\")",
        figures::snr_vs_photons(&bl_points).write_png(&dir.join("plots/snr_vs_photons.png")),
    );
    draw(
        "plots/residual_vs_snr.png",
        "Residual OPD against S/N (Fig. \"fig:OPDrms_snr\")",
        figures::residual_vs_snr(&bl_points, job.lambda0_um)
            .write_png(&dir.join("plots/residual_vs_snr.png")),
    );
    for night in &nights_list {
        let pts: Vec<figures::BaselinePoint> = bl_points
            .iter()
            .filter(|p| &p.night == night)
            .cloned()
            .collect();
        if pts.is_empty() {
            continue;
        }
        let safe: String = night
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let name = format!("plots/night_{safe}.png");
        let r = figures::night_figure(night, &pts).write_png(&dir.join(&name));
        draw(&name, &format!("Night {night}"), r);
    }

    // The page.
    let rows: Vec<html::ExposureRow> = entries
        .iter()
        .zip(&infos)
        .zip(qc_tracking.iter().zip(&qc_jumps))
        .map(|((e, i), (&qt, &qj))| {
            let mut qc = vec![];
            if qt {
                qc.push("tracking < 80 %".to_string());
            }
            if qj {
                qc.push("fringe jumps".to_string());
            }
            html::ExposureRow {
                night: e.night.clone(),
                exposure_id: e.exposure_id.clone(),
                target: i.as_ref().map_or_else(String::new, |i| i.target.clone()),
                telescope: i.as_ref().map_or_else(String::new, |i| i.telescope.clone()),
                rate_hz: i.as_ref().map_or(f64::NAN, |i| i.rate_hz),
                kmag: i.as_ref().map_or(f64::NAN, |i| i.kmag),
                status: e.status.clone(),
                tracking_ratio: i.as_ref().map_or(f64::NAN, |i| i.tracking_ratio),
                fringe_jumps: i.as_ref().map_or(0, |i| i.fringe_jumps),
                residual_nm: i.as_ref().map_or(f64::NAN, |i| i.residual_nm),
                qc,
                message: e.message.clone(),
            }
        })
        .collect();
    let count = |s: &str| entries.iter().filter(|e| e.status == s).count();
    let flagged = rows.iter().filter(|r| !r.qc.is_empty()).count();
    let summary_lines = vec![
        format!(
            "{} OBJECT exposures over {} nights: {} replayed, {} skipped, {} failed; {} with a QC flag",
            n,
            nights_list.len(),
            count("done"),
            count("skipped"),
            count("failed"),
            flagged
        ),
        format!("batch outputs: {}", job.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")),
        format!("made by gravity-ft {}", env!("CARGO_PKG_VERSION")),
    ];
    let page = html::page("gravity-ft report", &summary_lines, &figs, &rows);
    std::fs::write(dir.join("report.html"), page).map_err(|e| ReportError::Output {
        path: dir.join("report.html"),
        message: e.to_string(),
    })?;
    products.push("report.html".into());
    products.push("report.json".into());
    let summary = ReportSummary {
        tool: format!("gravity-ft {}", env!("CARGO_PKG_VERSION")),
        inputs: job.inputs.iter().map(|p| p.display().to_string()).collect(),
        manifests,
        exposures: n,
        done: count("done"),
        skipped: count("skipped"),
        failed: count("failed"),
        flagged,
        nights: nights_list,
        products,
        notes,
    };
    let json = serde_json::to_vec_pretty(&summary).unwrap_or_default();
    std::fs::write(dir.join("report.json"), json).map_err(|e| ReportError::Output {
        path: dir.join("report.json"),
        message: e.to_string(),
    })?;
    staging.commit().map_err(|e| ReportError::Output {
        path: job.output.clone(),
        message: e.to_string(),
    })?;
    Ok(summary)
}
