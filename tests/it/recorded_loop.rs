//! `replay` on loops it did not run itself (issue 14): the residual against the recorded set
//! point when the science frames do not start at the acquisition start, and a POL that keeps
//! its fringe order on vibrating and faint recordings, against the simulator's truth.

use super::replay::{simulate, truth_setup};
use gravity_ft::analysis::residuals::ResidualAccumulator;
use gravity_ft::analysis::set_point::SetPointSource;
use gravity_ft::geometry::{pistons_to_opd, wrap, BASELINE_NAMES, N_BASE, N_TEL};
use gravity_ft::io::fits::FitsRecording;
use gravity_ft::io::Recording;
use gravity_ft::replay::{run, DitRecord, ReplayObserver, ReplaySetup, ReplayStats};
use gravity_ft::rt::TrackState;
use gravity_ft::sim::scenario::SimConfig;
use std::f64::consts::PI;

/// What the tests read of each replayed DIT.
struct Seen {
    lambda0_um: f64,
    pol: Vec<[f64; N_BASE]>,
    phi: Vec<[f64; N_BASE]>,
    snr: Vec<[f64; N_BASE]>,
    tracking: Vec<bool>,
    tracked: Vec<[bool; N_BASE]>,
    /// The re-run core's own set point `Ref_Φ + M(u_mod + u_search)` (rad).
    core_set_point: Vec<[f64; N_BASE]>,
    core_frame: Vec<u64>,
    science_frame: Vec<u64>,
    source: Vec<SetPointSource>,
    acc: ResidualAccumulator,
}

impl ReplayObserver for Seen {
    fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
        let tm = d.telemetry;
        let tracked: [bool; N_BASE] = std::array::from_fn(|b| d.tracked(b));
        self.acc.push_in_frame(
            d.science_frame,
            tm.time_s,
            d.set_point,
            &d.residual_sample(self.lambda0_um),
        );
        let m = pistons_to_opd(&std::array::from_fn(|t| tm.u_mod[t] + tm.u_search[t]));
        self.core_set_point
            .push(std::array::from_fn(|b| tm.ref_phi[b] + m[b]));
        self.pol.push(d.pol.pol);
        self.phi.push(tm.phi);
        self.snr.push(tm.snr);
        self.tracking.push(tm.state == TrackState::Tracking);
        self.tracked.push(tracked);
        self.core_frame.push(tm.science_frame);
        self.science_frame.push(d.science_frame);
        self.source.push(d.set_point);
        Ok(())
    }
}

fn observe(rec: &mut FitsRecording, setup: ReplaySetup) -> (Seen, ReplayStats) {
    let c = &setup.config;
    let mut seen = Seen {
        lambda0_um: c.lambda0_um,
        pol: vec![],
        phi: vec![],
        snr: vec![],
        tracking: vec![],
        tracked: vec![],
        core_set_point: vec![],
        core_frame: vec![],
        science_frame: vec![],
        source: vec![],
        acc: ResidualAccumulator::new(
            c.lambda0_um,
            c.rate_hz,
            c.modulation.science_dit_s,
            rec.n_frames(),
        ),
    };
    let stats = run(rec, setup, &mut seen, &mut |_, _| {}).unwrap();
    (seen, stats)
}

/// RMS about the mean (rad) of the wrapped values.
fn rms(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// Science frames starting 0.1 s after the acquisition start (`modulation.first_frame_s`), as
/// nothing at the telescope synchronises them: replayed with the default schedule (frames from
/// the acquisition start), the re-run core's modulation is a frame off on 20 % of the DITs. The
/// residual table's exposure figure (noise subtracted) still equals, within 10 % per baseline,
/// the RMS of the true residual — the true OPD against the set point the simulated loop held,
/// `Ref_Φ + M(u_mod + u_search)` from its own replay — because the residual follows the
/// recorded STEPS; the re-run core's set point would be 1.5× off or worse on every baseline.
#[test]
fn the_residual_follows_the_recorded_steps_of_late_science_frames() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 10.0;
    cfg.core.modulation.first_frame_s = 0.1;
    let (rec_path, truth_path, truth) = simulate("late-frames", &cfg, 21);
    let mut rec = FitsRecording::open(&rec_path).unwrap();
    // The simulator's loop itself: its configuration, snapshot and taps.
    let setup = truth_setup(&rec, &truth_path, Some(truth.piezo_taps));
    let (exact, _) = observe(&mut rec, setup);
    let mut rec = FitsRecording::open(&rec_path).unwrap();
    let mut setup = truth_setup(&rec, &truth_path, Some(truth.piezo_taps));
    setup.config.modulation.first_frame_s = 0.0;
    let (seen, stats) = observe(&mut rec, setup);
    let n = seen.pol.len();
    assert_eq!(
        stats.set_point.dits_steps as usize, n,
        "{:?}",
        stats.set_point
    );
    assert!(seen.source.iter().all(|&s| s == SetPointSource::Steps));
    // The recorded frames are the simulated loop's, and the re-run's schedule is not.
    let changes =
        |f: &[u64]| -> Vec<usize> { (1..f.len()).filter(|&i| f[i] != f[i - 1]).collect() };
    assert_eq!(changes(&seen.science_frame), changes(&exact.core_frame));
    let off = (0..n)
        .filter(|&i| seen.core_frame[i] % 4 != exact.core_frame[i] % 4)
        .count();
    assert!(
        off * 10 > n,
        "the re-run's schedule is off on {off} of {n} DITs only"
    );

    let um = cfg.core.lambda0_um / (2.0 * PI);
    let rows = seen.acc.finish();
    for b in 0..N_BASE {
        let tracked: Vec<usize> = (0..n).filter(|&i| exact.tracked[i][b]).collect();
        assert!(
            tracked.len() * 10 > n * 9,
            "baseline {b} tracked {}",
            tracked.len()
        );
        let truth_res: Vec<f64> = tracked
            .iter()
            .map(|&i| wrap(truth.opd_um[i][b] / um - exact.core_set_point[i][b]))
            .collect();
        let dit_rule: Vec<f64> = tracked
            .iter()
            .map(|&i| wrap(seen.phi[i][b] - seen.core_set_point[i][b]))
            .collect();
        let truth_nm = rms(&truth_res) * um * 1e3;
        let dit_rule_nm = rms(&dit_rule) * um * 1e3;
        let row = rows
            .iter()
            .find(|r| r.science_frame.is_none() && r.baseline == BASELINE_NAMES[b])
            .unwrap();
        assert_eq!(row.set_point, "STEPS");
        let rel = row.rms_nm_noise_subtracted / truth_nm - 1.0;
        assert!(
            rel.abs() < 0.10,
            "baseline {b}: table {:.1} nm, truth {truth_nm:.1} nm ({:+.1} %)",
            row.rms_nm_noise_subtracted,
            100.0 * rel
        );
        assert!(
            dit_rule_nm > 1.5 * truth_nm,
            "baseline {b}: the re-run's set point gives {dit_rule_nm:.0} nm, truth \
             {truth_nm:.0} nm: the test would not tell"
        );
    }
}

/// The longest run of DITs whose POL is a whole fringe off the truth (the offset from the
/// truth's constant order), counting DITs without POL into a run they interrupt.
fn longest_fringe_off(k: &[Option<i64>], k0: i64) -> usize {
    let (mut best, mut start) = (0, None::<usize>);
    for (i, &x) in k.iter().enumerate() {
        match x {
            Some(v) if v != k0 => {
                let s = *start.get_or_insert(i);
                best = best.max(i - s + 1);
            }
            Some(_) => start = None,
            None => {}
        }
    }
    best
}

/// `ut-vibrations` and `faint` (S/N ≈ 3), three seeds each, 30 s at 909 Hz, replayed from a
/// cold start (as on real data) with piezo taps 0.5–1 % off the true ones (what an
/// identification leaves): the POL is never a fringe off the truth for longer than 0.1 s, it
/// agrees with the truth within `1.3·λ0/(2π S/N) + 10 nm` RMS on the DITs that have one (S/N
/// the median over them, DESIGN.md §8), and on `faint` at least 90 % of the TRACKING DITs have
/// one.
#[test]
fn the_pol_keeps_its_fringe_order_on_ut_vibrations_and_faint() {
    let mut report = vec![];
    for preset in ["ut-vibrations", "faint"] {
        for seed in [1, 2, 3] {
            let mut cfg = SimConfig::preset(preset).unwrap();
            cfg.duration_s = 30.0;
            let name = format!("order-{preset}-{seed}");
            let (rec_path, truth_path, truth) = simulate(&name, &cfg, seed);
            let mut rec = FitsRecording::open(&rec_path).unwrap();
            let error = [1.01, 0.99, 1.005, 0.995];
            let taps: [[f64; 5]; N_TEL] =
                std::array::from_fn(|t| truth.piezo_taps[t].map(|a| a * error[t]));
            let mut setup = truth_setup(&rec, &truth_path, Some(taps));
            setup.initial_state = None;
            let (seen, stats) = observe(&mut rec, setup);
            let rate = cfg.core.rate_hz;
            let rad_per_um = 2.0 * PI / cfg.core.lambda0_um;
            let lambda0_nm = cfg.core.lambda0_um * 1e3;
            for b in 0..N_BASE {
                let what = format!("{preset} seed {seed} baseline {}", BASELINE_NAMES[b]);
                let d: Vec<Option<f64>> = (0..seen.pol.len())
                    .map(|i| {
                        let t = pistons_to_opd(&truth.atmosphere_um[i])[b] * rad_per_um;
                        Some(seen.pol[i][b] - t).filter(|x| x.is_finite())
                    })
                    .collect();
                let k: Vec<Option<i64>> = d
                    .iter()
                    .map(|x| x.map(|v| (v / (2.0 * PI)).round() as i64))
                    .collect();
                let mut ks: Vec<i64> = k.iter().flatten().copied().collect();
                let mut snr_all: Vec<f64> = seen.snr.iter().map(|s| s[b]).collect();
                snr_all.sort_by(f64::total_cmp);
                assert!(
                    !ks.is_empty(),
                    "{what}: no POL at all ({:?}; median S/N {:.2})",
                    stats.pol_missing[b],
                    snr_all[snr_all.len() / 2]
                );
                ks.sort_unstable();
                let k0 = ks[ks.len() / 2];
                let worst = longest_fringe_off(&k, k0);
                assert!(
                    worst as f64 <= 0.1 * rate,
                    "{what}: {worst} DITs a fringe off ({:?} order changes)",
                    stats.pol_order_changes
                );
                let res: Vec<f64> = d
                    .iter()
                    .flatten()
                    .map(|v| v - 2.0 * PI * k0 as f64)
                    .collect();
                let rms_nm = rms(&res) / rad_per_um * 1e3;
                let mut snr: Vec<f64> = (0..seen.pol.len())
                    .filter(|&i| d[i].is_some())
                    .map(|i| seen.snr[i][b])
                    .collect();
                snr.sort_by(f64::total_cmp);
                let snr_med = snr[snr.len() / 2];
                let bound = 1.3 * lambda0_nm / (2.0 * PI * snr_med) + 10.0;
                let tracking: Vec<usize> =
                    (0..seen.pol.len()).filter(|&i| seen.tracking[i]).collect();
                let with_pol = tracking.iter().filter(|&&i| d[i].is_some()).count();
                let cover = with_pol as f64 / tracking.len() as f64;
                report.push(format!(
                    "{what}: POL − truth {rms_nm:.1} nm (bound {bound:.1} at S/N {snr_med:.1}), \
                     longest fringe-off run {worst}, POL on {:.1} % of TRACKING DITs",
                    100.0 * cover
                ));
                assert!(rms_nm <= bound, "{}", report.last().unwrap());
                if preset == "faint" {
                    assert!(cover >= 0.9, "{}", report.last().unwrap());
                }
            }
            std::fs::remove_dir_all(rec_path.parent().unwrap()).unwrap();
        }
    }
    eprintln!("{}", report.join("\n"));
}
