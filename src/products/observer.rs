//! The observer of a replay's DITs, [`Products`]: it turns each DIT into table rows (streamed in
//! row groups), feeds the bounded-memory accumulators (Welch PSDs, residual windows,
//! visibilities, decimated plot series), and at the end writes the products and the summary.
//! Memory does not grow with the exposure except for what `--controller` needs (the POL and
//! flux per DIT for the re-run, said in the CLI's help). In the library, not the CLI, so that a
//! batch of replays in one process writes exactly what `gravity-ft replay` writes.

use super::error::{bail, Context, ProductError, Result};
use super::identity::TableIdentity;
use super::plots::{self, PlotSeries};
use super::summary::{
    missing_opdc, BaselineSummary, InputFile, PsdSummary, RerunSummary, Summary, VisSummary,
};
use crate::analysis::debias::{DebiasedVis, FrameVis, VisAccumulator, VisResult};
use crate::analysis::psd::{rejection, Integration, Psd, PsdError, WelchPair};
use crate::analysis::rerun::{rerun_all, Controller, RerunInput};
use crate::analysis::residuals::{ResidualAccumulator, ResidualRow, RESIDUAL_COLUMNS};
use crate::config::CoreConfig;
use crate::geometry::{BASELINE_NAMES, N_BASE, N_TEL, N_TRI};
use crate::ident::ar_fit::{fit_atmosphere_model, ArMethod};
use crate::instrument::Instrument;
use crate::io::columnar::{
    write_table_with_metadata, ColumnSpec, ColumnValues, TableFormat, TableWriter,
};
use crate::io::oifits::{write_oifits_with, Apart, OifitsProduct};
use crate::io::{Header, IoError, Layout};
use crate::replay::{DitRecord, ReplayObserver, ReplayStats};
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// The phase-delay controller of the re-run (`--controller`), on the reconstructed POL.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RerunController {
    /// The core's model (random walk, or `--ar`).
    Default,
    /// An AR(30) fitted on this exposure's POL, asymptotic Kalman gain.
    RecordedModel,
    /// The same model with a time-varying Kalman filter (covariance propagated every DIT).
    TimeVaryingKalman,
}

/// Rows handed to a table's writer thread at a time: 1.2 MB of telemetry, which the writer
/// transposes while it is still in cache (the writer makes row groups of 16384 rows).
const CHUNK: usize = 1024;
/// The shortest Welch segment of `psd.parquet` (`--nperseg`'s lower bound too): below it a
/// spectrum has too few frequencies to plot or fit.
pub const MIN_PSD_SEGMENT: usize = 16;

/// Points kept per time series for the plots.
const PLOT_POINTS: usize = 4000;

const TEL: [&str; N_TEL] = ["1", "2", "3", "4"];
const TRI: [&str; N_TRI] = ["123", "124", "134", "234"];

/// Which per-DIT tables a replay writes (`--tables`).
///
/// The telemetry table is most of a replay's size (161 MB of 206 MB for a 300 s exposure) and
/// of what it moves through memory; a survey that keeps only the figures of its exposures can
/// leave it out. Every other product is the same either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Tables {
    /// POL, PSD, residual tables, OIFITS, plots and summary; no `telemetry` table.
    Minimal,
    /// Everything, the per-DIT `telemetry` table included (the default).
    #[default]
    Full,
}

impl Tables {
    /// `minimal` or `full`, as the CLI and the batch's configuration hash spell it.
    pub fn name(self) -> &'static str {
        match self {
            Tables::Minimal => "minimal",
            Tables::Full => "full",
        }
    }
}

/// Options of the products.
pub struct ProductOptions {
    /// Staging directory.
    pub dir: PathBuf,
    /// Table format of telemetry, pol and psd.
    pub format: TableFormat,
    /// Welch segment length.
    pub nperseg: usize,
    /// Frames of the exposure.
    pub n_frames: usize,
    /// The core's configuration.
    pub config: CoreConfig,
    /// The instrument.
    pub instrument: Instrument,
    /// The recording's primary header.
    pub header: Header,
    /// The recording's layout.
    pub layout: Layout,
    /// Keep POL and flux per DIT for `--controller`.
    pub keep_for_rerun: bool,
    /// Keywords for the primary header of `vis.oifits` beyond the OIFITS ones: the
    /// recording's `ESO` keywords.
    pub vis_keywords: Header,
    /// The provenance of `vis.oifits` ([`super::provenance`]), applied when it is written
    /// with the BLAKE3 digests of the inputs' checksums (so that no input is read twice).
    pub vis_provenance: super::provenance::Provenance,
    /// Write the telemetry table ([`Tables::Full`]) or not.
    pub tables: Tables,
    /// What the tables are of: their key-value metadata, and the `night` and `exposure_id`
    /// columns of the residual and baseline tables.
    pub identity: TableIdentity,
}

/// Columns of a table built row by row: the same function names the columns once (`Spec`) and
/// pushes the values of every row (`Values`), so names and values cannot disagree. Values go
/// into two row-major buffers, the float32 columns' as `f32` and the others' as `f64`
/// (integers below 2⁵³ and booleans as 0/1 are exact), which costs one store per value on the
/// replay's thread; the writer thread hands the batch to [`TableWriter::write_rows_split`],
/// which transposes it.
enum Cols<'a> {
    Spec(Vec<ColumnSpec>),
    Values(&'a mut Rows),
}

/// A batch of rows of a streamed table, as [`TableWriter::write_rows_split`] takes them.
#[derive(Default)]
struct Rows {
    doubles: Vec<f64>,
    singles: Vec<f32>,
}

impl Rows {
    fn with_capacity(rows: usize, widths: (usize, usize)) -> Rows {
        Rows {
            doubles: Vec::with_capacity(rows * widths.0),
            singles: Vec::with_capacity(rows * widths.1),
        }
    }

    fn widths(&self) -> (usize, usize) {
        (self.doubles.len(), self.singles.len())
    }

    fn is_empty(&self) -> bool {
        self.doubles.is_empty() && self.singles.is_empty()
    }

    fn clear(&mut self) {
        self.doubles.clear();
        self.singles.clear();
    }
}

impl Cols<'_> {
    // Every row goes through these: the value arms are inlined into the row function (a hint
    // was not enough: LLVM kept `f32s` a call, 45 instructions for six values), the naming
    // arms (once per table) are kept out of line.
    #[inline(always)]
    fn f64(&mut self, prefix: &str, suffix: &str, v: f64) {
        match self {
            Cols::Spec(s) => named(s, ColumnSpec::f64, prefix, suffix),
            Cols::Values(row) => row.doubles.push(v),
        }
    }
    #[inline(always)]
    fn i64(&mut self, column: &str, v: i64) {
        match self {
            Cols::Spec(s) => named(s, ColumnSpec::i64, column, ""),
            Cols::Values(row) => row.doubles.push(v as f64),
        }
    }
    #[inline(always)]
    fn bool(&mut self, prefix: &str, suffix: &str, v: bool) {
        match self {
            Cols::Spec(s) => named(s, ColumnSpec::bool, prefix, suffix),
            Cols::Values(row) => row.doubles.push(if v { 1.0 } else { 0.0 }),
        }
    }
    /// A family of columns, one per name. The length is a constant, so that the copy into the
    /// row is a few vector moves rather than a call of `memcpy` (which took 3 % of a replay).
    #[inline(always)]
    fn f64s<const N: usize>(&mut self, prefix: &str, names: &[&str; N], v: &[f64; N]) {
        match self {
            Cols::Spec(s) => named_family(s, ColumnSpec::f64, prefix, names),
            Cols::Values(row) => row.doubles.extend_from_slice(v),
        }
    }
    /// Values stored in single precision: those recorded so (the OPDC columns), and the
    /// estimators, whose noise is far above float32's resolution.
    #[inline(always)]
    fn f32s<const N: usize>(&mut self, prefix: &str, names: &[&str; N], v: &[f64; N]) {
        match self {
            Cols::Spec(s) => named_family(s, ColumnSpec::f32, prefix, names),
            Cols::Values(row) => row.singles.extend(v.map(|x| x as f32)),
        }
    }
}

#[cold]
fn named(specs: &mut Vec<ColumnSpec>, kind: fn(String) -> ColumnSpec, prefix: &str, suffix: &str) {
    specs.push(kind(format!("{prefix}{suffix}")));
}

#[cold]
fn named_family(
    specs: &mut Vec<ColumnSpec>,
    kind: fn(String) -> ColumnSpec,
    prefix: &str,
    names: &[&str],
) {
    for n in names {
        named(specs, kind, prefix, n);
    }
}

/// Row buffers of a streamed table: one being filled, the others queued for or being encoded by
/// its writer. Two (double buffering) left a core idle 12 % of a replay, whenever the writer
/// thread waited for a core while the replay waited for its buffer; four absorb that (the
/// share of a replay's CPU time in its wall clock went from 1.76 to 1.85 cores).
const TABLE_BUFFERS: usize = 4;

/// A table streamed to a writer thread in chunks of [`CHUNK`] rows. Transposing and encoding
/// run on that thread, so that they overlap the replay; the [`TABLE_BUFFERS`] row buffers go
/// back and forth between the threads, so memory stays at that many chunks (and the writer's
/// row group) and no page is faulted in twice.
struct Streamed {
    /// Row-major batches to write; `None` asks the writer to finish (a closed channel without
    /// it drops the writer, which deletes its temporary file).
    tx: Option<std::sync::mpsc::SyncSender<Option<Rows>>>,
    back: std::sync::mpsc::Receiver<Rows>,
    writer: Option<std::thread::JoinHandle<Result<(), String>>>,
    /// Values per row: doubles, singles.
    widths: (usize, usize),
    rows: Rows,
    /// Row buffers allocated (at most [`TABLE_BUFFERS`]).
    buffers: usize,
    fill: fn(&mut Cols, &DitRecord, &RowContext),
}

/// What the row functions need besides the DIT.
struct RowContext {
    lambda0_um: f64,
    r_factor: f64,
}

impl Drop for Streamed {
    /// An unfinished table (the replay failed): closing the channel makes the writer drop its
    /// temporary file; waiting for it means no thread still writes into OUTDIR's staging
    /// directory while it is removed.
    fn drop(&mut self) {
        let _ = self.join();
    }
}

impl Streamed {
    fn new(
        path: &Path,
        format: TableFormat,
        fill: fn(&mut Cols, &DitRecord, &RowContext),
        sample: &DitRecord,
        ctx: &RowContext,
        metadata: Vec<(String, String)>,
    ) -> Result<Streamed> {
        let mut spec = Cols::Spec(vec![]);
        fill(&mut spec, sample, ctx);
        let Cols::Spec(specs) = spec else {
            unreachable!()
        };
        let mut writer = TableWriter::create(path, format, specs, false)
            .with_context(|| format!("creating {}", path.display()))?;
        writer.set_metadata(metadata);
        let widths = writer.split_widths();
        let (tx, rx) = std::sync::mpsc::sync_channel::<Option<Rows>>(TABLE_BUFFERS - 1);
        let (back_tx, back) = std::sync::mpsc::channel::<Rows>();
        let handle = std::thread::spawn(move || -> Result<(), String> {
            for batch in rx {
                match batch {
                    Some(mut rows) => {
                        writer
                            .write_rows_split(&rows.doubles, &rows.singles)
                            .map_err(|e| e.to_string())?;
                        rows.clear();
                        let _ = back_tx.send(rows);
                    }
                    None => return writer.finish().map_err(|e| e.to_string()),
                }
            }
            Err("the replay stopped before the table was complete".into())
        });
        Ok(Streamed {
            tx: Some(tx),
            back,
            writer: Some(handle),
            widths,
            rows: Rows::with_capacity(CHUNK, widths),
            buffers: 1,
            fill,
        })
    }

    fn push(&mut self, d: &DitRecord, ctx: &RowContext) -> Result<(), String> {
        let before = self.rows.widths();
        (self.fill)(&mut Cols::Values(&mut self.rows), d, ctx);
        let after = self.rows.widths();
        let row = (after.0 - before.0, after.1 - before.1);
        if row != self.widths {
            // A row of another width would shift every later column: refuse it.
            return Err(format!(
                "internal error: a table row has {row:?} values (doubles, singles), the table \
                 {:?} columns",
                self.widths
            ));
        }
        if after.0 + after.1 == CHUNK * (self.widths.0 + self.widths.1) {
            self.flush(false)?;
        }
        Ok(())
    }

    /// Sends the rows so far; `last`: no more rows follow (no buffer to take their place).
    /// While the writer encodes the batches sent, the next one is filled; with every buffer
    /// in use the replay waits for the writer's rather than allocate another (memory would
    /// then depend on how the threads happen to race).
    fn flush(&mut self, last: bool) -> Result<(), String> {
        if self.rows.is_empty() {
            return Ok(());
        }
        let next = if last {
            Rows::default()
        } else if self.buffers < TABLE_BUFFERS {
            self.buffers += 1;
            Rows::with_capacity(CHUNK, self.widths)
        } else {
            match self.back.recv() {
                Ok(b) => b,
                Err(_) => {
                    return Err(self
                        .join()
                        .err()
                        .unwrap_or_else(|| "table writer stopped".into()))
                }
            }
        };
        let rows = std::mem::replace(&mut self.rows, next);
        let sent = self
            .tx
            .as_ref()
            .is_some_and(|tx| tx.send(Some(rows)).is_ok());
        if !sent {
            // The writer thread stopped: its error says why.
            return Err(self
                .join()
                .err()
                .unwrap_or_else(|| "table writer stopped".into()));
        }
        Ok(())
    }

    fn join(&mut self) -> Result<(), String> {
        self.tx = None;
        match self.writer.take() {
            Some(h) => h
                .join()
                .map_err(|_| "the table writer panicked".to_string())?,
            None => Ok(()),
        }
    }

    fn finish(mut self) -> Result<()> {
        self.flush(true).map_err(ProductError::Message)?;
        if let Some(tx) = &self.tx {
            tx.send(None).ok();
        }
        self.join().map_err(ProductError::Message)
    }
}

/// One telemetry row. The estimators and what follows from them (references, weights, errors,
/// innovations) are stored in float32: their noise (≥ 1e-4 rad of phase, a photon of flux) is
/// far above its resolution (6e-8 relative), ESO's OPDC table records them so, and the table
/// is what a replay moves most through memory (about 30 % of its time in double precision).
/// The commands stay float64, as the core computes them: they are compared to 1e-9 rad.
fn telemetry_row(c: &mut Cols, d: &DitRecord, _: &RowContext) {
    let tm = d.telemetry;
    c.f64("time", "", d.time_us as f64 * 1e-6);
    c.i64("frame", d.index as i64);
    c.i64("science_frame", d.science_frame as i64);
    c.bool(
        "set_point_steps",
        "",
        d.set_point == crate::analysis::set_point::SetPointSource::Steps,
    );
    c.i64("state", tm.state as i64);
    c.i64("rank", tm.rank as i64);
    c.i64("dropped_triangle", tm.dropped_triangle as i64 + 1);
    c.bool("psi_valid", "", tm.psi_valid);
    c.bool("after_gap", "", d.after_gap);
    c.i64("excluded_pixels", tm.excluded_pixels as i64);
    c.f32s("flux_", &TEL, &tm.flux);
    c.f32s("phi_", &BASELINE_NAMES, &tm.phi);
    c.f32s("var_phi_", &BASELINE_NAMES, &tm.var_phi);
    c.f32s("snr_", &BASELINE_NAMES, &tm.snr);
    c.f32s("psi_", &BASELINE_NAMES, &tm.psi);
    c.f32s("theta_pd_", &TRI, &tm.theta_pd);
    c.f32s("theta_gd_", &TRI, &tm.theta_gd);
    c.f32s("ref_phi_", &BASELINE_NAMES, &tm.ref_phi);
    c.f32s("ref_psi_", &BASELINE_NAMES, &tm.ref_psi);
    c.f32s("weight_", &BASELINE_NAMES, &tm.weights);
    for t in 0..N_TEL {
        c.bool("lost_", TEL[t], tm.lost[t]);
    }
    c.f32s("gd_error_", &BASELINE_NAMES, &tm.gd_error);
    c.f32s("pd_innovation_", &BASELINE_NAMES, &tm.pd_innovation);
    c.f64s("u_gd_", &TEL, &tm.u_gd);
    c.f64s("u_pd_", &TEL, &tm.u_pd);
    c.f64s("u_search_", &TEL, &tm.u_search);
    c.f64s("u_mod_", &TEL, &tm.u_mod);
    c.f64s("u_", &TEL, &tm.u);
    c.f64s("u_piezo_", &TEL, &tm.u_piezo);
    c.f64s("piezo_volts_", &TEL, &tm.piezo_volts);
    c.f64s("dl_m_", &TEL, &tm.dl_m);
    c.f64s("kalman_opd_", &BASELINE_NAMES, &tm.kalman_opd);
    // Recorded OPDC (NaN / −1 where the row or the column is missing).
    let r = d.recorded;
    let nan4 = [f64::NAN; N_TEL];
    let nan6 = [f64::NAN; N_BASE];
    c.i64(
        "rec_state",
        r.and_then(|r| r.state).map_or(-1, |s| s as i64),
    );
    c.f32s(
        "rec_opd_",
        &BASELINE_NAMES,
        &r.and_then(|r| r.opd).unwrap_or(nan6),
    );
    c.f32s(
        "rec_piezo_volts_",
        &TEL,
        &r.and_then(|r| r.piezo_volts).unwrap_or(nan4),
    );
    c.f32s("rec_dl_m_", &TEL, &r.and_then(|r| r.dl_m).unwrap_or(nan4));
    c.f32s(
        "rec_kalman_opd_",
        &BASELINE_NAMES,
        &r.and_then(|r| r.kalman_opd).unwrap_or(nan6),
    );
    c.f32s(
        "rec_kalman_piezo_",
        &TEL,
        &r.and_then(|r| r.kalman_piezo).unwrap_or(nan4),
    );
    c.f64s("rec_steps_", &TEL, &r.and_then(|r| r.steps).unwrap_or(nan4));
    c.i64(
        "rec_baseline_state",
        r.and_then(|r| r.baseline_state).map_or(-1, |s| s as i64),
    );
    // The simulator's double-precision commands: in every telemetry table, NaN for a real
    // recording, so that the column set does not depend on where the recording came from (a
    // glob over real and simulated exposures reads as one table; docs/formats.md).
    c.f64s(
        "sim_u_piezo_",
        &TEL,
        &r.and_then(|r| r.sim_u_piezo).unwrap_or(nan4),
    );
}

fn pol_row(c: &mut Cols, d: &DitRecord, ctx: &RowContext) {
    let um = ctx.lambda0_um / (2.0 * PI);
    c.f64("time", "", d.time_us as f64 * 1e-6);
    c.f64s("pol_", &BASELINE_NAMES, &d.pol.pol.map(|p| p * um));
    c.f64s("res_", &BASELINE_NAMES, &d.residual.map(|p| p * um));
    c.f32s("var_", &BASELINE_NAMES, &d.telemetry.var_phi);
    c.f32s("snr_", &BASELINE_NAMES, &d.telemetry.snr);
    c.f32s(
        "gd_",
        &BASELINE_NAMES,
        &d.telemetry.psi.map(|p| p * ctx.r_factor * um),
    );
    for b in 0..N_BASE {
        c.bool("tracked_", BASELINE_NAMES[b], d.tracked(b));
    }
    for b in 0..N_BASE {
        c.bool("order_changed_", BASELINE_NAMES[b], d.pol.order_changed[b]);
    }
}

/// The decimated series of the time-series plot.
#[derive(Default)]
struct PlotBuffer {
    every: usize,
    time: Vec<f64>,
    pol_um: Vec<[f64; N_BASE]>,
    res_um: Vec<[f64; N_BASE]>,
    phi: Vec<[f64; N_BASE]>,
    gd_um: Vec<[f64; N_BASE]>,
    snr: Vec<[f64; N_BASE]>,
    flux: Vec<[f64; N_TEL]>,
    rec_piezo_v: Vec<[f64; N_TEL]>,
    piezo_v: Vec<[f64; N_TEL]>,
    state: Vec<f64>,
}

/// Streaming state of the products.
pub struct Products {
    opts: ProductOptions,
    ctx: RowContext,
    telemetry: Option<Streamed>,
    pol: Option<Streamed>,
    /// POL and residual spectra per baseline.
    welch: Vec<WelchPair>,
    /// Where the spectra start, once they have.
    psd: Option<PsdSummary>,
    /// The DITs left with a complete POL were too few for a spectrum (fewer than
    /// `MIN_PSD_SEGMENT`): how many.
    psd_too_short: Option<usize>,
    residuals: Option<ResidualAccumulator>,
    vis: Option<VisAccumulator>,
    /// The closed science frames' raw visibilities, read back for the OIFITS at the end.
    vis_spill: Spill,
    cycle_spill: Spill,
    /// The science frames' residual rows, read back for the residual tables at the end.
    residual_spill: Spill,
    plot: PlotBuffer,
    rerun_pol: Vec<[f64; N_BASE]>,
    rerun_flux: Vec<[f64; N_TEL]>,
    rerun_time: Vec<f64>,
    /// Sum and count of the finite flux estimates per telescope (`exposure_stats`).
    flux_sum: [f64; N_TEL],
    flux_n: [u64; N_TEL],
    error: Option<String>,
}

impl Products {
    /// Products in `opts.dir`.
    pub fn new(opts: ProductOptions) -> Result<Products> {
        let c = &opts.config;
        let residuals = ResidualAccumulator::new(
            c.lambda0_um,
            c.rate_hz,
            c.modulation.science_dit_s,
            opts.n_frames,
        );
        // De-rotation by the modulation phase at λ0 on every channel (DESIGN.md §5): an additive
        // bias then cancels exactly; the signal's per-channel phase λ0/λ costs < 2 % of
        // amplitude at the band edges (crate::analysis::debias).
        let vis = VisAccumulator::new(opts.instrument.nwave(), opts.instrument.npol());
        let r_factor = c
            .r_factor
            .unwrap_or_else(|| opts.instrument.r_factor(c.lambda0_um));
        Ok(Products {
            ctx: RowContext {
                lambda0_um: c.lambda0_um,
                r_factor,
            },
            telemetry: None,
            pol: None,
            welch: vec![],
            psd: None,
            psd_too_short: None,
            residuals: Some(residuals),
            vis: Some(vis),
            vis_spill: Spill::new(opts.dir.join(VIS_SPILL)),
            cycle_spill: Spill::new(opts.dir.join(CYCLE_SPILL)),
            residual_spill: Spill::new(opts.dir.join(RESIDUAL_SPILL)),
            plot: PlotBuffer {
                every: opts.n_frames.div_ceil(PLOT_POINTS).max(1),
                ..PlotBuffer::default()
            },
            rerun_pol: vec![],
            rerun_flux: vec![],
            rerun_time: vec![],
            flux_sum: [0.0; N_TEL],
            flux_n: [0; N_TEL],
            error: None,
            opts,
        })
    }

    fn path(&self, stem: &str) -> PathBuf {
        self.opts
            .dir
            .join(format!("{stem}.{}", self.opts.format.extension()))
    }

    fn dit_inner(&mut self, d: &DitRecord) -> Result<(), String> {
        if self.pol.is_none() {
            let open = |stem: &str, fill: fn(&mut Cols, &DitRecord, &RowContext), s: &Self| {
                let metadata = s.opts.identity.metadata(stem);
                Streamed::new(&s.path(stem), s.opts.format, fill, d, &s.ctx, metadata)
                    .map_err(|e| e.full_text())
            };
            if self.opts.tables == Tables::Full {
                self.telemetry = Some(open("telemetry", telemetry_row, self)?);
            }
            self.pol = Some(open("pol", pol_row, self)?);
        }
        let ctx = &self.ctx;
        if let Some(t) = &mut self.telemetry {
            t.push(d, ctx)?;
        }
        if let Some(t) = &mut self.pol {
            t.push(d, ctx)?;
        }
        let tm = d.telemetry;
        let um = ctx.lambda0_um / (2.0 * PI);
        let sample = d.residual_sample(ctx.lambda0_um);
        let (pol_um, res_um) = (sample.pol_um, sample.res_um);
        // The PSDs start at the first DIT with a complete POL (the piezo history needs five
        // recorded commands) where the loop tracks and every baseline it tracks has a residual
        // (the residual exists on tracked DITs only), with the segment length shortened to
        // what remains.
        let tracking = tm.state == crate::rt::TrackState::Tracking;
        if self.psd.is_none()
            && self.psd_too_short.is_none()
            && pol_um.iter().all(|p| p.is_finite())
            && tracking
            && (0..N_BASE).all(|b| !sample.tracked[b] || res_um[b].is_finite())
        {
            let remaining = self.opts.n_frames.saturating_sub(d.index);
            if remaining < MIN_PSD_SEGMENT {
                self.psd_too_short = Some(remaining);
            } else {
                let nperseg = self.opts.nperseg.min(remaining);
                let fs = self.opts.config.rate_hz;
                let mk = || WelchPair::new(fs, nperseg).map_err(|e| e.to_string());
                self.welch = (0..N_BASE).map(|_| mk()).collect::<Result<_, _>>()?;
                self.psd = Some(PsdSummary {
                    first_dit: d.index,
                    nperseg,
                    nperseg_requested: self.opts.nperseg,
                    pol_segments: [0; N_BASE],
                    pol_segments_skipped: [0; N_BASE],
                    residual_segments: [0; N_BASE],
                    residual_segments_skipped: [0; N_BASE],
                });
            }
        }
        if self.psd.is_some() {
            for b in 0..N_BASE {
                self.welch[b].push(pol_um[b], res_um[b]);
            }
        }
        if let Some(r) = &mut self.residuals {
            r.push_in_frame(d.science_frame, tm.time_s, d.set_point, &sample);
            self.residual_spill
                .write(&r.drain_rows(), ResidualRow::encode)?;
        }
        let (mut closed, mut cycles) = (vec![], vec![]);
        if let Some(v) = &mut self.vis {
            let valid = tm.state == crate::rt::TrackState::Tracking;
            v.push(
                d.science_frame,
                tm.time_s,
                d.coherent_flux,
                d.channel_flux,
                &d.set_point_u_mod,
                valid,
            );
            closed = v.take_frames();
            cycles = v.take_cycles();
        }
        for t in 0..N_TEL {
            if tm.flux[t].is_finite() {
                self.flux_sum[t] += tm.flux[t];
                self.flux_n[t] += 1;
            }
        }
        if d.index.is_multiple_of(self.plot.every) {
            let p = &mut self.plot;
            p.time.push(tm.time_s);
            p.pol_um.push(pol_um);
            p.res_um.push(res_um);
            p.phi.push(tm.phi);
            p.gd_um.push(tm.psi.map(|x| x * ctx.r_factor * um));
            p.snr.push(tm.snr);
            p.flux.push(tm.flux);
            p.rec_piezo_v.push(
                d.recorded
                    .and_then(|r| r.piezo_volts)
                    .unwrap_or([f64::NAN; N_TEL]),
            );
            p.piezo_v.push(tm.piezo_volts);
            p.state.push(tm.state as i32 as f64);
        }
        if self.opts.keep_for_rerun {
            self.rerun_pol.push(pol_um);
            self.rerun_flux.push(tm.flux);
            self.rerun_time.push(tm.time_s);
        }
        self.vis_spill.write(&closed, FrameVis::encode)?;
        self.cycle_spill.write(&cycles, DebiasedVis::encode)?;
        Ok(())
    }
}

const VIS_SPILL: &str = ".vis-frames.scratch";
const CYCLE_SPILL: &str = ".vis-cycles.scratch";
const RESIDUAL_SPILL: &str = ".residual-rows.scratch";

/// Records written out as they are complete to a scratch file in the staging directory, so that
/// memory does not grow with the exposure, and read back in order for the products at the end
/// (whole, or a part at a time as often as needed; the file is then removed).
#[derive(Default)]
struct Spill {
    path: PathBuf,
    file: Option<std::io::BufWriter<std::fs::File>>,
    /// Records written: the file exists from the first one until [`Spill::remove`].
    records: usize,
    bytes: Vec<u8>,
}

impl Spill {
    fn new(path: PathBuf) -> Spill {
        Spill {
            path,
            file: None,
            records: 0,
            bytes: vec![],
        }
    }

    fn write<T>(&mut self, records: &[T], encode: fn(&T, &mut Vec<u8>)) -> Result<(), String> {
        use std::io::Write as _;
        if records.is_empty() {
            return Ok(());
        }
        let err = |e: std::io::Error| format!("{}: {e}", self.path.display());
        if self.file.is_none() {
            let f = std::fs::File::create(&self.path).map_err(err)?;
            self.file = Some(std::io::BufWriter::new(f));
        }
        self.bytes.clear();
        for r in records {
            encode(r, &mut self.bytes);
        }
        let w = self.file.as_mut().expect("opened above");
        w.write_all(&self.bytes).map_err(err)?;
        self.records += records.len();
        Ok(())
    }

    /// The records written, in order (none when nothing was), with room for `more`; the file
    /// is then removed.
    fn read_back<T>(&mut self, decode: fn(&mut &[u8]) -> Option<T>, more: usize) -> Result<Vec<T>> {
        let mut records = Vec::with_capacity(self.records + more);
        self.close_writing()?;
        self.read_parts(decode, &mut records, usize::MAX, &mut |_| Ok(()))
            .with_context(|| format!("reading {}", self.path.display()))?;
        self.remove()?;
        Ok(records)
    }

    /// Flush what was written, so that it can be read.
    fn close_writing(&mut self) -> Result<()> {
        if let Some(w) = self.file.take() {
            w.into_inner()
                .map_err(|e| e.into_error())
                .with_context(|| format!("writing {}", self.path.display()))?;
        }
        Ok(())
    }

    /// The records written, in order, decoded into `records` (after [`Spill::close_writing`];
    /// any number of times): `each` is called with every `part` of them, and they are then
    /// cleared; what is left of a last part stays in `records`. Its own errors do not name
    /// the file: the caller does.
    fn read_parts<T>(
        &self,
        decode: fn(&mut &[u8]) -> Option<T>,
        records: &mut Vec<T>,
        part: usize,
        each: &mut dyn FnMut(&mut Vec<T>) -> Result<()>,
    ) -> Result<()> {
        debug_assert!(self.file.is_none(), "read before close_writing");
        // The file is made with the first record.
        if self.records == 0 {
            return Ok(());
        }
        // Read in chunks, so that the file's bytes and the decoded records are not both whole
        // in memory; small ones, as the OIFITS reads its frames while the figures and the
        // tables' footers are made (a frame is 5 kB).
        use std::io::Read as _;
        let path = &self.path;
        let reading = |e: std::io::Error| ProductError::msg(e);
        let mut file = std::fs::File::open(path).map_err(reading)?;
        let mut buf: Vec<u8> = vec![];
        let mut chunk = vec![0u8; 64 << 10];
        loop {
            let got = file.read(&mut chunk).map_err(reading)?;
            buf.extend_from_slice(&chunk[..got]);
            let mut used = 0;
            loop {
                let mut rest = &buf[used..];
                match decode(&mut rest) {
                    Some(r) => {
                        records.push(r);
                        used = buf.len() - rest.len();
                    }
                    None => break,
                }
                if records.len() >= part {
                    each(records)?;
                    records.clear();
                }
            }
            buf.drain(..used);
            if got == 0 {
                break;
            }
        }
        if !buf.is_empty() {
            bail!("{} bytes after the last record", buf.len());
        }
        Ok(())
    }

    /// Remove the file (the staging directory is renamed into OUTDIR with what it holds).
    fn remove(&mut self) -> Result<()> {
        self.file = None;
        if std::mem::take(&mut self.records) > 0 {
            std::fs::remove_file(&self.path)
                .with_context(|| format!("removing {}", self.path.display()))?;
        }
        Ok(())
    }
}

/// Spilled frames or cycles decoded at a time for the OIFITS (5 kB each).
const SPILLED_PART: usize = 64;

/// The raw frames or debiased cycles spilled while the replay ran, read from their scratch file
/// a part at a time for each of their tables in `vis.oifits` (`io::oifits::write_oifits_with`).
struct Spilled<T> {
    spill: Spill,
    decode: fn(&mut &[u8]) -> Option<T>,
}

impl<T> crate::io::oifits::PartSource<T> for Spilled<T> {
    fn for_each_part(
        &mut self,
        each: &mut dyn FnMut(&mut [T]) -> Result<(), IoError>,
    ) -> Result<(), IoError> {
        // The writer's error is passed on as it is; the scratch file's own (unreadable, cut
        // short) as an I/O error naming it.
        let mut writer_error = None;
        let mut pass_on = |part: &mut Vec<T>| {
            each(part).map_err(|e| {
                let m = e.to_string();
                writer_error = Some(e);
                ProductError::msg(m)
            })
        };
        let mut part = Vec::with_capacity(SPILLED_PART);
        let r = self
            .spill
            .read_parts(self.decode, &mut part, SPILLED_PART, &mut pass_on)
            .and_then(|()| {
                if part.is_empty() {
                    Ok(())
                } else {
                    pass_on(&mut part)
                }
            });
        match (r, writer_error) {
            (_, Some(e)) => Err(e),
            (Ok(()), None) => Ok(()),
            (Err(e), None) => Err(IoError::File {
                file: self.spill.path.clone(),
                message: e.full_text(),
            }),
        }
    }
}

impl<T> Spilled<T> {
    /// The records of `spill` (its writing closed), read with `decode`.
    fn new(spill: &mut Spill, decode: fn(&mut &[u8]) -> Option<T>) -> Result<Spilled<T>> {
        spill.close_writing()?;
        Ok(Spilled {
            spill: std::mem::take(spill),
            decode,
        })
    }
}

impl ReplayObserver for Products {
    fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
        let r = self.dit_inner(d);
        if let Err(e) = &r {
            self.error = Some(e.clone());
        }
        r
    }
}

/// The inputs named in the summary.
pub struct SummaryInputs<'a> {
    /// Its exposure in a night log.
    pub exposure: Option<usize>,
    /// The PD model in use.
    pub pd_model_source: &'a str,
    /// Notes of the setup.
    pub notes: &'a [String],
    /// Re-run controller.
    pub controller: Option<RerunController>,
    /// Re-run seed.
    pub seed: u64,
    /// Draw the plots.
    pub plots: bool,
    /// The inputs' checksums, computed on another thread while the replay runs.
    pub checksums: std::thread::JoinHandle<Result<Vec<InputFile>>>,
    /// The command line, as text.
    pub command_line: String,
    /// When the replay started (UTC ISO).
    pub started: String,
    /// The host it ran on.
    pub host: String,
}

/// The result of a scoped thread, its panic turned into an error.
fn joined<T>(h: std::thread::ScopedJoinHandle<'_, Result<T>>, what: &str) -> Result<T> {
    h.join()
        .map_err(|_| ProductError::msg(format!("the {what} thread panicked")))?
}

/// Per channel, the mean distance to its neighbours (m): the bandwidth of channels that tile
/// the band. A single channel gets λ/22, the FT's resolving power.
fn channel_spacing(wavelengths: &[f64]) -> Vec<f64> {
    let n = wavelengths.len();
    (0..n)
        .map(|j| {
            let d: Vec<f64> = [j.checked_sub(1), (j + 1 < n).then_some(j + 1)]
                .into_iter()
                .flatten()
                .map(|i| (wavelengths[i] - wavelengths[j]).abs())
                .collect();
            if d.is_empty() {
                wavelengths[j] / 22.0
            } else {
                d.iter().sum::<f64>() / d.len() as f64
            }
        })
        .collect()
}

/// A Welch estimate, or NaN at every frequency of `grid` when no segment was free of
/// non-finite samples (the other errors are passed on).
fn psd_or_nan(r: Result<Psd, PsdError>, grid: &[f64]) -> Result<Psd, PsdError> {
    match r {
        Err(PsdError::NonFinite { .. }) => Ok(Psd {
            frequency_hz: grid.to_vec(),
            density: vec![f64::NAN; grid.len()],
        }),
        r => r,
    }
}

/// Notes on the PSD segments left out: per baseline, how many of how many, and which
/// baselines have no spectrum at all.
fn psd_segment_notes(p: &PsdSummary, notes: &mut Vec<String>) {
    let series = [
        (
            "POL",
            &p.pol_segments,
            &p.pol_segments_skipped,
            "a DIT without POL",
        ),
        (
            "residual",
            &p.residual_segments,
            &p.residual_segments_skipped,
            "an untracked DIT or one without POL",
        ),
    ];
    for (what, kept, skipped, why) in series {
        let partial: Vec<String> = (0..N_BASE)
            .filter(|&b| skipped[b] > 0 && kept[b] > 0)
            .map(|b| {
                format!(
                    "{} {} of {}",
                    BASELINE_NAMES[b],
                    kept[b],
                    kept[b] + skipped[b]
                )
            })
            .collect();
        if !partial.is_empty() {
            notes.push(format!(
                "{what} PSD from part of the exposure, segments used: {} (the others hold {why})",
                partial.join(", ")
            ));
        }
        let none: Vec<&str> = (0..N_BASE)
            .filter(|&b| skipped[b] > 0 && kept[b] == 0)
            .map(|b| BASELINE_NAMES[b])
            .collect();
        if !none.is_empty() {
            notes.push(format!(
                "no {what} PSD for baseline(s) {} (NaN in the table): each of their segments of \
                 {} DITs holds {why}; a shorter --nperseg keeps the clean stretches",
                none.join(", "),
                p.nperseg
            ));
        }
    }
}

/// The PSD table: frequency, PSDs, reverse cumulative RMS and rejection per baseline.
fn psd_columns(pol: &[Psd], res: &[Psd]) -> Vec<(ColumnSpec, ColumnValues)> {
    let mut cols = vec![(
        ColumnSpec::f64("frequency"),
        ColumnValues::F64(pol[0].frequency_hz.clone()),
    )];
    for (prefix, set) in [("pol", pol), ("res", res)] {
        for b in 0..N_BASE {
            cols.push((
                ColumnSpec::f64(format!("psd_{prefix}_{}", BASELINE_NAMES[b])),
                ColumnValues::F64(set[b].density.clone()),
            ));
        }
        for b in 0..N_BASE {
            cols.push((
                ColumnSpec::f64(format!("cumrms_{prefix}_{}", BASELINE_NAMES[b])),
                ColumnValues::F64(set[b].reverse_cumulative_rms(Integration::Trapezoid)),
            ));
        }
    }
    for b in 0..N_BASE {
        cols.push((
            ColumnSpec::f64(format!("rejection_{}", BASELINE_NAMES[b])),
            ColumnValues::F64(rejection(&res[b], &pol[b])),
        ));
    }
    cols
}

/// What the science frames and the residual's set point were made of, and the POL's order
/// corrections, said in the notes.
fn set_point_notes(stats: &ReplayStats, notes: &mut Vec<String>) {
    let c = &stats.set_point;
    if !stats.opdc_columns.iter().any(|c| c == "STEPS") {
        notes.push(
            "no STEPS in the OPDC table: science frames and the residual's modulation follow the \
             DIT rule (the re-run core's schedule from ESO DET2 SEQ1 DIT)"
                .into(),
        );
    } else if c.dits_dit_rule > 0 {
        notes.push(format!(
            "{} of {} DITs on the DIT rule instead of the recorded STEPS: {} without a STEPS \
             value (no OPDC row), {} with a word that is none of the four patterns, {} with a \
             one-DIT pattern, {} where pattern 0 was held beyond two science DITs (no \
             modulation recorded: the re-run core's schedule is used; set modulation.enabled = \
             false with --config if the loop did not modulate)",
            c.dits_dit_rule,
            c.dits_steps + c.dits_dit_rule,
            c.steps_missing,
            c.steps_invalid,
            c.steps_flicker,
            c.steps_unmodulated
        ));
    }
    if c.steps_inherited > 0 {
        notes.push(format!(
            "{} DIT(s) without a usable STEPS word alone between two of one pattern kept it",
            c.steps_inherited
        ));
    }
    if c.long_frames_cut > 0 {
        notes.push(format!(
            "STEPS held one pattern for longer than two science DITs: {} frame(s) cut there \
             (the modulation stopped, or was not recorded)",
            c.long_frames_cut
        ));
    }
    let changes = &stats.pol_order_changes;
    if changes.iter().any(|&n| n > 0) {
        let named: Vec<String> = (0..N_BASE)
            .filter(|&b| changes[b] > 0)
            .map(|b| format!("{} ×{}", BASELINE_NAMES[b], changes[b]))
            .collect();
        notes.push(format!(
            "POL fringe order corrected against R·Ψ: {} (slips of the unwrapping, each \
             counted in pol_order_changes)",
            named.join(", ")
        ));
    }
}

/// A baseline name (`12` … `34`) as the integer the tables hold: unquoted in CSV, so that every
/// reader (ours, polars, DuckDB, pandas) types it as Parquet does, `Int64` (a quoted `"12"`
/// read back as an integer in polars and DuckDB and as a string in ours).
fn baseline_number(name: &str) -> i64 {
    name.parse().expect("baseline names are two digits")
}

/// The identity columns of the residual and baseline tables, `n` rows.
fn identity_columns(id: &TableIdentity, n: usize) -> Vec<(ColumnSpec, ColumnValues)> {
    vec![
        (
            ColumnSpec::str("night"),
            ColumnValues::Str(vec![id.night().to_string(); n]),
        ),
        (
            ColumnSpec::str("exposure_id"),
            ColumnValues::Str(vec![id.exposure_id().to_string(); n]),
        ),
    ]
}

/// The residual fields of `rows` from column `first` of [`RESIDUAL_COLUMNS`] on. Counts and
/// `science_frame` as integers, as summary.json has them (`science_frame` −1 on the exposure's
/// rows: one type per column name in every product, and telemetry's `science_frame` is an
/// integer).
fn residual_fields(rows: &[ResidualRow], first: usize) -> Vec<(ColumnSpec, ColumnValues)> {
    let values: Vec<Vec<f64>> = rows.iter().map(|r| r.row_values()).collect();
    let mut cols = vec![];
    for (k, name) in RESIDUAL_COLUMNS.iter().enumerate().skip(first) {
        let col = match *name {
            "science_frame" => (
                ColumnSpec::i64(*name),
                ColumnValues::I64(
                    rows.iter()
                        .map(|r| r.science_frame.map_or(-1, |f| f as i64))
                        .collect(),
                ),
            ),
            "n_dit" | "n_tracked" | "fringe_jumps" | "dropouts" | "pol_order_changes" => (
                ColumnSpec::i64(*name),
                // Exact: the counts are integers below 2⁵³.
                ColumnValues::I64(values.iter().map(|v| v[k] as i64).collect()),
            ),
            _ => (
                ColumnSpec::f64(*name),
                ColumnValues::F64(values.iter().map(|v| v[k]).collect()),
            ),
        };
        cols.push(col);
    }
    cols
}

/// `residuals.*`: one row per science frame and baseline, then the exposure's rows. `scope`
/// (`frame K` or `exposure`) was `window`, a reserved word of SQL (`WHERE window = …` is a
/// DuckDB parser error).
fn residual_columns(rows: &[ResidualRow], id: &TableIdentity) -> Vec<(ColumnSpec, ColumnValues)> {
    let mut cols = identity_columns(id, rows.len());
    cols.extend([
        (
            ColumnSpec::str("scope"),
            ColumnValues::Str(rows.iter().map(|r| r.scope.clone()).collect()),
        ),
        (
            ColumnSpec::i64("baseline"),
            ColumnValues::I64(rows.iter().map(|r| baseline_number(r.baseline)).collect()),
        ),
        (
            ColumnSpec::str("set_point"),
            ColumnValues::Str(rows.iter().map(|r| r.set_point.to_string()).collect()),
        ),
    ]);
    cols.extend(residual_fields(rows, 0));
    cols
}

/// `baselines.*`: one row per baseline, the exposure's rows of the residual table (the window
/// and science-frame columns aside), so that a glob over many OUTDIRs is a table of exposures
/// and baselines without a filter.
fn baseline_columns(rows: &[ResidualRow], id: &TableIdentity) -> Vec<(ColumnSpec, ColumnValues)> {
    let exposure: Vec<ResidualRow> = rows
        .iter()
        .filter(|r| r.science_frame.is_none())
        .cloned()
        .collect();
    let mut cols = identity_columns(id, exposure.len());
    cols.extend([
        (
            ColumnSpec::i64("baseline"),
            ColumnValues::I64(
                exposure
                    .iter()
                    .map(|r| baseline_number(r.baseline))
                    .collect(),
            ),
        ),
        (
            ColumnSpec::str("set_point"),
            ColumnValues::Str(exposure.iter().map(|r| r.set_point.to_string()).collect()),
        ),
    ]);
    // From `t_start_s` on: `science_frame` is −1 on every one of these rows.
    cols.extend(residual_fields(&exposure, 1));
    cols
}

impl Products {
    /// Close the streams and write every product; returns the summary (also written as
    /// `summary.json`).
    pub fn finish(mut self, stats: &ReplayStats, inputs: SummaryInputs) -> Result<Summary> {
        if let Some(e) = self.error.take() {
            return Err(ProductError::Message(e));
        }
        let dir = self.opts.dir.clone();
        let mut products = vec![];
        let mut notes: Vec<String> = inputs.notes.to_vec();
        // The checksums were taken while the replay ran; the OIFITS's provenance reuses them.
        let files = inputs
            .checksums
            .join()
            .map_err(|_| ProductError::msg("the checksum thread panicked"))??;
        let digests: std::collections::BTreeMap<PathBuf, String> = files
            .iter()
            .filter_map(|f| Some((PathBuf::from(&f.path), f.blake3.clone()?)))
            .collect();
        if stats.n_opdc_rows > 0 && 2 * stats.n_with_opdc < stats.n_frames {
            notes.push(format!(
                "only {} of {} frames have an OPDC row within ±{} µs of their TIME, although the \
                 OPDC table has {} rows: is its TIME on another clock, or offset?",
                stats.n_with_opdc, stats.n_frames, stats.opdc_tolerance_us, stats.n_opdc_rows
            ));
        }
        if !stats.pol_available {
            notes.push(format!(
                "POL unavailable: the recording has no {} (estimators, states and commands are \
                 still recomputed)",
                missing_opdc(stats)
            ));
        }
        if stats.pol_available && !stats.opdc_columns.iter().any(|c| c == "VLTI_DL_OFFSET") {
            notes.push(
                "no VLTI_DL_OFFSET: the POL takes the delay lines as still (what they offloaded \
                 is missing from it)"
                    .into(),
            );
        }
        if !stats.gaps.is_empty() {
            notes.push(format!(
                "{} gap(s) in TIME; the POL fringe order was re-anchored on the group delay",
                stats.gaps.len()
            ));
        }
        set_point_notes(stats, &mut notes);
        let ext = self.opts.format.extension();
        let plots_dir = dir.join("plots");
        let telemetry = self.telemetry.take();
        let pol = self.pol.take();
        let (has_telemetry, has_pol) = (telemetry.is_some(), pol.is_some());
        let welch = if self.psd.is_some() {
            std::mem::take(&mut self.welch)
        } else {
            vec![]
        };
        if let Some(p) = &mut self.psd {
            for (b, w) in welch.iter().enumerate() {
                let (pol, res) = w.streams();
                p.pol_segments[b] = pol.segments();
                p.pol_segments_skipped[b] = pol.skipped_segments();
                p.residual_segments[b] = res.segments();
                p.residual_segments_skipped[b] = res.skipped_segments();
            }
            psd_segment_notes(p, &mut notes);
        }
        let residuals = self.residuals.take();
        // The science frames' rows written out so far, then the rest (the frame still open and
        // the exposure's rows).
        let spilled_rows = self
            .residual_spill
            .read_back(ResidualRow::decode, 2 * N_BASE)?;
        let vis = self.vis.take().map(|v| v.finish());
        let has_vis = vis.is_some();
        // The frames and cycles closed while the replay ran wait in their scratch files, which
        // the OIFITS writer reads a part at a time; those still in `vis` come after them.
        let (spilled_frames, spilled_cycles) = (self.vis_spill.records, self.cycle_spill.records);
        let mut spilled = (
            Spilled::new(&mut self.vis_spill, FrameVis::decode)?,
            Spilled::new(&mut self.cycle_spill, DebiasedVis::decode)?,
        );
        let vis_summary = VisSummary {
            frames: vis.as_ref().map_or(0, |v| spilled_frames + v.frames.len()),
            cycles: vis.as_ref().map_or(0, |v| spilled_cycles + v.cycles.len()),
            exposure_debiased: vis.as_ref().is_some_and(|v| v.exposure.is_some()),
            dits_skipped: vis.as_ref().map_or(0, |v| v.n_skipped),
        };
        let vis_note = vis
            .as_ref()
            .and_then(|v| v.exposure_note.as_ref())
            .map(|n| format!("visibilities: {n}"));
        let bands = &self.opts.layout.bandwidths_m;
        if has_vis
            && !(bands.len() == self.opts.instrument.wavelengths_m.len()
                && bands.iter().all(|b| b.is_finite()))
        {
            notes.push(
                "the recording has no OI_WAVELENGTH, or no finite EFF_BAND in it: wavelengths \
                 from the P2VM, and EFF_BAND in vis.oifits is the channel spacing"
                    .into(),
            );
        }
        let series = PlotSeries {
            time_s: &self.plot.time,
            pol_um: &self.plot.pol_um,
            res_um: &self.plot.res_um,
            phi: &self.plot.phi,
            gd_um: &self.plot.gd_um,
            snr: &self.plot.snr,
            flux: &self.plot.flux,
            rec_piezo_v: &self.plot.rec_piezo_v,
            piezo_v: &self.plot.piezo_v,
            state: &self.plot.state,
        };
        let opts = &self.opts;
        // The end of a replay is mostly independent pieces: the time-series plot (the largest
        // figure), the tables' last row groups and footers (on their encoders' threads), the
        // OIFITS, and here the spectra, the residual tables and the two other figures. They
        // run side by side; every thread is joined before any error is passed on.
        let (rows, psd_written, plots_written, timeseries) =
            std::thread::scope(|scope| -> Result<_> {
                let timeseries = inputs
                    .plots
                    .then(|| scope.spawn(|| plots::write_timeseries(&plots_dir, &series)));
                let tables = scope.spawn(move || -> Result<()> {
                    if let Some(t) = telemetry {
                        t.finish().context("writing telemetry")?;
                    }
                    if let Some(t) = pol {
                        t.finish().context("writing pol")?;
                    }
                    Ok(())
                });
                let oifits = vis.map(|v| {
                    scope.spawn(|| Self::write_vis(opts, v, &mut spilled, &dir, &digests))
                });
                let here = (|| -> Result<_> {
                    let mut psd_pol = vec![];
                    let mut psd_res = vec![];
                    let psd_written = !welch.is_empty();
                    for w in welch {
                        // A baseline whose every segment holds a DIT without POL (or, for the
                        // residual, an untracked one) has no spectrum: NaN on its grid, and the
                        // note written above; the other baselines keep theirs.
                        let grid = w.streams().0.frequencies();
                        let (pol, res) = w.finish();
                        psd_pol.push(psd_or_nan(pol, &grid).context("POL PSD")?);
                        psd_res.push(psd_or_nan(res, &grid).context("residual PSD")?);
                    }
                    if psd_written {
                        let path = dir.join(format!("psd.{ext}"));
                        write_table_with_metadata(
                            &path,
                            opts.format,
                            psd_columns(&psd_pol, &psd_res),
                            opts.identity.metadata("psd"),
                            false,
                        )
                        .with_context(|| format!("writing {}", path.display()))?;
                    }
                    let mut rows = spilled_rows;
                    rows.extend(residuals.map(|r| r.finish()).unwrap_or_default());
                    let id = &opts.identity;
                    for format in [TableFormat::Parquet, TableFormat::Csv] {
                        for (stem, columns) in [
                            ("residuals", residual_columns(&rows, id)),
                            ("baselines", baseline_columns(&rows, id)),
                        ] {
                            let path = dir.join(format!("{stem}.{}", format.extension()));
                            write_table_with_metadata(
                                &path,
                                format,
                                columns,
                                id.metadata(stem),
                                false,
                            )
                            .with_context(|| format!("writing {}", path.display()))?;
                        }
                    }
                    let mut plots = vec![];
                    if inputs.plots {
                        plots.push(plots::write_psd(
                            &plots_dir,
                            &psd_pol,
                            &psd_res,
                            &rows,
                            opts.config.rate_hz,
                        )?);
                        plots.push(plots::write_residual_vs_snr(
                            &plots_dir,
                            &rows,
                            opts.config.lambda0_um,
                        )?);
                    }
                    Ok((rows, psd_written, plots))
                })();
                let timeseries = timeseries.map(|h| joined(h, "plot")).transpose();
                let tables = joined(tables, "table writer");
                let oifits = oifits.map(|h| joined(h, "OIFITS writer")).transpose();
                let (rows, psd_written, plots) = here?;
                tables?;
                oifits?;
                Ok((rows, psd_written, plots, timeseries?.flatten()))
            })?;
        if has_telemetry {
            products.push(format!("telemetry.{ext}"));
        }
        if has_pol {
            products.push(format!("pol.{ext}"));
        }
        if psd_written {
            products.push(format!("psd.{ext}"));
        } else {
            notes.push(match self.psd_too_short {
                Some(n) => format!(
                    "no PSD: only {n} DITs with a complete POL, fewer than the {MIN_PSD_SEGMENT} \
                     a spectrum needs"
                ),
                None => "no PSD: no DIT with a complete POL while the loop tracked (the \
                         spectra start there: the residual exists on tracked DITs only)"
                    .into(),
            });
        }
        notes.extend(vis_note);
        products.push("residuals.parquet".into());
        products.push("residuals.csv".into());
        products.push("baselines.parquet".into());
        products.push("baselines.csv".into());
        if has_vis {
            products.push("vis.oifits".into());
        }
        let mut figures = plots_written.into_iter();
        for p in [
            figures.next().flatten(),
            timeseries,
            figures.next().flatten(),
        ]
        .into_iter()
        .flatten()
        {
            products.push(format!("plots/{p}"));
        }
        let baselines: Vec<BaselineSummary> = rows
            .iter()
            .filter(|r| r.science_frame.is_none())
            .map(|r| BaselineSummary {
                baseline: r.baseline,
                residual_rms_nm: r.rms_nm,
                residual_rms_nm_noise_subtracted: r.rms_nm_noise_subtracted,
                noise_nm: r.noise_nm,
                pol_rms_nm: r.pol_rms_nm,
                median_snr: r.median_snr,
                tracking_ratio: r.tracking_ratio,
                fringe_jumps: r.fringe_jumps,
                dropouts: r.dropouts,
                contrast_loss: r.contrast_loss,
                pol_psd_slope: r.pol_psd_slope,
                pol_psd_amplitude: r.pol_psd_amplitude,
                cutoff_3db_hz: r.cutoff_3db_hz,
                pol_order_changes: r.pol_order_changes,
                set_point: r.set_point,
            })
            .collect();
        let finite: Vec<f64> = baselines
            .iter()
            .map(|b| b.residual_rms_nm_noise_subtracted)
            .filter(|x| x.is_finite())
            .collect();
        let exposure_residual_rms_nm = if finite.is_empty() {
            f64::NAN
        } else {
            finite.iter().sum::<f64>() / finite.len() as f64
        };
        // Re-run.
        let rerun_summary = match inputs.controller {
            Some(c) => Some(self.rerun(c, inputs.seed)?),
            None => None,
        };
        products.push("summary.json".into());
        let header = &self.opts.header;
        let gain = self.opts.instrument.gain_adu_per_e;
        let rate = self.opts.config.rate_hz;
        let flux: [f64; N_TEL] = std::array::from_fn(|t| {
            if self.flux_n[t] > 0 {
                self.flux_sum[t] / self.flux_n[t] as f64
            } else {
                f64::NAN
            }
        });
        let exposure_stats = super::summary::ExposureStats {
            kmag: header.float("ESO FT ROBJ MAG").unwrap_or(f64::NAN),
            dit_s: header.float("ESO DET3 SEQ1 DIT").unwrap_or(f64::NAN),
            duration_s: self.opts.n_frames as f64 / rate,
            gain_adu_per_e: gain,
            flux_adu_per_dit: flux,
            photons_per_dit: flux.map(|f| f / gain),
            photons_per_s: flux.map(|f| f / gain * rate),
        };
        let identity: serde_json::Map<String, serde_json::Value> = self
            .opts
            .identity
            .exposure
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
            .collect();
        let summary = Summary {
            tool: format!("gravity-ft {}", env!("CARGO_PKG_VERSION")),
            identity,
            exposure_stats,
            command_line: inputs.command_line,
            started: inputs.started,
            host: inputs.host,
            inputs: files,
            exposure: inputs.exposure,
            replay: stats.clone(),
            pd_model: inputs.pd_model_source.to_string(),
            residual_set_point: baselines.first().map_or("STEPS", |b| b.set_point),
            baselines,
            exposure_residual_rms_nm,
            visibilities: vis_summary,
            psd: self.psd,
            rerun: rerun_summary,
            products,
            notes,
            config: self.opts.config.clone(),
        };
        let text = serde_json::to_string_pretty(&summary).context("summary.json")?;
        std::fs::write(dir.join("summary.json"), text + "\n").context("writing summary.json")?;
        Ok(summary)
    }

    fn write_vis(
        opts: &ProductOptions,
        vis: VisResult,
        (frames, cycles): &mut (Spilled<FrameVis>, Spilled<DebiasedVis>),
        dir: &Path,
        digests: &std::collections::BTreeMap<PathBuf, String>,
    ) -> Result<()> {
        let layout = &opts.layout;
        let wavelengths = &opts.instrument.wavelengths_m;
        let bandwidths = if layout.bandwidths_m.len() == wavelengths.len()
            && layout.bandwidths_m.iter().all(|b| b.is_finite())
        {
            layout.bandwidths_m.clone()
        } else {
            // No EFF_BAND in the recording (raw ESO exposures carry no OI_WAVELENGTH): the
            // channel spacing stands for it (summary note).
            channel_spacing(wavelengths)
        };
        let mut product = OifitsProduct::from_header(
            &opts.header,
            wavelengths,
            &bandwidths,
            opts.instrument.polarization,
            vis,
            "adu",
        )
        // The gain is always known here (replay requires it): VISDATA/FLUXDATA in e⁻.
        .to_electrons(opts.instrument.gain_adu_per_e);
        let mut keywords = opts.vis_keywords.clone();
        opts.vis_provenance
            .apply_with_digests(&mut keywords, super::replay::VIS_CATG, digests)?;
        product.extra_keywords.extend(keywords.keywords);
        let path = dir.join("vis.oifits");
        let earlier = Apart { frames, cycles };
        write_oifits_with(&path, &product, earlier, false)
            .with_context(|| format!("writing {}", path.display()))?;
        frames.spill.remove()?;
        cycles.spill.remove()
    }

    fn rerun(&self, c: RerunController, seed: u64) -> Result<RerunSummary> {
        let input = RerunInput {
            pol_um: &self.rerun_pol,
            flux: &self.rerun_flux,
            time_s: &self.rerun_time,
            instrument: &self.opts.instrument,
            config: &self.opts.config,
            seed,
        };
        let fitted = || -> Result<(Vec<Vec<f64>>, Vec<f64>)> {
            let rad = 2.0 * PI / self.opts.config.lambda0_um;
            let mut v = vec![];
            let mut s2 = vec![];
            for b in 0..N_BASE {
                let series: Vec<f64> = self
                    .rerun_pol
                    .iter()
                    .map(|p| p[b] * rad)
                    .filter(|x| x.is_finite())
                    .collect();
                let m = fit_atmosphere_model(&series, ArMethod::Burg).with_context(|| {
                    format!("fitting the AR(30) model of baseline {}", BASELINE_NAMES[b])
                })?;
                v.push(m.v);
                s2.push(m.sigma_v2);
            }
            Ok((v, s2))
        };
        let chosen = match c {
            RerunController::Default => Controller::Default,
            RerunController::RecordedModel => {
                let (v, sigma_v2) = fitted()?;
                Controller::RecordedModel { v, sigma_v2 }
            }
            RerunController::TimeVaryingKalman => {
                let (v, sigma_v2) = fitted()?;
                Controller::TimeVaryingKalman { v, sigma_v2 }
            }
        };
        let name = chosen.name().to_string();
        let mut results = rerun_all(&input, &[Controller::Default, chosen])
            .with_context(|| format!("re-running the loop with the {name} controller"))?;
        let result = results.pop().context("re-run result")?;
        let default = results.pop().context("re-run result")?;
        Ok(RerunSummary {
            controller: name,
            result,
            default,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::oifits::PartSource;

    fn encode(x: &u64, out: &mut Vec<u8>) {
        out.extend_from_slice(&x.to_ne_bytes());
    }

    fn decode(b: &mut &[u8]) -> Option<u64> {
        let (h, t) = b.split_first_chunk::<8>()?;
        *b = t;
        Some(u64::from_ne_bytes(*h))
    }

    /// A spill gives its records back in order, whole or in parts of 64 as often as asked; the
    /// writer's error passes through as it is, a cut file is named, and the file is removed.
    #[test]
    fn spilled_records_come_back_in_parts_and_a_cut_file_is_named() {
        let dir = std::env::temp_dir().join(format!("gft-spill-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let values: Vec<u64> = (0..150).collect();
        let mut spill = Spill::new(dir.join("parts.scratch"));
        for c in values.chunks(7) {
            spill.write(c, encode).unwrap();
        }
        let mut spilled = Spilled::new(&mut spill, decode).unwrap();
        for _ in 0..2 {
            let mut parts = vec![];
            spilled
                .for_each_part(&mut |p| {
                    parts.push(p.to_vec());
                    Ok(())
                })
                .unwrap();
            assert_eq!(parts.iter().map(Vec::len).collect::<Vec<_>>(), [64, 64, 22]);
            assert_eq!(parts.concat(), values);
        }
        let mut full = |_: &mut [u64]| -> Result<(), IoError> {
            Err(IoError::File {
                file: "vis.oifits".into(),
                message: "disk full".into(),
            })
        };
        let err = spilled.for_each_part(&mut full).unwrap_err();
        assert_eq!(err.to_string(), "vis.oifits: disk full");
        let path = spilled.spill.path.clone();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let err = spilled.for_each_part(&mut |_| Ok(())).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("{}: 5 bytes after the last record", path.display())
        );
        spilled.spill.remove().unwrap();
        assert!(!path.exists());

        let mut spill = Spill::new(dir.join("whole.scratch"));
        spill.write(&values, encode).unwrap();
        assert_eq!(spill.read_back(decode, 2).unwrap(), values);
        assert!(!dir.join("whole.scratch").exists());
        // Nothing written: nothing read, and no file made.
        let mut spill = Spill::new(dir.join("empty.scratch"));
        spill.write(&[], encode).unwrap();
        assert!(spill.read_back(decode, 0).unwrap().is_empty());
        assert!(!dir.join("empty.scratch").exists());
        std::fs::remove_dir(&dir).unwrap();
    }
}
