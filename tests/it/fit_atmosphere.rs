//! `fit-atmosphere`: AR(30) fits on tables of phases, and the fitted Kalman gain in closed loop.

use gravity_ft::geometry::{pistons_to_opd, N_BASE};
use gravity_ft::ident::ar_fit::ArMethod;
use gravity_ft::ident::atmosphere_fit::{fit_atmosphere, AtmosphereFitConfig};
use gravity_ft::io::table::{read_baseline_table, write_baseline_csv};
use gravity_ft::sim::atmosphere::{Turbulence, VibrationLine, Vibrations};
use gravity_ft::sim::scenario::{kalman_variances, Scenario, SimConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::f64::consts::PI;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("fit_atmosphere");
    std::fs::create_dir_all(&d).unwrap();
    d.join(format!("{}-{name}", std::process::id()))
}

/// An integrated AR(2) (a damped resonance in the differences) per baseline.
fn simulated_ar(n: usize, seed: u64) -> ([f64; 2], Vec<f64>, [Vec<f64>; N_BASE]) {
    let p = [1.2, -0.6];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let time: Vec<f64> = (0..n).map(|k| k as f64 / 1000.0).collect();
    let mut out: [Vec<f64>; N_BASE] = Default::default();
    for o in &mut out {
        let (mut d1, mut d2, mut x) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let e: f64 = StandardNormal.sample(&mut rng);
            let d = p[0] * d1 + p[1] * d2 + 0.01 * e;
            d2 = d1;
            d1 = d;
            x += d;
            o.push(x);
        }
    }
    (p, time, out)
}

#[test]
fn v_sums_to_one_and_ar_is_recovered_from_csv() {
    let (p, time, phases) = simulated_ar(40_000, 3);
    let path = tmp("ar.csv");
    write_baseline_csv(&path, &time, &phases, None).unwrap();
    let table = read_baseline_table(&path, 2.2).unwrap();
    assert!(!table.from_um);
    let cfg = AtmosphereFitConfig {
        window_s: 0.0,
        noise_var: Some(1e-3),
        ..Default::default()
    };
    let fit = fit_atmosphere(&table.time_s, &table.phase_rad, None, &cfg).unwrap();
    assert!((fit.rate_hz - 1000.0).abs() < 1e-6);
    assert_eq!(fit.n_dit, 3);
    assert_eq!(fit.rows.len(), N_BASE);
    for r in &fit.rows {
        let s: f64 = r.v.iter().sum();
        assert!((s - 1.0).abs() < 1e-9, "Σ v = {s}");
        assert_eq!((r.p.len(), r.v.len(), r.gain.len()), (29, 30, 30));
        assert!(
            (r.p[0] - p[0]).abs() < 0.03 && (r.p[1] - p[1]).abs() < 0.03,
            "{:?}",
            &r.p[..3]
        );
        assert!(r.p[2..].iter().all(|x| x.abs() < 0.03), "{:?}", r.p);
        assert!((r.sigma2 / 1e-4 - 1.0).abs() < 0.05, "σ² {}", r.sigma2);
        // The model predicts better than persistence, and its PSD matches the data's.
        assert!(
            r.pred1_rms < 0.8 * r.persist1_rms,
            "{} vs {}",
            r.pred1_rms,
            r.persist1_rms
        );
        assert!(r.predn_rms < r.persist_rms);
        assert!(r.psd_log_rms < 0.3, "PSD log RMS {}", r.psd_log_rms);
    }
    // Windows: 40 s of 1 kHz → 1 window with 5 s step when the series is 40 s.
    let cfg_w = AtmosphereFitConfig {
        window_s: 20.0,
        step_s: 5.0,
        noise_var: Some(1e-3),
        method: ArMethod::YuleWalker,
        ..Default::default()
    };
    let fit = fit_atmosphere(&table.time_s, &table.phase_rad, None, &cfg_w).unwrap();
    assert_eq!(fit.n_windows, 5);
    assert_eq!(fit.rows.len(), 5 * N_BASE);
}

#[test]
fn replay_layout_var_columns_nan_and_errors() {
    let n = 5000;
    let (_, time, phases) = simulated_ar(n, 4);
    let path = tmp("pol.csv");
    let k = 2.0 * PI / 2.2;
    let mut s = String::from("time,pol_12,pol_13,pol_14,pol_23,pol_24,pol_34,var_12,var_13,var_14,var_23,var_24,var_34\n");
    for i in 0..n {
        s.push_str(&format!("{}", time[i]));
        for p in &phases {
            if i == 100 {
                s.push_str(",nan");
            } else {
                s.push_str(&format!(",{}", p[i] / k));
            }
        }
        s.push_str(&",0.02".repeat(6));
        s.push('\n');
    }
    std::fs::write(&path, s).unwrap();
    let t = read_baseline_table(&path, 2.2).unwrap();
    assert!(t.from_um);
    assert!((t.phase_rad[0][5] - phases[0][5]).abs() < 1e-9);
    let cfg = AtmosphereFitConfig {
        window_s: 0.0,
        ..Default::default()
    };
    let fit = fit_atmosphere(&t.time_s, &t.phase_rad, t.noise_var.as_ref(), &cfg).unwrap();
    // NaN at 100 splits the series: the longest run after it is fitted.
    assert_eq!(fit.rows[0].n_samples, n - 101);
    assert!((fit.rows[0].noise_var - 0.02).abs() < 1e-12);

    // Missing column, constant series, too short, no noise.
    let bad = tmp("bad.csv");
    std::fs::write(&bad, "time,12,13,14,23,24\n0,1,1,1,1,1\n").unwrap();
    let e = read_baseline_table(&bad, 2.2).unwrap_err().to_string();
    assert!(e.contains("bad.csv") && e.contains("`34`"), "{e}");
    let mut c = phases.clone();
    c[2] = vec![1.0; n];
    let e = fit_atmosphere(
        &time,
        &c,
        None,
        &AtmosphereFitConfig {
            noise_var: Some(1.0),
            ..cfg.clone()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("baseline 14") && e.contains("constant"), "{e}");
    let short: [Vec<f64>; N_BASE] = std::array::from_fn(|b| phases[b][..50].to_vec());
    let e = fit_atmosphere(
        &time[..50],
        &short,
        None,
        &AtmosphereFitConfig {
            noise_var: Some(1.0),
            ..cfg.clone()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("at least"), "{e}");
    let e = fit_atmosphere(&time, &phases, None, &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--noise-var"), "{e}");
}

/// The key test: the model fitted on the simulated open-loop atmosphere, with its asymptotic
/// Kalman gain, tracks it in closed loop with a smaller residual than the random walk.
#[test]
fn fitted_gain_beats_random_walk_in_closed_loop() {
    let mut cfg = SimConfig {
        duration_s: 60.0,
        ..SimConfig::default()
    };
    cfg.turbulence.tau0_ms = 3.0;
    cfg.vibrations = vec![VibrationLine {
        frequency_hz: 45.0,
        rms_nm: 60.0,
        width_hz: 1.0,
    }];
    let rate = cfg.rate_hz;
    // Open-loop OPD (rad at 2.2 µm) from the simulator's own processes, another seed.
    let n = (60.0 * rate) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut turb = Turbulence::new(&cfg.turbulence, rate);
    let mut vib = Vibrations::new(&cfg.vibrations, rate);
    let k = 2.0 * PI / 2.2;
    let mut phases: [Vec<f64>; N_BASE] = Default::default();
    for _ in 0..n {
        let a = turb.next(&mut rng);
        let v = vib.next(&mut rng);
        let p = std::array::from_fn(|t| a[t] + v[t]);
        for (b, o) in pistons_to_opd(&p).iter().enumerate() {
            phases[b].push(o * k);
        }
    }
    let time: Vec<f64> = (0..n).map(|i| i as f64 / rate).collect();
    let (_, w2) = kalman_variances(&cfg);
    let fit = fit_atmosphere(
        &time,
        &phases,
        None,
        &AtmosphereFitConfig {
            window_s: 0.0,
            noise_var: Some(w2),
            ..Default::default()
        },
    )
    .unwrap();
    for r in &fit.rows {
        println!(
            "b{} σ_v² {:.3e} Σ_w {:.3e} pred{}/persist {:.4}/{:.4} rad gain[0] {:.3}",
            r.baseline, r.sigma2, r.noise_var, fit.n_dit, r.predn_rms, r.persist_rms, r.gain[0]
        );
    }

    let mut rw = cfg.clone();
    rw.tune_kalman = true;
    let mut ar = cfg.clone();
    ar.tune_kalman = false;
    ar.core.pd.ar = Some(fit.rows.iter().map(|r| r.v.clone()).collect());
    ar.core.pd.kalman_gain = Some(fit.rows.iter().map(|r| r.gain.clone()).collect());
    let run_rw = crate::simulator::simulate(Scenario::Observation, &rw, 5);
    let run_ar = crate::simulator::simulate(Scenario::Observation, &ar, 5);
    let rms_rw = crate::simulator::residual_rms_nm(&run_rw, 2.2, cfg.science_dit_s, 8);
    let rms_ar = crate::simulator::residual_rms_nm(&run_ar, 2.2, cfg.science_dit_s, 8);
    let mean = |x: &[f64; N_BASE]| x.iter().sum::<f64>() / N_BASE as f64;
    println!(
        "random walk {rms_rw:.0?} nm (mean {:.1}); fitted AR {rms_ar:.0?} nm (mean {:.1})",
        mean(&rms_rw),
        mean(&rms_ar)
    );
    assert!(
        mean(&rms_ar) < mean(&rms_rw),
        "fitted AR {:.1} nm vs random walk {:.1} nm",
        mean(&rms_ar),
        mean(&rms_rw)
    );
}
