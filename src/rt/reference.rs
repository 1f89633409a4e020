//! Reference vectors, Sect. "sc:reference" (Eqs. "eq:RefPD", "eq:RefGD").
//!
//! A triangle's noise is `Σ ⟨Var Φ⟩_300` over its three baselines; the noisiest triangle is
//! dropped, chosen once per science frame (at each science-detector reset), not per DIT, so that
//! the reference does not jump during a science integration. Where a baseline of triangle ijk is
//! below `snr_gd` (weight 0), `Θ^PD_ijk` keeps the last value taken while all three were above (0
//! at start) and `Θ^GD_ijk = 0`. While the 300-DIT window is not full the closures take those
//! fixed values too.

use crate::geometry::{reference_vector, N_BASE, N_TRI, TRIANGLE_BASELINES};
use serde::{Deserialize, Serialize};

/// State of the reference computation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceState {
    /// Index of the dropped (noisiest) triangle, 0..4 for 123, 124, 134, 234.
    pub dropped: usize,
    /// Last `Θ^PD` taken while all three baselines of the triangle were above threshold.
    pub theta_pd_held: [f64; N_TRI],
    /// Consecutive DITs each triangle has had all three baselines above threshold: its 300-DIT
    /// bispectrum speaks for tracked frames only once this reaches the window length.
    #[serde(default)]
    pub tracked_run: [u64; N_TRI],
}

impl Default for ReferenceState {
    fn default() -> Self {
        // Before any choice, drop 234: the three closures through telescope 1 are used.
        ReferenceState {
            dropped: 3,
            theta_pd_held: [0.0; N_TRI],
            tracked_run: [0; N_TRI],
        }
    }
}

/// Reference vectors and the closure phases they were built from.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct References {
    /// `Θ^PD` used (rad).
    pub theta_pd: [f64; N_TRI],
    /// `Θ^GD` used (rad).
    pub theta_gd: [f64; N_TRI],
    /// `Ref_Φ` (rad).
    pub ref_phi: [f64; N_BASE],
    /// `Ref_Ψ` (rad of Ψ).
    pub ref_psi: [f64; N_BASE],
}

/// The noisiest triangle from `⟨Var Φ⟩_300` (infinite variances make a triangle the noisiest; ties
/// go to the later triangle so that, with no information, 234 is dropped).
pub fn noisiest_triangle(var_phi_300: &[f64; N_BASE]) -> usize {
    let mut best = N_TRI - 1;
    let mut worst_noise = f64::NEG_INFINITY;
    for (t, tri) in TRIANGLE_BASELINES.iter().enumerate() {
        let noise: f64 = tri.iter().map(|&b| var_phi_300[b]).sum();
        if noise >= worst_noise {
            worst_noise = noise;
            best = t;
        }
    }
    best
}

impl ReferenceState {
    /// Update for one DIT. `science_reset` is true at the first DIT of a science frame;
    /// `tracked[b]` is true where the baseline is above `snr_gd`; the raw closures are NaN while
    /// their window is not full; `window` is the closure window length (DIT).
    pub fn update(
        &mut self,
        window: usize,
        science_reset: bool,
        var_phi_300: &[f64; N_BASE],
        tracked: &[bool; N_BASE],
        theta_pd_raw: &[f64; N_TRI],
        theta_gd_raw: &[f64; N_TRI],
    ) -> References {
        if science_reset {
            self.dropped = noisiest_triangle(var_phi_300);
        }
        let mut theta_pd = [0.0; N_TRI];
        let mut theta_gd = [0.0; N_TRI];
        for (t, tri) in TRIANGLE_BASELINES.iter().enumerate() {
            let all_tracked = tri.iter().all(|&b| tracked[b]);
            self.tracked_run[t] = if all_tracked {
                self.tracked_run[t] + 1
            } else {
                0
            };
            if self.tracked_run[t] >= window as u64 && theta_pd_raw[t].is_finite() {
                self.theta_pd_held[t] = theta_pd_raw[t];
            }
            theta_pd[t] = self.theta_pd_held[t];
            theta_gd[t] = if all_tracked && theta_gd_raw[t].is_finite() {
                theta_gd_raw[t]
            } else {
                0.0
            };
        }
        References {
            theta_pd,
            theta_gd,
            ref_phi: reference_vector(&theta_pd, self.dropped),
            ref_psi: reference_vector(&theta_gd, self.dropped),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noisiest_triangle_is_dropped() {
        // Baseline 34 very noisy: triangles 134 and 234 contain it; 234 also has 24 noisy.
        let v = [0.01, 0.01, 0.01, 0.01, 0.5, 2.0];
        assert_eq!(noisiest_triangle(&v), 3);
        let v = [2.0, 0.01, 0.01, 0.5, 0.01, 0.01];
        assert_eq!(noisiest_triangle(&v), 0);
        assert_eq!(noisiest_triangle(&[f64::INFINITY; 6]), 3);
    }

    #[test]
    fn low_snr_closures_are_held_or_zeroed() {
        let mut s = ReferenceState::default();
        let v = [0.01; 6];
        let all = [true; 6];
        let raw_pd = [0.1, 0.2, 0.3, 0.4];
        let raw_gd = [0.01, 0.02, 0.03, 0.04];
        let r = s.update(1, true, &v, &all, &raw_pd, &raw_gd);
        assert_eq!(r.theta_pd, raw_pd);
        assert_eq!(r.theta_gd, raw_gd);
        // Baseline 12 lost: triangles 123 and 124 hold Θ^PD, zero Θ^GD.
        let mut tr = all;
        tr[0] = false;
        let r = s.update(
            1,
            false,
            &v,
            &tr,
            &[9.0, 9.0, 0.35, 0.45],
            &[9.0, 9.0, 0.05, 0.06],
        );
        assert_eq!(r.theta_pd, [0.1, 0.2, 0.35, 0.45]);
        assert_eq!(r.theta_gd, [0.0, 0.0, 0.05, 0.06]);
        // The triangle choice does not change without a science reset.
        let before = s.dropped;
        s.update(
            1,
            false,
            &[0.01, 0.01, 0.01, 9.0, 9.0, 9.0],
            &all,
            &raw_pd,
            &raw_gd,
        );
        assert_eq!(s.dropped, before);
        s.update(
            1,
            true,
            &[9.0, 9.0, 0.01, 9.0, 0.01, 0.01],
            &all,
            &raw_pd,
            &raw_gd,
        );
        assert_eq!(s.dropped, 0);
    }

    /// A triangle that has just come back takes a new Θ^PD only once its whole closure window
    /// holds tracked frames.
    #[test]
    fn closure_is_refreshed_only_after_a_full_tracked_window() {
        let mut s = ReferenceState::default();
        let v = [0.01; 6];
        let all = [true; 6];
        for _ in 0..2 {
            let r = s.update(3, false, &v, &all, &[0.5; 4], &[0.0; 4]);
            assert_eq!(
                r.theta_pd, [0.0; 4],
                "refreshed before the window was tracked"
            );
        }
        let r = s.update(3, false, &v, &all, &[0.5; 4], &[0.0; 4]);
        assert_eq!(r.theta_pd, [0.5; 4]);
    }
}
