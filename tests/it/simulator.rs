//! The simulator: spectra, presets in closed loop against their truth.

use gravity_ft::geometry::{pistons_to_opd, wrap, N_BASE};
use gravity_ft::io::recording::decode_steps;
use gravity_ft::io::{FrameBlock, Opdc};
use gravity_ft::sim::scenario::{run, Scenario, SimConfig, Truth};
use std::f64::consts::PI;

pub struct SimRun {
    pub opdc: Opdc,
    pub truth: Truth,
}

/// Frames are not kept: the tests judge the loop from the OPDC table and the truth.
struct Discard;

impl gravity_ft::sim::scenario::FrameSink for Discard {
    fn frames(&mut self, _: &FrameBlock) -> Result<(), gravity_ft::io::IoError> {
        Ok(())
    }
}

pub fn simulate(scenario: Scenario, cfg: &SimConfig, seed: u64) -> SimRun {
    let (_h, _l, opdc, truth) =
        run(scenario, cfg, seed, 1, &mut Discard, &mut |_, _| {}).expect("simulate");
    SimRun { opdc, truth }
}

/// Residual OPD RMS (nm) per baseline from the truth: within each science frame (constant
/// modulation and search offsets) the residual phase minus its circular mean, skipping the
/// first `skip` DITs after each switch (the piezo's response to the modulation step).
pub fn residual_rms_nm(
    run: &SimRun,
    lambda0_um: f64,
    science_dit_s: f64,
    skip: usize,
) -> [f64; N_BASE] {
    let rad_per_um = 2.0 * PI / lambda0_um;
    let steps = run.opdc.steps.as_ref().unwrap();
    let n = run.truth.time_us.len();
    let mut sum = [0.0; N_BASE];
    let mut count = 0usize;
    let mut start = 0;
    while start < n {
        let frame = (run.truth.time_us[start] as f64 * 1e-6 / science_dit_s).floor();
        let mut end = start;
        while end < n && (run.truth.time_us[end] as f64 * 1e-6 / science_dit_s).floor() == frame {
            end += 1;
        }
        let lo = start + skip;
        if end > lo + 10 {
            for b in 0..N_BASE {
                let r: Vec<f64> = (lo..end)
                    .map(|k| {
                        let m = pistons_to_opd(&decode_steps(steps[k]))[b];
                        wrap(run.truth.opd_um[k][b] * rad_per_um - m)
                    })
                    .collect();
                let (s, c) = r
                    .iter()
                    .fold((0.0, 0.0), |(s, c), x| (s + x.sin(), c + x.cos()));
                let mean = s.atan2(c);
                sum[b] += r.iter().map(|x| wrap(x - mean).powi(2)).sum::<f64>();
            }
            count += end - lo;
        }
        start = end;
    }
    sum.map(|s| (s / count as f64).sqrt() / rad_per_um * 1e3)
}

#[test]
#[ignore]
fn explore_presets() {
    for name in ["at-good", "ut-vibrations", "bad-seeing", "faint"] {
        let mut cfg = SimConfig::preset(name).unwrap();
        cfg.duration_s = 10.0;
        let r = simulate(Scenario::Observation, &cfg, 1);
        let rms = residual_rms_nm(&r, 2.2, cfg.science_dit_s, 8);
        let tracking = r
            .opdc
            .state
            .as_ref()
            .unwrap()
            .iter()
            .filter(|&&s| s == 2)
            .count() as f64
            / r.truth.time_us.len() as f64;
        println!(
            "{name}: rms {:?} tracking {tracking}",
            rms.map(|x| x.round())
        );
    }
}

/// One-sided PSD (units²/Hz) at frequency `f` by averaging Hann-windowed DFTs of segments.
fn psd_at(x: &[f64], rate: f64, seg: usize, f: f64) -> f64 {
    let w: Vec<f64> = (0..seg)
        .map(|k| 0.5 - 0.5 * (2.0 * PI * k as f64 / seg as f64).cos())
        .collect();
    let norm: f64 = w.iter().map(|v| v * v).sum::<f64>() * rate;
    let mut acc = 0.0;
    let mut nseg = 0;
    let mut start = 0;
    while start + seg <= x.len() {
        let s = &x[start..start + seg];
        let mean = s.iter().sum::<f64>() / seg as f64;
        let (mut re, mut im) = (0.0, 0.0);
        for k in 0..seg {
            let ph = -2.0 * PI * f * k as f64 / rate;
            let v = (s[k] - mean) * w[k];
            re += v * ph.cos();
            im += v * ph.sin();
        }
        acc += 2.0 * (re * re + im * im) / norm;
        nseg += 1;
        start += seg / 2;
    }
    acc / nseg as f64
}

fn open_loop_opd(tau0_ms: f64, seconds: f64, seed: u64) -> Vec<f64> {
    use gravity_ft::sim::atmosphere::{Turbulence, TurbulenceConfig};
    use rand::SeedableRng;
    let cfg = TurbulenceConfig {
        tau0_ms,
        ..TurbulenceConfig::default()
    };
    let mut t = Turbulence::new(&cfg, 909.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..(seconds * 909.0) as usize)
        .map(|_| {
            let p = t.next(&mut rng);
            p[1] - p[0]
        })
        .collect()
}

/// DESIGN.md §6: at τ0 = 6 ms the open-loop OPD spectrum has a slope −2 ± 0.2 over 0.3–10 Hz and
/// 1 µm²/Hz (within a factor 2) at 1 Hz; its amplitude scales as τ0^(−5/3).
#[test]
fn open_loop_spectrum_slope_level_and_tau0_scaling() {
    let x = open_loop_opd(6.0, 600.0, 3);
    let freqs: Vec<f64> = (0..12)
        .map(|k| 0.3 * (10.0f64 / 0.3).powf(k as f64 / 11.0))
        .collect();
    let seg = 16384;
    let p: Vec<f64> = freqs.iter().map(|&f| psd_at(&x, 909.0, seg, f)).collect();
    // Least-squares slope in log-log.
    let lx: Vec<f64> = freqs.iter().map(|f| f.ln()).collect();
    let ly: Vec<f64> = p.iter().map(|v| v.ln()).collect();
    let mx = lx.iter().sum::<f64>() / lx.len() as f64;
    let my = ly.iter().sum::<f64>() / ly.len() as f64;
    let slope = lx
        .iter()
        .zip(&ly)
        .map(|(a, b)| (a - mx) * (b - my))
        .sum::<f64>()
        / lx.iter().map(|a| (a - mx).powi(2)).sum::<f64>();
    assert!((slope + 2.0).abs() < 0.2, "slope {slope}");
    let at1 = psd_at(&x, 909.0, seg, 1.0);
    assert!((0.5..2.0).contains(&at1), "PSD at 1 Hz: {at1} µm²/Hz");
    // τ0 = 3 ms: (3/6)^(−5/3) = 3.17 times more power, same noise realisation.
    let y = open_loop_opd(3.0, 600.0, 3);
    let ratio = psd_at(&y, 909.0, seg, 1.0) / at1;
    assert!(
        (ratio - 0.5f64.powf(-5.0 / 3.0)).abs() < 0.01,
        "τ0 scaling {ratio}"
    );
}

fn tracking_fraction(r: &SimRun) -> f64 {
    let s = r.opdc.state.as_ref().unwrap();
    s.iter().filter(|&&x| x == 2).count() as f64 / s.len() as f64
}

fn median_snr(r: &SimRun) -> f64 {
    let mut v: Vec<f64> = r
        .truth
        .snr
        .iter()
        .map(|s| s.iter().sum::<f64>() / 6.0)
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Closed-loop residuals of the presets against their truth (DESIGN.md §8, parameters fixed
/// from the paper's conditions in `docs/simulator.md`): at-good 50–150 nm, ut-vibrations
/// 180–320 nm, bad-seeing above 300 nm.
#[test]
fn preset_residuals_match_the_paper() {
    for (name, lo, hi) in [
        ("at-good", 50.0, 150.0),
        ("ut-vibrations", 180.0, 320.0),
        ("bad-seeing", 300.0, 1e9),
    ] {
        let cfg = SimConfig::preset(name).unwrap();
        let r = simulate(Scenario::Observation, &cfg, 11);
        assert_eq!(tracking_fraction(&r), 1.0, "{name} left TRACKING");
        let rms = residual_rms_nm(&r, 2.2, cfg.science_dit_s, 8);
        for (b, x) in rms.iter().enumerate() {
            assert!(
                (lo..hi).contains(x),
                "{name}: baseline {b} residual {x:.0} nm not in [{lo}, {hi}]"
            );
        }
    }
}

/// `faint` (S/N ≈ 3 per DIT) stays TRACKING at least 80 % of the time and never loses lock.
#[test]
fn faint_keeps_tracking() {
    let cfg = SimConfig::preset("faint").unwrap();
    let r = simulate(Scenario::Observation, &cfg, 5);
    let snr = median_snr(&r);
    assert!(
        (2.0..4.5).contains(&snr),
        "faint preset gives S/N {snr} per DIT, not ≈ 3"
    );
    assert!(
        tracking_fraction(&r) >= 0.8,
        "tracking {}",
        tracking_fraction(&r)
    );
    let states = r.opdc.state.as_ref().unwrap();
    let first = states.iter().position(|&s| s == 2).unwrap();
    assert!(
        states[first..].iter().all(|&s| s == 2),
        "lost lock after acquisition"
    );
}

/// Beam 2 dark for 3 s (Fig. "fig:loss"): its three baselines drop at once, SEARCHING 1 s
/// (± 1 DIT) after the rank drop, TRACKING again after the flux returns.
#[test]
fn telescope_loss_preset() {
    let cfg = SimConfig::preset("telescope-loss").unwrap();
    let r = simulate(Scenario::Observation, &cfg, 8);
    let bs = r.opdc.baseline_state.as_ref().unwrap();
    let st = r.opdc.state.as_ref().unwrap();
    let tracked = |k: usize, b: usize| bs[k] & (1 << (4 + b)) != 0;
    let beam2 = [0usize, 3, 4];
    let drop = (0..bs.len())
        .find(|&k| beam2.iter().any(|&b| !tracked(k, b)))
        .expect("drop");
    for &b in &beam2 {
        assert!(
            !tracked(drop, b),
            "baseline {b} did not drop with the others"
        );
    }
    let t_drop = r.truth.time_us[drop] as f64 * 1e-6;
    // Drop-out times count from the acquisition start, like TIME.
    assert!((t_drop - 4.0).abs() < 0.01, "dropped at {t_drop} s");
    let searching = (drop..st.len()).find(|&k| st[k] == 1).expect("SEARCHING");
    let delay = searching - drop;
    assert!(
        (908..=910).contains(&delay),
        "SEARCHING {delay} DIT after the drop"
    );
    let back = (drop..st.len())
        .find(|&k| r.truth.flux[k][1] > 0.0)
        .unwrap();
    assert!(st[back..].contains(&2), "never TRACKING again");
    assert_eq!(*st.last().unwrap(), 2);
}

/// `binary`: the tracked phases follow the reference vectors — the closure phases of the object
/// are kept (the residual against Ref_Φ stays small) and there are no fringe jumps.
#[test]
fn binary_keeps_closure_phases() {
    let cfg = SimConfig::preset("binary").unwrap();
    let r = simulate(Scenario::Observation, &cfg, 4);
    // The object's closure phases at the channel-averaged wavelength are non-zero.
    let vis = &r.truth.visibility;
    let mean_vis: Vec<num_complex::Complex64> = (0..6)
        .map(|b| (0..6).map(|j| vis[j * 6 + b]).sum())
        .collect();
    let phases: [f64; 6] = std::array::from_fn(|b| mean_vis[b].arg());
    let closures = gravity_ft::geometry::closures(&phases);
    assert!(
        closures.iter().any(|c| c.abs() > 0.1),
        "binary closures {closures:?} too small to test"
    );
    assert_eq!(tracking_fraction(&r), 1.0);
    // Closure phases kept: the core's Θ^PD equals the object's (channel-averaged) closures.
    let last = r.truth.theta_pd.last().unwrap();
    for t in 0..4 {
        assert!(
            wrap(last[t] - closures[t]).abs() < 0.1,
            "triangle {t}: Θ {} vs object {}",
            last[t],
            closures[t]
        );
    }
    // The tracked phases follow Ref_Φ: OPD + object phase − modulation − Ref_Φ is a constant
    // within each science frame up to the residual.
    let rad_per_um = 2.0 * PI / 2.2;
    let steps = r.opdc.steps.as_ref().unwrap();
    let n = r.truth.time_us.len();
    let mut sq = [0.0; 6];
    let mut count = 0;
    for chunk in (0..n).collect::<Vec<_>>().chunks(454) {
        let lo = chunk[0] + 10;
        let hi = *chunk.last().unwrap();
        if hi <= lo + 10 {
            continue;
        }
        for b in 0..6 {
            let e: Vec<f64> = (lo..hi)
                .map(|k| {
                    wrap(
                        r.truth.opd_um[k][b] * rad_per_um + phases[b]
                            - pistons_to_opd(&decode_steps(steps[k]))[b]
                            - r.truth.ref_phi[k][b],
                    )
                })
                .collect();
            let (s, c) = e
                .iter()
                .fold((0.0, 0.0), |(s, c), x| (s + x.sin(), c + x.cos()));
            let m = s.atan2(c);
            sq[b] += e.iter().map(|x| wrap(x - m).powi(2)).sum::<f64>();
        }
        count += hi - lo;
    }
    for b in 0..6 {
        let rms_nm = (sq[b] / count as f64).sqrt() / rad_per_um * 1e3;
        assert!(
            rms_nm < 200.0,
            "baseline {b}: residual against Ref_Φ {rms_nm:.0} nm"
        );
    }
    // No fringe jumps: after acquisition the group-delay command never moves by 2π.
    let settled = 2 * 909;
    for k in settled..n {
        assert_eq!(
            r.truth.u_gd[k], r.truth.u_gd[settled],
            "u_GD jumped at DIT {k}"
        );
    }
}

/// Where tracking is lost as the S/N per DIT falls: between 1.2 and 2.5 with the default
/// thresholds (paper: ≈ 1.5). Each point acquires on a bright warm-up, then records 8 s at its
/// flux; its S/N is the expected S/N per DIT of that flux from the photon budget (the
/// estimator's own value collapses once the fringes are lost and moving).
#[test]
fn snr_sweep_finds_the_tracking_limit() {
    let mut points = vec![];
    for photons in [10.0, 14.0, 18.0, 21.0, 24.0, 27.0, 30.0, 36.0, 44.0] {
        let mut cfg = SimConfig::preset("faint").unwrap();
        cfg.photons_per_dit = photons;
        cfg.duration_s = 8.0;
        cfg.warmup_s = 2.0;
        cfg.warmup_photons_per_dit = Some(2000.0);
        // The step from the bright warm-up would flag all four telescopes lost (flux below a
        // quarter of its 1 s average): that detector is not what this sweep measures.
        cfg.core.telescope_loss.fraction = 0.0;
        let expected_snr = 1.0 / gravity_ft::sim::scenario::kalman_variances(&cfg).1.sqrt();
        let r = simulate(Scenario::Observation, &cfg, 17);
        points.push((expected_snr, tracking_fraction(&r), median_snr(&r)));
    }
    println!("(expected S/N per DIT, tracking ratio, median estimated S/N): {points:?}");
    // The curve as a plot (docs/img/snr_sweep.png is a copy of this file).
    let png = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("snr_sweep.png");
    let mut chart = gravity_ft::plot::LineChart::new(
        "Tracking ratio vs S/N per DIT (faint preset, snr_gd = 2, snr_pd = 1.5)",
        "expected S/N per DIT",
        "fraction of DITs in TRACKING",
    );
    chart.series.push(gravity_ft::plot::Series {
        label: "tracking ratio".into(),
        points: points.iter().map(|p| (p.0, p.1)).collect(),
    });
    chart.h_lines.push((0.5, "50 %".into()));
    chart.write_png(&png).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 5_000);
    println!("plot: {}", png.display());
    let limit = points
        .windows(2)
        .find(|w| w[0].1 < 0.5 && w[1].1 >= 0.5)
        .map(|w| 0.5 * (w[0].0 + w[1].0))
        .expect("tracking never crosses 50 % in the sweep");
    assert!(
        (1.2..2.5).contains(&limit),
        "tracking lost at S/N {limit} per DIT"
    );
}

/// The three frame rates of the instrument close the loop (σ_sky and n_DIT follow the rate).
#[test]
fn closed_loop_at_303_and_97_hz() {
    for rate in [303.0, 97.0] {
        let mut cfg = SimConfig::preset("at-good").unwrap();
        cfg.rate_hz = rate;
        cfg.core.rate_hz = rate;
        cfg.duration_s = 10.0;
        cfg.warmup_s = 3.0;
        let r = simulate(Scenario::Observation, &cfg, 3);
        assert!(
            tracking_fraction(&r) > 0.99,
            "{rate} Hz: tracking {}",
            tracking_fraction(&r)
        );
        assert_eq!(r.truth.time_us.len(), (10.0 * rate) as usize);
        assert_eq!(r.truth.pd_n_dit, 2, "n_DIT at {rate} Hz");
    }
}
