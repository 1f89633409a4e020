//! Linear model of the group-delay loop (Sect. "sec:control2"), to choose and show its gain.
//!
//! With the dead zone ignored, the GD loop is an integrator `u_n = u_{n−1} + g·m_n` on a
//! measurement `m_n` that is the 40-DIT moving average of the residual OPD (Eq. "eq:psiavg"),
//! seen after a pure delay of `d` DIT. The open-loop transfer function is
//!
//! `L(z) = g / (1 − z⁻¹) · (1/N) Σ_{k<N} z^{−k} · z^{−d}`,
//!
//! and we report the closed-loop response `T = L/(1 + L)` (how the correction follows the
//! disturbance; its −3 dB frequency is the "cut-off" of DESIGN.md §8) and the rejection
//! `S = 1/(1 + L)`. Because N and d are in DIT, the cut-off is a fixed fraction of the frame
//! rate for a given gain per DIT: the paper's 13, 4.5, 1.5 Hz at 909, 303, 97 Hz (≈ fs/70).

use num_complex::Complex64;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// One frequency of the GD loop's Bode curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GdLoopPoint {
    /// Frequency (Hz).
    pub frequency_hz: f64,
    /// |T| in dB (closed loop).
    pub closed_loop_db: f64,
    /// |S| in dB (rejection).
    pub rejection_db: f64,
    /// Phase of the open loop L (degrees, wrapped).
    pub open_loop_phase_deg: f64,
}

/// `L(e^{iω})` at frequency `f_hz`.
pub fn open_loop(gain: f64, n_avg: usize, delay_dit: usize, f_hz: f64, rate_hz: f64) -> Complex64 {
    let w = 2.0 * PI * f_hz / rate_hz;
    let zinv = Complex64::from_polar(1.0, -w);
    let mut avg = Complex64::new(0.0, 0.0);
    let mut p = Complex64::new(1.0, 0.0);
    for _ in 0..n_avg {
        avg += p;
        p *= zinv;
    }
    avg /= n_avg as f64;
    gain / (Complex64::new(1.0, 0.0) - zinv) * avg * zinv.powu(delay_dit as u32)
}

/// The Bode curve at the given frequencies.
pub fn bode(
    gain: f64,
    n_avg: usize,
    delay_dit: usize,
    rate_hz: f64,
    freqs: &[f64],
) -> Vec<GdLoopPoint> {
    freqs
        .iter()
        .map(|&f| {
            let l = open_loop(gain, n_avg, delay_dit, f, rate_hz);
            let t = l / (1.0 + l);
            let s = 1.0 / (1.0 + l);
            GdLoopPoint {
                frequency_hz: f,
                closed_loop_db: 20.0 * t.norm().log10(),
                rejection_db: 20.0 * s.norm().log10(),
                open_loop_phase_deg: l.arg().to_degrees(),
            }
        })
        .collect()
}

/// Closed-loop figures: the −3 dB frequency of T (first crossing, Hz) and the resonance
/// (maximum of |T| in dB), scanned in steps of `rate/200000` up to Nyquist.
pub fn cutoff_and_resonance(gain: f64, n_avg: usize, delay_dit: usize, rate_hz: f64) -> (f64, f64) {
    let n = 200_000;
    let mut cutoff = f64::NAN;
    let mut peak = f64::NEG_INFINITY;
    for k in 1..n {
        let f = 0.5 * rate_hz * k as f64 / n as f64;
        let l = open_loop(gain, n_avg, delay_dit, f, rate_hz);
        let t_db = 20.0 * (l / (1.0 + l)).norm().log10();
        peak = peak.max(t_db);
        if cutoff.is_nan() && t_db < -3.0 {
            cutoff = f;
        }
    }
    (cutoff, peak)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// DESIGN.md §8: with a 40-DIT average and a 3-DIT delay, g ≈ 0.075 is needed for a 13 Hz
    /// cut-off at 909 Hz and gives a 13–15 dB resonance; g ≈ 0.03 gives ≈ 8 Hz with < 1 dB.
    #[test]
    fn gain_choice_at_909_hz() {
        let (f, peak) = cutoff_and_resonance(0.075, 40, 3, 909.0);
        assert!((12.0..14.5).contains(&f), "g = 0.075: cut-off {f} Hz");
        assert!(
            (12.0..16.0).contains(&peak),
            "g = 0.075: resonance {peak} dB"
        );
        let (f, peak) = cutoff_and_resonance(0.03, 40, 3, 909.0);
        assert!((7.0..9.5).contains(&f), "g = 0.03: cut-off {f} Hz");
        assert!(peak < 1.0, "g = 0.03: resonance {peak} dB");
    }

    /// The cut-off scales with the frame rate for a fixed gain per DIT.
    #[test]
    fn cutoff_scales_with_rate() {
        let (f909, _) = cutoff_and_resonance(0.03, 40, 3, 909.0);
        let (f97, _) = cutoff_and_resonance(0.03, 40, 3, 97.0);
        assert!((f909 / f97 - 909.0 / 97.0).abs() < 0.01 * 909.0 / 97.0);
    }

    #[test]
    fn integrator_follows_at_low_frequency() {
        let p = bode(0.03, 40, 3, 909.0, &[0.01]);
        assert!(p[0].closed_loop_db.abs() < 0.01);
        assert!(p[0].rejection_db < -40.0);
    }
}
