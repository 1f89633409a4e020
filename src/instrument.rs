//! What the real-time core must know of the instrument (Sect. "sec:estim").
//!
//! - Spectral channels (`OI_WAVELENGTH`), polarization mode, pixels per output `nx`.
//! - Detector regions in file order (`IMAGING_DETECTOR_FT`): the 24 ABCD outputs of one
//!   polarization, each with its canonical baseline and phase sign ([`crate::geometry::parse_regname`]).
//!   The order is read, never assumed.
//! - Detector gain γ (ADU/e⁻), background (dark or sky) mean and variance per pixel, bad pixels.
//! - The V2PM per channel and polarization (Eq. "V2PMEq"): 24 rows (outputs, file order) × 16
//!   columns `[T_1..T_4 | coh·cos φ (6) | coh·sin φ (6)]`, so that
//!   `q = T·F + coh·(cos φ ReΓ + sin φ ImΓ)`. The P2VM of Eq. "eq:P2VM" is its SVD pseudo-inverse.
//!
//! Pixel layout of one frame (DESIGN.md §7): `sizex = 24·nx`, `sizey = nwave·npol`, the pixel of
//! output `r`, channel `j`, polarization `p` is at `sizex·(j + nwave·p) + r·nx` (+1 for the second).

use crate::geometry::{parse_regname, RegionName, BASELINES, N_BASE, N_TEL};
use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Number of ABCD outputs per polarization.
pub const N_OUT: usize = 24;
/// Number of unknowns of the V2PM: 4 fluxes, 6 real and 6 imaginary coherent fluxes.
pub const N_UNK: usize = N_TEL + 2 * N_BASE;

/// V2PM of one channel and polarization (24 × 16).
pub type V2pm = SMatrix<f64, N_OUT, N_UNK>;
/// P2VM of one channel and polarization (16 × 24).
pub type P2vm = SMatrix<f64, N_UNK, N_OUT>;

/// The ESO order of the regions: 34, 32, 24, 31, 41, 21, each with outputs A, C, B, D.
pub const ESO_REGION_ORDER: [&str; N_OUT] = [
    "34-A", "34-C", "34-B", "34-D", "32-A", "32-C", "32-B", "32-D", "24-A", "24-C", "24-B", "24-D",
    "31-A", "31-C", "31-B", "31-D", "41-A", "41-C", "41-B", "41-D", "21-A", "21-C", "21-B", "21-D",
];

/// Polarization mode (`ESO FT POLA MODE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Polarization {
    /// One polarization (COMBINED).
    Combined,
    /// Two polarizations through a Wollaston (SPLIT), treated as extra spectral channels.
    Split,
}

impl Polarization {
    /// Number of polarizations.
    pub fn count(self) -> usize {
        match self {
            Polarization::Combined => 1,
            Polarization::Split => 2,
        }
    }
}

/// An inconsistent instrument description.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InstrumentError {
    /// A vector has the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    Shape {
        /// What is wrong.
        what: String,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A region name does not parse or a baseline output is missing or repeated.
    #[error("detector regions: {0}")]
    Regions(String),
    /// A value is not usable.
    #[error("{what}: {reason}")]
    Value {
        /// What is wrong.
        what: String,
        /// Why.
        reason: String,
    },
}

/// Everything the core needs to turn pixels into fluxes and coherent fluxes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instrument {
    /// Effective wavelength of each channel (m).
    pub wavelengths_m: Vec<f64>,
    /// Polarization mode.
    pub polarization: Polarization,
    /// Pixels per output (1 or 2).
    pub nx: usize,
    /// The 24 outputs of one polarization, in file order.
    pub regions: Vec<RegionName>,
    /// Detector gain γ (ADU per detected photo-electron), `ESO INS DET3 GAIN`.
    pub gain_adu_per_e: f64,
    /// Background (SKY, or DARK) mean per pixel, ADU, frame layout.
    pub background_mean: Vec<f64>,
    /// Background variance σ_sky² per pixel, ADU², frame layout.
    pub background_var: Vec<f64>,
    /// Static bad-pixel mask, frame layout (true = excluded).
    pub bad_pixels: Vec<bool>,
    /// V2PM per channel and polarization, index `j + nwave·p`.
    pub v2pm: Vec<V2pm>,
}

/// Quality of a P2VM inversion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct P2vmQuality {
    /// Ratio of the largest to the smallest singular value.
    pub condition_number: f64,
    /// Number of singular values below 0.1 of the largest (a warning sign).
    pub weak_singular_values: usize,
}

/// SVD pseudo-inverse of a V2PM. Singular values below `1e-10·s_max` are treated as zero so that
/// a V2PM whose rows were masked (bad pixels) inverts to zero on the unknowns it no longer sees.
///
/// A V2PM with a non-finite coefficient, or one on which the SVD does not converge, inverts to
/// zero with an infinite condition number and every singular value weak: nalgebra's `svd`
/// iterates until convergence, which never comes with a NaN (found by fuzzing the P2VM reader,
/// which now rejects such files; this keeps every other caller from hanging). The iteration
/// cap is far above what a 24 × 16 matrix needs, and the tolerance is `svd`'s (5 ε), so
/// converging inversions are unchanged.
pub fn pseudo_inverse(v2pm: &V2pm) -> (P2vm, P2vmQuality) {
    const MAX_SVD_ITERATIONS: usize = 100_000;
    let unusable = (
        P2vm::zeros(),
        P2vmQuality {
            condition_number: f64::INFINITY,
            weak_singular_values: N_UNK,
        },
    );
    if !v2pm.iter().all(|x| x.is_finite()) {
        return unusable;
    }
    let Some(svd) = v2pm.try_svd(true, true, 5.0 * f64::EPSILON, MAX_SVD_ITERATIONS) else {
        return unusable;
    };
    let u = svd.u.expect("requested");
    let vt = svd.v_t.expect("requested");
    let s = svd.singular_values;
    let smax = s.max();
    let tol = smax * 1e-10;
    let mut sinv = SVector::<f64, N_UNK>::zeros();
    let mut smin = f64::INFINITY;
    let mut weak = 0;
    for k in 0..N_UNK {
        if s[k] > tol {
            sinv[k] = 1.0 / s[k];
            smin = smin.min(s[k]);
        } else {
            smin = 0.0;
        }
        if s[k] < 0.1 * smax {
            weak += 1;
        }
    }
    // P2VM = V S⁺ Uᵀ.
    let p2vm = vt.transpose() * nalgebra::Matrix::from_diagonal(&sinv) * u.transpose();
    let condition_number = if smin > 0.0 {
        smax / smin
    } else {
        f64::INFINITY
    };
    (
        p2vm,
        P2vmQuality {
            condition_number,
            weak_singular_values: weak,
        },
    )
}

impl Instrument {
    /// Number of spectral channels.
    pub fn nwave(&self) -> usize {
        self.wavelengths_m.len()
    }

    /// Number of polarizations.
    pub fn npol(&self) -> usize {
        self.polarization.count()
    }

    /// Image width in pixels (`24·nx`).
    pub fn sizex(&self) -> usize {
        N_OUT * self.nx
    }

    /// Image height in pixels (`nwave·npol`).
    pub fn sizey(&self) -> usize {
        self.nwave() * self.npol()
    }

    /// Pixels per frame.
    pub fn npix(&self) -> usize {
        self.sizex() * self.sizey()
    }

    /// Index of the first pixel of output `r`, channel `j`, polarization `p` in a frame.
    #[inline]
    pub fn pixel_index(&self, r: usize, j: usize, p: usize) -> usize {
        self.sizex() * (j + self.nwave() * p) + r * self.nx
    }

    /// The ratio R between phase delay and group delay: `(1/λ0) / mean|Δ(1/λ)|` (DESIGN.md §4).
    pub fn r_factor(&self, lambda0_um: f64) -> f64 {
        let sigma: Vec<f64> = self.wavelengths_m.iter().map(|l| 1.0 / (l * 1e6)).collect();
        let n = sigma.len();
        if n < 2 {
            return f64::INFINITY;
        }
        let mean_step = sigma.windows(2).map(|w| (w[1] - w[0]).abs()).sum::<f64>() / (n - 1) as f64;
        (1.0 / lambda0_um) / mean_step
    }

    /// Check every shape and value; the error names what is wrong.
    pub fn validate(&self) -> Result<(), InstrumentError> {
        let nwave = self.nwave();
        if nwave < 2 {
            return Err(InstrumentError::Value {
                what: "wavelengths".into(),
                reason: format!("{nwave} channel(s): the group delay needs at least 2"),
            });
        }
        if let Some(l) = self
            .wavelengths_m
            .iter()
            .find(|l| !(l.is_finite() && **l > 0.0))
        {
            return Err(InstrumentError::Value {
                what: "wavelengths".into(),
                reason: format!("{l} m is not a wavelength"),
            });
        }
        if !(self.nx == 1 || self.nx == 2) {
            return Err(InstrumentError::Value {
                what: "nx".into(),
                reason: format!("{} pixels per output (1 or 2 expected)", self.nx),
            });
        }
        if !(self.gain_adu_per_e.is_finite() && self.gain_adu_per_e > 0.0) {
            return Err(InstrumentError::Value {
                what: "gain".into(),
                reason: format!("{} ADU/e⁻ must be > 0", self.gain_adu_per_e),
            });
        }
        if self.regions.len() != N_OUT {
            return Err(InstrumentError::Shape {
                what: "detector regions (per polarization)".into(),
                expected: N_OUT,
                got: self.regions.len(),
            });
        }
        let mut seen = [[false; 4]; N_BASE];
        for r in &self.regions {
            if seen[r.baseline][r.output as usize] {
                return Err(InstrumentError::Regions(format!(
                    "baseline {}{} output {} appears twice",
                    BASELINES[r.baseline].0 + 1,
                    BASELINES[r.baseline].1 + 1,
                    (b'A' + r.output) as char
                )));
            }
            seen[r.baseline][r.output as usize] = true;
        }
        let npix = self.npix();
        for (what, len) in [
            ("background mean", self.background_mean.len()),
            ("background variance", self.background_var.len()),
            ("bad-pixel mask", self.bad_pixels.len()),
        ] {
            if len != npix {
                return Err(InstrumentError::Shape {
                    what: what.into(),
                    expected: npix,
                    got: len,
                });
            }
        }
        if self
            .background_var
            .iter()
            .any(|v| !(v.is_finite() && *v >= 0.0))
        {
            return Err(InstrumentError::Value {
                what: "background variance".into(),
                reason: "values must be finite and ≥ 0".into(),
            });
        }
        let nmat = nwave * self.npol();
        if self.v2pm.len() != nmat {
            return Err(InstrumentError::Shape {
                what: "V2PM (one per channel and polarization)".into(),
                expected: nmat,
                got: self.v2pm.len(),
            });
        }
        for (k, m) in self.v2pm.iter().enumerate() {
            if m.iter().any(|x| !x.is_finite()) {
                return Err(InstrumentError::Value {
                    what: format!("V2PM of channel {} polarization {}", k % nwave, k / nwave),
                    reason: "non-finite values".into(),
                });
            }
        }
        Ok(())
    }

    /// Region names in the ESO order (34, 32, 24, 31, 41, 21 × A, C, B, D), combined polarization.
    pub fn eso_regions() -> Vec<RegionName> {
        ESO_REGION_ORDER
            .iter()
            .map(|n| parse_regname(n).expect("the ESO order parses"))
            .collect()
    }

    /// An ideal ABCD instrument: ESO region order, outputs A, B, C, D at phases 0, π/2, π, 3π/2,
    /// each beam split equally over its 12 outputs (T = 1/12), instrumental contrast 1, no dark,
    /// σ_sky = 0 and γ = 1. Wavelengths evenly spaced over 1.99–2.45 µm (6 channels as the paper).
    pub fn ideal(nwave: usize, polarization: Polarization, nx: usize) -> Instrument {
        let wavelengths_m = (0..nwave)
            .map(|j| {
                let t = if nwave > 1 {
                    j as f64 / (nwave - 1) as f64
                } else {
                    0.5
                };
                (1.99 + t * (2.45 - 1.99)) * 1e-6
            })
            .collect();
        let regions = Self::eso_regions();
        let v2pm = ideal_v2pm(&regions, &[1.0 / 12.0; N_TEL], 1.0, &[0.0; 4]);
        let npix = N_OUT * nx * nwave * polarization.count();
        Instrument {
            wavelengths_m,
            polarization,
            nx,
            regions,
            gain_adu_per_e: 1.0,
            background_mean: vec![0.0; npix],
            background_var: vec![0.0; npix],
            bad_pixels: vec![false; npix],
            v2pm: vec![v2pm; nwave * polarization.count()],
        }
    }
}

/// A V2PM for the given regions: transmission `t[beam]` per output, contrast `c`, output phases
/// `phase_offsets[output] + output·π/2` (A, B, C, D). A region with reversed ports measures the
/// conjugate coherent flux: its phase enters with the opposite sign.
pub fn ideal_v2pm(
    regions: &[RegionName],
    t: &[f64; N_TEL],
    c: f64,
    phase_offsets: &[f64; 4],
) -> V2pm {
    let mut m = V2pm::zeros();
    for (r, reg) in regions.iter().enumerate() {
        let (i, j) = BASELINES[reg.baseline];
        m[(r, i)] = t[i];
        m[(r, j)] = t[j];
        let coh = 2.0 * (t[i] * t[j]).sqrt() * c;
        let phi = f64::from(reg.sign)
            * (reg.output as f64 * PI / 2.0 + phase_offsets[reg.output as usize]);
        m[(r, N_TEL + reg.baseline)] = coh * phi.cos();
        m[(r, N_TEL + N_BASE + reg.baseline)] = coh * phi.sin();
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use num_complex::Complex64;

    /// A NaN made nalgebra's SVD loop forever (fuzz/regressions/p2vm/): it is now an unusable
    /// inversion, returned at once.
    #[test]
    fn non_finite_v2pm_inverts_to_zero_without_hanging() {
        let mut v2pm = Instrument::ideal(6, Polarization::Combined, 1).v2pm[0];
        v2pm[(3, 5)] = f64::NAN;
        let (p2vm, q) = pseudo_inverse(&v2pm);
        assert!(p2vm.iter().all(|&x| x == 0.0));
        assert_eq!(q.condition_number, f64::INFINITY);
        assert_eq!(q.weak_singular_values, N_UNK);
    }

    #[test]
    fn ideal_p2vm_inverts_v2pm() {
        let inst = Instrument::ideal(6, Polarization::Combined, 1);
        inst.validate().unwrap();
        let (p2vm, q) = pseudo_inverse(&inst.v2pm[0]);
        let id = p2vm * inst.v2pm[0];
        assert!((id - SMatrix::<f64, 16, 16>::identity()).abs().max() < 1e-12);
        assert!(q.condition_number < 10.0);
        assert_eq!(q.weak_singular_values, 0);
    }

    #[test]
    fn v2pm_reproduces_fringes_with_sign_convention() {
        // Γ_ij = √(F_i F_j) e^{iΦ_ij}: output A of a region sees F_i/12 + F_j/12 + 2√(..)/12 cos Φ,
        // and a reversed region (32) sees the same cosine: its A is at phase 0 either way, its B at
        // −π/2 instead of +π/2.
        let regions = Instrument::eso_regions();
        let v = ideal_v2pm(&regions, &[1.0 / 12.0; 4], 1.0, &[0.0; 4]);
        let f: [f64; 4] = [100.0, 200.0, 300.0, 400.0];
        let phi23 = 0.7;
        let g23 = Complex64::from_polar((f[1] * f[2]).sqrt(), phi23);
        let mut x = SVector::<f64, 16>::zeros();
        for t in 0..4 {
            x[t] = f[t];
        }
        x[4 + 3] = g23.re;
        x[10 + 3] = g23.im;
        let q = v * x;
        // Region 32-B is row 6 in the ESO order; it measures cos(Φ23 + π/2).
        let expect = (f[1] + f[2]) / 12.0 + 2.0 / 12.0 * g23.norm() * (phi23 + PI / 2.0).cos();
        assert!((q[6] - expect).abs() < 1e-9, "{} vs {}", q[6], expect);
    }

    #[test]
    fn r_factor_from_wavelengths() {
        let inst = Instrument::ideal(6, Polarization::Combined, 1);
        let r = inst.r_factor(2.2);
        // 1.99..2.45 µm in 6 channels: Δσ ≈ 0.0189 µm⁻¹ per step → R ≈ 24.
        assert!((r - 24.0).abs() < 1.0, "R = {r}");
    }

    #[test]
    fn validate_rejects_bad_shapes() {
        let mut inst = Instrument::ideal(5, Polarization::Split, 2);
        inst.validate().unwrap();
        inst.v2pm.pop();
        assert!(matches!(
            inst.validate(),
            Err(InstrumentError::Shape { .. })
        ));
        let mut inst = Instrument::ideal(5, Polarization::Combined, 1);
        inst.regions[1] = inst.regions[0];
        assert!(matches!(inst.validate(), Err(InstrumentError::Regions(_))));
    }
}
