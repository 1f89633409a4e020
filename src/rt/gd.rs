//! Group-delay controller (Sect. "sec:control2"), π modulation (Eq. "eq:seq") and fringe search.
//!
//! The seven blocks of Fig. "fig:GDblocks":
//! 1. comparator `ε = Ref_Ψ − Ψ`; 2. wrap to `[−π, π)`; 3. `ε' = I_GD⁶ ε`;
//! 4. dead zone of half-width `2π/R` (one wavelength of OPD either side, the text's value; the
//!    equation's `π/R` would put the ±π modulation on the edge of the dead zone), then `I_GD⁶`
//!    again — the dead zone acts per baseline and breaks the colinearity with piston space; without
//!    the second projection a lost telescope's piston would be driven;
//! 5. integrator `u'_GD += G_GD·R·ε''` (Ψ radians → phase-delay radians by R); 6. `M†`;
//! 7. round each piston to a multiple of 2π.
//!
//! Fringe search (DESIGN.md §4 item 10): `u_search,n = u_search,n−1 + (I − I_GD⁴) f Δu_saw,n`,
//! incremental, so that a baseline keeps the offset at which its fringe was found. The sawtooth
//! moves at a constant speed and turns at amplitudes growing by one step per half period
//! (+a, −2a, +3a, …).

use crate::geometry::{opd_to_pistons, wrap, N_BASE, N_TEL};
use nalgebra::{Matrix4, Matrix6, Vector4, Vector6};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// The four modulation patterns of Eq. "eq:seq" (rad per beam).
pub const MODULATION_PATTERNS: [[f64; N_TEL]; 4] = [
    [0.0, 0.0, 0.0, 0.0],
    [PI / 2.0, PI / 2.0, -PI / 2.0, -PI / 2.0],
    [PI / 2.0, -PI / 2.0, PI / 2.0, -PI / 2.0],
    [PI / 2.0, -PI / 2.0, -PI / 2.0, PI / 2.0],
];

/// Modulation command for science frame `science_frame` (patterns cycle 0, 1, 2, 3).
pub fn modulation(science_frame: u64) -> [f64; N_TEL] {
    MODULATION_PATTERNS[(science_frame % 4) as usize]
}

/// Dead zone (block 4): zero inside `±half_width`, shifted towards zero outside.
#[inline]
pub fn dead_zone(x: f64, half_width: f64) -> f64 {
    if x > half_width {
        x - half_width
    } else if x < -half_width {
        x + half_width
    } else {
        0.0
    }
}

/// Round to the nearest multiple of 2π (block 7).
#[inline]
pub fn round_2pi(x: f64) -> f64 {
    (x / (2.0 * PI)).round() * 2.0 * PI
}

/// State of the group-delay integrator.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GdState {
    /// Integrator output `u'_GD` in OPD space (phase-delay radians).
    pub u_prime: [f64; N_BASE],
}

/// Output of one GD step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GdOutput {
    /// `ε'` after the first projection (Ψ radians).
    pub error: [f64; N_BASE],
    /// Baselines whose `|ε'|` is inside the dead zone.
    pub in_dead_zone: [bool; N_BASE],
    /// `u_GD` per beam (rad, multiples of 2π).
    pub u_gd: [f64; N_TEL],
}

impl GdState {
    /// One DIT of the seven blocks.
    pub fn step(
        &mut self,
        ref_psi: &[f64; N_BASE],
        psi: &[f64; N_BASE],
        i_gd6: &Matrix6<f64>,
        gain: f64,
        r: f64,
        dead_zone_half_width: f64,
    ) -> GdOutput {
        let mut eps = Vector6::zeros();
        for b in 0..N_BASE {
            let e = wrap(ref_psi[b] - psi[b]);
            // A non-finite measurement (weight 0) must not reach I_GD⁶: 0·NaN = NaN.
            eps[b] = if e.is_finite() { e } else { 0.0 };
        }
        let e1 = i_gd6 * eps;
        let mut e2 = Vector6::zeros();
        let mut out = GdOutput::default();
        for b in 0..N_BASE {
            out.error[b] = e1[b];
            out.in_dead_zone[b] = e1[b].abs() <= dead_zone_half_width;
            e2[b] = dead_zone(e1[b], dead_zone_half_width);
        }
        let e3 = i_gd6 * e2;
        for b in 0..N_BASE {
            self.u_prime[b] += gain * r * e3[b];
        }
        out.u_gd = self.command();
        out
    }

    /// `u_GD = round_2π(M† u'_GD)` (blocks 6 and 7).
    pub fn command(&self) -> [f64; N_TEL] {
        opd_to_pistons(&self.u_prime).map(round_2pi)
    }
}

/// State of the fringe search.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SearchState {
    /// Accumulated search command per beam (rad).
    pub u_search: [f64; N_TEL],
    /// Current sawtooth value per unit factor (rad).
    pub saw: f64,
    /// Direction of the sawtooth (+1 / −1).
    pub direction: f64,
    /// Number of the current half period (1, 2, …): the turning amplitude is `leg · step`.
    pub leg: u32,
}

impl SearchState {
    /// Restart the sawtooth (at each entry to SEARCHING); the accumulated offsets are kept.
    pub fn restart_sawtooth(&mut self) {
        self.saw = 0.0;
        self.direction = 1.0;
        self.leg = 1;
    }

    /// Forget everything (IDLE).
    pub fn reset(&mut self) {
        *self = SearchState::default();
        self.restart_sawtooth();
    }

    /// One DIT of search: advance the sawtooth and add `(I − I_GD⁴) f Δu_saw`.
    pub fn step(
        &mut self,
        i_gd4: &Matrix4<f64>,
        factors: &[f64; N_TEL],
        speed: f64,
        amplitude_step: f64,
    ) {
        if self.leg == 0 {
            self.restart_sawtooth();
        }
        let target = self.direction * self.leg as f64 * amplitude_step;
        let mut next = self.saw + self.direction * speed;
        if (self.direction > 0.0 && next >= target) || (self.direction < 0.0 && next <= target) {
            next = target;
            self.direction = -self.direction;
            self.leg += 1;
        }
        let delta = next - self.saw;
        self.saw = next;
        let f = Vector4::from(*factors) * delta;
        let inc = (Matrix4::identity() - i_gd4) * f;
        for t in 0..N_TEL {
            self.u_search[t] += inc[t];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pistons_to_opd;
    use crate::rt::weighting::projections;

    #[test]
    fn dead_zone_and_quantisation() {
        let h = 2.0 * PI / 24.0;
        assert_eq!(dead_zone(0.5 * h, h), 0.0);
        assert_eq!(dead_zone(-h, h), 0.0);
        assert!((dead_zone(1.5 * h, h) - 0.5 * h).abs() < 1e-15);
        assert!((dead_zone(-3.0 * h, h) + 2.0 * h).abs() < 1e-15);
        assert_eq!(round_2pi(0.9 * PI), 0.0);
        assert_eq!(round_2pi(1.1 * PI), 2.0 * PI);
        assert_eq!(round_2pi(-5.0 * PI - 0.1), -6.0 * PI);
        // GD output is always a multiple of 2π per beam.
        let mut gd = GdState::default();
        let p = projections(&[1.0; 6], 1.5);
        let psi = pistons_to_opd(&[0.0, 0.3, -0.2, 0.1]);
        for _ in 0..500 {
            let o = gd.step(&[0.0; 6], &psi, &p.i_gd6, 0.05, 24.0, h);
            for u in o.u_gd {
                assert!((u / (2.0 * PI) - (u / (2.0 * PI)).round()).abs() < 1e-12);
            }
        }
        // Errors inside the dead zone do not move the integrator.
        let mut gd = GdState::default();
        let small = pistons_to_opd(&[0.0, 0.1 * h, 0.0, 0.0]);
        gd.step(&[0.0; 6], &small, &p.i_gd6, 0.05, 24.0, h);
        assert_eq!(gd.u_prime, [0.0; 6]);
    }

    #[test]
    fn modulation_gives_two_zero_and_two_pi_offsets_per_baseline() {
        for b in 0..6 {
            let mut zeros = 0;
            let mut pis = 0;
            for k in 0..4 {
                let o = pistons_to_opd(&modulation(k))[b];
                if o.abs() < 1e-12 {
                    zeros += 1;
                } else if (o.abs() - PI).abs() < 1e-12 {
                    pis += 1;
                }
            }
            assert_eq!((zeros, pis), (2, 2), "baseline {b}");
        }
        assert_eq!(modulation(5), MODULATION_PATTERNS[1]);
    }

    #[test]
    fn search_increment_vanishes_at_full_rank_and_equals_factors_at_rank_0() {
        let f = [-2.75, -1.75, 1.25, 3.25];
        let mut s = SearchState::default();
        s.restart_sawtooth();
        let p0 = projections(&[0.0; 6], 1.5);
        s.step(&p0.i_gd4, &f, 0.1, 10.0);
        for t in 0..4 {
            assert!((s.u_search[t] - f[t] * 0.1).abs() < 1e-15);
        }
        let mut s = SearchState::default();
        s.restart_sawtooth();
        let p3 = projections(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 1.5);
        for _ in 0..100 {
            s.step(&p3.i_gd4, &f, 0.1, 10.0);
        }
        for t in 0..4 {
            assert!(s.u_search[t].abs() < 1e-12, "{:?}", s.u_search);
        }
    }

    #[test]
    fn found_baseline_keeps_its_offset() {
        // Search with nothing found, then baseline 12 found: its OPD offset must stay where it was
        // found while the others keep moving.
        let f = [-2.75, -1.75, 1.25, 3.25];
        let mut s = SearchState::default();
        s.restart_sawtooth();
        let p0 = projections(&[0.0; 6], 1.5);
        for _ in 0..37 {
            s.step(&p0.i_gd4, &f, 0.05, 3.0);
        }
        let found = pistons_to_opd(&s.u_search)[0];
        let p1 = projections(&[5.0, 0.0, 0.0, 0.0, 0.0, 0.0], 1.5);
        for _ in 0..1000 {
            s.step(&p1.i_gd4, &f, 0.05, 3.0);
        }
        let opd = pistons_to_opd(&s.u_search);
        assert!((opd[0] - found).abs() < 1e-12, "{} vs {}", opd[0], found);
        assert!(
            (opd[5] - pistons_to_opd(&[0.0; 4])[5]).abs() > 0.1,
            "34 still searches"
        );
    }

    #[test]
    fn sawtooth_amplitude_grows() {
        let mut s = SearchState::default();
        s.restart_sawtooth();
        let p0 = projections(&[0.0; 6], 1.5);
        let f = [1.0, 0.0, 0.0, 0.0];
        let mut extremes = vec![];
        let mut last_dir = 1.0;
        for _ in 0..2000 {
            s.step(&p0.i_gd4, &f, 0.1, 1.0);
            if s.direction != last_dir {
                extremes.push(s.saw);
                last_dir = s.direction;
            }
        }
        assert!((extremes[0] - 1.0).abs() < 1e-12);
        assert!((extremes[1] + 2.0).abs() < 1e-12);
        assert!((extremes[2] - 3.0).abs() < 1e-12);
    }
}
