//! Disturbances of the simulator (DESIGN.md §6): atmospheric piston, vibrations, injection.
//!
//! **Piston.** The paper measured the pseudo-open-loop OPD spectrum at `≈ 1·f⁻² µm²/Hz` below
//! 10 Hz (Fig. "fig:PSDgc") for τ0 ≈ 6 ms. Each telescope's piston is an independent process whose
//! spectrum is `(A/2)·(τ0/6 ms)^(−5/3)` µm²/Hz times `1/(f² + f_lo²)` (a leaky integrator: flat
//! below `f_lo` ≈ 0.05 Hz, `f⁻²` above), times `1/(1 + (f/f_hi)²)` (a one-pole low-pass: `f⁻⁴`
//! above the cut-off `f_hi` of a few tens of Hz). A baseline is the difference of two
//! independent pistons, so its OPD spectrum is `A·(τ0/6 ms)^(−5/3)·f⁻²` in between.
//! For the discrete integrator `x_n = a x_{n−1} + σ e_n` the one-sided spectrum at
//! `f_lo ≪ f ≪ f_s` is `σ² f_s/(2π² f²)`; each telescope carries half of the OPD level `A`, so
//! `σ² = π² A / f_s`.
//!
//! **Vibrations.** Lines in 10–100 Hz (UTs: strong; ATs: weak), each a lightly damped AR(2)
//! resonator driven by white noise, so that amplitude and phase wander as real lines do.
//!
//! **Injection.** The flux of each beam is multiplied by a slowly fluctuating Strehl factor
//! (log-normal, AR(1) with a time constant), and by zero during scheduled drop-outs.

use crate::geometry::N_TEL;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Parameters of the atmospheric piston.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TurbulenceConfig {
    /// Coherence time τ0 at 500 nm (ms).
    pub tau0_ms: f64,
    /// OPD spectrum level at τ0 = 6 ms, µm²/Hz (paper: ≈ 1).
    pub level_um2_hz: f64,
    /// Low-frequency corner (Hz) below which the spectrum is flat.
    pub f_low_hz: f64,
    /// High-frequency cut-off (Hz) above which the spectrum falls as f⁻⁴.
    pub f_high_hz: f64,
}

impl Default for TurbulenceConfig {
    fn default() -> Self {
        TurbulenceConfig {
            tau0_ms: 6.0,
            level_um2_hz: 1.0,
            f_low_hz: 0.05,
            f_high_hz: 20.0,
        }
    }
}

/// One vibration line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VibrationLine {
    /// Centre frequency (Hz).
    pub frequency_hz: f64,
    /// RMS piston per telescope (nm).
    pub rms_nm: f64,
    /// Line width (Hz, full width at half maximum).
    pub width_hz: f64,
}

/// Injection (Strehl) fluctuations and drop-outs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InjectionConfig {
    /// RMS of the log of the Strehl factor (0.2 ≈ ±20 %).
    pub log_rms: f64,
    /// Correlation time of the fluctuations (s).
    pub time_constant_s: f64,
    /// Drop-outs: beam (1..4), start (s), duration (s).
    pub dropouts: Vec<Dropout>,
}

/// A beam losing its flux (Fig. "fig:loss").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dropout {
    /// Beam 1..4.
    pub beam: usize,
    /// Start (s from the acquisition start, like TIME: the warm-up counts).
    pub start_s: f64,
    /// Duration (s).
    pub duration_s: f64,
}

impl Default for InjectionConfig {
    fn default() -> Self {
        InjectionConfig {
            log_rms: 0.1,
            time_constant_s: 0.3,
            dropouts: vec![],
        }
    }
}

/// The piston process of four telescopes (µm).
#[derive(Debug, Clone)]
pub struct Turbulence {
    a_low: f64,
    a_high: f64,
    sigma: f64,
    integrated: [f64; N_TEL],
    filtered: [f64; N_TEL],
}

impl Turbulence {
    /// The process at frame rate `rate_hz`.
    pub fn new(cfg: &TurbulenceConfig, rate_hz: f64) -> Turbulence {
        let level = cfg.level_um2_hz * (cfg.tau0_ms / 6.0).powf(-5.0 / 3.0);
        // Per telescope: half the OPD spectrum. One-sided spectrum of a discrete random walk:
        // σ² f_s / (2π² f²) = level/2 / f²  ⇒  σ² = π² level / f_s.
        let sigma = PI * (level / rate_hz).sqrt();
        Turbulence {
            a_low: (-2.0 * PI * cfg.f_low_hz / rate_hz).exp(),
            a_high: (-2.0 * PI * cfg.f_high_hz / rate_hz).exp(),
            sigma,
            integrated: [0.0; N_TEL],
            filtered: [0.0; N_TEL],
        }
    }

    /// Next piston of each telescope (µm). The process starts at zero; the leaky integrator's
    /// slow transient only affects frequencies below `f_lo`.
    pub fn next<R: Rng>(&mut self, rng: &mut R) -> [f64; N_TEL] {
        for t in 0..N_TEL {
            let e: f64 = rng.sample(StandardNormal);
            self.integrated[t] = self.a_low * self.integrated[t] + self.sigma * e;
            self.filtered[t] =
                self.a_high * self.filtered[t] + (1.0 - self.a_high) * self.integrated[t];
        }
        self.filtered
    }
}

/// Vibration lines on four telescopes (µm).
#[derive(Debug, Clone)]
pub struct Vibrations {
    lines: Vec<Resonator>,
}

#[derive(Debug, Clone)]
struct Resonator {
    a1: f64,
    a2: f64,
    drive: f64,
    state: [[f64; 2]; N_TEL],
}

impl Vibrations {
    /// Resonators for `lines` at frame rate `rate_hz`.
    pub fn new(lines: &[VibrationLine], rate_hz: f64) -> Vibrations {
        let lines = lines
            .iter()
            .map(|l| {
                // Poles at r e^{±iω}: r sets the −3 dB half-width, Δf/2 = (1 − r) f_s / (2π).
                let w = 2.0 * PI * l.frequency_hz / rate_hz;
                let r = (1.0 - PI * l.width_hz / rate_hz).clamp(0.0, 0.999_999);
                let (a1, a2) = (2.0 * r * w.cos(), -r * r);
                // Stationary variance of x_n = a1 x_{n−1} + a2 x_{n−2} + e_n.
                let var = (1.0 - a2) / ((1.0 + a2) * ((1.0 - a2).powi(2) - a1 * a1));
                let drive = l.rms_nm * 1e-3 / var.sqrt();
                Resonator {
                    a1,
                    a2,
                    drive,
                    state: [[0.0; 2]; N_TEL],
                }
            })
            .collect();
        Vibrations { lines }
    }

    /// Next piston of each telescope (µm).
    pub fn next<R: Rng>(&mut self, rng: &mut R) -> [f64; N_TEL] {
        let mut p = [0.0; N_TEL];
        for l in &mut self.lines {
            for t in 0..N_TEL {
                let e: f64 = rng.sample(StandardNormal);
                let [x1, x2] = l.state[t];
                let x = l.a1 * x1 + l.a2 * x2 + l.drive * e;
                l.state[t] = [x, x1];
                p[t] += x;
            }
        }
        p
    }
}

/// Strehl fluctuations and drop-outs of four beams.
#[derive(Debug, Clone)]
pub struct Injection {
    a: f64,
    drive: f64,
    log_rms: f64,
    state: [f64; N_TEL],
    dropouts: Vec<Dropout>,
}

impl Injection {
    /// At frame rate `rate_hz`.
    pub fn new(cfg: &InjectionConfig, rate_hz: f64) -> Injection {
        let a = (-1.0 / (cfg.time_constant_s * rate_hz)).exp();
        Injection {
            a,
            drive: (1.0 - a * a).sqrt(),
            log_rms: cfg.log_rms,
            state: [0.0; N_TEL],
            dropouts: cfg.dropouts.clone(),
        }
    }

    /// Flux factor of each beam at time `t_s` (mean 1 apart from drop-outs).
    pub fn next<R: Rng>(&mut self, rng: &mut R, t_s: f64) -> [f64; N_TEL] {
        let mut f = [0.0; N_TEL];
        for t in 0..N_TEL {
            let e: f64 = rng.sample(StandardNormal);
            self.state[t] = self.a * self.state[t] + self.drive * e;
            // Log-normal with unit mean.
            f[t] = (self.log_rms * self.state[t] - 0.5 * self.log_rms * self.log_rms).exp();
        }
        for d in &self.dropouts {
            if (1..=N_TEL).contains(&d.beam) && t_s >= d.start_s && t_s < d.start_s + d.duration_s {
                f[d.beam - 1] = 0.0;
            }
        }
        f
    }
}
