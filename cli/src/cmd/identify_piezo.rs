//! `gravity-ft identify-piezo`: the 5-tap piezo FIR of every beam from a PIEZOTF recording (or
//! the delay-line FIR from a VLTITF one), fitted jointly over the six baselines as the ESO
//! pipeline does (DESIGN.md §5; the paper's Table "tb:gain" and Fig. "fig:bode"). The numerics
//! are in `gravity_ft::ident::piezo_fit`, the product and its plots in
//! `gravity_ft::products::piezo`; this module maps the flags onto a job and prints the summary.

use crate::{output, Global};
use anyhow::Result;
use clap::Args;
use gravity_ft::ident::piezo_fit::{DEFAULT_HIGHPASS_LEN, DEFAULT_LAMBDA0_UM, DEFAULT_ORDER};
use gravity_ft::products::piezo::PiezoJob;
use std::path::PathBuf;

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
    /// Exposure of a night log: an index (0-based), or a selection naming one (type=PIEZOTF)
    #[arg(long, value_name = "N")]
    pub exposure: Option<gravity_ft::io::ExposureSelection>,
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

impl IdentifyPiezoArgs {
    /// The library's job for these flags (a night log's exposure resolved: a selection naming
    /// several is an error pointing to `batch`).
    pub fn job(&self) -> anyhow::Result<PiezoJob> {
        let exposure = match &self.exposure {
            Some(sel) => gravity_ft::io::selection::select_one(&self.file, Some(sel))?,
            None => None,
        };
        Ok(PiezoJob {
            file: self.file.clone(),
            output: self.output.clone(),
            exposure,
            order: self.order,
            highpass: self.highpass,
            lambda0_um: self.lambda0_um,
            rate: self.rate,
            bode_step: self.bode_step,
            plot: self.plot.clone(),
            plots: !self.no_plot,
            from_pixels: self.from_pixels,
            p2vm: self.p2vm.clone(),
            force: self.force,
            command_line: std::env::args().collect(),
        })
    }
}

/// Run `gravity-ft identify-piezo`.
pub fn run(args: &IdentifyPiezoArgs, global: &Global) -> Result<()> {
    let summary = gravity_ft::products::piezo::run(&args.job()?)?;
    output::human(&summary.human_text());
    if global.json {
        output::json(&summary)?;
    }
    Ok(())
}
