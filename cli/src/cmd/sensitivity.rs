//! `gravity-ft sensitivity`: photon budget and expected fringe S/N (paper Sect. "sec:results",
//! subsections "Sensitivity" and "Signal-to-noise ratio"; the one-photon-per-coherence-time limit
//! of Sect. "sec:conclusion"). The physics is in `gravity_ft::sensitivity`; this module only maps
//! flags to [`SensitivityParams`] (units converted here: ms → s) and formats the result.

use crate::{output, Global};
use anyhow::Result;
use clap::{ArgGroup, Args, ValueEnum};
use gravity_ft::sensitivity::{
    evaluate, k_for_photons, SensitivityError, SensitivityParams, SensitivityResult,
    SigmaSkySource, Telescope,
};
use serde::Serialize;
use std::fmt::Write as _;

/// `--help` text of the subcommand.
pub const LONG_ABOUT: &str = "\
Photons per telescope and expected fringe S/N for a K magnitude, or (--photons-per-tau0) the K \
magnitude that gives a number of detected photons per telescope per coherence time.

Photon budget: 2MASS Ks zero point (Cohen et al. 2003, 4.283e-10 W m-2 um-1), flat in F_lambda, \
integrated over the band; unobscured 8 m (UT) or 1.8 m (AT) aperture; the throughput counts \
detected photo-electrons and by default includes the 50 % on-axis beam splitter.

S/N per baseline per DIT = 1/sqrt(Var Phi) of the real-time estimator (paper Eq. \"eq:varPhi\") for \
an ideal ABCD combiner, each beam split over its 3 baselines and 4 outputs:
    S/N = V N / sqrt(3 (F2 N + Np (sigma_sky/gain)^2)),   Np = 36 pixels per telescope,
N detected photons per telescope per DIT. Photon-noise only: V sqrt(N/(3 F2)).

Examples:
    gravity-ft sensitivity --kmag 10 --telescope ut --rate 909
    gravity-ft sensitivity --kmag 8 --telescope at --rate 303 --tau0-ms 5 --json
    gravity-ft sensitivity --photons-per-tau0 1            # K = 17.45, the paper's 17.5";

/// Telescope type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TelescopeArg {
    /// Unit Telescope, 8 m (unobscured)
    Ut,
    /// Auxiliary Telescope, 1.8 m
    At,
}

impl From<TelescopeArg> for Telescope {
    fn from(t: TelescopeArg) -> Self {
        match t {
            TelescopeArg::Ut => Telescope::Ut,
            TelescopeArg::At => Telescope::At,
        }
    }
}

/// Flags of `gravity-ft sensitivity`. Numeric flags accept negative numbers so that the library's
/// range checks, not the argument parser, explain what is wrong with them.
#[derive(Debug, Args)]
#[command(group(ArgGroup::new("query").required(true).args(["kmag", "photons_per_tau0"])))]
pub struct SensitivityArgs {
    /// K magnitude of the fringe-tracking star (mag)
    #[arg(long, value_name = "MAG", allow_negative_numbers = true)]
    pub kmag: Option<f64>,

    /// Instead of --kmag: detected photons per telescope per coherence time; prints the K
    /// magnitude that gives them (1 = the paper's "ultimate sensitivity")
    #[arg(long, value_name = "PHOTONS", allow_negative_numbers = true)]
    pub photons_per_tau0: Option<f64>,

    /// Telescope type
    #[arg(long, value_enum, value_name = "TYPE", default_value_t = TelescopeArg::Ut, ignore_case = true)]
    pub telescope: TelescopeArg,

    /// FT frame rate (Hz); GRAVITY runs at 909, 303 or 97 Hz, any rate is accepted
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 909.0,
        allow_negative_numbers = true
    )]
    pub rate: f64,

    /// Detector integration time (ms) [default: the frame period, 1000/rate]
    #[arg(long, value_name = "MS", allow_negative_numbers = true)]
    pub dit_ms: Option<f64>,

    /// Throughput from the telescope to detected photo-electrons, as a fraction (0.01 = 1 %);
    /// on-axis it includes the 50 % beam splitter
    #[arg(
        long,
        value_name = "FRACTION",
        default_value_t = 0.01,
        allow_negative_numbers = true
    )]
    pub throughput: f64,

    /// On-axis (single-field) mode, the default: the 50 % beam splitter is part of --throughput
    #[arg(long, conflicts_with = "off_axis")]
    pub on_axis: bool,

    /// Off-axis (dual-field) mode: the FT star is not split, the throughput given is doubled
    #[arg(long)]
    pub off_axis: bool,

    /// Atmospheric coherence time τ0 (ms)
    #[arg(
        long,
        value_name = "MS",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    pub tau0_ms: f64,

    /// Fringe visibility (contrast) V, 0 < V ≤ 1: object × instrument × loss within a DIT
    #[arg(
        long,
        value_name = "V",
        default_value_t = 1.0,
        allow_negative_numbers = true
    )]
    pub visibility: f64,

    /// Excess-noise factor F² of the APD detector (1 = pure photon noise)
    #[arg(
        long,
        value_name = "F2",
        default_value_t = 1.0,
        allow_negative_numbers = true
    )]
    pub excess_noise: f64,

    /// Background + read noise per pixel (ADU RMS) [default: the paper's 4, 5, 8 ADU at 909, 303,
    /// 97 Hz; variance interpolated in frame period between them, nearest value outside]
    #[arg(long, value_name = "ADU", allow_negative_numbers = true)]
    pub sigma_sky_adu: Option<f64>,

    /// Detector gain γ (ADU per photo-electron)
    #[arg(
        long,
        value_name = "ADU/e-",
        default_value_t = 7.0,
        allow_negative_numbers = true
    )]
    pub gain: f64,

    /// Spectral channels (6 for the GRAVITY FT; give 12 in split polarization)
    #[arg(long, value_name = "N", default_value_t = 6)]
    pub channels: u32,

    /// Outputs per baseline, equally spaced in phase (4 for ABCD)
    #[arg(long, value_name = "N", default_value_t = 4)]
    pub outputs: u32,

    /// Detector pixels read (and summed) per output and channel
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub pixels_per_output: u32,

    /// Telescopes combined; each beam is split over (telescopes − 1) baselines
    #[arg(long, value_name = "N", default_value_t = 4)]
    pub telescopes: u32,

    /// Short edge of the band (µm)
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 2.0,
        allow_negative_numbers = true
    )]
    pub band_min_um: f64,

    /// Long edge of the band (µm)
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 2.4,
        allow_negative_numbers = true
    )]
    pub band_max_um: f64,
}

impl SensitivityArgs {
    fn params(&self) -> SensitivityParams {
        SensitivityParams {
            telescope: self.telescope.into(),
            frame_rate_hz: self.rate,
            dit_s: self.dit_ms.map(|ms| ms * 1e-3),
            throughput: self.throughput,
            on_axis: !self.off_axis,
            band_min_um: self.band_min_um,
            band_max_um: self.band_max_um,
            visibility: self.visibility,
            excess_noise_f2: self.excess_noise,
            sigma_sky_adu: self.sigma_sky_adu,
            gain_adu_per_e: self.gain,
            n_channels: self.channels,
            outputs_per_baseline: self.outputs,
            pixels_per_output: self.pixels_per_output,
            n_telescopes: self.telescopes,
            tau0_s: self.tau0_ms * 1e-3,
        }
    }
}

/// What was asked: a magnitude, or the magnitude for a photon count.
#[derive(Debug, Clone, Copy, Serialize)]
#[serde(rename_all = "snake_case")]
enum Query {
    Kmag(f64),
    PhotonsPerTau0(f64),
}

/// The `--json` summary: the query, then every field of the library's result.
#[derive(Debug, Serialize)]
struct Summary<'a> {
    command: &'static str,
    query: Query,
    #[serde(flatten)]
    result: &'a SensitivityResult,
}

/// Runs `gravity-ft sensitivity`.
pub fn run(args: &SensitivityArgs, global: &Global) -> Result<()> {
    let params = args.params();
    params.validate().map_err(with_flag)?;
    let (query, kmag) = match (args.kmag, args.photons_per_tau0) {
        (Some(k), _) => (Query::Kmag(k), k),
        (None, Some(n)) => (
            Query::PhotonsPerTau0(n),
            k_for_photons(n, &params).map_err(with_flag)?,
        ),
        (None, None) => anyhow::bail!("give --kmag or --photons-per-tau0"),
    };
    let result = evaluate(kmag, &params).map_err(with_flag)?;
    output::human(&human_text(query, &result));
    if global.json {
        output::json(&Summary {
            command: "sensitivity",
            query,
            result: &result,
        })?;
    }
    Ok(())
}

/// The library names the field at fault (in SI units); the user typed a flag (maybe in ms):
/// name both.
fn with_flag(e: SensitivityError) -> anyhow::Error {
    let flag = match &e {
        SensitivityError::UnknownTelescope(_) => "--telescope",
        SensitivityError::Invalid { name, .. } => match *name {
            "kmag" => "--kmag",
            "photons_per_tau0" => "--photons-per-tau0",
            "frame_rate_hz" => "--rate",
            "dit_s" => "--dit-ms",
            "throughput" => "--throughput",
            "band_min_um" => "--band-min-um",
            "band_max_um" => "--band-max-um",
            "visibility" => "--visibility",
            "excess_noise_f2" => "--excess-noise",
            "sigma_sky_adu" => "--sigma-sky-adu",
            "gain_adu_per_e" => "--gain",
            "n_channels" => "--channels",
            "outputs_per_baseline" => "--outputs",
            "pixels_per_output" => "--pixels-per-output",
            "n_telescopes" => "--telescopes",
            "tau0_s" => "--tau0-ms",
            _ => "sensitivity input",
        },
    };
    anyhow::Error::new(e).context(format!("invalid {flag}"))
}

/// Four significant digits, in scientific notation outside [0.01, 1e5).
fn sig(x: f64) -> String {
    let a = x.abs();
    if a != 0.0 && !(1e-2..1e5).contains(&a) {
        format!("{x:.3e}")
    } else {
        let decimals = if a == 0.0 {
            0
        } else {
            (3 - a.log10().floor() as i32).max(0) as usize
        };
        format!("{x:.decimals$}")
    }
}

fn sigma_source_text(src: SigmaSkySource, rate: f64) -> String {
    match src {
        SigmaSkySource::User => "given".to_string(),
        SigmaSkySource::Measured => format!("paper's value at {rate:.0} Hz"),
        SigmaSkySource::Interpolated => {
            "interpolated between the paper's 909/303/97 Hz values".to_string()
        }
        SigmaSkySource::Nearest => {
            "paper's value at the nearest measured rate (909/303/97 Hz)".to_string()
        }
    }
}

fn human_text(query: Query, r: &SensitivityResult) -> String {
    let p = &r.params;
    let mut s = String::new();
    let tel = format!(
        "{} ({:.1} m, {:.1} m²)",
        p.telescope,
        p.telescope.diameter_m(),
        r.collecting_area_m2
    );
    // Writing into a String cannot fail.
    let _ = match query {
        Query::Kmag(k) => writeln!(s, "gravity-ft sensitivity: K = {k:.2}, {tel}"),
        Query::PhotonsPerTau0(n) => writeln!(
            s,
            "gravity-ft sensitivity: K = {:.2} gives {n} detected photon(s) per telescope per τ0, {tel}",
            r.kmag
        ),
    };
    let mode = if p.on_axis {
        "on-axis, includes the 50 % beam splitter".to_string()
    } else {
        format!("off-axis: {:.2} % applied", 100.0 * r.effective_throughput)
    };
    let _ = writeln!(
        s,
        "  inputs   frame rate {:.0} Hz, DIT {:.3} ms, τ0 {:.1} ms, band {:.2}–{:.2} µm, throughput {:.2} % ({mode})",
        p.frame_rate_hz,
        r.dit_s * 1e3,
        p.tau0_s * 1e3,
        p.band_min_um,
        p.band_max_um,
        100.0 * p.throughput
    );
    let _ = writeln!(
        s,
        "  photons  per telescope: {} /s, {} /DIT, {} /τ0",
        sig(r.photons_per_s),
        sig(r.photons_per_dit),
        sig(r.photons_per_tau0)
    );
    let _ = writeln!(
        s,
        "  noise    σ_sky {:.2} ADU/pixel ({}) = {:.3} e⁻ at γ = {} ADU/e⁻; F² = {}; {} pixels per telescope, {} per baseline",
        r.sigma_sky_adu,
        sigma_source_text(r.sigma_sky_source, p.frame_rate_hz),
        r.read_noise_e,
        p.gain_adu_per_e,
        p.excess_noise_f2,
        r.pixels_per_telescope,
        r.pixels_per_baseline
    );
    let _ = writeln!(
        s,
        "  S/N      per baseline per DIT {:.3} (photon noise only {:.3}) at V = {}; over one τ0 {:.3}",
        r.snr_per_dit, r.snr_photon_only_per_dit, p.visibility, r.snr_per_tau0
    );
    let _ = writeln!(
        s,
        "           Var Φ {} rad² per DIT, OPD noise λ0/(2π S/N) = {} nm at 2.2 µm",
        sig(r.phase_variance_rad2),
        sig(r.opd_noise_nm_per_dit)
    );
    let l = &r.limits;
    let _ = writeln!(
        s,
        "  limits   K {:.2} for 1 photon per telescope per τ0; S/N {} per DIT at K {:.2} (photon noise only: K {:.2})",
        l.kmag_one_photon_per_tau0,
        l.snr_threshold,
        l.kmag_snr_threshold_per_dit,
        l.kmag_snr_threshold_per_dit_photon_only
    );
    s
}
