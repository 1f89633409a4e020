//! `gravity-ft simulate archive -o DIR`: the nights of [`gravity_ft::sim::archive::plan_archive`]
//! written as MCAP night logs (`DIR/<night>.mcap`, truth `DIR/<night>.truth.fits`) or folders
//! of FITS exposures named like ESO ARCFILEs (`DIR/<night>/GRAVI.<start>.fits`, truth
//! `GRAVI.<start>.truth.fits`), with `DIR/archive.json` describing every file (the plan, the
//! file of each exposure, its frames and tracking fraction, its fault).
//!
//! Every file goes through the atomic writers (temporary file, then rename); the faults are
//! applied to finished files. A fault exposure in MCAP format is a night log of its own
//! (`DIR/GRAVI.<start>.mcap`), so that the damage does not hide the rest of its night.

use super::simulate::{
    fits_exposure, night_exposure, tracking_fraction, write_night_truth, ArchiveFormat,
    SimulateArgs,
};
use crate::{output, Global};
use anyhow::{bail, Context, Result};
use gravity_ft::io::mcap::NightLogWriter;
use gravity_ft::sim::archive::{
    apply_fault, plan_archive, rate_thresholds, ArchiveOptions, ExposurePlan, Fault,
};
use gravity_ft::sim::scenario::TelescopeKind;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

fn rel(dir: &Path, p: &Path) -> String {
    p.strip_prefix(dir).unwrap_or(p).display().to_string()
}

fn exposure_json(e: &ExposurePlan, extra: Value) -> Result<Value> {
    let mut v = serde_json::to_value(e)?;
    if let (Value::Object(m), Value::Object(x)) = (&mut v, extra) {
        m.extend(x);
    }
    Ok(v)
}

/// Run `gravity-ft simulate archive`.
pub fn run(args: &SimulateArgs, global: &Global) -> Result<()> {
    let dir = &args.output;
    if dir.is_file() {
        bail!(
            "{} is a file; archive writes a folder (-o DIR)",
            dir.display()
        );
    }
    if dir.is_dir()
        && std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .next()
            .is_some()
        && !args.force
    {
        bail!(
            "{} exists and is not empty; use --force to write into it",
            dir.display()
        );
    }
    if args.nights == 0 {
        bail!("--nights 0: at least one night");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut opts = ArchiveOptions {
        nights: args.nights,
        observations_per_night: args.observations_per_night,
        faults: args.faults,
        ..ArchiveOptions::default()
    };
    if let Some(d) = args.duration {
        opts.observation_duration_s = (d, d);
    }
    let plan = plan_archive(&opts, args.seed);
    let started = std::time::Instant::now();
    let mut nights_json = vec![];
    let mut text = format!("gravity-ft simulate archive: {}\n", dir.display());
    for night in &plan.nights {
        let mut exposures_json = vec![];
        let (night_file, night_truth) = match args.format {
            ArchiveFormat::Mcap => (
                dir.join(format!("{}.mcap", night.name)),
                dir.join(format!("{}.truth.fits", night.name)),
            ),
            ArchiveFormat::Fits => (dir.join(&night.name), dir.join(&night.name)),
        };
        let mut writer = match args.format {
            ArchiveFormat::Mcap => Some(NightLogWriter::create(&night_file, args.force)?),
            ArchiveFormat::Fits => {
                std::fs::create_dir_all(&night_file)?;
                None
            }
        };
        let mut truths = vec![];
        let mut in_log = 0usize;
        for e in &night.exposures {
            let cfg = e.sim_config(night.telescope);
            let start = e.start_time();
            let stem = start.arcfile_stem();
            let label = format!("{} {} {}", night.name, e.label, e.index);
            let (file, truth, exposure_in_file, opdc) = match (&mut writer, e.fault) {
                (Some(w), fault) => {
                    // A damaged exposure is a one-exposure night log of its own (damaged
                    // below), so that the rest of its night stays readable.
                    let own_file = dir.join(format!("{stem}.mcap"));
                    let mut own = match fault {
                        Some(_) => Some(NightLogWriter::create(&own_file, args.force)?),
                        None => None,
                    };
                    let (opdc, t) = night_exposure(
                        own.as_mut().unwrap_or(w),
                        e.scenario,
                        &cfg,
                        e.seed,
                        args.instrument_seed,
                        start,
                        args.quiet,
                        &label,
                    )?;
                    match own {
                        Some(own) => {
                            own.finish()?;
                            let tp = dir.join(format!("{stem}.truth.fits"));
                            write_night_truth(&tp, &[t], args.force)?;
                            (own_file, tp, Some(0), opdc)
                        }
                        None => {
                            truths.push(t);
                            in_log += 1;
                            (
                                night_file.clone(),
                                night_truth.clone(),
                                Some(in_log - 1),
                                opdc,
                            )
                        }
                    }
                }
                (None, _) => {
                    let f = night_file.join(format!("{stem}.fits"));
                    let tp = night_file.join(format!("{stem}.truth.fits"));
                    let opdc = fits_exposure(
                        &f,
                        &tp,
                        e.scenario,
                        &cfg,
                        e.seed,
                        args.instrument_seed,
                        start,
                        args.force,
                        args.quiet,
                    )?;
                    (f, tp, None, opdc)
                }
            };
            if let Some(fault) = e.fault {
                apply_fault(&file, fault, e.seed)
                    .with_context(|| format!("damaging {}", file.display()))?;
            }
            exposures_json.push(exposure_json(
                e,
                json!({
                    "file": rel(dir, &file),
                    "exposure_in_file": exposure_in_file,
                    "truth": rel(dir, &truth),
                    "frames": opdc.len(),
                    "tracking_fraction": tracking_fraction(&opdc),
                }),
            )?);
        }
        if let Some(w) = writer {
            w.finish()?;
            write_night_truth(&night_truth, &truths, args.force)?;
        }
        let n_obs = night
            .exposures
            .iter()
            .filter(|e| e.label == "OBJECT")
            .count();
        text.push_str(&format!(
            "  night {} ({:?}, {}): {} exposures, {} observations{}\n",
            night.name,
            night.telescope,
            night.stations.join("-"),
            night.exposures.len(),
            n_obs,
            if night.calibrations_missing {
                ", calibrations missing"
            } else {
                ""
            }
        ));
        for e in night.exposures.iter().filter(|e| e.label == "OBJECT") {
            text.push_str(&format!(
                "    {} {:>14} K = {:5.2} at {:3.0} Hz, τ0 {:4.1} ms, {}{}\n",
                e.start,
                e.object.as_ref().map(|o| o.name.as_str()).unwrap_or(""),
                e.kmag.unwrap_or(f64::NAN),
                e.rate_hz,
                e.tau0_ms.unwrap_or(f64::NAN),
                match &e.target {
                    Some(gravity_ft::sim::scenario::Target::Binary { .. }) => "binary",
                    _ => "point",
                },
                match e.fault {
                    Some(Fault::Truncated) => " (truncated file)",
                    Some(Fault::Corrupt) => " (corrupt file)",
                    None => "",
                }
            ));
        }
        let mut nj = serde_json::to_value(night)?;
        if let Value::Object(m) = &mut nj {
            m.insert("exposures".into(), Value::Array(exposures_json));
            m.insert(
                "file".into(),
                json!(match args.format {
                    ArchiveFormat::Mcap => rel(dir, &night_file),
                    ArchiveFormat::Fits => format!("{}/", rel(dir, &night_file)),
                }),
            );
            m.insert("truth".into(), json!(rel(dir, &night_truth)));
        }
        nights_json.push(nj);
    }
    let thresholds = |k: TelescopeKind| {
        let [a, b] = rate_thresholds(k);
        json!({ "909_to_303": a, "303_to_97": b })
    };
    let manifest = json!({
        "command": "simulate archive",
        "version": env!("CARGO_PKG_VERSION"),
        "format": args.format,
        "seed": plan.seed,
        "instrument_seed": args.instrument_seed,
        "options": plan.options,
        "rate_snr_threshold": plan.rate_snr_threshold,
        "rate_thresholds_kmag": { "AT": thresholds(TelescopeKind::AT), "UT": thresholds(TelescopeKind::UT) },
        "nights": nights_json,
    });
    let path: PathBuf = dir.join("archive.json");
    gravity_ft::io::atomic::write_bytes(
        &path,
        (serde_json::to_string_pretty(&manifest)? + "\n").as_bytes(),
        true,
    )?;
    text.push_str(&format!(
        "  {} written in {:.1} s\n",
        path.display(),
        started.elapsed().as_secs_f64()
    ));
    output::human(&text);
    if global.json {
        output::json(&manifest)?;
    }
    Ok(())
}
