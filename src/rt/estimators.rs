//! Estimators of Sect. "sec:estim": pixels → F, Γ → flux, phase delay, phase variance, group delay,
//! closure phases.
//!
//! - Pixels (DESIGN.md §4 item 1): `q = pix − background`, summed over the `nx` pixels of an
//!   output; `Var(q) = Σ σ_sky² + F²·γ·max(q, 0)`. NaN, infinite, flagged or saturated pixels are
//!   excluded: the V2PM rows of their outputs are zeroed and the channel's P2VM recomputed for that
//!   frame, so the unknowns are estimated from the remaining outputs and their variance grows.
//! - `P2VM_λ · q_λ` (Eq. "eq:P2VM"); variances of Re Γ, Im Γ from `diag(P2VM diag(Var q) P2VMᵀ)`.
//! - Dispersion: `Γ' = Γ exp(i D [1 − λ0/λ]²)` (Sect. "sec:pd").
//! - Flux `F_i = Σ_λ F_i,λ` (Sect. "sec:flux"); phase delay `Φ = arg Σ_λ Γ'` (Sect. "sec:pd").
//! - Phase variance, Eq. "eq:varPhi", with the 5-DIT coherent average.
//! - Group delay, Eqs. "eq:psiavg" and "eq:gd", with the 40-DIT average of `Γ' e^{−iΦ}`.
//! - Closure-phase bispectra of Sect. "sec:cp", averaged over 300 DIT.
//! - The twenty angles of a DIT (Φ, Ψ, both closure phases) are taken together, lane by lane
//!   ([`super::angle`]).
//!
//! In split polarization the polarizations are extra spectral channels: Φ sums Γ' over both;
//! the group delay sums the consecutive-channel products within each polarization.
//! Until a window is full its quantity is invalid: variances are +∞ (weight 0), Ψ is flagged
//! invalid, closure phases are not available.

use super::running::{Ring, VarianceRing};
use crate::config::CoreConfig;
use crate::geometry::N_TEL as NT;
use crate::geometry::{N_BASE, N_TEL, N_TRI, TRIANGLE_BASELINES};
use crate::instrument::{pseudo_inverse, Instrument, P2vm, N_OUT, N_UNK};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// Phase variances below this floor (S/N above 10⁴) are raised to it, so that a noise-free frame
/// gives a finite weight `1/Var Φ`.
pub const VAR_PHI_FLOOR: f64 = 1e-8;

/// The immutable part of the estimators, prepared once from the instrument.
#[derive(Debug, Clone)]
pub struct PixelModel {
    nk: usize,
    nwave: usize,
    nx: usize,
    /// First pixel of each output, per (channel, polarization) `k = j + nwave·p`.
    first_pixel: Vec<[usize; N_OUT]>,
    /// V2PMs with the static bad outputs' rows removed (the base of a per-frame mask).
    v2pm: Vec<crate::instrument::V2pm>,
    p2vm: Vec<P2vm>,
    /// Per baseline, `P2VM²[Re Γ_b, r] + P2VM²[Im Γ_b, r]`: the only part of
    /// `diag(P2VM diag(Var q) P2VMᵀ)` that Eq. "eq:varPhi" uses is `Var ReΓ + Var ImΓ`.
    variance_rows: Vec<VarianceRows>,
    /// `variance_rows · σ_sky²` summed over outputs: the background part of the variance, fixed.
    background_variance: Vec<[f64; N_BASE]>,
    npix: usize,
    /// Background summed over the pixels of each output, per (channel, polarization).
    output_background: Vec<[f64; N_OUT]>,
    /// σ_sky² summed over the pixels of each output.
    output_background_var: Vec<[f64; N_OUT]>,
    /// An output with a pixel of the static bad-pixel mask.
    output_static_bad: Vec<[bool; N_OUT]>,
    /// A channel with such an output (the frame's fast path is for channels without).
    channel_static_bad: Vec<bool>,
    /// Per channel and baseline, `Var Re Γ + Var Im Γ` per unit pixel variance with every
    /// output usable: the reference of [`leave_out_unmeasured`].
    full_variance: Vec<[f64; N_BASE]>,
    /// Noise amplification beyond which a masked channel is left out of a baseline's sums.
    leave_out_limit: f64,
    gamma_adu: f64,
    excess_noise_f2: f64,
    saturation: f64,
    /// `exp(i D_b [1 − λ0/λ_j]²)`, index `b·nwave + j`.
    dispersion: Vec<Complex64>,
    /// The channels are in order of decreasing wavenumber (increasing wavelength): the
    /// consecutive-channel product then turns the other way, and is conjugated so that Ψ has the
    /// sign of Φ (`Ψ ≈ Φ/R`), whatever the order of `OI_WAVELENGTH`.
    psi_conjugate: bool,
}

impl PixelModel {
    /// Prepare the P2VMs, pixel indices and dispersion phasors.
    pub fn new(inst: &Instrument, cfg: &CoreConfig) -> PixelModel {
        let nwave = inst.nwave();
        let nk = nwave * inst.npol();
        let mut first_pixel = Vec::with_capacity(nk);
        for k in 0..nk {
            let (j, p) = (k % nwave, k / nwave);
            let mut idx = [0usize; N_OUT];
            for (r, slot) in idx.iter_mut().enumerate() {
                *slot = inst.pixel_index(r, j, p);
            }
            first_pixel.push(idx);
        }
        let mut dispersion = Vec::with_capacity(N_BASE * nwave);
        for b in 0..N_BASE {
            for &l in &inst.wavelengths_m {
                let x = 1.0 - cfg.lambda0_um * 1e-6 / l;
                dispersion.push(Complex64::from_polar(1.0, cfg.dispersion[b] * x * x));
            }
        }
        // Static bad outputs: a flagged pixel, or a background that is not a number. Their V2PM
        // rows are removed once here, so that a bad-pixel mask costs nothing per frame.
        let output_static_bad: Vec<[bool; N_OUT]> = first_pixel
            .iter()
            .map(|idx| {
                idx.map(|f| {
                    (f..f + inst.nx).any(|i| {
                        inst.bad_pixels[i]
                            || !inst.background_mean[i].is_finite()
                            || !inst.background_var[i].is_finite()
                    })
                })
            })
            .collect();
        let clean = |map: &[f64]| -> Vec<f64> {
            map.iter()
                .map(|x| if x.is_finite() { *x } else { 0.0 })
                .collect()
        };
        let output_background = output_sums(&first_pixel, inst.nx, &clean(&inst.background_mean));
        let mut output_background_var =
            output_sums(&first_pixel, inst.nx, &clean(&inst.background_var));
        let mut v2pm = inst.v2pm.clone();
        for (k, m) in v2pm.iter_mut().enumerate() {
            for r in 0..N_OUT {
                if output_static_bad[k][r] {
                    m.row_mut(r).fill(0.0);
                    output_background_var[k][r] = 0.0;
                }
            }
        }
        let leave_out_limit = leave_out_limit(nk);
        let mut full_variance = Vec::with_capacity(nk);
        let mut p2vm: Vec<P2vm> = Vec::with_capacity(nk);
        for (k, m) in v2pm.iter().enumerate() {
            let full = pseudo_inverse(&inst.v2pm[k]).0;
            full_variance.push(variance_sums(&variance_rows(&full)));
            // A channel without static bad outputs keeps its V2PM: one inversion serves both.
            let mut p = if output_static_bad[k].contains(&true) {
                pseudo_inverse(m).0
            } else {
                full
            };
            leave_out_unmeasured(&mut p, &full_variance[k], leave_out_limit);
            p2vm.push(p);
        }
        let variance_rows: Vec<VarianceRows> = p2vm.iter().map(variance_rows).collect();
        let w = &inst.wavelengths_m;
        let psi_conjugate = w.last() > w.first();
        PixelModel {
            psi_conjugate,
            nk,
            nwave,
            nx: inst.nx,
            first_pixel,
            v2pm,
            p2vm,
            background_variance: variance_rows
                .iter()
                .zip(&output_background_var)
                .map(|(w, v)| apply_variance_rows(w, v))
                .collect(),
            variance_rows,
            npix: inst.npix(),
            output_background,
            output_background_var,
            channel_static_bad: output_static_bad
                .iter()
                .map(|o| o.contains(&true))
                .collect(),
            output_static_bad,
            full_variance,
            leave_out_limit,
            gamma_adu: inst.gain_adu_per_e,
            excess_noise_f2: cfg.pixels.excess_noise_f2,
            saturation: cfg.pixels.saturation_adu.unwrap_or(f64::INFINITY),
            dispersion,
        }
    }

    /// Number of (channel, polarization) pairs.
    pub fn nk(&self) -> usize {
        self.nk
    }

    /// Pixels per frame.
    pub fn npix(&self) -> usize {
        self.npix
    }
}

/// Per-DIT estimates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Estimates {
    /// Flux per beam `F_i` (ADU per DIT, summed over channels and polarizations).
    pub flux: [f64; N_TEL],
    /// Coherent flux summed over channels `Σ_λ Γ'` per baseline.
    pub coherent: [Complex64; N_BASE],
    /// Phase delay Φ (rad, wrapped).
    pub phi: [f64; N_BASE],
    /// Phase variance of Eq. "eq:varPhi" (rad²; +∞ while invalid).
    pub var_phi: [f64; N_BASE],
    /// `⟨Var Φ⟩_40` (rad²; +∞ while invalid).
    pub var_phi_40: [f64; N_BASE],
    /// `⟨Var Φ⟩_300` (rad²; +∞ while invalid).
    pub var_phi_300: [f64; N_BASE],
    /// Group delay Ψ (rad of Ψ, wrapped; 0 while invalid).
    pub psi: [f64; N_BASE],
    /// Ψ is valid (its 40-DIT window is full).
    pub psi_valid: bool,
    /// Closure phases from the phase delay, `arg ⟨B_PD⟩_300` (rad; NaN while invalid).
    pub theta_pd_raw: [f64; N_TRI],
    /// Closure phases from the group delay, `arg ⟨B_GD⟩_300` (rad; NaN while invalid).
    pub theta_gd_raw: [f64; N_TRI],
    /// Number of pixels excluded in this frame.
    pub excluded_pixels: u32,
}

/// The evolving part of the estimators (ring buffers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimatorState {
    coherent_5: Ring<Complex64>,
    variance_5: Ring<f64>,
    cophased_40: Ring<Complex64>,
    var_phi_40: VarianceRing,
    var_phi_300: VarianceRing,
    bisp_pd_300: Ring<Complex64>,
    bisp_gd_300: Ring<Complex64>,
}

/// Scratch buffers, allocated once.
#[derive(Debug, Clone)]
pub struct Scratch {
    /// Γ' per baseline and (channel, pol), index `b·nk + k`.
    gamma: Vec<Complex64>,
    /// Γ' e^{−iΦ} for the 40-DIT ring.
    cophased: Vec<Complex64>,
    /// F_t per telescope and (channel, pol), index `t·nk + k` (the visibility normalisation).
    flux: Vec<f64>,
}

impl Scratch {
    /// Buffers for `nk` (channel, polarization) pairs.
    pub fn new(nk: usize) -> Scratch {
        Scratch {
            gamma: vec![Complex64::default(); N_BASE * nk],
            cophased: vec![Complex64::default(); N_BASE * nk],
            flux: vec![0.0; N_TEL * nk],
        }
    }

    /// The last DIT's coherent fluxes Γ' (after the P2VM and the dispersion correction), index
    /// `b·nk + k` with `k = channel + nwave·pol`.
    pub fn coherent_flux(&self) -> &[Complex64] {
        &self.gamma
    }

    /// The last DIT's fluxes F_t per channel, index `t·nk + k`.
    pub fn channel_flux(&self) -> &[f64] {
        &self.flux
    }
}

impl EstimatorState {
    /// Empty windows.
    pub fn new(cfg: &CoreConfig, nk: usize) -> EstimatorState {
        let a = &cfg.averaging;
        EstimatorState {
            coherent_5: Ring::new(a.variance, N_BASE),
            variance_5: Ring::new(a.variance, N_BASE),
            cophased_40: Ring::new(a.group_delay, N_BASE * nk),
            var_phi_40: VarianceRing::new(a.group_delay, N_BASE),
            var_phi_300: VarianceRing::new(a.closure, N_BASE),
            bisp_pd_300: Ring::new(a.closure, N_TRI),
            bisp_gd_300: Ring::new(a.closure, N_TRI),
        }
    }

    /// Whether every window has the shape of `fresh` (a state built for this core).
    pub fn fits(&self, fresh: &EstimatorState) -> bool {
        self.coherent_5.same_shape(&fresh.coherent_5)
            && self.variance_5.same_shape(&fresh.variance_5)
            && self.cophased_40.same_shape(&fresh.cophased_40)
            && self.var_phi_40.same_shape(&fresh.var_phi_40)
            && self.var_phi_300.same_shape(&fresh.var_phi_300)
            && self.bisp_pd_300.same_shape(&fresh.bisp_pd_300)
            && self.bisp_gd_300.same_shape(&fresh.bisp_gd_300)
    }
}

/// The estimators of one core: the instrument's [`PixelModel`], the windows
/// ([`EstimatorState`]) and the buffers. Pixels in, [`Estimates`] out; nothing here depends on
/// the commands, which is what lets [`super::Core::split`] run it ahead of the controllers.
#[derive(Debug, Clone)]
pub struct Estimator {
    model: PixelModel,
    pub(super) state: EstimatorState,
    scratch: Scratch,
}

impl Estimator {
    /// Empty windows for this instrument and configuration.
    pub fn new(inst: &Instrument, cfg: &CoreConfig) -> Estimator {
        let model = PixelModel::new(inst, cfg);
        let nk = model.nk();
        Estimator {
            state: EstimatorState::new(cfg, nk),
            scratch: Scratch::new(nk),
            model,
        }
    }

    /// The estimates of one frame of pixels (ADU, frame layout of
    /// [`Instrument::pixel_index`]).
    ///
    /// # Errors
    /// [`super::CoreError::FrameSize`] for a frame with another number of pixels than the
    /// instrument's (the windows are then left as they were).
    pub fn estimate(&mut self, pixels: &[f32]) -> Result<Estimates, super::CoreError> {
        if pixels.len() != self.model.npix() {
            return Err(super::CoreError::FrameSize {
                expected: self.model.npix(),
                got: pixels.len(),
            });
        }
        Ok(estimate(
            &self.model,
            &mut self.state,
            &mut self.scratch,
            pixels,
        ))
    }

    /// Number of (channel, polarization) pairs.
    pub fn nk(&self) -> usize {
        self.model.nk()
    }

    /// The last frame's coherent fluxes Γ', see [`Scratch::coherent_flux`].
    pub fn coherent_flux(&self) -> &[Complex64] {
        self.scratch.coherent_flux()
    }

    /// The last frame's fluxes per channel, see [`Scratch::channel_flux`].
    pub fn channel_flux(&self) -> &[f64] {
        self.scratch.channel_flux()
    }
}

/// Sum a per-pixel map over the pixels of each output.
fn output_sums(first_pixel: &[[usize; N_OUT]], nx: usize, map: &[f64]) -> Vec<[f64; N_OUT]> {
    first_pixel
        .iter()
        .map(|idx| idx.map(|f| map[f..f + nx].iter().sum()))
        .collect()
}

/// Run the estimators on one frame of pixels (ADU).
pub fn estimate(
    model: &PixelModel,
    state: &mut EstimatorState,
    scratch: &mut Scratch,
    pixels: &[f32],
) -> Estimates {
    let mut est = Estimates::default();
    let nk = model.nk;
    let mut sum_var = [0.0; N_BASE];
    // Nights are mostly clean: one branch-free pass over the frame says whether any pixel is
    // NaN, infinite or saturated, and a clean frame skips the per-pixel tests below.
    // `raw < saturation` is false for NaN; with `> −∞` it is `is_finite() && < sat`. Blocks of
    // 16 pixels combined with `|` (no branch) vectorise.
    let unusable = |p: f32| {
        let raw = p as f64;
        let usable = (raw < model.saturation) & (raw > f64::NEG_INFINITY);
        !usable
    };
    let clean_frame = !pixels
        .chunks(16)
        .any(|c| c.iter().fold(false, |any, &p| any | unusable(p)));
    for k in 0..nk {
        let mut q = [0.0f64; N_OUT];
        // Var(q) = σ_sky² + F²·γ·max(q, 0): the σ_sky² part is propagated once in `new`.
        let mut photon = [0.0f64; N_OUT];
        let mut any_bad = false;
        let mut bad = [false; N_OUT];
        let first_pixel = &model.first_pixel[k];
        let (bg, bg_var, static_bad) = (
            &model.output_background[k],
            &model.output_background_var[k],
            &model.output_static_bad[k],
        );
        let fast = clean_frame && !model.channel_static_bad[k];
        // A clean channel: the same sums as the tested loop below, without the tests, and with
        // the choice of the pixels per output made once per channel: `0.0 + p₀ (+ p₁)` as the
        // tested loop adds them (the same bits, −0 included), without a loop for the usual one
        // or two pixels.
        let mut output = |r: usize, raw_sum: f64| {
            let qr = raw_sum - bg[r];
            q[r] = qr;
            photon[r] = qr.max(0.0);
        };
        if fast {
            // The pixels gathered first, then the outputs in one pass over arrays, which the
            // compiler vectorises (the gather, by output, cannot be).
            let mut raw_sum = [0.0f64; N_OUT];
            match model.nx {
                1 => {
                    for (s, &first) in raw_sum.iter_mut().zip(first_pixel) {
                        *s = 0.0 + pixels[first] as f64;
                    }
                }
                2 => {
                    for (s, &first) in raw_sum.iter_mut().zip(first_pixel) {
                        let (p0, p1) = (pixels[first], pixels[first + 1]);
                        *s = (0.0 + p0 as f64) + p1 as f64;
                    }
                }
                nx => {
                    for (s, &first) in raw_sum.iter_mut().zip(first_pixel) {
                        *s = pixels[first..first + nx]
                            .iter()
                            .fold(0.0, |s, &p| s + p as f64);
                    }
                }
            }
            for (r, &sum) in raw_sum.iter().enumerate() {
                output(r, sum);
            }
        } else {
            for r in 0..N_OUT {
                let first = first_pixel[r];
                let mut raw_sum = 0.0;
                if static_bad[r] {
                    // Already out of this channel's P2VM.
                    est.excluded_pixels += model.nx as u32;
                    continue;
                }
                let mut ok = true;
                for &p in &pixels[first..first + model.nx] {
                    let raw = p as f64;
                    ok &= raw.is_finite() && raw < model.saturation;
                    raw_sum += raw;
                }
                if ok {
                    output(r, raw_sum);
                } else {
                    bad[r] = true;
                    any_bad = true;
                    est.excluded_pixels += model.nx as u32;
                }
            }
        }
        // x = P2VM q, and the variances diag(P2VM diag(Var q) P2VMᵀ) = (P2VM∘P2VM) Var q.
        let masked;
        let (p2vm, rows, background_var) = if any_bad {
            let mut v = model.v2pm[k];
            for r in 0..N_OUT {
                if bad[r] {
                    v.row_mut(r).fill(0.0);
                }
            }
            let mut p = pseudo_inverse(&v).0;
            leave_out_unmeasured(&mut p, &model.full_variance[k], model.leave_out_limit);
            let w = variance_rows(&p);
            let mut bg = *bg_var;
            for r in 0..N_OUT {
                if bad[r] {
                    bg[r] = 0.0;
                }
            }
            masked = (p, w, apply_variance_rows(&w, &bg));
            (&masked.0, &masked.1, &masked.2)
        } else {
            (
                &model.p2vm[k],
                &model.variance_rows[k],
                &model.background_variance[k],
            )
        };
        let x = p2vm_apply(p2vm, &q);
        let photon_var = apply_variance_rows(rows, &photon);
        for t in 0..NT {
            est.flux[t] += x[t];
            scratch.flux[t * nk + k] = x[t];
        }
        let j = k % model.nwave;
        for b in 0..N_BASE {
            let g = Complex64::new(x[NT + b], x[NT + N_BASE + b])
                * model.dispersion[b * model.nwave + j];
            scratch.gamma[b * nk + k] = g;
            est.coherent[b] += g;
            sum_var[b] +=
                background_var[b] + model.excess_noise_f2 * model.gamma_adu * photon_var[b];
        }
    }

    // Phase variance (Eq. "eq:varPhi"), 5-DIT coherent average.
    state.coherent_5.push(&est.coherent);
    state.variance_5.push(&sum_var);
    let n5 = state.coherent_5.len() as f64;
    for b in 0..N_BASE {
        est.var_phi[b] = if state.coherent_5.is_full() {
            let mean_gamma = state.coherent_5.sum()[b] / n5;
            let mean_var = state.variance_5.sum()[b] / n5;
            let denom = 2.0 * mean_gamma.norm_sqr();
            if denom > 0.0 {
                let v = mean_var / denom;
                // `max` would turn a NaN into the best possible S/N.
                if v.is_nan() {
                    f64::INFINITY
                } else {
                    v.max(VAR_PHI_FLOOR)
                }
            } else {
                f64::INFINITY
            }
        } else {
            f64::INFINITY
        };
    }
    state.var_phi_40.push(&est.var_phi);
    state.var_phi_300.push(&est.var_phi);
    for b in 0..N_BASE {
        est.var_phi_40[b] = state.var_phi_40.mean(b);
        est.var_phi_300[b] = state.var_phi_300.mean(b);
    }

    // Group delay (Eqs. "eq:psiavg", "eq:gd").
    for b in 0..N_BASE {
        // e^{−iΦ} without trigonometry: the conjugate phasor of Σ Γ', normalised (by the
        // square root of |Σ Γ'|², not `hypot`, a library call that guards against overflows
        // fluxes in ADU cannot reach).
        let norm = est.coherent[b].norm_sqr().sqrt();
        let rot = if norm > 0.0 {
            est.coherent[b].conj() / norm
        } else {
            Complex64::new(1.0, 0.0)
        };
        for k in 0..nk {
            scratch.cophased[b * nk + k] = scratch.gamma[b * nk + k] * rot;
        }
    }
    state.cophased_40.push(&scratch.cophased);
    let mut gd_phasor = [Complex64::default(); N_BASE];
    est.psi_valid = state.cophased_40.is_full();
    let sums = state.cophased_40.sum();
    let npol = nk / model.nwave;
    for (b, phasor) in gd_phasor.iter_mut().enumerate() {
        let mut acc = Complex64::default();
        for p in 0..npol {
            for j in 0..model.nwave - 1 {
                let lo = sums[b * nk + p * model.nwave + j];
                let hi = sums[b * nk + p * model.nwave + j + 1];
                acc += hi * lo.conj();
            }
        }
        *phasor = if model.psi_conjugate { acc.conj() } else { acc };
    }

    // Closure-phase bispectra (Sect. "sec:cp"), 300-DIT averages.
    let mut bpd = [Complex64::default(); N_TRI];
    let mut bgd = [Complex64::default(); N_TRI];
    for (t, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
        bpd[t] = est.coherent[ij] * est.coherent[jk] * est.coherent[ik].conj();
        if est.psi_valid {
            bgd[t] = gd_phasor[ij] * gd_phasor[jk] * gd_phasor[ik].conj();
        }
    }
    state.bisp_pd_300.push(&bpd);
    state.bisp_gd_300.push(&bgd);

    // The twenty angles at once (`angle`): Φ, Ψ, and the closure phases from Φ and from Ψ.
    let phasors = est
        .coherent
        .iter()
        .chain(&gd_phasor)
        .chain(state.bisp_pd_300.sum())
        .chain(state.bisp_gd_300.sum());
    let mut re = [0.0; ANGLES];
    let mut im = [0.0; ANGLES];
    for (k, z) in phasors.enumerate().take(ANGLES) {
        (re[k], im[k]) = (z.re, z.im);
    }
    let angle = super::angle::atan2_lanes(&im, &re);
    let (phi, rest) = angle.split_at(N_BASE);
    let (psi, rest) = rest.split_at(N_BASE);
    let (theta_pd, theta_gd) = rest.split_at(N_TRI);
    est.phi.copy_from_slice(phi);
    for b in 0..N_BASE {
        est.psi[b] = if est.psi_valid { psi[b] } else { 0.0 };
    }
    for t in 0..N_TRI {
        est.theta_pd_raw[t] = if state.bisp_pd_300.is_full() {
            theta_pd[t]
        } else {
            f64::NAN
        };
        est.theta_gd_raw[t] = if state.bisp_gd_300.is_full() && est.psi_valid {
            theta_gd[t]
        } else {
            f64::NAN
        };
    }
    est
}

/// Angles taken per DIT: Φ and Ψ per baseline, the closure phases of Φ and of Ψ per triangle.
const ANGLES: usize = 2 * N_BASE + 2 * N_TRI;

/// True for the coherent flux of a (baseline, channel) that the estimators left out of a DIT
/// (`leave_out_unmeasured`: its P2VM rows are 0, so Γ is exactly 0, which measured data never
/// is): how the consumers of the per-channel coherent fluxes tell it.
pub fn is_left_out(gamma: Complex64) -> bool {
    gamma.re == 0.0 && gamma.im == 0.0
}

/// The noise amplification beyond which a channel is better left out of a baseline's sum over
/// `nk` channels. Φ = arg Σ_k Γ_k weighs the channels equally: with n channels of equal signal
/// and variance V, one of variance V_k adds to the S/N only while
/// `n² / ((n−1)V + V_k) > (n−1)² / ((n−1)V)`, that is `V_k < V·(2n−1)/(n−1)` (2.2 for six
/// channels). The masked channel's own unmasked variance stands for V. A single channel is
/// always kept.
fn leave_out_limit(nk: usize) -> f64 {
    if nk < 2 {
        f64::INFINITY
    } else {
        (2 * nk - 1) as f64 / (nk - 1) as f64
    }
}

/// `Σ_r w[r][b]`: `Var Re Γ_b + Var Im Γ_b` for unit variance on every output.
fn variance_sums(w: &VarianceRows) -> [f64; N_BASE] {
    std::array::from_fn(|b| w.iter().map(|row| row[b]).sum())
}

/// Leaves a baseline out of a masked channel (its Re Γ and Im Γ rows of the P2VM set to 0, so
/// that it adds neither signal nor variance to the sums over channels) when the outputs left do
/// not measure it: with A and C lost (or B and D) only one quadrature of Γ remains, and the
/// re-inverted P2VM amplifies the noise of the other a thousandfold, which spoiled the
/// baseline's phase over the whole exposure. The rule is `leave_out_limit` on the ratio of the
/// masked to the unmasked `Var Re Γ + Var Im Γ`; a baseline that lost every output (its Γ in
/// the null space of the masked V2PM) is left out too, so that its Γ is exactly 0.
fn leave_out_unmeasured(p: &mut P2vm, full: &[f64; N_BASE], limit: f64) {
    let masked = variance_sums(&variance_rows(p));
    for b in 0..N_BASE {
        // Not `>`: a NaN ratio (an unmeasured baseline of a degenerate P2VM) is left out too.
        // Masking only removes data, so the variance cannot fall: one that all but vanishes
        // is the pseudo-inverse's null space (every output of the baseline lost), whose rows
        // are rounding noise, not a measurement.
        let measured = masked[b] <= limit * full[b] && masked[b] > 1e-12 * full[b];
        if !measured {
            p.row_mut(NT + b).fill(0.0);
            p.row_mut(NT + N_BASE + b).fill(0.0);
        }
    }
}

/// Variance rows of a P2VM (see `PixelModel::variance_rows`), stored by output: entry `[r][b]`
/// is `P2VM²[Re Γ_b, r] + P2VM²[Im Γ_b, r]`.
type VarianceRows = [[f64; N_BASE]; N_OUT];

fn variance_rows(p: &P2vm) -> VarianceRows {
    let mut w = [[0.0; N_BASE]; N_OUT];
    for (r, col) in w.iter_mut().enumerate() {
        for (b, x) in col.iter_mut().enumerate() {
            *x = p[(NT + b, r)].powi(2) + p[(NT + N_BASE + b, r)].powi(2);
        }
    }
    w
}

/// `Σ_r w[r][b] v[r]` for the six baselines at once. The sums are those of
/// [`crate::ident::ar::dot`] over each baseline's row, bit for bit: four partial sums over the
/// outputs `r ≡ 0, 1, 2, 3 (mod 4)`, then `(s₀ + s₁) + (s₂ + s₃)`; stored by output, the six
/// baselines are neighbours and the products vectorise across them.
#[inline]
fn apply_variance_rows(w: &VarianceRows, v: &[f64; N_OUT]) -> [f64; N_BASE] {
    const _: () = assert!(N_OUT.is_multiple_of(4), "no tail in the four partial sums");
    let mut acc = [[0.0f64; N_BASE]; 4];
    for (cols, xs) in w.chunks_exact(4).zip(v.chunks_exact(4)) {
        for (a, (col, &x)) in acc.iter_mut().zip(cols.iter().zip(xs)) {
            for b in 0..N_BASE {
                a[b] += col[b] * x;
            }
        }
    }
    let mut out = [0.0; N_BASE];
    for (b, o) in out.iter_mut().enumerate() {
        *o = (acc[0][b] + acc[1][b]) + (acc[2][b] + acc[3][b]);
    }
    out
}

/// `P q` for one channel: column-major axpys over contiguous 16-value columns, which the
/// compiler vectorises. Not inlined: inside `estimate`, LLVM pairs the lanes as the caller
/// reads them (Re Γ_b with Im Γ_b) and the loop takes twice the instructions of four whole
/// 4-wide lanes.
#[inline(never)]
fn p2vm_apply(p: &P2vm, q: &[f64; N_OUT]) -> [f64; N_UNK] {
    let mut x = [0.0f64; N_UNK];
    for (col, &qr) in p.as_slice().chunks_exact(N_UNK).zip(q) {
        for u in 0..N_UNK {
            x[u] += col[u] * qr;
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At the limit, keeping the noisy channel or leaving it out gives the same S/N of the
    /// unweighted sum (n channels of signal 1, n − 1 of variance 1, one of variance V_k):
    /// `n / √(n − 1 + V_k) = (n − 1) / √(n − 1)`; below it keeping is better, above it worse.
    #[test]
    fn leave_out_limit_is_where_the_channel_stops_helping() {
        for n in [2usize, 5, 6, 12] {
            let limit = leave_out_limit(n);
            let nf = n as f64;
            let snr_kept = |vk: f64| nf / (nf - 1.0 + vk).sqrt();
            let snr_left_out = (nf - 1.0) / (nf - 1.0).sqrt();
            assert!(
                (snr_kept(limit) / snr_left_out - 1.0).abs() < 1e-12,
                "n = {n}"
            );
            assert!(snr_kept(0.9 * limit) > snr_left_out && snr_kept(1.1 * limit) < snr_left_out);
        }
        assert_eq!(leave_out_limit(1), f64::INFINITY);
        assert!((leave_out_limit(6) - 2.2).abs() < 1e-15);
    }
}
