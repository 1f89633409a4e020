//! `gravity-ft replay`: the frames of one exposure through the real-time core, and the products
//! made of what it saw (DESIGN.md §1 item 4, §5, §7). The work is the library's
//! (`gravity_ft::products::replay`, which a batch runs too); this module maps the flags onto a
//! [`ReplayJob`], installs the Ctrl-C handler that removes unfinished products, shows the
//! progress bar and prints the summary.

use crate::{output, Global};
use anyhow::Result;
use clap::{Args, ValueEnum};
use gravity_ft::io::columnar::TableFormat;
use gravity_ft::products::observer::{RerunController, MIN_PSD_SEGMENT};
use gravity_ft::products::replay::ReplayJob;
use gravity_ft::products::summary::ChecksumAlgorithm;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Replay the recorded SAPHIRA frames of one exposure (ESO FITS, or one exposure of an MCAP night log \
with --exposure) through the same real-time core that `simulate` runs: estimators, references, \
weighting, state machine, group-delay integrator, phase-delay Kalman controller. The P2VM (and its \
dark, or --dark) turns pixels into fluxes and coherent fluxes; the piezo model (identify-piezo) \
gives the actuator taps for the core and for the pseudo-open-loop (POL) phase, rebuilt from the \
recorded commands PIEZO_DL_OFFSET and VLTI_DL_OFFSET (Eq. eq:atm: actuators removed first, then \
unwrapped). The phase-delay model is --ar (fit-atmosphere) or a random walk whose innovation \
variance comes from the first 5 s of POL.

OUTDIR receives:
  telemetry.parquet   per DIT: estimators, state, rank, weights, recomputed and recorded commands
                      (not with --tables minimal)
  pol.parquet         per DIT: time (s), pol_12..pol_34 and res_12..res_34 (µm), var_12.. (rad²)
  psd.parquet         Welch PSDs of POL and residual (µm²/Hz), reverse cumulative RMS, rejection
  residuals.parquet   per baseline and window (science frame, exposure): RMS, S/N, tracking, jumps...
  residuals.csv       the same table as CSV
  vis.oifits          raw and π-debiased visibilities and closure phases (OIFITS v2)
  plots/              psd.png, timeseries.png, residual_vs_snr.png
  summary.json        per-baseline figures, the effective configuration, inputs and checksums

With --initial-state FILE.truth.fits (a simulated recording's truth) the core starts from the \
simulator's snapshot and configuration, and with --p2vm FILE.truth.fits it uses the simulator's \
own instrument: the recomputed commands then equal the recorded ones.

--controller re-runs the closed loop on the reconstructed POL disturbance with another \
phase-delay controller (the random walk or --ar model = default, an AR(30) fitted on this \
exposure's POL = recorded-model, or a time-varying Kalman filter on that model) and reports the \
residual it would have reached next to the default's.

Example:
    gravity-ft replay testdata/sim/obs_at_good.fits --p2vm testdata/sim/p2vm.fits \\
        --piezo testdata/sim/piezo.fits -o replay-out";

/// Alternative phase-delay controllers for the re-run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ControllerArg {
    /// The core's model (random walk, or --ar)
    Default,
    /// An AR(30) fitted on this exposure's POL, asymptotic Kalman gain
    RecordedModel,
    /// The same model with a time-varying Kalman filter (covariance propagated every DIT)
    TimeVaryingKalman,
}

/// Checksum of the input files in `summary.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ChecksumArg {
    /// BLAKE3 (`b3sum`, Python `blake3`): about 5 GB/s here, 4× faster than SHA-256
    Blake3,
    /// SHA-256 (`sha256sum`, Python `hashlib`)
    Sha256,
}

/// Table format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// Apache Parquet
    Parquet,
    /// Comma-separated values
    Csv,
}

/// Which per-DIT tables to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TablesArg {
    /// POL, PSD, residuals, OIFITS, plots, summary: no telemetry table (a fifth of the bytes)
    Minimal,
    /// Everything, the per-DIT telemetry table included
    Full,
}

impl From<TablesArg> for gravity_ft::products::replay::Tables {
    fn from(t: TablesArg) -> Self {
        match t {
            TablesArg::Minimal => Self::Minimal,
            TablesArg::Full => Self::Full,
        }
    }
}

/// Flags of `gravity-ft replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording (.fits, or .mcap with --exposure)
    pub recording: PathBuf,
    /// P2VM product (calibrate, or the ESO pipeline's P2VM map); a simulator truth file gives
    /// the simulator's own instrument
    #[arg(long, value_name = "FILE")]
    pub p2vm: PathBuf,
    /// Piezo model (identify-piezo product)
    #[arg(long, value_name = "FILE")]
    pub piezo: PathBuf,
    /// AR(30) model and Kalman gains (fit-atmosphere product); default: random walk
    #[arg(long, value_name = "FILE")]
    pub ar: Option<PathBuf>,
    /// Dark (ESO dark map, or a DARK/SKY exposure) instead of the P2VM's
    #[arg(long, value_name = "FILE")]
    pub dark: Option<PathBuf>,
    /// Start from the core's snapshot (and configuration) in a simulator truth file
    #[arg(long, value_name = "FILE.truth.fits")]
    pub initial_state: Option<PathBuf>,
    /// Output directory
    #[arg(short, long, value_name = "OUTDIR")]
    pub output: PathBuf,
    /// Exposure of a night log: an index (0-based), or a selection naming one (type=PIEZOTF)
    #[arg(long, value_name = "N")]
    pub exposure: Option<gravity_ft::io::ExposureSelection>,
    /// Core configuration (TOML) over the defaults
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Detector gain (ADU/e⁻) instead of ESO INS DET3 GAIN
    #[arg(long, value_name = "ADU_PER_E")]
    pub gain: Option<f64>,
    /// Welch segment length (samples, at least 16; shortened to the exposure)
    #[arg(long, value_name = "N", default_value_t = 4096,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new()
              .range(MIN_PSD_SEGMENT as u64..))]
    pub nperseg: usize,
    /// Re-run the loop on the POL with this phase-delay controller
    #[arg(long, value_enum)]
    pub controller: Option<ControllerArg>,
    /// Seed of the re-run's noise
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Table format of telemetry, pol, psd (residuals are written in both)
    #[arg(long, value_enum, default_value_t = FormatArg::Parquet)]
    pub format: FormatArg,
    /// Tables to write: `minimal` leaves out the per-DIT telemetry table (most of the bytes)
    #[arg(long, value_enum, default_value_t = TablesArg::Full)]
    pub tables: TablesArg,
    /// Do not draw the plots
    #[arg(long)]
    pub no_plots: bool,
    /// Checksum of the input files written into summary.json
    #[arg(long, value_enum, default_value_t = ChecksumArg::Blake3)]
    pub checksum: ChecksumArg,
    /// A P2VM taken more than this many days before the recording (their MJD-OBS or
    /// DATE-OBS) gets a note in the summary
    #[arg(long, value_name = "DAYS", default_value_t = gravity_ft::products::replay::DEFAULT_P2VM_MAX_AGE_DAYS)]
    pub p2vm_max_age_days: f64,
    /// Replace an existing OUTDIR (only an earlier replay's: one with a summary.json and none
    /// of the inputs inside)
    #[arg(long)]
    pub force: bool,
    /// No progress bar
    #[arg(short, long)]
    pub quiet: bool,
}

impl From<ControllerArg> for RerunController {
    fn from(c: ControllerArg) -> RerunController {
        match c {
            ControllerArg::Default => RerunController::Default,
            ControllerArg::RecordedModel => RerunController::RecordedModel,
            ControllerArg::TimeVaryingKalman => RerunController::TimeVaryingKalman,
        }
    }
}

impl From<ChecksumArg> for ChecksumAlgorithm {
    fn from(c: ChecksumArg) -> ChecksumAlgorithm {
        match c {
            ChecksumArg::Blake3 => ChecksumAlgorithm::Blake3,
            ChecksumArg::Sha256 => ChecksumAlgorithm::Sha256,
        }
    }
}

impl From<FormatArg> for TableFormat {
    fn from(f: FormatArg) -> TableFormat {
        match f {
            FormatArg::Parquet => TableFormat::Parquet,
            FormatArg::Csv => TableFormat::Csv,
        }
    }
}

impl ReplayArgs {
    /// The library's job for these flags (a night log's exposure resolved: a selection naming
    /// several is an error pointing to `batch`).
    pub fn job(&self) -> anyhow::Result<ReplayJob> {
        let exposure = match &self.exposure {
            Some(sel) => gravity_ft::io::selection::select_one(&self.recording, Some(sel))?,
            None => None,
        };
        Ok(ReplayJob {
            recording: self.recording.clone(),
            exposure,
            p2vm: self.p2vm.clone(),
            piezo: self.piezo.clone(),
            ar: self.ar.clone(),
            dark: self.dark.clone(),
            initial_state: self.initial_state.clone(),
            config: self.config.clone(),
            gain: self.gain,
            output: self.output.clone(),
            force: self.force,
            nperseg: self.nperseg,
            controller: self.controller.map(Into::into),
            seed: self.seed,
            format: self.format.into(),
            plots: !self.no_plots,
            checksum: self.checksum.into(),
            command_line: std::env::args().collect(),
            p2vm_max_age_days: self.p2vm_max_age_days,
            tables: self.tables.into(),
        })
    }
}

fn progress_bar(quiet: bool, total: usize) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(total as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg:>8} [{bar:40}] {pos}/{len} DIT ({rate}, {eta})")
            .expect("valid template")
            // indicatif's own {per_sec} prints four decimals of a rate in the hundred thousands.
            .with_key(
                "rate",
                |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.0} DIT/s", state.per_sec());
                },
            )
            .progress_chars("=> "),
    );
    pb.set_message("replay");
    pb
}

/// On SIGINT/SIGTERM/SIGHUP: remove the staging directories being written, say what is left,
/// exit 130.
pub fn remove_staging_on_interrupt() {
    // Installed once per process; a second call (tests in one process) keeps the first.
    let _ = ctrlc::set_handler(|| {
        // Held until `exit`: no thread can rename or create anything meanwhile.
        let interruption = gravity_ft::products::staging::remove_all_live();
        let _files = gravity_ft::io::atomic::remove_all_live();
        match interruption.committed() {
            Some(target) if interruption.removed().is_empty() => output::human(&format!(
                "interrupted after the products were written: {} is complete\n",
                target.display()
            )),
            _ => output::human("interrupted: nothing written\n"),
        }
        std::process::exit(130);
    });
}

/// Run `gravity-ft replay`.
pub fn run(args: &ReplayArgs, global: &Global) -> Result<()> {
    let started = std::time::Instant::now();
    // Before the staging directory exists, so that no interruption can leave it behind.
    remove_staging_on_interrupt();
    let mut pb: Option<ProgressBar> = None;
    let summary = gravity_ft::products::replay::run(&args.job()?, &mut |done, total| {
        let bar = pb.get_or_insert_with(|| progress_bar(args.quiet, total));
        if done >= total {
            bar.finish_and_clear();
        } else {
            bar.set_position(done as u64);
        }
    })?;
    output::human(&summary.human_text(&args.output));
    // On stderr only: summary.json stays the same from run to run.
    let seconds = started.elapsed().as_secs_f64();
    output::human(&format!(
        "took {seconds:.1} s ({:.0} DITs per second)\n",
        summary.replay.n_frames as f64 / seconds.max(1e-9)
    ));
    if global.json {
        output::json(&summary)?;
    }
    Ok(())
}
