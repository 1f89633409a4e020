//! `gravity-ft extract`: exposures of a night log written as ESO-layout FITS recordings, which
//! every subcommand then reads as it reads `simulate`'s (issue #15 "Night logs everywhere").

use crate::{output, Global};
use anyhow::{bail, Context, Result};
use clap::Args;
use gravity_ft::io::fits::write_recording;
use gravity_ft::io::{is_mcap, selection, ExposureSelection};
use gravity_ft::sim::truth;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Write exposures of a night log (.mcap) as FITS recordings in the ESO layout (primary header, \
IMAGING_DETECTOR_FT, OI_WAVELENGTH, IMAGING_DATA_FT with float pixels, OPDC, ARRAY_GEOMETRY), \
which calibrate, identify-piezo, replay and fit-atmosphere read as they read simulate's.

--exposure selects: an index (3), a list or range (0-11, 1,4,7-9) or a DPR TYPE (type=P2VM); \
without it, every exposure. One exposure goes to -o FILE.fits; several go into -o DIR (created), \
named by their ARCFILE keyword when they have one, else NIGHT.KK.TYPE.fits. When the night's \
truth file (NIGHT.truth.fits, as simulate writes it) is next to the log, each exposure's truth \
tables are written next to it as FILE.truth.fits.

Examples:
    gravity-ft extract night.mcap --exposure 13 -o obs.fits
    gravity-ft extract night.mcap --exposure type=P2VM -o p2vm/";

/// Flags of `gravity-ft extract`.
#[derive(Debug, Args)]
pub struct ExtractArgs {
    /// The night log (.mcap)
    pub night: PathBuf,
    /// Exposures: an index, a list or range (0-11), or type=P2VM [default: all]
    #[arg(long, value_name = "SELECTION")]
    pub exposure: Option<ExposureSelection>,
    /// Output: FILE.fits for one exposure, a directory for several
    #[arg(short, long, value_name = "FILE|DIR")]
    pub output: PathBuf,
    /// Overwrite existing files
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Serialize)]
struct Written {
    exposure: usize,
    dpr_type: String,
    frames: usize,
    file: PathBuf,
    truth: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct Summary {
    command: &'static str,
    night: PathBuf,
    exposures: Vec<Written>,
}

/// The file name of exposure `k` of the night `night` in a directory of several.
fn file_name(night: &Path, k: usize, header: &gravity_ft::io::Header) -> String {
    if let Some(a) = header.string("ARCFILE").map(str::trim).filter(|a| {
        // A name, not a path: an ARCFILE keyword must not write outside the directory.
        !a.is_empty() && !a.contains('/') && !a.contains('\\') && *a != "." && *a != ".."
    }) {
        return if a.to_ascii_lowercase().ends_with(".fits") {
            a.to_string()
        } else {
            format!("{a}.fits")
        };
    }
    let stem = night
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "night".into());
    let kind = header.dpr_type().map_or("UNKNOWN", |t| t.as_str());
    format!("{stem}.{k:02}.{kind}.fits")
}

/// Run the subcommand.
pub fn run(args: &ExtractArgs, global: &Global) -> Result<()> {
    if !is_mcap(&args.night) {
        bail!(
            "{}: extract reads night logs (.mcap); a FITS recording is already one exposure",
            args.night.display()
        );
    }
    let sources = selection::expand(std::slice::from_ref(&args.night), args.exposure.as_ref())?;
    if sources.is_empty() {
        bail!(
            "{}: --exposure {} selects no exposure",
            args.night.display(),
            args.exposure
                .as_ref()
                .map(|s| s.to_string())
                .unwrap_or_default()
        );
    }
    let single_file = args
        .output
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("fits"));
    if single_file && sources.len() > 1 {
        bail!(
            "{} exposures selected: give -o a directory, not {}",
            sources.len(),
            args.output.display()
        );
    }
    if !single_file {
        std::fs::create_dir_all(&args.output)
            .with_context(|| format!("creating {}", args.output.display()))?;
    }
    let night_truth = super::simulate::default_truth_path(&args.night);
    let night_truth = night_truth.is_file().then_some(night_truth);
    let mut written = vec![];
    for src in &sources {
        let k = src.exposure.expect("a night log's exposure");
        let mut rec = src.open().with_context(|| format!("opening {src}"))?;
        let path = if single_file {
            args.output.clone()
        } else {
            args.output.join(file_name(&args.night, k, rec.header()))
        };
        if written.iter().any(|w: &Written| w.file == path) {
            bail!("two exposures would both be written to {}", path.display());
        }
        let frames = write_recording(rec.as_mut(), &path, args.force)
            .with_context(|| format!("writing {src} to {}", path.display()))?;
        let truth = match &night_truth {
            Some(t) if truth::has_exposure(t, k) => {
                let out = super::simulate::default_truth_path(&path);
                truth::extract_exposure(t, k, rec.header(), &out, args.force)
                    .with_context(|| format!("writing {}", out.display()))?;
                Some(out)
            }
            _ => None,
        };
        written.push(Written {
            exposure: k,
            dpr_type: rec
                .header()
                .dpr_type()
                .map_or("(none)".into(), |t| t.to_string()),
            frames,
            file: path,
            truth,
        });
    }
    let mut text = format!(
        "gravity-ft extract: {} exposure(s) of {}\n",
        written.len(),
        args.night.display()
    );
    for w in &written {
        text.push_str(&format!(
            "  {:>3} {:8} {:>7} frames → {}{}\n",
            w.exposure,
            w.dpr_type,
            w.frames,
            w.file.display(),
            w.truth
                .as_ref()
                .map(|t| format!(" (truth {})", t.display()))
                .unwrap_or_default()
        ));
    }
    output::human(&text);
    if global.json {
        output::json(&Summary {
            command: "extract",
            night: args.night.clone(),
            exposures: written,
        })?;
    }
    Ok(())
}
