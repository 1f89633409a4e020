//! Stationary AR(p) fits and the AR(29) → AR(30) atmosphere model of Sect. "Parameter
//! identification".
//!
//! The paper fits, every 5 s on the last 40 s of pseudo-open-loop phase (Eq. "eq:atm"), an AR(29)
//! model on the first differences `ΔΦ_n = Φ_{ATM,n} − Φ_{ATM,n−1}` with a toolbox whose parameters
//! "ensure stationarity", and converts it to the 30 coefficients `v_i = p_i − p_{i−1}` of `A_V`.
//! DESIGN.md §4 ("AR(30) from AR(29)") asks for a fit that guarantees stationarity, Burg by default
//! and Yule-Walker through Levinson-Durbin as an alternative, with the innovation variance σ_v².
//!
//! Conventions, held throughout this module:
//!
//! - the model is `x_n = Σ_{i=1..p} p_i x_{n−i} + e_n`, `Var e_n = σ²`, fitted on the series with
//!   its mean removed (the drift of the differenced phase is not part of the controller's model);
//! - reflection coefficients are in the partial-autocorrelation sign convention: `k_m` is the last
//!   coefficient of the order-`m` predictor, `k_m = p^{(m)}_m`, so an AR(1) with `p_1 = 0.9` has
//!   `k_1 = 0.9` (the "a-polynomial" convention of some texts, `1 + Σ a_i z^{−i}`, has `−k_m`);
//! - the order-recursion (Levinson step-up) is `p^{(m)}_i = p^{(m−1)}_i − k_m p^{(m−1)}_{m−i}`,
//!   `p^{(m)}_m = k_m`, and the prediction-error power `E_m = E_{m−1} (1 − k_m²)`.
//!
//! Stationarity: the roots of `1 − Σ p_i z^{−i}` lie strictly inside the unit circle if and only if
//! every reflection coefficient has `|k_m| < 1` (Schur-Cohn). Both methods produce `|k_m| ≤ 1` by
//! construction — Burg because `2|Σ f b| ≤ Σ (f² + b²)` (Cauchy-Schwarz), Yule-Walker because the
//! biased autocorrelation makes the Toeplitz matrix positive semi-definite — and the fit clamps
//! `|k_m| ≤ 1 −` [`REFLECTION_MARGIN`] so that floating-point rounding on degenerate data (a pure
//! sinusoid, a step) can never reach the unit circle. [`is_stationary`] checks a coefficient vector
//! by the step-down (reverse Levinson) recursion, without polynomial root finding.
//!
//! Rounding safeguard. Reflection coefficients inside the unit circle are not enough in floating
//! point: when several of them are close to ±1 (an exactly predictable series — a pure sinusoid,
//! a step, a short window fitted to high order), the roots of the step-up polynomial crowd the
//! unit circle within 10⁻¹⁵ and rounding the `p_i` to `f64` can push some outside (checked in
//! exact rational arithmetic: all `k_m = 1 − 10⁻⁴` at order 10 gives `f64` coefficients with a root
//! at radius 1.02). So every fit is verified with [`is_stationary`]; a fit that fails is damped by
//! bandwidth expansion, `p_i → p_i γ^i` (all roots scaled by γ), with the first γ of
//! 1 − 10⁻⁹, 1 − 10⁻⁸, …, 0.99, 0.95, 0.9, 0.5, 0.1 that passes, and as a last resort replaced by
//! white noise (`p = 0`). [`ArFit::bandwidth_expansion`] records γ; σ² is then the mean square of
//! the damped model's one-step prediction error on the data and the reflection coefficients those
//! of the damped model. Fits of noisy data (the simulated processes of the tests, real POL phase)
//! never need it (γ = 1).
//!
//! Cost: Burg is `O(n · p)` per fit (one fused pass over the series per order); Yule-Walker is
//! `O(n · p)` for the autocorrelation plus `O(p²)` for Levinson-Durbin.

use crate::ident::ar::v_from_p;

/// Order of the AR model fitted on the differenced phase (Sect. "Parameter identification": 29
/// `p_i`, giving the 30 `v_i` of `A_V`).
pub const ATMOSPHERE_DIFF_ORDER: usize = 29;

/// Reflection coefficients are clamped to `|k| ≤ 1 − REFLECTION_MARGIN`.
///
/// Only degenerate data (exactly predictable series: pure sinusoids, steps, rounding-level
/// residuals) reach it; real phase has a noise floor that keeps `1 − |k|` many orders of magnitude
/// larger. The clamp excludes `|k| = 1` (a unit root) that rounding of `2 Σ f b / Σ (f² + b²)`
/// could otherwise produce; the rounding safeguard of the module documentation handles what the
/// `f64` coefficients do with reflection coefficients this close to 1.
pub const REFLECTION_MARGIN: f64 = 1e-9;

/// Fitting method (DESIGN.md §4: Burg by default, Yule-Walker offered).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArMethod {
    /// Burg's maximum-entropy method: reflection coefficients minimising the sum of forward and
    /// backward prediction-error powers, order by order. Less biased than Yule-Walker on short
    /// windows and for sharp spectral lines (the vibrations).
    #[default]
    Burg,
    /// Yule-Walker equations on the biased autocorrelation, solved by Levinson-Durbin.
    YuleWalker,
}

/// Why a series cannot be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArFitError {
    /// Fewer samples than the fit needs (`n ≤ order` for [`fit_ar`]).
    #[error("series of {n} samples is too short: at least {min} needed")]
    TooShort {
        /// Samples given.
        n: usize,
        /// Samples needed.
        min: usize,
    },
    /// A NaN or infinite sample.
    #[error("non-finite sample at index {index}")]
    NonFinite {
        /// Index of the first non-finite sample.
        index: usize,
    },
    /// The series (after mean removal) is zero to rounding: there is nothing to model. For
    /// [`fit_atmosphere_model`] this means the phase is constant or a pure linear ramp.
    #[error("series is constant (to rounding): no AR model can be identified")]
    Constant,
}

/// An AR(p) fit `x_n = Σ p_i x_{n−i} + e_n`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ArFit {
    /// `p_1..p_p`.
    pub coefficients: Vec<f64>,
    /// Innovation variance σ² = `E_p = E_0 Π (1 − k_m²)`, `E_0` the (biased) variance of the
    /// mean-removed series.
    pub innovation_variance: f64,
    /// Reflection coefficients `k_1..k_p` (partial autocorrelations), all with `|k| < 1`.
    pub reflection: Vec<f64>,
    /// Mean removed before fitting.
    pub mean: f64,
    /// Method used.
    pub method: ArMethod,
    /// Samples fitted.
    pub n_samples: usize,
    /// Bandwidth-expansion factor γ of the rounding safeguard (module documentation): 1 for an
    /// ordinary fit, `γ < 1` when the coefficients were damped to `p_i γ^i`, 0 when the fit fell
    /// back to white noise.
    pub bandwidth_expansion: f64,
}

/// The atmosphere-and-vibration model of the phase-delay controller (Sect. "Parameter
/// identification", DESIGN.md §4).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AtmosphereModel {
    /// `v_1..v_30`, the first row of `A_V`; `Σ v_i = 1` to rounding.
    pub v: Vec<f64>,
    /// The AR(29) fit of the differenced phase the `v_i` come from (`p_i`, σ², reflections).
    pub diff_fit: ArFit,
    /// σ_v², the innovation variance of `Φ_n = Σ v_i Φ_{n−i} + e_n` (the same innovation as the
    /// differenced model's), in the squared units of the phase.
    pub sigma_v2: f64,
}

/// Fits an AR(`order`) model to `x` (mean removed) with `method`.
///
/// The returned coefficients always pass [`is_stationary`]: Burg and Levinson-Durbin keep
/// `|k| < 1`, and the rounding safeguard of the module documentation covers degenerate data.
/// `order = 0` gives no coefficients and σ² = the (biased) variance of `x`.
///
/// # Errors
/// [`ArFitError::TooShort`] when `x.len() ≤ order`, [`ArFitError::NonFinite`] on NaN or ±∞,
/// [`ArFitError::Constant`] when `x` is constant to rounding.
pub fn fit_ar(x: &[f64], order: usize, method: ArMethod) -> Result<ArFit, ArFitError> {
    let n = x.len();
    if n <= order {
        return Err(ArFitError::TooShort { n, min: order + 1 });
    }
    if let Some(index) = x.iter().position(|v| !v.is_finite()) {
        return Err(ArFitError::NonFinite { index });
    }
    let (lo, hi) = x
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let scale = lo.abs().max(hi.abs());
    // A spread at the rounding level of the data's magnitude carries no information.
    if hi - lo <= 64.0 * f64::EPSILON * scale {
        return Err(ArFitError::Constant);
    }
    // Two-pass mean: the correction removes the rounding of the first sum, so that a large
    // offset does not leave a constant residual (which Burg would model as a unit root).
    let mean0 = x.iter().sum::<f64>() / n as f64;
    let mean = mean0 + x.iter().map(|v| v - mean0).sum::<f64>() / n as f64;
    let centred: Vec<f64> = x.iter().map(|v| v - mean).collect();
    let e0 = centred.iter().map(|v| v * v).sum::<f64>() / n as f64;
    let reflection = match method {
        ArMethod::Burg => burg_reflections(&centred, order),
        ArMethod::YuleWalker => {
            let r = autocorrelation_biased(&centred, order);
            levinson_reflections(&r)
        }
    };
    let mut coefficients = step_up(&reflection);
    let mut innovation_variance = reflection.iter().fold(e0, |e, k| e * (1.0 - k * k));
    let mut reflection = reflection;
    let mut bandwidth_expansion = 1.0;
    if !is_stationary(&coefficients) {
        // Degenerate data only (module documentation, "Rounding safeguard").
        let raw = coefficients.clone();
        let mut accepted = false;
        for gamma in EXPANSION_STEPS {
            let damped: Vec<f64> = raw
                .iter()
                .zip(1..)
                .map(|(&c, i)| c * gamma.powi(i))
                .collect();
            if let Some(k) = reflection_from_coefficients(&damped) {
                coefficients = damped;
                reflection = k;
                bandwidth_expansion = gamma;
                accepted = true;
                break;
            }
        }
        if !accepted {
            coefficients = vec![0.0; order];
            reflection = vec![0.0; order];
            bandwidth_expansion = 0.0;
        }
        innovation_variance = prediction_error_power(&centred, &coefficients);
    }
    Ok(ArFit {
        coefficients,
        innovation_variance,
        reflection,
        mean,
        method,
        n_samples: n,
        bandwidth_expansion,
    })
}

/// Bandwidth-expansion factors tried, in order, by the rounding safeguard of [`fit_ar`].
const EXPANSION_STEPS: [f64; 12] = [
    1.0 - 1e-9,
    1.0 - 1e-8,
    1.0 - 1e-7,
    1.0 - 1e-6,
    1.0 - 1e-5,
    1.0 - 1e-4,
    1.0 - 1e-3,
    0.99,
    0.95,
    0.9,
    0.5,
    0.1,
];

/// Mean square of the one-step forward prediction error `x_n − Σ p_i x_{n−i}` over
/// `n = p..N−1`.
fn prediction_error_power(x: &[f64], p: &[f64]) -> f64 {
    let order = p.len();
    let n = x.len();
    let mut s = 0.0;
    for t in order..n {
        let pred: f64 = (0..order).map(|i| p[i] * x[t - 1 - i]).sum();
        let e = x[t] - pred;
        s += e * e;
    }
    s / (n - order) as f64
}

/// Fits the AR(30) atmosphere model of Sect. "Parameter identification" on an unwrapped
/// pseudo-open-loop phase series: differences it, fits AR(29) on `ΔΦ` with `method` and converts
/// with [`v_from_p`] to `v_1..v_30` (`Σ v = 1`), keeping σ_v².
///
/// # Errors
/// [`ArFitError::TooShort`] for fewer than 31 samples (30 differences), [`ArFitError::NonFinite`]
/// (index into `phase`), [`ArFitError::Constant`] for a constant phase or a pure linear ramp.
pub fn fit_atmosphere_model(
    phase: &[f64],
    method: ArMethod,
) -> Result<AtmosphereModel, ArFitError> {
    let min = ATMOSPHERE_DIFF_ORDER + 2;
    if phase.len() < min {
        return Err(ArFitError::TooShort {
            n: phase.len(),
            min,
        });
    }
    if let Some(index) = phase.iter().position(|v| !v.is_finite()) {
        return Err(ArFitError::NonFinite { index });
    }
    let diff: Vec<f64> = phase.windows(2).map(|w| w[1] - w[0]).collect();
    let diff_fit = fit_ar(&diff, ATMOSPHERE_DIFF_ORDER, method)?;
    let v = v_from_p(&diff_fit.coefficients);
    let sigma_v2 = diff_fit.innovation_variance;
    Ok(AtmosphereModel {
        v,
        diff_fit,
        sigma_v2,
    })
}

/// Whether `x_n = Σ p_i x_{n−i} + e_n` is stationary: all roots of `1 − Σ p_i z^{−i}` strictly
/// inside the unit circle.
///
/// Runs the step-down (reverse Levinson) recursion `k_m = p^{(m)}_m`,
/// `p^{(m−1)}_i = (p^{(m)}_i + k_m p^{(m)}_{m−i}) / (1 − k_m²)` and requires `|k_m| < 1` at every
/// order (Schur-Cohn). An empty vector (white noise) is stationary; non-finite coefficients are not.
pub fn is_stationary(p: &[f64]) -> bool {
    reflection_from_coefficients(p).is_some()
}

/// The reflection coefficients of a stationary coefficient vector by the step-down recursion, or
/// `None` when some `|k_m| ≥ 1` (not stationary) or a value is not finite.
pub fn reflection_from_coefficients(p: &[f64]) -> Option<Vec<f64>> {
    let mut a = p.to_vec();
    let mut k = vec![0.0; p.len()];
    for m in (1..=p.len()).rev() {
        let km = a[m - 1];
        if !km.is_finite() || km.abs() >= 1.0 {
            return None;
        }
        k[m - 1] = km;
        let d = 1.0 - km * km;
        let prev: Vec<f64> = (0..m - 1).map(|i| (a[i] + km * a[m - 2 - i]) / d).collect();
        a.truncate(m - 1);
        a.copy_from_slice(&prev);
    }
    Some(k)
}

/// Levinson step-up: coefficients `p_1..p_p` from reflection coefficients `k_1..k_p`.
pub fn step_up(k: &[f64]) -> Vec<f64> {
    let mut p: Vec<f64> = Vec::with_capacity(k.len());
    let mut tmp = Vec::with_capacity(k.len());
    for (m, &km) in k.iter().enumerate() {
        // p has order m; build order m + 1.
        tmp.clear();
        tmp.extend((0..m).map(|i| p[i] - km * p[m - 1 - i]));
        tmp.push(km);
        std::mem::swap(&mut p, &mut tmp);
    }
    p
}

fn clamp_reflection(k: f64) -> f64 {
    let kmax = 1.0 - REFLECTION_MARGIN;
    if k.is_finite() {
        k.clamp(-kmax, kmax)
    } else {
        0.0
    }
}

/// Burg's recursion on a mean-removed series `x`.
///
/// Stage `m` (1-based) uses the forward errors `f_{m−1}(n)` and backward errors `b_{m−1}(n−1)` for
/// `n = m..N−1`: `k_m = 2 Σ f b / Σ (f² + b²)`, then `f_m(n) = f_{m−1}(n) − k_m b_{m−1}(n−1)`,
/// `b_m(n) = b_{m−1}(n−1) − k_m f_{m−1}(n)`. The update of stage `m` runs in place and accumulates
/// the sums of stage `m + 1` in the same pass (two interleaved accumulators per sum), so each order
/// costs one pass over the series. When the errors vanish (an exactly predictable series) the
/// remaining reflection coefficients are 0.
fn burg_reflections(x: &[f64], order: usize) -> Vec<f64> {
    let n = x.len();
    let mut f = x.to_vec();
    let mut b = x.to_vec();
    let mut k = Vec::with_capacity(order);
    if order == 0 {
        return k;
    }
    // Sums for stage 1: pairs (f_0(i), b_0(i−1)) for i = 1..N−1.
    let mut num = crate::ident::ar::dot(&f[1..], &b[..n - 1]);
    let mut den =
        crate::ident::ar::dot(&f[1..], &f[1..]) + crate::ident::ar::dot(&b[..n - 1], &b[..n - 1]);
    for m in 1..=order {
        let km = if den > 0.0 && den.is_finite() {
            clamp_reflection(2.0 * num / den)
        } else {
            0.0
        };
        k.push(km);
        if m == order {
            break;
        }
        // In place for i = m..N−1 (forward): `b_old` is the old b(i−1), `b_new` the new b(i−1);
        // stage m + 1's sums run over i = m+1..N−1.
        let fo = f[m];
        let mut b_old = b[m];
        let mut b_new = b[m - 1] - km * fo;
        f[m] = fo - km * b[m - 1];
        b[m] = b_new;
        let (mut n0, mut n1, mut d0, mut d1) = (0.0, 0.0, 0.0, 0.0);
        let mut i = m + 1;
        while i + 1 < n {
            let (fa, ba) = (f[i], b[i]);
            let fna = fa - km * b_old;
            let bna = b_old - km * fa;
            n0 += fna * b_new;
            d0 += fna * fna + b_new * b_new;
            let (fb, bb) = (f[i + 1], b[i + 1]);
            let fnb = fb - km * ba;
            let bnb = ba - km * fb;
            n1 += fnb * bna;
            d1 += fnb * fnb + bna * bna;
            f[i] = fna;
            b[i] = bna;
            f[i + 1] = fnb;
            b[i + 1] = bnb;
            b_old = bb;
            b_new = bnb;
            i += 2;
        }
        if i < n {
            let (fa, ba) = (f[i], b[i]);
            let fna = fa - km * b_old;
            let bna = b_old - km * fa;
            n0 += fna * b_new;
            d0 += fna * fna + b_new * b_new;
            f[i] = fna;
            b[i] = bna;
            let _ = ba;
        }
        num = n0 + n1;
        den = d0 + d1;
    }
    k
}

/// Biased autocorrelation `r_j = (1/N) Σ_{n=j}^{N−1} x_n x_{n−j}`, `j = 0..=order`.
///
/// The `1/N` normalisation (not `1/(N − j)`) makes the Toeplitz matrix positive semi-definite,
/// hence `|k_m| ≤ 1` in Levinson-Durbin.
fn autocorrelation_biased(x: &[f64], order: usize) -> Vec<f64> {
    let n = x.len();
    (0..=order)
        .map(|j| crate::ident::ar::dot(&x[j..], &x[..n - j]) / n as f64)
        .collect()
}

/// Levinson-Durbin on autocorrelations `r_0..r_p`: the reflection coefficients
/// `k_m = (r_m − Σ_{i<m} p^{(m−1)}_i r_{m−i}) / E_{m−1}`.
fn levinson_reflections(r: &[f64]) -> Vec<f64> {
    let order = r.len() - 1;
    let mut k = Vec::with_capacity(order);
    let mut p: Vec<f64> = Vec::with_capacity(order);
    let mut e = r[0];
    for m in 1..=order {
        let acc = r[m] - (0..m - 1).map(|i| p[i] * r[m - 1 - i]).sum::<f64>();
        let km = if e > 0.0 && e.is_finite() {
            clamp_reflection(acc / e)
        } else {
            0.0
        };
        let next: Vec<f64> = (0..m - 1).map(|i| p[i] - km * p[m - 2 - i]).collect();
        p.clear();
        p.extend(next);
        p.push(km);
        e *= 1.0 - km * km;
        k.push(km);
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_up_and_down_are_inverse() {
        let k = [0.5, -0.3, 0.8, 0.1, -0.95];
        let p = step_up(&k);
        let back = reflection_from_coefficients(&p).unwrap();
        for (a, b) in k.iter().zip(&back) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn unit_circle_and_beyond_are_not_stationary() {
        assert!(is_stationary(&[]));
        assert!(is_stationary(&[0.9]));
        assert!(!is_stationary(&[1.0]));
        assert!(!is_stationary(&[-1.2]));
        // (1 − z⁻¹)²: double root at 1.
        assert!(!is_stationary(&[2.0, -1.0]));
        // Roots 0.5 and 2: one outside.
        assert!(!is_stationary(&[2.5, -1.0]));
        // Roots 0.5 and 0.4.
        assert!(is_stationary(&[0.9, -0.2]));
        assert!(!is_stationary(&[0.5, f64::NAN]));
    }
}
