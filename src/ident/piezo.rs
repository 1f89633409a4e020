//! The piezo actuator model: a 5-tap FIR from command (V) to phase (rad).
//!
//! Sect. "sec:eqState" writes `A_P` as an AR(5) companion matrix, but the values of Table
//! "tb:gain" and the Bode curves of Fig. "fig:bode" are those of a FIR with taps at delays of
//! 1..5 DIT (DESIGN.md "Piezo model"):
//!
//! `Φ_piezo,n = Σ_{k=1..5} a_k u_{n−k}`, static gain `G_piezo = Σ a_k`, normalised taps `a_k / G`.
//!
//! This module gives the static gain, the normalised taps used by `C_P` (Eq. "eq:erOPD"), the
//! tap-weighted pure delay, the frequency response `H(f) = Σ a_k e^{−i 2π f k / f_s}`, its Bode
//! table and the −90° frequency quoted in Fig. "fig:bode" (61, 56, 54, 59 Hz at 909 Hz).

use num_complex::Complex64;
use std::f64::consts::PI;

/// Largest frequency step, as a fraction of the sampling rate, over which the phase is unwrapped.
/// The pure delay of five taps turns at most 5 · 360° / 4096 ≈ 0.44° per step, far from the ±180°
/// ambiguity even near a zero of `H` close to the unit circle.
const UNWRAP_STEP: f64 = 1.0 / 4096.0;
/// Bisection target for [`minus90_frequency`], Hz.
const BISECTION_TOL_HZ: f64 = 1e-6;

/// One line of a Bode table.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BodePoint {
    /// Frequency, Hz.
    pub frequency_hz: f64,
    /// `|H(f)|`, in the units of the taps (rad/V for raw taps, 1 for normalised ones).
    pub magnitude: f64,
    /// `20 log10 |H(f)|`, dB.
    pub gain_db: f64,
    /// Unwrapped `arg H(f)`, degrees, continuous from `arg H(0)` (0° for a positive static gain).
    pub phase_deg: f64,
}

/// `G_piezo = Σ a_k` (rad/V for the taps of Table "tb:gain").
pub fn static_gain(taps: &[f64]) -> f64 {
    taps.iter().sum()
}

/// The taps divided by their static gain, `a_k / G_piezo`: with them the controller works in
/// radians and the loop has unit static gain (Sect. "sec:eqState"). A zero static gain gives
/// non-finite values.
pub fn normalised(taps: &[f64; 5]) -> [f64; 5] {
    let g = static_gain(taps);
    taps.map(|a| a / g)
}

/// The tap-weighted lag `Σ k a_k / Σ a_k`, `k = 1..5`, in DIT: the pure delay that dominates the
/// −90° frequency (Fig. "fig:bode").
pub fn pure_delay_dit(taps: &[f64]) -> f64 {
    let weighted: f64 = taps
        .iter()
        .enumerate()
        .map(|(i, a)| (i + 1) as f64 * a)
        .sum();
    weighted / static_gain(taps)
}

/// `H(f) = Σ_k a_k e^{−i 2π f k / f_s}`, tap `k` (1-based) at a delay of `k` samples.
pub fn frequency_response(taps: &[f64], f_hz: f64, rate_hz: f64) -> Complex64 {
    let w = -2.0 * PI * f_hz / rate_hz;
    taps.iter()
        .enumerate()
        .map(|(i, &a)| Complex64::from_polar(a, w * (i + 1) as f64))
        .sum()
}

/// Bode table at `freqs` (Hz, any order; usually ascending).
///
/// The phase is unwrapped by walking in steps of at most `rate_hz / 4096` from 0 Hz to the first
/// frequency and then from each frequency to the next, so a coarse or unordered grid cannot pick
/// the wrong branch. It starts at `arg H(0)`, 0° for a positive static gain.
pub fn bode(taps: &[f64], rate_hz: f64, freqs: &[f64]) -> Vec<BodePoint> {
    let mut tracker = PhaseTracker::new(taps, rate_hz);
    freqs
        .iter()
        .map(|&f| {
            let (h, phase) = tracker.advance_to(f);
            let magnitude = h.norm();
            BodePoint {
                frequency_hz: f,
                magnitude,
                gain_db: 20.0 * magnitude.log10(),
                phase_deg: phase.to_degrees(),
            }
        })
        .collect()
}

/// The lowest frequency below Nyquist at which the unwrapped phase reaches −90°, to 1e-6 Hz.
///
/// The phase is scanned from 0 Hz in steps of `rate_hz / 4096` and the first crossing is refined by
/// bisection. `None` if the phase stays above −90° up to Nyquist, if the static gain is not
/// positive (the phase would not start at 0°: a sign error for this loop, DESIGN.md §4) or if
/// `rate_hz` is not a positive finite number.
pub fn minus90_frequency(taps: &[f64], rate_hz: f64) -> Option<f64> {
    let gain = static_gain(taps);
    if !(rate_hz.is_finite() && rate_hz > 0.0 && gain.is_finite() && gain > 0.0) {
        return None;
    }
    let target = -0.5 * PI;
    let nyquist = 0.5 * rate_hz;
    let step = rate_hz * UNWRAP_STEP;
    let mut tracker = PhaseTracker::new(taps, rate_hz);
    let mut lo = 0.0;
    let mut phase_lo = tracker.phase;
    loop {
        let hi = (lo + step).min(nyquist);
        let (_, phase_hi) = tracker.advance_to(hi);
        if phase_hi <= target {
            // Within one scan step the phase moves by far less than π, so the principal value
            // of H(f) / H(lo) gives the unwrapped phase anywhere in [lo, hi].
            let h_lo = frequency_response(taps, lo, rate_hz);
            let (mut a, mut b) = (lo, hi);
            while b - a > BISECTION_TOL_HZ {
                let mid = 0.5 * (a + b);
                let phase = phase_lo + (frequency_response(taps, mid, rate_hz) / h_lo).arg();
                if phase <= target {
                    b = mid;
                } else {
                    a = mid;
                }
            }
            return Some(0.5 * (a + b));
        }
        if hi >= nyquist {
            return None;
        }
        lo = hi;
        phase_lo = phase_hi;
    }
}

/// Continuous phase of `H` followed along frequency.
struct PhaseTracker<'a> {
    taps: &'a [f64],
    rate_hz: f64,
    f: f64,
    h: Complex64,
    phase: f64,
}

impl<'a> PhaseTracker<'a> {
    fn new(taps: &'a [f64], rate_hz: f64) -> Self {
        let h = frequency_response(taps, 0.0, rate_hz);
        PhaseTracker {
            taps,
            rate_hz,
            f: 0.0,
            h,
            phase: h.arg(),
        }
    }

    /// Walks to `f` in small steps, adding the principal phase increment of each, and returns
    /// `H(f)` with its unwrapped phase (radians).
    fn advance_to(&mut self, f: f64) -> (Complex64, f64) {
        let max_step = self.rate_hz * UNWRAP_STEP;
        let span = f - self.f;
        let n = (span.abs() / max_step).ceil().max(1.0) as usize;
        for i in 1..=n {
            let fi = if i == n {
                f
            } else {
                self.f + span * i as f64 / n as f64
            };
            let h = frequency_response(self.taps, fi, self.rate_hz);
            self.phase += (h / self.h).arg();
            self.h = h;
        }
        self.f = f;
        (self.h, self.phase)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TABLE_GAIN_TAPS;

    const RATE: f64 = 909.0;

    #[test]
    fn table_gain_static_gains_and_delays() {
        let expect_g = [17.45, 17.87, 17.62, 17.42];
        for (t, taps) in TABLE_GAIN_TAPS.iter().enumerate() {
            let g = static_gain(taps);
            let d = pure_delay_dit(taps);
            eprintln!(
                "beam {}: G = {g:.4} rad/V, pure delay {d:.4} DIT = {:.3} ms",
                t + 1,
                1e3 * d / RATE
            );
            assert!((g - expect_g[t]).abs() < 1e-9, "beam {}: G = {g}", t + 1);
            assert!((3.0..4.5).contains(&d), "beam {}: delay {d}", t + 1);
            let h0 = frequency_response(taps, 0.0, RATE);
            assert!((h0.re - g).abs() < 1e-12 && h0.im.abs() < 1e-12);
            let norm = normalised(taps);
            assert!((static_gain(&norm) - 1.0).abs() < 1e-14);
            assert!((pure_delay_dit(&norm) - d).abs() < 1e-12);
        }
    }

    #[test]
    fn table_gain_minus90_frequencies() {
        // Fig. "fig:bode": 61, 56, 54, 59 Hz; DESIGN.md: 61.5, 56.4, 53.9, 59.0 Hz.
        let expect = [61.5, 56.4, 53.9, 59.0];
        for (t, taps) in TABLE_GAIN_TAPS.iter().enumerate() {
            let f = minus90_frequency(taps, RATE).unwrap();
            eprintln!("beam {}: −90° at {f:.4} Hz", t + 1);
            assert!((f - expect[t]).abs() < 0.5, "beam {}: {f}", t + 1);
            let p = bode(taps, RATE, &[f])[0].phase_deg;
            assert!((p + 90.0).abs() < 1e-3, "beam {}: phase {p}", t + 1);
            // Normalising changes the gain, not the phase.
            let fn_ = minus90_frequency(&normalised(taps), RATE).unwrap();
            assert!((fn_ - f).abs() < 2e-6);
        }
    }

    #[test]
    fn bode_unwraps_and_matches_the_response() {
        let taps = TABLE_GAIN_TAPS[0];
        let freqs: Vec<f64> = (0..=454).map(|i| i as f64).collect();
        let b = bode(&taps, RATE, &freqs);
        assert!(b[0].phase_deg.abs() < 1e-12);
        assert!((b[0].magnitude - static_gain(&taps)).abs() < 1e-12);
        assert!((b[0].gain_db - 20.0 * static_gain(&taps).log10()).abs() < 1e-12);
        for w in b.windows(2) {
            // Continuous: no 360° jumps between 1 Hz neighbours.
            assert!((w[1].phase_deg - w[0].phase_deg).abs() < 10.0);
        }
        for p in &b {
            let h = frequency_response(&taps, p.frequency_hz, RATE);
            assert!((p.magnitude - h.norm()).abs() < 1e-12);
            // Same direction as H, whatever the branch.
            let d = (p.phase_deg.to_radians() - h.arg()).rem_euclid(2.0 * PI);
            assert!(d < 1e-9 || 2.0 * PI - d < 1e-9);
        }
        // Beyond −180° at Nyquist the phase has wrapped at least once in principal value.
        assert!(b.last().unwrap().phase_deg < -180.0);
        // A coarse, unordered grid gives the same phases.
        let coarse = bode(&taps, RATE, &[400.0, 10.0, 200.0]);
        for p in coarse {
            let i = p.frequency_hz as usize;
            assert!((p.phase_deg - b[i].phase_deg).abs() < 1e-9);
        }
    }

    #[test]
    fn pure_delays_and_degenerate_cases() {
        // A pure delay of 3 DIT: −90° at f_s / 12.
        let taps = [0.0, 0.0, 2.0, 0.0, 0.0];
        assert_eq!(pure_delay_dit(&taps), 3.0);
        let f = minus90_frequency(&taps, RATE).unwrap();
        assert!((f - RATE / 12.0).abs() < 2e-6, "{f}");
        // One DIT of delay reaches −90° only at f_s / 4 (Nyquist is f_s / 2).
        let f1 = minus90_frequency(&[1.0, 0.0, 0.0, 0.0, 0.0], RATE).unwrap();
        assert!((f1 - RATE / 4.0).abs() < 2e-6);
        // Negative gain or invalid rate.
        assert_eq!(minus90_frequency(&[0.0, 0.0, -1.0, 0.0, 0.0], RATE), None);
        assert_eq!(minus90_frequency(&taps, 0.0), None);
        assert_eq!(minus90_frequency(&taps, f64::NAN), None);
    }
}
