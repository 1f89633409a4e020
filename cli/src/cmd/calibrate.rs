//! `gravity-ft calibrate`: V2PM and P2VM from a calibration set (DESIGN.md §5 "Calibration set",
//! §7 "P2VM"). The numerical work is in `gravity_ft::calib`; this module maps flags, writes the
//! product and formats the summary.

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::Args;
use gravity_ft::calib::{calibrate_recordings, classify, write_p2vm, CalibOptions};
use gravity_ft::geometry::BASELINES;
use gravity_ft::io::fits::is_truth_file;
use gravity_ft::io::{selection, DprType, ExposureSelection, Recording};
use gravity_ft::products::provenance::calibration_provenance;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::PathBuf;

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
V2PM and P2VM from a calibration set: one DARK, four one-beam FLATs, six two-beam P2VM scans and \
optionally a WAVE, in any order (roles from ESO DPR TYPE and ESO INS SHUT11..14 ST).

Dark mean and sigma per pixel and bad pixels; transmissions from the flats (each beam's 12 \
outputs sum to 1 per channel); each output of each pair fitted per channel to [1, sin phi, \
cos phi] with the OPD from the recorded piezo commands (PIEZO_DL_OFFSET volts through the header \
taps ESO FT KAL P{t}_RESP{k}: opd = P_j - P_i); phases relative to output A; COHERENCE = \
2 sqrt(Ti Tj) C; V2PM [T | coh cos phi | coh sin phi] and its SVD pseudo-inverse per channel and \
polarization. The product has the ESO P2VM_FT layout (PHASE in radians with the ESO \
pipeline's sign, keyword ESO PRO P2VM PHASE CONV = 'ESO') plus the dark.

With a WAVE (four beams scanning, commands recorded) the output-A phase of each baseline is \
measured and taken out: the phases become absolute. A P2VM scan without recorded commands is \
phased by the ellipse method (X = C - A, Y = D - B), its sign taken from the WAVE; without a WAVE \
such a scan is an error.

Inputs may be FITS exposures and night logs (.mcap). A night log's calibration exposures are \
found by themselves; --exposure picks some (an index, a list or range such as 0-11, or \
type=P2VM). Simulator truth files (FILE.truth.fits) and exposures that are not calibrations \
(OBJECT, SKY, PIEZOTF, ...) are skipped with a note naming them, so a shell glob over a folder \
works.

Examples:
    gravity-ft calibrate dark.fits flat*.fits p2vm*.fits -o p2vm.fits --json
    gravity-ft calibrate night.mcap -o p2vm.fits
    gravity-ft calibrate night.mcap --exposure 0-11 -o p2vm.fits";

/// Flags of `gravity-ft calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The calibration files (DARK, FLAT ×4, P2VM ×6, optional WAVE), any order, or night logs
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,

    /// Exposures of the night logs: an index, a list or range (0-11), or type=P2VM
    #[arg(long, value_name = "SELECTION")]
    pub exposure: Option<ExposureSelection>,

    /// The P2VM product to write
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,

    /// Detector gain (ADU/e⁻) [default: ESO INS DET3 GAIN]
    #[arg(long, value_name = "ADU_PER_E")]
    pub gain: Option<f64>,

    /// Overwrite an existing product
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Serialize)]
struct FileRole {
    file: PathBuf,
    role: String,
}

#[derive(Debug, Serialize)]
struct Summary {
    output: PathBuf,
    files: Vec<FileRole>,
    channels: usize,
    polarizations: usize,
    nx: usize,
    wavelengths_um: Vec<f64>,
    condition_number_max: f64,
    coherence_avg: f64,
    quality: gravity_ft::calib::CalibQuality,
    skipped: Vec<Skipped>,
}

#[derive(Debug, Serialize)]
struct Skipped {
    file: String,
    reason: String,
}

/// Opened exposures, each with the name it goes by, and where each came from.
type Labelled = (
    Vec<(PathBuf, Box<dyn Recording>)>,
    Vec<gravity_ft::io::ExposureSource>,
);

/// The calibration exposures among the inputs, opened, and those left out with the reason.
fn calibration_inputs(args: &CalibrateArgs) -> Result<(Labelled, Vec<Skipped>)> {
    let sources = selection::expand(&args.files, args.exposure.as_ref())?;
    let mut used = vec![];
    let mut used_sources = vec![];
    let mut skipped = vec![];
    for src in sources {
        let label = src.to_string();
        if src.exposure.is_none() && is_truth_file(&src.path) {
            skipped.push(Skipped {
                file: label,
                reason: "a simulator truth file".into(),
            });
            continue;
        }
        let rec = src.open().with_context(|| format!("opening {label}"))?;
        match classify(rec.header()) {
            Ok(_) => {}
            // A calibration type that does not classify (a P2VM with three shutters open) is
            // an error of the set, not something to leave out.
            Err(m)
                if matches!(
                    rec.header().dpr_type(),
                    Some(DprType::Dark | DprType::Flat | DprType::P2vm | DprType::Wave)
                ) =>
            {
                bail!("{label}: {m}")
            }
            // Not part of a set: in a glob over a folder or in a night this is expected.
            Err(_) => {
                skipped.push(Skipped {
                    file: label,
                    reason: format!(
                        "ESO DPR TYPE = {} is not a calibration",
                        rec.header()
                            .string("ESO DPR TYPE")
                            .map(str::trim)
                            .unwrap_or("(none)")
                    ),
                });
                continue;
            }
        }
        used.push((PathBuf::from(label), rec));
        used_sources.push(src);
    }
    Ok(((used, used_sources), skipped))
}

/// Run the subcommand.
pub fn run(args: &CalibrateArgs, global: &Global) -> Result<()> {
    if args.output.exists() && !args.force {
        bail!("{} exists; use --force to overwrite", args.output.display());
    }
    let opts = CalibOptions {
        gain: args.gain,
        ..CalibOptions::default()
    };
    let ((recordings, sources), skipped) = calibration_inputs(args)?;
    if recordings.is_empty() {
        bail!(
            "no calibration exposure among the inputs{}",
            skipped
                .iter()
                .map(|s| format!("\n  skipped {}: {}", s.file, s.reason))
                .collect::<String>()
        );
    }
    let cal = calibrate_recordings(recordings, &opts).context("calibrating the P2VM")?;
    // The roles of the inputs, in the order given (calibrate_recordings keeps it).
    let inputs: Vec<_> = sources
        .into_iter()
        .zip(cal.files.iter().map(|(_, r)| *r))
        .collect();
    let command_line: Vec<String> = std::env::args().collect();
    let mut header = cal.header.clone();
    calibration_provenance(&command_line, &inputs, &opts)
        .apply(&mut header, "P2VM")
        .with_context(|| format!("writing {}", args.output.display()))?;
    write_p2vm(&args.output, &cal.product, &header, args.force)
        .with_context(|| format!("writing {}", args.output.display()))?;
    let q = &cal.quality;
    let cmax = q.condition_number.iter().copied().fold(0.0, f64::max);
    let mut text = String::new();
    let _ = writeln!(
        text,
        "P2VM: {} channels × {} polarization(s), nx = {}, written to {}",
        cal.instrument.nwave(),
        cal.instrument.npol(),
        cal.instrument.nx,
        args.output.display()
    );
    for (f, r) in &cal.files {
        let _ = writeln!(text, "  {:<14} {}", r.to_string(), f.display());
    }
    let _ = writeln!(
        text,
        "condition number ≤ {cmax:.2}; mean COHERENCE/(Ti+Tj) {:.3}; flux conservation {:.3}; bad pixels {}",
        q.coherence_avg, q.flux_conservation, q.bad_pixels
    );
    for p in &q.pairs {
        let (i, j) = p.pair;
        let _ = writeln!(
            text,
            "  pair {i}{j}: {} frames, contrast {:.3}, reduced χ² {:.2}, flux vs flats {:.3}/{:.3}",
            p.frames, p.contrast, p.chi2_reduced, p.flux_ratio[0], p.flux_ratio[1]
        );
    }
    for n in &q.notes {
        let _ = writeln!(text, "note: {n}");
    }
    for k in &skipped {
        let _ = writeln!(text, "note: skipped {}: {}", k.file, k.reason);
    }
    debug_assert_eq!(q.pairs.len(), BASELINES.len());
    output::human(&text);
    if global.json {
        output::json(&Summary {
            output: args.output.clone(),
            files: cal
                .files
                .iter()
                .map(|(f, r)| FileRole {
                    file: f.clone(),
                    role: r.to_string(),
                })
                .collect(),
            channels: cal.instrument.nwave(),
            polarizations: cal.instrument.npol(),
            nx: cal.instrument.nx,
            wavelengths_um: cal
                .instrument
                .wavelengths_m
                .iter()
                .map(|w| w * 1e6)
                .collect(),
            condition_number_max: cmax,
            coherence_avg: q.coherence_avg,
            quality: q.clone(),
            skipped,
        })?;
    }
    Ok(())
}
