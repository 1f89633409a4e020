//! Two baselines to a vector: helpers for per-baseline arithmetic written on all six baselines
//! at once in `wide::f64x2` lanes (the POL's trackers in [`crate::analysis::pol`], the residual
//! tables' sums in [`crate::analysis::residuals`]).
//!
//! LLVM does not vectorise such code written as loops over `[f64; 6]` (each baseline's
//! branches stay scalar); written on lanes, the branches become masks and selects. Every helper
//! gives `f64`'s result bit for bit, lane by lane (the tests below), so that a product computed
//! in lanes is the same as the scalar code's: only IEEE `+ − × ÷`, comparisons and selects.

use crate::geometry::N_BASE;
use wide::f64x2;

/// A lane mask's "true": all bits set.
pub const TRUE: f64 = f64::from_bits(u64::MAX);

/// The mask of two booleans.
#[inline(always)]
pub fn mask(a: bool, b: bool) -> f64x2 {
    f64x2::new([if a { TRUE } else { 0.0 }, if b { TRUE } else { 0.0 }])
}

/// Baselines `2c` and `2c + 1` of `a`.
#[inline(always)]
pub fn load(a: &[f64; N_BASE], c: usize) -> f64x2 {
    f64x2::new([a[2 * c], a[2 * c + 1]])
}

/// Writes baselines `2c` and `2c + 1` of `a`.
#[inline(always)]
pub fn store(a: &mut [f64; N_BASE], c: usize, v: f64x2) {
    let [x, y] = v.to_array();
    a[2 * c] = x;
    a[2 * c + 1] = y;
}

/// `is_finite` on two lanes, in two instructions: `x − x` is 0 for a finite `x`, NaN otherwise.
#[inline(always)]
#[allow(clippy::eq_op)]
pub fn finite(x: f64x2) -> f64x2 {
    (x - x).simd_eq(f64x2::ZERO)
}

/// `x + 1` where `mask` is set, else `x`
/// (a count: `x ≥ 0`, so adding `+0` leaves it as it is).
#[inline(always)]
pub fn count_where(mask: f64x2, x: f64x2) -> f64x2 {
    x + (mask & f64x2::ONE)
}

/// `x + y` where `mask` is set, else `x`, bit for bit: `x − (−y)` is `x + y`, and `x − (+0)`
/// is `x` whatever its sign (a NaN sum may differ in its sign bit; the callers add finite
/// values only).
#[inline(always)]
pub fn add_where(mask: f64x2, x: f64x2, y: f64x2) -> f64x2 {
    x - (mask & -y)
}

/// `f64::clamp` on two lanes: NaN stays NaN.
#[inline(always)]
pub fn clamp_x2(x: f64x2, lo: f64, hi: f64) -> f64x2 {
    // wide's `fast_max`/`fast_min` differ from `f64::max`/`min` only when an operand is NaN (on
    // x86 they return the bound, on AArch64 NaN): the bounds are not, and a NaN `x` is taken
    // apart. (wide's `max`/`min` test the bounds for NaN at every call.)
    let c = x.fast_max(f64x2::splat(lo)).fast_min(f64x2::splat(hi));
    x.is_nan().select(x, c)
}

/// `f64::min(x, hi)` on two lanes, for a bound that is not NaN: a NaN `x` gives `hi`.
#[inline(always)]
pub fn min_x2(x: f64x2, hi: f64) -> f64x2 {
    let hi = f64x2::splat(hi);
    x.is_nan().select(hi, x.fast_min(hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lane helpers give `f64`'s results bit for bit, NaN, infinities and signed zeros
    /// included.
    #[test]
    fn lane_helpers_are_f64_bit_for_bit() {
        let xs = [
            0.0,
            -0.0,
            0.3,
            -0.3,
            1.0,
            -1.0,
            9.0,
            12.0,
            -7.5,
            1e-320,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let bits = |v: f64x2| v.to_array().map(f64::to_bits);
        for &x in &xs {
            for &y in &xs {
                let v = f64x2::new([x, y]);
                assert_eq!(
                    bits(clamp_x2(v, -1.0, 1.0)),
                    [x.clamp(-1.0, 1.0).to_bits(), y.clamp(-1.0, 1.0).to_bits()],
                    "clamp({x}, {y})"
                );
                assert_eq!(
                    bits(min_x2(v, 9.0)),
                    [x.min(9.0).to_bits(), y.min(9.0).to_bits()],
                    "min({x}, {y})"
                );
                assert_eq!(
                    finite(v).to_bitmask(),
                    u32::from(x.is_finite()) | u32::from(y.is_finite()) << 1,
                    "finite({x}, {y})"
                );
                for (m, k) in [(mask(true, false), 0), (mask(false, true), 1)] {
                    let a = bits(add_where(m, v, f64x2::new([y, x])));
                    let (u, w) = ([x, y][k], [y, x][k]);
                    // A NaN sum may differ in its sign bit (`−NaN` is negated); `step_lanes`
                    // adds only finite values.
                    if (u + w).is_nan() {
                        assert!(f64::from_bits(a[k]).is_nan(), "{u} + {w}");
                    } else {
                        assert_eq!(a[k], (u + w).to_bits(), "{u} + {w}");
                    }
                    assert_eq!(a[1 - k], [x, y][1 - k].to_bits(), "{x}, {y} unmasked");
                }
            }
        }
        let counts = count_where(mask(true, false), f64x2::new([3.0, 0.0])).to_array();
        assert_eq!(counts, [4.0, 0.0]);
    }
}
