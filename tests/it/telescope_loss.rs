//! Telescope loss (Fig. "fig:loss"): beam 2 dark for 3 s.

use crate::harness::{fringe_jumps, residual, Loop, RandomWalk};
use gravity_ft::config::CoreConfig;
use gravity_ft::rt::TrackState;
use std::f64::consts::PI;

#[test]
fn beam_two_dark_for_three_seconds() {
    let cfg = CoreConfig::default();
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut lp = Loop::new(cfg, inst, 21, true);
    let mut atm = RandomWalk::new([0.0, 1.0, -1.0, 2.0], 0.005 / 2.2 * 2.0 * PI, 4);
    let rate = 909;
    let t_drop = 5 * rate;
    let t_back = t_drop + 3 * rate;
    let n = t_back + 6 * rate;
    let mut steps = Vec::with_capacity(n);
    for k in 0..n {
        let mut flux = [800.0; 4];
        if (t_drop..t_back).contains(&k) {
            flux[1] = 0.0;
        }
        steps.push(lp.step(&atm.next(), &flux));
    }
    assert_eq!(steps[t_drop - 1].tm.state, TrackState::Tracking);
    assert_eq!(steps[t_drop - 1].tm.rank, 3);
    // The three baselines of beam 2 (12, 23, 24) drop together, within the flux average.
    let beam2 = [0usize, 3, 4];
    let others = [1usize, 2, 5];
    let drop = (t_drop - 5..t_back)
        .find(|&k| beam2.iter().any(|&b| steps[k].tm.weights[b] == 0.0))
        .expect("beam 2 baselines drop");
    // The loss detector compares the 5-DIT flux average with a quarter of the mean: 800 → 0
    // crosses it on the 4th dark DIT.
    assert!(
        (t_drop..t_drop + 5).contains(&drop),
        "dropped at DIT {drop}, flux went at {t_drop}"
    );
    for &b in &beam2 {
        assert_eq!(
            steps[drop].tm.weights[b], 0.0,
            "baseline {b} did not drop at once"
        );
    }
    assert!(steps[drop].tm.lost[1]);
    assert_eq!(steps[drop].tm.rank, 2);
    // Beam 2 coasts: u_GD and u_PD unchanged while it is dark.
    let before = &steps[drop - 1].tm;
    for k in drop..t_back {
        let tm = &steps[k].tm;
        assert!(
            (tm.u_gd[1] - before.u_gd[1]).abs() < 1e-9,
            "u_GD of beam 2 moved at DIT {k}"
        );
        assert!(
            (tm.u_pd[1] - before.u_pd[1]).abs() < 1e-9,
            "u_PD of beam 2 moved at DIT {k}: {} vs {}",
            tm.u_pd[1],
            before.u_pd[1]
        );
    }
    // The other three baselines keep tracking, on the same fringe (no sustained 2π step of the
    // residual; block means are immune to the modulation transients of the piezo FIR).
    for &b in &others {
        for k in drop..t_back {
            assert!(steps[k].tm.weights[b] > 0.0, "baseline {b} lost at DIT {k}");
        }
        let r: Vec<f64> = (drop - 500..t_back)
            .map(|k| residual(&steps[k])[b])
            .collect();
        assert_eq!(
            fringe_jumps(&r, 100),
            0,
            "baseline {b} jumped while beam 2 was dark"
        );
    }
    // SEARCHING 1 s (± 1 DIT) after the rank drop.
    let searching = (drop..t_back)
        .find(|&k| steps[k].tm.state == TrackState::Searching)
        .expect("goes SEARCHING");
    let delay = searching - drop;
    assert!(
        (rate - 1..=rate + 1).contains(&delay),
        "SEARCHING {delay} DIT after the rank drop"
    );
    // Back to TRACKING once the flux is back.
    let back = (t_back..n).find(|&k| steps[k].tm.state == TrackState::Tracking);
    assert!(
        back.is_some(),
        "never tracked again after the flux returned"
    );
    assert_eq!(steps[n - 1].tm.rank, 3);
}
