//! The simulator (DESIGN.md §6): realistic exposures with known truth, closed loop through the
//! same [`Core`] that `replay` runs.
//!
//! Each DIT: disturbances (atmospheric piston, vibrations, injection) → OPD seen by the detector
//! (disturbance + the plant's response to the previous commands, Table "tb:gain" FIR and delayed
//! delay lines) → fringes through the true V2PM (smeared by the OPD motion within the DIT,
//! dispersed, with the object's visibilities) → photon, excess, read and background noise → the
//! pixels exactly as they are stored (float32 or integer ADU) → `Core::step` → commands to the
//! plant. Calibration scenarios (dark, flats, P2VM scans, PIEZOTF) run the plant open loop, as
//! at the telescope.
//!
//! `seed` draws the noise and the turbulence; `instrument_seed` the instrument (V2PM errors,
//! background pattern). The same seeds give the same products.

use super::atmosphere::{
    Dropout, Injection, InjectionConfig, Turbulence, TurbulenceConfig, VibrationLine, Vibrations,
};
use super::{add_noise, synthesize_frame, Plant};
use crate::config::{CoreConfig, TABLE_GAIN_TAPS};
use crate::geometry::{pistons_to_opd, BASELINES, N_BASE, N_TEL};
use crate::instrument::{Instrument, Polarization, V2pm, N_OUT};
use crate::io::recording::{
    encode_steps, DetectorRegion, DprType, FrameBlock, Header, KeyValue, Layout, Opdc,
};
use crate::io::{IoError, UtcTime};
use crate::rt::{Core, CoreError, Frame, TrackState};
use crate::sensitivity;
use num_complex::Complex64;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Telescope type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TelescopeKind {
    /// 8 m Unit Telescopes.
    UT,
    /// 1.8 m Auxiliary Telescopes.
    AT,
}

/// The observed object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Target {
    /// Unresolved: V = 1 on every baseline.
    Point,
    /// Binary star: two point sources.
    Binary {
        /// Separation (mas).
        separation_mas: f64,
        /// Position angle (degrees east of north).
        position_angle_deg: f64,
        /// Flux ratio secondary/primary.
        flux_ratio: f64,
    },
}

/// The name and position of the observed object, as the headers carry them (DESIGN.md §11
/// "Raw files").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectInfo {
    /// Name (`OBJECT`, `ESO FT ROBJ NAME`).
    pub name: String,
    /// Right ascension (degrees, J2000).
    pub ra_deg: f64,
    /// Declination (degrees, J2000).
    pub dec_deg: f64,
}

impl Default for ObjectInfo {
    /// `SIM-TARGET` at 01h00m, −30°00′ (J2000): 11 min before the meridian and 6° from the
    /// zenith at Paranal when the default exposure starts (2026-12-14T00:00 UTC, local
    /// sidereal time 00h49m).
    fn default() -> Self {
        ObjectInfo {
            name: "SIM-TARGET".into(),
            ra_deg: 15.0,
            dec_deg: -30.0,
        }
    }
}

/// `hhmmss.ss` of a right ascension in degrees (the form of `ESO FT ROBJ ALPHA`).
pub fn ra_hms(ra_deg: f64) -> String {
    let cs = (ra_deg.rem_euclid(360.0) / 15.0 * 360_000.0).round() as i64 % (24 * 360_000);
    let (h, m, s) = (cs / 360_000, cs / 6000 % 60, cs % 6000);
    format!("{h:02}{m:02}{:02}.{:02}", s / 100, s % 100)
}

/// `±ddmmss.ss` of a declination in degrees (the form of `ESO FT ROBJ DELTA`).
pub fn dec_dms(dec_deg: f64) -> String {
    let sign = if dec_deg < 0.0 { '-' } else { '+' };
    let cs = (dec_deg.abs() * 360_000.0).round() as i64;
    let (d, m, s) = (cs / 360_000, cs / 6000 % 60, cs % 6000);
    format!("{sign}{d:02}{m:02}{:02}.{:02}", s / 100, s % 100)
}

/// What the simulated detector and instrument are like.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorConfig {
    /// Detector gain γ (ADU/e⁻), `ESO INS DET3 GAIN` (SAPHIRA: 7).
    pub gain_adu_per_e: f64,
    /// Read + background noise per pixel (ADU); `None`: 4, 5, 8 ADU at 909, 303, 97 Hz.
    pub sigma_sky_adu: Option<f64>,
    /// APD excess-noise factor F² (the paper's "50 % lost to multiplicative noise" ≈ 2).
    pub excess_noise_f2: f64,
    /// Mean dark level (ADU) with a fixed pattern of this RMS.
    pub dark_level_adu: f64,
    /// RMS of the dark's fixed pattern (ADU).
    pub dark_pattern_adu: f64,
    /// Pixels stored as integers (16-bit ADU) rather than float.
    pub integer_pixels: bool,
    /// Pixels per output (1 or 2).
    pub nx: usize,
    /// Spectral channels.
    pub nwave: usize,
    /// Polarization mode.
    pub polarization: Polarization,
    /// RMS error of the ABCD phases (degrees).
    pub phase_error_deg: f64,
    /// RMS relative error of the transmissions.
    pub transmission_error: f64,
    /// Instrumental contrast (mean) and its RMS.
    pub contrast: f64,
    /// RMS of the instrumental contrast.
    pub contrast_error: f64,
    /// A constant added to every pixel of every output A (ADU), after the noise and absent from
    /// the dark: the additive bias the π-modulation debiasing must remove (Sect. "sec:fringe").
    /// 0 by default (and then not written into the configuration TOML).
    #[serde(skip_serializing_if = "is_zero")]
    pub output_a_bias_adu: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            gain_adu_per_e: 7.0,
            sigma_sky_adu: None,
            excess_noise_f2: 1.5,
            dark_level_adu: 50.0,
            dark_pattern_adu: 3.0,
            integer_pixels: false,
            nx: 1,
            nwave: 6,
            polarization: Polarization::Combined,
            phase_error_deg: 3.0,
            transmission_error: 0.05,
            contrast: 0.93,
            contrast_error: 0.02,
            output_a_bias_adu: 0.0,
        }
    }
}

/// Every physical parameter of a simulation (presets fill it; everything can be overridden).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Telescopes.
    pub telescope: TelescopeKind,
    /// Frame rate (Hz).
    pub rate_hz: f64,
    /// Recorded duration (s).
    pub duration_s: f64,
    /// Closed-loop time before the first recorded frame (s).
    pub warmup_s: f64,
    /// Photons per telescope per DIT (detected, whole band); overridden by `kmag` when set.
    pub photons_per_dit: f64,
    /// Photons per telescope per DIT during the warm-up, when different (acquire on a bright
    /// phase, then see how long tracking holds at the recorded flux).
    pub warmup_photons_per_dit: Option<f64>,
    /// K magnitude (through [`crate::sensitivity`], 1 % throughput).
    pub kmag: Option<f64>,
    /// Atmospheric piston.
    pub turbulence: TurbulenceConfig,
    /// Vibration lines (per telescope).
    pub vibrations: Vec<VibrationLine>,
    /// Injection fluctuations and drop-outs.
    pub injection: InjectionConfig,
    /// The object's structure (point or binary).
    pub target: Target,
    /// The object's name and coordinates, for the headers (`OBJECT`, `RA`, `DEC`,
    /// `ESO FT ROBJ …`); its K magnitude is [`SimConfig::kmag`] (or the one the photon rate
    /// implies).
    pub object: ObjectInfo,
    /// Seeing (arcsec), written as `ESO ISS AMBI FWHM START/END`; it changes nothing in the
    /// simulation (the piston follows τ0).
    pub seeing_arcsec: f64,
    /// Detector and instrument.
    pub detector: DetectorConfig,
    /// True piezo taps (rad/V), Table "tb:gain".
    pub piezo_taps: [[f64; 5]; N_TEL],
    /// Science DIT (s), `ESO DET2 SEQ1 DIT`: the modulation switches at each science frame.
    pub science_dit_s: f64,
    /// The real-time core's configuration (its rate, taps and science DIT follow this file).
    pub core: CoreConfig,
    /// Set the core's random-walk Kalman variances from the simulated conditions (σ_v² from the
    /// turbulence, Σ_w from the photon budget), as the FT's Kalman workstation would from the
    /// first seconds of data (DESIGN.md §10 "Default PD model"); false keeps `core.pd` as given.
    pub tune_kalman: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            telescope: TelescopeKind::AT,
            rate_hz: 909.0,
            duration_s: 10.0,
            warmup_s: 1.0,
            photons_per_dit: 2000.0,
            warmup_photons_per_dit: None,
            kmag: None,
            turbulence: TurbulenceConfig::default(),
            vibrations: vec![],
            injection: InjectionConfig::default(),
            target: Target::Point,
            object: ObjectInfo::default(),
            seeing_arcsec: 0.8,
            detector: DetectorConfig::default(),
            piezo_taps: TABLE_GAIN_TAPS,
            science_dit_s: 0.5,
            core: CoreConfig::default(),
            tune_kalman: true,
        }
    }
}

/// The presets of the simulator; their parameters and sources are listed in `docs/simulator.md`.
pub const PRESETS: [&str; 6] = [
    "at-good",
    "ut-vibrations",
    "faint",
    "telescope-loss",
    "binary",
    "bad-seeing",
];

impl SimConfig {
    /// A preset by name.
    pub fn preset(name: &str) -> Option<SimConfig> {
        let at_good = SimConfig {
            telescope: TelescopeKind::AT,
            turbulence: TurbulenceConfig {
                tau0_ms: 7.0,
                ..TurbulenceConfig::default()
            },
            vibrations: vec![
                VibrationLine {
                    frequency_hz: 25.0,
                    rms_nm: 8.0,
                    width_hz: 1.0,
                },
                VibrationLine {
                    frequency_hz: 48.0,
                    rms_nm: 8.0,
                    width_hz: 1.0,
                },
            ],
            photons_per_dit: 2000.0,
            ..SimConfig::default()
        };
        Some(match name {
            "at-good" => at_good,
            "ut-vibrations" => SimConfig {
                telescope: TelescopeKind::UT,
                turbulence: TurbulenceConfig {
                    tau0_ms: 6.0,
                    ..TurbulenceConfig::default()
                },
                vibrations: vec![
                    VibrationLine {
                        frequency_hz: 18.0,
                        rms_nm: 70.0,
                        width_hz: 0.5,
                    },
                    VibrationLine {
                        frequency_hz: 47.0,
                        rms_nm: 90.0,
                        width_hz: 0.5,
                    },
                    VibrationLine {
                        frequency_hz: 73.0,
                        rms_nm: 60.0,
                        width_hz: 1.0,
                    },
                ],
                ..at_good
            },
            "faint" => SimConfig {
                photons_per_dit: 48.0,
                duration_s: 20.0,
                ..at_good
            },
            "telescope-loss" => SimConfig {
                duration_s: 12.0,
                injection: InjectionConfig {
                    dropouts: vec![Dropout {
                        beam: 2,
                        start_s: 4.0,
                        duration_s: 3.0,
                    }],
                    ..InjectionConfig::default()
                },
                ..at_good
            },
            "binary" => SimConfig {
                target: Target::Binary {
                    separation_mas: 6.0,
                    position_angle_deg: 30.0,
                    flux_ratio: 0.6,
                },
                ..at_good
            },
            "bad-seeing" => SimConfig {
                turbulence: TurbulenceConfig {
                    tau0_ms: 2.0,
                    ..TurbulenceConfig::default()
                },
                ..at_good
            },
            _ => return None,
        })
    }

    /// Photons per telescope per DIT in effect.
    pub fn photons(&self) -> f64 {
        match self.kmag {
            Some(k) => {
                let tel = match self.telescope {
                    TelescopeKind::UT => sensitivity::Telescope::Ut,
                    TelescopeKind::AT => sensitivity::Telescope::At,
                };
                let p = sensitivity::SensitivityParams::new(tel, self.rate_hz);
                sensitivity::photons_per_second(k, &p)
                    .map(|r| r / self.rate_hz)
                    .unwrap_or(f64::NAN)
            }
            None => self.photons_per_dit,
        }
    }

    /// K magnitude in effect: [`SimConfig::kmag`], else the one that gives
    /// [`SimConfig::photons_per_dit`] through [`crate::sensitivity`] (1 % throughput).
    pub fn kmag_in_effect(&self) -> f64 {
        match self.kmag {
            Some(k) => k,
            None => {
                let tel = match self.telescope {
                    TelescopeKind::UT => sensitivity::Telescope::Ut,
                    TelescopeKind::AT => sensitivity::Telescope::At,
                };
                let p = sensitivity::SensitivityParams::new(tel, self.rate_hz);
                -2.5 * (self.photons_per_dit * self.rate_hz / p.photon_rate_k0()).log10()
            }
        }
    }

    /// σ_sky in effect (ADU).
    pub fn sigma_sky(&self) -> f64 {
        self.detector
            .sigma_sky_adu
            .unwrap_or_else(|| sensitivity::default_sigma_sky_adu(self.rate_hz).0)
    }
}

/// Which exposure to simulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// Closed-loop observation.
    Observation,
    /// Detector dark (shutters closed).
    Dark,
    /// Sky background next to the target: shutters open, no fringes and no target flux
    /// (`ESO DPR TYPE = SKY,SINGLE`).
    Sky,
    /// One-beam flat, beam 1..4.
    Flat(usize),
    /// Two-beam P2VM scan of pair (i, j), 1-based.
    P2vm(usize, usize),
    /// Top-hat injections on each piezo in turn (open loop).
    Piezotf,
    /// Top-hat injections on each VLTI delay line in turn (open loop).
    Vltitf,
    /// Four beams on the internal source, piezos scanning (the WAVE calibration).
    Wave,
}

impl Scenario {
    /// `ESO DPR TYPE` of the scenario.
    pub fn dpr_type(self) -> DprType {
        match self {
            Scenario::Observation => DprType::Object,
            Scenario::Dark => DprType::Dark,
            Scenario::Sky => DprType::Sky,
            Scenario::Flat(_) => DprType::Flat,
            Scenario::P2vm(..) => DprType::P2vm,
            Scenario::Piezotf => DprType::Piezotf,
            Scenario::Vltitf => DprType::Vltitf,
            Scenario::Wave => DprType::Wave,
        }
    }

    /// `ESO DPR TYPE` as ESO writes it: `OBJECT,SINGLE` and `SKY,SINGLE` for an observation
    /// and its sky (single-field mode; [`DprType::parse`] reads the first word), the bare type
    /// for the calibrations.
    pub fn dpr_type_keyword(self) -> &'static str {
        match self {
            Scenario::Observation => "OBJECT,SINGLE",
            Scenario::Sky => "SKY,SINGLE",
            s => s.dpr_type().as_str(),
        }
    }

    /// On sky (an observation or its sky) rather than on the internal source.
    pub fn on_sky(self) -> bool {
        matches!(self, Scenario::Observation | Scenario::Sky)
    }

    /// Open beam shutters.
    pub fn shutters(self) -> [bool; N_TEL] {
        match self {
            Scenario::Observation
            | Scenario::Sky
            | Scenario::Piezotf
            | Scenario::Vltitf
            | Scenario::Wave => [true; N_TEL],
            Scenario::Dark => [false; N_TEL],
            Scenario::Flat(b) => std::array::from_fn(|t| t + 1 == b),
            Scenario::P2vm(i, j) => std::array::from_fn(|t| t + 1 == i || t + 1 == j),
        }
    }
}

/// An error of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The core refused the configuration.
    #[error(transparent)]
    Core(#[from] CoreError),
    /// Writing failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// An invalid simulation parameter.
    #[error("invalid simulation parameter {0}")]
    Invalid(String),
}

/// Where the frames go (a FITS writer, an MCAP night log, or memory in tests).
pub trait FrameSink {
    /// Receive a block of frames.
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError>;
}

impl FrameSink for Vec<FrameBlock> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.push(block.clone());
        Ok(())
    }
}

/// Everything the simulator knows that the recording does not say.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// TIME of each recorded frame (µs).
    pub time_us: Vec<i64>,
    /// Disturbance piston per telescope (µm): turbulence + vibrations.
    pub atmosphere_um: Vec<[f64; N_TEL]>,
    /// OPD seen by the detector on each baseline (µm): disturbance + actuators.
    pub opd_um: Vec<[f64; N_BASE]>,
    /// Photons per DIT of each beam (after injection and shutters).
    pub flux: Vec<[f64; N_TEL]>,
    /// The object's complex visibility per channel and baseline (`j·6 + b`).
    pub visibility: Vec<Complex64>,
    /// The true V2PM per channel and polarization.
    pub v2pm: Vec<V2pm>,
    /// The true piezo taps (rad/V).
    pub piezo_taps: [[f64; 5]; N_TEL],
    /// The instrument the core ran with (background, V2PM, regions, wavelengths).
    pub instrument: Instrument,
    /// The core's state at the first recorded frame (TOML).
    pub core_state_toml: String,
    /// The core's configuration (TOML).
    pub core_config_toml: String,
    /// The simulation parameters (TOML).
    pub sim_config_toml: String,
    /// Seeds.
    pub seed: u64,
    /// Instrument seed.
    pub instrument_seed: u64,
    /// Double-precision commands per recorded DIT: u_piezo (rad per beam).
    pub u_piezo: Vec<[f64; N_TEL]>,
    /// The core's own S/N estimate per recorded DIT and baseline (not a truth: what the FT saw).
    pub snr: Vec<[f64; N_BASE]>,
    /// The core's reference vector Ref_Φ per recorded DIT (rad).
    pub ref_phi: Vec<[f64; N_BASE]>,
    /// The core's closure phases Θ^PD per recorded DIT (rad).
    pub theta_pd: Vec<[f64; 4]>,
    /// The core's group-delay command u_GD per recorded DIT (rad per beam).
    pub u_gd: Vec<[f64; N_TEL]>,
    /// The AR model the core's phase-delay controller ran with: first rows v_1..v_30 per baseline.
    pub pd_ar: Vec<Vec<f64>>,
    /// Its asymptotic Kalman gains per baseline.
    pub pd_gain: Vec<Vec<f64>>,
    /// Its prediction horizon n_DIT.
    pub pd_n_dit: usize,
}

/// The simulated instrument: true V2PM with errors, dark with a fixed pattern.
pub fn simulated_instrument(cfg: &SimConfig, instrument_seed: u64) -> Instrument {
    let d = &cfg.detector;
    let mut rng = ChaCha8Rng::seed_from_u64(instrument_seed ^ 0x5eed_1257);
    let mut inst = Instrument::ideal(d.nwave, d.polarization, d.nx);
    // GRAVITY's FT channels: 1.98–2.45 µm in 6 channels (5 in older files).
    inst.wavelengths_m = (0..d.nwave)
        .map(|j| (1.98 + 0.47 * j as f64 / (d.nwave - 1).max(1) as f64) * 1e-6)
        .collect();
    inst.gain_adu_per_e = d.gain_adu_per_e;
    let sigma = cfg.sigma_sky();
    for (m, v) in inst
        .background_mean
        .iter_mut()
        .zip(inst.background_var.iter_mut())
    {
        let n: f64 = rng.sample(StandardNormal);
        *m = d.dark_level_adu + d.dark_pattern_adu * n;
        *v = sigma * sigma;
    }
    let regions = inst.regions.clone();
    for v in inst.v2pm.iter_mut() {
        let mut m = V2pm::zeros();
        for (r, reg) in regions.iter().enumerate() {
            let (i, j) = BASELINES[reg.baseline];
            let g = |rng: &mut ChaCha8Rng| -> f64 { rng.sample(StandardNormal) };
            let ti = (1.0 + d.transmission_error * g(&mut rng)) / 12.0;
            let tj = (1.0 + d.transmission_error * g(&mut rng)) / 12.0;
            let c = (d.contrast + d.contrast_error * g(&mut rng)).clamp(0.0, 1.0);
            let phi = f64::from(reg.sign)
                * (reg.output as f64 * PI / 2.0 + d.phase_error_deg.to_radians() * g(&mut rng));
            let coh = 2.0 * (ti * tj).sqrt() * c;
            m[(r, i)] = ti;
            m[(r, j)] = tj;
            m[(r, N_TEL + reg.baseline)] = coh * phi.cos();
            m[(r, N_TEL + N_BASE + reg.baseline)] = coh * phi.sin();
        }
        *v = m;
    }
    inst
}

/// The stations of a representative configuration: UT1–UT4, or the AT small configuration
/// A0-B2-C1-D0. Their coordinates are ESO's ([`crate::astro::vlti_station_wsu`]).
pub fn stations(kind: TelescopeKind) -> [&'static str; N_TEL] {
    match kind {
        TelescopeKind::UT => ["U1", "U2", "U3", "U4"],
        TelescopeKind::AT => ["A0", "B2", "C1", "D0"],
    }
}

/// [`stations`]' coordinates in ESO's [West, South, Up] frame (m), as `ESO ISS CONF T{n}X/Y/Z`
/// and `ARRAY_GEOMETRY.STAXYZ` carry them.
pub fn station_wsu(kind: TelescopeKind) -> [[f64; 3]; N_TEL] {
    // Every name of `stations` is in the table (tested), so the fallback is never taken.
    stations(kind).map(|s| crate::astro::vlti_station_wsu(s).unwrap_or([0.0; 3]))
}

/// The projected baselines of an exposure (DESIGN.md §11: the simulator projects as the
/// OIFITS does, [`crate::astro`]): the pointing (hour angle, apparent declination) through ERFA
/// once at the acquisition start, then the hour angle advancing at the sidereal rate
/// ([`crate::astro::PointingTrack`] of that one instant; over an hour the apparent declination
/// and the rate move by under 1e-8 rad, far below the OPD a baseline's (u, v) can show).
#[derive(Debug, Clone)]
pub struct SkyBaselines {
    geometry: crate::astro::Geometry,
    track: crate::astro::PointingTrack,
}

impl SkyBaselines {
    /// The baselines of `cfg`'s stations towards its object, from `start` (the acquisition
    /// start, t = 0 of `TIME`).
    pub fn new(cfg: &SimConfig, start: UtcTime) -> SkyBaselines {
        let geometry = crate::astro::Geometry {
            ra_dec_deg: (cfg.object.ra_deg, cfg.object.dec_deg),
            site: crate::astro::Site {
                lat_deg: PARANAL_LAT_DEG,
                lon_deg: PARANAL_LON_DEG,
                elev_m: PARANAL_ELEV_M,
            },
            staxyz_wsu: station_wsu(cfg.telescope).to_vec(),
        };
        let track = crate::astro::PointingTrack::new(&geometry, start.mjd(), start.mjd());
        SkyBaselines { geometry, track }
    }

    /// (u, v) (m) of the six baselines (`STAXYZ[j] − STAXYZ[i]` for baseline ij) `t_s`
    /// seconds after the acquisition start.
    pub fn uv(&self, t_s: f64) -> [[f64; 2]; N_BASE] {
        let (ha, dec) = self.track.after_s(t_s);
        std::array::from_fn(|b| {
            let (i, j) = BASELINES[b];
            let uvw = self.geometry.uvw_at(ha, dec, i, j);
            [uvw[0], uvw[1]]
        })
    }
}

/// The object's complex visibility per channel and baseline (`j·6 + b`), normalised, on the
/// projected baselines `uv` (m; u east, v north on the sky). A binary's secondary sits at
/// (sep·sin PA, sep·cos PA) east and north of the primary, and its fringe has the phase
/// `−2π (u·x + v·y)/λ` (the OIFITS sign, which PMOIRED fits).
pub fn visibilities(
    target: &Target,
    uv: &[[f64; 2]; N_BASE],
    wavelengths_m: &[f64],
) -> Vec<Complex64> {
    let mut out = Vec::with_capacity(wavelengths_m.len() * N_BASE);
    visibilities_into(target, uv, wavelengths_m, &mut out);
    out
}

/// [`visibilities`] into a buffer, so that the per-DIT update does not allocate.
fn visibilities_into(
    target: &Target,
    uv: &[[f64; 2]; N_BASE],
    wavelengths_m: &[f64],
    out: &mut Vec<Complex64>,
) {
    out.clear();
    for &l in wavelengths_m {
        for b in uv {
            let v = match target {
                Target::Point => Complex64::new(1.0, 0.0),
                Target::Binary {
                    separation_mas,
                    position_angle_deg,
                    flux_ratio,
                } => {
                    let sep = separation_mas * 1e-3 / 206_264.806;
                    let pa = position_angle_deg.to_radians();
                    let (sx, sy) = (sep * pa.sin(), sep * pa.cos());
                    let phase = -2.0 * PI * (b[0] * sx + b[1] * sy) / l;
                    (Complex64::new(1.0, 0.0) + flux_ratio * Complex64::from_polar(1.0, phase))
                        / (1.0 + flux_ratio)
                }
            };
            out.push(v);
        }
    }
}

/// Paranal, as DESIGN.md §11 "Products" states it: latitude 24°37′38″ S (degrees).
pub const PARANAL_LAT_DEG: f64 = -(24.0 + 37.0 / 60.0 + 38.0 / 3600.0);
/// Paranal longitude 70°24′15″ W (degrees, east positive).
pub const PARANAL_LON_DEG: f64 = -(70.0 + 24.0 / 60.0 + 15.0 / 3600.0);
/// Elevation of the VLTI platform (m).
pub const PARANAL_ELEV_M: f64 = 2635.0;

/// Local sidereal time at Paranal (s, 0–86 400) of a UTC instant, from the GMST of the
/// IAU 1982 expression to first order in the Julian date (UT1 = UTC; good to a second over
/// decades, which is all a header's `LST` needs).
pub fn paranal_lst_s(t: UtcTime) -> f64 {
    let d = t.mjd() + 2_400_000.5 - 2_451_545.0;
    let gmst_h = 18.697_374_558 + 24.065_709_824_419_08 * d;
    (gmst_h + PARANAL_LON_DEG / 15.0).rem_euclid(24.0) * 3600.0
}

/// `TELESCOP` as ESO writes it for the VLTI with four telescopes: `ESO-VLTI-U1234` (UTs) or
/// `ESO-VLTI-A1234` (ATs).
pub fn telescop(kind: TelescopeKind) -> &'static str {
    match kind {
        TelescopeKind::UT => "ESO-VLTI-U1234",
        TelescopeKind::AT => "ESO-VLTI-A1234",
    }
}

/// The primary header of a simulated exposure whose acquisition starts at `start` (DESIGN.md
/// §7 and §11 "Raw files": what every ESO raw file has and what the ESO pipeline's recipes
/// require). `n_frames` recorded frames give `ESO DET3 NDIT` (and, over the science DIT,
/// `ESO DET2 NDIT`); `EXPTIME` is the recorded
/// duration and `ESO PCR ACQ END` the start plus the warm-up (closed loop) and that duration.
///
/// The time keywords follow `start`: `ESO PCR ACQ START`, `DATE-OBS` and `ESO INS TIM1 START`
/// (`YYYY-MM-DDThh:mm:ss.ffffff`), `MJD-OBS`, `ESO TPL START` (whole seconds), `ARCFILE`
/// (`GRAVI.<start to the ms>.fits`), `LST`. On sky (an observation or its sky) the target's
/// keywords come from [`SimConfig::object`] and [`SimConfig::kmag_in_effect`] (`OBJECT`, `RA`,
/// `DEC`, `EQUINOX`, `ESO FT ROBJ NAME/ALPHA/DELTA/MAG`) with the conditions (`ESO ISS AMBI
/// FWHM/TAU0 START/END`); a calibration's `OBJECT` is its DPR type, as ESO's calibration
/// templates write it, and it has no coordinates.
pub fn exposure_header(
    scenario: Scenario,
    cfg: &SimConfig,
    n_frames: usize,
    start: UtcTime,
) -> Header {
    let mut h = Header::default();
    let s = |x: &str| KeyValue::Str(x.to_string());
    let f = KeyValue::Float;
    let on_sky = scenario.on_sky();
    let warmup = if scenario == Scenario::Observation {
        cfg.warmup_s
    } else {
        0.0
    };
    let end = start.plus_seconds(warmup + cfg.duration_s);
    h.set("ORIGIN", s("gravity-ft simulate"), "simulated exposure");
    h.set("TELESCOP", s(telescop(cfg.telescope)), "");
    h.set("INSTRUME", s("GRAVITY"), "");
    let object = if on_sky {
        cfg.object.name.clone()
    } else {
        scenario.dpr_type().as_str().to_string()
    };
    h.set("OBJECT", s(&object), "Original target");
    if on_sky {
        h.set("RA", f(cfg.object.ra_deg), "[deg] target right ascension");
        h.set("DEC", f(cfg.object.dec_deg), "[deg] target declination");
        h.set(
            "EQUINOX",
            KeyValue::Int(2000),
            "Standard FK5 (years), an integer as ESO writes it",
        );
    }
    h.set("DATE-OBS", s(&start.iso_us()), "Observing date");
    h.set("MJD-OBS", f(start.mjd()), "Obs start");
    h.set("EXPTIME", f(cfg.duration_s), "[s] recorded duration");
    h.set(
        "ARCFILE",
        s(&format!("{}.fits", start.arcfile_stem())),
        "Archive File Name",
    );
    h.set("LST", f(paranal_lst_s(start)), "[s] local sidereal time");
    h.set(
        "ESO DPR CATG",
        s(if scenario == Scenario::Observation {
            "SCIENCE"
        } else {
            "CALIB"
        }),
        "",
    );
    h.set(
        "ESO DPR TYPE",
        s(scenario.dpr_type_keyword()),
        "observation type",
    );
    h.set("ESO DPR TECH", s("INTERFEROMETRY"), "observation technique");
    h.set("ESO TPL START", s(&start.iso_s()), "template start");
    h.set("ESO ISS GEOLAT", f(PARANAL_LAT_DEG), "[deg] site latitude");
    h.set("ESO ISS GEOLON", f(PARANAL_LON_DEG), "[deg] site longitude");
    h.set("ESO ISS GEOELEV", f(PARANAL_ELEV_M), "[m] site elevation");
    if on_sky {
        for w in ["START", "END"] {
            h.set(
                &format!("ESO ISS AMBI FWHM {w}"),
                f(cfg.seeing_arcsec),
                "[arcsec] seeing",
            );
            h.set(
                &format!("ESO ISS AMBI TAU0 {w}"),
                f(cfg.turbulence.tau0_ms * 1e-3),
                "[s] coherence time",
            );
        }
        h.set("ESO FT ROBJ NAME", s(&cfg.object.name), "FT target");
        h.set(
            "ESO FT ROBJ ALPHA",
            s(&ra_hms(cfg.object.ra_deg)),
            "[hhmmss.ss] FT target RA",
        );
        h.set(
            "ESO FT ROBJ DELTA",
            s(&dec_dms(cfg.object.dec_deg)),
            "[ddmmss.ss] FT target DEC",
        );
        h.set(
            "ESO FT ROBJ MAG",
            f(cfg.kmag_in_effect()),
            "FT target K mag",
        );
    }
    let shut = scenario.shutters();
    for t in 0..N_TEL {
        h.set(
            &format!("ESO INS SHUT1{} ST", t + 1),
            KeyValue::Bool(shut[t]),
            &format!("beam shutter FCSH1{}", t + 1),
        );
    }
    let period = 1.0 / cfg.rate_hz;
    h.set(
        "ESO FT RATE",
        KeyValue::Float(period),
        "[s] FT frame period",
    );
    h.set(
        "ESO DET3 SEQ1 DIT",
        KeyValue::Float(0.95 * period),
        "[s] FT detector integration time",
    );
    let pola = match cfg.detector.polarization {
        Polarization::Combined => "COMBINED",
        Polarization::Split => "SPLIT",
    };
    h.set("ESO FT POLA MODE", s(pola), "");
    h.set("ESO INS POLA MODE", s(pola), "");
    h.set(
        "ESO INS DET3 GAIN",
        KeyValue::Float(cfg.detector.gain_adu_per_e),
        "[ADU/e-] FT detector gain",
    );
    h.set("ESO PCR ACQ START", s(&start.iso_us()), "acquisition start");
    h.set("ESO PCR ACQ END", s(&end.iso_us()), "acquisition end");
    h.set(
        "ESO DET2 SEQ1 DIT",
        KeyValue::Float(cfg.science_dit_s),
        "[s] science DIT",
    );
    let ndit = ((n_frames as f64 * period) / cfg.science_dit_s)
        .round()
        .max(1.0) as i64;
    h.set("ESO DET2 NDIT", KeyValue::Int(ndit), "science DITs");
    h.set(
        "ESO DET3 NDIT",
        KeyValue::Int(n_frames as i64),
        "fringe-tracker frames recorded",
    );
    for t in 0..N_TEL {
        for k in 0..5 {
            h.set(
                &format!("ESO FT KAL P{}_RESP{}", t + 1, k + 1),
                KeyValue::Float(cfg.core.piezo.taps[t][k]),
                "[rad/V] piezo response",
            );
        }
    }
    for (t, (st, xyz)) in stations(cfg.telescope)
        .iter()
        .zip(station_wsu(cfg.telescope))
        .enumerate()
    {
        h.set(&format!("ESO ISS CONF STATION{}", t + 1), s(st), "");
        for (a, v) in ["X", "Y", "Z"].iter().zip(xyz) {
            h.set(
                &format!("ESO ISS CONF T{}{a}", t + 1),
                f(v),
                &format!("[m] Telescope {a} coordinate (West, South, Up)"),
            );
        }
        h.set(
            &format!("ESO ISS CONF T{}NAME", t + 1),
            s(&format!(
                "{}{}",
                match cfg.telescope {
                    TelescopeKind::UT => "UT",
                    TelescopeKind::AT => "AT",
                },
                t + 1
            )),
            "",
        );
    }
    h.set("ESO INS SPEC RES", s("LOW"), "");
    h.set("ESO INS FILT2 NAME", s("OPEN"), "");
    h.set(
        "ESO INS OPTI1 NAME",
        s(if on_sky { "SKY" } else { "CALIB" }),
        "",
    );
    h.set("ESO INS FDDL WINDOW", KeyValue::Float(0.0), "");
    h.set("ESO INS TIM1 START", s(&start.iso_us()), "");
    h.set("ESO INS TIM1 PERIOD", KeyValue::Float(period), "");
    h
}

/// The detector layout of a simulated exposure (regions in ESO order).
pub fn exposure_layout(inst: &Instrument) -> Layout {
    let npol = inst.npol();
    let mut regions = Vec::with_capacity(N_OUT * npol);
    for (r, reg) in inst.regions.iter().enumerate() {
        let (i, j) = BASELINES[reg.baseline];
        let (a, b) = if reg.sign > 0 {
            (i + 1, j + 1)
        } else {
            (j + 1, i + 1)
        };
        for p in 0..npol {
            let suffix = match (inst.polarization, p) {
                (Polarization::Combined, _) => "C",
                (Polarization::Split, 0) => "S",
                _ => "P",
            };
            regions.push(DetectorRegion {
                region: (regions.len() + 1) as i32,
                detector: 1,
                ports: [a as i32, b as i32],
                correlation: 2,
                regname: format!("{a}{b}-{}-{suffix}", (b'A' + reg.output) as char),
                center: [(r * inst.nx) as f64 + 1.0, (p * inst.nwave()) as f64 + 1.0],
            });
        }
    }
    Layout {
        regions,
        wavelengths_m: inst.wavelengths_m.clone(),
        bandwidths_m: vec![0.08e-6; inst.nwave()],
        nx: inst.nx,
        polarization: inst.polarization,
    }
}

/// Progress callback: (frames done, frames total).
pub type Progress<'a> = &'a mut dyn FnMut(usize, usize);

/// Run one exposure starting at [`UtcTime::DEFAULT_START`] (2026-12-14T00:00:00 UTC); see
/// [`run_at`].
pub fn run(
    scenario: Scenario,
    cfg: &SimConfig,
    seed: u64,
    instrument_seed: u64,
    sink: &mut dyn FrameSink,
    progress: Progress,
) -> Result<(Header, Layout, Opdc, Truth), SimError> {
    run_at(
        scenario,
        cfg,
        seed,
        instrument_seed,
        UtcTime::DEFAULT_START,
        sink,
        progress,
    )
}

/// Run one exposure whose acquisition starts at `start` (its header's `ESO PCR ACQ START`,
/// from which `TIME` counts). Frames go to `sink` in blocks; the header, the layout, the OPDC
/// table and the truth come back.
pub fn run_at(
    scenario: Scenario,
    cfg: &SimConfig,
    seed: u64,
    instrument_seed: u64,
    start: UtcTime,
    sink: &mut dyn FrameSink,
    progress: Progress,
) -> Result<(Header, Layout, Opdc, Truth), SimError> {
    validate(cfg)?;
    let inst = simulated_instrument(cfg, instrument_seed);
    let mut core_cfg = cfg.core.clone();
    core_cfg.rate_hz = cfg.rate_hz;
    core_cfg.modulation.science_dit_s = cfg.science_dit_s;
    core_cfg.pixels.excess_noise_f2 = cfg.detector.excess_noise_f2;
    if cfg.detector.integer_pixels && core_cfg.pixels.saturation_adu.is_none() {
        // Stored as 16-bit integers: a clipped pixel is saturated and must be excluded.
        core_cfg.pixels.saturation_adu = Some(i16::MAX as f64);
    }
    let closed_loop = scenario == Scenario::Observation;
    core_cfg.state_machine.start_searching = closed_loop;
    if cfg.tune_kalman {
        let (v2, w2) = kalman_variances(cfg);
        core_cfg.pd.sigma_v2 = [v2; N_BASE];
        core_cfg.pd.sigma_w2 = [w2; N_BASE];
    }
    let mut core = Core::new(core_cfg.clone(), &inst)?;
    let mut plant = Plant::new(
        cfg.piezo_taps,
        core_cfg.offload.delay_dit,
        core_cfg.lambda0_um,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut turbulence = Turbulence::new(&cfg.turbulence, cfg.rate_hz);
    let mut vibrations = Vibrations::new(&cfg.vibrations, cfg.rate_hz);
    let mut injection = Injection::new(&cfg.injection, cfg.rate_hz);
    let photons = cfg.photons();
    // The object's visibilities follow the projected baselines DIT by DIT (a point source's
    // are 1 whatever the baselines); the truth keeps those of the recorded exposure's middle.
    let sky = SkyBaselines::new(cfg, start);
    let warmup_s_rec = if closed_loop { cfg.warmup_s } else { 0.0 };
    let truth_vis = visibilities(
        &cfg.target,
        &sky.uv(warmup_s_rec + cfg.duration_s / 2.0),
        &inst.wavelengths_m,
    );
    let varying_vis = !matches!(cfg.target, Target::Point);
    let mut vis = visibilities(&cfg.target, &sky.uv(0.0), &inst.wavelengths_m);
    let shutters = scenario.shutters();
    let internal_source = scenario != Scenario::Observation;

    let warmup = if closed_loop {
        (cfg.warmup_s * cfg.rate_hz).round() as usize
    } else {
        0
    };
    let n_rec = (cfg.duration_s * cfg.rate_hz).round() as usize;
    let period_us = 1e6 / cfg.rate_hz;
    let header = exposure_header(scenario, cfg, n_rec, start);
    let layout = exposure_layout(&inst);
    let npix = inst.npix();

    let mut opdc = Opdc {
        state: Some(Vec::with_capacity(n_rec)),
        opd: Some(Vec::with_capacity(n_rec)),
        piezo_dl_offset: Some(Vec::with_capacity(n_rec)),
        vlti_dl_offset: Some(Vec::with_capacity(n_rec)),
        kalman_opd: Some(Vec::with_capacity(n_rec)),
        kalman_piezo: Some(Vec::with_capacity(n_rec)),
        steps: Some(Vec::with_capacity(n_rec)),
        baseline_state: Some(Vec::with_capacity(n_rec)),
        sim_u_piezo: Some(Vec::with_capacity(n_rec)),
        sim_dl: Some(Vec::with_capacity(n_rec)),
        ..Opdc::default()
    };
    let mut truth = Truth {
        time_us: Vec::with_capacity(n_rec),
        atmosphere_um: Vec::with_capacity(n_rec),
        opd_um: Vec::with_capacity(n_rec),
        flux: Vec::with_capacity(n_rec),
        visibility: truth_vis,
        v2pm: inst.v2pm.clone(),
        piezo_taps: cfg.piezo_taps,
        instrument: inst.clone(),
        core_state_toml: String::new(),
        core_config_toml: core_cfg.to_toml(),
        sim_config_toml: toml::to_string(cfg).unwrap_or_default(),
        seed,
        instrument_seed,
        u_piezo: Vec::with_capacity(n_rec),
        snr: Vec::with_capacity(n_rec),
        ref_phi: Vec::with_capacity(n_rec),
        theta_pd: Vec::with_capacity(n_rec),
        u_gd: Vec::with_capacity(n_rec),
        pd_ar: core.pd_model().v.iter().map(|r| r.to_vec()).collect(),
        pd_gain: core.pd_model().gain.iter().map(|r| r.to_vec()).collect(),
        pd_n_dit: core.pd_model().n_dit,
    };

    let block_len = 1024;
    let mut block = FrameBlock::default();
    let mut pixels = vec![0.0f32; npix];
    let rad_per_um = 2.0 * PI / core_cfg.lambda0_um;
    let mut previous_opd_rad = [0.0; N_BASE];
    let integer = cfg.detector.integer_pixels;
    let total = warmup + n_rec;
    for n in 0..total {
        let t_s = n as f64 / cfg.rate_hz;
        let rec = n >= warmup;
        if n == warmup {
            truth.core_state_toml = toml::to_string(&core.snapshot())
                .map_err(|e| SimError::Invalid(format!("core snapshot: {e}")))?;
        }
        // Disturbances (the internal source has neither atmosphere nor vibrations).
        let (atm_um, inj) = if internal_source {
            ([0.0; N_TEL], [1.0; N_TEL])
        } else {
            let a = turbulence.next(&mut rng);
            let v = vibrations.next(&mut rng);
            (
                std::array::from_fn(|t| a[t] + v[t]),
                injection.next(&mut rng, t_s),
            )
        };
        // Open-loop commands of the calibration scenarios (volts per beam).
        let open_volts = open_loop_command(scenario, cfg, t_s);
        let act = plant.actuator_phase();
        let total_rad: [f64; N_TEL] = std::array::from_fn(|t| atm_um[t] * rad_per_um + act[t]);
        let opd_rad = pistons_to_opd(&total_rad);
        let photons_now = if rec {
            photons
        } else {
            cfg.warmup_photons_per_dit.unwrap_or(photons)
        };
        let flux: [f64; N_TEL] = std::array::from_fn(|t| {
            if shutters[t] && scenario != Scenario::Sky {
                photons_now * inj[t]
            } else {
                0.0
            }
        });
        if varying_vis {
            visibilities_into(&cfg.target, &sky.uv(t_s), &inst.wavelengths_m, &mut vis);
        }
        synthesize_frame(
            &inst,
            core_cfg.lambda0_um,
            &opd_rad,
            Some(&previous_opd_rad),
            &flux,
            &vis,
            &mut pixels,
        );
        previous_opd_rad = opd_rad;
        add_noise(&inst, cfg.detector.excess_noise_f2, &mut rng, &mut pixels);
        if cfg.detector.output_a_bias_adu != 0.0 {
            let bias = cfg.detector.output_a_bias_adu as f32;
            for p in 0..inst.npol() {
                for j in 0..inst.nwave() {
                    for (r, region) in inst.regions.iter().enumerate() {
                        if region.output == 0 {
                            let first = inst.pixel_index(r, j, p);
                            for px in &mut pixels[first..first + inst.nx] {
                                *px += bias;
                            }
                        }
                    }
                }
            }
        }
        if integer {
            for p in pixels.iter_mut() {
                *p = p.round().clamp(i16::MIN as f32, i16::MAX as f32);
            }
        }
        let time_us = (n as f64 * period_us).round() as i64;
        let tm = core.step(&Frame {
            time_s: time_us as f64 * 1e-6,
            pixels: &pixels,
        })?;
        let (volts, dl_m) = open_volts.unwrap_or((tm.piezo_volts, tm.dl_m));
        plant.apply(&volts, &dl_m);
        if rec {
            block.time_us.push(time_us);
            block.pix.extend_from_slice(&pixels);
            opdc.time_us.push(time_us);
            let state = if closed_loop {
                tm.state
            } else {
                TrackState::Idle
            };
            opdc.state.as_mut().unwrap().push(state as i32);
            opdc.opd.as_mut().unwrap().push(tm.phi.map(|x| x as f32));
            opdc.piezo_dl_offset
                .as_mut()
                .unwrap()
                .push(volts.map(|x| x as f32));
            opdc.vlti_dl_offset
                .as_mut()
                .unwrap()
                .push(dl_m.map(|x| x as f32));
            opdc.kalman_opd
                .as_mut()
                .unwrap()
                .push(tm.kalman_opd.map(|x| x as f32));
            opdc.kalman_piezo
                .as_mut()
                .unwrap()
                .push(tm.u_pd.map(|x| x as f32));
            opdc.steps.as_mut().unwrap().push(encode_steps(&tm.u_mod));
            opdc.baseline_state
                .as_mut()
                .unwrap()
                .push(tm.baseline_state(core_cfg.pd.enabled) as i32);
            let u_piezo: [f64; N_TEL] =
                std::array::from_fn(|t| volts[t] * static_gain(&core_cfg.piezo.taps[t]));
            opdc.sim_u_piezo.as_mut().unwrap().push(u_piezo);
            opdc.sim_dl.as_mut().unwrap().push(dl_m);
            truth.time_us.push(time_us);
            truth.atmosphere_um.push(atm_um);
            truth.opd_um.push(opd_rad.map(|x| x / rad_per_um));
            truth.flux.push(flux);
            truth.u_piezo.push(u_piezo);
            truth.snr.push(tm.snr);
            truth.ref_phi.push(tm.ref_phi);
            truth.theta_pd.push(tm.theta_pd);
            truth.u_gd.push(tm.u_gd);
            if block.len() == block_len {
                sink.frames(&block)?;
                block.clear();
            }
        }
        if n % 4096 == 0 {
            progress(n, total);
        }
    }
    if !block.is_empty() {
        sink.frames(&block)?;
    }
    progress(total, total);
    Ok((header, layout, opdc, truth))
}

/// Random-walk innovation variance of the OPD per DIT (rad²) and the expected phase-noise
/// variance per DIT (rad²) of the simulated conditions.
pub fn kalman_variances(cfg: &SimConfig) -> (f64, f64) {
    let rad_per_um = 2.0 * PI / cfg.core.lambda0_um;
    let level = cfg.turbulence.level_um2_hz * (cfg.turbulence.tau0_ms / 6.0).powf(-5.0 / 3.0);
    // Two pistons of σ² = π² level / f_s each (see `atmosphere`).
    let v2 = 2.0 * PI * PI * level / cfg.rate_hz * rad_per_um * rad_per_um;
    // Eq. "eq:varPhi" for an ABCD with each beam over 3 baselines × 4 outputs, in photo-electrons:
    // Var Φ = 3 (F² N + N_pix σ_e²) / (V² N²) with N_pix = 36 pixels per telescope.
    let n = cfg.photons().max(1e-3);
    let sigma_e = cfg.sigma_sky() / cfg.detector.gain_adu_per_e;
    let npix = 36.0 * cfg.detector.nx as f64 * cfg.detector.nwave as f64 / 6.0
        * cfg.detector.polarization.count() as f64;
    let v = cfg.detector.contrast;
    let w2 = 3.0 * (cfg.detector.excess_noise_f2 * n + npix * sigma_e * sigma_e) / (v * v * n * n);
    (v2.max(1e-8), w2.clamp(1e-6, 1e3))
}

fn static_gain(taps: &[f64; 5]) -> f64 {
    taps.iter().sum()
}

fn validate(cfg: &SimConfig) -> Result<(), SimError> {
    let bad = |m: &str| Err(SimError::Invalid(m.to_string()));
    if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
        return bad("rate_hz: must be > 0");
    }
    if !(cfg.duration_s.is_finite() && cfg.duration_s > 0.0) {
        return bad("duration_s: must be > 0");
    }
    if !(cfg.warmup_s.is_finite() && cfg.warmup_s >= 0.0) {
        return bad("warmup_s: must be ≥ 0");
    }
    if (cfg.warmup_s + cfg.duration_s) * 1e6 > i32::MAX as f64 {
        return bad("duration_s: TIME (1J µs) would overflow; at most 35 minutes per exposure");
    }
    if !(cfg.photons().is_finite() && cfg.photons() >= 0.0) {
        return bad("photons_per_dit: must be ≥ 0");
    }
    if cfg.detector.nwave < 2 {
        return bad("detector.nwave: at least 2 channels");
    }
    if !(cfg.detector.nx == 1 || cfg.detector.nx == 2) {
        return bad("detector.nx: 1 or 2");
    }
    if cfg.turbulence.tau0_ms <= 0.0 {
        return bad("turbulence.tau0_ms: must be > 0");
    }
    Ok(())
}

/// Triangular wave in [−1, 1] of period `period_s`, starting at 0 and rising.
fn triangle(t_s: f64, period_s: f64) -> f64 {
    let phase = (t_s / period_s + 0.25).fract();
    if phase < 0.5 {
        4.0 * phase - 1.0
    } else {
        3.0 - 4.0 * phase
    }
}

/// Open-loop commands of the calibration scenarios — piezo volts and delay-line offsets (m) per
/// beam; `None` in closed loop.
fn open_loop_command(
    scenario: Scenario,
    cfg: &SimConfig,
    t_s: f64,
) -> Option<([f64; N_TEL], [f64; N_TEL])> {
    let rad_per_um = 2.0 * PI / cfg.core.lambda0_um;
    let mut v = [0.0; N_TEL];
    let mut dl = [0.0; N_TEL];
    match scenario {
        Scenario::Observation => return None,
        Scenario::Dark | Scenario::Sky | Scenario::Flat(_) => {}
        Scenario::P2vm(_, j) => {
            // A triangular scan of the second beam over ±4 µm of OPD, 2 s per period: several
            // fringes per channel, slow enough that the smearing within a DIT stays small.
            let gain = static_gain(&cfg.piezo_taps[j - 1]);
            v[j - 1] = 4.0 * rad_per_um * triangle(t_s, 2.0) / gain;
        }
        Scenario::Wave => {
            // Beams 2, 3, 4 scan ±2, ±4, ±6 µm with periods of 2, 3, 5 s: every baseline's OPD
            // sweeps several fringes and its group delay is measurable.
            for (t, (amp, period)) in [(1usize, (2.0, 2.0)), (2, (4.0, 3.0)), (3, (6.0, 5.0))] {
                let gain = static_gain(&cfg.piezo_taps[t]);
                v[t] = amp * rad_per_um * triangle(t_s, period) / gain;
            }
        }
        Scenario::Piezotf => {
            // Top hats of 0.1 V, 0.25 s on then 0.25 s off, on beams 1, 2, 3, 4 in turn.
            let slot = (t_s / 0.5).floor() as usize;
            if (t_s / 0.5).fract() < 0.5 {
                v[slot % N_TEL] = 0.1;
            }
        }
        Scenario::Vltitf => {
            // Delay-line top hats of 0.3 µm, 0.25 s on then 0.25 s off, beams 1..4 in turn.
            let slot = (t_s / 0.5).floor() as usize;
            if (t_s / 0.5).fract() < 0.5 {
                dl[slot % N_TEL] = 0.3e-6;
            }
        }
    }
    Some((v, dl))
}
