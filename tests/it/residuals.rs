//! Residual tables of `replay` (`analysis::residuals`, DESIGN.md §5 "Residual tables", §8, §10)
//! on synthetic series whose figures are known by construction or by a second algorithm.

use gravity_ft::analysis::psd::welch;
use gravity_ft::analysis::residuals::{
    DitSample, LogHistogram, ResidualAccumulator, ResidualRow, Slot, MIN_FRAME_DITS,
    RESIDUAL_COLUMNS,
};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;

const FS: f64 = 909.0;
const L0: f64 = 2.2;

fn gauss(n: usize, sigma: f64, seed: u64) -> Vec<f64> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let d = Normal::new(0.0, sigma).unwrap();
    (0..n).map(|_| d.sample(&mut rng)).collect()
}

/// Two-pass population RMS about the mean (the independent algorithm).
fn rms(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len() as f64).sqrt()
}

fn exact_median(x: &[f64]) -> f64 {
    let mut v = x.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn row<'a>(rows: &'a [ResidualRow], window: &str, baseline: &str) -> &'a ResidualRow {
    rows.iter()
        .find(|r| r.scope == window && r.baseline == baseline)
        .unwrap_or_else(|| panic!("no row {window} / {baseline}"))
}

fn time(k: usize) -> f64 {
    k as f64 / FS
}

/// Sinusoid (amplitude 0.2 µm, 3 Hz: an integer number of periods over the 10 s) plus white noise
/// of σ = 0.05 µm, with Var Φ set so that the noise term `(λ0/2π)² Var Φ` is exactly σ². Raw RMS
/// equals the two-pass RMS of the tracked samples (1e-9) and `sqrt(A²/2 + σ²)` within sampling
/// error; the noise-subtracted RMS `sqrt(rms² − σ²)` ≈ A/√2; the contrast loss is the closed form
/// `exp(−(2π σ_ns/λ0)²/2)`. Baseline 13 is untracked on every 4th DIT with a 100 µm residual there
/// (excluded: tracking ratio 0.75, same RMS as its tracked samples), baseline 34 never tracked.
#[test]
fn rms_noise_and_contrast_on_a_sinusoid_plus_white_noise() {
    let n = 9090; // 10 s at 909 Hz: 20 science frames of 0.5 s
    let (a, sigma, f0) = (0.2, 0.05, 3.0);
    let noise = gauss(n, sigma, 7);
    let pol = gauss(n, 1.0, 8);
    let var_phi = (sigma * 2.0 * PI / L0).powi(2);
    let snr_all: Vec<f64> = gauss(n, 0.3, 9).iter().map(|g| 8.0 * g.exp()).collect();
    let mut acc = ResidualAccumulator::new(L0, FS, 0.5, n);
    let mut res = vec![vec![]; 6];
    let mut snr_tracked_13 = vec![];
    for k in 0..n {
        let x = a * (2.0 * PI * f0 * time(k)).sin() + noise[k];
        let mut s = DitSample {
            res_um: [x; 6],
            pol_um: [pol[k]; 6],
            snr: [snr_all[k]; 6],
            var_phi: [var_phi; 6],
            tracked: [true, true, true, true, true, false],
            ..DitSample::default()
        };
        if k % 4 == 3 {
            s.tracked[1] = false;
            s.res_um[1] = 100.0;
        } else {
            snr_tracked_13.push(snr_all[k]);
        }
        for b in 0..6 {
            if s.tracked[b] {
                res[b].push(x);
            }
        }
        acc.push(time(k), &s);
    }
    let rows = acc.finish();
    // 20 frames × 6 baselines + the exposure.
    assert_eq!(rows.len(), 21 * 6);
    let e = row(&rows, "exposure", "12");
    assert_eq!(e.n_dit, n);
    assert_eq!(e.n_tracked, n);
    assert!((e.rms_nm - 1e3 * rms(&res[0])).abs() <= 1e-9 * e.rms_nm);
    let expected_raw = (a * a / 2.0 + sigma * sigma).sqrt();
    // Sampling error of the noise variance: σ²·sqrt(2/N) (≈ 1.5 %); of the cross term ≈ Aσ·sqrt(2/N).
    let tol_var = 5.0 * (sigma * sigma + a * sigma) * (2.0 / n as f64).sqrt();
    eprintln!(
        "raw RMS {:.3} nm (expected {:.3}), noise {:.3} nm, noise-subtracted {:.3} nm (A/√2 = {:.3})",
        e.rms_nm,
        1e3 * expected_raw,
        e.noise_nm,
        e.rms_nm_noise_subtracted,
        1e3 * a / 2f64.sqrt()
    );
    assert!(((e.rms_nm / 1e3).powi(2) - expected_raw.powi(2)).abs() <= tol_var);
    assert!((e.noise_nm - 1e3 * sigma).abs() <= 1e-9);
    let ns = ((e.rms_nm / 1e3).powi(2) - sigma * sigma).sqrt();
    assert!((e.rms_nm_noise_subtracted - 1e3 * ns).abs() <= 1e-9);
    assert!(((ns * ns) - a * a / 2.0).abs() <= tol_var);
    let sig_rad = 2.0 * PI * ns / L0;
    assert!((e.contrast_loss - (-0.5 * sig_rad * sig_rad).exp()).abs() <= 1e-12);
    assert_eq!(e.tracking_ratio, 1.0);

    // Untracked DITs are excluded.
    let e13 = row(&rows, "exposure", "13");
    assert_eq!(e13.n_tracked, n - n / 4);
    assert!((e13.tracking_ratio - (n - n / 4) as f64 / n as f64).abs() < 1e-15);
    assert!((e13.rms_nm - 1e3 * rms(&res[1])).abs() <= 1e-9 * e13.rms_nm);
    assert!(e13.rms_nm < 300.0, "the 100 µm of untracked DITs leaked in");
    // Median S/N of the tracked DITs: bounded estimator vs the exact median.
    let m = exact_median(&snr_tracked_13);
    assert!(((e13.median_snr - m) / m).abs() <= LogHistogram::RELATIVE_ACCURACY);
    let e34 = row(&rows, "exposure", "34");
    assert_eq!((e34.n_tracked, e34.tracking_ratio), (0, 0.0));
    assert!(e34.rms_nm.is_nan() && e34.median_snr.is_nan() && e34.cutoff_3db_hz.is_nan());
    // POL uses every DIT.
    assert!((e34.pol_rms_nm - 1e3 * rms(&pol)).abs() <= 1e-9 * e34.pol_rms_nm);

    // Per frame: frame 3 holds the DITs with t in [1.5, 2.0) s.
    let f3: Vec<usize> = (0..n)
        .filter(|&k| time(k) >= 1.5 && time(k) < 2.0)
        .collect();
    let r3 = row(&rows, "frame 3", "12");
    assert_eq!(r3.science_frame, Some(3));
    assert_eq!((r3.t_start_s, r3.t_end_s), (1.5, 2.0));
    assert_eq!(r3.n_dit, f3.len());
    let x3: Vec<f64> = f3
        .iter()
        .map(|&k| a * (2.0 * PI * f0 * time(k)).sin() + noise[k])
        .collect();
    assert!((r3.rms_nm - 1e3 * rms(&x3)).abs() <= 1e-9 * r3.rms_nm);
    let s3: Vec<f64> = f3.iter().map(|&k| snr_all[k]).collect();
    let m3 = exact_median(&s3);
    assert!(((r3.median_snr - m3) / m3).abs() <= LogHistogram::RELATIVE_ACCURACY);
    // The frame's POL power law: a Welch over the frame's samples only (the stream's nperseg,
    // round(0.5 s · 909 Hz) = 455, shortened to the frame's 454 samples as `welch` does: 2 Hz
    // bins, 4 below 10 Hz).
    let p3: Vec<f64> = f3.iter().map(|&k| pol[k]).collect();
    let fit = welch(&p3, FS, 455)
        .unwrap()
        .fit_power_law(0.0, 10.0)
        .unwrap();
    assert!((r3.pol_psd_slope - fit.exponent).abs() <= 1e-9);
    assert!((r3.pol_psd_amplitude - fit.amplitude).abs() <= 1e-9 * fit.amplitude);
    // Exposure: streaming Welch with nperseg = min(4096, N) equals the batch estimate.
    let fit = welch(&pol, FS, 4096)
        .unwrap()
        .fit_power_law(0.0, 10.0)
        .unwrap();
    assert!((e.pol_psd_slope - fit.exponent).abs() <= 1e-9);
    assert!((e.pol_psd_amplitude - fit.amplitude).abs() <= 1e-9 * fit.amplitude);
    // White POL: flat spectrum, slope near 0 (3 segments, ≈ 45 bins: σ(α) ≈ 0.12).
    assert!(e.pol_psd_slope.abs() < 0.6, "slope {}", e.pol_psd_slope);

    // Columns and JSON agree.
    let v = e.row_values();
    assert_eq!(v.len(), RESIDUAL_COLUMNS.len());
    let json = serde_json::to_value(e).unwrap();
    for (name, val) in RESIDUAL_COLUMNS.iter().zip(&v) {
        match json[*name].as_f64() {
            Some(j) => assert_eq!(j, *val, "{name}"),
            None => assert!(val.is_nan(), "{name}: JSON null for a number"),
        }
    }
    assert_eq!(json["scope"], "exposure");
    assert_eq!(json["baseline"], "12");
}

/// Fringe jumps (tracked DITs only), drop-out events on the transitions of "a telescope of the
/// baseline is lost", attributed to the frame of the transition; a telescope lost from the first
/// DIT is no event.
#[test]
fn jumps_and_dropouts_by_construction() {
    let n = 9090;
    let mut acc = ResidualAccumulator::new(L0, FS, 0.5, n);
    // Telescope 1 (index 0) lost on [1000, 1100) and [5000, 5005); telescope 3 (index 2) on
    // [1050, 1200); telescope 4 (index 3) on [0, 10).
    let lost = |t: usize, k: usize| match t {
        0 => (1000..1100).contains(&k) || (5000..5005).contains(&k),
        2 => (1050..1200).contains(&k),
        3 => k < 10,
        _ => false,
    };
    // GD jumps on baseline 12 at 7 DITs, two of them while untracked.
    let jumps = [100usize, 200, 300, 3000, 3001, 8000, 8001];
    let untracked = [3001usize, 8001];
    for k in 0..n {
        let mut s = DitSample {
            res_um: [0.01; 6],
            pol_um: [0.0; 6],
            snr: [5.0; 6],
            var_phi: [0.01; 6],
            tracked: [true; 6],
            ..DitSample::default()
        };
        for t in 0..4 {
            s.lost[t] = lost(t, k);
        }
        s.gd_jump[0] = jumps.contains(&k);
        s.tracked[0] = !untracked.contains(&k);
        acc.push(time(k), &s);
    }
    let rows = acc.finish();
    let expected = [
        ("12", 2),
        ("13", 2),
        ("14", 2),
        ("23", 1),
        ("24", 0),
        ("34", 1),
    ];
    for (b, d) in expected {
        assert_eq!(row(&rows, "exposure", b).dropouts, d, "baseline {b}");
    }
    // DIT 1000 is at 1.100 s (frame 2), 5000 at 5.500 s (frame 11), 1050 at 1.155 s (frame 2).
    assert_eq!(row(&rows, "frame 2", "13").dropouts, 1);
    assert_eq!(row(&rows, "frame 2", "34").dropouts, 1);
    assert_eq!(row(&rows, "frame 11", "12").dropouts, 1);
    assert_eq!(row(&rows, "frame 0", "14").dropouts, 0);
    let total: u32 = rows
        .iter()
        .filter(|r| r.science_frame.is_some() && r.baseline == "12")
        .map(|r| r.dropouts)
        .sum();
    assert_eq!(total, 2);
    assert_eq!(row(&rows, "exposure", "12").fringe_jumps, 5);
    assert_eq!(row(&rows, "exposure", "13").fringe_jumps, 0);
    // DITs 100, 200, 300 are in frame 0 (t < 0.5 s); 3000 at 3.30 s in frame 6.
    assert_eq!(row(&rows, "frame 0", "12").fringe_jumps, 3);
    assert_eq!(row(&rows, "frame 6", "12").fringe_jumps, 1);
    assert_eq!(row(&rows, "frame 16", "12").fringe_jumps, 0);
}

/// Science frames with fewer than 8 DITs get no row (merged into the exposure): the trailing
/// partial frame of a 10.006 s exposure, and every frame when DIT₂ holds 4.5 DITs.
#[test]
fn short_windows_are_merged_into_the_exposure() {
    let n = 9095; // 9090 full + 5 DITs of frame 20
    let mut acc = ResidualAccumulator::new(L0, FS, 0.5, n);
    let s = DitSample {
        res_um: [0.01; 6],
        snr: [3.0; 6],
        var_phi: [0.1; 6],
        tracked: [true; 6],
        ..DitSample::default()
    };
    for k in 0..n {
        acc.push(time(k), &s);
    }
    let rows = acc.finish();
    const { assert!(5 < MIN_FRAME_DITS) };
    assert!(rows.iter().all(|r| r.scope != "frame 20"));
    assert_eq!(
        rows.iter().filter(|r| r.science_frame.is_some()).count(),
        20 * 6
    );
    assert_eq!(row(&rows, "exposure", "24").n_dit, n);
    let e = row(&rows, "exposure", "24");
    assert!((e.t_start_s - 0.0).abs() < 1e-15 && (e.t_end_s - n as f64 / FS).abs() < 1e-12);
    // Windows in order, then the exposure.
    let frames: Vec<u64> = rows.iter().filter_map(|r| r.science_frame).collect();
    assert!(frames.windows(2).all(|w| w[0] <= w[1]));
    assert_eq!(rows.last().unwrap().scope, "exposure");

    // 5 ms science frames at 909 Hz hold 4 or 5 DITs: only the exposure remains.
    let mut acc = ResidualAccumulator::new(L0, FS, 0.005, 1000);
    for k in 0..1000 {
        acc.push(time(k), &s);
    }
    let rows = acc.finish();
    assert_eq!(rows.len(), 6);
    assert!(rows
        .iter()
        .all(|r| r.scope == "exposure" && r.n_dit == 1000));
    // A DIT with a non-finite time counts for the exposure only; drain_rows hands out completed
    // frames once.
    let mut acc = ResidualAccumulator::new(L0, FS, 0.5, 1000);
    for k in 0..1000 {
        acc.push(if k == 10 { f64::NAN } else { time(k) }, &s);
    }
    // 1.1 s: frames 0 and 1 are closed once frame 2 has started.
    let drained = acc.drain_rows();
    assert_eq!(drained.len(), 12);
    // Frame 0 holds DITs 0..=454 (t < 0.5 s), one of them without a time.
    assert_eq!(row(&drained, "frame 0", "12").n_dit, 455 - 1);
    assert_eq!(row(&drained, "frame 1", "12").n_dit, 454);
    let rest = acc.finish();
    assert_eq!(rest.len(), 12, "frame 2 and the exposure");
    assert_eq!(row(&rest, "frame 2", "12").n_dit, 1000 - 909);
    assert_eq!(row(&rest, "exposure", "12").n_dit, 1000);
}

/// The cut-off from the exposure's streaming Welch: a residual that is the POL through a
/// first-order discrete high-pass `H(z) = a(1 − z⁻¹)/(1 − a z⁻¹)` has the rejection |H|², whose
/// ½ point is solved for directly.
#[test]
fn cutoff_of_a_high_pass_residual() {
    let n = 60_000;
    let fc = 6.0;
    let a = 1.0 / (1.0 + 2.0 * PI * fc / FS);
    let w = gauss(n, 0.05, 31);
    let mut pol = Vec::with_capacity(n);
    let mut acc_rw = 0.0;
    for v in &w {
        acc_rw += v;
        pol.push(acc_rw);
    }
    let mut res = vec![0.0; n];
    for k in 1..n {
        res[k] = a * (res[k - 1] + pol[k] - pol[k - 1]);
    }
    let mut acc = ResidualAccumulator::new(L0, FS, 0.5, n);
    for k in 0..n {
        let s = DitSample {
            res_um: [res[k]; 6],
            pol_um: [pol[k]; 6],
            snr: [10.0; 6],
            var_phi: [0.0; 6],
            tracked: [true; 6],
            ..DitSample::default()
        };
        acc.push(time(k), &s);
    }
    let rows = acc.finish();
    let e = row(&rows, "exposure", "23");
    // |H(e^{iω})|² = a²·2(1 − cos ω) / (1 − 2a cos ω + a²) = ½, by bisection in f.
    let h2 = |f: f64| {
        let c = (2.0 * PI * f / FS).cos();
        a * a * 2.0 * (1.0 - c) / (1.0 - 2.0 * a * c + a * a)
    };
    let (mut lo, mut hi) = (0.01, 100.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if h2(mid) < 0.5 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    eprintln!(
        "high-pass residual: cut-off {:.4} Hz, exact ½ point {lo:.4} Hz; POL slope {:.3}",
        e.cutoff_3db_hz, e.pol_psd_slope
    );
    // The Welch ratio of a filtered realization to its input is |H|² up to Hann leakage and the
    // segment edges (the filter's memory of the previous segment): 3 % is ≈ 6× the 0.5 % seen here.
    assert!((e.cutoff_3db_hz / lo - 1.0).abs() < 0.03);
    // A random walk is f⁻² below 10 Hz (14 segments, ≈ 45 bins: σ(α) ≈ 0.05).
    assert!(
        (e.pol_psd_slope + 2.0).abs() < 0.25,
        "slope {}",
        e.pol_psd_slope
    );
    // Discrete random walk: S(f) = 2σ²/fs / |1 − e^{−iω}|² ≈ σ² fs / (2π² f²): A at 1 Hz.
    let amp = 0.05f64.powi(2) * FS / (2.0 * PI * PI);
    assert!(
        (e.pol_psd_amplitude / amp).ln().abs() < 0.5,
        "amplitude {} vs {amp}",
        e.pol_psd_amplitude
    );
}

/// The log histogram's median is within its stated relative accuracy of the exact median, for
/// odd and even counts, values spread over five decades, and zeros (S/N of invalid DITs).
#[test]
fn log_histogram_median_vs_exact() {
    for (n, seed) in [
        (10_001usize, 1u64),
        (10_000, 2),
        (2, 3),
        (1, 4),
        (272_700, 5),
    ] {
        let x: Vec<f64> = gauss(n, 2.5, seed).iter().map(|g| 5.0 * g.exp()).collect();
        let mut h = LogHistogram::new();
        for &v in &x {
            h.push(v);
        }
        h.push(f64::NAN);
        assert_eq!(h.len(), n as u64);
        let m = exact_median(&x);
        let e = (h.median() / m - 1.0).abs();
        eprintln!(
            "n = {n}: median {:.6} vs exact {m:.6}, rel err {e:.2e}",
            h.median()
        );
        assert!(e <= LogHistogram::RELATIVE_ACCURACY, "n = {n}");
    }
    assert!((10f64.powf(1.0 / 2000.0) - 1.0 - LogHistogram::RELATIVE_ACCURACY).abs() < 1e-7);
    let mut h = LogHistogram::new();
    assert!(h.median().is_nan());
    for v in [0.0, 0.0, 0.0, 4.0, 5.0] {
        h.push(v);
    }
    assert_eq!(h.median(), 0.0);
    h.clear();
    assert!(h.is_empty());

    // A slot found in one histogram counts in another of the same range as the value itself:
    // the same count and median, with values below, inside and above the range.
    let x: Vec<f64> = gauss(5001, 4.0, 6).iter().map(|g| 5.0 * g.exp()).collect();
    let (mut a, mut b, c) = (
        LogHistogram::new(),
        LogHistogram::new(),
        LogHistogram::new(),
    );
    for &v in x
        .iter()
        .chain(&[f64::NAN, f64::INFINITY, 0.0, 1e-3, 1e4, 2e4])
    {
        a.push(v);
        b.push_slot(c.slot(v));
    }
    assert_eq!(a.len(), b.len());
    assert_eq!(a.median(), b.median());
    assert!(x.iter().any(|&v| v < 1e-3) && x.iter().any(|&v| v >= 1e4));
    assert_eq!(c.slot(f64::NAN), Slot::NotFinite);
    assert_eq!(c.slot(1e-3), Slot::Bin(0));
    assert_eq!(c.slot(9.99e-4), Slot::Under);
    assert_eq!(c.slot(1e4), Slot::Over);
    assert_eq!(c.slot(1.0), Slot::Bin(3000));
    // Cleared (it clears only the bins it counted in) and refilled, it is a fresh histogram.
    let mut fresh = LogHistogram::new();
    a.clear();
    assert!(a.is_empty() && a.median().is_nan());
    for v in [30.0, 0.5, 2e3, 7.0] {
        a.push(v);
        fresh.push(v);
    }
    assert_eq!(a.median(), fresh.median());
    assert_eq!(a.len(), 4);
}

/// The POL's first DITs are NaN in replay (the piezo history fills up): an exposure shorter
/// than 4096 DITs has a single Welch segment, and the window's spectra must start at its first
/// finite POL — the exposure's power law is then that of the batch Welch of the series from
/// there, and the first science frame has one too.
#[test]
fn spectra_start_at_the_first_finite_pol() {
    let n = 2727; // the shipped sample's length
    let lead = 44;
    let w = gauss(n, 0.05, 7);
    let mut pol = vec![f64::NAN; n];
    let mut walk = 0.0;
    for k in lead..n {
        walk += w[k];
        pol[k] = walk;
    }
    let mut acc = ResidualAccumulator::new(L0, FS, 0.5, n);
    for (k, &p) in pol.iter().enumerate() {
        let s = DitSample {
            res_um: [0.1 * w[k]; 6],
            pol_um: [p; 6],
            snr: [10.0; 6],
            var_phi: [0.01; 6],
            tracked: [true; 6],
            ..DitSample::default()
        };
        acc.push(time(k), &s);
    }
    let rows = acc.finish();
    let e = row(&rows, "exposure", "34");
    let expected = welch(&pol[lead..], FS, n - lead)
        .unwrap()
        .fit_power_law(0.0, 10.0)
        .unwrap();
    eprintln!(
        "exposure power law {:.4} f^{:.4}, batch Welch from DIT {lead}: {:.4} f^{:.4}",
        e.pol_psd_amplitude, e.pol_psd_slope, expected.amplitude, expected.exponent
    );
    assert!((e.pol_psd_slope - expected.exponent).abs() < 1e-9);
    assert!((e.pol_psd_amplitude / expected.amplitude - 1.0).abs() < 1e-9);
    let f0 = row(&rows, "frame 0", "34");
    assert!(f0.pol_psd_slope.is_finite(), "frame 0: {f0:?}");
}
