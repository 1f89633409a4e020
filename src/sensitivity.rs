//! Sensitivity: photons per telescope per DIT and the expected fringe S/N for a K magnitude.
//!
//! This is the photon budget of Sect. "sec:results", subsection "Sensitivity" (Fig. "fig:Photons":
//! photons detected per telescope and per second against K), the theoretical S/N curves of the
//! subsection "Signal-to-noise ratio" (Fig. "fig:SNR": S/N per DIT against photons per telescope per
//! DIT, photon + sky noise and photon noise only) built on the noise model of Sect. "sec:snr"
//! (per-pixel variance and Eq. "eq:varPhi"), and the limit of Sect. "sec:conclusion", subsection
//! "Have we reached the ultimate sensitivity?": one photon per coherence time and per telescope,
//! K ≈ 17.5 on the UTs for τ0 = 10 ms, 1 % throughput and the full K band. The conventions that the
//! paper leaves open are those of DESIGN.md §10 ("Sensitivity").
//!
//! # Photon budget
//!
//! The star is a flat spectrum in F_λ at the 2MASS Ks zero point (Cohen et al. 2003,
//! [`KS_ZERO_POINT_W_M2_UM`]) scaled by 10^(−0.4 K). The photon rate per telescope is the integral
//! over the band of F_λ·λ/(hc), times the collecting area π D²/4 (unobscured, D = 8 m for a UT,
//! 1.8 m for an AT) and the throughput:
//!
//! ```text
//! Ṅ(K) = 10^(−0.4 K) · F_λ,0 · (λ_max² − λ_min²) / (2 h c) · π D²/4 · τ_eff
//! ```
//!
//! We integrate; for a spectrum flat in F_λ the integral of λ dλ is exactly Δλ·λ_centre, so this
//! is the same number as "band energy divided by the photon energy at the band centre" — the two
//! conventions do not differ here.
//!
//! The throughput τ is telescope to detected photo-electrons on the FT detector. Its default, 1 %,
//! is the paper's and *includes* the 50 % beam splitter of on-axis (single-field) observations
//! ("Most of the observations are made on-axis, meaning that 50% of the flux is lost", Fig.
//! "fig:Photons"). [`SensitivityParams::on_axis`] selects the observing mode: `true` (default,
//! on-axis / single-field) uses τ as given, the splitter being already in it; `false` (off-axis /
//! dual-field, where the FT star is not split) doubles it, τ_eff = 2τ — the paper's off-axis CIAO
//! points of Fig. "fig:Photons" sit higher for this reason.
//!
//! # S/N: closed form of Eq. "eq:varPhi" for an ideal combiner
//!
//! Each of the N_tel = 4 beams carries N detected photons per DIT (all channels), split equally over
//! its b = N_tel − 1 = 3 baselines; in a baseline, over n_out outputs of phase shifts
//! θ_k = 2πk/n_out (ABCD: n_out = 4, 0, π/2, π, 3π/2), each output read by n_x pixels (summed),
//! in n_λ spectral channels holding N_λ photons (Σ N_λ = N). With the pair's visibility V and the
//! fringe phase φ, the mean photo-electrons of output k of channel λ are
//!
//! ```text
//! q̄_k = 2 a_λ [1 + V cos(φ − θ_k)],    a_λ = N_λ / (b n_out).
//! ```
//!
//! The ideal P2VM rows of Γ_ij are Γ̂_λ = Σ_k q_k e^{iθ_k} (for ABCD the paper's
//! `q_A − q_C + i(q_B − q_D)`, Sect. "sec:fringe"); for n_out ≥ 3, Σ_k e^{2iθ_k} = 0 and so
//! E Γ̂_λ = n_out a_λ V e^{iφ}. The variance of a pixel in electrons is that of Sect. "sec:snr" with
//! the excess-noise factor of DESIGN.md §4: Var(q_k) = n_x σ_e² + F² q̄_k with σ_e = σ_sky/γ
//! (σ_sky in ADU per pixel, γ in ADU/e⁻). As |e^{iθ_k}| = 1,
//!
//! ```text
//! Var Re Γ̂_λ + Var Im Γ̂_λ = Σ_k Var(q_k) = n_out n_x σ_e² + 2 F² n_out a_λ .
//! ```
//!
//! Summing over the channels as Eq. "eq:varPhi" does (numerator Σ_λ, denominator |Σ_λ Γ|²):
//!
//! ```text
//! Σ_λ(Var Re + Var Im) = n_pix σ_e² + 2F²N/b,        n_pix = n_λ n_out n_x  (pixels per baseline)
//! |Σ_λ E Γ̂_λ|²        = V² N² / b²
//! Var Φ = Σ / (2|ΣΓ|²) = b (F² N + N_p σ_e²) / (V² N²),   N_p = b n_pix / 2
//! S/N   = 1/√Var Φ     = V N / √(b (F² N + N_p σ_e²)),    photon noise only: V √(N / (b F²)).
//! ```
//!
//! N_p = b·n_pix/2 is the number of pixels per telescope (all pixels divided by the number of
//! telescopes): 36 for GRAVITY's 6 channels (72 in split polarization, i.e. 12 channels), the
//! paper's "36 (72 in split polarizations)" and the √N_p of its detector-noise curve in Fig.
//! "fig:Photons". For GRAVITY, S/N = V N / √(3 (F² N + 36 σ_e²)). The result does not depend on how
//! the photons are distributed over the channels (only Σ_λ a_λ enters), nor on φ. It is the
//! phase variance per DIT with steady fringes. The estimator of Eq. "eq:varPhi" itself, with its
//! 5-DIT averages, has to first order the mean Var Φ·(1 + 2 Var Φ/5 − 2F⁴/(5Σ)), Σ the numerator
//! in e⁻² — the noise in |⟨Γ⟩₅|² and the photon noise shared by numerator and Γ̂ —, e.g.
//! +2.6 % at S/N 3 (909 Hz, F² = 2) and +0.14 % at S/N 15; the Monte-Carlo tests below check both
//! the closed form and this bias. Equal fluxes on all telescopes are assumed; an unbalanced pair
//! loses contrast (fold it into V).
//!
//! The background/read noise σ_sky defaults to the paper's measured 4, 5, 8 ADU per pixel at 909,
//! 303, 97 Hz (subsection "Signal-to-noise ratio"). Between those rates the *variance* is
//! interpolated linearly in the frame period — read noise is constant and background and scattered
//! metrology light accumulate with the integration time (σ² ≈ 10 + 5200·T ADU² gives all three
//! σ to 5 %); outside 97–909 Hz the nearest measured value is taken rather than extrapolated.
//! [`SigmaSkySource`] records which applied.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

/// 2MASS Ks zero point (Cohen et al. 2003), W m⁻² µm⁻¹.
pub const KS_ZERO_POINT_W_M2_UM: f64 = 4.283e-10;
/// Planck constant (J s, exact SI).
pub const PLANCK_J_S: f64 = 6.626_070_15e-34;
/// Speed of light (m/s, exact SI).
pub const SPEED_OF_LIGHT_M_S: f64 = 299_792_458.0;
/// SAPHIRA gain used by the FT (DESIGN.md §6), ADU per photo-electron.
pub const SAPHIRA_GAIN_ADU_PER_E: f64 = 7.0;
/// Unit Telescope diameter (m), taken unobscured (DESIGN.md §10).
pub const UT_DIAMETER_M: f64 = 8.0;
/// Auxiliary Telescope diameter (m), taken unobscured (DESIGN.md §10).
pub const AT_DIAMETER_M: f64 = 1.8;
/// Reference wavelength of phase ↔ OPD conversions (DESIGN.md §3), µm.
pub const LAMBDA0_UM: f64 = 2.2;
/// S/N per DIT the paper found necessary to keep the fringes (subsection "Signal-to-noise ratio").
pub const SNR_TRACKING_LIMIT: f64 = 1.5;
/// σ_sky measured on sky (ADU per pixel) at the three FT frame rates (Hz), fastest first.
pub const MEASURED_SIGMA_SKY_ADU: [(f64, f64); 3] = [(909.0, 4.0), (303.0, 5.0), (97.0, 8.0)];

/// Relative tolerance within which a frame rate counts as one of the measured ones (909.09 Hz,
/// the inverse of the ESO `FT RATE` of 1.1 ms, is "909 Hz").
const RATE_MATCH_TOL: f64 = 1e-3;

/// Errors of the sensitivity calculator: every message names the offending input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensitivityError {
    /// A numerical input outside its physical range.
    #[error("invalid {name} = {value}: {reason}")]
    Invalid {
        /// The field of [`SensitivityParams`] (or the function argument) at fault.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What is expected instead.
        reason: &'static str,
    },
    /// A telescope name that is neither UT nor AT.
    #[error("unknown telescope {0:?}: expected UT (8 m Unit Telescope) or AT (1.8 m Auxiliary Telescope)")]
    UnknownTelescope(String),
}

fn invalid(name: &'static str, value: f64, reason: &'static str) -> SensitivityError {
    SensitivityError::Invalid {
        name,
        value,
        reason,
    }
}

/// VLTI telescope type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Telescope {
    /// 8.2 m Unit Telescope, taken as an unobscured 8 m disc.
    #[serde(rename = "UT", alias = "ut")]
    Ut,
    /// 1.8 m Auxiliary Telescope.
    #[serde(rename = "AT", alias = "at")]
    At,
}

impl Telescope {
    /// Diameter used for the collecting area (m).
    pub fn diameter_m(self) -> f64 {
        match self {
            Telescope::Ut => UT_DIAMETER_M,
            Telescope::At => AT_DIAMETER_M,
        }
    }

    /// Collecting area π D²/4 (m²), no central obscuration (DESIGN.md §10).
    pub fn area_m2(self) -> f64 {
        let d = self.diameter_m();
        PI * d * d / 4.0
    }
}

impl fmt::Display for Telescope {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Telescope::Ut => "UT",
            Telescope::At => "AT",
        })
    }
}

impl FromStr for Telescope {
    type Err = SensitivityError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "ut" => Ok(Telescope::Ut),
            "at" => Ok(Telescope::At),
            _ => Err(SensitivityError::UnknownTelescope(s.to_string())),
        }
    }
}

/// Where the σ_sky used came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SigmaSkySource {
    /// Given by the user.
    User,
    /// The paper's value at this frame rate (909, 303 or 97 Hz).
    Measured,
    /// Variance interpolated linearly in the frame period between two measured rates.
    Interpolated,
    /// Outside 97–909 Hz: the value of the nearest measured rate.
    Nearest,
}

/// Default σ_sky (ADU per pixel) for a frame rate (Hz), and how it was obtained.
///
/// Measured values at 909/303/97 Hz; in between, the variance is linear in the frame period (read
/// noise constant, background and metrology light ∝ integration time); outside, the nearest
/// measured value — extrapolating a three-point fit would be a guess dressed up as a measurement.
pub fn default_sigma_sky_adu(frame_rate_hz: f64) -> (f64, SigmaSkySource) {
    for &(r, s) in &MEASURED_SIGMA_SKY_ADU {
        if (frame_rate_hz / r - 1.0).abs() < RATE_MATCH_TOL {
            return (s, SigmaSkySource::Measured);
        }
    }
    let (fast_r, fast_s) = MEASURED_SIGMA_SKY_ADU[0];
    let (_, slow_s) = MEASURED_SIGMA_SKY_ADU[MEASURED_SIGMA_SKY_ADU.len() - 1];
    if frame_rate_hz >= fast_r {
        return (fast_s, SigmaSkySource::Nearest);
    }
    let t = 1.0 / frame_rate_hz;
    for w in MEASURED_SIGMA_SKY_ADU.windows(2) {
        let (r0, s0) = w[0];
        let (r1, s1) = w[1];
        if frame_rate_hz <= r0 && frame_rate_hz > r1 {
            let (t0, t1) = (1.0 / r0, 1.0 / r1);
            let x = (t - t0) / (t1 - t0);
            let var = s0 * s0 + x * (s1 * s1 - s0 * s0);
            return (var.sqrt(), SigmaSkySource::Interpolated);
        }
    }
    // Slower than 97 Hz (and, for a caller that skipped validation, NaN or ≤ 0).
    (slow_s, SigmaSkySource::Nearest)
}

/// Inputs of the sensitivity calculation. [`Default`] gives the paper's UT case at 909 Hz.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensitivityParams {
    /// Telescope type (sets the diameter).
    pub telescope: Telescope,
    /// FT frame rate (Hz); the paper's are 909, 303 and 97 Hz, any positive rate is accepted.
    pub frame_rate_hz: f64,
    /// Detector integration time (s); `None`: the frame period 1/rate. Must not exceed it.
    pub dit_s: Option<f64>,
    /// Throughput, telescope to detected photo-electrons; default 0.01, the paper's figure, which
    /// includes the 50 % on-axis beam splitter (see `on_axis`).
    pub throughput: f64,
    /// `true` (default): on-axis (single-field) mode, the throughput above already includes the
    /// 50 % beam splitter and is used as given. `false`: off-axis (dual-field) mode, the FT star is
    /// not split and the effective throughput is twice the one given.
    pub on_axis: bool,
    /// Short edge of the band (µm).
    pub band_min_um: f64,
    /// Long edge of the band (µm).
    pub band_max_um: f64,
    /// Fringe visibility (contrast) V in (0, 1], instrumental × object × temporal.
    pub visibility: f64,
    /// Excess-noise factor F² ≥ 1 of the APD (1: pure Poisson).
    pub excess_noise_f2: f64,
    /// Background + read noise per pixel (ADU RMS); `None`: the paper's measured value for the rate.
    pub sigma_sky_adu: Option<f64>,
    /// Detector gain γ (ADU per photo-electron).
    pub gain_adu_per_e: f64,
    /// Spectral channels n_λ (6 for GRAVITY; in split polarization count both: 12).
    pub n_channels: u32,
    /// Outputs per baseline n_out with equally spaced phases (ABCD: 4); at least 3.
    pub outputs_per_baseline: u32,
    /// Pixels read and summed per output and channel n_x (1 or 2 for GRAVITY).
    pub pixels_per_output: u32,
    /// Number of telescopes combined (4 for GRAVITY); each beam feeds N_tel − 1 baselines.
    pub n_telescopes: u32,
    /// Atmospheric coherence time τ0 (s).
    pub tau0_s: f64,
}

impl Default for SensitivityParams {
    fn default() -> Self {
        SensitivityParams {
            telescope: Telescope::Ut,
            frame_rate_hz: 909.0,
            dit_s: None,
            throughput: 0.01,
            on_axis: true,
            band_min_um: 2.0,
            band_max_um: 2.4,
            visibility: 1.0,
            excess_noise_f2: 1.0,
            sigma_sky_adu: None,
            gain_adu_per_e: SAPHIRA_GAIN_ADU_PER_E,
            n_channels: 6,
            outputs_per_baseline: 4,
            pixels_per_output: 1,
            n_telescopes: 4,
            tau0_s: 0.010,
        }
    }
}

fn finite_positive(name: &'static str, v: f64) -> Result<(), SensitivityError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(name, v, "must be a finite number > 0"))
    }
}

impl SensitivityParams {
    /// The defaults for a telescope and frame rate.
    pub fn new(telescope: Telescope, frame_rate_hz: f64) -> Self {
        SensitivityParams {
            telescope,
            frame_rate_hz,
            ..Default::default()
        }
    }

    /// Rejects inputs without a physical meaning, naming the field.
    pub fn validate(&self) -> Result<(), SensitivityError> {
        finite_positive("frame_rate_hz", self.frame_rate_hz)?;
        if let Some(dit) = self.dit_s {
            finite_positive("dit_s", dit)?;
            if dit > (1.0 + 1e-9) / self.frame_rate_hz {
                return Err(invalid(
                    "dit_s",
                    dit,
                    "must not exceed the frame period 1/frame_rate_hz",
                ));
            }
        }
        if !(self.throughput.is_finite() && self.throughput > 0.0 && self.throughput <= 1.0) {
            return Err(invalid(
                "throughput",
                self.throughput,
                "must be a fraction in (0, 1]",
            ));
        }
        if self.effective_throughput() > 1.0 {
            return Err(invalid(
                "throughput",
                self.throughput,
                "off-axis doubles the on-axis throughput, which must then be ≤ 0.5",
            ));
        }
        finite_positive("band_min_um", self.band_min_um)?;
        finite_positive("band_max_um", self.band_max_um)?;
        if self.band_max_um <= self.band_min_um {
            return Err(invalid(
                "band_max_um",
                self.band_max_um,
                "must be larger than band_min_um",
            ));
        }
        if !(self.visibility.is_finite() && self.visibility > 0.0 && self.visibility <= 1.0) {
            return Err(invalid("visibility", self.visibility, "must be in (0, 1]"));
        }
        if !(self.excess_noise_f2.is_finite() && self.excess_noise_f2 >= 1.0) {
            return Err(invalid(
                "excess_noise_f2",
                self.excess_noise_f2,
                "must be ≥ 1 (1 = Poisson)",
            ));
        }
        if let Some(s) = self.sigma_sky_adu {
            if !(s.is_finite() && s >= 0.0) {
                return Err(invalid("sigma_sky_adu", s, "must be a finite number ≥ 0"));
            }
        }
        finite_positive("gain_adu_per_e", self.gain_adu_per_e)?;
        if self.n_channels < 1 {
            return Err(invalid("n_channels", self.n_channels.into(), "must be ≥ 1"));
        }
        if self.outputs_per_baseline < 3 {
            return Err(invalid(
                "outputs_per_baseline",
                self.outputs_per_baseline.into(),
                "must be ≥ 3 (fewer outputs cannot measure a phase)",
            ));
        }
        if self.pixels_per_output < 1 {
            return Err(invalid(
                "pixels_per_output",
                self.pixels_per_output.into(),
                "must be ≥ 1",
            ));
        }
        if self.n_telescopes < 2 {
            return Err(invalid(
                "n_telescopes",
                self.n_telescopes.into(),
                "must be ≥ 2",
            ));
        }
        finite_positive("tau0_s", self.tau0_s)?;
        Ok(())
    }

    /// Integration time per frame (s).
    pub fn dit(&self) -> f64 {
        self.dit_s.unwrap_or(1.0 / self.frame_rate_hz)
    }

    /// Throughput actually applied: doubled off-axis (no beam splitter on the FT star).
    pub fn effective_throughput(&self) -> f64 {
        if self.on_axis {
            self.throughput
        } else {
            2.0 * self.throughput
        }
    }

    /// σ_sky (ADU per pixel) used, and its source.
    pub fn sigma_sky(&self) -> (f64, SigmaSkySource) {
        match self.sigma_sky_adu {
            Some(s) => (s, SigmaSkySource::User),
            None => default_sigma_sky_adu(self.frame_rate_hz),
        }
    }

    /// Detected photons per second per telescope for K = 0.
    pub fn photon_rate_k0(&self) -> f64 {
        // ∫ F_λ λ/(hc) dλ over the band, F_λ flat: the µm² of (λ²/2) times 1e-6 m/µm for the λ.
        let band_um2 = (self.band_max_um.powi(2) - self.band_min_um.powi(2)) / 2.0;
        let per_m2 = KS_ZERO_POINT_W_M2_UM * band_um2 * 1e-6 / (PLANCK_J_S * SPEED_OF_LIGHT_M_S);
        per_m2 * self.telescope.area_m2() * self.effective_throughput()
    }

    /// The noise terms of the closed form (see the module documentation).
    pub fn noise(&self) -> NoiseTerms {
        let (sigma_sky, _) = self.sigma_sky();
        let read_noise_e = sigma_sky / self.gain_adu_per_e;
        let pixels_per_baseline =
            self.n_channels * self.outputs_per_baseline * self.pixels_per_output;
        let baselines_per_beam = self.n_telescopes - 1;
        NoiseTerms {
            visibility: self.visibility,
            excess_noise_f2: self.excess_noise_f2,
            read_noise_e,
            baselines_per_beam,
            pixels_per_baseline,
            pixels_per_telescope: f64::from(baselines_per_beam) * f64::from(pixels_per_baseline)
                / 2.0,
        }
    }
}

/// The quantities the per-DIT phase variance of an ideal combiner depends on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseTerms {
    /// Visibility V.
    pub visibility: f64,
    /// Excess-noise factor F².
    pub excess_noise_f2: f64,
    /// σ_e = σ_sky/γ, electrons RMS per pixel.
    pub read_noise_e: f64,
    /// b = N_tel − 1.
    pub baselines_per_beam: u32,
    /// n_pix = n_λ n_out n_x.
    pub pixels_per_baseline: u32,
    /// N_p = b n_pix / 2 (may be fractional for odd designs).
    pub pixels_per_telescope: f64,
}

impl NoiseTerms {
    /// Var Φ (rad²) per DIT for `n` detected photons per telescope per DIT:
    /// `b (F² N + N_p σ_e²) / (V² N²)`; +∞ without photons.
    pub fn phase_variance(&self, n: f64) -> f64 {
        if n <= 0.0 {
            return f64::INFINITY;
        }
        let b = f64::from(self.baselines_per_beam);
        let noise =
            b * (self.excess_noise_f2 * n + self.pixels_per_telescope * self.read_noise_e.powi(2));
        noise / (self.visibility * n).powi(2)
    }

    /// S/N = 1/√Var Φ per baseline per DIT.
    pub fn snr(&self, n: f64) -> f64 {
        if n <= 0.0 {
            return 0.0;
        }
        1.0 / self.phase_variance(n).sqrt()
    }

    /// S/N with photon noise only (σ_sky = 0): `V √(N / (b F²))`.
    pub fn snr_photon_only(&self, n: f64) -> f64 {
        let b = f64::from(self.baselines_per_beam);
        self.visibility * (n.max(0.0) / (b * self.excess_noise_f2)).sqrt()
    }

    /// Photons per telescope per DIT giving S/N `snr`: the positive root of
    /// `V² N² − s² b F² N − s² b N_p σ_e² = 0`.
    pub fn photons_for_snr(&self, snr: f64) -> f64 {
        let b = f64::from(self.baselines_per_beam);
        let s2 = snr * snr;
        let v2 = self.visibility * self.visibility;
        let lin = s2 * b * self.excess_noise_f2;
        let cst = s2 * b * self.pixels_per_telescope * self.read_noise_e.powi(2);
        (lin + (lin * lin + 4.0 * v2 * cst).sqrt()) / (2.0 * v2)
    }

    /// Photons per telescope per DIT giving S/N `snr` with photon noise only.
    pub fn photons_for_snr_photon_only(&self, snr: f64) -> f64 {
        let b = f64::from(self.baselines_per_beam);
        snr * snr * b * self.excess_noise_f2 / (self.visibility * self.visibility)
    }
}

/// Magnitudes at which the paper's limits are reached with these parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    /// The S/N threshold used below ([`SNR_TRACKING_LIMIT`]).
    pub snr_threshold: f64,
    /// K for one photon per telescope per coherence time (the "ultimate sensitivity").
    pub kmag_one_photon_per_tau0: f64,
    /// K for S/N = threshold per baseline per DIT, photon + σ_sky noise (the tracking limit).
    pub kmag_snr_threshold_per_dit: f64,
    /// The same with photon noise only (the paper's dotted curves of Fig. "fig:SNR").
    pub kmag_snr_threshold_per_dit_photon_only: f64,
    /// K for S/N = threshold per baseline per coherence time, photon noise only (the paper states
    /// K ≈ 16 for UTs; this closed form gives ≈ 15.4, see the module's tests).
    pub kmag_snr_threshold_per_tau0_photon_only: f64,
}

/// Everything `gravity-ft sensitivity` reports for one magnitude (serde, for `--json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensitivityResult {
    /// K magnitude.
    pub kmag: f64,
    /// The inputs, as given.
    pub params: SensitivityParams,
    /// Integration time per frame actually used (s).
    pub dit_s: f64,
    /// Throughput actually applied (doubled off-axis).
    pub effective_throughput: f64,
    /// Collecting area (m²).
    pub collecting_area_m2: f64,
    /// σ_sky used (ADU RMS per pixel).
    pub sigma_sky_adu: f64,
    /// Where σ_sky came from.
    pub sigma_sky_source: SigmaSkySource,
    /// σ_sky/γ (e⁻ RMS per pixel).
    pub read_noise_e: f64,
    /// Pixels per baseline n_pix (all channels, outputs and pixels per output).
    pub pixels_per_baseline: u32,
    /// Pixels per telescope N_p.
    pub pixels_per_telescope: f64,
    /// Detected photons per telescope per second.
    pub photons_per_s: f64,
    /// Detected photons per telescope per DIT.
    pub photons_per_dit: f64,
    /// Detected photons per telescope per coherence time τ0.
    pub photons_per_tau0: f64,
    /// Phase variance per baseline per DIT (rad²), Eq. "eq:varPhi" closed form.
    pub phase_variance_rad2: f64,
    /// S/N per baseline per DIT, photon (× F²) and σ_sky noise.
    pub snr_per_dit: f64,
    /// S/N per baseline per DIT with photon noise only.
    pub snr_photon_only_per_dit: f64,
    /// S/N of the phase averaged over the τ0/DIT frames of one coherence time: √(τ0/DIT)·S/N
    /// (meaningful for τ0 ≥ DIT).
    pub snr_per_tau0: f64,
    /// OPD noise per DIT, λ0/(2π S/N) at λ0 = 2.2 µm (nm) — the measurement term of Fig.
    /// "fig:OPDrms_snr".
    pub opd_noise_nm_per_dit: f64,
    /// Limiting magnitudes for these parameters.
    pub limits: Limits,
}

/// Photons per telescope per second for magnitude `kmag`.
pub fn photons_per_second(kmag: f64, params: &SensitivityParams) -> Result<f64, SensitivityError> {
    params.validate()?;
    if !kmag.is_finite() {
        return Err(invalid("kmag", kmag, "must be a finite magnitude"));
    }
    Ok(params.photon_rate_k0() * 10f64.powf(-0.4 * kmag))
}

fn kmag_for_rate(rate_per_s: f64, params: &SensitivityParams) -> f64 {
    -2.5 * (rate_per_s / params.photon_rate_k0()).log10()
}

/// K magnitude giving `photons_per_tau0` detected photons per telescope per coherence time (the
/// inverse of [`SensitivityResult::photons_per_tau0`]).
pub fn k_for_photons(
    photons_per_tau0: f64,
    params: &SensitivityParams,
) -> Result<f64, SensitivityError> {
    params.validate()?;
    finite_positive("photons_per_tau0", photons_per_tau0)?;
    Ok(kmag_for_rate(photons_per_tau0 / params.tau0_s, params))
}

/// K magnitude at which the expected S/N per baseline per DIT equals `snr`.
pub fn k_for_snr(snr: f64, params: &SensitivityParams) -> Result<f64, SensitivityError> {
    params.validate()?;
    finite_positive("snr", snr)?;
    let n = params.noise().photons_for_snr(snr);
    Ok(kmag_for_rate(n / params.dit(), params))
}

/// The full sensitivity summary for one magnitude.
pub fn evaluate(
    kmag: f64,
    params: &SensitivityParams,
) -> Result<SensitivityResult, SensitivityError> {
    let photons_per_s = photons_per_second(kmag, params)?;
    let dit = params.dit();
    let noise = params.noise();
    let (sigma_sky_adu, sigma_sky_source) = params.sigma_sky();
    let photons_per_dit = photons_per_s * dit;
    let var = noise.phase_variance(photons_per_dit);
    let snr = noise.snr(photons_per_dit);
    let s = SNR_TRACKING_LIMIT;
    let limits = Limits {
        snr_threshold: s,
        kmag_one_photon_per_tau0: kmag_for_rate(1.0 / params.tau0_s, params),
        kmag_snr_threshold_per_dit: kmag_for_rate(noise.photons_for_snr(s) / dit, params),
        kmag_snr_threshold_per_dit_photon_only: kmag_for_rate(
            noise.photons_for_snr_photon_only(s) / dit,
            params,
        ),
        kmag_snr_threshold_per_tau0_photon_only: kmag_for_rate(
            noise.photons_for_snr_photon_only(s) / params.tau0_s,
            params,
        ),
    };
    Ok(SensitivityResult {
        kmag,
        params: params.clone(),
        dit_s: dit,
        effective_throughput: params.effective_throughput(),
        collecting_area_m2: params.telescope.area_m2(),
        sigma_sky_adu,
        sigma_sky_source,
        read_noise_e: noise.read_noise_e,
        pixels_per_baseline: noise.pixels_per_baseline,
        pixels_per_telescope: noise.pixels_per_telescope,
        photons_per_s,
        photons_per_dit,
        photons_per_tau0: photons_per_s * params.tau0_s,
        phase_variance_rad2: var,
        snr_per_dit: snr,
        snr_photon_only_per_dit: noise.snr_photon_only(photons_per_dit),
        snr_per_tau0: snr * (params.tau0_s / dit).sqrt(),
        opd_noise_nm_per_dit: LAMBDA0_UM * 1e3 / (2.0 * PI * snr),
        limits,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Gamma, Normal, Poisson};

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    #[test]
    fn one_photon_per_tau0_on_a_ut_is_k_17_45() {
        // Sect. "sec:conclusion": UT, τ0 = 10 ms, 1 % throughput, full K band → K = 17.5;
        // DESIGN.md §10 with the 2MASS zero point and 2.0–2.4 µm: ≈ 17.45.
        let p = SensitivityParams::default();
        let k = k_for_photons(1.0, &p).unwrap();
        assert!((k - 17.5).abs() < 0.2, "K = {k}");
        assert!((k - 17.45).abs() < 0.01, "K = {k}");
        // Hand computation: 4.283e-10·0.4 W/m² / (hc/2.2 µm) · π·16 m² · 0.01 = 9.537e8 ph/s.
        assert!(
            rel(p.photon_rate_k0(), 9.537e8) < 1e-3,
            "{}",
            p.photon_rate_k0()
        );
        let r = evaluate(k, &p).unwrap();
        assert!(rel(r.photons_per_tau0, 1.0) < 1e-12);
        assert!(rel(r.limits.kmag_one_photon_per_tau0, k) < 1e-12);
    }

    #[test]
    fn band_integral_equals_band_centre_photon_energy() {
        let p = SensitivityParams::default();
        let centre_um = 0.5 * (p.band_min_um + p.band_max_um);
        let e_photon = PLANCK_J_S * SPEED_OF_LIGHT_M_S / (centre_um * 1e-6);
        let power = KS_ZERO_POINT_W_M2_UM * (p.band_max_um - p.band_min_um);
        let expected = power / e_photon * p.telescope.area_m2() * p.throughput;
        assert!(rel(p.photon_rate_k0(), expected) < 1e-12);
    }

    #[test]
    fn photons_scale_with_magnitude_diameter_and_throughput() {
        let ut = SensitivityParams::default();
        let n = |k: f64, p: &SensitivityParams| photons_per_second(k, p).unwrap();
        // 10^(−0.4 K): 2.5 mag is a factor 10, 1 mag a factor 10^0.4.
        assert!(rel(n(10.0, &ut) / n(12.5, &ut), 10.0) < 1e-12);
        assert!(rel(n(3.0, &ut) / n(4.0, &ut), 10f64.powf(0.4)) < 1e-12);
        // D²: UT/AT = (8/1.8)² = 19.75.
        let at = SensitivityParams::new(Telescope::At, 909.0);
        let ratio = n(9.0, &ut) / n(9.0, &at);
        assert!(rel(ratio, (8.0f64 / 1.8).powi(2)) < 1e-12, "{ratio}");
        assert!((ratio - 19.753).abs() < 1e-3);
        // Throughput is linear; off-axis doubles it (no beam splitter on the FT star).
        let t2 = SensitivityParams {
            throughput: 0.02,
            ..ut.clone()
        };
        assert!(rel(n(9.0, &t2) / n(9.0, &ut), 2.0) < 1e-12);
        let off = SensitivityParams {
            on_axis: false,
            ..ut.clone()
        };
        assert!(rel(n(9.0, &off) / n(9.0, &ut), 2.0) < 1e-12);
        // Per DIT = per second × frame period unless a DIT is given.
        let r = evaluate(9.0, &ut).unwrap();
        assert!(rel(r.photons_per_dit, r.photons_per_s / 909.0) < 1e-12);
        let short = SensitivityParams {
            dit_s: Some(0.5e-3),
            ..ut.clone()
        };
        assert!(
            rel(
                evaluate(9.0, &short).unwrap().photons_per_dit,
                r.photons_per_s * 0.5e-3
            ) < 1e-12
        );
    }

    #[test]
    fn inverse_round_trips() {
        for (tel, rate, tau0) in [(Telescope::Ut, 909.0, 0.01), (Telescope::At, 97.0, 0.003)] {
            let p = SensitivityParams {
                tau0_s: tau0,
                ..SensitivityParams::new(tel, rate)
            };
            for k in [5.0, 10.0, 14.3] {
                let r = evaluate(k, &p).unwrap();
                assert!((k_for_photons(r.photons_per_tau0, &p).unwrap() - k).abs() < 1e-9);
                assert!((k_for_snr(r.snr_per_dit, &p).unwrap() - k).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn sigma_sky_defaults() {
        assert_eq!(
            default_sigma_sky_adu(909.0),
            (4.0, SigmaSkySource::Measured)
        );
        assert_eq!(
            default_sigma_sky_adu(1.0 / 0.0011),
            (4.0, SigmaSkySource::Measured)
        );
        assert_eq!(
            default_sigma_sky_adu(303.0),
            (5.0, SigmaSkySource::Measured)
        );
        assert_eq!(default_sigma_sky_adu(97.0), (8.0, SigmaSkySource::Measured));
        assert_eq!(
            default_sigma_sky_adu(2000.0),
            (4.0, SigmaSkySource::Nearest)
        );
        assert_eq!(default_sigma_sky_adu(50.0), (8.0, SigmaSkySource::Nearest));
        assert_eq!(
            default_sigma_sky_adu(f64::NAN),
            (8.0, SigmaSkySource::Nearest)
        );
        // 500 Hz: period 2 ms between 1.1 ms (16 ADU²) and 3.3 ms (25 ADU²).
        let (s, src) = default_sigma_sky_adu(500.0);
        assert_eq!(src, SigmaSkySource::Interpolated);
        let x: f64 = (1.0 / 500.0 - 1.0 / 909.0) / (1.0 / 303.0 - 1.0 / 909.0);
        assert!((s - (16.0 + 9.0 * x).sqrt()).abs() < 1e-12, "{s}");
        assert!(s > 4.0 && s < 5.0);
        let (s, _) = default_sigma_sky_adu(150.0);
        assert!(s > 5.0 && s < 8.0);
    }

    #[test]
    fn snr_closed_form_hand_values() {
        // 909 Hz: σ_e² = (4/7)², N_p = 36. N = 100: Var = 3 (100 + 36·16/49)/100².
        let p = SensitivityParams::default();
        let nt = p.noise();
        assert_eq!(nt.pixels_per_baseline, 24);
        assert_eq!(nt.pixels_per_telescope, 36.0);
        let var = 3.0 * (100.0 + 36.0 * 16.0 / 49.0) / 1e4;
        assert!(rel(nt.phase_variance(100.0), var) < 1e-12);
        assert!((nt.snr(100.0) - 5.4614).abs() < 1e-4, "{}", nt.snr(100.0));
        assert!(rel(nt.snr_photon_only(300.0), 10.0) < 1e-12);
        // S/N 1.5 per DIT needs 12.9 photons per telescope per DIT at 909 Hz.
        let n15 = nt.photons_for_snr(1.5);
        assert!((n15 - 12.91).abs() < 0.01, "{n15}");
        assert!(rel(nt.snr(n15), 1.5) < 1e-12);
        // Visibility and F² enter as V/√F² at the photon limit and V alone at the read limit.
        let half = SensitivityParams {
            visibility: 0.5,
            excess_noise_f2: 2.0,
            ..p.clone()
        };
        assert!(
            rel(
                half.noise().snr_photon_only(300.0),
                0.5 * 10.0 / 2f64.sqrt()
            ) < 1e-12
        );
        // Split polarization = twice the channels: 72 pixels per telescope.
        let split = SensitivityParams {
            n_channels: 12,
            ..p
        };
        assert_eq!(split.noise().pixels_per_telescope, 72.0);
    }

    #[test]
    fn paper_limits_as_this_model_gives_them() {
        // Documents, as numbers, where this closed form puts the paper's statements.
        let ut = |rate: f64| SensitivityParams::new(Telescope::Ut, rate);
        let r909 = evaluate(10.0, &ut(909.0)).unwrap();
        let r97 = evaluate(10.0, &ut(97.0)).unwrap();
        // Tracking limit S/N 1.5 per DIT on a UT at 1 %: K ≈ 12.3 (909 Hz), 14.2 (97 Hz) — the
        // paper extrapolates K ≈ 12.5 from the ATs.
        assert!((r909.limits.kmag_snr_threshold_per_dit - 12.28).abs() < 0.02);
        assert!((r97.limits.kmag_snr_threshold_per_dit - 14.15).abs() < 0.02);
        // "S/N of 1.5 per baseline and per coherence time ... K of 16": with each beam split over
        // three baselines (S/N² = N/3) this is K ≈ 15.4; the paper's 16 would need S/N² ≈ N.
        let k = r909.limits.kmag_snr_threshold_per_tau0_photon_only;
        assert!((k - 15.38).abs() < 0.02, "{k}");
    }

    #[test]
    fn invalid_inputs_are_named() {
        let p = SensitivityParams {
            throughput: -0.01,
            ..Default::default()
        };
        let e = p.validate().unwrap_err();
        assert!(
            matches!(
                e,
                SensitivityError::Invalid {
                    name: "throughput",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("throughput"));
        let p = SensitivityParams {
            band_min_um: 2.4,
            band_max_um: 2.0,
            ..Default::default()
        };
        assert!(matches!(
            p.validate(),
            Err(SensitivityError::Invalid {
                name: "band_max_um",
                ..
            })
        ));
        let p = SensitivityParams {
            dit_s: Some(0.01),
            ..Default::default()
        };
        assert!(matches!(
            p.validate(),
            Err(SensitivityError::Invalid { name: "dit_s", .. })
        ));
        let p = SensitivityParams {
            throughput: 0.6,
            on_axis: false,
            ..Default::default()
        };
        assert!(p.validate().is_err());
        let p = SensitivityParams {
            outputs_per_baseline: 2,
            ..Default::default()
        };
        assert!(p.validate().is_err());
        assert!(evaluate(f64::NAN, &SensitivityParams::default()).is_err());
        assert!(k_for_photons(0.0, &SensitivityParams::default()).is_err());
        assert!("vlt".parse::<Telescope>().is_err());
        assert_eq!(" At ".parse::<Telescope>().unwrap(), Telescope::At);
    }

    #[test]
    fn result_serialises() {
        // The CLI's --json goes through serde_json; toml (a library dependency) exercises the
        // same derives here.
        let r = evaluate(10.0, &SensitivityParams::default()).unwrap();
        let all = toml::to_string(&r).unwrap();
        assert!(all.contains("snr_per_dit"), "{all}");
        let back: SensitivityResult = toml::from_str(&all).unwrap();
        assert_eq!(back, r);
        let t = toml::to_string(&r.params).unwrap();
        assert!(t.contains("telescope = \"UT\""), "{t}");
        let back: SensitivityParams = toml::from_str(&t).unwrap();
        assert_eq!(back, r.params);
    }

    /// One Monte-Carlo run of one baseline of an ideal combiner, processed as the real-time code
    /// does: pixel variance from the pixel values (Sect. "sec:snr"), ABCD rows of the P2VM,
    /// Eq. "eq:varPhi" with its 5-DIT averages.
    struct McOut {
        /// Sample variance of the phase error linearised about the truth,
        /// Im(e^{−iφ}ΣΓ̂)/|ΣEΓ̂| — the quantity Var Φ stands for.
        true_var: f64,
        /// Mean of the Eq. "eq:varPhi" estimator over the DITs with a full 5-DIT buffer.
        est_mean: f64,
        /// Mean numerator Σ_λ(Var Re + Var Im) per DIT, in e⁻².
        num_e2: f64,
        n: usize,
    }

    fn monte_carlo(p: &SensitivityParams, photons_per_dit: f64, n_dit: usize, seed: u64) -> McOut {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (sigma, _) = p.sigma_sky();
        let gamma = p.gain_adu_per_e;
        let f2 = p.excess_noise_f2;
        let b = f64::from(p.n_telescopes - 1);
        let nout = p.outputs_per_baseline as usize;
        let nl = p.n_channels as usize;
        let v = p.visibility;
        let phi = 0.7_f64;
        // Photon spectrum of a flat F_λ: ∝ λ across the band (the closed form must not care).
        let lam: Vec<f64> = (0..nl)
            .map(|l| p.band_min_um + (l as f64 + 0.5) * (p.band_max_um - p.band_min_um) / nl as f64)
            .collect();
        let lsum: f64 = lam.iter().sum();
        let theta: Vec<f64> = (0..nout)
            .map(|k| 2.0 * PI * k as f64 / nout as f64)
            .collect();
        // Mean electrons per pixel (n_x pixels summed per output) and their Poisson laws.
        let mut laws = Vec::new();
        let mut mean_gamma_abs = 0.0;
        for &l in &lam {
            let a = photons_per_dit * l / lsum / (b * nout as f64);
            mean_gamma_abs += nout as f64 * a * v * gamma;
            for &t in &theta {
                laws.push(Poisson::new(2.0 * a * (1.0 + v * (phi - t).cos())).unwrap());
            }
        }
        let read = Normal::new(0.0, sigma * f64::from(p.pixels_per_output).sqrt()).unwrap();
        let nx = f64::from(p.pixels_per_output);
        let (ephi_re, ephi_im) = (phi.cos(), -phi.sin());

        let mut ring = [(0.0f64, 0.0f64, 0.0f64); 5];
        let (mut sx, mut sxx, mut est_sum, mut num_sum) = (0.0, 0.0, 0.0, 0.0);
        let mut n_est = 0usize;
        for d in 0..n_dit {
            let (mut g_re, mut g_im, mut num) = (0.0, 0.0, 0.0);
            for (i, law) in laws.iter().enumerate() {
                let photons = law.sample(&mut rng);
                let electrons = if f2 > 1.0 && photons > 0.0 {
                    // Sum of `photons` gains of mean 1 and variance F² − 1.
                    Gamma::new(photons / (f2 - 1.0), f2 - 1.0)
                        .unwrap()
                        .sample(&mut rng)
                } else {
                    photons
                };
                let q = gamma * electrons + read.sample(&mut rng);
                // Var(q) = σ_sky² + F² γ (q − q_sky), q_sky = 0 (sky-subtracted), per summed output.
                let var_q = nx * sigma * sigma + f2 * gamma * q;
                let t = theta[i % nout];
                g_re += q * t.cos();
                g_im += q * t.sin();
                num += var_q;
            }
            // The phase error about the truth, linearised: Im(e^{−iφ} ΣΓ̂) / |ΣEΓ̂|.
            let x = (g_im * ephi_re + g_re * ephi_im) / mean_gamma_abs;
            sx += x;
            sxx += x * x;
            ring[d % 5] = (g_re, g_im, num);
            num_sum += num / (gamma * gamma);
            if d >= 4 {
                let (mut r, mut im, mut nm) = (0.0, 0.0, 0.0);
                for &(a, c, e) in &ring {
                    r += a / 5.0;
                    im += c / 5.0;
                    nm += e / 5.0;
                }
                est_sum += nm / (2.0 * (r * r + im * im));
                n_est += 1;
            }
        }
        let m = n_dit as f64;
        McOut {
            true_var: (sxx - sx * sx / m) / (m - 1.0),
            est_mean: est_sum / n_est as f64,
            num_e2: num_sum / m,
            n: n_dit,
        }
    }

    /// Relative tolerance on a sample variance of `m` near-Gaussian draws: its relative standard
    /// error is √(2/(m−1)); five of them make a false alarm a < 1e-6 event.
    fn var_tol(m: usize) -> f64 {
        5.0 * (2.0 / (m as f64 - 1.0)).sqrt()
    }

    #[test]
    fn monte_carlo_high_snr_photon_and_read_noise_balanced() {
        // 2000 photons per telescope per DIT and σ_e² = 2000/36 so that photon and pixel noise
        // contribute equally, V = 0.8: S/N ≈ 14.6, where the estimator's own bias (below) is 0.2 %.
        let sigma_e2 = 2000.0 / 36.0;
        let p = SensitivityParams {
            visibility: 0.8,
            sigma_sky_adu: Some(7.0 * f64::sqrt(sigma_e2)),
            frame_rate_hz: 97.0,
            ..Default::default()
        };
        let n = 2000.0;
        let nt = p.noise();
        let var = nt.phase_variance(n);
        let mc = monte_carlo(&p, n, 100_000, 1);
        eprintln!(
            "balanced: VarΦ {var:.6e}, MC {:.6e}, estimator {:.6e}",
            mc.true_var, mc.est_mean
        );
        // The numerator of Eq. "eq:varPhi" is unbiased: n_pix σ_e² + 2 F² N / b, to its own noise
        // (a sum of 24 pixel values per DIT; 0.1 % is > 10 standard errors).
        let num = nt.pixels_per_baseline as f64 * sigma_e2 + 2.0 * n / 3.0;
        assert!(rel(mc.num_e2, num) < 1e-3, "{} vs {num}", mc.num_e2);
        assert!(
            rel(mc.true_var, var) < var_tol(mc.n),
            "MC {} vs {var}",
            mc.true_var
        );
        // Estimator: first-order bias +2VarΦ/5 (|⟨Γ⟩₅|² in the denominator, Jensen) −2F⁴/(5Σ)
        // (photon noise common to numerator and Γ̂) is 0.14 % here; its noise averages to
        // < 0.05 %: 1 % is a generous bound that a wrong closed form (factors of 2 or 3) breaks.
        assert!(
            rel(mc.est_mean, var) < 0.01,
            "estimator {} vs {var}",
            mc.est_mean
        );
    }

    #[test]
    fn monte_carlo_gravity_909hz_with_excess_noise() {
        // The paper's operating point: 909 Hz, σ_sky = 4 ADU, γ = 7, V = 1, and an APD excess
        // noise F² = 2 (the "50 % because of the amplification" of Sect. "sec:conclusion"),
        // 60 photons per telescope per DIT: S/N ≈ 3.0, near the tracking limit.
        let p = SensitivityParams {
            excess_noise_f2: 2.0,
            ..Default::default()
        };
        let n = 60.0;
        let nt = p.noise();
        let var = nt.phase_variance(n);
        assert!((nt.snr(n) - 3.02).abs() < 0.01, "{}", nt.snr(n));
        let mc = monte_carlo(&p, n, 100_000, 2);
        eprintln!(
            "909 Hz F²=2: VarΦ {var:.6e}, MC {:.6e}, estimator {:.6e}",
            mc.true_var, mc.est_mean
        );
        assert!(
            rel(mc.true_var, var) < var_tol(mc.n),
            "MC {} vs {var}",
            mc.true_var
        );
        // At this S/N the 5-DIT estimator carries a known first-order bias (see above):
        // E[est] ≈ VarΦ (1 + 2VarΦ/5 − 2F⁴/(5Σ)), Σ the numerator in e⁻²: +2.6 % here.
        let sum = nt.pixels_per_baseline as f64 * nt.read_noise_e.powi(2) + 2.0 * 2.0 * n / 3.0;
        let first_order = var * (1.0 + 2.0 * var / 5.0 - 2.0 * 4.0 / (5.0 * sum));
        // Second-order terms are O((2VarΦ/5)²) ≈ 0.2 %; the estimator's noise averages to 0.2 %.
        assert!(
            rel(mc.est_mean, first_order) < 0.01,
            "est {} vs {first_order} ({var})",
            mc.est_mean
        );
        assert!(rel(mc.est_mean, var) < 0.05);
    }
}
