//! `gravity-ft report`: a batch's (or an archive's) tables and the paper's results figures
//! (`gravity_ft::report`, issue "report").

use crate::{output, Global};
use anyhow::{Context, Result};
use clap::Args;
use gravity_ft::report::{run, ReportJob};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Tables and figures over one or more `gravity-ft batch` outputs (shards of one batch are merged; \
an exposure several manifests list is taken once, done before skipped before failed), into the \
folder REPORT:

  exposures.parquet   one row per OBJECT exposure of the manifests: identity, night, target, \
RA/DEC, telescope, stations, rate, DIT, duration, K magnitude (ESO FT ROBJ MAG), photons per \
telescope per DIT and per second (the replay's flux estimates over the gain), tracking, jumps, \
residual, QC flags, status and the manifest's message
  baselines.parquet   one row per exposure and baseline: the replay's baselines table with the \
exposure's telescope, rate, K, MJD and photons joined, and the mean V²
  triangles.parquet   closure phases per exposure and triangle (vis.oifits)
  nights.parquet      per night and baseline: exposures, median residual and S/N, tracking, jumps
  plots/              photons_vs_k.png (Fig. \"fig:Photons\", with the 1 % transmission line), \
snr_vs_photons.png (Fig. \"fig:SNR\", theory per rate), residual_vs_snr.png (Fig. \
\"fig:OPDrms_snr\", with λ0/(2π S/N)), night_<night>.png (residual, S/N, tracking through the night)
  report.html         one self-contained page: the figures and the exposures' table with QC flags
  report.json         what --json prints

The tables are built with polars; docs/report.md shows DuckDB and polars queries over them and \
over the batch's own tables.

Examples:
    gravity-ft batch archive/ -o out/ && gravity-ft report out/ -o report/
    gravity-ft report out-shard0/ out-shard1/ -o report/ --force";

/// Flags of `gravity-ft report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Batch outputs (`gravity-ft batch -o OUT`)
    #[arg(required = true, value_name = "OUT")]
    pub inputs: Vec<PathBuf>,
    /// The report folder
    #[arg(short, long, value_name = "REPORT")]
    pub output: PathBuf,
    /// Replace an earlier report
    #[arg(long)]
    pub force: bool,
    /// No progress bar
    #[arg(short, long)]
    pub quiet: bool,
}

/// Run `gravity-ft report`.
pub fn run_cmd(args: &ReportArgs, global: &Global) -> Result<()> {
    let mut job = ReportJob::new(args.inputs.clone(), args.output.clone());
    job.force = args.force;
    let pb = if args.quiet {
        ProgressBar::hidden()
    } else {
        let pb = ProgressBar::new(0);
        pb.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} exposures [{elapsed}]")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        pb
    };
    let summary = run(&job, &mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })
    .with_context(|| format!("report into {}", args.output.display()))?;
    pb.finish_and_clear();
    if global.json {
        output::json(&summary)?;
    }
    let mut text = format!(
        "{} OBJECT exposures over {} nights: {} replayed, {} skipped, {} failed, {} flagged\n",
        summary.exposures,
        summary.nights.len(),
        summary.done,
        summary.skipped,
        summary.failed,
        summary.flagged
    );
    for n in &summary.notes {
        text.push_str(&format!("note: {n}\n"));
    }
    text.push_str(&format!(
        "report in {} (open {}/report.html)",
        args.output.display(),
        args.output.display()
    ));
    output::human(&text);
    Ok(())
}
