//! `gravity-ft simulate`: realistic exposures with known truth (DESIGN.md §6). The physics is in
//! `gravity_ft::sim`; this module maps flags to a [`SimConfig`], streams frames to the FITS or MCAP
//! writer with a progress bar, and writes the truth next to the recording.

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use gravity_ft::instrument::Polarization;
use gravity_ft::io::fits::{write_tables, FitsWriter, PixelType};
use gravity_ft::io::mcap::NightLogWriter;
use gravity_ft::io::{is_mcap, FrameBlock, IoError};
use gravity_ft::sim::scenario::{run, FrameSink, Scenario, SimConfig, Truth, PRESETS};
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
vltitf (the same on the delay lines), night (an MCAP night log: dark, four \
flats, six P2VM scans, a WAVE, a PIEZOTF and two observations).

Presets (observation): at-good, ut-vibrations, faint, telescope-loss, binary, bad-seeing; their \
parameters and sources are in docs/simulator.md. Every parameter can be overridden with \
--config FILE.toml (the SimConfig fields, e.g. `tau0_ms` under [turbulence]) or the flags below.

Examples:
    gravity-ft simulate observation --preset at-good --duration 5 -o obs.fits
    gravity-ft simulate p2vm --pair 13 --duration 4 -o p2vm13.fits
    gravity-ft simulate night --duration 3 -o night.mcap";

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
    /// Four beams on the internal source with the piezos scanning
    Wave,
    /// A night log (MCAP) mixing calibrations and observations
    Night,
}

/// Flags of `gravity-ft simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scenario
    #[arg(value_enum)]
    pub scenario: ScenarioArg,
    /// Output file: .fits (one exposure) or .mcap (night log)
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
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

fn build_config(args: &SimulateArgs) -> Result<SimConfig> {
    let mut cfg = SimConfig::preset(&args.preset).with_context(|| {
        format!(
            "unknown preset {:?}; presets are {}",
            args.preset,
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
        ScenarioArg::Night => bail!("night is written as a whole night log"),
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

fn tracking_fraction(opdc: &gravity_ft::io::Opdc) -> f64 {
    match &opdc.state {
        Some(s) if !s.is_empty() => s.iter().filter(|&&x| x == 2).count() as f64 / s.len() as f64,
        _ => 0.0,
    }
}

/// Run `gravity-ft simulate`.
pub fn run_cmd(args: &SimulateArgs, global: &Global) -> Result<()> {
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
        let mut writer = NightLogWriter::create(&args.output, args.force)?;
        let mut plan: Vec<(Scenario, f64)> = vec![(Scenario::Dark, 2.0)];
        plan.extend((1..=4).map(|b| (Scenario::Flat(b), 2.0)));
        for (i, j) in gravity_ft::geometry::BASELINES {
            plan.push((Scenario::P2vm(i + 1, j + 1), 4.0));
        }
        plan.push((Scenario::Wave, 4.0));
        plan.push((Scenario::Piezotf, 4.0));
        plan.push((Scenario::Observation, cfg.duration_s));
        plan.push((Scenario::Observation, cfg.duration_s));
        let mut truths: Vec<Truth> = vec![];
        let mut start_ns: u64 = 1_797_206_400_000_000_000; // 2026-12-14T00:00:00 UTC
        for (k, (sc, dur)) in plan.into_iter().enumerate() {
            let mut c = cfg.clone();
            c.duration_s = dur;
            let seed = args.seed.wrapping_add(k as u64);
            let pb = progress_bar(args.quiet, &format!("{} {}", sc.dpr_type(), k + 1));
            let header = gravity_ft::sim::scenario::exposure_header(sc, &c, 0);
            let inst = gravity_ft::sim::scenario::simulated_instrument(&c, args.instrument_seed);
            let layout = gravity_ft::sim::scenario::exposure_layout(&inst);
            writer.begin_exposure(&header, &layout, start_ns)?;
            let (_h, _l, opdc, truth) = run(
                sc,
                &c,
                seed,
                args.instrument_seed,
                &mut McapSink(&mut writer),
                &mut |d, t| {
                    pb.set_length(t as u64);
                    pb.set_position(d as u64);
                },
            )?;
            pb.finish_and_clear();
            writer.write_opdc(&opdc)?;
            writer.end_exposure()?;
            exposures.push(ExposureSummary {
                scenario: format!("{sc:?}"),
                dpr_type: sc.dpr_type().to_string(),
                frames: opdc.len(),
                duration_s: dur,
                rate_hz: c.rate_hz,
                tracking_fraction: tracking_fraction(&opdc),
            });
            start_ns += ((dur + c.warmup_s + 10.0) * 1e9) as u64;
            truths.push(truth);
        }
        writer.finish()?;
        let mut tables = vec![];
        for (k, t) in truths.iter().enumerate() {
            for mut table in truth_tables(t) {
                table.extname = format!("{}_{}", table.extname, k);
                tables.push(table);
            }
        }
        write_tables(&truth_path, &Default::default(), &tables, args.force)?;
    } else {
        let sc = scenario(args)?;
        let inst = gravity_ft::sim::scenario::simulated_instrument(&cfg, args.instrument_seed);
        let layout = gravity_ft::sim::scenario::exposure_layout(&inst);
        let n = (cfg.duration_s * cfg.rate_hz).round() as usize;
        let header = gravity_ft::sim::scenario::exposure_header(sc, &cfg, n);
        let pb = progress_bar(args.quiet, sc.dpr_type().as_str());
        let mut progress = |d: usize, t: usize| {
            pb.set_length(t as u64);
            pb.set_position(d as u64);
        };
        let (opdc, truth) = if mcap {
            let mut writer = NightLogWriter::create(&args.output, args.force)?;
            writer.begin_exposure(&header, &layout, 1_797_206_400_000_000_000)?;
            let (_h, _l, opdc, truth) = run(
                sc,
                &cfg,
                args.seed,
                args.instrument_seed,
                &mut McapSink(&mut writer),
                &mut progress,
            )?;
            writer.write_opdc(&opdc)?;
            writer.end_exposure()?;
            writer.finish()?;
            (opdc, truth)
        } else {
            let pixels = if cfg.detector.integer_pixels {
                PixelType::I16
            } else {
                PixelType::F32
            };
            let mut writer =
                FitsWriter::create(&args.output, &header, &layout, pixels, args.force)?;
            let (_h, _l, opdc, truth) = run(
                sc,
                &cfg,
                args.seed,
                args.instrument_seed,
                &mut FitsSink(&mut writer),
                &mut progress,
            )?;
            writer.finish(Some(&opdc), &[])?;
            (opdc, truth)
        };
        pb.finish_and_clear();
        write_tables(&truth_path, &header, &truth_tables(&truth), args.force)?;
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
