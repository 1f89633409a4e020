//! `gravity-ft replay`: the frames of one exposure through the real-time core, and the products
//! made of what it saw (DESIGN.md §1 item 4, §5, §7): per-DIT telemetry, pseudo-open-loop and
//! residual OPD, their PSDs, residual tables, π-debiased visibilities (OIFITS), plots and a
//! summary. The numerics are in `gravity_ft::replay` and `gravity_ft::analysis`; this module
//! loads the calibrations, builds the core's configuration, and writes OUTDIR atomically (a
//! staging directory renamed into place at the end: nothing half-written).

use super::replay_products::{ProductOptions, Products};
use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use gravity_ft::calib::load_dark;
use gravity_ft::calib::product::load_p2vm;
use gravity_ft::config::CoreConfig;
use gravity_ft::geometry::N_BASE;
use gravity_ft::ident::atmosphere_fit::load_ar;
use gravity_ft::ident::piezo_fit::load_piezo;
use gravity_ft::instrument::Instrument;
use gravity_ft::io::columnar::TableFormat;
use gravity_ft::io::{open_recording, DprType, Recording};
use gravity_ft::replay::{self, DitRecord, ReplayObserver, ReplaySetup};
use gravity_ft::rt::CoreState;
use gravity_ft::sim::truth;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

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
    /// Exposure of a night log (0-based)
    #[arg(long, value_name = "N")]
    pub exposure: Option<usize>,
    /// Core configuration (TOML) over the defaults
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Detector gain (ADU/e⁻) instead of ESO INS DET3 GAIN
    #[arg(long, value_name = "ADU_PER_E")]
    pub gain: Option<f64>,
    /// Welch segment length (samples, at least 16; shortened to the exposure)
    #[arg(long, value_name = "N", default_value_t = 4096,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new()
              .range(super::replay_products::MIN_PSD_SEGMENT as u64..))]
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
    /// Do not draw the plots
    #[arg(long)]
    pub no_plots: bool,
    /// Checksum of the input files written into summary.json
    #[arg(long, value_enum, default_value_t = ChecksumArg::Blake3)]
    pub checksum: ChecksumArg,
    /// Replace an existing OUTDIR (only an earlier replay's: one with a summary.json and none
    /// of the inputs inside)
    #[arg(long)]
    pub force: bool,
    /// No progress bar
    #[arg(short, long)]
    pub quiet: bool,
}

/// The core's configuration and instrument for this recording, and what they came from.
pub struct Setup {
    /// Core configuration.
    pub config: CoreConfig,
    /// Instrument.
    pub instrument: Instrument,
    /// Piezo taps (rad/V) of the POL reconstruction.
    pub pol_taps: [[f64; 5]; 4],
    /// Initial state.
    pub state: Option<CoreState>,
    /// Where the PD model came from.
    pub pd_model_source: String,
    /// The instrument and the initial state are a simulator truth's: the recorded commands are
    /// then reproduced to 1e-9 rad.
    pub exact: bool,
    /// Notes for the summary.
    pub notes: Vec<String>,
}

/// The calibrations and options a core needs for a recording (shared by `replay` and
/// `fit-atmosphere` on a recording).
pub struct CoreInputs<'a> {
    /// P2VM product or truth file.
    pub p2vm: &'a Path,
    /// Piezo model.
    pub piezo: &'a Path,
    /// AR model.
    pub ar: Option<&'a Path>,
    /// Dark.
    pub dark: Option<&'a Path>,
    /// Truth file with the initial state.
    pub initial_state: Option<&'a Path>,
    /// Core configuration (TOML).
    pub config: Option<&'a Path>,
    /// Detector gain.
    pub gain: Option<f64>,
    /// The exposure of a night log: a night's truth file gives that exposure's tables.
    pub exposure: Option<usize>,
}

/// Build the core's configuration: defaults or --config, the recording's rate and science DIT,
/// the piezo taps, the PD model (--ar, the truth's, or a random walk tuned on the first 5 s).
pub fn setup(args: &CoreInputs, rec: &mut dyn Recording) -> Result<Setup> {
    let header = rec.header().clone();
    let mut notes = vec![];
    if let Some(catg) = header.string("ESO PRO CATG") {
        bail!(
            "{} is a product (ESO PRO CATG = {catg}), not a recording of frames",
            rec.source()
        );
    }
    match header.dpr_type() {
        Some(DprType::Object) | None => {}
        Some(t) => notes.push(format!(
            "the recording is a {} exposure (ESO DPR TYPE), not an observation: its fringe \
             figures are those of a calibration",
            t.as_str()
        )),
    }
    let gain = args
        .gain
        .or(header.gain())
        .context("no detector gain: the header has no ESO INS DET3 GAIN; give --gain")?;
    // The instrument: a truth file (exact replays), or a P2VM product with its dark or --dark.
    // A night log's truth file holds each exposure's tables, suffixed `_k`.
    let truth_exposure = |path: &Path| args.exposure.filter(|&k| truth::has_exposure(path, k));
    let p2vm_exposure = truth_exposure(args.p2vm);
    let is_truth = p2vm_exposure.is_some()
        || gravity_ft::io::fits::read_table(args.p2vm, "TRUTH_V2PM").is_ok();
    let instrument = if is_truth {
        if args.dark.is_some() {
            bail!(
                "--dark cannot be combined with a truth file as --p2vm (it has its own background)"
            );
        }
        notes.push("instrument: the simulator's own (truth file)".into());
        truth::read_instrument_at(args.p2vm, p2vm_exposure, rec.layout(), gain)
            .with_context(|| format!("reading the instrument of {}", args.p2vm.display()))?
    } else {
        let product = load_p2vm(args.p2vm)
            .with_context(|| format!("reading the P2VM {}", args.p2vm.display()))?;
        let dark = match args.dark {
            Some(d) => {
                let (m, s, l) =
                    load_dark(d).with_context(|| format!("reading the dark {}", d.display()))?;
                if l.npix() != rec.layout().npix() || l.nx != rec.layout().nx {
                    bail!(
                        "{}: dark of {} pixels ({} per output), the recording {} has {} ({})",
                        d.display(),
                        l.npix(),
                        l.nx,
                        rec.source(),
                        rec.layout().npix(),
                        rec.layout().nx
                    );
                }
                Some((m, s, l.nx))
            }
            None => None,
        };
        product
            .instrument(
                dark.as_ref()
                    .map(|(m, s, nx)| (m.as_slice(), s.as_slice(), *nx)),
                Some(args.gain.or(header.gain()).unwrap_or(gain)),
            )
            .with_context(|| format!("building the instrument from {}", args.p2vm.display()))?
    };
    replay::check_instrument(rec, &instrument).with_context(|| {
        format!(
            "the P2VM {} does not fit the recording",
            args.p2vm.display()
        )
    })?;
    let taps = load_piezo(args.piezo)
        .with_context(|| format!("reading the piezo model {}", args.piezo.display()))?;
    check_piezo_stations(args.piezo, &header, &rec.source())?;

    if let Some(path) = args.initial_state {
        let state_exposure = truth_exposure(path);
        let cfg_text = truth::read_text_at(path, state_exposure, "CORE_CONFIG")
            .with_context(|| format!("reading the core configuration of {}", path.display()))?;
        let config = CoreConfig::from_toml(&cfg_text)
            .with_context(|| format!("{}: CORE_CONFIG", path.display()))?;
        let state_text = truth::read_text_at(path, state_exposure, "CORE_STATE")
            .with_context(|| format!("reading the core snapshot of {}", path.display()))?;
        let state: CoreState = toml::from_str(&state_text)
            .with_context(|| format!("{}: CORE_STATE is not a core snapshot", path.display()))?;
        if args.config.is_some() || args.ar.is_some() {
            notes.push(
                "--config/--ar ignored: the snapshot belongs to the truth file's configuration"
                    .into(),
            );
        }
        if let Some(rate) = recording_rate_hz(rec)? {
            if (config.rate_hz - rate).abs() > 0.02 * rate {
                bail!(
                    "{}: its core ran at {:.0} Hz, the recording {} at {rate:.0} Hz: it is not \
                     this recording's truth",
                    path.display(),
                    config.rate_hz,
                    rec.source()
                );
            }
        }
        check_piezo_rate(args.piezo, config.rate_hz, &rec.source())?;
        // The core keeps the simulator's actuator model (its snapshot's histories are in it);
        // the POL uses the identified taps, as on real data.
        return Ok(Setup {
            config,
            instrument,
            pol_taps: taps,
            state: Some(state),
            pd_model_source: format!("the simulator's ({})", path.display()),
            exact: is_truth,
            notes,
        });
    }

    let mut config = match args.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            CoreConfig::from_toml(&text).with_context(|| format!("{}", p.display()))?
        }
        None => CoreConfig::default(),
    };
    // The rate from TIME, checked against ESO FT RATE.
    let measured_rate = recording_rate_hz(rec)?;
    if let Some(rate) = measured_rate {
        config.rate_hz = rate;
        if let Some(p) = header.ft_period_s() {
            let from_header = 1.0 / p;
            if (from_header - config.rate_hz).abs() > 0.02 * config.rate_hz {
                notes.push(format!(
                    "rate from TIME {:.1} Hz, ESO FT RATE says {:.1} Hz: TIME used",
                    config.rate_hz, from_header
                ));
            }
        }
    }
    if measured_rate.is_some() {
        // A single-frame recording has no measured rate to compare the model's with.
        check_piezo_rate(args.piezo, config.rate_hz, &rec.source())?;
    }
    config.modulation.science_dit_s = header.science_dit_s().unwrap_or_else(|| {
        notes.push("no ESO DET2 SEQ1 DIT: science frames of 0.5 s".into());
        0.5
    });
    if config.pixels.saturation_adu.is_none() {
        if let Some(ceiling) = rec.pixel_ceiling() {
            // DESIGN.md §10: saturated pixels are excluded; integer storage clips at its ceiling.
            config.pixels.saturation_adu = Some(ceiling);
            notes.push(format!(
                "pixels at {ceiling} ADU (the ceiling of the recording's integer PIX) are saturated and excluded"
            ));
        }
    }
    config.piezo.taps = taps;
    let pd_model_source = match args.ar {
        Some(path) => {
            let m = load_ar(path).with_context(|| format!("reading {}", path.display()))?;
            config.pd.ar = Some(m.v.clone());
            config.pd.kalman_gain = Some(m.gain.clone());
            for b in 0..N_BASE {
                config.pd.sigma_v2[b] = m.sigma2[b];
                config.pd.sigma_w2[b] = m.noise_var[b];
            }
            format!("AR(30) of {}", path.display())
        }
        None => {
            config.pd.ar = None;
            config.pd.kalman_gain = None;
            match random_walk_variances(&config, &instrument, rec)? {
                Some((v2, w2)) => {
                    config.pd.sigma_v2 = v2;
                    config.pd.sigma_w2 = w2;
                    "random walk, σ_v² and σ_w² from the POL of the first 5 s".into()
                }
                None => {
                    notes.push(
                        "no POL in the first 5 s (no recorded commands, or no DIT with a \
                         usable fringe): the random walk keeps the default variances"
                            .into(),
                    );
                    "random walk, default variances".into()
                }
            }
        }
    };
    config
        .validate()
        .context("the effective core configuration is invalid")?;
    Ok(Setup {
        config,
        instrument,
        pol_taps: taps,
        state: None,
        pd_model_source,
        exact: false,
        notes,
    })
}

/// The frame rate from the median `TIME` step of the first 1024 frames; None for a single
/// frame.
fn recording_rate_hz(rec: &mut dyn Recording) -> Result<Option<f64>> {
    let mut block = gravity_ft::io::FrameBlock::default();
    rec.read_frames(0, 1024, &mut block)?;
    let mut steps: Vec<i64> = block.time_us.windows(2).map(|w| w[1] - w[0]).collect();
    steps.sort_unstable();
    match steps.get(steps.len() / 2) {
        Some(&step) if step <= 0 => bail!("{}: TIME does not increase", rec.source()),
        Some(&step) => Ok(Some(1e6 / step as f64)),
        None => Ok(None),
    }
}

/// `ESO ISS CONF STATION1..4`, when all four are there.
fn stations(header: &gravity_ft::io::Header) -> Option<[String; 4]> {
    let st = |n: usize| {
        header
            .string(&format!("ESO ISS CONF STATION{n}"))
            .map(|s| s.trim().to_string())
    };
    Some([st(1)?, st(2)?, st(3)?, st(4)?])
}

/// A piezo model identified with other telescopes (its `ESO ISS CONF STATION1..4`, which
/// `identify-piezo` copies from its input) than the recording's is refused: the taps belong to
/// the beams of that configuration. Without stations on either side nothing is compared.
fn check_piezo_stations(
    piezo: &Path,
    recording: &gravity_ft::io::Header,
    source: &str,
) -> Result<()> {
    let header = gravity_ft::io::fits::read_primary_header(piezo)
        .with_context(|| format!("reading the piezo model {}", piezo.display()))?;
    if let (Some(p), Some(r)) = (stations(&header), stations(recording)) {
        if p != r {
            bail!(
                "{}: the piezo model was identified with the telescopes {} (ESO ISS CONF \
                 STATION1..4), the recording {source} has {}: identify the piezos of this \
                 configuration",
                piezo.display(),
                p.join(" "),
                r.join(" ")
            );
        }
    }
    Ok(())
}

/// The piezo taps are per DIT (delays of 1..5 frames, Table "tb:gain"): a model identified at
/// another frame rate than the recording's (its `ESO FT RATE`, when it has one) does not
/// describe this loop.
fn check_piezo_rate(piezo: &Path, rate_hz: f64, recording: &str) -> Result<()> {
    let header = gravity_ft::io::fits::read_primary_header(piezo)
        .with_context(|| format!("reading the piezo model {}", piezo.display()))?;
    if let Some(p) = header.ft_period_s().filter(|p| *p > 0.0) {
        let identified_hz = 1.0 / p;
        if (identified_hz - rate_hz).abs() > 0.02 * rate_hz {
            bail!(
                "{}: the piezo model was identified at {identified_hz:.0} Hz, the recording {recording} \
                 runs at {rate_hz:.0} Hz; its taps are per DIT: identify the piezos at {rate_hz:.0} Hz",
                piezo.display()
            );
        }
    }
    Ok(())
}

/// DESIGN.md §10: before any fit the PD model is a random walk with σ_v² from the first 5 s of
/// POL. A first pass over those frames gives the variance of the POL increments and the median
/// measured phase variance, per baseline.
fn random_walk_variances(
    config: &CoreConfig,
    instrument: &Instrument,
    rec: &mut dyn Recording,
) -> Result<Option<([f64; N_BASE], [f64; N_BASE])>> {
    struct Increments {
        last: [f64; N_BASE],
        sum2: [f64; N_BASE],
        n: [usize; N_BASE],
        var_phi: [Vec<f64>; N_BASE],
    }
    impl ReplayObserver for Increments {
        fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
            for b in 0..N_BASE {
                let p = d.pol.pol[b];
                let tracked = d.telemetry.weights[b] > 0.0;
                if p.is_finite() && self.last[b].is_finite() && tracked {
                    let dp = p - self.last[b];
                    self.sum2[b] += dp * dp;
                    self.n[b] += 1;
                }
                self.last[b] = p;
                if tracked && d.telemetry.var_phi[b].is_finite() {
                    self.var_phi[b].push(d.telemetry.var_phi[b]);
                }
            }
            Ok(())
        }
    }
    let mut obs = Increments {
        last: [f64::NAN; N_BASE],
        sum2: [0.0; N_BASE],
        n: [0; N_BASE],
        var_phi: Default::default(),
    };
    let frames = (5.0 * config.rate_hz).round() as usize;
    replay::run(
        rec,
        ReplaySetup {
            config: config.clone(),
            instrument: instrument.clone(),
            initial_state: None,
            frames: Some(frames),
            pol_taps: None,
        },
        &mut obs,
        &mut |_, _| {},
    )?;
    if obs.n.iter().any(|&n| n < 100) {
        return Ok(None);
    }
    let mut v2 = [0.0; N_BASE];
    let mut w2 = [0.0; N_BASE];
    for b in 0..N_BASE {
        let vp = &mut obs.var_phi[b];
        vp.sort_by(f64::total_cmp);
        w2[b] = vp[vp.len() / 2];
        // The increments hold the noise twice (Δ of white noise): remove it.
        let raw = obs.sum2[b] / obs.n[b] as f64;
        v2[b] = (raw - 2.0 * w2[b]).max(0.05 * raw);
    }
    Ok(Some((v2, w2)))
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

/// Where the products are, for the Ctrl-C handler. Every change of state and every file
/// operation on the staging directory or OUTDIR happens under this lock, and the handler holds
/// it until the process exits: an interruption waits for a rename instead of cutting it in two,
/// and nothing moves after the handler has looked.
enum StagingState {
    /// No replay writing.
    Idle,
    /// Products being written into this staging directory: removed on interruption.
    Writing(PathBuf),
    /// OUTDIR complete: an interruption from here on leaves it.
    Committed(PathBuf),
}

static STAGING: std::sync::Mutex<StagingState> = std::sync::Mutex::new(StagingState::Idle);

fn staging_state() -> std::sync::MutexGuard<'static, StagingState> {
    STAGING
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// On SIGINT/SIGTERM/SIGHUP: remove the staging directory, say what is left, exit 130.
fn remove_staging_on_interrupt() {
    // Installed once per process; a second call (tests in one process) keeps the first.
    let _ = ctrlc::set_handler(|| {
        // Held until `exit`: the main thread cannot rename or create anything meanwhile.
        let state = staging_state();
        match &*state {
            StagingState::Writing(dir) => {
                // The writer threads may still be adding files: a second pass removes those.
                for _ in 0..2 {
                    let _ = std::fs::remove_dir_all(dir);
                }
                crate::output::human("interrupted: nothing written\n");
            }
            StagingState::Committed(target) => crate::output::human(&format!(
                "interrupted after the products were written: {} is complete\n",
                target.display()
            )),
            StagingState::Idle => crate::output::human("interrupted: nothing written\n"),
        }
        std::process::exit(130);
    });
}

/// Staging directories of replays into `name` that no running process owns (killed by a signal
/// the handler cannot catch): removed before a new one starts. Only where `/proc` says which
/// processes run.
fn remove_stale_staging(parent: &Path, name: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let prefix = format!(".{name}.partial-");
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file_name = e.file_name().to_string_lossy().to_string();
        let Some(pid) = file_name.strip_prefix(&prefix) else {
            continue;
        };
        if pid.parse::<u32>().is_ok_and(|pid| {
            pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists()
        }) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A staging directory next to OUTDIR, removed unless committed (and on Ctrl-C).
struct Staging {
    dir: PathBuf,
    /// Where an earlier OUTDIR waits while `--force` replaces it (named for this process).
    old: PathBuf,
    target: PathBuf,
    done: bool,
}

impl Staging {
    /// The staging directory for `target`. `--force` replaces only an earlier replay's OUTDIR
    /// (a directory with a `summary.json`) that holds none of `inputs`: a mistyped `-o` must not
    /// delete a recording or a folder of them.
    fn new(target: &Path, force: bool, inputs: &[&Path]) -> Result<Staging> {
        if target.exists() && !force {
            bail!("{} exists: give --force to replace it", target.display());
        }
        if target.exists() {
            if !target.is_dir() {
                bail!(
                    "{} is a file, not an earlier replay's OUTDIR: --force replaces only those",
                    target.display()
                );
            }
            if !target.join("summary.json").is_file() {
                bail!(
                    "{} has no summary.json: it is not an earlier replay's OUTDIR, and --force \
                     replaces only those",
                    target.display()
                );
            }
            let outdir = target
                .canonicalize()
                .with_context(|| format!("resolving {}", target.display()))?;
            for input in inputs {
                if input.canonicalize().is_ok_and(|p| p.starts_with(&outdir)) {
                    bail!(
                        "{} is inside OUTDIR {}: --force would delete it",
                        input.display(),
                        target.display()
                    );
                }
            }
        }
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = target
            .file_name()
            .with_context(|| {
                format!(
                    "OUTDIR {} names no directory of its own: give one, e.g. replay-out",
                    target.display()
                )
            })?
            .to_string_lossy()
            .to_string();
        remove_stale_staging(&parent, &name);
        let pid = std::process::id();
        let dir = parent.join(format!(".{name}.partial-{pid}"));
        remove_staging_on_interrupt();
        {
            // Created and recorded under one lock: an interruption sees both or neither.
            let mut state = staging_state();
            if dir.exists() {
                std::fs::remove_dir_all(&dir).ok();
            }
            std::fs::create_dir_all(dir.join("plots")).with_context(|| {
                format!(
                    "creating OUTDIR {} (its products are written first into {})",
                    target.display(),
                    dir.display()
                )
            })?;
            *state = StagingState::Writing(dir.clone());
        }
        Ok(Staging {
            old: parent.join(format!(".{name}.old-{pid}")),
            dir,
            target: target.to_path_buf(),
            done: false,
        })
    }

    fn commit(mut self) -> Result<()> {
        let mut state = staging_state();
        if self.target.exists() {
            std::fs::rename(&self.target, &self.old)
                .with_context(|| format!("moving the old {} away", self.target.display()))?;
            if let Err(e) = std::fs::rename(&self.dir, &self.target) {
                // The earlier OUTDIR goes back where it was.
                let _ = std::fs::rename(&self.old, &self.target);
                return Err(e)
                    .with_context(|| format!("moving the products to {}", self.target.display()));
            }
            std::fs::remove_dir_all(&self.old).ok();
        } else {
            std::fs::rename(&self.dir, &self.target)
                .with_context(|| format!("moving the products to {}", self.target.display()))?;
        }
        *state = StagingState::Committed(self.target.clone());
        self.done = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            // Under the lock, so that an interruption does not exit halfway through.
            let mut state = staging_state();
            std::fs::remove_dir_all(&self.dir).ok();
            *state = StagingState::Idle;
        }
    }
}

/// Run `gravity-ft replay`.
pub fn run(args: &ReplayArgs, global: &Global) -> Result<()> {
    let started = std::time::Instant::now();
    let mut rec = open_recording(&args.recording, args.exposure)
        .with_context(|| format!("opening {}", args.recording.display()))?;
    let mut files = vec![
        ("recording", args.recording.clone()),
        ("p2vm", args.p2vm.clone()),
        ("piezo", args.piezo.clone()),
    ];
    for (role, p) in [
        ("ar", &args.ar),
        ("dark", &args.dark),
        ("initial_state", &args.initial_state),
    ] {
        if let Some(p) = p {
            files.push((role, p.clone()));
        }
    }
    // Every input, checksummed or not, must survive --force.
    let inputs: Vec<&Path> = files
        .iter()
        .map(|(_, p)| p.as_path())
        .chain(args.config.as_deref())
        .collect();
    let staging = Staging::new(&args.output, args.force, &inputs)?;
    let setup = setup(
        &CoreInputs {
            p2vm: &args.p2vm,
            piezo: &args.piezo,
            ar: args.ar.as_deref(),
            dark: args.dark.as_deref(),
            initial_state: args.initial_state.as_deref(),
            config: args.config.as_deref(),
            gain: args.gain,
            // A night log of one exposure opens without --exposure: that is exposure 0.
            exposure: args
                .exposure
                .or_else(|| gravity_ft::io::is_mcap(&args.recording).then_some(0)),
        },
        rec.as_mut(),
    )?;
    let format = match args.format {
        FormatArg::Parquet => TableFormat::Parquet,
        FormatArg::Csv => TableFormat::Csv,
    };
    let n = rec.n_frames();
    let products = Products::new(ProductOptions {
        dir: staging.dir.clone(),
        format,
        nperseg: args.nperseg,
        n_frames: n,
        config: setup.config.clone(),
        instrument: setup.instrument.clone(),
        header: rec.header().clone(),
        layout: rec.layout().clone(),
        keep_for_rerun: args.controller.is_some(),
    })?;
    let algorithm = args.checksum;
    let checksums = std::thread::spawn(move || super::replay_products::checksums(files, algorithm));
    let pb = progress_bar(args.quiet, n);
    // The products are computed on a second thread while the core steps through the frames.
    let mut observer = replay::ThreadedObserver::spawn(products);
    let stats = replay::run(
        rec.as_mut(),
        ReplaySetup {
            config: setup.config.clone(),
            instrument: setup.instrument.clone(),
            initial_state: setup.state.clone(),
            frames: None,
            pol_taps: Some(setup.pol_taps),
        },
        &mut observer,
        &mut |done, _| pb.set_position(done as u64),
    )
    .with_context(|| format!("replaying {}", args.recording.display()))?;
    let products = observer
        .finish()
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("replaying {}", args.recording.display()))?;
    pb.finish_and_clear();
    let mut notes = setup.notes.clone();
    if let (Some(path), Some(d)) = (&args.initial_state, stats.max_command_diff_sim_rad) {
        // From the truth's own instrument and snapshot the commands agree to 1e-9 rad
        // (tested): more means another recording's truth (another seed, preset or duration).
        if setup.exact && d > 1e-6 {
            notes.push(format!(
                "the commands differ from the recorded ones by up to {d:.2e} rad although the \
                 core started from the snapshot of {}: is it this recording's truth?",
                path.display()
            ));
        }
    }
    let summary = products.finish(
        &stats,
        super::replay_products::SummaryInputs {
            exposure: args.exposure,
            pd_model_source: &setup.pd_model_source,
            notes: &notes,
            controller: args.controller,
            seed: args.seed,
            plots: !args.no_plots,
            checksums,
        },
    )?;
    staging.commit()?;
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
