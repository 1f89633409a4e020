//! What `identify-piezo` writes (DESIGN.md §5; the paper's Table "tb:gain" and Fig.
//! "fig:bode"): the FITS product of the 5-tap FIR of every beam (PIEZO_FIT and BODE tables,
//! provenance and QC keywords), its Bode PNGs, and the summary. The numerics are in
//! `crate::ident::piezo_fit`. In the library with the other products so that a batch can
//! identify a night's actuators the way the command does; the CLI parses flags and prints.

use super::error::{bail, Context, Result};
use super::provenance::Provenance;
use crate::calib::product::load_p2vm;
use crate::config::CoreConfig;
use crate::geometry::BASELINE_NAMES;
use crate::ident::piezo::bode;
use crate::ident::piezo_fit::{
    bode_tables, identify_with_phases, phases_from_pixels, product_keywords, product_tables,
    Actuator, PiezoFit, PiezoFitConfig, DEFAULT_HIGHPASS_LEN, DEFAULT_LAMBDA0_UM, DEFAULT_ORDER,
};
use crate::io::fits::write_tables;
use crate::io::{open_recording, Header, KeyValue};
use crate::plot::{LineChart, Series};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Everything one identification needs: the options of `gravity-ft identify-piezo`, by the
/// names of its flags.
#[derive(Debug, Clone)]
pub struct PiezoJob {
    /// A PIEZOTF or VLTITF recording (.fits, or .mcap with `exposure`).
    pub file: PathBuf,
    /// Output product (FITS).
    pub output: PathBuf,
    /// Exposure of a night log (0-based).
    pub exposure: Option<usize>,
    /// Taps per beam (delays 1..order DIT).
    pub order: usize,
    /// Length (odd) of the centred moving average removed before the fit.
    pub highpass: usize,
    /// Wavelength converting delay-line metres to phase (VLTITF), µm.
    pub lambda0_um: f64,
    /// Sampling rate (Hz) instead of the one from TIME.
    pub rate: Option<f64>,
    /// Frequency step of the Bode table (Hz).
    pub bode_step: f64,
    /// Bode phase plot (the gain plot goes next to it with `_gain`); `None`: `output` with .png.
    pub plot: Option<PathBuf>,
    /// Write the PNGs.
    pub plots: bool,
    /// Phases from the pixels through the core's estimators (needs `p2vm`) instead of OPDC OPD.
    pub from_pixels: bool,
    /// P2VM product (with its dark) for `from_pixels`.
    pub p2vm: Option<PathBuf>,
    /// Overwrite existing products.
    pub force: bool,
    /// The command line that asked for the identification, recorded in the product's header.
    pub command_line: Vec<String>,
}

impl PiezoJob {
    /// A job with the CLI's defaults for everything but the recording and the product.
    pub fn new(file: PathBuf, output: PathBuf) -> PiezoJob {
        PiezoJob {
            file,
            output,
            exposure: None,
            order: DEFAULT_ORDER,
            highpass: DEFAULT_HIGHPASS_LEN,
            lambda0_um: DEFAULT_LAMBDA0_UM,
            rate: None,
            bode_step: 1.0,
            plot: None,
            plots: true,
            from_pixels: false,
            p2vm: None,
            force: false,
            command_line: vec![],
        }
    }
}

/// The Bode response of the four beams at one frequency.
#[derive(Debug, Clone, Serialize)]
pub struct BodeRow {
    /// Frequency (Hz).
    pub frequency_hz: f64,
    /// Gain per beam (dB).
    pub gain_db: Vec<f64>,
    /// Phase per beam (deg).
    pub phase_deg: Vec<f64>,
}

/// What `identify-piezo` reports (`--json`: serialized as is; the text: [`Summary::human_text`]).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// `"identify-piezo"`.
    pub command: &'static str,
    /// The recording.
    pub file: PathBuf,
    /// The FITS product.
    pub output: PathBuf,
    /// The Bode PNGs written (phase, gain).
    pub plots: Vec<PathBuf>,
    /// The recording's ESO DPR TYPE.
    pub dpr_type: String,
    /// "OPDC OPD" or "pixels (P2VM FILE)".
    pub phase_source: String,
    /// The fit.
    #[serde(flatten)]
    pub fit: PiezoFit,
    /// A few lines of the Bode table (the whole table is in the product).
    pub bode: Vec<BodeRow>,
}

impl Summary {
    /// The human-readable summary.
    pub fn human_text(&self) -> String {
        format!(
            "phase from {}\n{}",
            self.phase_source,
            describe(&self.fit, &self.file, &self.output, &self.plots)
        )
    }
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
    let label = |b: &crate::ident::piezo_fit::BeamFit| match b.f_minus90_hz {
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

/// Identify the actuators of `job.file` and write the product and its plots: what
/// `gravity-ft identify-piezo` does, without printing.
pub fn run(job: &PiezoJob) -> Result<Summary> {
    if !job.file.exists() {
        bail!("{}: no such file", job.file.display());
    }
    let plot = job
        .plot
        .clone()
        .unwrap_or_else(|| job.output.with_extension("png"));
    let plots = if !job.plots {
        vec![]
    } else {
        vec![plot.clone(), gain_plot_path(&plot)]
    };
    if !job.force {
        for p in std::iter::once(&job.output).chain(plots.iter()) {
            if p.exists() {
                bail!("{} exists; use --force to overwrite", p.display());
            }
        }
    }
    let mut rec = open_recording(&job.file, job.exposure)
        .with_context(|| format!("opening {}", job.file.display()))?;
    let header = rec.header().clone();
    let opdc = rec
        .opdc()
        .with_context(|| format!("reading the OPDC table of {}", rec.source()))?;
    let cfg = PiezoFitConfig {
        order: job.order,
        highpass_len: job.highpass,
        lambda0_um: job.lambda0_um,
        rate_hz: job.rate,
        bode_step_hz: job.bode_step,
    };
    let phases = if job.from_pixels {
        let p2vm_path = job
            .p2vm
            .as_ref()
            .context("--from-pixels needs --p2vm FILE")?;
        let product = load_p2vm(p2vm_path)
            .with_context(|| format!("loading the P2VM {}", p2vm_path.display()))?;
        let inst = product
            .instrument(None, product.gain_adu_per_e.or(header.gain()))
            .with_context(|| format!("{}: --from-pixels", p2vm_path.display()))?;
        let mut core_cfg = CoreConfig::default();
        if let Some(r) = job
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
        if job.p2vm.is_some() {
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
    // ESO's tags of the raw files (`PIEZOTF_RAW`, as `gravity_piezo` takes them).
    let mut prov = Provenance::new("identify-piezo", &job.command_line)
        .with_raw(
            &job.file,
            job.exposure,
            &super::provenance::raw_catg(&header),
        )
        .with_param("order", job.order)
        .with_param("highpass", job.highpass)
        .with_param("lambda0-um", job.lambda0_um)
        .with_param(
            "rate",
            job.rate
                .map_or_else(|| "header".to_string(), |r| r.to_string()),
        )
        .with_param("bode-step", job.bode_step)
        .with_param("from-pixels", job.from_pixels);
    if let (Some(p), true) = (&job.p2vm, job.from_pixels) {
        prov = prov.with_cal(p, "P2VM");
    }
    prov.apply(&mut ph, "PIEZO_FIT")?;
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
    let tables = product_tables(&fit, job.bode_step);
    write_tables(&job.output, &ph, &tables, job.force)
        .with_context(|| format!("writing {}", job.output.display()))?;
    if job.plots {
        write_plots(&fit, job.bode_step, &plots[0], &plots[1])?;
    }

    let phase_source = match (&job.p2vm, job.from_pixels) {
        (Some(p), true) => format!("pixels (P2VM {})", p.display()),
        _ => "OPDC OPD".to_string(),
    };
    {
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
        Ok(Summary {
            command: "identify-piezo",
            file: job.file.clone(),
            output: job.output.clone(),
            plots,
            dpr_type: header.dpr_type().map(|t| t.to_string()).unwrap_or_default(),
            phase_source,
            fit,
            bode: bode_rows,
        })
    }
}
