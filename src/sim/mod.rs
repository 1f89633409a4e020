//! Simulation building blocks shared by the simulator and the tests: the plant (what the real
//! actuators do with the core's commands) and the synthesis of detector frames.
//!
//! - [`Plant`]: the piezo of Table "tb:gain" as a 5-tap FIR from volts to phase,
//!   `Φ_piezo,n = Σ_{k=1..5} a_k V_{n−k}` (rad/V), plus the VLTI delay lines seen after a pure delay
//!   of `d` DIT (DESIGN.md §10 "Delay-line contribution"). Its taps are the *true* ones, which the
//!   core knows only through its configuration.
//! - [`synthesize`]: pixels from Eq. "V2PMEq": per channel `q = V2PM · [F_λ | Re Γ_λ | Im Γ_λ]`
//!   with `Γ_ij,λ = √(F_i,λ F_j,λ) V_ij e^{i φ_ij,λ}`, `φ_ij,λ = OPD_ij·2π/λ`; in ADU
//!   (`γ` ADU per photo-electron) on top of the background.
//! - [`add_noise`]: photon noise with excess factor F² and background/read noise σ_sky, in the
//!   Gaussian limit: `Var(q) = σ_sky² + F²·γ·(q − q_sky)`, the model the estimators assume.

pub mod archive;
pub mod atmosphere;
pub mod scenario;
pub mod truth;

use crate::geometry::{BASELINES, N_BASE, N_TEL};
use crate::instrument::{Instrument, N_OUT, N_UNK};
use crate::rt::Telemetry;
use nalgebra::SVector;
use num_complex::Complex64;
use rand::Rng;
use rand_distr::StandardNormal;
use std::f64::consts::PI;

/// The physical actuators: piezo FIR with the true taps and the delayed delay lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    /// True taps a_1..a_5 per beam (rad/V).
    pub taps: [[f64; 5]; N_TEL],
    /// Delay (DIT) of a delay-line move in the phase (≥ 1).
    pub dl_delay: usize,
    /// λ0 (µm), to convert delay-line metres to radians.
    pub lambda0_um: f64,
    volts: [[f64; 5]; N_TEL],
    dl_rad: Vec<[f64; N_TEL]>,
}

impl Plant {
    /// A plant at rest.
    pub fn new(taps: [[f64; 5]; N_TEL], dl_delay: usize, lambda0_um: f64) -> Plant {
        assert!(
            dl_delay >= 1,
            "a delay-line move cannot act within the DIT it is computed"
        );
        Plant {
            taps,
            dl_delay,
            lambda0_um,
            volts: [[0.0; 5]; N_TEL],
            dl_rad: vec![[0.0; N_TEL]; dl_delay],
        }
    }

    /// Actuator phase per beam (rad at λ0) during the next frame.
    pub fn actuator_phase(&self) -> [f64; N_TEL] {
        let dl = self.dl_rad[self.dl_delay - 1];
        let mut p = [0.0; N_TEL];
        for t in 0..N_TEL {
            p[t] = self.taps[t]
                .iter()
                .zip(self.volts[t].iter())
                .map(|(a, v)| a * v)
                .sum::<f64>()
                + dl[t];
        }
        p
    }

    /// Record the commands the core issued for this DIT.
    pub fn apply(&mut self, piezo_volts: &[f64; N_TEL], dl_m: &[f64; N_TEL]) {
        for t in 0..N_TEL {
            self.volts[t].copy_within(0..4, 1);
            self.volts[t][0] = piezo_volts[t];
        }
        let rad_per_m = 2.0 * PI / (self.lambda0_um * 1e-6);
        let n = self.dl_rad.len();
        self.dl_rad.copy_within(0..n - 1, 1);
        self.dl_rad[0] = dl_m.map(|x| x * rad_per_m);
    }

    /// Record the commands of a telemetry record.
    pub fn apply_telemetry(&mut self, tm: &Telemetry) {
        self.apply(&tm.piezo_volts, &tm.dl_m);
    }
}

/// Noise-free pixels (ADU) of one DIT into `out` (frame layout of the instrument).
///
/// `opd_rad` is the OPD of each baseline in radians of phase at `lambda0_um`; `flux` the photons
/// per DIT of each beam over the whole band (split equally over channels and polarizations);
/// `visibility` the object's complex visibility per baseline.
pub fn synthesize(
    inst: &Instrument,
    lambda0_um: f64,
    opd_rad: &[f64; N_BASE],
    flux: &[f64; N_TEL],
    visibility: &[Complex64; N_BASE],
    out: &mut [f32],
) {
    synthesize_frame(inst, lambda0_um, opd_rad, None, flux, visibility, out);
}

/// [`synthesize`] with OPD smearing and chromatic visibilities: with `smear_from` (the OPD of
/// the previous DIT) the fringe contrast is reduced by `sinc(Δφ/2)`, Δφ the phase change during
/// the DIT (DESIGN.md §6); `visibility` holds either one value per baseline or one per channel and
/// baseline (`j·6 + b`).
pub fn synthesize_frame(
    inst: &Instrument,
    lambda0_um: f64,
    opd_rad: &[f64; N_BASE],
    smear_from: Option<&[f64; N_BASE]>,
    flux: &[f64; N_TEL],
    visibility: &[Complex64],
    out: &mut [f32],
) {
    let nwave = inst.nwave();
    let npol = inst.npol();
    let per_channel = 1.0 / (nwave * npol) as f64;
    let chromatic = visibility.len() == nwave * N_BASE;
    for p in 0..npol {
        for j in 0..nwave {
            let k = j + nwave * p;
            let scale = lambda0_um * 1e-6 / inst.wavelengths_m[j];
            let mut x = SVector::<f64, N_UNK>::zeros();
            for t in 0..N_TEL {
                x[t] = flux[t] * per_channel;
            }
            for (b, &(i, jj)) in BASELINES.iter().enumerate() {
                let amp = (x[i] * x[jj]).max(0.0).sqrt();
                let smear = match smear_from {
                    Some(prev) => {
                        let delta = (opd_rad[b] - prev[b]) * scale;
                        if delta.abs() > 1e-9 {
                            (0.5 * delta).sin() / (0.5 * delta)
                        } else {
                            1.0
                        }
                    }
                    None => 1.0,
                };
                let v = visibility[if chromatic { j * N_BASE + b } else { b }];
                let g = v * Complex64::from_polar(amp * smear, opd_rad[b] * scale);
                x[N_TEL + b] = g.re;
                x[N_TEL + N_BASE + b] = g.im;
            }
            let q = inst.v2pm[k] * x;
            for r in 0..N_OUT {
                let first = inst.pixel_index(r, j, p);
                let share = q[r] * inst.gain_adu_per_e / inst.nx as f64;
                for s in 0..inst.nx {
                    out[first + s] = (share + inst.background_mean[first + s]) as f32;
                }
            }
        }
    }
}

/// Add photon noise (excess factor `excess_f2`) and background noise to noise-free pixels.
pub fn add_noise<R: Rng>(inst: &Instrument, excess_f2: f64, rng: &mut R, pixels: &mut [f32]) {
    for (i, q) in pixels.iter_mut().enumerate() {
        let signal = (*q as f64 - inst.background_mean[i]).max(0.0);
        let var = inst.background_var[i] + excess_f2 * inst.gain_adu_per_e * signal;
        let n: f64 = rng.sample(StandardNormal);
        *q = (*q as f64 + var.sqrt() * n) as f32;
    }
}
