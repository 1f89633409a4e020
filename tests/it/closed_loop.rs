//! Closed loop through `Core` on synthetic frames.

use crate::harness::{fringe_jumps, residual, Loop, RandomWalk};
use gravity_ft::config::CoreConfig;
use gravity_ft::geometry::wrap;
use gravity_ft::instrument::{Instrument, Polarization};
use gravity_ft::rt::TrackState;
use std::f64::consts::PI;

/// Noise-free frames from an ideal ABCD V2PM, pistons several fringes away and drifting: the
/// core goes SEARCHING → TRACKING, the group delay goes to zero (Ψ inside the dead zone and the
/// true OPD within one wavelength, the dead zone's half-width) and the phase residual against the
/// set point settles below λ/50.
#[test]
fn noise_free_acquisition_from_several_fringes() {
    let mut cfg = CoreConfig::default();
    cfg.modulation.enabled = false;
    let inst = Instrument::ideal(6, Polarization::Combined, 1);
    let mut lp = Loop::new(cfg, inst, 1, false);
    let two_pi = 2.0 * PI;
    // 0, +3, −2, +5 fringes, beam 4 drifting by 0.5 µm/s.
    let start = [0.0, 3.0 * two_pi, -2.0 * two_pi, 5.0 * two_pi];
    let drift = 0.5 / 2.2 * two_pi / 909.0;
    let mut states = vec![];
    let mut last = vec![];
    let n = 909 * 12;
    for k in 0..n {
        let mut atm = start;
        atm[3] += drift * k as f64;
        atm[1] += 0.4 * (k as f64 * two_pi * 0.3 / 909.0).sin();
        let s = lp.step(&atm, &[1000.0; 4]);
        states.push(s.tm.state);
        if k >= n - 909 * 3 {
            last.push(s);
        }
    }
    assert_eq!(states[0], TrackState::Searching);
    let first_tracking = states
        .iter()
        .position(|&s| s == TrackState::Tracking)
        .expect("tracks");
    // The 5-DIT variance and 40-DIT weight windows must fill first: tracking cannot start earlier.
    assert!(first_tracking >= 43, "tracking at DIT {first_tracking}");
    assert!(
        first_tracking < 200,
        "tracking only at DIT {first_tracking}"
    );
    for s in &last {
        assert_eq!(s.tm.state, TrackState::Tracking);
        let r = residual(s);
        for b in 0..6 {
            assert!(
                wrap(r[b]).abs() < two_pi / 50.0,
                "baseline {b}: residual {} rad",
                r[b]
            );
            assert!(
                s.opd[b].abs() < two_pi,
                "baseline {b}: OPD {} rad, more than λ",
                s.opd[b]
            );
            assert!(
                s.tm.psi[b].abs() < two_pi / lp.core.r_factor(),
                "GD {} not at zero",
                s.tm.psi[b]
            );
        }
    }
}

/// 60 s of closed loop with the π modulation, photon and background noise (S/N ≈ 10 per DIT)
/// and a random-walk atmosphere: no fringe jump after acquisition, and a residual well within a
/// fringe.
#[test]
fn sixty_seconds_with_modulation_and_noise_no_fringe_jumps() {
    let cfg = CoreConfig::default();
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut lp = Loop::new(cfg, inst, 7, true);
    // 0.01 µm per DIT per beam: ≈ 0.4 µm of OPD drift per second.
    let mut atm = RandomWalk::new([0.0, 1.0, -2.0, 0.5], 0.01 / 2.2 * 2.0 * PI, 11);
    let n = 909 * 60;
    let mut res: Vec<Vec<f64>> = (0..6).map(|_| Vec::with_capacity(n)).collect();
    let mut snr_sum = 0.0;
    let mut tracking = 0usize;
    let settle = 909 * 3;
    for k in 0..n {
        let s = lp.step(&atm.next(), &[600.0; 4]);
        if k >= settle {
            let r = residual(&s);
            for b in 0..6 {
                res[b].push(r[b]);
            }
            snr_sum += s.tm.snr.iter().sum::<f64>() / 6.0;
            if s.tm.state == TrackState::Tracking {
                tracking += 1;
            }
        }
    }
    let m = (n - settle) as f64;
    let snr = snr_sum / m;
    assert!(
        (5.0..25.0).contains(&snr),
        "S/N per DIT {snr}: the scenario is not the intended one"
    );
    assert_eq!(tracking, n - settle, "left TRACKING");
    for (b, r) in res.iter().enumerate() {
        let jumps = fringe_jumps(r, 100);
        assert_eq!(jumps, 0, "baseline {b}: {jumps} fringe jumps");
        let rms = (r.iter().map(|x| wrap(*x).powi(2)).sum::<f64>() / r.len() as f64).sqrt();
        // λ0/(2π S/N) ≈ 35 nm of noise per DIT: tracking within λ/10 (1 rad would be poor).
        assert!(
            rms < 2.0 * PI / 10.0,
            "baseline {b}: residual RMS {rms} rad"
        );
    }
}
