//! `gravity-ft simulate`: realistic exposures with known truth (DESIGN.md §6). The physics is in
//! `gravity_ft::sim`; this module maps flags to a [`SimConfig`], streams frames to the FITS or MCAP
//! writer with a progress bar, and writes the truth next to the recording.

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use gravity_ft::instrument::Polarization;
use gravity_ft::io::fits::{write_tables, FitsWriter, PixelType};
use gravity_ft::io::mcap::NightLogWriter;
use gravity_ft::io::{is_mcap, FrameBlock, IoError, UtcTime};
use gravity_ft::sim::scenario::{
    exposure_header, exposure_layout, run_at, simulated_instrument, FrameSink, Scenario, SimConfig,
    Truth, PRESETS,
};
use gravity_ft::sim::truth::truth_tables;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Simulate an exposure (FITS, ESO layout) or a night log (MCAP) through the real-time core in closed \
loop, with the truth (atmosphere, OPD, V2PM, piezo taps, the core's state at the first recorded \
frame) in a separate FILE.truth.fits.

Scenarios: observation (closed loop), dark, flat --beam N, p2vm --pair ij (two-beam piezo scan), \
wave (four beams, piezos scanning), piezotf (top-hat injections on each piezo in turn, open loop), \
vltitf (the same on the delay lines), sky (shutters open, no target flux), night (an MCAP \
night log: dark, four flats, six P2VM scans, a WAVE, a PIEZOTF, a SKY and the observations of \
--observations), archive (-o DIR: --nights nights of calibrations and observations drawn from \
documented distributions, MCAP night logs or --format fits folders, DIR/archive.json describing \
them; --faults adds a truncated file, a corrupt file and a night without calibrations).

Every exposure has its own start (--start for a single exposure, default \
2026-12-14T00:00:00): ESO PCR ACQ START/END, DATE-OBS, MJD-OBS, ESO TPL START follow it.

Presets (observation): at-good, ut-vibrations, faint, telescope-loss, binary, bad-seeing; their \
parameters and sources are in docs/simulator.md. Every parameter can be overridden with \
--config FILE.toml (the SimConfig fields, e.g. `tau0_ms` under [turbulence]) or the flags below.

Examples:
    gravity-ft simulate observation --preset at-good --duration 5 -o obs.fits
    gravity-ft simulate p2vm --pair 13 --duration 4 -o p2vm13.fits
    gravity-ft simulate night --duration 3 --observations at-good,ut-vibrations -o night.mcap
    gravity-ft simulate archive --nights 2 --seed 7 -o archive/
    gravity-ft simulate archive --format fits --faults -o archive-fits/";

/// What to simulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScenarioArg {
    /// Closed-loop observation
    Observation,
    /// Detector dark, shutters closed
    Dark,
    /// One-beam flat (--beam)
    Flat,
    /// Two-beam P2VM scan (--pair)
    P2vm,
    /// Piezo top-hat injections, open loop
    Piezotf,
    /// Delay-line top-hat injections, open loop
    Vltitf,
    /// Sky background: shutters open, no target flux
    Sky,
    /// Four beams on the internal source with the piezos scanning
    Wave,
    /// A night log (MCAP) mixing calibrations and observations
    Night,
    /// Several nights of calibrations and observations in a folder (-o DIR)
    Archive,
}

/// Container of an archive's nights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ArchiveFormat {
    /// One MCAP night log per night, DIR/<night>.mcap
    Mcap,
    /// One folder of FITS exposures per night, DIR/<night>/GRAVI.<start>.fits
    Fits,
}

/// Flags of `gravity-ft simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scenario
    #[arg(value_enum)]
    pub scenario: ScenarioArg,
    /// Output file: .fits (one exposure) or .mcap (night log); a folder for archive
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Acquisition start of a single exposure (UTC, YYYY-MM-DDThh:mm:ss[.f])
    #[arg(long, value_name = "ISO", value_parser = parse_start)]
    pub start: Option<UtcTime>,
    /// night: presets of the observations, comma-separated (default: two of --preset)
    #[arg(long, value_name = "P1,P2,…", value_delimiter = ',')]
    pub observations: Vec<String>,
    /// night: duration of the PIEZOTF (s); 40 s gives what docs/calibration.md states
    #[arg(long, value_name = "SECONDS", default_value_t = 40.0)]
    pub piezotf_duration: f64,
    /// archive: number of nights
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub nights: usize,
    /// archive: observations per night
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub observations_per_night: usize,
    /// archive: MCAP night logs or folders of FITS exposures
    #[arg(long, value_enum, default_value = "mcap")]
    pub format: ArchiveFormat,
    /// archive: add a truncated file, a corrupt file and a night without calibrations
    #[arg(long)]
    pub faults: bool,
    /// Preset of physical parameters (observation scenario)
    #[arg(long, value_name = "NAME", default_value = "at-good")]
    pub preset: String,
    /// Simulation parameters (TOML, the fields of SimConfig) applied over the preset
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Recorded duration (s)
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Frame rate (Hz): 909, 303 or 97 at the telescope
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Seed of the noise and turbulence
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seed of the instrument (V2PM errors, dark pattern)
    #[arg(long, default_value_t = 1)]
    pub instrument_seed: u64,
    /// Beam (1..4) of a flat
    #[arg(long, value_name = "N")]
    pub beam: Option<usize>,
    /// Pair of a P2VM scan, e.g. 13
    #[arg(long, value_name = "IJ")]
    pub pair: Option<String>,
    /// Coherence time τ0 (ms)
    #[arg(long, value_name = "MS")]
    pub tau0_ms: Option<f64>,
    /// Detected photons per telescope per DIT (sets the S/N)
    #[arg(long, value_name = "N")]
    pub photons: Option<f64>,
    /// K magnitude instead of --photons (1 % throughput, see `sensitivity`)
    #[arg(long, value_name = "MAG", allow_negative_numbers = true)]
    pub kmag: Option<f64>,
    /// Split polarization (48 detector regions)
    #[arg(long)]
    pub split: bool,
    /// Pixels per output (1 or 2)
    #[arg(long, value_name = "N")]
    pub nx: Option<usize>,
    /// Spectral channels
    #[arg(long, value_name = "N")]
    pub nwave: Option<usize>,
    /// Store pixels as 16-bit integers (default float32)
    #[arg(long)]
    pub integer_pixels: bool,
    /// Truth file (default: OUTPUT with .truth.fits)
    #[arg(long, value_name = "FILE")]
    pub truth: Option<PathBuf>,
    /// Overwrite existing products
    #[arg(long)]
    pub force: bool,
    /// No progress bar
    #[arg(long, short)]
    pub quiet: bool,
}

#[derive(Debug, Serialize)]
struct ExposureSummary {
    scenario: String,
    dpr_type: String,
    frames: usize,
    duration_s: f64,
    rate_hz: f64,
    tracking_fraction: f64,
}

#[derive(Debug, Serialize)]
struct Summary {
    command: &'static str,
    output: PathBuf,
    truth: PathBuf,
    seed: u64,
    instrument_seed: u64,
    exposures: Vec<ExposureSummary>,
}

/// The truth file next to `output`: `obs.fits` → `obs.truth.fits`, `night.mcap` →
/// `night.truth.fits`.
pub fn default_truth_path(output: &Path) -> PathBuf {
    let stem = output
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    output.with_file_name(format!("{stem}.truth.fits"))
}

fn parse_start(s: &str) -> Result<UtcTime, String> {
    UtcTime::parse_iso(s).ok_or_else(|| format!("{s:?}: not a UTC time YYYY-MM-DDThh:mm:ss[.f]"))
}

fn build_config(args: &SimulateArgs) -> Result<SimConfig> {
    build_config_for(args, &args.preset)
}

fn build_config_for(args: &SimulateArgs, preset: &str) -> Result<SimConfig> {
    let mut cfg = SimConfig::preset(preset).with_context(|| {
        format!(
            "unknown preset {preset:?}; presets are {}",
            PRESETS.join(", ")
        )
    })?;
    if let Some(path) = &args.config {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        // Overrides apply over the preset: merge the TOML tables.
        let mut base: toml::Table = toml::from_str(&toml::to_string(&cfg)?)?;
        let over: toml::Table = toml::from_str(&text)
            .with_context(|| format!("{}: not a TOML document", path.display()))?;
        merge(&mut base, over);
        cfg = toml::Value::Table(base)
            .try_into()
            .with_context(|| format!("{}: invalid simulation parameters", path.display()))?;
    }
    if let Some(d) = args.duration {
        cfg.duration_s = d;
    }
    if let Some(r) = args.rate {
        cfg.rate_hz = r;
        cfg.core.rate_hz = r;
    }
    if let Some(t) = args.tau0_ms {
        cfg.turbulence.tau0_ms = t;
    }
    if let Some(p) = args.photons {
        cfg.photons_per_dit = p;
    }
    if args.kmag.is_some() {
        cfg.kmag = args.kmag;
    }
    if args.split {
        cfg.detector.polarization = Polarization::Split;
    }
    if let Some(nx) = args.nx {
        cfg.detector.nx = nx;
    }
    if let Some(n) = args.nwave {
        cfg.detector.nwave = n;
    }
    if args.integer_pixels {
        cfg.detector.integer_pixels = true;
    }
    Ok(cfg)
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn parse_pair(s: &str) -> Result<(usize, usize)> {
    let d: Vec<usize> = s
        .chars()
        .filter_map(|c| c.to_digit(10).map(|d| d as usize))
        .collect();
    match d.as_slice() {
        [i, j] if (1..=4).contains(i) && (1..=4).contains(j) && i != j => {
            Ok(((*i).min(*j), (*i).max(*j)))
        }
        _ => bail!("--pair {s:?}: two different beams 1..4, e.g. 13"),
    }
}

fn scenario(args: &SimulateArgs) -> Result<Scenario> {
    Ok(match args.scenario {
        ScenarioArg::Observation => Scenario::Observation,
        ScenarioArg::Dark => Scenario::Dark,
        ScenarioArg::Flat => {
            let b = args.beam.context("flat needs --beam N (1..4)")?;
            if !(1..=4).contains(&b) {
                bail!("--beam {b}: beams are 1..4");
            }
            Scenario::Flat(b)
        }
        ScenarioArg::P2vm => {
            let (i, j) = parse_pair(
                args.pair
                    .as_deref()
                    .context("p2vm needs --pair ij, e.g. 13")?,
            )?;
            Scenario::P2vm(i, j)
        }
        ScenarioArg::Piezotf => Scenario::Piezotf,
        ScenarioArg::Vltitf => Scenario::Vltitf,
        ScenarioArg::Wave => Scenario::Wave,
        ScenarioArg::Sky => Scenario::Sky,
        ScenarioArg::Night => bail!("night is written as a whole night log"),
        ScenarioArg::Archive => bail!("archive is written as a whole folder"),
    })
}

fn progress_bar(quiet: bool, label: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(1);
    pb.set_style(
        ProgressStyle::with_template("{msg:>24} [{bar:40}] {pos}/{len} DIT ({per_sec}, {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(label.to_string());
    pb
}

struct FitsSink<'a>(&'a mut FitsWriter);

impl FrameSink for FitsSink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

struct McapSink<'a>(&'a mut NightLogWriter);

impl FrameSink for McapSink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

pub(crate) fn tracking_fraction(opdc: &gravity_ft::io::Opdc) -> f64 {
    match &opdc.state {
        Some(s) if !s.is_empty() => s.iter().filter(|&&x| x == 2).count() as f64 / s.len() as f64,
        _ => 0.0,
    }
}

/// One exposure of a night log: simulate it into `writer`, starting at `start`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn night_exposure(
    writer: &mut NightLogWriter,
    sc: Scenario,
    cfg: &SimConfig,
    seed: u64,
    instrument_seed: u64,
    start: UtcTime,
    quiet: bool,
    label: &str,
) -> Result<(gravity_ft::io::Opdc, Truth)> {
    let n = (cfg.duration_s * cfg.rate_hz).round() as usize;
    let header = exposure_header(sc, cfg, n, start);
    let layout = exposure_layout(&simulated_instrument(cfg, instrument_seed));
    let start_ns = u64::try_from(start.ns()).context("exposure start before 1970")?;
    writer.begin_exposure(&header, &layout, start_ns)?;
    let pb = progress_bar(quiet, label);
    let (_h, _l, opdc, truth) = run_at(
        sc,
        cfg,
        seed,
        instrument_seed,
        start,
        &mut McapSink(writer),
        &mut |d, t| {
            pb.set_length(t as u64);
            pb.set_position(d as u64);
        },
    )?;
    pb.finish_and_clear();
    writer.write_opdc(&opdc)?;
    writer.end_exposure()?;
    Ok((opdc, truth))
}

/// One FITS exposure and its truth file.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fits_exposure(
    path: &Path,
    truth_path: &Path,
    sc: Scenario,
    cfg: &SimConfig,
    seed: u64,
    instrument_seed: u64,
    start: UtcTime,
    force: bool,
    quiet: bool,
) -> Result<gravity_ft::io::Opdc> {
    let layout = exposure_layout(&simulated_instrument(cfg, instrument_seed));
    let n = (cfg.duration_s * cfg.rate_hz).round() as usize;
    let header = exposure_header(sc, cfg, n, start);
    let pb = progress_bar(quiet, sc.dpr_type().as_str());
    let pixels = if cfg.detector.integer_pixels {
        PixelType::I16
    } else {
        PixelType::F32
    };
    let mut writer = FitsWriter::create(path, &header, &layout, pixels, force)?;
    let (_h, _l, opdc, truth) = run_at(
        sc,
        cfg,
        seed,
        instrument_seed,
        start,
        &mut FitsSink(&mut writer),
        &mut |d, t| {
            pb.set_length(t as u64);
            pb.set_position(d as u64);
        },
    )?;
    writer.finish(Some(&opdc), &[])?;
    pb.finish_and_clear();
    write_tables(truth_path, &header, &truth_tables(&truth), force)?;
    Ok(opdc)
}

pub(crate) fn write_night_truth(path: &Path, truths: &[Truth], force: bool) -> Result<()> {
    let mut tables = vec![];
    for (k, t) in truths.iter().enumerate() {
        for mut table in truth_tables(t) {
            table.extname = format!("{}_{}", table.extname, k);
            tables.push(table);
        }
    }
    write_tables(path, &Default::default(), &tables, force)?;
    Ok(())
}

/// Run `gravity-ft simulate`.
pub fn run_cmd(args: &SimulateArgs, global: &Global) -> Result<()> {
    if args.scenario == ScenarioArg::Archive {
        return super::simulate_archive::run(args, global);
    }
    let cfg = build_config(args)?;
    let truth_path = args
        .truth
        .clone()
        .unwrap_or_else(|| default_truth_path(&args.output));
    if !args.force {
        for p in [&args.output, &truth_path] {
            if p.exists() {
                bail!("{} exists; use --force to overwrite", p.display());
            }
        }
    }
    let mcap = is_mcap(&args.output);
    let mut exposures = vec![];
    if args.scenario == ScenarioArg::Night {
        if !mcap {
            bail!("the night scenario writes an MCAP night log: give -o NIGHT.mcap");
        }
        let presets: Vec<String> = if args.observations.is_empty() {
            vec![args.preset.clone(), args.preset.clone()]
        } else {
            args.observations.clone()
        };
        let mut observation_cfgs = vec![];
        for p in &presets {
            observation_cfgs.push(build_config_for(args, p.trim())?);
        }
        if !(args.piezotf_duration.is_finite() && args.piezotf_duration > 0.0) {
            bail!("--piezotf-duration {}: must be > 0", args.piezotf_duration);
        }
        let mut writer = NightLogWriter::create(&args.output, args.force)?;
        let mut plan: Vec<(Scenario, SimConfig)> = vec![];
        let with = |d: f64| {
            let mut c = cfg.clone();
            c.duration_s = d;
            c
        };
        plan.push((Scenario::Dark, with(2.0)));
        plan.extend((1..=4).map(|b| (Scenario::Flat(b), with(2.0))));
        for (i, j) in gravity_ft::geometry::BASELINES {
            plan.push((Scenario::P2vm(i + 1, j + 1), with(4.0)));
        }
        plan.push((Scenario::Wave, with(4.0)));
        plan.push((Scenario::Piezotf, with(args.piezotf_duration)));
        // The sky next to the observations: the first observation's target and conditions.
        plan.push((Scenario::Sky, observation_cfgs[0].clone()));
        plan.extend(
            observation_cfgs
                .into_iter()
                .map(|c| (Scenario::Observation, c)),
        );
        let mut truths: Vec<Truth> = vec![];
        let mut start = args.start.unwrap_or(UtcTime::DEFAULT_START);
        for (k, (sc, c)) in plan.into_iter().enumerate() {
            let seed = args.seed.wrapping_add(k as u64);
            let (opdc, truth) = night_exposure(
                &mut writer,
                sc,
                &c,
                seed,
                args.instrument_seed,
                start,
                args.quiet,
                &format!("{} {}", sc.dpr_type(), k + 1),
            )?;
            exposures.push(ExposureSummary {
                scenario: format!("{sc:?}"),
                dpr_type: sc.dpr_type().to_string(),
                frames: opdc.len(),
                duration_s: c.duration_s,
                rate_hz: c.rate_hz,
                tracking_fraction: tracking_fraction(&opdc),
            });
            let warmup = if sc == Scenario::Observation {
                c.warmup_s
            } else {
                0.0
            };
            start = start.plus_seconds(c.duration_s + warmup + 10.0).round_ms();
            truths.push(truth);
        }
        writer.finish()?;
        write_night_truth(&truth_path, &truths, args.force)?;
    } else {
        let sc = scenario(args)?;
        let start = args.start.unwrap_or(UtcTime::DEFAULT_START);
        let opdc = if mcap {
            let mut writer = NightLogWriter::create(&args.output, args.force)?;
            let (opdc, truth) = night_exposure(
                &mut writer,
                sc,
                &cfg,
                args.seed,
                args.instrument_seed,
                start,
                args.quiet,
                sc.dpr_type().as_str(),
            )?;
            writer.finish()?;
            let n = (cfg.duration_s * cfg.rate_hz).round() as usize;
            let header = exposure_header(sc, &cfg, n, start);
            write_tables(&truth_path, &header, &truth_tables(&truth), args.force)?;
            opdc
        } else {
            fits_exposure(
                &args.output,
                &truth_path,
                sc,
                &cfg,
                args.seed,
                args.instrument_seed,
                start,
                args.force,
                args.quiet,
            )?
        };
        exposures.push(ExposureSummary {
            scenario: format!("{sc:?}"),
            dpr_type: sc.dpr_type().to_string(),
            frames: opdc.len(),
            duration_s: cfg.duration_s,
            rate_hz: cfg.rate_hz,
            tracking_fraction: tracking_fraction(&opdc),
        });
    }
    let summary = Summary {
        command: "simulate",
        output: args.output.clone(),
        truth: truth_path.clone(),
        seed: args.seed,
        instrument_seed: args.instrument_seed,
        exposures,
    };
    let mut text = format!(
        "gravity-ft simulate: wrote {} (truth {})\n",
        args.output.display(),
        truth_path.display()
    );
    for e in &summary.exposures {
        text.push_str(&format!(
            "  {:8} {:>7} frames, {:.1} s at {:.0} Hz, tracking {:.0} %\n",
            e.dpr_type,
            e.frames,
            e.duration_s,
            e.rate_hz,
            100.0 * e.tracking_fraction
        ));
    }
    output::human(&text);
    if global.json {
        output::json(&summary)?;
    }
    Ok(())
}
