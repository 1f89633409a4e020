//! AR(30) atmosphere-and-vibration model of the phase-delay controller.
//!
//! Implements the companion form of Sect. "sec:eqState" (Eq. "eq:state"): `A_V` has the AR
//! coefficients `v_1..v_n` as its first row and ones on the sub-diagonal, `B_V = C_V = e_1`, so the
//! state is the last `n` phase values, newest first. It also implements the conversion of
//! Sect. "Parameter identification" from the AR(29) fitted on first differences, `p_i`, to the 30
//! coefficients `v_i = p_i − p_{i−1}` (DESIGN.md "AR(30) from AR(29)"), and the `n_DIT`-step
//! prediction `C_V A_V^{n_DIT} x̂` of Eq. "eq:ucompd".

use faer::Mat;

/// Steps that [`predict_first`] handles on the stack.
const STACK_STEPS: usize = 64;

/// The random-walk model of order `order`: `v = (1, 0, …, 0)`.
///
/// This is the default phase-delay model before any fit (DESIGN.md §10, "Default PD model"); its
/// first row sums to 1, as every model from [`v_from_p`] does. `order = 0` gives an empty vector.
pub fn random_walk(order: usize) -> Vec<f64> {
    let mut v = vec![0.0; order];
    if let Some(first) = v.first_mut() {
        *first = 1.0;
    }
    v
}

/// The companion matrix `A_V` of Sect. "sec:eqState": first row `v`, ones on the sub-diagonal.
pub fn companion(v: &[f64]) -> Mat<f64> {
    let n = v.len();
    Mat::from_fn(n, n, |i, j| {
        if i == 0 {
            v[j]
        } else if j + 1 == i {
            1.0
        } else {
            0.0
        }
    })
}

/// Converts the AR coefficients `p_1..p_m` of the differenced phase into the `m + 1` coefficients
/// `v_1..v_{m+1}` of the phase itself.
///
/// `ΔΦ_n = Σ_{i=1..m} p_i ΔΦ_{n−i}` expands to `Φ_n = Σ_{i=1..m+1} v_i Φ_{n−i}` with
/// `v_i = p_i − p_{i−1}`, where `p_0 = −1` (the `Φ_{n−1}` carried over by the difference) and
/// `p_{m+1} = 0`. The sum telescopes, `Σ v_i = p_{m+1} − p_0 = 1` exactly up to rounding: the
/// "normalised first row" that makes `A_V` keep an eigenvalue at 1, so the controller integrates
/// (Sect. "sec:kalCommand"). The 29 `p_i` of the paper give the 30 `v_i` of `A_V`.
pub fn v_from_p(p: &[f64]) -> Vec<f64> {
    let m = p.len();
    (1..=m + 1)
        .map(|i| {
            let p_i = if i <= m { p[i - 1] } else { 0.0 };
            let p_prev = if i == 1 { -1.0 } else { p[i - 2] };
            p_i - p_prev
        })
        .collect()
}

/// The first component of `A_V^steps x` for `A_V = companion(v)`, without building the matrix.
///
/// `x[0]` is the newest value, as in the state of Sect. "sec:eqState". Iterating the AR recursion
/// costs `O(n · steps)` instead of the `O(n² · steps)` of a matrix power, and for `steps ≤ 64` it
/// does not allocate. (The real-time core takes the n_DIT-step prediction of Eq. "eq:ucompd" as
/// one dot product with `e₁ᵀ A_V^{n_DIT}`, `rt::pd::horizon_row`, tested against this.)
/// `steps = 0` returns `x[0]`.
///
/// # Panics
/// If `x.len() != v.len()`.
pub fn predict_first(v: &[f64], x: &[f64], steps: usize) -> f64 {
    assert_eq!(v.len(), x.len(), "state and AR model have different orders");
    if steps == 0 {
        return x.first().copied().unwrap_or(0.0);
    }
    if steps <= 8 {
        // The core's horizon (n_DIT = 2 or 3): a small buffer is cheaper to clear.
        let mut buf = [0.0; 8];
        predict_into(v, x, &mut buf[..steps])
    } else if steps <= STACK_STEPS {
        let mut buf = [0.0; STACK_STEPS];
        predict_into(v, x, &mut buf[..steps])
    } else {
        let mut buf = vec![0.0; steps];
        predict_into(v, x, &mut buf)
    }
}

/// Fills `y[j−1]` with the `j`-step prediction, `j = 1..=y.len()`, and returns the last one.
///
/// Only the predictions need storing: the value `i` steps before prediction `j` is an earlier
/// prediction when `i < j` and the state entry `x[i − j]` otherwise.
fn predict_into(v: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
    for j in 1..=y.len() {
        // Prediction j uses the j − 1 earlier predictions (newest first) through v_1..v_{j−1},
        // then the state through v_j..v_n: two straight dot products, no branch per tap.
        let (v_pred, v_state) = v.split_at((j - 1).min(v.len()));
        let from_pred: f64 = v_pred
            .iter()
            .zip(y[..j - 1].iter().rev())
            .map(|(a, b)| a * b)
            .sum();
        y[j - 1] = from_pred + dot(v_state, x);
    }
    y.last().copied().unwrap_or(0.0)
}

/// Dot product over the common length with four independent accumulators: the real-time core
/// computes several 30-term products per baseline and DIT, and a single accumulator makes each
/// one a chain of dependent additions.
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let mut ca = a.chunks_exact(4);
    let mut cb = b.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn random_walk_is_unit_first_row() {
        assert_eq!(random_walk(4), vec![1.0, 0.0, 0.0, 0.0]);
        assert_eq!(random_walk(30).iter().sum::<f64>(), 1.0);
        assert!(random_walk(0).is_empty());
    }

    #[test]
    fn v_from_p_sums_to_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for trial in 0..200 {
            let m = if trial == 0 {
                29
            } else {
                rng.random_range(0..40)
            };
            let p: Vec<f64> = (0..m).map(|_| rng.random_range(-2.0..2.0)).collect();
            let v = v_from_p(&p);
            assert_eq!(v.len(), m + 1);
            let s: f64 = v.iter().sum();
            assert!((s - 1.0).abs() < 1e-13, "m = {m}: Σv = {s}");
            if m > 0 {
                assert_eq!(v[0], p[0] + 1.0);
                assert_eq!(v[m], -p[m - 1]);
            }
        }
        // No differenced dynamics: the phase is a random walk.
        assert_eq!(v_from_p(&[0.0; 29]), random_walk(30));
    }

    #[test]
    fn v_from_p_reproduces_the_differenced_recursion() {
        // Φ generated with v must have first differences that follow p exactly.
        let p = [0.5, -0.2, 0.1];
        let v = v_from_p(&p);
        let mut phi = vec![0.3, -0.1, 0.7, 0.2, 0.9];
        for _ in 0..20 {
            let n = phi.len();
            let next: f64 = (0..v.len()).map(|i| v[i] * phi[n - 1 - i]).sum();
            phi.push(next);
        }
        let d: Vec<f64> = phi.windows(2).map(|w| w[1] - w[0]).collect();
        for n in 5..d.len() {
            let pred: f64 = (0..p.len()).map(|i| p[i] * d[n - 1 - i]).sum();
            assert!((d[n] - pred).abs() < 1e-12);
        }
    }

    #[test]
    fn companion_structure() {
        let v: Vec<f64> = (1..=30).map(|i| i as f64 * 0.01).collect();
        let a = companion(&v);
        assert_eq!((a.nrows(), a.ncols()), (30, 30));
        for i in 0..30 {
            for j in 0..30 {
                let expect = if i == 0 {
                    v[j]
                } else if j + 1 == i {
                    1.0
                } else {
                    0.0
                };
                assert_eq!(a[(i, j)], expect, "({i}, {j})");
            }
        }
        assert_eq!(companion(&[]).nrows(), 0);
    }

    #[test]
    fn predict_first_matches_matrix_power() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for &(n, steps) in &[
            (30, 0),
            (30, 1),
            (30, 2),
            (30, 3),
            (30, 40),
            (5, 64),
            (7, 65),
            (30, 100),
        ] {
            let p: Vec<f64> = (0..n - 1).map(|_| rng.random_range(-0.1..0.1)).collect();
            let v = v_from_p(&p);
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let a = companion(&v);
            let mut y = Mat::<f64>::from_fn(n, 1, |i, _| x[i]);
            for _ in 0..steps {
                y = &a * &y;
            }
            let got = predict_first(&v, &x, steps);
            let scale = y.norm_max().max(1.0);
            assert!(
                (got - y[(0, 0)]).abs() <= 1e-12 * scale,
                "n={n} steps={steps}: {got} vs {}",
                y[(0, 0)]
            );
        }
        // Random walk: the prediction is the newest value whatever the horizon.
        assert_eq!(predict_first(&random_walk(30), &[0.25; 30], 3), 0.25);
    }
}
