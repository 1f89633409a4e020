//! AR fits of Sect. "Parameter identification" (DESIGN.md §4 "AR(30) from AR(29)") and the Welch
//! PSD of DESIGN.md §5: recovery of simulated AR processes, a hand-computed Burg case, Σ v = 1,
//! stationarity on adversarial windows, errors; Welch against an independent naive-DFT periodogram,
//! white-noise level, power law, reverse cumulative RMS, and scipy (when `GRAVITY_FT_PYTHON` is set).

use gravity_ft::analysis::psd::{welch, Integration, Psd, PsdError, Welch};
use gravity_ft::ident::ar_fit::{
    fit_ar, fit_atmosphere_model, is_stationary, step_up, ArFitError, ArMethod,
    ATMOSPHERE_DIFF_ORDER,
};
use nalgebra::DMatrix;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::path::Path;

const METHODS: [ArMethod; 2] = [ArMethod::Burg, ArMethod::YuleWalker];

/// `x_n = Σ p_i x_{n−i} + e_n`, `e ~ N(0, σ²)`, after a burn-in of 5000 samples.
fn simulate_ar(p: &[f64], sigma: f64, n: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0, sigma).unwrap();
    let burn = 5000;
    let mut x = vec![0.0; n + burn];
    for t in 0..n + burn {
        let mut v = normal.sample(&mut rng);
        for (i, &pi) in p.iter().enumerate() {
            if t > i {
                v += pi * x[t - 1 - i];
            }
        }
        x[t] = v;
    }
    x.split_off(burn)
}

/// Autocovariances `r_0..r_{p−1}` of the AR model with reflection coefficients `k` and innovation
/// variance σ², by the Levinson recursion run forwards:
/// `r_0 = σ² / Π(1 − k²)`, `r_m = k_m E_{m−1} + Σ_{i<m} p^{(m−1)}_i r_{m−i}`.
fn autocovariance(k: &[f64], sigma2: f64, lags: usize) -> Vec<f64> {
    let r0 = sigma2 / k.iter().map(|k| 1.0 - k * k).product::<f64>();
    let mut r = vec![r0];
    let mut e = r0;
    for m in 1..lags {
        let prev = step_up(&k[..m - 1]);
        let rm = k[m - 1] * e + (0..m - 1).map(|i| prev[i] * r[m - 1 - i]).sum::<f64>();
        r.push(rm);
        e *= 1.0 - k[m - 1] * k[m - 1];
    }
    r
}

/// Asymptotic standard deviations of the estimated coefficients, `sqrt(diag(σ² Γ_p⁻¹) / N)`: the
/// large-sample covariance of both Yule-Walker and Burg (Brockwell & Davis, Thm 8.1.1).
fn asymptotic_sd(k: &[f64], sigma2: f64, n: usize) -> Vec<f64> {
    let p = k.len();
    let r = autocovariance(k, sigma2, p);
    let gamma = DMatrix::from_fn(p, p, |i, j| r[i.abs_diff(j)]);
    let inv = gamma.try_inverse().unwrap();
    (0..p)
        .map(|i| (sigma2 * inv[(i, i)] / n as f64).sqrt())
        .collect()
}

fn check_recovery(name: &str, k_true: &[f64], n: usize, seed: u64) {
    let p_true = step_up(k_true);
    assert!(is_stationary(&p_true));
    let sigma = 0.3;
    let x = simulate_ar(&p_true, sigma, n, seed);
    let sd = asymptotic_sd(k_true, sigma * sigma, n);
    for method in METHODS {
        let fit = fit_ar(&x, p_true.len(), method).unwrap();
        let z_max = fit
            .coefficients
            .iter()
            .zip(&p_true)
            .zip(&sd)
            .map(|((a, b), s)| (a - b).abs() / s)
            .fold(0.0f64, f64::max);
        // σ̂² has asymptotic relative standard deviation sqrt(2/N) for Gaussian innovations.
        let z_s2 =
            (fit.innovation_variance / (sigma * sigma) - 1.0).abs() / (2.0 / n as f64).sqrt();
        eprintln!(
            "{name} {method:?}: N = {n}, max |p̂ − p| / sd = {z_max:.2}, σ̂² z = {z_s2:.2}, sd range {:.1e}..{:.1e}",
            sd.iter().cloned().fold(f64::INFINITY, f64::min),
            sd.iter().cloned().fold(0.0, f64::max)
        );
        // 5 asymptotic standard deviations: with ≤ 30 coefficients a false alarm has
        // probability < 2·10⁻⁵ (and the seed is fixed).
        assert!(z_max < 5.0, "{name} {method:?}: max z = {z_max}");
        assert!(z_s2 < 5.0, "{name} {method:?}: σ² z = {z_s2}");
        assert!(is_stationary(&fit.coefficients));
        assert_eq!(
            fit.bandwidth_expansion, 1.0,
            "no safeguard on a noisy process"
        );
    }
}

#[test]
fn recovers_stationary_ar4() {
    // Poles 0.9 e^{±0.6i} and 0.7 e^{±2.0i}: (1 − 2r cosθ z⁻¹ + r² z⁻²) products.
    let quad = |r: f64, th: f64| [1.0, -2.0 * r * th.cos(), r * r];
    let (a, b) = (quad(0.9, 0.6), quad(0.7, 2.0));
    let poly: Vec<f64> = (0..5)
        .map(|j| {
            (0..3)
                .filter(|&i| j >= i && j - i < 3)
                .map(|i| a[i] * b[j - i])
                .sum()
        })
        .collect();
    let p: Vec<f64> = poly[1..].iter().map(|c| -c).collect();
    let k = gravity_ft::ident::ar_fit::reflection_from_coefficients(&p).unwrap();
    check_recovery("AR(4)", &k, 100_000, 1);
}

#[test]
fn recovers_ar29_from_reflection_coefficients() {
    let k: Vec<f64> = (1..=29)
        .map(|m| 0.6 * 0.93f64.powi(m) * (0.9 * m as f64 + 0.3).cos())
        .collect();
    check_recovery("AR(29)", &k, 200_000, 2);
}

#[test]
fn burg_textbook_case_by_hand() {
    // x = (1, 2, −1, −2), mean 0, so no centring happens. E_0 = (1 + 4 + 1 + 4)/4 = 5/2.
    // Stage 1: pairs (f_0(n), b_0(n−1)) = (x_n, x_{n−1}), n = 1..3:
    //   Σ f b = 2·1 + (−1)·2 + (−2)·(−1) = 2;  Σ f² = 4 + 1 + 4 = 9;  Σ b² = 1 + 4 + 1 = 6;
    //   k_1 = 2·2 / 15 = 4/15,  E_1 = 5/2 · (1 − 16/225) = 209/90.
    // Stage 2: f_1(n) = x_n − k_1 x_{n−1}: f_1(2) = −1 − 8/15 = −23/15, f_1(3) = −2 + 4/15 = −26/15;
    //   b_1(n) = x_{n−1} − k_1 x_n: b_1(1) = 1 − 8/15 = 7/15, b_1(2) = 2 + 4/15 = 34/15;
    //   Σ f_1(n) b_1(n−1) = (−23·7 − 26·34)/225 = −1045/225;
    //   Σ f² + b² = (529 + 676 + 49 + 1156)/225 = 2410/225;
    //   k_2 = −2090/2410 = −209/241,  p_1 = k_1 (1 − k_2) = (4/15)(450/241) = 120/241,
    //   p_2 = k_2 = −209/241,  E_2 = 209/90 · (1 − 209²/241²) = 209/90 · 14400/58081 = 33440/58081.
    let x = [1.0, 2.0, -1.0, -2.0];
    let close = |a: f64, b: f64| (a - b).abs() < 1e-14;
    let ar1 = fit_ar(&x, 1, ArMethod::Burg).unwrap();
    assert!(close(ar1.coefficients[0], 4.0 / 15.0), "{:?}", ar1);
    assert!(close(ar1.innovation_variance, 209.0 / 90.0), "{:?}", ar1);
    let ar2 = fit_ar(&x, 2, ArMethod::Burg).unwrap();
    assert!(close(ar2.reflection[0], 4.0 / 15.0));
    assert!(close(ar2.reflection[1], -209.0 / 241.0));
    assert!(close(ar2.coefficients[0], 120.0 / 241.0), "{:?}", ar2);
    assert!(close(ar2.coefficients[1], -209.0 / 241.0));
    assert!(close(ar2.innovation_variance, 33440.0 / 58081.0));
    // Yule-Walker on the same data: r_0 = 5/2, r_1 = 2/4 = 1/2, r_2 = (−1·1 + −2·2)/4 = −5/4;
    //   k_1 = r_1/r_0 = 1/5, E_1 = 5/2 · 24/25 = 12/5, k_2 = (r_2 − k_1 r_1)/E_1 = (−5/4 − 1/10)/(12/5)
    //   = −27/48 = −9/16.
    let yw = fit_ar(&x, 2, ArMethod::YuleWalker).unwrap();
    assert!(close(yw.reflection[0], 0.2));
    assert!(close(yw.reflection[1], -9.0 / 16.0));
    assert!(close(yw.coefficients[0], 0.2 * (1.0 + 9.0 / 16.0)));
}

#[test]
fn atmosphere_model_sums_to_one_and_recovers_differences() {
    // Phase = cumulative sum of an AR(4) process (the differenced model is then exactly AR(4)).
    let p4 = [0.5, -0.3, 0.2, -0.1];
    let d = simulate_ar(&p4, 0.05, 36_360, 3);
    let mut phase = vec![1.0];
    for v in &d {
        phase.push(phase.last().unwrap() + v);
    }
    for method in METHODS {
        let m = fit_atmosphere_model(&phase, method).unwrap();
        assert_eq!(m.v.len(), 30);
        assert_eq!(m.diff_fit.coefficients.len(), ATMOSPHERE_DIFF_ORDER);
        let s: f64 = m.v.iter().sum();
        eprintln!(
            "atmosphere {method:?}: Σv − 1 = {:.1e}, σ_v² = {:.5e} (true 2.5e-3)",
            s - 1.0,
            m.sigma_v2
        );
        assert!((s - 1.0).abs() < 1e-12, "Σv = {s}");
        assert!(is_stationary(&m.diff_fit.coefficients));
        assert_eq!(m.sigma_v2, m.diff_fit.innovation_variance);
        // 29 coefficients from 36 360 samples: asymptotic sd ≤ 1/√N ≈ 0.0052 each; 5 sd.
        for (i, &pi) in m.diff_fit.coefficients.iter().enumerate() {
            let truth = p4.get(i).copied().unwrap_or(0.0);
            assert!(
                (pi - truth).abs() < 5.0 / (36_360f64).sqrt(),
                "p_{} = {pi}",
                i + 1
            );
        }
        assert!((m.sigma_v2 / 0.0025 - 1.0).abs() < 5.0 * (2.0 / 36_360f64).sqrt());
    }
}

#[test]
fn errors_for_short_constant_and_non_finite_input() {
    for method in METHODS {
        assert_eq!(
            fit_ar(&[1.0, 2.0, 3.0], 3, method),
            Err(ArFitError::TooShort { n: 3, min: 4 })
        );
        assert_eq!(
            fit_ar(&[], 0, method),
            Err(ArFitError::TooShort { n: 0, min: 1 })
        );
        assert_eq!(fit_ar(&[2.5; 100], 4, method), Err(ArFitError::Constant));
        let mut x: Vec<f64> = (0..100).map(|i| (i as f64).sin()).collect();
        x[5] = f64::NAN;
        assert_eq!(
            fit_ar(&x, 4, method),
            Err(ArFitError::NonFinite { index: 5 })
        );
        x[5] = 0.0;
        x[7] = f64::INFINITY;
        assert_eq!(
            fit_ar(&x, 4, method),
            Err(ArFitError::NonFinite { index: 7 })
        );
        assert_eq!(
            fit_atmosphere_model(&[0.0; 30], method),
            Err(ArFitError::TooShort { n: 30, min: 31 })
        );
        // A linear ramp has constant differences.
        let ramp: Vec<f64> = (0..500).map(|i| 0.25 * i as f64).collect();
        assert_eq!(
            fit_atmosphere_model(&ramp, method),
            Err(ArFitError::Constant)
        );
        let mut ph: Vec<f64> = (0..100).map(|i| (0.1 * i as f64).cos()).collect();
        ph[42] = f64::NAN;
        assert_eq!(
            fit_atmosphere_model(&ph, method),
            Err(ArFitError::NonFinite { index: 42 })
        );
    }
    // Order 0: white noise, σ² = biased variance.
    let w = fit_ar(&[1.0, -1.0, 1.0, -1.0], 0, ArMethod::Burg).unwrap();
    assert!(w.coefficients.is_empty());
    assert!((w.innovation_variance - 1.0).abs() < 1e-15);
}

/// Fits every order with both methods and checks the model is stationary (or the data constant).
fn assert_always_stationary(x: &[f64], order: usize, constant_allowed: bool) {
    for method in METHODS {
        match fit_ar(x, order, method) {
            Ok(f) => {
                assert!(
                    f.coefficients.iter().all(|c| c.is_finite()),
                    "{method:?}: {f:?}"
                );
                assert!(f.reflection.iter().all(|k| k.abs() < 1.0));
                assert!(
                    is_stationary(&f.coefficients),
                    "{method:?} not stationary: {f:?}"
                );
                assert!(f.innovation_variance.is_finite() && f.innovation_variance >= 0.0);
            }
            Err(ArFitError::Constant) if constant_allowed => {}
            Err(e) => panic!("{method:?}: unexpected {e}"),
        }
        if x.len() > ATMOSPHERE_DIFF_ORDER + 1 {
            match fit_atmosphere_model(x, method) {
                Ok(m) => {
                    assert!(is_stationary(&m.diff_fit.coefficients));
                    assert!(
                        (m.v.iter().sum::<f64>() - 1.0).abs()
                            < 1e-9 * m.v.iter().map(|v| v.abs()).sum::<f64>().max(1.0)
                    );
                }
                Err(ArFitError::Constant) => {}
                Err(e) => panic!("{method:?} atmosphere: unexpected {e}"),
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn random_short_windows_are_stationary(
        order in 1usize..=30,
        extra in 1usize..60,
        seed in any::<u64>(),
        scale in prop_oneof![Just(1e-6), Just(1.0), Just(1e6)],
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let u = rand_distr::Uniform::new(-1.0, 1.0).unwrap();
        let x: Vec<f64> = (0..order + extra).map(|_| scale * u.sample(&mut rng)).collect();
        assert_always_stationary(&x, order, false);
    }

    #[test]
    fn steps_are_stationary(
        order in 1usize..=30,
        len in 31usize..300,
        at in 0.0f64..1.0,
        lo in -10.0f64..10.0,
        hi in -10.0f64..10.0,
    ) {
        let k = ((len as f64 * at) as usize).max(1);
        let x: Vec<f64> = (0..len).map(|i| if i < k { lo } else { hi }).collect();
        assert_always_stationary(&x, order, true);
    }

    #[test]
    fn sinusoids_are_stationary(
        order in 1usize..=30,
        len in 31usize..2000,
        freq in 0.0001f64..0.5,
        amp in 1e-3f64..1e3,
        phase in 0.0f64..6.3,
    ) {
        let x: Vec<f64> = (0..len).map(|i| amp * (2.0 * std::f64::consts::PI * freq * i as f64 + phase).sin()).collect();
        assert_always_stationary(&x, order, true);
    }

    #[test]
    fn near_constant_data_is_stationary_or_constant(
        order in 1usize..=30,
        len in 31usize..300,
        level in -1e6f64..1e6,
        rel in prop_oneof![Just(0.0), Just(1e-16), Just(1e-14), Just(1e-10), Just(1e-6)],
        seed in any::<u64>(),
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let u = rand_distr::Uniform::new(-1.0, 1.0).unwrap();
        let x: Vec<f64> = (0..len).map(|_| level + rel * level.abs().max(1.0) * u.sample(&mut rng)).collect();
        assert_always_stationary(&x, order, true);
    }
}

#[test]
fn shrunk_adversarial_cases() {
    // Cases proptest once shrank to (before the two-pass mean and the rounding safeguard):
    // a large constant offset whose rounded mean left a constant residual (all k → 1), and a short
    // sinusoid fitted to AR(29) on its differences.
    assert_eq!(
        fit_ar(&[-914479.4463722887; 244], 3, ArMethod::Burg),
        Err(ArFitError::Constant)
    );
    for freq in [0.1186272782709477, 0.4786241376207535] {
        let x: Vec<f64> = (0..31)
            .map(|i| 1e-3 * (2.0 * std::f64::consts::PI * freq * i as f64).sin())
            .collect();
        assert_always_stationary(&x, 1, true);
    }
    // A long pure sinusoid at AR(29): exactly predictable, the safeguard damps the model.
    let x: Vec<f64> = (0..5000).map(|i| (0.3 * i as f64).sin()).collect();
    for method in METHODS {
        let f = fit_ar(&x, 29, method).unwrap();
        eprintln!(
            "pure sinusoid AR(29) {method:?}: γ = {}, σ² = {:.2e}",
            f.bandwidth_expansion, f.innovation_variance
        );
        assert!(is_stationary(&f.coefficients));
    }
}

/// One 40 s window at 909 Hz (36 360 samples), AR(29) by Burg: run with
/// `cargo test --release --test it ar_psd::burg_timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing, run in release"]
fn burg_timing() {
    let k: Vec<f64> = (1..=29)
        .map(|m| 0.6 * 0.93f64.powi(m) * (0.9 * m as f64 + 0.3).cos())
        .collect();
    let x = simulate_ar(&step_up(&k), 1.0, 36_360, 9);
    let reps = 200;
    for method in METHODS {
        let t = std::time::Instant::now();
        let mut acc = 0.0;
        for _ in 0..reps {
            acc += fit_ar(std::hint::black_box(&x), 29, method)
                .unwrap()
                .innovation_variance;
        }
        let per = t.elapsed().as_secs_f64() / reps as f64;
        eprintln!(
            "{method:?} AR(29) on 36 360 samples: {:.3} ms per fit ({:.2} s for 713 × 6 fits) [{acc:.3}]",
            per * 1e3,
            per * 713.0 * 6.0
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Welch PSD

fn white(n: usize, sigma: f64, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0, sigma).unwrap();
    (0..n).map(|_| normal.sample(&mut rng)).collect()
}

/// Welch by definition, with a naive DFT: independent of rustfft and of the library's code.
fn naive_welch(x: &[f64], fs: f64, nperseg: usize) -> (Vec<f64>, Vec<f64>) {
    use std::f64::consts::PI;
    let nperseg = nperseg.min(x.len());
    let w: Vec<f64> = (0..nperseg)
        .map(|j| (PI * j as f64 / nperseg as f64).sin().powi(2)) // = ½ − ½ cos(2πj/N)
        .collect();
    let s2: f64 = w.iter().map(|v| v * v).sum();
    let step = nperseg - nperseg / 2;
    let nfreq = nperseg / 2 + 1;
    let mut acc = vec![0.0; nfreq];
    let mut nseg = 0;
    let mut start = 0;
    while start + nperseg <= x.len() {
        let seg = &x[start..start + nperseg];
        let mean = seg.iter().sum::<f64>() / nperseg as f64;
        for (k, a) in acc.iter_mut().enumerate() {
            let (mut re, mut im) = (0.0, 0.0);
            for j in 0..nperseg {
                // Exact phase reduction: (j k) mod N before the angle.
                let ang = -2.0 * PI * ((j * k) % nperseg) as f64 / nperseg as f64;
                let v = w[j] * (seg[j] - mean);
                re += v * ang.cos();
                im += v * ang.sin();
            }
            let one_sided = if k == 0 || (nperseg.is_multiple_of(2) && k == nperseg / 2) {
                1.0
            } else {
                2.0
            };
            *a += one_sided * (re * re + im * im) / (fs * s2);
        }
        nseg += 1;
        start += step;
    }
    let f = (0..nfreq).map(|k| k as f64 * fs / nperseg as f64).collect();
    (f, acc.iter().map(|a| a / nseg as f64).collect())
}

fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = x.abs().max(y.abs());
            if d == 0.0 {
                0.0
            } else {
                (x - y).abs() / d
            }
        })
        .fold(0.0, f64::max)
}

#[test]
fn welch_matches_naive_periodogram_average() {
    let x: Vec<f64> = white(2000, 1.3, 5)
        .iter()
        .enumerate()
        .map(|(i, v)| v + 3.0 * (0.37 * i as f64).sin() + 0.01 * i as f64 + 4.0)
        .collect();
    for &(n, nperseg) in &[(2000, 256), (1537, 255), (1000, 333), (300, 512), (64, 64)] {
        let xs = &x[..n];
        let psd = welch(xs, 909.0, nperseg).unwrap();
        let (f, p) = naive_welch(xs, 909.0, nperseg);
        let (ef, ep) = (max_rel(&psd.frequency_hz, &f), max_rel(&psd.density, &p));
        eprintln!("welch vs naive DFT: n = {n}, nperseg = {nperseg}: max rel diff f {ef:.1e}, PSD {ep:.1e}");
        assert!(ef < 1e-12 && ep < 1e-9);
    }
}

#[test]
fn white_noise_level_and_parseval() {
    let (fs, sigma) = (909.0, 0.7);
    let x = white(1 << 18, sigma, 6);
    let psd = welch(&x, fs, 1024).unwrap();
    let k = psd.density.len();
    let inner = &psd.density[1..k - 1];
    let mean = inner.iter().sum::<f64>() / inner.len() as f64;
    let expect = 2.0 * sigma * sigma / fs;
    eprintln!("white noise: mean PSD / (2σ²/fs) = {:.4}", mean / expect);
    // 511 segments × 511 bins, correlation of 50 %-overlapping Hann segments ≈ 17 %: relative
    // standard deviation of the mean ≈ 1/sqrt(511·511/1.1) ≈ 0.2 %; 1 % is 5 sd.
    assert!((mean / expect - 1.0).abs() < 0.01);
    let var = x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64;
    let rect = psd.reverse_cumulative_rms(Integration::Rectangle)[0];
    let trap = psd.reverse_cumulative_rms(Integration::Trapezoid)[0];
    eprintln!(
        "white noise: rectangle RMS² / var = {:.4}, trapezoid RMS² / var = {:.4}",
        rect * rect / var,
        trap * trap / var
    );
    assert!((rect * rect / var - 1.0).abs() < 0.01);
    // The trapezoid gives the DC and last bins half weight: 1 bin of 512 less.
    assert!((trap * trap / var - 1.0).abs() < 0.01);
}

#[test]
fn reverse_cumulative_rms_rules() {
    let psd = Psd {
        frequency_hz: (0..=10).map(|k| k as f64 * 0.5).collect(),
        density: vec![2.0; 11],
    };
    let t = psd.reverse_cumulative_rms(Integration::Trapezoid);
    let r = psd.reverse_cumulative_rms(Integration::Rectangle);
    for k in 0..=10 {
        let f = k as f64 * 0.5;
        assert!((t[k] - (2.0 * (5.0 - f)).sqrt()).abs() < 1e-14);
        assert!((r[k] - (2.0 * (5.5 - f)).sqrt()).abs() < 1e-14);
    }
    assert_eq!(t[10], 0.0);
}

#[test]
fn power_law_fits() {
    // Exact power law: recovered to rounding.
    let psd = Psd {
        frequency_hz: (0..=200).map(|k| k as f64 * 0.25).collect(),
        density: (0..=200)
            .map(|k| {
                if k == 0 {
                    0.0
                } else {
                    3.0 * (k as f64 * 0.25).powf(-2.0)
                }
            })
            .collect(),
    };
    let fit = psd.fit_power_law(1.0, 10.0).unwrap();
    assert_eq!(fit.n_points, 37);
    assert!((fit.amplitude - 3.0).abs() < 1e-12 && (fit.exponent + 2.0).abs() < 1e-12);
    assert!(matches!(
        psd.fit_power_law(100.0, 200.0),
        Err(PsdError::NotEnoughPoints { found: 0, .. })
    ));
    // Random walk with white steps σ at fs: one-sided PSD σ² / (2 fs sin²(πf/fs)) ≈ σ² fs/(2π² f²).
    let (fs, sigma) = (909.0, 0.01);
    let steps = white(909 * 200, sigma, 8);
    let mut x = Vec::with_capacity(steps.len());
    let mut acc = 0.0;
    for s in steps {
        acc += s;
        x.push(acc);
    }
    let fit = welch(&x, fs, 4096)
        .unwrap()
        .fit_power_law(1.0, 10.0)
        .unwrap();
    let a_true = sigma * sigma * fs / (2.0 * std::f64::consts::PI.powi(2));
    eprintln!(
        "random walk: α = {:.3}, A / A_true = {:.3}, {} bins",
        fit.exponent,
        fit.amplitude / a_true,
        fit.n_points
    );
    assert!((fit.exponent + 2.0).abs() < 0.1);
    assert!((fit.amplitude / a_true - 1.0).abs() < 0.3);
}

#[test]
fn psd_errors() {
    assert_eq!(welch(&[1.0; 10], 0.0, 4), Err(PsdError::InvalidRate(0.0)));
    assert!(matches!(
        welch(&[1.0; 10], f64::NAN, 4),
        Err(PsdError::InvalidRate(_))
    ));
    assert_eq!(welch(&[1.0; 10], 1.0, 1), Err(PsdError::InvalidSegment(1)));
    assert_eq!(welch(&[1.0], 1.0, 4), Err(PsdError::InvalidSegment(1)));
    let mut x = vec![0.0; 10];
    x[3] = f64::NAN;
    assert_eq!(welch(&x, 1.0, 4), Err(PsdError::NonFinite { index: 3 }));
    let mut w = Welch::new(909.0, 16).unwrap();
    assert_eq!(
        w.psd(&[0.0; 8]),
        Err(PsdError::TooShort { n: 8, nperseg: 16 })
    );
    // The estimator is reusable and gives the same numbers as the free function.
    let y = white(100, 1.0, 3);
    assert_eq!(w.psd(&y).unwrap(), welch(&y, 909.0, 16).unwrap());
    assert_eq!(w.psd(&y).unwrap(), welch(&y, 909.0, 16).unwrap());
}

#[test]
fn welch_matches_scipy() {
    let Some(py) = crate::python_fits::python() else {
        return;
    };
    let base: Vec<f64> = white(20_000, 0.5, 11)
        .iter()
        .enumerate()
        .map(|(i, v)| v + (0.05 * i as f64).sin() + 1e-4 * i as f64)
        .collect();
    // Random walk too: a steep spectrum (the POL phase's f⁻²).
    let mut rw = Vec::with_capacity(base.len());
    let mut acc = 0.0;
    for v in white(20_000, 0.1, 12) {
        acc += v;
        rw.push(acc);
    }
    let mut cases = Vec::new();
    for (x, fs, nperseg) in [
        (&base[..], 909.0, 4096),
        (&base[..19_999], 909.0, 1000),
        (&base[..5_000], 303.0, 511),
        (&base[..300], 97.0, 512),
        (&rw[..], 909.0, 2048),
    ] {
        let psd = welch(x, fs, nperseg).unwrap();
        cases.push(serde_json::json!({
            "x": x, "fs": fs, "nperseg": nperseg,
            "frequency_hz": psd.frequency_hz, "density": psd.density,
        }));
    }
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-welch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("cases.json");
    std::fs::write(
        &path,
        serde_json::to_string(&serde_json::json!({ "cases": cases })).unwrap(),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_welch.py");
    let out = std::process::Command::new(&py)
        .arg(&script)
        .arg(&path)
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        out.status.success(),
        "check_welch.py failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("OK"));
}
