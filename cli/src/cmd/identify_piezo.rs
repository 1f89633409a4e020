//! `gravity-ft identify-piezo`: the 5-tap piezo FIR of every beam from a PIEZOTF recording (or
//! the delay-line FIR from a VLTITF one), fitted jointly over the six baselines as the ESO
//! pipeline does (DESIGN.md §5; the paper's Table "tb:gain" and Fig. "fig:bode"). The numerics
//! are in `gravity_ft::ident::piezo_fit`; this module reads the recording, writes the FITS product
//! and the Bode PNGs, and prints the summary.

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::Args;
use gravity_ft::calib::product::load_p2vm;
use gravity_ft::config::CoreConfig;
use gravity_ft::geometry::BASELINE_NAMES;
use gravity_ft::ident::piezo::bode;
use gravity_ft::ident::piezo_fit::{
    bode_tables, identify_with_phases, phases_from_pixels, product_keywords, product_tables,
    Actuator, PiezoFit, PiezoFitConfig, DEFAULT_HIGHPASS_LEN, DEFAULT_LAMBDA0_UM, DEFAULT_ORDER,
};
use gravity_ft::io::fits::write_tables;
use gravity_ft::io::{open_recording, Header, KeyValue};
use gravity_ft::plot::{LineChart, Series};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Identify the piezo transfer function of the four beams from a PIEZOTF recording: a FIR of 5 taps \
(--order; delays 1..5 DIT) from PIEZO_DL_OFFSET (V) to the OPDC phase OPD (rad), fitted jointly over the six \
baselines with the signs of M (OPD_ij = P_j − P_i), after unwrapping and removing a centred moving \
average (201 samples by default) from phase and command — the ESO pipeline's method. A VLTITF \
recording gives the same fit for the delay lines (VLTI_DL_OFFSET converted to radians at λ0; taps \
in rad/rad). With --from-pixels --p2vm P2VM.fits the phases are estimated from the pixels by the \
core's estimators (P2VM and dark of the product) instead of read from OPDC OPD.

Reports per beam: taps, static gain G_piezo, tap-weighted pure delay, −90° frequency (paper: 61, \
56, 54, 59 Hz), residual RMS, the header's ESO FT KAL P{t}_RESP{k} and the difference; writes a \
FITS product (PIEZO_FIT and BODE tables) and Bode PNGs (phase at --plot, gain next to it).

The phase is measured at the effective wavelength of the band: the gains come out ≈ 0.15 % \
below those of the OPD at 2.2 µm for channels 1.98–2.45 µm (see the library documentation).

Example:
    gravity-ft simulate piezotf --duration 8 -o ptf.fits
    gravity-ft identify-piezo ptf.fits -o piezo.fits";

/// Flags of `gravity-ft identify-piezo`.
#[derive(Debug, Args)]
pub struct IdentifyPiezoArgs {
    /// A PIEZOTF or VLTITF recording (.fits, or .mcap with --exposure)
    pub file: PathBuf,
    /// Output product (FITS)
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Exposure of a night log (0-based)
    #[arg(long, value_name = "N")]
    pub exposure: Option<usize>,
    /// Taps per beam (delays 1..ORDER DIT)
    #[arg(long, value_name = "K", default_value_t = DEFAULT_ORDER)]
    pub order: usize,
    /// Length (odd) of the centred moving average removed before the fit
    #[arg(long, value_name = "SAMPLES", default_value_t = DEFAULT_HIGHPASS_LEN)]
    pub highpass: usize,
    /// Wavelength converting delay-line metres to phase (VLTITF), µm
    #[arg(long, value_name = "UM", default_value_t = DEFAULT_LAMBDA0_UM)]
    pub lambda0_um: f64,
    /// Sampling rate (Hz) instead of the one from TIME
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Frequency step of the Bode table (Hz)
    #[arg(long, value_name = "HZ", default_value_t = 1.0)]
    pub bode_step: f64,
    /// Bode phase plot (PNG; the gain plot goes next to it with `_gain`). Default: OUTPUT with .png
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    /// Do not write the PNGs
    #[arg(long)]
    pub no_plot: bool,
    /// Phases from the pixels through the core's estimators (needs --p2vm) instead of OPDC OPD
    #[arg(long, requires = "p2vm")]
    pub from_pixels: bool,
    /// P2VM product (with its dark) for --from-pixels
    #[arg(long, value_name = "FILE")]
    pub p2vm: Option<PathBuf>,
    /// Overwrite existing products
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Serialize)]
struct BodeRow {
    frequency_hz: f64,
    gain_db: Vec<f64>,
    phase_deg: Vec<f64>,
}

#[derive(Debug, Serialize)]
struct Summary<'a> {
    command: &'static str,
    file: &'a Path,
    output: &'a Path,
    plots: Vec<PathBuf>,
    dpr_type: String,
    /// "OPDC OPD" or "pixels (P2VM FILE)".
    phase_source: String,
    #[serde(flatten)]
    fit: &'a PiezoFit,
    /// A few lines of the Bode table (the whole table is in the product).
    bode: Vec<BodeRow>,
}

/// Frequencies of the short Bode table printed (Hz).
const BODE_PRINT_HZ: [f64; 9] = [1.0, 10.0, 20.0, 40.0, 60.0, 80.0, 100.0, 200.0, 400.0];

/// `piezo.png` → `piezo_gain.png`.
fn gain_plot_path(phase: &Path) -> PathBuf {
    let stem = phase
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let ext = phase
        .extension()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "png".into());
    phase.with_file_name(format!("{stem}_gain.{ext}"))
}

fn write_plots(fit: &PiezoFit, step: f64, phase_path: &Path, gain_path: &Path) -> Result<()> {
    let (freqs, per_beam) = bode_tables(fit, step);
    let what = match fit.actuator {
        Actuator::Piezo => "piezo",
        Actuator::DelayLine => "delay line",
    };
    let label = |b: &gravity_ft::ident::piezo_fit::BeamFit| match b.f_minus90_hz {
        Some(f) => format!("beam {} (−90° at {f:.1} Hz)", b.beam),
        None => format!("beam {}", b.beam),
    };
    let mut phase = LineChart::new(
        &format!("Bode phase, {what} FIR (Fig. \"fig:bode\")"),
        "frequency (Hz)",
        "phase (deg)",
    );
    phase.log_x = true;
    phase.h_lines.push((-90.0, "−90°".into()));
    let mut gain = LineChart::new(
        &format!("Bode gain, {what} FIR (Fig. \"fig:bode\")"),
        "frequency (Hz)",
        &format!("gain (dB of {})", fit.tap_unit),
    );
    gain.log_x = true;
    for (b, pts) in fit.beams.iter().zip(&per_beam) {
        phase.series.push(Series {
            label: label(b),
            points: freqs
                .iter()
                .zip(pts)
                .map(|(f, p)| (*f, p.phase_deg))
                .collect(),
        });
        gain.series.push(Series {
            label: format!("beam {} (G = {:.3} {})", b.beam, b.gain, fit.tap_unit),
            points: freqs
                .iter()
                .zip(pts)
                .map(|(f, p)| (*f, p.gain_db))
                .collect(),
        });
    }
    phase
        .write_png(phase_path)
        .with_context(|| format!("writing {}", phase_path.display()))?;
    gain.write_png(gain_path)
        .with_context(|| format!("writing {}", gain_path.display()))?;
    Ok(())
}

fn fmt_taps(t: &[f64]) -> String {
    t.iter()
        .map(|a| format!("{a:7.3}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn describe(fit: &PiezoFit, file: &Path, out: &Path, plots: &[PathBuf]) -> String {
    let mut s = String::new();
    let what = match fit.actuator {
        Actuator::Piezo => "piezo (PIEZO_DL_OFFSET)",
        Actuator::DelayLine => "delay line (VLTI_DL_OFFSET at λ0)",
    };
    let _ = writeln!(
        s,
        "gravity-ft identify-piezo: {}: {what}, {} rows at {:.2} Hz, {} samples fitted in {} segment(s), {} taps per beam, high-pass {}",
        file.display(),
        fit.frames,
        fit.rate_hz,
        fit.samples_used,
        fit.segments,
        fit.order,
        fit.highpass_len
    );
    let _ = writeln!(
        s,
        "  beam  taps a_1..a_{} ({})                  G        delay           −90°      residual",
        fit.order, fit.tap_unit
    );
    for b in &fit.beams {
        let _ = writeln!(
            s,
            "  {}     {}   {:7.3}  {:5.2} DIT {:5.2} ms  {:>9}  {:.4} rad",
            b.beam,
            fmt_taps(&b.taps),
            b.gain,
            b.delay_dit,
            b.delay_ms,
            b.f_minus90_hz
                .map(|f| format!("{f:.1} Hz"))
                .unwrap_or_else(|| "none".into()),
            b.residual_rms_rad
        );
        if let (Some(h), Some(d)) = (&b.header_taps, &b.taps_minus_header) {
            let _ = writeln!(
                s,
                "        {}   {:7.3}  header ESO FT KAL P{}_RESP*{}",
                fmt_taps(h),
                b.header_gain.unwrap_or(f64::NAN),
                b.beam,
                b.header_f_minus90_hz
                    .map(|f| format!(", −90° at {f:.1} Hz"))
                    .unwrap_or_default()
            );
            let _ = writeln!(
                s,
                "        {}   {:7.3}  identified − header",
                fmt_taps(d),
                b.gain - b.header_gain.unwrap_or(f64::NAN)
            );
        }
    }
    let _ = writeln!(
        s,
        "  residual RMS {:.4} rad (signal {:.4} rad); per baseline {}",
        fit.residual_rms_rad,
        fit.signal_rms_rad,
        BASELINE_NAMES
            .iter()
            .zip(fit.baseline_residual_rms_rad)
            .map(|(n, r)| format!("{n}: {r:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(s, "  Bode (gain dB / phase deg per beam):");
    for f in BODE_PRINT_HZ.iter().filter(|f| **f < 0.5 * fit.rate_hz) {
        let cells: Vec<String> = fit
            .beams
            .iter()
            .map(|b| {
                let p = bode(&b.taps, fit.rate_hz, &[*f])[0];
                format!("{:6.2} / {:7.1}", p.gain_db, p.phase_deg)
            })
            .collect();
        let _ = writeln!(s, "    {f:5.0} Hz  {}", cells.join("   "));
    }
    let _ = write!(s, "  wrote {}", out.display());
    for p in plots {
        let _ = write!(s, ", {}", p.display());
    }
    s.push('\n');
    s
}

/// Run `gravity-ft identify-piezo`.
pub fn run(args: &IdentifyPiezoArgs, global: &Global) -> Result<()> {
    if !args.file.exists() {
        bail!("{}: no such file", args.file.display());
    }
    let plot = args
        .plot
        .clone()
        .unwrap_or_else(|| args.output.with_extension("png"));
    let plots = if args.no_plot {
        vec![]
    } else {
        vec![plot.clone(), gain_plot_path(&plot)]
    };
    if !args.force {
        for p in std::iter::once(&args.output).chain(plots.iter()) {
            if p.exists() {
                bail!("{} exists; use --force to overwrite", p.display());
            }
        }
    }
    let mut rec = open_recording(&args.file, args.exposure)
        .with_context(|| format!("opening {}", args.file.display()))?;
    let header = rec.header().clone();
    let opdc = rec
        .opdc()
        .with_context(|| format!("reading the OPDC table of {}", rec.source()))?;
    let cfg = PiezoFitConfig {
        order: args.order,
        highpass_len: args.highpass,
        lambda0_um: args.lambda0_um,
        rate_hz: args.rate,
        bode_step_hz: args.bode_step,
    };
    let phases = if args.from_pixels {
        let p2vm_path = args
            .p2vm
            .as_ref()
            .context("--from-pixels needs --p2vm FILE")?;
        let product = load_p2vm(p2vm_path)
            .with_context(|| format!("loading the P2VM {}", p2vm_path.display()))?;
        let inst = product
            .instrument(None, product.gain_adu_per_e.or(header.gain()))
            .with_context(|| format!("{}: --from-pixels", p2vm_path.display()))?;
        let mut core_cfg = CoreConfig::default();
        if let Some(r) = args
            .rate
            .or(header.ft_period_s().filter(|p| *p > 0.0).map(|p| 1.0 / p))
        {
            core_cfg.rate_hz = r;
        }
        let opdc_time = opdc.as_ref().map(|o| o.time_us.clone()).unwrap_or_default();
        Some(
            phases_from_pixels(rec.as_mut(), &inst, core_cfg, &opdc_time)
                .with_context(|| format!("identify-piezo --from-pixels {}", rec.source()))?,
        )
    } else {
        if args.p2vm.is_some() {
            bail!("--p2vm is used only with --from-pixels");
        }
        None
    };
    let fit = identify_with_phases(&header, opdc.as_ref(), phases.as_deref(), &cfg)
        .with_context(|| format!("identify-piezo {}", rec.source()))?;

    // Product: primary header with the provenance, the input's header taps and the QC values.
    let mut ph = Header::default();
    let s = |x: &str| KeyValue::Str(x.to_string());
    ph.set("ORIGIN", s("gravity-ft identify-piezo"), "");
    ph.set("INSTRUME", s("GRAVITY"), "");
    ph.set("ESO PRO CATG", s("PIEZO_FIT"), "identified actuator FIR");
    if let Some(t) = header.string("ESO DPR TYPE") {
        ph.set("ESO DPR TYPE", s(t), "of the input");
    }
    if let Some(p) = header.ft_period_s() {
        ph.set("ESO FT RATE", KeyValue::Float(p), "[s] FT frame period");
    }
    // The telescopes the actuators were identified with: replay compares them.
    for n in 1..=4 {
        let key = format!("ESO ISS CONF STATION{n}");
        if let Some(st) = header.string(&key) {
            ph.set(&key, s(st), "of the input");
        }
    }
    let name = args
        .file
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    ph.set("ESO PRO REC1 RAW1 NAME", s(&name), "input file");
    if let Some(h) = header.piezo_taps() {
        for (t, row) in h.iter().enumerate() {
            for (k, a) in row.iter().enumerate() {
                ph.set(
                    &format!("ESO FT KAL P{}_RESP{}", t + 1, k + 1),
                    KeyValue::Float(*a),
                    "[rad/V] input header",
                );
            }
        }
    }
    product_keywords(&fit, &mut ph);
    let tables = product_tables(&fit, args.bode_step);
    write_tables(&args.output, &ph, &tables, args.force)
        .with_context(|| format!("writing {}", args.output.display()))?;
    if !args.no_plot {
        write_plots(&fit, args.bode_step, &plots[0], &plots[1])?;
    }

    let phase_source = match (&args.p2vm, args.from_pixels) {
        (Some(p), true) => format!("pixels (P2VM {})", p.display()),
        _ => "OPDC OPD".to_string(),
    };
    output::human(&format!(
        "phase from {phase_source}\n{}",
        describe(&fit, &args.file, &args.output, &plots)
    ));
    if global.json {
        let bode_rows = BODE_PRINT_HZ
            .iter()
            .filter(|f| **f < 0.5 * fit.rate_hz)
            .map(|&f| {
                let pts: Vec<_> = fit
                    .beams
                    .iter()
                    .map(|b| bode(&b.taps, fit.rate_hz, &[f])[0])
                    .collect();
                BodeRow {
                    frequency_hz: f,
                    gain_db: pts.iter().map(|p| p.gain_db).collect(),
                    phase_deg: pts.iter().map(|p| p.phase_deg).collect(),
                }
            })
            .collect();
        output::json(&Summary {
            command: "identify-piezo",
            file: &args.file,
            output: &args.output,
            plots,
            dpr_type: header.dpr_type().map(|t| t.to_string()).unwrap_or_default(),
            phase_source: phase_source.clone(),
            fit: &fit,
            bode: bode_rows,
        })?;
    }
    Ok(())
}
