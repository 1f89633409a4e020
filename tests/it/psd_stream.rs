//! Streaming Welch (`WelchStream`) against the batch `welch` and scipy, and the rejection
//! transfer's −3 dB cut-off against a closed form (DESIGN.md §5 "PSD").

use gravity_ft::analysis::psd::{
    cutoff_3db, rejection, welch, Psd, PsdError, Welch, WelchPair, WelchStream,
};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::path::Path;

fn white(n: usize, sigma: f64, seed: u64) -> Vec<f64> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let d = Normal::new(0.0, sigma).unwrap();
    (0..n).map(|_| d.sample(&mut rng)).collect()
}

/// A random walk plus a sinusoid: a red spectrum with a line, as a POL.
fn series(n: usize, seed: u64) -> Vec<f64> {
    let w = white(n, 0.05, seed);
    let mut acc = 0.0;
    w.iter()
        .enumerate()
        .map(|(k, v)| {
            acc += v;
            acc + 0.3 * (2.0 * std::f64::consts::PI * 37.0 * k as f64 / 909.0).sin()
        })
        .collect()
}

fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = x.abs().max(y.abs());
            if d > 0.0 {
                (x - y).abs() / d
            } else {
                0.0
            }
        })
        .fold(0.0, f64::max)
}

fn stream(x: &[f64], fs: f64, nperseg: usize) -> Result<Psd, PsdError> {
    let mut w = WelchStream::new(fs, nperseg).unwrap();
    // Mixed single pushes and slices: the result must not depend on how samples arrive.
    let half = x.len() / 3;
    for &v in &x[..half] {
        w.push(v);
    }
    w.push_slice(&x[half..]);
    assert_eq!(w.len(), x.len());
    w.finish()
}

/// Same segments, same arithmetic: the stream equals the batch estimate to 1e-12 relative (in
/// practice bit for bit), for lengths equal to the segment, odd, with a trailing partial segment
/// (dropped by both), and shorter than the segment (both shorten it to the series).
#[test]
fn stream_equals_batch_welch() {
    let x = series(30_011, 3);
    for (n, nperseg) in [
        (4096, 4096),
        (4097, 4096),
        (30_011, 4096),
        (10_001, 1000),
        (9_999, 511),
        (5_000, 2048 + 7),
        (777, 64),
        (3, 2),
        (300, 512),
    ] {
        let xs = &x[..n];
        let b = welch(xs, 909.0, nperseg).unwrap();
        let s = stream(xs, 909.0, nperseg).unwrap();
        let (ef, ep) = (
            max_rel(&b.frequency_hz, &s.frequency_hz),
            max_rel(&b.density, &s.density),
        );
        eprintln!("n = {n}, nperseg = {nperseg}: max rel diff f {ef:.1e}, PSD {ep:.1e}");
        assert!(ef <= 1e-12 && ep <= 1e-12, "n = {n}, nperseg = {nperseg}");
    }
}

/// Segment count and skipping of non-finite samples: the result is the average of the
/// periodograms of the segments without a NaN, each computed independently by the batch `welch`
/// on that segment alone (one segment = one periodogram).
#[test]
fn non_finite_samples_skip_their_segments() {
    let fs = 303.0;
    let nperseg = 256;
    let step = nperseg - nperseg / 2;
    let mut x = series(5_000, 11);
    let bad = [1000usize, 1001, 3333];
    x[bad[0]] = f64::NAN;
    x[bad[1]] = f64::INFINITY;
    x[bad[2]] = f64::NEG_INFINITY;
    let nseg = (x.len() - nperseg / 2) / step;
    let mut kept = Vec::new();
    let mut skipped = 0;
    for s in 0..nseg {
        let seg = &x[s * step..s * step + nperseg];
        if seg.iter().all(|v| v.is_finite()) {
            kept.push(welch(seg, fs, nperseg).unwrap());
        } else {
            skipped += 1;
        }
    }
    // Each bad sample lies in two overlapping segments; 1000 and 1001 share theirs.
    assert_eq!(skipped, 4);
    let mut expected = vec![0.0; nperseg / 2 + 1];
    for p in &kept {
        for (e, d) in expected.iter_mut().zip(&p.density) {
            *e += d / kept.len() as f64;
        }
    }
    let mut w = WelchStream::new(fs, nperseg).unwrap();
    w.push_slice(&x);
    assert_eq!(w.segments(), kept.len());
    assert_eq!(w.skipped_segments(), skipped);
    assert_eq!(w.non_finite_samples(), 3);
    let grid = w.frequencies();
    let got = w.finish().unwrap();
    let e = max_rel(&got.density, &expected);
    eprintln!("NaN-skipping stream vs mean of clean single-segment periodograms: {e:.1e}");
    assert!(e <= 1e-12);

    // The grid the estimate has, known before it is taken: a whole segment's, or a short
    // series' own.
    assert_eq!(grid, got.frequency_hz);
    let mut short = WelchStream::new(fs, nperseg).unwrap();
    short.push_slice(&x[..100]);
    assert_eq!(
        short.frequencies(),
        welch(&x[..100], fs, 100).unwrap().frequency_hz
    );
    assert_eq!(short.frequencies().len(), 51);
    short.push_slice(&x[100..nperseg + 10]);
    assert_eq!(short.frequencies(), got.frequency_hz);
    assert!(WelchStream::new(fs, nperseg)
        .unwrap()
        .frequencies()
        .is_empty());

    // Every segment poisoned: an error naming the last bad sample, no panic; the grid is
    // still that of the segment (replay writes NaN densities on it).
    let mut w = WelchStream::new(fs, 4).unwrap();
    w.push_slice(&[1.0, f64::NAN, 2.0, 3.0, f64::NAN, 1.0]);
    assert_eq!(w.frequencies(), Welch::new(fs, 4).unwrap().frequencies());
    assert_eq!(w.finish(), Err(PsdError::NonFinite { index: 4 }));
    // Shorter than a segment with a NaN: an error; empty or one sample: as `welch`.
    let mut w = WelchStream::new(fs, 16).unwrap();
    w.push_slice(&[1.0, f64::NAN, 2.0]);
    assert_eq!(w.frequencies(), Welch::new(fs, 3).unwrap().frequencies());
    assert_eq!(w.finish(), Err(PsdError::NonFinite { index: 1 }));
    assert_eq!(
        WelchStream::new(fs, 16).unwrap().finish(),
        Err(PsdError::InvalidSegment(0))
    );
    assert_eq!(
        WelchStream::new(0.0, 16).err(),
        Some(PsdError::InvalidRate(0.0))
    );
    assert_eq!(
        WelchStream::new(fs, 1).err(),
        Some(PsdError::InvalidSegment(1))
    );

    // finish_and_reset: the second series' estimate does not see the first.
    let y = series(2_000, 5);
    let mut w = WelchStream::new(fs, nperseg).unwrap();
    w.push_slice(&x);
    let _ = w.finish_and_reset().unwrap();
    w.push_slice(&y);
    let again = w.finish_and_reset().unwrap();
    assert!(max_rel(&again.density, &welch(&y, fs, nperseg).unwrap().density) <= 1e-12);
}

/// scipy.signal.welch of the same series equals the stream to 1e-9 relative (check_welch.py); the
/// NaN case is compared with scipy's periodograms of the clean segments averaged.
#[test]
fn stream_matches_scipy() {
    let Some(py) = crate::python_fits::python() else {
        return;
    };
    let x = series(20_000, 21);
    let mut with_nan = series(6_000, 22);
    with_nan[2500] = f64::NAN;
    let mut cases = Vec::new();
    for (xs, fs, nperseg) in [
        (&x[..], 909.0, 4096),
        (&x[..12_345], 909.0, 1000),
        (&x[..4096], 303.0, 4096),
        (&x[..1001], 97.0, 100),
    ] {
        let psd = stream(xs, fs, nperseg).unwrap();
        cases.push(serde_json::json!({
            "x": xs, "fs": fs, "nperseg": nperseg,
            "frequency_hz": psd.frequency_hz, "density": psd.density,
        }));
    }
    let psd = stream(&with_nan, 909.0, 512).unwrap();
    // JSON has no NaN: the sample is sent as null and the case says the segments holding it are
    // skipped.
    let xj: Vec<Option<f64>> = with_nan
        .iter()
        .map(|v| if v.is_finite() { Some(*v) } else { None })
        .collect();
    cases.push(serde_json::json!({
        "x": xj, "fs": 909.0, "nperseg": 512, "skip_nonfinite": true,
        "frequency_hz": psd.frequency_hz, "density": psd.density,
    }));
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-welch-stream-{}", std::process::id()));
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

/// First-order high-pass `r = f²/(f² + f_c²)`, a logistic in `x = ln f`.
fn high_pass(f: f64, fc: f64) -> f64 {
    f * f / (f * f + fc * fc)
}

/// The interpolation error bound of `cutoff_3db` on the bracket `[xj, xk]` (ln f), for the
/// high-pass: `(Δx²/8)·max|r''| / min r'`, with `r' = 2r(1−r)` and `r'' = 2r'(1−2r)` in `x`,
/// extremes taken over a dense sampling of the bracket.
fn bound_ln(xj: f64, xk: f64, fc: f64) -> f64 {
    let (mut max_r2, mut min_r1) = (0.0f64, f64::INFINITY);
    for i in 0..=1000 {
        let x = xj + (xk - xj) * i as f64 / 1000.0;
        let r = high_pass(x.exp(), fc);
        let r1 = 2.0 * r * (1.0 - r);
        let r2 = 2.0 * r1 * (1.0 - 2.0 * r);
        max_r2 = max_r2.max(r2.abs());
        min_r1 = min_r1.min(r1);
    }
    (xk - xj).powi(2) / 8.0 * max_r2 / min_r1
}

fn bracket(f: &[f64], fc: f64) -> (f64, f64) {
    let k = f.iter().position(|&v| v >= fc).unwrap();
    (f[k - 1].ln(), f[k].ln())
}

/// Cut-off of a sampled first-order high-pass: `f_c` within the stated interpolation bound, on
/// the Welch grid of 4096 points at 909 Hz and on a coarse log grid where the bound matters.
#[test]
fn cutoff_of_a_first_order_high_pass() {
    // Welch grid, f_c = 13 Hz between bins (fs/70, DESIGN.md §8).
    let fc = 13.0;
    let f: Vec<f64> = (0..=2048).map(|k| k as f64 * 909.0 / 4096.0).collect();
    let pol = Psd {
        frequency_hz: f.clone(),
        density: f.iter().map(|&v| 1.0 / (v * v + 0.01)).collect(),
    };
    let res = Psd {
        frequency_hz: f.clone(),
        density: pol
            .density
            .iter()
            .zip(&f)
            .map(|(p, &v)| p * high_pass(v, fc))
            .collect(),
    };
    let r = rejection(&res, &pol);
    for (k, (&v, &rk)) in f.iter().zip(&r).enumerate() {
        assert!((rk - high_pass(v, fc)).abs() <= 1e-14, "bin {k}");
    }
    let got = cutoff_3db(&f, &r).unwrap();
    let (xj, xk) = bracket(&f, fc);
    let b = bound_ln(xj, xk, fc);
    eprintln!(
        "Welch grid: cut-off {got:.9} Hz vs {fc}, |Δ ln f| = {:.2e}, bound {b:.2e}",
        (got / fc).ln().abs()
    );
    assert!((got / fc).ln().abs() <= b + 1e-12);
    assert!(b < 2e-6, "the stated ≈ Δx³/4 error on this grid");

    // Coarse log grid: 5 points per decade, f_c = 3.7 Hz.
    let fc = 3.7;
    let f: Vec<f64> = (0..=20)
        .map(|k| 10f64.powf(-1.0 + k as f64 / 5.0))
        .collect();
    let r: Vec<f64> = f.iter().map(|&v| high_pass(v, fc)).collect();
    let got = cutoff_3db(&f, &r).unwrap();
    let (xj, xk) = bracket(&f, fc);
    let b = bound_ln(xj, xk, fc);
    eprintln!(
        "coarse grid: cut-off {got:.6} Hz vs {fc}, |Δ ln f| = {:.2e}, bound {b:.2e}",
        (got / fc).ln().abs()
    );
    assert!((got / fc).ln().abs() <= b);
    assert!((got / fc).ln().abs() > 1e-6, "the coarse grid is coarse");

    // Not computable: never reaching ½, or ≥ ½ from the first positive bin; DC and NaN skipped.
    assert_eq!(cutoff_3db(&[0.0, 1.0, 2.0], &[0.0, 0.1, 0.2]), None);
    assert_eq!(cutoff_3db(&[0.0, 1.0, 2.0], &[0.0, 0.6, 0.9]), None);
    assert_eq!(cutoff_3db(&[], &[]), None);
    let got = cutoff_3db(&[0.0, 1.0, 2.0, 4.0], &[0.9, 0.25, f64::NAN, 0.75]).unwrap();
    assert!(
        (got - 2.0).abs() < 1e-12,
        "log-midpoint of 1 and 4 Hz: {got}"
    );
    // Different grids pair to NaN.
    let a = Psd {
        frequency_hz: vec![0.0, 1.0, 2.0],
        density: vec![1.0, 1.0, 1.0],
    };
    let b2 = Psd {
        frequency_hz: vec![0.0, 1.5, 2.0],
        density: vec![2.0, 0.0, 4.0],
    };
    let r = rejection(&a, &b2);
    assert_eq!(r[0], 0.5);
    assert!(r[1].is_nan());
    assert_eq!(r[2], 0.25);
}

/// A pair of series through one complex FFT per pair of segments equals two separate streams:
/// several segments, a series 10⁴ below the other in power (as a residual below its POL), NaN in
/// one series only (its segments skipped, the other's kept), in both, and series shorter than
/// the segment (with and without a NaN). The error allowed, 1e-10 of each bin's value plus
/// 1e-14 of the larger series' peak, is what packing costs (one ulp of the larger spectrum in
/// each bin); the check against scipy asks for 1e-9.
#[test]
fn pair_equals_two_streams() {
    let fs = 909.0;
    let cases: Vec<(usize, usize, Vec<usize>, Vec<usize>)> = vec![
        (20_000, 4096, vec![], vec![]),
        (20_000, 4096, vec![5000], vec![]),
        (20_000, 4096, vec![], vec![12_345, 12_346]),
        (20_000, 4096, vec![100], vec![19_000]),
        (455, 4096, vec![], vec![]),
        (455, 4096, vec![], vec![200]),
        (1, 4096, vec![], vec![]),
    ];
    for (n, nperseg, bad_a, bad_b) in cases {
        let mut a = series(n, 3);
        let mut b: Vec<f64> = white(n, 0.01, 4);
        for &i in &bad_a {
            a[i] = f64::NAN;
        }
        for &i in &bad_b {
            b[i] = f64::INFINITY;
        }
        let mut pair = WelchPair::new(fs, nperseg).unwrap();
        for (&x, &y) in a.iter().zip(&b) {
            pair.push(x, y);
        }
        let (pa, pb) = pair.finish();
        for (got, x, name) in [(pa, &a, "a"), (pb, &b, "b")] {
            let want = stream(x, fs, nperseg);
            match (got, want) {
                (Ok(g), Ok(w)) => {
                    assert_eq!(g.frequency_hz, w.frequency_hz);
                    let peak = w.density.iter().fold(0.0f64, |m, v| m.max(*v));
                    let scale = peak.max(1e-300);
                    for (k, (x, y)) in g.density.iter().zip(&w.density).enumerate() {
                        let tol = 1e-10 * y.abs() + 1e-14 * scale;
                        assert!(
                            (x - y).abs() <= tol,
                            "n={n} {name} bin {k}: {x} vs {y} (bad {bad_a:?} {bad_b:?})"
                        );
                    }
                }
                (Err(g), Err(w)) => assert_eq!(g.to_string(), w.to_string(), "n={n} {name}"),
                (g, w) => panic!("n={n} {name}: {g:?} against {w:?}"),
            }
        }
    }
    // A constant series (a POL that is zero) keeps its exact zeros beside a varying one.
    for n in [455, 20_000] {
        let mut pair = WelchPair::new(fs, 4096).unwrap();
        let b = series(n, 7);
        for &y in &b {
            pair.push(0.0, y);
        }
        let (pa, pb) = pair.finish();
        assert!(pa.unwrap().density.iter().all(|&d| d == 0.0), "n={n}");
        let want = stream(&b, fs, 4096).unwrap();
        assert_eq!(
            pb.unwrap().density,
            want.density,
            "n={n}: transformed alone"
        );
    }
    // Reset between windows, as the residual table does per science frame.
    let mut pair = WelchPair::new(fs, 4096).unwrap();
    let (a, b) = (series(455, 5), white(455, 1.0, 6));
    for _ in 0..2 {
        for (&x, &y) in a.iter().zip(&b) {
            pair.push(x, y);
        }
        let (pa, pb) = pair.finish_and_reset();
        let (wa, wb) = (stream(&a, fs, 4096).unwrap(), stream(&b, fs, 4096).unwrap());
        assert!(max_rel(&pa.unwrap().density, &wa.density) < 1e-9);
        assert!(max_rel(&pb.unwrap().density, &wb.density) < 1e-9);
    }
}
