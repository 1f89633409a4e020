//! The time-varying Kalman phase-delay controller (`pd.controller = "time_varying"`) and the
//! closed-loop re-run of `replay --controller` on a reconstructed disturbance.

use crate::harness::{Loop, RandomWalk};
use gravity_ft::analysis::rerun::{rerun, rerun_all, Controller, RerunError, RerunInput};
use gravity_ft::config::{CoreConfig, PdController, AR_ORDER};
use gravity_ft::geometry::{pistons_to_opd, wrap, N_BASE, N_TEL};
use gravity_ft::ident::ar::{companion, random_walk, v_from_p};
use gravity_ft::ident::atmosphere_fit::{fit_atmosphere, AtmosphereFitConfig};
use gravity_ft::ident::riccati::kalman_gain_ar;
use gravity_ft::instrument::Instrument;
use gravity_ft::io::FrameBlock;
use gravity_ft::rt::pd::{filtered_from_prediction, kalman_covariance_step, Covariance};
use gravity_ft::rt::{Core, CoreError, CoreState, Frame, Telemetry, TrackState};
use gravity_ft::sim::atmosphere::{Turbulence, VibrationLine, Vibrations};
use gravity_ft::sim::scenario::{kalman_variances, run, simulated_instrument, Scenario, SimConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

fn arr(v: &[f64]) -> [f64; AR_ORDER] {
    std::array::from_fn(|i| v[i])
}

fn diag(x: f64) -> Covariance {
    std::array::from_fn(|i| std::array::from_fn(|j| if i == j { x } else { 0.0 }))
}

/// An integrated AR(2) resonance: `ΔΦ` rings at `f_hz` with pole radius `rho` (29 p's, 27 zeros).
fn resonant_v(f_hz: f64, rho: f64, rate: f64) -> [f64; AR_ORDER] {
    let mut p = vec![0.0; AR_ORDER - 1];
    p[0] = 2.0 * rho * (2.0 * PI * f_hz / rate).cos();
    p[1] = -rho * rho;
    arr(&v_from_p(&p))
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// With a constant σ_w² the Riccati difference equation converges to the algebraic one: from
/// `Σ = σ_v² I` the time-varying gain reaches the gain of `kalman_gain_ar` (independent solver:
/// structure-preserving doubling) to 1e-9, and its prediction covariance Σ∞ to 1e-8.
#[test]
fn time_varying_gain_converges_to_the_asymptotic_gain() {
    let cases: [([f64; AR_ORDER], f64, f64); 4] = [
        (arr(&random_walk(AR_ORDER)), 0.05, 0.1),
        (arr(&random_walk(AR_ORDER)), 1e-3, 0.5),
        (resonant_v(45.0, 0.98, 909.0), 0.02, 0.05),
        (resonant_v(18.0, 0.9, 909.0), 0.01, 0.3),
    ];
    for (i, (v, q, r)) in cases.iter().enumerate() {
        let sol = kalman_gain_ar(v, *q, *r).unwrap();
        let mut s = diag(*q);
        let mut g = [0.0; AR_ORDER];
        let mut converged = None;
        for n in 0..200_000 {
            kalman_covariance_step(&mut s, v, *q, *r, &mut g);
            if max_abs_diff(&g, &sol.gain) < 1e-9 {
                converged = Some(n);
                break;
            }
        }
        println!("case {i}: gain within 1e-9 after {converged:?} DITs");
        assert!(converged.is_some(), "case {i} did not converge");
        // A few more DITs stay there, and the prediction covariance is Σ∞.
        for _ in 0..100 {
            kalman_covariance_step(&mut s, v, *q, *r, &mut g);
        }
        assert!(max_abs_diff(&g, &sol.gain) < 1e-9);
        let mut pred = s;
        let mut g0 = [1.0; AR_ORDER];
        kalman_covariance_step(&mut pred, v, *q, f64::INFINITY, &mut g0);
        assert_eq!(g0, [0.0; AR_ORDER], "no update without a measurement");
        let scale = sol.sigma[(0, 0)];
        for a in 0..AR_ORDER {
            for b in 0..AR_ORDER {
                assert!(
                    (pred[a][b] - sol.sigma[(a, b)]).abs() <= 1e-8 * scale,
                    "case {i} Σ[{a}][{b}] {} vs {}",
                    pred[a][b],
                    sol.sigma[(a, b)]
                );
            }
        }
        // Started from the filtered asymptotic covariance (what the core does), the gain is the
        // asymptotic one from the first DIT.
        let sigma_inf: Covariance =
            std::array::from_fn(|a| std::array::from_fn(|b| sol.sigma[(a, b)]));
        let mut s0 = filtered_from_prediction(&sigma_inf, *r);
        kalman_covariance_step(&mut s0, v, *q, *r, &mut g);
        assert!(max_abs_diff(&g, &sol.gain) < 1e-9, "case {i}: first DIT");
    }
}

/// Random walk of order 30: the first column of the covariance follows the scalar Riccati
/// recursion `p⁻ = p + q`, `K₀ = p⁻/(p⁻ + r_n)`, `p = (1 − K₀) p⁻`, and the delayed states'
/// gains are `K_k(n) = f_{k−1}(n−1)/(p⁻ + r_n)` with `f_k(n) = f_{k−1}(n−1)(1 − K₀(n))` — a
/// closed form computed here independently of the 30 × 30 code. While the S/N drops
/// (r = 0.05 → 2 rad²) the gain shrinks; DITs without a measurement (r = ∞) give gain 0; after
/// the drop the gain recovers to the asymptotic one.
#[test]
fn time_varying_gain_follows_the_scalar_riccati_recursion_through_an_snr_drop() {
    let v = arr(&random_walk(AR_ORDER));
    let q = 0.01;
    let r_of = |n: usize| match n {
        300..400 => 2.0,
        500..505 => f64::INFINITY,
        _ => 0.05,
    };
    let mut s = diag(q);
    let mut g = [0.0; AR_ORDER];
    // Closed form: f_k = Σ[k][0] of the filtered covariance, from Σ = q I.
    let mut f = [0.0; AR_ORDER];
    f[0] = q;
    let mut gains0 = vec![];
    for n in 1..=1200 {
        let r = r_of(n);
        kalman_covariance_step(&mut s, &v, q, r, &mut g);
        let pm = f[0] + q;
        let mut expect = [0.0; AR_ORDER];
        let mut next = [0.0; AR_ORDER];
        if r.is_finite() {
            let sn = pm + r;
            let k0 = pm / sn;
            expect[0] = k0;
            next[0] = pm * (1.0 - k0);
            for k in 1..AR_ORDER {
                expect[k] = f[k - 1] / sn;
                next[k] = f[k - 1] * (1.0 - k0);
            }
        } else {
            next[0] = pm;
            next[1..].copy_from_slice(&f[..AR_ORDER - 1]);
        }
        f = next;
        assert!(
            max_abs_diff(&g, &expect) <= 1e-12,
            "DIT {n}: {:?} vs {:?}",
            &g[..3],
            &expect[..3]
        );
        gains0.push(g[0]);
    }
    let before = gains0[298];
    let during = gains0[398];
    let after = gains0[1199];
    let sigma = 0.5 * (q + (q * q + 4.0 * q * 0.05).sqrt());
    let k_asym = sigma / (sigma + 0.05);
    let sigma_low = 0.5 * (q + (q * q + 4.0 * q * 2.0).sqrt());
    let k_low = sigma_low / (sigma_low + 2.0);
    println!(
        "gain before {before:.4}, during {during:.4} (asymptotic {k_low:.4}), after {after:.4}"
    );
    assert!((before - k_asym).abs() < 1e-9);
    assert!(during < 0.5 * before && (during - k_low).abs() < 1e-3);
    assert_eq!(gains0[501], 0.0);
    assert!((after - k_asym).abs() < 1e-9);
    let asym = kalman_gain_ar(&v, q, 0.05).unwrap();
    assert!(max_abs_diff(&g, &asym.gain) < 1e-9);
}

/// The companion-structure propagation and the Joseph update against the dense matrix products
/// (faer), for a random AR(30) and a varying σ_w²; Σ stays exactly symmetric.
#[test]
fn companion_propagation_matches_dense_products() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let p: Vec<f64> = (0..AR_ORDER - 1)
        .map(|_| rng.random_range(-0.08..0.08))
        .collect();
    let v = arr(&v_from_p(&p));
    let a = companion(&v);
    let n = AR_ORDER;
    let b = faer::Mat::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    let start = &b * b.transpose() + faer::Mat::<f64>::identity(n, n);
    let mut dense = start.clone();
    let mut s: Covariance = std::array::from_fn(|i| std::array::from_fn(|j| start[(i, j)]));
    let q = 0.3;
    let mut g = [0.0; AR_ORDER];
    for step in 0..60 {
        let r = if step % 7 == 3 {
            f64::INFINITY
        } else {
            10f64.powf(rng.random_range(-2.0..1.0))
        };
        kalman_covariance_step(&mut s, &v, q, r, &mut g);
        let mut pm = &a * &dense * a.transpose();
        pm[(0, 0)] += q;
        if r.is_finite() {
            let sn = pm[(0, 0)] + r;
            let k = faer::Mat::from_fn(n, 1, |i, _| pm[(i, 0)] / sn);
            let m = faer::Mat::from_fn(n, n, |i, j| {
                (if i == j { 1.0 } else { 0.0 }) - if j == 0 { k[(i, 0)] } else { 0.0 }
            });
            dense = &m * &pm * m.transpose() + &k * k.transpose() * faer::Scale(r);
            assert!(max_abs_diff(&g, &(0..n).map(|i| k[(i, 0)]).collect::<Vec<_>>()) < 1e-12);
        } else {
            dense = pm;
            assert_eq!(g, [0.0; AR_ORDER]);
        }
        let scale = dense.norm_max();
        for i in 0..n {
            for j in 0..n {
                assert_eq!(s[i][j], s[j][i], "Σ not symmetric at step {step}");
                assert!(
                    (s[i][j] - dense[(i, j)]).abs() <= 1e-12 * scale,
                    "step {step} ({i},{j}): {} vs {}",
                    s[i][j],
                    dense[(i, j)]
                );
            }
        }
    }
}

/// The default controller's TOML is what it was before the field existed (no `controller` key,
/// so products embedding it are unchanged), an old `[pd]` table without it reads as asymptotic,
/// the time-varying one round-trips, and explicit gains with it are rejected.
#[test]
fn controller_field_in_the_configuration() {
    let d = CoreConfig::default();
    assert_eq!(d.pd.controller, PdController::Asymptotic);
    assert!(!d.to_toml().contains("controller"));
    let old =
        CoreConfig::from_toml("[pd]\nenabled = true\nsigma_w2 = [0.2, 0.2, 0.2, 0.2, 0.2, 0.2]\n")
            .unwrap();
    assert_eq!(old.pd.controller, PdController::Asymptotic);
    let mut tv = CoreConfig::default();
    tv.pd.controller = PdController::TimeVarying;
    let text = tv.to_toml();
    assert!(text.contains("controller = \"time_varying\""), "{text}");
    assert_eq!(CoreConfig::from_toml(&text).unwrap(), tv);
    tv.pd.kalman_gain = Some(vec![vec![0.1; AR_ORDER]; N_BASE]);
    assert_eq!(tv.validate().unwrap_err().field, "pd.kalman_gain");
    let e = CoreConfig::from_toml("[pd]\ncontroller = \"adaptive\"\n").unwrap_err();
    assert_eq!(e.field, "(toml)");
}

fn tv_config() -> CoreConfig {
    let mut cfg = CoreConfig::default();
    cfg.pd.controller = PdController::TimeVarying;
    cfg.pd.sigma_v2 = [2e-3; N_BASE];
    cfg.pd.sigma_w2 = [0.02; N_BASE];
    cfg
}

/// A core with the time-varying controller tracks; its snapshot (with the 6 × 30 × 30
/// covariances) survives TOML and restores into a fresh core that then issues the same commands
/// bit for bit; snapshots do not cross controllers.
#[test]
fn time_varying_snapshot_restore_round_trip() {
    let cfg = tv_config();
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut lp = Loop::new(cfg.clone(), inst.clone(), 5, true);
    let mut atm = RandomWalk::new([0.0, 0.4, -0.3, 0.2], 0.02, 6);
    let flux = [600.0; N_TEL];
    for _ in 0..2500 {
        let a = atm.next();
        lp.step(&a, &flux);
    }
    assert_eq!(lp.core.track_state(), TrackState::Tracking);
    let snap = lp.core.snapshot();
    let tv = snap.pd.time_varying.as_ref().expect("time-varying state");
    // The measured Var Φ (≈ 0.03 rad² here) is not the configured 0.02: Σ has moved off Σ₀.
    let fresh = Core::new(cfg.clone(), &inst).unwrap().snapshot();
    let tv0 = fresh.pd.time_varying.as_ref().unwrap();
    assert_ne!(tv.sigma[0][0][0], tv0.sigma[0][0][0]);
    assert!(tv.gain.iter().flatten().all(|g| g.is_finite()));
    let text = toml::to_string(&snap).unwrap();
    let back: CoreState = toml::from_str(&text).unwrap();
    assert_eq!(back, snap);

    let mut recorded: Vec<(f64, Vec<f32>, Telemetry)> = vec![];
    for _ in 0..1500 {
        let t = lp.time();
        let a = atm.next();
        let s = lp.step(&a, &flux);
        recorded.push((t, lp.pixels.clone(), s.tm));
    }
    let mut restored = Core::new(cfg.clone(), &inst).unwrap();
    restored.restore(back).unwrap();
    for (t, px, tm) in &recorded {
        let got = restored
            .step(&Frame {
                time_s: *t,
                pixels: px,
            })
            .unwrap();
        assert_eq!(&got, tm);
    }
    assert_eq!(restored.snapshot(), lp.core.snapshot());

    let mut asym = Core::new(CoreConfig::default(), &inst).unwrap();
    assert!(matches!(
        asym.restore(snap.clone()),
        Err(CoreError::Snapshot(m)) if m.contains("time-varying")
    ));
    let mut tv_core = Core::new(cfg, &inst).unwrap();
    let plain = Core::new(CoreConfig::default(), &inst).unwrap().snapshot();
    assert!(matches!(
        tv_core.restore(plain),
        Err(CoreError::Snapshot(_))
    ));
}

/// RMS (nm) of the harness residual over the tracked DITs.
fn tracked_rms_nm(opd_rad: &[[f64; N_BASE]], tms: &[Telemetry]) -> [f64; N_BASE] {
    let mut sum = [0.0; N_BASE];
    let mut count = [0usize; N_BASE];
    for (o, tm) in opd_rad.iter().zip(tms) {
        if tm.state != TrackState::Tracking {
            continue;
        }
        let set = pistons_to_opd(&std::array::from_fn(|t| tm.u_mod[t] + tm.u_search[t]));
        for b in 0..N_BASE {
            if tm.weights[b] > 0.0 {
                sum[b] += wrap(o[b] - set[b] - tm.ref_phi[b]).powi(2);
                count[b] += 1;
            }
        }
    }
    std::array::from_fn(|b| (sum[b] / count[b] as f64).sqrt() * 2.2 / (2.0 * PI) * 1e3)
}

/// `rerun` with the default controller reproduces a direct closed-loop simulation of the same
/// disturbance: the simulator's at-good run (its own instrument, injection, smearing, noise) is
/// replayed through a core restored at its first recorded frame to get the telemetry the real
/// fringe tracker records (flux in ADU, commands), the true residual is computed from its truth,
/// and the re-run — from scratch, on `M·(true pistons)` with the measured flux and another noise
/// seed — reaches the same RMS within 10 % per baseline.
#[test]
fn rerun_default_reproduces_the_direct_simulation() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 15.0;
    cfg.photons_per_dit = 400.0;
    let mut frames: Vec<FrameBlock> = vec![];
    let (_h, _l, _opdc, truth) = run(
        Scenario::Observation,
        &cfg,
        3,
        1,
        &mut frames,
        &mut |_, _| {},
    )
    .unwrap();
    let core_cfg = CoreConfig::from_toml(&truth.core_config_toml).unwrap();
    let inst: Instrument = truth.instrument.clone();
    let mut core = Core::new(core_cfg.clone(), &inst).unwrap();
    core.restore(toml::from_str(&truth.core_state_toml).unwrap())
        .unwrap();
    let npix = inst.npix();
    let mut tms = vec![];
    for block in &frames {
        for i in 0..block.len() {
            tms.push(
                core.step(&Frame {
                    time_s: block.time_us[i] as f64 * 1e-6,
                    pixels: block.frame(i, npix),
                })
                .unwrap(),
            );
        }
    }
    let n = tms.len();
    assert_eq!(n, truth.time_us.len());
    // The replayed core is the simulation's: its Ref_Φ is the recorded one.
    assert_eq!(tms[n - 1].ref_phi, truth.ref_phi[n - 1]);
    let rad_per_um = 2.0 * PI / 2.2;
    let opd: Vec<[f64; N_BASE]> = truth
        .opd_um
        .iter()
        .map(|o| o.map(|x| x * rad_per_um))
        .collect();
    let direct = tracked_rms_nm(&opd, &tms);

    // Measured flux (ADU) is γ × photons: the unit the re-run converts back.
    let mut ratios: Vec<f64> = tms
        .iter()
        .zip(&truth.flux)
        .map(|(tm, f)| tm.flux[0] / (inst.gain_adu_per_e * f[0]))
        .collect();
    ratios.sort_by(f64::total_cmp);
    let median_ratio = ratios[n / 2];
    assert!(
        (median_ratio - 1.0).abs() < 0.02,
        "flux ratio {median_ratio}"
    );

    let mut pol: Vec<[f64; N_BASE]> = truth.atmosphere_um.iter().map(pistons_to_opd).collect();
    for k in 100..110 {
        pol[k][0] = f64::NAN;
    }
    let mut flux: Vec<[f64; N_TEL]> = tms.iter().map(|t| t.flux).collect();
    flux[200][3] = f64::NAN;
    let time: Vec<f64> = truth.time_us.iter().map(|&t| t as f64 * 1e-6).collect();
    let input = RerunInput {
        pol_um: &pol,
        flux: &flux,
        time_s: &time,
        instrument: &inst,
        config: &core_cfg,
        seed: 77,
    };
    let r = rerun(&input, &Controller::Default).unwrap();
    println!("direct {direct:.1?} nm");
    println!(
        "rerun  {:.1?} nm, noise-subtracted {:.1?}, measured {:.1?}, tracking {:.3?}, acquisition {} DIT, closure {:.3?} nm",
        r.rms_nm, r.rms_nm_noise_subtracted, r.rms_nm_measured, r.tracking_ratio, r.acquisition_dits, r.closure_rms_nm
    );
    assert_eq!(r.controller, "default");
    assert_eq!(r.n_dit, n);
    assert_eq!(r.filled_pol, [10, 0, 0, 0, 0, 0]);
    assert_eq!(r.filled_flux, 1);
    assert_eq!(r.sigma_w2, core_cfg.pd.sigma_w2);
    // M·(pistons) is closure-consistent: the only inconsistency is the held NaN samples of
    // baseline 12, δ = held − true, of which (I − M M†) leaves δ/2 on 12, δ/4 on the four
    // baselines sharing a telescope with it and 0 on 34.
    let true_pol: Vec<[f64; N_BASE]> = truth.atmosphere_um.iter().map(pistons_to_opd).collect();
    let d2: f64 = (100..110)
        .map(|k| (true_pol[99][0] - true_pol[k][0]).powi(2))
        .sum::<f64>()
        / n as f64;
    let expect = [0.5, 0.25, 0.25, 0.25, 0.25, 0.0].map(|f: f64| f * d2.sqrt() * 1e3);
    for b in 0..N_BASE {
        assert!(
            (r.closure_rms_nm[b] - expect[b]).abs() <= 1e-9 + 1e-9 * expect[b],
            "closure {:?} vs {expect:?}",
            r.closure_rms_nm
        );
    }
    assert!(r.acquisition_dits > 0 && r.acquisition_dits < n / 5);
    for b in 0..N_BASE {
        assert!(
            r.tracking_ratio[b] > 0.95,
            "tracking {:?}",
            r.tracking_ratio
        );
        assert!(
            (r.rms_nm[b] / direct[b] - 1.0).abs() < 0.10,
            "baseline {b}: rerun {:.1} nm vs direct {:.1} nm",
            r.rms_nm[b],
            direct[b]
        );
    }
}

/// Open-loop OPD (µm per baseline) of the simulator's turbulence and vibrations.
fn disturbance(cfg: &SimConfig, seconds: f64, seed: u64) -> Vec<[f64; N_BASE]> {
    let n = (seconds * cfg.rate_hz) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut turb = Turbulence::new(&cfg.turbulence, cfg.rate_hz);
    let mut vib = Vibrations::new(&cfg.vibrations, cfg.rate_hz);
    (0..n)
        .map(|_| {
            let a = turb.next(&mut rng);
            let v = vib.next(&mut rng);
            pistons_to_opd(&std::array::from_fn(|t| a[t] + v[t]))
        })
        .collect()
}

/// The core configuration the simulator would run: the random walk tuned to the conditions.
fn sim_core_config(cfg: &SimConfig) -> CoreConfig {
    let mut c = cfg.core.clone();
    c.rate_hz = cfg.rate_hz;
    c.pixels.excess_noise_f2 = cfg.detector.excess_noise_f2;
    let (v2, w2) = kalman_variances(cfg);
    c.pd.sigma_v2 = [v2; N_BASE];
    c.pd.sigma_w2 = [w2; N_BASE];
    c
}

/// AR(30) fitted on the POL (µm → rad), as `fit-atmosphere` does on replay's `pol.parquet`.
fn fitted(pol: &[[f64; N_BASE]], rate: f64, noise_var: f64) -> (Vec<Vec<f64>>, Vec<f64>) {
    let k = 2.0 * PI / 2.2;
    let time: Vec<f64> = (0..pol.len()).map(|i| i as f64 / rate).collect();
    let phases: [Vec<f64>; N_BASE] =
        std::array::from_fn(|b| pol.iter().map(|p| p[b] * k).collect());
    let fit = fit_atmosphere(
        &time,
        &phases,
        None,
        &AtmosphereFitConfig {
            window_s: 0.0,
            noise_var: Some(noise_var),
            ..Default::default()
        },
    )
    .unwrap();
    (
        fit.rows.iter().map(|r| r.v.clone()).collect(),
        fit.rows.iter().map(|r| r.sigma2).collect(),
    )
}

fn mean(x: &[f64; N_BASE]) -> f64 {
    x.iter().sum::<f64>() / N_BASE as f64
}

/// On an atmosphere with a vibration line (τ0 = 4 ms, 45 Hz line of 40 nm per telescope, 300
/// photons per telescope and DIT), the AR(30) model fitted on the POL with its asymptotic gain
/// re-runs to a residual at least 10 % below the random walk the replay ran with (measured:
/// 174 nm against 220 nm; predicting the noiseless disturbance open loop through the piezo
/// taps, the same models reach 150 nm and the random walk 198 nm).
///
/// This test failed (261 nm against 220 nm, baselines 12 and 13 at 285 and 340 nm) until the
/// phase-delay states were kept closure-consistent: with six different fitted models the part of
/// the states outside the OPDs of pistons, which `I_PD⁶` never corrects, drifted until the
/// innovations wrapped (`src/rt/pd.rs`, "Closure consistency"). The same six models made
/// identical gave 174 nm before the change, which located the cause.
#[test]
fn rerun_fitted_model_beats_the_random_walk() {
    let mut cfg = SimConfig::default();
    cfg.turbulence.tau0_ms = 4.0;
    cfg.vibrations = vec![VibrationLine {
        frequency_hz: 45.0,
        rms_nm: 40.0,
        width_hz: 1.0,
    }];
    cfg.photons_per_dit = 300.0;
    let pol = disturbance(&cfg, 30.0, 11);
    let n = pol.len();
    let core_cfg = sim_core_config(&cfg);
    let inst = simulated_instrument(&cfg, 1);
    let flux = vec![[cfg.photons() * inst.gain_adu_per_e; N_TEL]; n];
    let time: Vec<f64> = (0..n).map(|i| i as f64 / cfg.rate_hz).collect();
    let (v, sigma_v2) = fitted(&pol, cfg.rate_hz, core_cfg.pd.sigma_w2[0]);
    let input = RerunInput {
        pol_um: &pol,
        flux: &flux,
        time_s: &time,
        instrument: &inst,
        config: &core_cfg,
        seed: 5,
    };
    let res = rerun_all(
        &input,
        &[
            Controller::Default,
            Controller::RecordedModel { v, sigma_v2 },
        ],
    )
    .unwrap();
    for r in &res {
        println!(
            "{}: {:.1?} nm (mean {:.1}), noise-subtracted {:.1?}, σ_w² {:.3?}, tracking {:.3?}",
            r.controller,
            r.rms_nm,
            mean(&r.rms_nm),
            r.rms_nm_noise_subtracted,
            r.sigma_w2,
            r.tracking_ratio
        );
    }
    assert_eq!(res[1].controller, "recorded-model");
    // The fitted model's Riccati uses the default re-run's median Var Φ.
    assert_eq!(res[1].sigma_w2, res[0].median_var_phi);
    assert!(
        mean(&res[1].rms_nm) < 0.9 * mean(&res[0].rms_nm),
        "fitted {:.1} nm vs random walk {:.1} nm",
        mean(&res[1].rms_nm),
        mean(&res[0].rms_nm)
    );
}

/// With the S/N varying strongly over the run (the flux of all beams at 30 % for 1.5 s every 3 s:
/// Var Φ changes by ≈ 3.5×, Eq. "eq:varPhi" with 300 and 90 photons), the time-varying Kalman
/// filter, which uses each DIT's Var Φ, reaches a residual smaller than or equal to the
/// asymptotic filter of the same model, whose gain is fixed at the median Var Φ.
///
/// (At 25 % the drop sits exactly on the telescope-loss threshold k = 0.25 and the loss flags
/// flap: `time_varying_kalman_through_flapping_loss_flags`.)
#[test]
fn rerun_time_varying_kalman_not_worse_when_the_snr_varies() {
    let mut cfg = SimConfig::default();
    cfg.turbulence.tau0_ms = 4.0;
    cfg.vibrations = vec![VibrationLine {
        frequency_hz: 45.0,
        rms_nm: 40.0,
        width_hz: 1.0,
    }];
    cfg.photons_per_dit = 300.0;
    let pol = disturbance(&cfg, 30.0, 12);
    let n = pol.len();
    let core_cfg = sim_core_config(&cfg);
    let inst = simulated_instrument(&cfg, 1);
    let time: Vec<f64> = (0..n).map(|i| i as f64 / cfg.rate_hz).collect();
    let flux: Vec<[f64; N_TEL]> = time
        .iter()
        .map(|&t| {
            let low = (t / 1.5).floor() as usize % 2 == 1;
            [cfg.photons() * inst.gain_adu_per_e * if low { 0.3 } else { 1.0 }; N_TEL]
        })
        .collect();
    let (v, sigma_v2) = fitted(&pol, cfg.rate_hz, core_cfg.pd.sigma_w2[0]);
    let input = RerunInput {
        pol_um: &pol,
        flux: &flux,
        time_s: &time,
        instrument: &inst,
        config: &core_cfg,
        seed: 8,
    };
    let res = rerun_all(
        &input,
        &[
            Controller::RecordedModel {
                v: v.clone(),
                sigma_v2: sigma_v2.clone(),
            },
            Controller::TimeVaryingKalman { v, sigma_v2 },
        ],
    )
    .unwrap();
    for r in &res {
        println!(
            "{}: {:.1?} nm (mean {:.2}), noise-subtracted {:.1?}, median Var Φ {:.4?}, tracking {:.3?}",
            r.controller,
            r.rms_nm,
            mean(&r.rms_nm),
            r.rms_nm_noise_subtracted,
            r.median_var_phi,
            r.tracking_ratio
        );
    }
    assert_eq!(res[1].controller, "time-varying-kalman");
    assert!(
        mean(&res[1].rms_nm) <= mean(&res[0].rms_nm),
        "time-varying {:.2} nm vs asymptotic {:.2} nm",
        mean(&res[1].rms_nm),
        mean(&res[0].rms_nm)
    );
}

/// Inconsistent input is a typed error before anything runs.
#[test]
fn rerun_rejects_bad_input() {
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let cfg = CoreConfig::default();
    let pol = vec![[0.0; N_BASE]; 10];
    let flux = vec![[100.0; N_TEL]; 10];
    let time: Vec<f64> = (0..10).map(|i| i as f64 / 909.0).collect();
    let base = RerunInput {
        pol_um: &pol,
        flux: &flux[..9],
        time_s: &time,
        instrument: &inst,
        config: &cfg,
        seed: 1,
    };
    assert_eq!(
        rerun(&base, &Controller::Default).unwrap_err(),
        RerunError::Lengths {
            pol: 10,
            flux: 9,
            time: 10
        }
    );
    let mut nan = pol.clone();
    nan.iter_mut().for_each(|r| r[4] = f64::NAN);
    let e = rerun(
        &RerunInput {
            pol_um: &nan,
            flux: &flux,
            ..base
        },
        &Controller::Default,
    )
    .unwrap_err();
    assert!(e.to_string().contains("pol_um[24]"), "{e}");
    let e = rerun(
        &RerunInput {
            flux: &flux,
            ..base
        },
        &Controller::RecordedModel {
            v: vec![vec![1.0; AR_ORDER]; 5],
            sigma_v2: vec![0.1; 6],
        },
    )
    .unwrap_err();
    assert!(
        matches!(&e, RerunError::Model { controller: "recorded-model", what } if what.contains("6")),
        "{e}"
    );
    let e = rerun(
        &RerunInput {
            flux: &flux,
            ..base
        },
        &Controller::TimeVaryingKalman {
            v: vec![random_walk(AR_ORDER); 6],
            sigma_v2: vec![0.1, 0.1, -1.0, 0.1, 0.1, 0.1],
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("sigma_v2[14]"), "{e}");
    // Ten DITs are not enough to acquire.
    let e = rerun(
        &RerunInput {
            flux: &flux,
            ..base
        },
        &Controller::Default,
    )
    .unwrap_err();
    assert_eq!(
        e,
        RerunError::NeverTracked {
            controller: "default",
            n_dit: 10
        }
    );
}

/// Asymptotic and time-varying re-runs of a fitted model with the flux at `factor` for 1.5 s
/// every 3 s and the telescope-loss fraction `loss`.
fn diag_snr_case(factor: f64, loss: f64) -> (f64, f64) {
    let mut cfg = SimConfig::default();
    cfg.turbulence.tau0_ms = 4.0;
    cfg.vibrations = vec![VibrationLine {
        frequency_hz: 45.0,
        rms_nm: 40.0,
        width_hz: 1.0,
    }];
    cfg.photons_per_dit = 300.0;
    let pol = disturbance(&cfg, 30.0, 12);
    let n = pol.len();
    let mut core_cfg = sim_core_config(&cfg);
    core_cfg.telescope_loss.fraction = loss;
    let inst = simulated_instrument(&cfg, 1);
    let time: Vec<f64> = (0..n).map(|i| i as f64 / cfg.rate_hz).collect();
    let flux: Vec<[f64; N_TEL]> = time
        .iter()
        .map(|&t| {
            let low = (t / 1.5).floor() as usize % 2 == 1;
            [cfg.photons() * inst.gain_adu_per_e * if low { factor } else { 1.0 }; N_TEL]
        })
        .collect();
    let (v, sigma_v2) = fitted(&pol, cfg.rate_hz, core_cfg.pd.sigma_w2[0]);
    let input = RerunInput {
        pol_um: &pol,
        flux: &flux,
        time_s: &time,
        instrument: &inst,
        config: &core_cfg,
        seed: 8,
    };
    let res = rerun_all(
        &input,
        &[
            Controller::RecordedModel {
                v: v.clone(),
                sigma_v2: sigma_v2.clone(),
            },
            Controller::TimeVaryingKalman { v, sigma_v2 },
        ],
    )
    .unwrap();
    for r in &res {
        println!(
            "factor {factor} loss {loss} {}: {:.1?} mean {:.1} track {:.3?}",
            r.controller,
            r.rms_nm,
            mean(&r.rms_nm),
            r.tracking_ratio
        );
    }
    (mean(&res[0].rms_nm), mean(&res[1].rms_nm))
}

/// When the flux of all beams drops to exactly the telescope-loss fraction (25 %) for 1.5 s
/// every 3 s, the loss flags flap through the faint stretches and the baselines coast and resume
/// again and again. Both filters then stay within 250 nm (the same run with a 30 % drop, which
/// does not flag, gives 188 nm), the time-varying one within 5 % of the asymptotic one; without
/// the loss detector as well (measured: 188 and 194 nm with the detector, 191 and 191 nm without).
///
/// Before the phase-delay states were kept closure-consistent (`src/rt/pd.rs`, "Closure
/// consistency") this run gave 544 nm (time-varying) against 196 nm, and without the detector
/// 193 nm against 391 nm (asymptotic): the coasting stretches let the states leave the OPDs of
/// pistons, and nothing brought them back.
#[test]
fn time_varying_kalman_through_flapping_loss_flags() {
    for loss in [0.25, 0.0] {
        let (asymptotic, time_varying) = diag_snr_case(0.25, loss);
        assert!(
            asymptotic < 250.0 && time_varying < 250.0,
            "loss fraction {loss}: {asymptotic:.1} and {time_varying:.1} nm"
        );
        assert!(
            time_varying <= 1.05 * asymptotic,
            "loss fraction {loss}: time-varying {time_varying:.1} nm vs asymptotic {asymptotic:.1} nm"
        );
    }
}
