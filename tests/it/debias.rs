//! π-modulation debiasing (DESIGN.md §5, §10; Eq. "eq:seq"): synthetic coherent-flux streams
//! with a known visibility, the modulation patterns the core applies and an additive bias,
//! against closed forms.

use gravity_ft::analysis::debias::{DebiasedVis, FrameVis, VisAccumulator, VisResult};
use gravity_ft::geometry::{pistons_to_opd, BASELINES, N_BASE, N_TEL, TRIANGLE_BASELINES};
use gravity_ft::rt::gd::{modulation, MODULATION_PATTERNS};
use num_complex::Complex64;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;

const NWAVE: usize = 3;

/// A known scene: visibility per `(b, c)`, bias per `(b, c)`, mean flux per `(t, c)`.
struct Scene {
    vis: Vec<Complex64>,
    bias: Vec<Complex64>,
    flux0: Vec<f64>,
    /// Relative flux modulation from DIT to DIT (0: constant).
    flux_wobble: f64,
    /// Complex noise per quadrature on Γ (0: none).
    sigma: f64,
    /// Modulation phase scale per channel (λ0/λ_c), 1 for achromatic.
    scale: [f64; NWAVE],
}

fn scene(flux_wobble: f64, sigma: f64) -> Scene {
    let nk = NWAVE;
    let vis = (0..N_BASE * nk)
        .map(|i| Complex64::from_polar(0.4 + 0.05 * (i % 7) as f64, -1.0 + 0.37 * i as f64))
        .collect();
    let bias = (0..N_BASE * nk)
        .map(|i| Complex64::new(30.0 + 3.0 * i as f64, -20.0 + 2.0 * i as f64))
        .collect();
    let flux0 = (0..N_TEL * nk).map(|i| 900.0 + 40.0 * i as f64).collect();
    Scene {
        vis,
        bias,
        flux0,
        flux_wobble,
        sigma,
        scale: [1.0; NWAVE],
    }
}

impl Scene {
    /// Fluxes of DIT `d`.
    fn flux(&self, d: usize) -> Vec<f64> {
        self.flux0
            .iter()
            .enumerate()
            .map(|(i, &f)| f * (1.0 + self.flux_wobble * ((d * 7 + i) as f64 * 0.9).sin()))
            .collect()
    }

    /// Γ of DIT `d` under modulation command `u`.
    fn gamma(&self, d: usize, u: &[f64; 4], rng: &mut ChaCha8Rng) -> Vec<Complex64> {
        let f = self.flux(d);
        let phase = pistons_to_opd(u);
        let noise = Normal::new(0.0, self.sigma.max(1e-300)).unwrap();
        let mut g = Vec::with_capacity(N_BASE * NWAVE);
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            for c in 0..NWAVE {
                let k = b * NWAVE + c;
                let s = (f[i * NWAVE + c] * f[j * NWAVE + c]).sqrt();
                let mut x = self.vis[k] * s * Complex64::from_polar(1.0, phase[b] * self.scale[c])
                    + self.bias[k];
                if self.sigma > 0.0 {
                    x += Complex64::new(noise.sample(rng), noise.sample(rng));
                }
                g.push(x);
            }
        }
        g
    }
}

/// Push `frames` science frames (pattern = index mod 4, or `patterns[i]`) of `ndit` DITs each;
/// returns the DIT counter range per frame.
fn run(
    sc: &Scene,
    acc: &mut VisAccumulator,
    patterns: &[usize],
    ndit: usize,
    seed: u64,
) -> Vec<std::ops::Range<usize>> {
    run_then(sc, acc, patterns, ndit, seed, &mut |_| {})
}

/// [`run`], calling `after` on the accumulator after every DIT.
fn run_then(
    sc: &Scene,
    acc: &mut VisAccumulator,
    patterns: &[usize],
    ndit: usize,
    seed: u64,
    after: &mut dyn FnMut(&mut VisAccumulator),
) -> Vec<std::ops::Range<usize>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut d = 0;
    let mut ranges = Vec::new();
    for (f, &p) in patterns.iter().enumerate() {
        let u = MODULATION_PATTERNS[p];
        let start = d;
        for n in 0..ndit {
            let t = f as f64 * 0.5 + n as f64 * 0.001;
            acc.push(
                f as u64,
                t,
                &sc.gamma(d, &u, &mut rng),
                &sc.flux(d),
                &u,
                true,
            );
            after(acc);
            d += 1;
        }
        ranges.push(start..d);
    }
    ranges
}

/// `⟨√(F_i F_j)⟩` and `⟨F_i F_j⟩` over DITs `r`, computed directly.
fn norms(sc: &Scene, r: std::ops::Range<usize>) -> (Vec<f64>, Vec<f64>) {
    let n = r.len() as f64;
    let mut sq = vec![0.0; N_BASE * NWAVE];
    let mut ff = vec![0.0; N_BASE * NWAVE];
    for d in r {
        let f = sc.flux(d);
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            for c in 0..NWAVE {
                let p = f[i * NWAVE + c] * f[j * NWAVE + c];
                sq[b * NWAVE + c] += p.sqrt() / n;
                ff[b * NWAVE + c] += p / n;
            }
        }
    }
    (sq, ff)
}

fn assert_close(a: Complex64, b: Complex64, tol: f64, what: &str) {
    assert!(
        (a - b).norm() < tol,
        "{what}: {a} vs {b} (|Δ| = {:e})",
        (a - b).norm()
    );
}

#[test]
fn modulation_phases_are_those_of_eq_seq() {
    // Every baseline sees two patterns at 0 and two at ±π: the equal-weight de-rotation sums
    // the four phasors to zero, which is what cancels the bias.
    for b in 0..N_BASE {
        let s: Complex64 = (0..4)
            .map(|k| Complex64::from_polar(1.0, -pistons_to_opd(&modulation(k))[b]))
            .sum();
        assert!(s.norm() < 1e-15, "baseline {b}: {s}");
    }
}

#[test]
fn raw_frames_are_biased_and_debiased_visibility_is_exact() {
    let sc = scene(0.3, 0.0);
    let mut acc = VisAccumulator::new(NWAVE, 1);
    let patterns = [0, 1, 2, 3, 0, 1, 2, 3];
    let ranges = run(&sc, &mut acc, &patterns, 10, 1);
    let res = acc.finish();
    assert_eq!(res.frames.len(), 8);
    assert_eq!(res.cycles.len(), 2);
    assert!(res.notes.is_empty(), "{:?}", res.notes);
    let nk = NWAVE;

    // Raw: V̂_k = V e^{iφ_k} + b/⟨√FF⟩, |V̂|² = |⟨Γ⟩|²/⟨FF⟩, with the norms computed here.
    for (f, r) in res.frames.iter().zip(&ranges) {
        let (sq, ff) = norms(&sc, r.clone());
        let phase = pistons_to_opd(&MODULATION_PATTERNS[f.science_frame as usize % 4]);
        assert_eq!(f.pattern, Some(f.science_frame as usize % 4));
        assert_eq!(f.n_dit, 10);
        let mut max_bias: f64 = 0.0;
        for b in 0..N_BASE {
            assert!((f.modulation_phase[b] - phase[b]).abs() < 1e-15);
            for c in 0..NWAVE {
                let i = b * nk + c;
                let truth = sc.vis[i] * Complex64::from_polar(1.0, phase[b]);
                let expect = truth + sc.bias[i] / sq[i];
                assert_close(f.vis[i], expect, 1e-12, "raw V");
                max_bias = max_bias.max((f.vis[i] - truth).norm());
                let g = truth * sq[i] + sc.bias[i];
                assert!((f.vis2[i] - g.norm_sqr() / ff[i]).abs() < 1e-12);
                assert!((f.norm[i] - sq[i]).abs() < 1e-9);
            }
        }
        // The bias is visible in the raw frames (|b|/⟨√FF⟩ ≈ 0.04 here).
        assert!(max_bias > 0.03, "raw frames should be biased: {max_bias}");
    }

    // Debiased, per cycle and for the exposure: V to 1e-12.
    let exposure = res.exposure.as_ref().expect("four patterns present");
    for d in res.cycles.iter().chain([exposure]) {
        for i in 0..N_BASE * nk {
            assert_close(d.vis[i], sc.vis[i], 1e-12, "debiased V");
            assert!(d.bias_leak[i] < 1e-15);
            assert!((d.vis_amp[i] - sc.vis[i].norm()).abs() < 1e-12);
            assert!((d.vis_phi[i] - sc.vis[i].arg()).abs() < 1e-12);
        }
    }
    // Cycle boundaries and the exposure's frames.
    assert_eq!(
        (res.cycles[0].first_frame, res.cycles[0].last_frame),
        (0, 3)
    );
    assert_eq!(
        (res.cycles[1].first_frame, res.cycles[1].last_frame),
        (4, 7)
    );
    assert_eq!(exposure.n_frames, 8);
    assert_eq!(exposure.n_dit, 80);

    // |V|² of the exposure: |Γ|²/mean_k⟨FF⟩_k with Γ = V mean_k⟨√FF⟩_k (pattern means pooled).
    let mut sq = vec![0.0; N_BASE * nk];
    let mut ff = vec![0.0; N_BASE * nk];
    for k in 0..4 {
        let (s1, f1) = norms(&sc, ranges[k].clone());
        let (s2, f2) = norms(&sc, ranges[k + 4].clone());
        for i in 0..N_BASE * nk {
            sq[i] += (s1[i] + s2[i]) / 8.0;
            ff[i] += (f1[i] + f2[i]) / 8.0;
        }
    }
    for i in 0..N_BASE * nk {
        let want = sc.vis[i].norm_sqr() * sq[i] * sq[i] / ff[i];
        assert!(
            (exposure.vis2[i] - want).abs() < 1e-12,
            "{} vs {want}",
            exposure.vis2[i]
        );
    }
}

/// Binary: V_b = (1 + r e^{−2πi B_b·s/λ})/(1 + r); the closure phases of the debiased
/// visibilities are those of the model, computed here directly, despite the bias.
#[test]
fn closure_phases_of_a_binary_are_reproduced() {
    let mut sc = scene(0.0, 0.0);
    let xy = [[0.0, 0.0], [56.6, 14.2], [32.0, 70.1], [-19.5, 88.0]]; // m
    let sep = [1.5e-8, -1.0e-8]; // rad (≈ 3.7 mas: closures up to 1.2 rad)
    let r = 0.45;
    let lam = [2.0e-6, 2.2e-6, 2.4e-6];
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        for c in 0..NWAVE {
            let bu = xy[j][0] - xy[i][0];
            let bv = xy[j][1] - xy[i][1];
            let x = 2.0 * PI * (bu * sep[0] + bv * sep[1]) / lam[c];
            sc.vis[b * NWAVE + c] = (1.0 + r * Complex64::from_polar(1.0, -x)) / (1.0 + r);
        }
    }
    let mut acc = VisAccumulator::new(NWAVE, 1);
    run(&sc, &mut acc, &[0, 1, 2, 3], 5, 2);
    let res = acc.finish();
    let d = res.exposure.as_ref().unwrap();
    let mut max_closure: f64 = 0.0;
    let mut raw_dev: f64 = 0.0;
    for (t, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
        for c in 0..NWAVE {
            let v = |b: usize| sc.vis[b * NWAVE + c];
            let want = (v(ij) * v(jk) * v(ik).conj()).arg();
            max_closure = max_closure.max(want.abs());
            let got = d.t3_phi[t * NWAVE + c];
            assert!(
                (got - want).abs() < 1e-12,
                "triangle {t} channel {c}: {got} vs {want}"
            );
            let amp = (v(ij) * v(jk) * v(ik)).norm();
            assert!((d.t3_amp[t * NWAVE + c] - amp).abs() < 1e-12);
            // Raw closure phases (bispectrum per DIT) carry the bias: not the model's.
            raw_dev = raw_dev.max((res.frames[0].t3_phi[t * NWAVE + c] - want).abs());
        }
    }
    assert!(
        max_closure > 0.3,
        "the binary should have closure phases ({max_closure})"
    );
    assert!(
        raw_dev > 1e-3,
        "raw closures unexpectedly unbiased ({raw_dev})"
    );

    // Without bias, the raw per-DIT bispectrum gives the model closure phase in every frame
    // (the modulation pistons close to zero).
    sc.bias
        .iter_mut()
        .for_each(|b| *b = Complex64::new(0.0, 0.0));
    let mut acc = VisAccumulator::new(NWAVE, 1);
    run(&sc, &mut acc, &[0, 1, 2, 3], 5, 2);
    let res = acc.finish();
    for f in &res.frames {
        for (t, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
            for c in 0..NWAVE {
                let v = |b: usize| sc.vis[b * NWAVE + c];
                let want = (v(ij) * v(jk) * v(ik).conj()).arg();
                assert!((f.t3_phi[t * NWAVE + c] - want).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn three_patterns_give_no_exposure_debiasing() {
    let sc = scene(0.0, 0.0);
    let mut acc = VisAccumulator::new(NWAVE, 1);
    run(&sc, &mut acc, &[0, 1, 2, 0, 1, 2], 4, 3);
    let res: VisResult = acc.finish();
    assert_eq!(res.frames.len(), 6);
    assert!(res.cycles.is_empty());
    assert!(res.exposure.is_none());
    let note = res.exposure_note.as_deref().unwrap();
    assert!(note.contains("only 3 of the four"), "{note}");
}

#[test]
fn cycles_need_four_consecutive_distinct_patterns() {
    // 0 1 2 | 2 3 0 1 | 2: the repeated pattern breaks the first window; one cycle (frames 3..6
    // hold 2, 3, 0, 1) and the exposure.
    let sc = scene(0.0, 0.0);
    let mut acc = VisAccumulator::new(NWAVE, 1);
    run(&sc, &mut acc, &[0, 1, 2, 2, 3, 0, 1, 2], 3, 4);
    let res = acc.finish();
    assert_eq!(res.cycles.len(), 1);
    assert_eq!(
        (res.cycles[0].first_frame, res.cycles[0].last_frame),
        (3, 6)
    );
    // The exposure averages per pattern (pattern 2 has three frames) with equal weights.
    let d = res.exposure.as_ref().unwrap();
    for i in 0..N_BASE * NWAVE {
        assert_close(d.vis[i], sc.vis[i], 1e-12, "exposure V");
        assert_close(res.cycles[0].vis[i], sc.vis[i], 1e-12, "cycle V");
    }
}

#[test]
fn invalid_dits_are_skipped_and_counted() {
    let sc = scene(0.2, 0.0);
    let mut acc = VisAccumulator::new(NWAVE, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut d = 0;
    for f in 0..4u64 {
        let u = modulation(f);
        for n in 0..10 {
            let mut g = sc.gamma(d, &u, &mut rng);
            let mut fl = sc.flux(d);
            let t = f as f64 * 0.5 + n as f64 * 1e-3;
            match (f, n) {
                (0, 3) => g[4] = Complex64::new(f64::NAN, 0.0),
                (1, 0) => fl[2] = f64::INFINITY,
                (2, 9) => {
                    acc.push(f, t, &g, &fl, &u, false);
                    d += 1;
                    continue;
                }
                (3, 5) => {
                    acc.push(f, t, &g[..5], &fl, &u, true);
                    d += 1;
                    continue;
                }
                _ => {}
            }
            acc.push(f, t, &g, &fl, &u, true);
            d += 1;
        }
    }
    let res = acc.finish();
    assert_eq!(res.n_skipped, 4);
    assert_eq!(res.n_bad_length, 1);
    assert_eq!(
        res.frames.iter().map(|f| f.n_skipped).collect::<Vec<_>>(),
        vec![1, 1, 1, 1]
    );
    assert!(res.frames.iter().all(|f| f.n_dit == 9));
    let e = res.exposure.as_ref().unwrap();
    for i in 0..N_BASE * NWAVE {
        assert!(e.vis[i].re.is_finite() && e.vis[i].im.is_finite());
        assert_close(e.vis[i], sc.vis[i], 1e-12, "V after skipping");
    }
}

#[test]
fn a_frame_with_mixed_patterns_uses_its_majority() {
    let sc = scene(0.0, 0.0);
    let mut acc = VisAccumulator::new(NWAVE, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    for f in 0..4u64 {
        for n in 0..10usize {
            // Frame 1: its first three DITs still carry pattern 0.
            let u = if f == 1 && n < 3 {
                modulation(0)
            } else {
                modulation(f)
            };
            let g = sc.gamma(0, &u, &mut rng);
            acc.push(
                f,
                f as f64 * 0.5 + n as f64 * 1e-3,
                &g,
                &sc.flux(0),
                &u,
                true,
            );
        }
    }
    let res = acc.finish();
    assert_eq!(res.frames[1].pattern, Some(1));
    assert_eq!(res.frames[1].n_dit, 7);
    assert_eq!(res.frames[1].n_other_pattern, 3);
    assert!(
        res.notes.iter().any(|n| n.contains("science frame 1")),
        "{:?}",
        res.notes
    );
    for i in 0..N_BASE * NWAVE {
        assert_close(res.exposure.as_ref().unwrap().vis[i], sc.vis[i], 1e-12, "V");
    }
}

/// With complex Gaussian noise σ per quadrature on every DIT and constant fluxes, the debiased
/// estimate has per-quadrature σ_V = σ/(√N·√(F_iF_j)) (N DITs in all, equal numbers per
/// pattern: Var = (1/16)·4·σ²/(N/4)); the reported errors match it and the scatter of the
/// per-cycle estimates around the truth, normalised by their reported errors, is N(0, 1).
#[test]
fn noise_is_within_the_expected_sigma() {
    let sigma = 40.0;
    let sc = scene(0.0, sigma);
    let mut acc = VisAccumulator::new(NWAVE, 1);
    let ndit = 50;
    let patterns: Vec<usize> = (0..80).map(|i| i % 4).collect(); // 20 cycles, N = 4000
    run(&sc, &mut acc, &patterns, ndit, 7);
    let res = acc.finish();
    assert_eq!(res.cycles.len(), 20);
    let e = res.exposure.as_ref().unwrap();
    let n_total = (ndit * patterns.len()) as f64;
    let mut z = Vec::new();
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        for c in 0..NWAVE {
            let k = b * NWAVE + c;
            let s = (sc.flux0[i * NWAVE + c] * sc.flux0[j * NWAVE + c]).sqrt();
            let sigma_v = sigma / (n_total.sqrt() * s);
            let dv = e.vis[k] - sc.vis[k];
            assert!(
                dv.re.abs() < 5.0 * sigma_v && dv.im.abs() < 5.0 * sigma_v,
                "({b}, {c}): {dv} vs σ_V = {sigma_v:e}"
            );
            // Reported amplitude error (one quadrature): within 10 % (relative σ of a variance
            // estimated from 4000 DITs ≈ 1/√4000 ≈ 1.6 %).
            assert!(
                (e.vis_amp_err[k] / sigma_v - 1.0).abs() < 0.1,
                "reported {:e} vs {sigma_v:e}",
                e.vis_amp_err[k]
            );
            for cy in &res.cycles {
                let d = cy.vis[k] - sc.vis[k];
                z.push(d.re / cy.vis_amp_err[k]);
                z.push(d.im / cy.vis_amp_err[k]);
            }
        }
    }
    // 720 normalised residuals: RMS 1 with relative σ ≈ 1/√1440 ≈ 2.6 % (plus the errors'
    // own estimation noise from 200 DITs, ≈ 5 %): [0.85, 1.15] is > 2.5σ of the combination.
    let rms = (z.iter().map(|x| x * x).sum::<f64>() / z.len() as f64).sqrt();
    assert!((0.85..1.15).contains(&rms), "normalised RMS {rms}");
}

/// With the wavelengths, channel c is de-rotated by φ λ0/λ_c: a signal modulated that way is
/// recovered exactly, and the surviving fraction of the bias is |mean_k e^{−iφ_k λ0/λ_c}|:
/// |cos(πs/2)| for a baseline with phases {0, 0, −π, −π}, cos²(πs/2) for {0, −π, π, 0}.
#[test]
fn chromatic_derotation_and_bias_leak() {
    let lam0 = 2.2e-6;
    let lam = [2.0e-6, 2.2e-6, 2.4e-6];
    let mut sc = scene(0.0, 0.0);
    sc.scale = lam.map(|l| lam0 / l);
    sc.bias
        .iter_mut()
        .for_each(|b| *b = Complex64::new(0.0, 0.0));
    let mut acc = VisAccumulator::new(NWAVE, 1)
        .with_wavelengths(lam0, &lam)
        .unwrap();
    run(&sc, &mut acc, &[0, 1, 2, 3], 4, 8);
    let res = acc.finish();
    let e = res.exposure.as_ref().unwrap();
    for i in 0..N_BASE * NWAVE {
        assert_close(e.vis[i], sc.vis[i], 1e-12, "chromatic V");
    }
    for c in 0..NWAVE {
        let s = lam0 / lam[c];
        // Baseline 12: pattern phases 0, 0, −π, −π.
        let want12 = (PI * s / 2.0).cos().abs();
        assert!(
            (e.bias_leak[c] - want12).abs() < 1e-12,
            "{} vs {want12}",
            e.bias_leak[c]
        );
        // Baseline 23 (index 3): 0, −π, π, 0.
        let want23 = (PI * s / 2.0).cos().powi(2);
        assert!((e.bias_leak[3 * NWAVE + c] - want23).abs() < 1e-12);
    }
    assert!(VisAccumulator::new(NWAVE, 1)
        .with_wavelengths(lam0, &lam[..2])
        .is_err());
    assert!(VisAccumulator::new(NWAVE, 1)
        .with_wavelengths(-1.0, &lam)
        .is_err());
}

/// `items` encoded one after the other decode to themselves, and the first cut short of its
/// last value does not decode.
fn round_trips<T: PartialEq + std::fmt::Debug>(
    items: &[T],
    encode: fn(&T, &mut Vec<u8>),
    decode: fn(&mut &[u8]) -> Option<T>,
) {
    let mut bytes = vec![];
    for x in items {
        encode(x, &mut bytes);
    }
    let mut rest = &bytes[..];
    let back: Vec<T> = std::iter::from_fn(|| decode(&mut rest)).collect();
    assert!(rest.is_empty());
    assert_eq!(back, items);
    assert_eq!(decode(&mut &bytes[..bytes.len() / items.len() - 8]), None);
}

/// Taking the closed frames as they come (what replay does, to spill them to disk) leaves the
/// cycles and the exposure unchanged, and the exposure's pooled error — merged frame by frame —
/// equals the two-pass variance of all DITs of each pattern computed here from the Γ values.
#[test]
fn taking_frames_as_they_close_changes_nothing_and_pooling_is_exact() {
    let sc = scene(0.2, 25.0);
    // Uneven frames (7 DITs), 3 cycles and a broken one, with noise: the pooled variance has
    // within-frame and between-frame parts.
    let patterns = [0, 1, 2, 3, 0, 1, 2, 3, 2, 0, 1, 2, 3];
    let (ndit, seed) = (7, 11);
    let mut whole = VisAccumulator::new(NWAVE, 1);
    run(&sc, &mut whole, &patterns, ndit, seed);
    let whole = whole.finish();

    let mut streamed = VisAccumulator::new(NWAVE, 1);
    let mut taken = vec![];
    let mut taken_cycles = vec![];
    run_then(&sc, &mut streamed, &patterns, ndit, seed, &mut |acc| {
        taken.extend(acc.take_frames());
        taken_cycles.extend(acc.take_cycles());
    });
    let mut streamed = streamed.finish();
    taken.append(&mut streamed.frames);
    assert_eq!(taken, whole.frames);
    // The cycles taken as they come, and what is left at the end, are the whole run's; the
    // note on broken cycles counts the taken ones too.
    assert!(!taken_cycles.is_empty());
    taken_cycles.append(&mut streamed.cycles);
    assert_eq!(taken_cycles, whole.cycles);
    assert_eq!(streamed.notes, whole.notes);
    // With fewer cycles than a quarter of the frames, the note counts the cycles taken.
    let broken = [0, 1, 2, 3, 0, 0, 1, 2, 3, 3, 0, 1];
    let mut acc = VisAccumulator::new(NWAVE, 1);
    let mut n_taken = 0;
    run_then(&sc, &mut acc, &broken, ndit, seed, &mut |acc| {
        n_taken += acc.take_cycles().len()
    });
    assert_eq!(n_taken, 2);
    let notes = acc.finish().notes;
    assert!(
        notes
            .iter()
            .any(|n| n.starts_with("2 complete cycles of four patterns among 12 frames")),
        "{notes:?}"
    );
    // The scratch encoding gives the frames and cycles back bit for bit, and a cut one is
    // refused.
    round_trips(&taken_cycles, DebiasedVis::encode, DebiasedVis::decode);
    round_trips(&taken, FrameVis::encode, FrameVis::decode);
    assert_eq!(streamed.exposure, whole.exposure);
    assert_eq!(whole.cycles.len(), 3);

    // Two-pass variance of the mean per pattern, over every DIT of the pattern.
    let exposure = whole.exposure.expect("four patterns");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut per_pattern: Vec<Vec<Vec<Complex64>>> = vec![vec![]; 4];
    let mut d = 0;
    for &p in &patterns {
        let u = MODULATION_PATTERNS[p];
        for _ in 0..ndit {
            per_pattern[p].push(sc.gamma(d, &u, &mut rng));
            d += 1;
        }
    }
    for i in 0..N_BASE * NWAVE {
        // The exposure's Γ error: √(Σ_p Var(mean_p) / 16), Var(mean_p) = s²_p / n_p.
        let var_sum: f64 = per_pattern
            .iter()
            .map(|g| {
                let n = g.len() as f64;
                let m = g.iter().map(|x| x[i]).sum::<Complex64>() / n;
                g.iter().map(|x| (x[i] - m).norm_sqr()).sum::<f64>() / (n - 1.0) / n
            })
            .sum();
        let expect = (var_sum / 16.0).sqrt();
        let got = exposure.gamma_err[i];
        assert!(
            (got - expect).abs() < 1e-9 * expect,
            "Γ error {i}: {got} vs {expect}"
        );
    }
}

/// A (baseline, channel) the core left out of some DITs (its Γ exactly 0: the outputs left did
/// not measure it) has no visibility in those windows — NaN, hence flagged in OIFITS — rather
/// than one biased towards 0; the closures through it likewise; every other entry is
/// unchanged, to the last bit.
#[test]
fn a_left_out_channel_has_no_visibility_rather_than_a_biased_one() {
    let sc = scene(0.3, 0.0);
    let patterns = [0, 1, 2, 3];
    let (b_out, c_out) = (3, 1); // baseline 23, channel 1
    let i_out = b_out * NWAVE + c_out;
    let push_all = |zero_in_frame: Option<u64>| {
        let mut acc = VisAccumulator::new(NWAVE, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut d = 0;
        for (f, &p) in patterns.iter().enumerate() {
            let u = MODULATION_PATTERNS[p];
            for n in 0..10 {
                let mut g = sc.gamma(d, &u, &mut rng);
                if zero_in_frame == Some(f as u64) && n == 4 {
                    g[i_out] = Complex64::new(0.0, 0.0);
                }
                acc.push(
                    f as u64,
                    f as f64 * 0.5 + n as f64 * 0.001,
                    &g,
                    &sc.flux(d),
                    &u,
                    true,
                );
                d += 1;
            }
        }
        acc.finish()
    };
    let clean = push_all(None);
    let hit = push_all(Some(2));
    for (f, (a, b)) in clean.frames.iter().zip(&hit.frames).enumerate() {
        for i in 0..N_BASE * NWAVE {
            if f == 2 && i == i_out {
                assert!(b.vis_amp[i].is_nan() && b.vis2[i].is_nan(), "frame {f}");
            } else {
                assert_eq!(
                    a.vis_amp[i].to_bits(),
                    b.vis_amp[i].to_bits(),
                    "frame {f}, {i}"
                );
            }
        }
        for (t, tri) in TRIANGLE_BASELINES.iter().enumerate() {
            let k = t * NWAVE + c_out;
            let through = tri.contains(&b_out);
            assert_eq!(
                b.t3_phi[k].is_nan(),
                f == 2 && through,
                "frame {f}, triangle {t}"
            );
        }
    }
    // The cycle and the exposure average the frames: NaN there too, only there.
    for d in [&hit.cycles[0], hit.exposure.as_ref().unwrap()] {
        for i in 0..N_BASE * NWAVE {
            assert_eq!(d.vis_amp[i].is_nan(), i == i_out, "entry {i}");
        }
    }
}
