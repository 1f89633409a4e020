//! One replay, as `gravity-ft replay` makes it (DESIGN.md §1 item 4, §5, §7): the calibrations
//! loaded and the core's configuration built ([`setup`]), the frames through the core
//! (`crate::replay`), the products written into a staging directory renamed into OUTDIR at the
//! end ([`run`]). Here rather than in the CLI so that a batch runs many replays in one process,
//! in parallel, and writes exactly what the command writes; the CLI only parses flags, shows
//! progress and prints the [`Summary`].

use super::error::{bail, Context, Result};
use super::identity::TableIdentity;
pub use super::observer::Tables;
use super::observer::{ProductOptions, Products, RerunController, SummaryInputs};
use super::provenance::{command_line_text, copy_eso_keywords, utc_now_iso, Provenance};
use super::staging::Staging;
use super::summary::{checksums, ChecksumAlgorithm, Summary};
use crate::calib::load_dark;
use crate::calib::product::load_p2vm;
use crate::config::CoreConfig;
use crate::geometry::N_BASE;
use crate::ident::atmosphere_fit::load_ar;
use crate::ident::piezo_fit::load_piezo;
use crate::instrument::Instrument;
use crate::io::columnar::TableFormat;
use crate::io::{open_recording, DprType, ExposureSource, Recording};
use crate::replay::{self, DitRecord, ReplayObserver, ReplaySetup};
use crate::rt::CoreState;
use crate::sim::truth;
use std::path::{Path, PathBuf};

/// Everything one replay needs: the inputs and the options of `gravity-ft replay`, by the
/// names of its flags.
#[derive(Debug, Clone)]
pub struct ReplayJob {
    /// The recording (.fits, or .mcap with `exposure`).
    pub recording: PathBuf,
    /// Exposure of a night log (0-based).
    pub exposure: Option<usize>,
    /// P2VM product (or a simulator truth file: the simulator's own instrument).
    pub p2vm: PathBuf,
    /// Piezo model (identify-piezo product).
    pub piezo: PathBuf,
    /// AR(30) model and Kalman gains (fit-atmosphere product); `None`: a random walk.
    pub ar: Option<PathBuf>,
    /// Dark instead of the P2VM's.
    pub dark: Option<PathBuf>,
    /// Simulator truth file whose core snapshot (and configuration) the core starts from.
    pub initial_state: Option<PathBuf>,
    /// Core configuration (TOML file) over the defaults.
    pub config: Option<PathBuf>,
    /// Detector gain (ADU/e⁻) instead of ESO INS DET3 GAIN.
    pub gain: Option<f64>,
    /// Output directory.
    pub output: PathBuf,
    /// Replace an existing OUTDIR (only an earlier replay's).
    pub force: bool,
    /// Welch segment length (at least [`MIN_PSD_SEGMENT`](super::observer::MIN_PSD_SEGMENT)).
    pub nperseg: usize,
    /// Re-run the loop on the POL with this phase-delay controller.
    pub controller: Option<RerunController>,
    /// Seed of the re-run's noise.
    pub seed: u64,
    /// Table format of telemetry, pol, psd (residuals are written in both).
    pub format: TableFormat,
    /// Draw the plots.
    pub plots: bool,
    /// Checksum of the input files written into summary.json.
    pub checksum: ChecksumAlgorithm,
    /// The command line that asked for the replay (`std::env::args()`, or a batch's with its
    /// unit), recorded in `vis.oifits` and `summary.json`.
    pub command_line: Vec<String>,
    /// A P2VM older than this (days, before the recording) gets a note in the summary.
    pub p2vm_max_age_days: f64,
    /// With [`Tables::Minimal`] no per-DIT telemetry table (most of a replay's bytes).
    pub tables: Tables,
}

/// The default of [`ReplayJob::p2vm_max_age_days`]: a P2VM is taken in the afternoon of its
/// night; three days allow a calibration set of the night before to be used over a weekend.
pub const DEFAULT_P2VM_MAX_AGE_DAYS: f64 = 3.0;

impl ReplayJob {
    /// A job with the CLI's defaults for everything but the inputs and OUTDIR.
    pub fn new(recording: PathBuf, p2vm: PathBuf, piezo: PathBuf, output: PathBuf) -> ReplayJob {
        ReplayJob {
            recording,
            exposure: None,
            p2vm,
            piezo,
            ar: None,
            dark: None,
            initial_state: None,
            config: None,
            gain: None,
            output,
            force: false,
            nperseg: 4096,
            controller: None,
            seed: 1,
            format: TableFormat::Parquet,
            plots: true,
            checksum: ChecksumAlgorithm::Blake3,
            command_line: vec![],
            p2vm_max_age_days: DEFAULT_P2VM_MAX_AGE_DAYS,
            tables: Tables::Full,
        }
    }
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
    /// A P2VM product older than this (days) relative to the recording gets a note.
    pub p2vm_max_age_days: f64,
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
    let is_truth =
        p2vm_exposure.is_some() || crate::io::fits::read_table(args.p2vm, "TRUTH_V2PM").is_ok();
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
        // What the reader noticed (an unknown phase convention) goes to the summary.
        notes.extend(product.notes.iter().cloned());
        notes.extend(p2vm_age_note(args.p2vm, &header, args.p2vm_max_age_days)?);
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

/// The MJD of an exposure from its header: `MJD-OBS`, else `DATE-OBS`.
fn exposure_mjd(header: &crate::io::Header) -> Option<f64> {
    header
        .float("MJD-OBS")
        .filter(|m| m.is_finite() && *m > 0.0)
        .or_else(|| {
            header
                .string("DATE-OBS")
                .and_then(|d| crate::io::UtcTime::parse_iso(d.trim()))
                .map(|t| t.mjd())
        })
}

/// A note when the P2VM was taken more than `max_age_days` before the recording: the
/// instrument drifts (the phases of the outputs with temperature, the transmissions with the
/// alignment), and an old P2VM is the first suspect of a poor replay. The P2VM's date is its
/// `MJD-OBS`/`DATE-OBS` (a product of `calibrate` carries its reference scan's, an ESO P2VM its
/// raw's); without a date on either side nothing is said.
fn p2vm_age_note(
    p2vm: &Path,
    recording: &crate::io::Header,
    max_age_days: f64,
) -> Result<Option<String>> {
    let header = crate::io::fits::read_primary_header(p2vm)
        .with_context(|| format!("reading the P2VM {}", p2vm.display()))?;
    let (Some(taken), Some(observed)) = (exposure_mjd(&header), exposure_mjd(recording)) else {
        return Ok(None);
    };
    let age = observed - taken;
    Ok((age > max_age_days).then(|| {
        format!(
            "the P2VM {} was taken {age:.1} days before the recording (more than {max_age_days} \
             days, --p2vm-max-age-days): the instrument may have changed since",
            p2vm.display()
        )
    }))
}

/// The frame rate from the median `TIME` step of the first 1024 frames; None for a single
/// frame.
fn recording_rate_hz(rec: &mut dyn Recording) -> Result<Option<f64>> {
    let mut block = crate::io::FrameBlock::default();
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
fn stations(header: &crate::io::Header) -> Option<[String; 4]> {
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
fn check_piezo_stations(piezo: &Path, recording: &crate::io::Header, source: &str) -> Result<()> {
    let header = crate::io::fits::read_primary_header(piezo)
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
    let header = crate::io::fits::read_primary_header(piezo)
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

/// `ESO PRO CATG` of `vis.oifits`. Not ESO's `VIS_SINGLE_SCIENCE`: those are the science
/// combiner's visibilities calibrated by the pipeline, these the fringe tracker's own, raw and
/// debiased, from a replay.
pub const VIS_CATG: &str = "GRAVITY_FT_VIS";

/// The provenance of `vis.oifits`: the recording (`RAW1`) and the calibrations (`CALn`: P2VM, piezo, AR model, dark, initial state, configuration).
fn vis_provenance(job: &ReplayJob, recording: &crate::io::Header) -> Provenance {
    use super::provenance::{raw_catg, CONFIG_CATG, DARK_CATG, TRUTH_CATG};
    let controller = match job.controller {
        None => "none",
        Some(RerunController::Default) => "default",
        Some(RerunController::RecordedModel) => "recorded-model",
        Some(RerunController::TimeVaryingKalman) => "time-varying-kalman",
    };
    let mut p = Provenance::new("replay", &job.command_line)
        .with_raw(&job.recording, job.exposure, &raw_catg(recording))
        .with_param("gain", super::provenance::gain_param(job.gain))
        .with_param("nperseg", job.nperseg)
        .with_param("controller", controller)
        .with_param("seed", job.seed)
        .with_param("tables", job.tables.name())
        .with_param("format", job.format.extension())
        .with_param("p2vm-max-age-days", job.p2vm_max_age_days);
    for (path, catg) in [
        (Some(&job.p2vm), "P2VM"),
        (Some(&job.piezo), "PIEZO_FIT"),
        (job.ar.as_ref(), "AR_FIT"),
        (job.dark.as_ref(), DARK_CATG),
        (job.initial_state.as_ref(), TRUTH_CATG),
        (job.config.as_ref(), CONFIG_CATG),
    ] {
        if let Some(path) = path {
            p = p.with_cal(path, catg);
        }
    }
    p
}

/// Replay `job.recording` into `job.output`: what `gravity-ft replay` does, without printing.
/// `progress(done, total)` is called with the DITs replayed so far, and with `(total, total)`
/// once the core has stepped through the exposure (the products are written after that).
/// Several jobs may run at once in one process into different OUTDIRs: each writes into its own
/// staging directory, registered for [`remove_all_live`](super::staging::remove_all_live).
pub fn run(job: &ReplayJob, progress: &mut dyn FnMut(usize, usize)) -> Result<Summary> {
    let started = utc_now_iso();
    if job.p2vm_max_age_days.is_nan() || job.p2vm_max_age_days < 0.0 {
        bail!(
            "--p2vm-max-age-days {} must be a number of days ≥ 0",
            job.p2vm_max_age_days
        );
    }
    let mut rec = open_recording(&job.recording, job.exposure)
        .with_context(|| format!("opening {}", job.recording.display()))?;
    let mut files = vec![
        ("recording", job.recording.clone()),
        ("p2vm", job.p2vm.clone()),
        ("piezo", job.piezo.clone()),
    ];
    for (role, p) in [
        ("ar", &job.ar),
        ("dark", &job.dark),
        ("initial_state", &job.initial_state),
    ] {
        if let Some(p) = p {
            files.push((role, p.clone()));
        }
    }
    // Every input, checksummed or not, must survive --force.
    let inputs: Vec<&Path> = files
        .iter()
        .map(|(_, p)| p.as_path())
        .chain(job.config.as_deref())
        .collect();
    let staging = Staging::new(&job.output, job.force, &inputs)?;
    let setup = setup(
        &CoreInputs {
            p2vm: &job.p2vm,
            piezo: &job.piezo,
            ar: job.ar.as_deref(),
            dark: job.dark.as_deref(),
            initial_state: job.initial_state.as_deref(),
            config: job.config.as_deref(),
            gain: job.gain,
            // A night log of one exposure opens without --exposure: that is exposure 0.
            exposure: job
                .exposure
                .or_else(|| crate::io::is_mcap(&job.recording).then_some(0)),
            p2vm_max_age_days: job.p2vm_max_age_days,
        },
        rec.as_mut(),
    )?;
    let mut vis_keywords = crate::io::Header::default();
    copy_eso_keywords(rec.header(), &mut vis_keywords);
    let n = rec.n_frames();
    let products = Products::new(ProductOptions {
        dir: staging.dir().to_path_buf(),
        format: job.format,
        nperseg: job.nperseg,
        n_frames: n,
        config: setup.config.clone(),
        instrument: setup.instrument.clone(),
        header: rec.header().clone(),
        layout: rec.layout().clone(),
        keep_for_rerun: job.controller.is_some(),
        vis_keywords,
        // Applied when the OIFITS is written, with the checksums taken during the replay.
        vis_provenance: vis_provenance(job, rec.header()),
        tables: job.tables,
        identity: TableIdentity::of_recording(
            rec.as_ref(),
            &ExposureSource {
                path: job.recording.clone(),
                // A night log of one exposure opens without --exposure: exposure 0, as the
                // batch names it.
                exposure: job
                    .exposure
                    .or_else(|| crate::io::is_mcap(&job.recording).then_some(0)),
            },
            &setup.config,
        ),
    })?;
    let algorithm = job.checksum;
    let checksums = std::thread::spawn(move || checksums(files, algorithm));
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
        progress,
    )
    .with_context(|| format!("replaying {}", job.recording.display()))?;
    let products = observer
        .finish()
        .with_context(|| format!("replaying {}", job.recording.display()))?;
    progress(n, n);
    let mut notes = setup.notes.clone();
    if let (Some(path), Some(d)) = (&job.initial_state, stats.max_command_diff_sim_rad) {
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
        SummaryInputs {
            exposure: job.exposure,
            pd_model_source: &setup.pd_model_source,
            notes: &notes,
            controller: job.controller,
            seed: job.seed,
            plots: job.plots,
            checksums,
            command_line: command_line_text(&job.command_line),
            started,
            host: gethostname::gethostname().to_string_lossy().into_owned(),
        },
    )?;
    staging.commit()?;
    Ok(summary)
}
