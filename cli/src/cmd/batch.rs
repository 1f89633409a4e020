//! `gravity-ft batch`: a night, a folder or an archive in one command (DESIGN.md §1 item 5,
//! §11 "Batch"). The work is `gravity_ft::batch::run::run`; this module maps flags, shows
//! progress and sets the exit status.

use crate::{output, Global};
use anyhow::{Context, Result};
use clap::Args;
use gravity_ft::batch::run::{run as run_batch, BatchOptions, Progress};
use gravity_ft::batch::shard::Shard;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Exit status when some exposures failed (the others are done; 1 is a batch that could not
/// run at all, 2 a usage error).
pub const EXIT_SOME_FAILED: u8 = 3;

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Reduce night logs (.mcap), FITS exposures and folders of them (walked recursively) in one \
command. Exposures are classified by ESO DPR TYPE and shutters and grouped into calibration \
sets per night (the date of its evening, DATE-OBS - 12 h) and setup (rate, channels, \
polarization, pixels per output, stations). For each set: calibrate (DARK, 4 FLAT, 6 P2VM, \
WAVE when present) and identify-piezo (the nearest PIEZOTF). For each OBJECT: replay with the \
nearest complete set of its setup in its night (the nearest SKY as its background), \
fit-atmosphere on its POL (the window shortened to the exposure when shorter), and with \
--with-ar a second replay through the fitted model in with-ar/.

Output: OUT/<night>/calib/<set>/ (p2vm.fits, piezo.fits), OUT/<night>/<exposure id>/ (replay's \
OUTDIR, ar.fits, with-ar/), OUT/manifest.json and OUT/manifest.parquet (every exposure: status \
done / skipped / failed with the reason, identity, input checksums, configuration hash, \
products, wall time).

Resumable: an exposure whose products record the same input checksums and configuration hash \
is not redone, so a killed batch run again does only what is missing. Batches sharing one OUT \
(on one host or several) take a lock per exposure and per set, with a heartbeat; a lock is \
taken over when its heartbeat is older than --lock-timeout or its process is gone.

Sharded: --shard i/n does the i-th of n parts (0-based); in a Slurm job array the shard comes \
from SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN of SLURM_ARRAY_TASK_COUNT, in a Kubernetes \
Indexed Job from JOB_COMPLETION_INDEX with --shards N. Each shard writes \
manifest-shard-I-of-N.*; together they are the whole batch's manifest. See docs/batch.md.

Exit status: 0 when nothing failed (skipped exposures are reported, not failures), 3 when \
some exposures failed (a count on stderr), 1 when the batch could not run.

Example:
    gravity-ft batch nights/ -o reduced --jobs 2";

/// Flags of `gravity-ft batch`.
#[derive(Debug, Args)]
pub struct BatchArgs {
    /// Night logs (.mcap), FITS exposures, folders of them
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// Output directory (created; its parent must exist)
    #[arg(short, long, value_name = "OUT")]
    pub output: PathBuf,
    /// Exposures reduced at once [default: the number of cores]
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
    /// This process's part, i/n (0-based) [default: from the scheduler's environment, else 0/1]
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
    /// Number of shards of a Kubernetes Indexed Job (its completions; with JOB_COMPLETION_INDEX)
    #[arg(long, value_name = "N")]
    pub shards: Option<usize>,
    /// P2VM for every observation instead of the night's calibration sets
    #[arg(long, value_name = "FILE")]
    pub p2vm: Option<PathBuf>,
    /// Piezo model for every observation instead of the night's PIEZOTFs
    #[arg(long, value_name = "FILE")]
    pub piezo: Option<PathBuf>,
    /// Also replay each observation through the AR(30) model fitted on it (OUTDIR/with-ar/)
    #[arg(long)]
    pub with_ar: bool,
    /// Core configuration (TOML) for the replays
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Detector gain (ADU/e⁻) instead of ESO INS DET3 GAIN
    #[arg(long, value_name = "ADU_PER_E")]
    pub gain: Option<f64>,
    /// Tables of each replay: `minimal` leaves out the per-DIT telemetry table
    #[arg(long, value_enum, default_value_t = crate::cmd::replay::TablesArg::Full)]
    pub tables: crate::cmd::replay::TablesArg,
    /// Do not draw the plots
    #[arg(long)]
    pub no_plots: bool,
    /// Take over a lock whose heartbeat is older than this (seconds)
    #[arg(long, value_name = "S", default_value_t = 600.0)]
    pub lock_timeout: f64,
    /// No progress bar
    #[arg(short, long)]
    pub quiet: bool,
}

/// Run the subcommand; `Ok(false)` when some exposures failed.
pub fn run(args: &BatchArgs, global: &Global) -> Result<bool> {
    let shard = match args.shard {
        Some(s) => s,
        None => match Shard::from_env(|k| std::env::var(k).ok(), args.shards)
            .map_err(anyhow::Error::msg)?
        {
            Some(s) => s,
            // --shards without the index it goes with would make every pod do everything.
            None if args.shards.is_some() => anyhow::bail!(
                "--shards is for a Kubernetes Indexed Job, whose JOB_COMPLETION_INDEX is not \
                 set here: give --shard i/n"
            ),
            None => Shard::ALL,
        },
    };
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    anyhow::ensure!(jobs >= 1, "--jobs must be at least 1");
    anyhow::ensure!(
        args.lock_timeout.is_finite() && args.lock_timeout > 0.0,
        "--lock-timeout must be a positive number of seconds"
    );
    // Units being written are removed; locks left behind name this process, gone, so the next
    // batch on this host takes them over at once.
    let _ = ctrlc::set_handler(|| {
        let interruption = gravity_ft::products::staging::remove_all_live();
        let _files = gravity_ft::io::atomic::remove_all_live();
        output::human(&format!(
            "interrupted: {} unit(s) in progress removed; run the same command again to resume\n",
            interruption.removed().len()
        ));
        std::process::exit(130);
    });
    let opts = BatchOptions {
        inputs: args.inputs.clone(),
        output: args.output.clone(),
        jobs,
        shard,
        p2vm: args.p2vm.clone(),
        piezo: args.piezo.clone(),
        with_ar: args.with_ar,
        config: args.config.clone(),
        gain: args.gain,
        plots: !args.no_plots,
        tables: args.tables.into(),
        lock_timeout: Duration::from_secs_f64(args.lock_timeout),
        command_line: std::env::args().collect(),
    };
    let pb = if args.quiet {
        ProgressBar::hidden()
    } else {
        let pb = ProgressBar::new(0);
        pb.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} units {msg} [{elapsed}]")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        pb.enable_steady_tick(Duration::from_millis(500));
        pb
    };
    let started = Instant::now();
    let dits = AtomicUsize::new(0);
    let report = run_batch(&opts, &|p| match p {
        Progress::Planned { units } => pb.set_length(units as u64),
        Progress::Finished { name, dits: d } => {
            let total = dits.fetch_add(d, Ordering::Relaxed) + d;
            pb.inc(1);
            pb.set_message(format!(
                "{:.0} DIT/s, last {name}",
                total as f64 / started.elapsed().as_secs_f64().max(1e-9)
            ));
        }
    })
    .with_context(|| format!("batch into {}", args.output.display()))?;
    pb.finish_and_clear();
    let mut text = format!(
        "gravity-ft batch (shard {}): {} done, {} skipped, {} failed; {} done by this run, \
         {} DITs in {:.1} s ({:.0} DIT/s); manifest {}\n",
        report.shard,
        report.done,
        report.skipped,
        report.failed,
        report.ran,
        report.dits,
        report.wall_s,
        report.dits as f64 / report.wall_s.max(1e-9),
        report
            .manifest_files
            .first()
            .map(|p| p.display().to_string())
            .unwrap_or_default()
    );
    for e in report
        .manifest
        .entries
        .iter()
        .filter(|e| e.status == gravity_ft::batch::manifest::Status::Failed)
    {
        text.push_str(&format!(
            "  failed {} ({}): {}\n",
            e.identity,
            e.path.display(),
            e.message
        ));
    }
    if report.manifest.entries.is_empty() {
        text.push_str(&format!(
            "note: no exposure found in {} (night logs .mcap, FITS .fits, folders of them)\n",
            args.inputs
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    output::human(&text);
    if global.json {
        output::json(&report)?;
    }
    if report.failed > 0 {
        eprintln!(
            "{} of {} exposures failed",
            report.failed,
            report.manifest.entries.len()
        );
    }
    Ok(report.failed == 0)
}
