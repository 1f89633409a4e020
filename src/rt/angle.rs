//! The arguments of many phasors at once: `atan2(y, x)` lane by lane, for the twenty angles the
//! estimators take each DIT (Sect. "sec:estim": Φ = arg Σ Γ' on six baselines, Ψ on six, and the
//! closure phases of four triangles from the phase and the group delay).
//!
//! Called one by one, the C library's `atan2` took a fifth of `Core::step` (20 calls, each with
//! its own range reduction, branches and error handling). Here every lane does the same
//! straight-line arithmetic, so the compiler computes 4 or 8 lanes per instruction:
//!
//! 1. fold into the first octant: `n = min(|x|, |y|)`, `d = max(|x|, |y|)`, `t = n/d ∈ [0, 1]`;
//! 2. for `t > 0.66`, `atan t = π/4 + atan z` with `z = (n − d)/(n + d)` (exact numerator by
//!    Sterbenz's lemma), else `z = t`, so that `|z| ≤ 0.66`;
//! 3. `atan z = z + z·z²·P(z²)/Q(z²)`, the degree 4/5 rational approximation of S. L. Moshier's
//!    Cephes library (`atan.c`; relative error 1.8e-16 peak on that interval);
//! 4. back to the quadrant in one step (`r`, `π/2 − r`, `π − r` or `π/2 + r`, the low part of
//!    π/2 added so that the constants cost no accuracy), then the sign of `y`.
//!
//! Accuracy: within 2 ulp of the correctly rounded angle (the test compares 400 000 angles with
//! the C library's). Zeros, infinities and NaN give what IEEE 754 `atan2` gives (±0, ±π/2, ±π,
//! ±π/4, ±3π/4, NaN), bit for bit. Only `+ − × ÷` and comparisons are used and Rust never fuses
//! or reorders them, so every build, whatever its target CPU, computes the same bits.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

/// Numerator of the approximation, highest degree first (Cephes `atan.c`, `P`).
const P: [f64; 5] = [
    -0.8750608600031904,
    -16.157537187333652,
    -75.00855792314705,
    -122.88666844901361,
    -64.85021904942025,
];
/// Denominator without its leading 1, highest degree first (Cephes `atan.c`, `Q`).
const Q: [f64; 5] = [
    24.858464901423062,
    165.02700983169885,
    432.88106049129027,
    485.3903996359137,
    194.5506571482614,
];
/// π/2 − `FRAC_PI_2`: what the double nearest π/2 lacks.
const FRAC_PI_2_LO: f64 = 6.123_233_995_736_766e-17;
/// Above this `t = n/d` the angle is taken about π/4.
const REDUCE_ABOVE: f64 = 0.66;

#[inline(always)]
fn select(c: bool, a: f64, b: f64) -> f64 {
    if c {
        a
    } else {
        b
    }
}

/// `atan2(y[i], x[i])` for every lane (rad, in [−π, π]; module documentation for the method
/// and its accuracy).
#[inline]
pub fn atan2_lanes<const N: usize>(y: &[f64; N], x: &[f64; N]) -> [f64; N] {
    let mut out = [0.0; N];
    for i in 0..N {
        let (yi, xi) = (y[i], x[i]);
        let (ax, ay) = (xi.abs(), yi.abs());
        let swap = ay > ax;
        let n = select(swap, ax, ay);
        let d = select(swap, ay, ax);
        let reduce = n > REDUCE_ABOVE * d;
        let z = select(reduce, n - d, n) / select(reduce, n + d, d);
        let zz = z * z;
        let p = (((P[0] * zz + P[1]) * zz + P[2]) * zz + P[3]) * zz + P[4];
        let q = ((((zz + Q[0]) * zz + Q[1]) * zz + Q[2]) * zz + Q[3]) * zz + Q[4];
        let mut r = z + z * (zz * p / q);
        r = select(reduce, FRAC_PI_4 + (r + 0.5 * FRAC_PI_2_LO), r);
        // n/d is 0/0 when both are zero (the angle is then 0 before the quadrant; not when the
        // other is NaN), and ∞/∞ when both are infinite (π/4).
        r = select((n == 0.0) & !d.is_nan(), 0.0, r);
        r = select((ax == f64::INFINITY) & (ay == f64::INFINITY), FRAC_PI_4, r);
        let (offset, low, sign) = match (swap, xi.is_sign_negative()) {
            (false, false) => (0.0, 0.0, 1.0),
            (true, false) => (FRAC_PI_2, FRAC_PI_2_LO, -1.0),
            (false, true) => (PI, 2.0 * FRAC_PI_2_LO, -1.0),
            (true, true) => (FRAC_PI_2, FRAC_PI_2_LO, 1.0),
        };
        r = offset + (sign * r + low);
        out[i] = select(yi.is_sign_negative(), -r, r);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64).abs_diff(b.to_bits() as i64)
    }

    /// Against the C library's `atan2` (within 1 ulp of the correctly rounded value) on
    /// angles all around the circle, magnitudes from 1e-6 to 1e6, and points of the unit
    /// square; most agree exactly, none by more than 2 ulp.
    #[test]
    fn agrees_with_the_c_library_to_two_ulp() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut worst, mut equal, mut total) = (0, 0, 0);
        for k in 0..50_000 {
            let mut y = [0.0; 8];
            let mut x = [0.0; 8];
            for i in 0..8 {
                if k % 3 == 0 {
                    y[i] = rng.random_range(-1.0..1.0);
                    x[i] = rng.random_range(-1.0..1.0);
                } else {
                    let angle: f64 = rng.random_range(-PI..PI);
                    let magnitude = 10f64.powf(rng.random_range(-6.0..6.0));
                    y[i] = magnitude * angle.sin();
                    x[i] = magnitude * angle.cos();
                }
            }
            let got = atan2_lanes(&y, &x);
            for i in 0..8 {
                let u = ulps(got[i], y[i].atan2(x[i]));
                worst = worst.max(u);
                equal += usize::from(u == 0);
                total += 1;
            }
        }
        assert!(worst <= 2, "{worst} ulp");
        assert!(equal * 10 > total * 8, "{equal} of {total} exact");
    }

    /// Near the ends of the reduction's intervals (t = 0.66, t = 1) and of the circle (±π).
    #[test]
    fn the_seams_of_the_reduction_are_as_accurate() {
        let mut worst = 0;
        for k in 0..20_000 {
            let e = (k as f64 - 10_000.0) * 1e-12;
            for (y, x) in [
                (0.66 + e, 1.0),
                (1.0 + e, 1.0),
                (1.0, 0.66 + e),
                (e, -1.0),
                (-e, -1.0),
                (-1.0 + e, -1.0),
            ] {
                worst = worst.max(ulps(atan2_lanes(&[y], &[x])[0], y.atan2(x)));
            }
        }
        assert!(worst <= 2, "{worst} ulp");
    }

    /// Zeros, infinities and NaN as IEEE 754 `atan2`: the same bits as the C library.
    #[test]
    fn special_values_are_those_of_ieee_atan2() {
        let values = [
            0.0,
            -0.0,
            1.0,
            -1.0,
            1e-310,
            -1e-310,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        for &y in &values {
            for &x in &values {
                let got = atan2_lanes(&[y], &[x])[0];
                let want = y.atan2(x);
                assert!(
                    got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                    "atan2({y:e}, {x:e}) = {got:e}, not {want:e}"
                );
            }
        }
    }
}
