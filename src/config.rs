//! The one typed configuration of the real-time core, with the paper's defaults.
//!
//! Every parameter of DESIGN.md §4 lives here. The configuration is serde-serialisable (TOML is
//! accepted with `--config`; every value may be overridden) and [`CoreConfig::validate`] rejects
//! values that would make the loop meaningless with an error naming the field.
//!
//! Defaults and where they come from (the paper's where it gives one, an assumption otherwise —
//! assumptions are listed in `docs/assumptions.md`):
//! - `snr_pd = 1.5` (Sect. "sec:I"), `snr_gd = 2.0` (assumption, > snr_pd as the paper requires);
//! - averaging lengths 5 / 40 / 300 DIT (Sects. "sec:snr", "sec:gd", "sec:cp");
//! - `n_dit = 3` at 909 Hz, 2 below (Sect. "sec:kalCommand");
//! - GD gain 0.03 per DIT: a well-damped integrator on the 40-DIT average (DESIGN.md §8);
//! - dead zone half-width `2π/R` (DESIGN.md §4 item 8);
//! - fringe-search factors (−2.75, −1.75, 1.25, 3.25) (Sect. "sec:fringeSearch"), speed
//!   `2π/120` rad per DIT per unit factor (≈ 17 µm/s at 909 Hz, DESIGN.md §4 item 10);
//! - piezo taps of Table "tb:gain";
//! - piezo range 60 µm of OPD, offload time constant 1 s (assumptions, DESIGN.md §4 item 12);
//! - phase-delay controller `asymptotic` (the paper's); `time_varying` is the covariance-propagating
//!   filter of the paper's conclusion, offered by `replay --controller` (DESIGN.md §4 end).

use crate::geometry::{N_BASE, N_TEL};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Order of the atmosphere/vibration AR model of the phase-delay controller (Sect. "sec:eqState").
pub const AR_ORDER: usize = 30;
/// Number of piezo FIR taps (Table "tb:gain").
pub const PIEZO_TAPS: usize = 5;

/// Piezo taps of Table "tb:gain" (rad/V), per beam, delays of 1..5 DIT at 909 Hz.
pub const TABLE_GAIN_TAPS: [[f64; PIEZO_TAPS]; N_TEL] = [
    [0.16, -0.15, 6.52, 9.61, 1.31],
    [-0.03, 0.09, 4.08, 9.01, 4.72],
    [-0.22, 0.11, 3.56, 7.12, 7.05],
    [-0.10, 0.12, 4.41, 11.14, 1.85],
];

/// An invalid configuration value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid configuration: {field} = {value}: {reason}")]
pub struct ConfigError {
    /// Dotted path of the field (`gd.gain`).
    pub field: String,
    /// The offending value, printed.
    pub value: String,
    /// Why it is rejected.
    pub reason: String,
}

fn bad(field: &str, value: impl std::fmt::Display, reason: &str) -> ConfigError {
    ConfigError {
        field: field.into(),
        value: value.to_string(),
        reason: reason.into(),
    }
}

/// Whole configuration of the real-time core.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoreConfig {
    /// Frame rate of the fringe tracker in Hz (909, 303 or 97 at the telescope).
    pub rate_hz: f64,
    /// Reference wavelength λ0 in µm (phase units are radians of phase delay at λ0).
    pub lambda0_um: f64,
    /// Ratio between phase delay and group delay; `None`: `R = (1/λ0) / mean|Δ(1/λ)|`.
    pub r_factor: Option<f64>,
    /// S/N threshold that disables a baseline (`s/n_threshold^GD`, Sect. "sec:I").
    pub snr_gd: f64,
    /// S/N threshold of the phase-delay pseudo-inverse (`s/n_threshold^PD`, Eq. "eq:sinvPD").
    pub snr_pd: f64,
    /// Estimator averaging lengths.
    pub averaging: AveragingConfig,
    /// Pixel processing.
    pub pixels: PixelConfig,
    /// Dispersion coefficient D per baseline (rad), Sect. "sec:pd".
    pub dispersion: [f64; N_BASE],
    /// State machine.
    pub state_machine: StateMachineConfig,
    /// Telescope-loss detection from the flux.
    pub telescope_loss: TelescopeLossConfig,
    /// Group-delay controller.
    pub gd: GdConfig,
    /// π modulation synchronised with the science detector (Eq. "eq:seq").
    pub modulation: ModulationConfig,
    /// Fringe search.
    pub search: SearchConfig,
    /// Phase-delay (Kalman) controller.
    pub pd: PdConfig,
    /// Piezo actuators.
    pub piezo: PiezoConfig,
    /// Delay-line offload.
    pub offload: OffloadConfig,
}

/// Averaging lengths of the estimators, in DIT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AveragingConfig {
    /// Coherent average of the phase-variance estimator (Eq. "eq:varPhi").
    pub variance: usize,
    /// Average of Γ'' for the group delay (Eq. "eq:psiavg") and of Var Φ for the weights.
    pub group_delay: usize,
    /// Average of the bispectra for the closure phases and of Var Φ for the triangle choice.
    pub closure: usize,
}

/// Pixel processing (DESIGN.md §4 item 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PixelConfig {
    /// APD excess-noise factor F² in `Var(q) = σ_sky² + F²·γ·(q − q_sky)`.
    pub excess_noise_f2: f64,
    /// Pixels at or above this value (ADU, raw) are excluded; `None`: no saturation test.
    pub saturation_adu: Option<f64>,
}

/// State machine (Sect. "sec:fringeSearch").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StateMachineConfig {
    /// Rank of `I_GD⁶` that means "tracking": 3 for four telescopes, 2 or 1 in degraded modes.
    pub target_rank: usize,
    /// Time the rank must stay below target before TRACKING → SEARCHING (s).
    pub searching_delay_s: f64,
    /// Start in SEARCHING (the operator has started the fringe tracker) rather than IDLE.
    pub start_searching: bool,
}

/// Telescope loss (Fig. "fig:loss"): telescope t is lost when `F_t < fraction · ⟨mean F⟩_window`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TelescopeLossConfig {
    /// The factor k (assumption: 0.25).
    pub fraction: f64,
    /// Length of the moving average of the mean flux (s; assumption: 1 s).
    pub window_s: f64,
}

/// Group-delay controller (Sect. "sec:control2").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GdConfig {
    /// Integrator gain per DIT, in Ψ units (the integrator converts to phase delay with R).
    pub gain: f64,
    /// Dead-zone half-width in units of `2π/R`.
    pub dead_zone: f64,
}

/// π modulation (Sect. "sec:fringe").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModulationConfig {
    /// Apply the modulation.
    pub enabled: bool,
    /// Science-detector DIT (s): the pattern switches at each science frame.
    pub science_dit_s: f64,
    /// Start of the first whole science frame after the acquisition start (s, 0 by default):
    /// at the telescope nothing makes the science detector start with the FT's acquisition.
    /// With a start `s > 0` the DITs before it are frame 0 (a partial frame) and frame `k ≥ 1`
    /// covers `s + [k − 1, k)·DIT₂`.
    pub first_frame_s: f64,
}

impl ModulationConfig {
    /// The science frame of a DIT at `time_s` (s since the acquisition start).
    pub fn frame_at(&self, time_s: f64) -> u64 {
        if self.first_frame_s > 0.0 {
            ((time_s - self.first_frame_s) / self.science_dit_s + 1.0)
                .floor()
                .max(0.0) as u64
        } else {
            (time_s / self.science_dit_s).floor().max(0.0) as u64
        }
    }
}

/// Fringe search (DESIGN.md §4 item 10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchConfig {
    /// Per-beam scaling factors of the sawtooth.
    pub factors: [f64; N_TEL],
    /// Sawtooth speed per unit factor, radians of phase per DIT.
    pub speed_rad_per_dit: f64,
    /// Amplitude increment of the sawtooth per half period, per unit factor, in µm of OPD.
    pub amplitude_step_um: f64,
}

/// Phase-delay controller (Sect. "sec:control3").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PdConfig {
    /// Enable the phase-delay controller (off: GD-only tracking).
    pub enabled: bool,
    /// Prediction horizon n_DIT of Eq. "eq:ucompd"; `None`: 3 at ≥ 600 Hz, 2 below.
    pub n_dit: Option<usize>,
    /// AR(30) first rows `v_1..v_30` per baseline; `None`: random walk (1, 0, …, 0).
    pub ar: Option<Vec<Vec<f64>>>,
    /// Innovation variance σ_v² per baseline (rad²) for the Riccati equation.
    pub sigma_v2: [f64; N_BASE],
    /// Measurement-noise variance Σ_w per baseline (rad²) for the Riccati equation.
    pub sigma_w2: [f64; N_BASE],
    /// Explicit Kalman gains (30 per baseline); `None`: the asymptotic gain from the Riccati
    /// equation with `sigma_v2` and `sigma_w2`.
    pub kalman_gain: Option<Vec<Vec<f64>>>,
    /// Which Kalman filter runs the AR(30) states: the paper's asymptotic gain (default), or the
    /// time-varying filter of its conclusion (Sect. "Have we reached the ultimate accuracy?") that
    /// propagates the covariance every DIT with that DIT's measured Var Φ. Left out of the TOML
    /// when it is the default, so that configurations written before the field existed (and the
    /// products that embed them) are unchanged; a missing field reads as `asymptotic`.
    #[serde(skip_serializing_if = "PdController::is_asymptotic")]
    pub controller: PdController,
}

/// The Kalman filter of the phase-delay controller (`pd.controller` in TOML).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PdController {
    /// The asymptotic Kalman gain of Sect. "sec:kalFilter": `G_PD` from the algebraic Riccati
    /// equation with the configured `sigma_v2`, `sigma_w2` (or the explicit `kalman_gain`),
    /// fixed for the exposure. The paper's controller.
    #[default]
    Asymptotic,
    /// The time-varying Kalman filter suggested in the paper's conclusion: per baseline the
    /// prediction covariance `Σ⁻ = A_V Σ A_Vᵀ + σ_v² e₁e₁ᵀ` is propagated every DIT and the gain
    /// `K = Σ⁻e₁ / (e₁ᵀΣ⁻e₁ + Var Φ)` uses that DIT's measured phase variance; it starts from the
    /// asymptotic solution of `sigma_v2`, `sigma_w2` (see `rt::pd`). `kalman_gain` must be unset.
    TimeVarying,
}

impl PdController {
    /// True for the default, [`PdController::Asymptotic`] (serde skips it when writing).
    pub fn is_asymptotic(&self) -> bool {
        *self == PdController::Asymptotic
    }
}

/// Piezo actuators (Table "tb:gain").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PiezoConfig {
    /// FIR taps a_1..a_5 (rad/V) per beam; the static gain is their sum.
    pub taps: [[f64; PIEZO_TAPS]; N_TEL],
    /// Full range of each piezo, µm of OPD; commands are clipped to ± half of it.
    pub range_um: f64,
}

/// VLTI delay-line offload (DESIGN.md §4 item 12).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OffloadConfig {
    /// Enable the offload.
    pub enabled: bool,
    /// Time constant (s) of `DL_n = DL_{n−1} + k_off·u_piezo,n−1`, `k_off = 1/(τ·rate)`.
    pub time_constant_s: f64,
    /// Pure delay (DIT) between a delay-line command and its effect on the phase.
    pub delay_dit: usize,
}

impl Default for CoreConfig {
    fn default() -> Self {
        CoreConfig {
            rate_hz: 909.0,
            lambda0_um: 2.2,
            r_factor: None,
            snr_gd: 2.0,
            snr_pd: 1.5,
            averaging: AveragingConfig::default(),
            pixels: PixelConfig::default(),
            dispersion: [0.0; N_BASE],
            state_machine: StateMachineConfig::default(),
            telescope_loss: TelescopeLossConfig::default(),
            gd: GdConfig::default(),
            modulation: ModulationConfig::default(),
            search: SearchConfig::default(),
            pd: PdConfig::default(),
            piezo: PiezoConfig::default(),
            offload: OffloadConfig::default(),
        }
    }
}

impl Default for AveragingConfig {
    fn default() -> Self {
        AveragingConfig {
            variance: 5,
            group_delay: 40,
            closure: 300,
        }
    }
}

impl Default for PixelConfig {
    fn default() -> Self {
        PixelConfig {
            excess_noise_f2: 1.0,
            saturation_adu: None,
        }
    }
}

impl Default for StateMachineConfig {
    fn default() -> Self {
        StateMachineConfig {
            target_rank: 3,
            searching_delay_s: 1.0,
            start_searching: true,
        }
    }
}

impl Default for TelescopeLossConfig {
    fn default() -> Self {
        TelescopeLossConfig {
            fraction: 0.25,
            window_s: 1.0,
        }
    }
}

impl Default for GdConfig {
    fn default() -> Self {
        GdConfig {
            gain: 0.03,
            dead_zone: 1.0,
        }
    }
}

impl Default for ModulationConfig {
    fn default() -> Self {
        ModulationConfig {
            enabled: true,
            science_dit_s: 0.5,
            first_frame_s: 0.0,
        }
    }
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig {
            factors: [-2.75, -1.75, 1.25, 3.25],
            speed_rad_per_dit: 2.0 * PI / 120.0,
            amplitude_step_um: 2.0,
        }
    }
}

impl Default for PdConfig {
    fn default() -> Self {
        PdConfig {
            enabled: true,
            n_dit: None,
            ar: None,
            sigma_v2: [0.05; N_BASE],
            sigma_w2: [0.1; N_BASE],
            kalman_gain: None,
            controller: PdController::Asymptotic,
        }
    }
}

impl Default for PiezoConfig {
    fn default() -> Self {
        PiezoConfig {
            taps: TABLE_GAIN_TAPS,
            range_um: 60.0,
        }
    }
}

impl Default for OffloadConfig {
    fn default() -> Self {
        OffloadConfig {
            enabled: true,
            time_constant_s: 1.0,
            delay_dit: 2,
        }
    }
}

impl CoreConfig {
    /// Parse a TOML document; missing values take their defaults. The result is validated.
    pub fn from_toml(text: &str) -> Result<CoreConfig, ConfigError> {
        let cfg: CoreConfig = toml::from_str(text)
            .map_err(|e| bad("(toml)", "…", &e.to_string().replace('\n', " ")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The configuration as a TOML document (written into every product's header or sidecar).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the configuration is always serialisable")
    }

    /// Prediction horizon n_DIT: configured, or 3 at ≥ 600 Hz and 2 below (Sect. "sec:kalCommand").
    pub fn n_dit(&self) -> usize {
        self.pd
            .n_dit
            .unwrap_or(if self.rate_hz >= 600.0 { 3 } else { 2 })
    }

    /// A duration in seconds as a whole number of DIT at the configured rate (at least 1).
    pub fn dits(&self, seconds: f64) -> usize {
        ((seconds * self.rate_hz).round() as usize).max(1)
    }

    /// Reject values that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |f: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(f, v, "must be finite and > 0"))
            }
        };
        let nonneg = |f: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(bad(f, v, "must be finite and ≥ 0"))
            }
        };
        pos("rate_hz", self.rate_hz)?;
        pos("lambda0_um", self.lambda0_um)?;
        if let Some(r) = self.r_factor {
            pos("r_factor", r)?;
        }
        pos("snr_gd", self.snr_gd)?;
        pos("snr_pd", self.snr_pd)?;
        if self.snr_pd > self.snr_gd {
            return Err(bad(
                "snr_pd",
                self.snr_pd,
                "the paper requires snr_pd < snr_gd (Sect. \"Thresholds and S/N management\")",
            ));
        }
        let a = &self.averaging;
        for (f, v) in [
            ("averaging.variance", a.variance),
            ("averaging.group_delay", a.group_delay),
            ("averaging.closure", a.closure),
        ] {
            if v == 0 || v > 100_000 {
                return Err(bad(f, v, "must be between 1 and 100000 DIT"));
            }
        }
        pos("pixels.excess_noise_f2", self.pixels.excess_noise_f2)?;
        if let Some(s) = self.pixels.saturation_adu {
            if s.is_nan() {
                return Err(bad("pixels.saturation_adu", s, "must be a number"));
            }
        }
        for (b, &d) in self.dispersion.iter().enumerate() {
            if !d.is_finite() {
                return Err(bad(&format!("dispersion[{b}]"), d, "must be finite"));
            }
        }
        let sm = &self.state_machine;
        if !(1..=3).contains(&sm.target_rank) {
            return Err(bad(
                "state_machine.target_rank",
                sm.target_rank,
                "must be 1, 2 or 3",
            ));
        }
        nonneg("state_machine.searching_delay_s", sm.searching_delay_s)?;
        let tl = &self.telescope_loss;
        if !(0.0..1.0).contains(&tl.fraction) {
            return Err(bad(
                "telescope_loss.fraction",
                tl.fraction,
                "must be in [0, 1)",
            ));
        }
        pos("telescope_loss.window_s", tl.window_s)?;
        if !(self.gd.gain.is_finite() && self.gd.gain > 0.0 && self.gd.gain < 1.0) {
            return Err(bad("gd.gain", self.gd.gain, "must be in (0, 1) per DIT"));
        }
        nonneg("gd.dead_zone", self.gd.dead_zone)?;
        if self.gd.dead_zone >= 0.5 * self.r_factor.unwrap_or(f64::INFINITY) {
            return Err(bad(
                "gd.dead_zone",
                self.gd.dead_zone,
                "covers the whole ±π range of Ψ",
            ));
        }
        pos("modulation.science_dit_s", self.modulation.science_dit_s)?;
        nonneg("modulation.first_frame_s", self.modulation.first_frame_s)?;
        let s = &self.search;
        for (t, &f) in s.factors.iter().enumerate() {
            if !f.is_finite() {
                return Err(bad(&format!("search.factors[{t}]"), f, "must be finite"));
            }
        }
        pos("search.speed_rad_per_dit", s.speed_rad_per_dit)?;
        pos("search.amplitude_step_um", s.amplitude_step_um)?;
        let pd = &self.pd;
        if let Some(n) = pd.n_dit {
            if !(1..=20).contains(&n) {
                return Err(bad("pd.n_dit", n, "must be between 1 and 20"));
            }
        }
        let check_rows = |f: &str, rows: &Vec<Vec<f64>>| -> Result<(), ConfigError> {
            if rows.len() != N_BASE {
                return Err(bad(f, rows.len(), "needs one row per baseline (6)"));
            }
            for (b, r) in rows.iter().enumerate() {
                if r.len() != AR_ORDER {
                    return Err(bad(&format!("{f}[{b}]"), r.len(), "needs 30 values"));
                }
                if let Some(x) = r.iter().find(|x| !x.is_finite()) {
                    return Err(bad(&format!("{f}[{b}]"), x, "values must be finite"));
                }
            }
            Ok(())
        };
        if let Some(ar) = &pd.ar {
            check_rows("pd.ar", ar)?;
        }
        if let Some(g) = &pd.kalman_gain {
            check_rows("pd.kalman_gain", g)?;
            if pd.controller == PdController::TimeVarying {
                return Err(bad(
                    "pd.kalman_gain",
                    "(30 per baseline)",
                    "explicit gains are the asymptotic controller's; the time-varying controller \
                     computes its gain every DIT (set pd.sigma_v2 and pd.sigma_w2 instead)",
                ));
            }
        }
        for b in 0..N_BASE {
            pos(&format!("pd.sigma_v2[{b}]"), pd.sigma_v2[b])?;
            pos(&format!("pd.sigma_w2[{b}]"), pd.sigma_w2[b])?;
        }
        for (t, taps) in self.piezo.taps.iter().enumerate() {
            let g: f64 = taps.iter().sum();
            if !(g.is_finite() && g > 0.0) {
                return Err(bad(
                    &format!("piezo.taps[{t}]"),
                    format!("{taps:?}"),
                    "static gain (sum of taps) must be > 0: a negative gain turns the loop into positive feedback",
                ));
            }
        }
        pos("piezo.range_um", self.piezo.range_um)?;
        pos("offload.time_constant_s", self.offload.time_constant_s)?;
        if !(1..=64).contains(&self.offload.delay_dit) {
            return Err(bad(
                "offload.delay_dit",
                self.offload.delay_dit,
                "must be between 1 and 64",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = CoreConfig::default();
        c.validate().unwrap();
        let text = c.to_toml();
        let back = CoreConfig::from_toml(&text).unwrap();
        assert_eq!(c, back);
        assert_eq!(c.n_dit(), 3);
        let slow = CoreConfig {
            rate_hz: 303.0,
            ..CoreConfig::default()
        };
        assert_eq!(slow.n_dit(), 2);
    }

    #[test]
    fn partial_toml_overrides() {
        let c = CoreConfig::from_toml("snr_gd = 3.0\n[gd]\ngain = 0.05\n").unwrap();
        assert_eq!(c.snr_gd, 3.0);
        assert_eq!(c.gd.gain, 0.05);
        assert_eq!(c.gd.dead_zone, 1.0);
    }

    #[test]
    fn invalid_values_name_their_field() {
        let e = CoreConfig::from_toml("[gd]\ngain = -1.0\n").unwrap_err();
        assert_eq!(e.field, "gd.gain");
        let e = CoreConfig::from_toml("snr_pd = 5.0\n").unwrap_err();
        assert_eq!(e.field, "snr_pd");
        let e = CoreConfig::from_toml(
            "[piezo]\ntaps = [[-1.0,0,0,0,0],[1,0,0,0,0],[1,0,0,0,0],[1,0,0,0,0]]\n",
        )
        .unwrap_err();
        assert_eq!(e.field, "piezo.taps[0]");
        let e = CoreConfig::from_toml("[pd]\nar = [[1.0]]\n").unwrap_err();
        assert_eq!(e.field, "pd.ar");
        let e = CoreConfig::from_toml("unknown_key = 1\n").unwrap_err();
        assert_eq!(e.field, "(toml)");
    }

    #[test]
    fn table_gain_static_gains() {
        // Table "tb:gain" bottom row; its taps are rounded to 0.01, five of them: ≤ 0.025.
        let expect = [17.47, 17.89, 17.63, 17.43];
        for t in 0..4 {
            let g: f64 = TABLE_GAIN_TAPS[t].iter().sum();
            assert!((g - expect[t]).abs() < 0.026, "beam {t}: {g}");
        }
    }
}
