//! Running averages that cost O(1) per frame (DESIGN.md §4 item 4).
//!
//! A ring buffer of the last `len` values of a fixed-width vector and their running sum. The sum
//! is updated by adding the new value and subtracting the one that leaves; whenever the ring
//! wraps, the sum is recomputed exactly from the buffer, so rounding errors cannot accumulate over
//! a night (the recomputation costs `len·width` once every `len` frames: O(width) per frame).
//!
//! [`VarianceRing`] averages variances that may be infinite (a baseline with no coherent flux):
//! an infinite entry is counted rather than summed, so that it leaves the window cleanly (adding
//! and later subtracting +∞ would give NaN forever).

use serde::{Deserialize, Serialize};
use std::ops::{AddAssign, SubAssign};

/// Ring buffer of `len` vectors of `width` values with their running sum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ring<T> {
    len: usize,
    width: usize,
    data: Vec<T>,
    sum: Vec<T>,
    head: usize,
    filled: usize,
}

impl<T> Ring<T>
where
    T: Copy + Default + AddAssign + SubAssign,
{
    /// A ring of `len` vectors of `width` values, empty.
    pub fn new(len: usize, width: usize) -> Ring<T> {
        assert!(len > 0 && width > 0);
        Ring {
            len,
            width,
            data: vec![T::default(); len * width],
            sum: vec![T::default(); width],
            head: 0,
            filled: 0,
        }
    }

    /// Push one vector (`values.len() == width`), dropping the oldest when full.
    #[inline]
    pub fn push(&mut self, values: &[T]) {
        debug_assert_eq!(values.len(), self.width);
        let slot = &mut self.data[self.head * self.width..(self.head + 1) * self.width];
        let full = self.filled == self.len;
        for ((s, old), &new) in self.sum.iter_mut().zip(slot.iter_mut()).zip(values) {
            if full {
                *s -= *old;
            }
            *s += new;
            *old = new;
        }
        self.head += 1;
        if self.filled < self.len {
            self.filled += 1;
        }
        if self.head == self.len {
            self.head = 0;
            self.recompute();
        }
    }

    fn recompute(&mut self) {
        for s in self.sum.iter_mut() {
            *s = T::default();
        }
        for row in self.data.chunks_exact(self.width).take(self.filled) {
            for (s, &v) in self.sum.iter_mut().zip(row) {
                *s += v;
            }
        }
    }

    /// True once `len` vectors have been pushed.
    #[inline]
    pub fn is_full(&self) -> bool {
        self.filled == self.len
    }

    /// Sum of the vectors in the window.
    #[inline]
    pub fn sum(&self) -> &[T] {
        &self.sum
    }

    /// Number of vectors in the window.
    #[inline]
    pub fn count(&self) -> usize {
        self.filled
    }

    /// Window length.
    #[inline]
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never true: a ring has at least one slot (for clippy's `len` without `is_empty`).
    #[inline]
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Same window length and width as `other`, and an internally consistent content (a
    /// deserialised snapshot may be neither).
    pub fn same_shape(&self, other: &Ring<T>) -> bool {
        self.len == other.len
            && self.width == other.width
            && self.data.len() == self.len * self.width
            && self.sum.len() == self.width
            && self.head < self.len
            && self.filled <= self.len
    }

    /// Forget everything.
    pub fn clear(&mut self) {
        self.data.iter_mut().for_each(|x| *x = T::default());
        self.sum.iter_mut().for_each(|x| *x = T::default());
        self.head = 0;
        self.filled = 0;
    }
}

/// Moving average of variances, `+∞` while the window is not full or holds an infinite entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VarianceRing {
    finite: Ring<f64>,
    infinite: Ring<f64>,
}

impl VarianceRing {
    /// A window of `len` vectors of `width` variances.
    pub fn new(len: usize, width: usize) -> VarianceRing {
        VarianceRing {
            finite: Ring::new(len, width),
            infinite: Ring::new(len, width),
        }
    }

    /// Push one vector of variances (any non-finite value counts as infinite).
    #[inline]
    pub fn push(&mut self, values: &[f64]) {
        let mut f = [0.0; 16];
        let mut i = [0.0; 16];
        let w = values.len();
        debug_assert!(w <= 16);
        for k in 0..w {
            if values[k].is_finite() {
                f[k] = values[k];
            } else {
                i[k] = 1.0;
            }
        }
        self.finite.push(&f[..w]);
        self.infinite.push(&i[..w]);
    }

    /// Mean of entry `k` over the window.
    #[inline]
    pub fn mean(&self, k: usize) -> f64 {
        if !self.finite.is_full() || self.infinite.sum()[k] > 0.5 {
            f64::INFINITY
        } else {
            self.finite.sum()[k] / self.finite.len() as f64
        }
    }

    /// See [`Ring::same_shape`].
    pub fn same_shape(&self, other: &VarianceRing) -> bool {
        self.finite.same_shape(&other.finite) && self.infinite.same_shape(&other.infinite)
    }

    /// Forget everything.
    pub fn clear(&mut self) {
        self.finite.clear();
        self.infinite.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_sum_matches_direct_sum() {
        let mut r = Ring::<f64>::new(7, 2);
        let xs: Vec<f64> = (0..100)
            .map(|k| ((k * 37) % 11) as f64 * 1.5 - 3.0)
            .collect();
        for (n, &x) in xs.iter().enumerate() {
            r.push(&[x, 2.0 * x]);
            let lo = (n + 1).saturating_sub(7);
            let direct: f64 = xs[lo..=n].iter().sum();
            assert!((r.sum()[0] - direct).abs() < 1e-12);
            assert!((r.sum()[1] - 2.0 * direct).abs() < 1e-12);
            assert_eq!(r.is_full(), n >= 6);
        }
    }

    #[test]
    fn infinite_variances_leave_the_window() {
        let mut v = VarianceRing::new(3, 1);
        v.push(&[1.0]);
        v.push(&[2.0]);
        assert!(v.mean(0).is_infinite(), "not full yet");
        v.push(&[f64::INFINITY]);
        assert!(v.mean(0).is_infinite());
        v.push(&[3.0]);
        v.push(&[4.0]);
        assert!(v.mean(0).is_infinite());
        v.push(&[5.0]);
        assert!((v.mean(0) - 4.0).abs() < 1e-15);
    }
}
