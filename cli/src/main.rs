//! `gravity-ft`: the command-line tool of the GRAVITY fringe-tracker toolkit (DESIGN.md §1).
//!
//! A thin layer over the `gravity-ft` library: argument parsing (clap derive), one function per
//! subcommand in [`cmd`], and the output policy of DESIGN.md §7 in [`output`] — with `--json` a
//! machine-readable summary on stdout, human-readable text always on stderr, errors with their
//! context and a non-zero exit status, never a panic.
//!
//! Subcommands: `replay` (the main job: recorded frames through the core, DESIGN.md §1), `info` (what a recording contains), `extract` (night-log exposures to FITS), `calibrate`, `identify-piezo`, `fit-atmosphere`, `simulate` (exposures and night logs with
//! truth, DESIGN.md §6), `sensitivity` (photon budget and fringe S/N, paper Sect. "sec:results",
//! subsections "Sensitivity" and "Signal-to-noise ratio", and Sect. "sec:conclusion"). To add one:
//! a module in `cmd/` with an `Args` struct and a `run(&Args, &Global) -> anyhow::Result<()>`, and
//! a variant of [`Command`]. Where a subcommand writes products (`replay`, `fit-atmosphere`,
//! `identify-piezo`), the work is a job of `gravity_ft::products`, which a batch runs too: the
//! module maps its flags onto the job and prints the summary the job returns.

// As in the library: products index parallel per-baseline arrays by the paper's subscripts.
#![allow(clippy::needless_range_loop)]

mod cmd;
mod output;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Offline analysis tools for the VLTI GRAVITY fringe tracker (Lacour et al. 2019).
#[derive(Debug, Parser)]
#[command(name = "gravity-ft", version, propagate_version = true)]
struct Cli {
    /// Print a machine-readable JSON summary on stdout (human-readable text always goes to stderr).
    #[arg(long, global = true)]
    json: bool,

    #[command(subcommand)]
    command: Command,
}

/// Options shared by every subcommand.
#[derive(Debug, Clone, Copy)]
pub struct Global {
    /// `--json`: the summary goes to stdout as JSON.
    pub json: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Photons per telescope and expected fringe S/N for a K magnitude, or the K magnitude giving
    /// a number of photons per coherence time.
    #[command(long_about = cmd::sensitivity::LONG_ABOUT)]
    Sensitivity(cmd::sensitivity::SensitivityArgs),
    /// What a recording or night log contains: type, rate, frames, regions, wavelengths, gaps.
    Info(cmd::info::InfoArgs),
    /// Identify the piezo (PIEZOTF) or delay-line (VLTITF) FIR of each beam: taps, gain, delay, Bode.
    #[command(long_about = cmd::identify_piezo::LONG_ABOUT)]
    IdentifyPiezo(cmd::identify_piezo::IdentifyPiezoArgs),
    /// Simulate an exposure (FITS) or a night log (MCAP) through the real-time core, with truth.
    #[command(long_about = cmd::simulate::LONG_ABOUT)]
    Simulate(cmd::simulate::SimulateArgs),
    /// A night, a folder or an archive in one command: calibrations, replays, fits, manifest;
    /// resumable, parallel, sharded.
    #[command(long_about = cmd::batch::LONG_ABOUT)]
    Batch(cmd::batch::BatchArgs),
    /// Tables and the paper's results figures over batch outputs: exposures, baselines,
    /// triangles, nights; photons vs K, S/N vs photons, residual vs S/N; report.html.
    #[cfg(feature = "report")]
    #[command(long_about = cmd::report::LONG_ABOUT)]
    Report(cmd::report::ReportArgs),
    /// Write exposures of a night log as ESO-layout FITS recordings.
    #[command(long_about = cmd::extract::LONG_ABOUT)]
    Extract(cmd::extract::ExtractArgs),
    /// V2PM and P2VM from a calibration set (DARK, 4 FLATs, 6 P2VM scans, optional WAVE).
    #[command(long_about = cmd::calibrate::LONG_ABOUT)]
    Calibrate(cmd::calibrate::CalibrateArgs),
    /// Fit the AR(30) atmosphere model and the asymptotic Kalman gain of each baseline.
    #[command(long_about = cmd::fit_atmosphere::LONG_ABOUT)]
    FitAtmosphere(cmd::fit_atmosphere::FitAtmosphereArgs),
    /// Replay a recording through the real-time core: POL, PSDs, residual tables, π-debiased
    /// visibilities, plots.
    #[command(long_about = cmd::replay::LONG_ABOUT)]
    Replay(cmd::replay::ReplayArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let global = Global { json: cli.json };
    // `replay` and `batch` install their own handler (the same removal, their own message).
    if !matches!(cli.command, Command::Replay(_) | Command::Batch(_)) {
        output::remove_partial_products_on_interrupt();
    }
    let result = match &cli.command {
        Command::Sensitivity(args) => cmd::sensitivity::run(args, &global),
        Command::Simulate(args) => cmd::simulate::run_cmd(args, &global),
        Command::Info(args) => cmd::info::run(args, &global),
        Command::Calibrate(args) => cmd::calibrate::run(args, &global),
        Command::Extract(args) => cmd::extract::run(args, &global),
        #[cfg(feature = "report")]
        Command::Report(args) => cmd::report::run_cmd(args, &global),
        Command::Batch(args) => match cmd::batch::run(args, &global) {
            Ok(true) => Ok(()),
            Ok(false) => return ExitCode::from(cmd::batch::EXIT_SOME_FAILED),
            Err(e) => Err(e),
        },
        Command::IdentifyPiezo(args) => cmd::identify_piezo::run(args, &global),
        Command::FitAtmosphere(args) => cmd::fit_atmosphere::run(args, &global),
        Command::Replay(args) => cmd::replay::run(args, &global),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            output::error(&e);
            ExitCode::FAILURE
        }
    }
}
