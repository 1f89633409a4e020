//! `gravity-ft info`: what a newcomer needs to know about a recording or a night log (type, rate,
//! duration, frames, polarization, regions and their baselines, wavelengths, exposures, gaps in
//! TIME, OPDC columns present).

use crate::{output, Global};
use anyhow::{Context, Result};
use clap::Args;
use gravity_ft::batch::exposure::ExposureMeta;
use gravity_ft::geometry::{parse_regname, BASELINE_NAMES};
use gravity_ft::io::mcap::NightLog;
use gravity_ft::io::recording::time_gaps;
use gravity_ft::io::{fits::FitsRecording, is_mcap, ExposureSelection, ExposureSource, Recording};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::PathBuf;

/// Flags of `gravity-ft info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// A recording (.fits, ESO layout) or a night log (.mcap)
    pub file: PathBuf,
    /// Exposures of a night log to describe in full: an index, a list or range (0-11), or
    /// type=P2VM [default: one line per exposure]
    #[arg(long, value_name = "SELECTION")]
    pub exposure: Option<ExposureSelection>,
}

#[derive(Debug, Serialize)]
struct RegionSummary {
    regname: String,
    baseline: String,
    sign: i8,
    output: char,
}

#[derive(Debug, Serialize)]
struct Gap {
    frame: usize,
    time_s: f64,
    length_s: f64,
}

#[derive(Debug, Serialize)]
struct ExposureSummary {
    index: usize,
    /// The identity `batch` gives it (its OUTDIR's name).
    identity: String,
    /// The night it belongs to (the date of its evening).
    night: String,
    /// DARK, FLAT beam b, P2VM pair ij, WAVE, PIEZOTF, OBJECT, SKY.
    role: String,
    /// Start (UTC, ISO 8601).
    start: Option<String>,
    stations: String,
    target: Option<String>,
    dpr_type: Option<String>,
    frames: usize,
    rate_hz: Option<f64>,
    header_rate_hz: Option<f64>,
    duration_s: f64,
    polarization: String,
    nx: usize,
    channels: usize,
    wavelengths_um: Vec<f64>,
    regions: Vec<RegionSummary>,
    gaps: Vec<Gap>,
    opdc_rows: Option<usize>,
    opdc_columns: Vec<String>,
    opdc_missing_columns: Vec<String>,
}

#[derive(Debug, Serialize)]
struct Summary {
    command: &'static str,
    file: PathBuf,
    container: &'static str,
    exposures: Vec<ExposureSummary>,
    /// Exposures of a night log whose writer did not finish that are not whole: what is missing.
    incomplete: Vec<Incomplete>,
}

/// An exposure a truncated night log holds only in part.
#[derive(Debug, Serialize)]
struct Incomplete {
    index: usize,
    message: String,
}

const OPDC_COLUMNS: [&str; 9] = [
    "TIME",
    "STATE",
    "OPD",
    "PIEZO_DL_OFFSET",
    "VLTI_DL_OFFSET",
    "KALMAN_OPD",
    "KALMAN_PIEZO",
    "STEPS",
    "BASELINE_STATE",
];

fn summarise(
    index: usize,
    meta: &ExposureMeta,
    rec: &mut dyn Recording,
) -> Result<ExposureSummary> {
    let header = rec.header().clone();
    let layout = rec.layout().clone();
    let times = rec.frame_times()?;
    let median_step = {
        let mut steps: Vec<i64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        steps.sort_unstable();
        steps.get(steps.len() / 2).copied()
    };
    let rate_hz = median_step.filter(|&s| s > 0).map(|s| 1e6 / s as f64);
    let duration_s = match (times.first(), times.last(), median_step) {
        (Some(a), Some(b), Some(s)) => (b - a + s) as f64 * 1e-6,
        _ => 0.0,
    };
    let gaps = time_gaps(&times)
        .into_iter()
        .map(|(frame, len)| Gap {
            frame,
            time_s: times[frame] as f64 * 1e-6,
            length_s: len as f64 * 1e-6,
        })
        .collect();
    let regions = layout
        .regions
        .iter()
        .map(|r| {
            let parsed = parse_regname(&r.regname);
            RegionSummary {
                regname: r.regname.clone(),
                baseline: parsed
                    .as_ref()
                    .map(|p| BASELINE_NAMES[p.baseline].to_string())
                    .unwrap_or_else(|e| e.clone()),
                sign: parsed.as_ref().map(|p| p.sign).unwrap_or(0),
                output: parsed
                    .as_ref()
                    .map(|p| (b'A' + p.output) as char)
                    .unwrap_or('?'),
            }
        })
        .collect();
    let opdc = rec.opdc()?;
    let present: Vec<String> = opdc
        .as_ref()
        .map(|o| o.columns_present().iter().map(|s| s.to_string()).collect())
        .unwrap_or_default();
    let missing = if opdc.is_some() {
        OPDC_COLUMNS
            .iter()
            .filter(|c| !present.iter().any(|p| p == *c))
            .map(|s| s.to_string())
            .collect()
    } else {
        vec![]
    };
    Ok(ExposureSummary {
        index,
        identity: meta.identity.clone(),
        night: meta.night.clone(),
        role: meta.role.to_string(),
        start: meta.start.map(|t| t.iso_ms()),
        stations: meta.setup.stations.clone(),
        target: meta.target.clone(),
        dpr_type: header
            .dpr_type()
            .map(|t| t.to_string())
            .or_else(|| header.string("ESO DPR TYPE").map(str::to_string)),
        frames: rec.n_frames(),
        rate_hz,
        header_rate_hz: header.ft_period_s().filter(|p| *p > 0.0).map(|p| 1.0 / p),
        duration_s,
        polarization: format!("{:?}", layout.polarization).to_uppercase(),
        nx: layout.nx,
        channels: layout.wavelengths_m.len(),
        wavelengths_um: layout.wavelengths_m.iter().map(|w| w * 1e6).collect(),
        regions,
        gaps,
        opdc_rows: opdc.as_ref().map(|o| o.len()),
        opdc_columns: present,
        opdc_missing_columns: missing,
    })
}

/// One line per exposure of a night log.
fn line(e: &ExposureSummary, out: &mut String) {
    let _ = writeln!(
        out,
        "{:>3}  {:<40} {:<14} {:<23} {:>7.1} s {:>4} Hz  {:<15} {}",
        e.index,
        e.identity,
        e.role,
        e.start.as_deref().unwrap_or("(no start)"),
        e.duration_s,
        e.header_rate_hz
            .or(e.rate_hz)
            .map_or("?".into(), |r| format!("{r:.0}")),
        if e.stations.is_empty() {
            "-"
        } else {
            &e.stations
        },
        e.target.as_deref().unwrap_or("-")
    );
}

fn describe(e: &ExposureSummary, out: &mut String) {
    let _ = writeln!(
        out,
        "exposure {} ({}, {}): {}, {} frames, {:.2} s at {} Hz{}",
        e.index,
        e.identity,
        e.start.as_deref().unwrap_or("no start"),
        e.dpr_type.as_deref().unwrap_or("(no DPR TYPE)"),
        e.frames,
        e.duration_s,
        e.rate_hz
            .map(|r| format!("{r:.1}"))
            .unwrap_or_else(|| "?".into()),
        e.header_rate_hz
            .map(|r| format!(" (ESO FT RATE: {r:.1} Hz)"))
            .unwrap_or_default()
    );
    let _ = writeln!(
        out,
        "  detector  {} polarization, {} pixel(s) per output, {} channels: {}",
        e.polarization,
        e.nx,
        e.channels,
        if e.wavelengths_um.iter().all(|w| w.is_finite()) {
            e.wavelengths_um
                .iter()
                .map(|w| format!("{w:.3}"))
                .collect::<Vec<_>>()
                .join(", ")
                + " µm"
        } else {
            "wavelengths unknown (no OI_WAVELENGTH)".to_string()
        }
    );
    let mut by_baseline = String::new();
    for r in e.regions.iter().step_by(4) {
        let _ = write!(
            by_baseline,
            "{}→{}{} ",
            r.regname.split('-').next().unwrap_or(""),
            r.baseline,
            if r.sign < 0 { "(−)" } else { "" }
        );
    }
    let _ = writeln!(
        out,
        "  regions   {} rows; pairs: {}",
        e.regions.len(),
        by_baseline.trim_end()
    );
    if e.gaps.is_empty() {
        let _ = writeln!(out, "  TIME      no gaps");
    } else {
        let _ = writeln!(
            out,
            "  TIME      {} gap(s), the first at {:.3} s ({:.3} s long)",
            e.gaps.len(),
            e.gaps[0].time_s,
            e.gaps[0].length_s
        );
    }
    match e.opdc_rows {
        Some(n) => {
            let _ = writeln!(
                out,
                "  OPDC      {n} rows; columns {}",
                e.opdc_columns.join(", ")
            );
            if !e.opdc_missing_columns.is_empty() {
                let _ = writeln!(
                    out,
                    "            missing: {}",
                    e.opdc_missing_columns.join(", ")
                );
            }
        }
        None => {
            let _ = writeln!(
                out,
                "  OPDC      none (no recorded commands: POL cannot be computed)"
            );
        }
    }
}

/// Run `gravity-ft info`.
pub fn run(args: &InfoArgs, global: &Global) -> Result<()> {
    let path = &args.file;
    if !path.exists() {
        anyhow::bail!("{}: no such file", path.display());
    }
    let mcap = is_mcap(path);
    let mut incomplete = vec![];
    let (container, exposures) = if mcap {
        let night = NightLog::open(path)?;
        let chosen = match &args.exposure {
            Some(sel) => {
                let types: Vec<_> = night.exposures().iter().map(|e| e.dpr_type).collect();
                sel.resolve(path, &types)?
            }
            None => (0..night.exposures().len()).collect(),
        };
        let mut ex = vec![];
        for i in chosen {
            if let Some(what) = &night.exposures()[i].incomplete {
                incomplete.push(Incomplete {
                    index: i,
                    message: what.clone(),
                });
                continue;
            }
            let meta = ExposureMeta::of_night_exposure(path, &night.exposures()[i]);
            let mut rec = night.exposure(i)?;
            ex.push(summarise(i, &meta, &mut rec).with_context(|| format!("exposure {i}"))?);
        }
        ("MCAP night log", ex)
    } else {
        if let Some(sel) = &args.exposure {
            anyhow::bail!(
                "{}: --exposure {sel} is for night logs (.mcap); a FITS recording is one exposure",
                path.display()
            );
        }
        let mut rec = FitsRecording::open(path)?;
        let meta = ExposureMeta::new(
            ExposureSource {
                path: path.clone(),
                exposure: None,
            },
            rec.header(),
            rec.layout(),
            rec.n_frames(),
            None,
        );
        ("FITS (ESO layout)", vec![summarise(0, &meta, &mut rec)?])
    };
    let mut text = format!(
        "{}: {container}, {} exposure(s)\n",
        path.display(),
        exposures.len()
    );
    if mcap && args.exposure.is_none() {
        let _ = writeln!(
            text,
            "{:>3}  {:<40} {:<14} {:<23} {:>9} {:>7}  {:<15} target",
            "#", "identity", "role", "start (UTC)", "duration", "rate", "stations"
        );
        for e in &exposures {
            line(e, &mut text);
        }
        for e in &incomplete {
            let _ = writeln!(text, "{:>3}  {}", e.index, e.message);
        }
        let _ = writeln!(
            text,
            "(--exposure N, a list or type=TYPE describes exposures in full; --json gives all)"
        );
    } else {
        for e in &exposures {
            describe(e, &mut text);
        }
        for e in &incomplete {
            let _ = writeln!(text, "exposure {}: {}", e.index, e.message);
        }
    }
    output::human(&text);
    if global.json {
        output::json(&Summary {
            command: "info",
            file: path.clone(),
            container,
            exposures,
            incomplete,
        })?;
    }
    Ok(())
}
