//! `replay` against the simulator's truth: exact commands from the snapshot, and the
//! pseudo-open-loop phase against the true atmosphere through a telescope loss, a fringe search,
//! re-acquisition, the π modulation and the delay-line offload (issue "replay", DESIGN.md §5, §8).

use gravity_ft::config::CoreConfig;
use gravity_ft::geometry::{pistons_to_opd, N_BASE, N_TEL};
use gravity_ft::io::fits::{write_tables, FitsRecording, FitsWriter, PixelType};
use gravity_ft::io::{FrameBlock, IoError, Recording};
use gravity_ft::replay::{run, DitRecord, ReplayObserver, ReplaySetup};
use gravity_ft::rt::TrackState;
use gravity_ft::sim::scenario::{self, FrameSink, Scenario, SimConfig, Truth};
use gravity_ft::sim::truth::{read_instrument, read_text, truth_tables};
use std::f64::consts::PI;
use std::path::PathBuf;

struct Sink<'a>(&'a mut FitsWriter);

impl FrameSink for Sink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

/// An empty directory of its own for test `name`, and a writer of an observation of `cfg`
/// (`obs.fits` in it) with its header.
fn recording_writer(name: &str, cfg: &SimConfig) -> (PathBuf, FitsWriter, gravity_ft::io::Header) {
    crate::scratch::sweep_dead();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-replay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let inst = scenario::simulated_instrument(cfg, 1);
    let layout = scenario::exposure_layout(&inst);
    let header = scenario::exposure_header(
        Scenario::Observation,
        cfg,
        0,
        gravity_ft::io::UtcTime::DEFAULT_START,
    );
    let w = FitsWriter::create(
        &dir.join("obs.fits"),
        &header,
        &layout,
        PixelType::F32,
        false,
    )
    .unwrap();
    (dir, w, header)
}

/// Simulate `cfg` into a temporary recording and truth file.
pub(crate) fn simulate(name: &str, cfg: &SimConfig, seed: u64) -> (PathBuf, PathBuf, Truth) {
    let (dir, mut w, header) = recording_writer(name, cfg);
    let rec_path = dir.join("obs.fits");
    let truth_path = dir.join("obs.truth.fits");
    let (_h, _l, opdc, truth) = scenario::run(
        Scenario::Observation,
        cfg,
        seed,
        1,
        &mut Sink(&mut w),
        &mut |_, _| {},
    )
    .unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
    write_tables(&truth_path, &header, &truth_tables(&truth), false).unwrap();
    (rec_path, truth_path, truth)
}

/// The replay set-up a truth file gives: the simulator's configuration, its core's snapshot at
/// the first recorded frame, and its instrument (true V2PM and background).
pub(crate) fn truth_setup(
    rec: &FitsRecording,
    truth_path: &std::path::Path,
    pol_taps: Option<[[f64; 5]; N_TEL]>,
) -> ReplaySetup {
    let gain = rec.header().gain().unwrap();
    ReplaySetup {
        config: CoreConfig::from_toml(&read_text(truth_path, "CORE_CONFIG").unwrap()).unwrap(),
        instrument: read_instrument(truth_path, rec.layout(), gain).unwrap(),
        initial_state: Some(toml::from_str(&read_text(truth_path, "CORE_STATE").unwrap()).unwrap()),
        frames: None,
        pol_taps,
    }
}

/// The simulator's configuration, instrument and core snapshot from an in-memory truth.
fn snapshot_setup(truth: &Truth) -> ReplaySetup {
    ReplaySetup {
        config: CoreConfig::from_toml(&truth.core_config_toml).unwrap(),
        instrument: truth.instrument.clone(),
        initial_state: Some(toml::from_str(&truth.core_state_toml).unwrap()),
        frames: None,
        pol_taps: None,
    }
}

/// What the tests look at, per DIT.
#[derive(Default)]
struct Collect {
    pol: Vec<[f64; N_BASE]>,
    snr: Vec<[f64; N_BASE]>,
    state: Vec<TrackState>,
    u_piezo: Vec<[f64; N_TEL]>,
    gd_jumps: [usize; N_BASE],
    u_search_moved: bool,
    /// DITs flagged as following a gap in TIME.
    after_gap: Vec<usize>,
    /// The float32 OPDC columns against their recomputation: the largest
    /// `|recorded − recomputed| / (ε₃₂·|recomputed| + δ)` over every value of
    /// `OPD`, `PIEZO_DL_OFFSET`, `VLTI_DL_OFFSET`, `KALMAN_OPD` and `KALMAN_PIEZO`.
    /// The simulator wrote `x as f32` of the value it computed: rounding to nearest is within
    /// ε₃₂/2·|x|, and the recomputation is within 1e-9 rad of the simulator's value — δ is that
    /// 1e-9 rad in the column's unit (rad, V, m) — so ≤ 1 means "equal to the column's
    /// precision".
    f32_excess: f64,
    /// Values checked in `f32_excess`.
    f32_values: usize,
    /// DITs whose `STATE`, `BASELINE_STATE` or `STEPS` differ from the recomputed ones.
    code_mismatches: usize,
    /// How far the offload moved the delay lines, m: the largest excursion of their motion
    /// summed over consecutive TRACKING DITs only (the fringe search also drives them, but
    /// only in SEARCHING).
    dl_offload_span_m: f64,
    dl_offload_m: [f64; N_TEL],
    prev_dl: Option<([f64; N_TEL], TrackState)>,
}

impl Collect {
    fn f32_check(&mut self, recorded: Option<&[f64]>, recomputed: &[f64], delta: f64) {
        if let Some(r) = recorded {
            for (a, x) in r.iter().zip(recomputed) {
                let e = (a - x).abs() / (f64::from(f32::EPSILON) * x.abs() + delta);
                self.f32_excess = self.f32_excess.max(e);
                self.f32_values += 1;
            }
        }
    }
}

impl ReplayObserver for Collect {
    fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
        self.pol.push(d.pol.pol);
        self.snr.push(d.telemetry.snr);

        self.state.push(d.telemetry.state);
        self.u_piezo.push(d.telemetry.u_piezo);
        for b in 0..N_BASE {
            self.gd_jumps[b] += d.gd_jump[b] as usize;
        }
        self.u_search_moved |= d.telemetry.u_search.iter().any(|u| u.abs() > 1.0);
        if d.after_gap {
            self.after_gap.push(d.index);
        }
        let tm = d.telemetry;
        if let Some((prev, TrackState::Tracking)) = self.prev_dl {
            if tm.state == TrackState::Tracking {
                for t in 0..N_TEL {
                    self.dl_offload_m[t] += tm.dl_m[t] - prev[t];
                    self.dl_offload_span_m = self.dl_offload_span_m.max(self.dl_offload_m[t].abs());
                }
            }
        }
        self.prev_dl = Some((tm.dl_m, tm.state));
        if let Some(r) = d.recorded {
            // 1e-9 rad in volts (through the ≈ 17 rad/V piezo gain, so 1e-9 V bounds it) and in
            // metres of delay line (λ0/2π per rad).
            let (rad, volt, metre) = (1e-9, 1e-9, 1e-9 * 2.2e-6 / (2.0 * PI));
            self.f32_check(r.opd.as_ref().map(|v| &v[..]), &tm.phi, rad);
            self.f32_check(
                r.piezo_volts.as_ref().map(|v| &v[..]),
                &tm.piezo_volts,
                volt,
            );
            self.f32_check(r.dl_m.as_ref().map(|v| &v[..]), &tm.dl_m, metre);
            self.f32_check(r.kalman_opd.as_ref().map(|v| &v[..]), &tm.kalman_opd, rad);
            self.f32_check(r.kalman_piezo.as_ref().map(|v| &v[..]), &tm.u_pd, rad);
            let steps_differ = r.steps.is_some_and(|s| {
                (0..N_TEL).any(|t| {
                    let d = (s[t] - tm.u_mod[t]).rem_euclid(2.0 * PI);
                    d.min(2.0 * PI - d) > 1e-12
                })
            });
            if r.state.is_some_and(|s| s != tm.state as i32)
                || r.baseline_state
                    .is_some_and(|b| b as u32 != tm.baseline_state(true))
                || steps_differ
            {
                self.code_mismatches += 1;
            }
        }
        Ok(())
    }
}

/// The replay from the truth's snapshot, configuration and instrument reproduces the simulator's
/// double-precision commands to 1e-9 rad at every DIT, and the float32 OPDC to its precision.
#[test]
fn replay_from_the_snapshot_reproduces_the_commands() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 2.0;
    let (rec_path, truth_path, truth) = simulate("exact", &cfg, 5);
    let mut rec = FitsRecording::open(&rec_path).unwrap();
    let setup = truth_setup(&rec, &truth_path, None);
    assert_eq!(setup.instrument.v2pm, truth.instrument.v2pm);
    assert_eq!(
        setup.instrument.background_mean,
        truth.instrument.background_mean
    );
    let mut c = Collect::default();
    let stats = run(&mut rec, setup, &mut c, &mut |_, _| {}).unwrap();
    assert_eq!(stats.n_frames, truth.time_us.len());
    assert_eq!(stats.n_with_opdc, truth.time_us.len());
    let worst = (0..c.u_piezo.len())
        .flat_map(|n| (0..N_TEL).map(move |t| (n, t)))
        .map(|(n, t)| (c.u_piezo[n][t] - truth.u_piezo[n][t]).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-9, "commands differ by {worst} rad");
    assert!(stats.max_command_diff_sim_rad.unwrap() < 1e-9);
    // float32 volts: a relative 6e-8 of commands of a few volts.
    assert!(
        stats.max_command_diff_volts.unwrap() < 1e-6,
        "{:?}",
        stats.max_command_diff_volts
    );
    assert!(stats.max_dl_diff_m.unwrap() < 1e-12);
    assert_eq!(stats.state_mismatches, 0);
    assert!(stats.gaps.is_empty());
    assert_every_opdc_column_reproduced(&c, stats.n_with_opdc);
}

/// Every float32 OPDC column equals its recomputation to its precision, and the integer codes
/// (`STATE`, `BASELINE_STATE`, `STEPS`) exactly, on every DIT.
fn assert_every_opdc_column_reproduced(c: &Collect, n_dit: usize) {
    assert_eq!(
        c.f32_values,
        n_dit * (2 * N_BASE + 3 * N_TEL),
        "columns compared"
    );
    assert!(
        c.f32_excess <= 1.0,
        "a float32 OPDC value is {:.2} times its precision away from the recomputed one",
        c.f32_excess
    );
    assert_eq!(c.code_mismatches, 0, "STATE/BASELINE_STATE/STEPS differ");
}

/// POL against the truth atmosphere: per baseline, the OPD of the true pistons; the POL may sit
/// a constant number of fringes away (its start is arbitrary), nothing else. Over the DITs with
/// S/N ≥ 20 the difference, its mean removed, stays within 1.3·λ0/(2π·S/N) + 10 nm RMS
/// (DESIGN.md §8), through the loss of beam 2 (4–7 s), the fringe search it starts, the
/// re-acquisition, the modulation and the offload; and no DIT is a fringe off.
#[test]
fn pol_matches_the_truth_atmosphere_through_a_telescope_loss() {
    let mut cfg = SimConfig::preset("telescope-loss").unwrap();
    // Bright enough that S/N ≥ 20 (where the bound applies) covers most of the exposure.
    cfg.photons_per_dit = 8000.0;
    let (rec_path, truth_path, truth) = simulate("pol", &cfg, 7);
    let mut rec = FitsRecording::open(&rec_path).unwrap();
    // The plant's true taps: this test checks the reconstruction, not the identification.
    let setup = truth_setup(&rec, &truth_path, Some(truth.piezo_taps));
    let config = setup.config.clone();
    let mut c = Collect::default();
    let stats = run(&mut rec, setup, &mut c, &mut |_, _| {}).unwrap();
    assert!(stats.pol_available);
    // The scenario does what the test claims to cross.
    assert!(c.state.contains(&TrackState::Searching), "no fringe search");
    assert!(c.u_search_moved, "the search did not move the delay lines");
    assert!(
        c.gd_jumps.iter().all(|&j| j > 0),
        "a baseline without a GD 2π jump: {:?}",
        c.gd_jumps
    );
    // The offload moved the delay lines by more than a fringe while tracking.
    assert!(
        c.dl_offload_span_m > 2.2e-6,
        "the offload moved the delay lines {} m",
        c.dl_offload_span_m
    );
    assert!(stats.max_dl_diff_m.unwrap() < 1e-12);
    // From the truth snapshot the replay is the simulator's loop again, through all of it.
    assert_eq!(stats.n_with_opdc, c.pol.len());
    assert_every_opdc_column_reproduced(&c, stats.n_with_opdc);
    let dark: Vec<usize> = (0..truth.flux.len())
        .filter(|&n| truth.flux[n][1] < 1.0)
        .collect();
    assert!(dark.len() > 2000, "beam 2 dark for {} DITs", dark.len());
    // Baseline 12 has no fringes while beam 2 is dark (after the 5-DIT variance window).
    assert!(dark[10..].iter().all(|&n| c.snr[n][0] < 2.0));
    let rad_per_um = 2.0 * PI / config.lambda0_um;
    let lambda0_nm = config.lambda0_um * 1e3;
    let mut checked = 0;
    for b in 0..N_BASE {
        let mut d = vec![];
        let mut snr = vec![];
        for n in 0..c.pol.len() {
            if c.snr[n][b] >= 20.0 && c.pol[n][b].is_finite() {
                let t = pistons_to_opd(&truth.atmosphere_um[n])[b] * rad_per_um;
                d.push((n, c.pol[n][b] - t));
                snr.push(c.snr[n][b]);
            }
        }
        assert!(d.len() > 5000, "baseline {b}: {} DITs at S/N ≥ 20", d.len());
        // The constant offset is a whole number of fringes.
        let mean = d.iter().map(|x| x.1).sum::<f64>() / d.len() as f64;
        let k = mean / (2.0 * PI);
        assert!(
            (k - k.round()).abs() < 0.05,
            "baseline {b}: offset {k} fringes"
        );
        let worst = d.iter().map(|x| (x.1 - mean).abs()).fold(0.0, f64::max);
        if worst >= PI / 2.0 {
            let (wn, _) = d
                .iter()
                .copied()
                .max_by(|a, b| (a.1 - mean).abs().total_cmp(&(b.1 - mean).abs()))
                .unwrap();
            for n in wn.saturating_sub(8)..wn + 4 {
                let t = pistons_to_opd(&truth.atmosphere_um[n])[b] * rad_per_um;
                eprintln!(
                    "DEBUG n={n} pol-t={:.3} snr={:.1} state={:?} flux={:?}",
                    c.pol[n][b] - t - mean,
                    c.snr[n][b],
                    c.state[n],
                    truth.flux[n]
                );
            }
        }
        assert!(
            worst < PI / 2.0,
            "baseline {b}: a DIT {worst} rad away (a fringe slip)"
        );
        let rms_nm = (d.iter().map(|x| (x.1 - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt()
            / rad_per_um
            * 1e3;
        snr.sort_by(f64::total_cmp);
        let snr_med = snr[snr.len() / 2];
        let bound = 1.3 * lambda0_nm / (2.0 * PI * snr_med) + 10.0;
        assert!(
            rms_nm <= bound,
            "baseline {b}: POL − truth = {rms_nm:.1} nm RMS at S/N {snr_med:.1} (bound {bound:.1})"
        );
        checked += 1;
    }
    assert_eq!(checked, N_BASE);
    assert!(
        stats.pol_reanchors[0] >= 1,
        "baseline 12 never re-anchored: {:?}",
        stats.pol_reanchors
    );
}

/// A recording without OPDC still replays: estimators and states are recomputed, POL is NaN
/// and said to be unavailable.
#[test]
fn replay_without_opdc_has_no_pol() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 1.0;
    let (dir, mut w, _) = recording_writer("noopdc", &cfg);
    let path = dir.join("obs.fits");
    let (_h, _l, _opdc, truth) = scenario::run(
        Scenario::Observation,
        &cfg,
        3,
        1,
        &mut Sink(&mut w),
        &mut |_, _| {},
    )
    .unwrap();
    w.finish(None, &[]).unwrap();
    let mut rec = FitsRecording::open(&path).unwrap();
    let mut c = Collect::default();
    let stats = run(&mut rec, snapshot_setup(&truth), &mut c, &mut |_, _| {}).unwrap();
    assert!(!stats.pol_available);
    assert_eq!(stats.n_with_opdc, 0);
    assert!(c.pol.iter().all(|p| p.iter().all(|x| x.is_nan())));
    assert!(c.state.iter().all(|s| *s == TrackState::Tracking));
}

/// Writes every frame but those of `skip` (a gap in TIME; their OPDC rows stay in the file).
struct Skip<'a> {
    writer: &'a mut FitsWriter,
    seen: usize,
    skip: std::ops::Range<usize>,
}

impl FrameSink for Skip<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        let mut kept = FrameBlock::default();
        let npix = block.pix.len() / block.len().max(1);
        for i in 0..block.len() {
            if !self.skip.contains(&(self.seen + i)) {
                kept.time_us.push(block.time_us[i]);
                kept.pix.extend_from_slice(block.frame(i, npix));
            }
        }
        self.seen += block.len();
        self.writer.write_frames(&kept)
    }
}

/// A gap in TIME (100 frames missing, 0.11 s): listed with its position and length, flagged on
/// the DIT after it, the POL re-anchored; the OPDC rows of the missing frames are skipped and
/// every other frame keeps its recorded row.
#[test]
fn a_gap_in_time_is_listed_and_the_pol_reanchored() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 3.0;
    let (dir, mut w, _) = recording_writer("gap", &cfg);
    let path = dir.join("obs.fits");
    let mut sink = Skip {
        writer: &mut w,
        seen: 0,
        skip: 1500..1600,
    };
    let (_h, _l, opdc, truth) =
        scenario::run(Scenario::Observation, &cfg, 3, 1, &mut sink, &mut |_, _| {}).unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
    let mut rec = FitsRecording::open(&path).unwrap();
    assert_eq!(rec.n_frames(), 2627);
    let mut c = Collect::default();
    let stats = run(&mut rec, snapshot_setup(&truth), &mut c, &mut |_, _| {}).unwrap();
    let gap_us = truth.time_us[1600] - truth.time_us[1499];
    assert_eq!(stats.gaps, vec![(1500, gap_us)]);
    assert_eq!(stats.n_with_opdc, 2627);
    assert!(
        stats.pol_reanchors.iter().all(|&n| n >= 1),
        "{:?}",
        stats.pol_reanchors
    );
    assert_eq!(c.after_gap, vec![1500]);
    // The POL is back and finite once the group delay has re-anchored it.
    assert!(
        c.pol[1700].iter().all(|p| p.is_finite()),
        "{:?}",
        c.pol[1700]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A `TIME` that stops increasing in the middle of the exposure: the replay stops with an error
/// naming the file, the column and the row, after the blocks before it (TIME is checked as the
/// frames are read, not at opening).
#[test]
fn replay_stops_at_a_time_that_does_not_increase() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 3.0;
    let (path, _truth_path, truth) = simulate("time", &cfg, 3);
    let layout = FitsRecording::open(&path).unwrap().layout().clone();
    // The writer refuses such a TIME: row 2001's big-endian 1J value is overwritten in the file
    // with row 2000's, found as the pair of values one table row (TIME + PIX) apart.
    let times = FitsRecording::open(&path).unwrap().frame_times().unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let row_bytes = 4 + 4 * layout.npix();
    let (prev, bad) = (
        (times[1999] as i32).to_be_bytes(),
        (times[2000] as i32).to_be_bytes(),
    );
    let at: Vec<usize> = (0..bytes.len() - row_bytes - 4)
        .filter(|&o| bytes[o..o + 4] == prev && bytes[o + row_bytes..o + row_bytes + 4] == bad)
        .collect();
    assert_eq!(at.len(), 1, "{at:?}");
    let o = at[0] + row_bytes;
    bytes[o..o + 4].copy_from_slice(&prev);
    std::fs::write(&path, &bytes).unwrap();
    let mut rec = FitsRecording::open(&path).unwrap();
    assert_eq!(rec.n_frames(), 2727);
    let mut c = Collect::default();
    let e = run(&mut rec, snapshot_setup(&truth), &mut c, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("obs.fits") && e.contains("TIME") && e.contains("row 2001"),
        "{e}"
    );
    // The first block of 1024 frames, less the POL's lookahead (their POL needed the DITs after
    // them); the second block, which holds row 2001, fails.
    assert_eq!(
        c.state.len(),
        1024 - gravity_ft::analysis::pol::POL_LOOKAHEAD
    );
    std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
}

/// Residual table against the truth (issue "replay", DESIGN.md §8): for `at-good`,
/// `ut-vibrations` and `bad-seeing`, the whole-exposure RMS of each baseline with the
/// measurement noise subtracted agrees within 10 % with the RMS of the true residual (the true
/// OPD against the controller's set point, over the same tracked DITs; the truth has no noise).
#[test]
fn residual_table_agrees_with_the_truth() {
    use gravity_ft::analysis::residuals::ResidualAccumulator;
    use gravity_ft::geometry::wrap;

    struct Res {
        acc: Option<ResidualAccumulator>,
        truth_opd_um: Vec<[f64; N_BASE]>,
        lambda0_um: f64,
        sum: [f64; N_BASE],
        sum2: [f64; N_BASE],
        n: [usize; N_BASE],
    }
    impl ReplayObserver for Res {
        fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
            let tm = d.telemetry;
            let um = self.lambda0_um / (2.0 * PI);
            let tracked: [bool; N_BASE] = std::array::from_fn(|b| d.tracked(b));
            self.acc
                .as_mut()
                .unwrap()
                .push(tm.time_s, &d.residual_sample(self.lambda0_um));
            let offsets: [f64; N_TEL] = std::array::from_fn(|t| tm.u_mod[t] + tm.u_search[t]);
            let m = pistons_to_opd(&offsets);
            for b in 0..N_BASE {
                if tracked[b] {
                    let r = wrap(self.truth_opd_um[d.index][b] / um - m[b] - tm.ref_phi[b]);
                    self.sum[b] += r;
                    self.sum2[b] += r * r;
                    self.n[b] += 1;
                }
            }
            Ok(())
        }
    }

    for (preset, seed) in [("at-good", 11), ("ut-vibrations", 12), ("bad-seeing", 13)] {
        let mut cfg = SimConfig::preset(preset).unwrap();
        cfg.duration_s = 10.0;
        let (rec_path, truth_path, truth) = simulate(preset, &cfg, seed);
        let mut rec = FitsRecording::open(&rec_path).unwrap();
        let setup = truth_setup(&rec, &truth_path, Some(truth.piezo_taps));
        let config = setup.config.clone();
        let mut obs = Res {
            acc: Some(ResidualAccumulator::new(
                config.lambda0_um,
                config.rate_hz,
                config.modulation.science_dit_s,
                truth.time_us.len(),
            )),
            truth_opd_um: truth.opd_um.clone(),
            lambda0_um: config.lambda0_um,
            sum: [0.0; N_BASE],
            sum2: [0.0; N_BASE],
            n: [0; N_BASE],
        };
        run(&mut rec, setup, &mut obs, &mut |_, _| {}).unwrap();
        let rows = obs.acc.take().unwrap().finish();
        for b in 0..N_BASE {
            let row = rows
                .iter()
                .find(|r| {
                    r.science_frame.is_none()
                        && r.baseline == gravity_ft::geometry::BASELINE_NAMES[b]
                })
                .expect("an exposure row per baseline");
            // The truth about its mean, as the table's RMS is.
            let nb = obs.n[b] as f64;
            let mean = obs.sum[b] / nb;
            let truth_rms_nm =
                (obs.sum2[b] / nb - mean * mean).sqrt() * config.lambda0_um / (2.0 * PI) * 1e3;
            let rel = row.rms_nm_noise_subtracted / truth_rms_nm - 1.0;
            assert!(
                rel.abs() < 0.10,
                "{preset} baseline {}: table {:.1} nm (raw {:.1}, noise {:.1}) vs truth {truth_rms_nm:.1} nm",
                row.baseline,
                row.rms_nm_noise_subtracted,
                row.rms_nm,
                row.noise_nm
            );
        }
    }
}

/// The visibilities of every replayed DIT, whatever the replayed state (replays compared with
/// each other use the same DITs).
struct Vis(gravity_ft::analysis::debias::VisAccumulator);

impl ReplayObserver for Vis {
    fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
        let tm = d.telemetry;
        self.0.push(
            tm.science_frame,
            tm.time_s,
            d.coherent_flux,
            d.channel_flux,
            &tm.u_mod,
            true,
        );
        Ok(())
    }
}

/// The visibilities of a replay of `rec_path` from the simulator's snapshot, with `instrument`.
fn replay_visibilities(
    rec_path: &std::path::Path,
    truth: &Truth,
    instrument: gravity_ft::instrument::Instrument,
) -> gravity_ft::analysis::debias::VisResult {
    let mut rec = FitsRecording::open(rec_path).unwrap();
    let mut v = Vis(gravity_ft::analysis::debias::VisAccumulator::new(
        instrument.nwave(),
        instrument.npol(),
    ));
    run(
        &mut rec,
        ReplaySetup {
            config: CoreConfig::from_toml(&truth.core_config_toml).unwrap(),
            instrument,
            initial_state: Some(toml::from_str(&truth.core_state_toml).unwrap()),
            frames: None,
            pol_taps: None,
        },
        &mut v,
        &mut |_, _| {},
    )
    .unwrap();
    v.0.finish()
}

/// π-modulation debiasing against the simulator's truth (DESIGN.md §5, issue: "biased raw
/// visibilities and unbiased debiased ones"). The at-good observation is simulated with an
/// additive bias of 100 ADU on every output A and replayed from the simulator's snapshot with
/// its true V2PM, so the closure phases measure the object's. In every channel of the four
/// triangles, the exposure's debiased closure phase equals the truth (`arg V_ij V_jk V_ik*` of
/// the object's visibilities in the truth file) within four of its own standard errors plus 2
/// mrad, for the bias's third-order term `c_ij c_jk c_ik*`, which no modulation removes (about a
/// milliradian at this bias; at 400 ADU, where the raw closures are a radian off, it reaches
/// 0.1 rad). The raw closure phases of the science frames miss the truth by more than five of
/// their errors on average: within one pattern the bias adds to the fringe (by how much depends
/// on the pattern, so that a few frames land near the truth by chance).
/// (The `binary` preset is no test of this: its visibilities of 0.02–0.26 make the bias as large
/// as the fringe.)
#[test]
fn debiased_closure_phases_match_the_truth_despite_a_bias_on_output_a() {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 6.0;
    cfg.detector.output_a_bias_adu = 100.0;
    let (rec_path, truth_path, truth) = simulate("bias-truth", &cfg, 23);
    let rec = FitsRecording::open(&rec_path).unwrap();
    let gain = rec.header().gain().unwrap();
    let instrument = read_instrument(&truth_path, rec.layout(), gain).unwrap();
    let nwave = instrument.nwave();
    let res = replay_visibilities(&rec_path, &truth, instrument);
    let exposure = res.exposure.as_ref().expect("four patterns in 6 s");
    let wrap = |x: f64| (x + PI).rem_euclid(2.0 * PI) - PI;
    let (mut worst_debiased, mut raw_sum, mut raw_n) = (0.0f64, 0.0, 0);
    for (t, &[ij, jk, ik]) in gravity_ft::geometry::TRIANGLE_BASELINES.iter().enumerate() {
        for j in 0..nwave {
            let vis = |b: usize| truth.visibility[j * N_BASE + b];
            let want = (vis(ij) * vis(jk) * vis(ik).conj()).arg();
            let i = t * nwave + j;
            let (got, err) = (exposure.t3_phi[i], exposure.t3_phi_err[i]);
            let dev = wrap(got - want).abs();
            assert!(
                dev < 4.0 * err + 2e-3,
                "triangle {t}, channel {j}: debiased closure {got:.4} rad, truth {want:.4} \
                 (error {err:.1e})"
            );
            worst_debiased = worst_debiased.max(dev / (4.0 * err + 2e-3));
            for f in &res.frames {
                raw_sum += wrap(f.t3_phi[i] - want).abs() / f.t3_phi_err[i];
                raw_n += 1;
            }
        }
    }
    let raw = raw_sum / raw_n as f64;
    assert!(
        raw > 5.0,
        "the raw closure phases are on average {raw:.1} errors from the truth: the bias does \
         not show"
    );
    eprintln!("debiased: worst {worst_debiased:.2} of the tolerance; raw: {raw:.1} errors off");
}

/// π-modulation debiasing on a replay (Sect. "sec:fringe", DESIGN.md §5). One observation is
/// simulated with an additive bias on every output A (400 ADU per pixel, not in the dark), and
/// replayed twice over the same frames: once with the simulator's dark (the bias stays in the
/// coherent fluxes) and once with the bias added to the dark (it is removed). The physical
/// fringes are the same in both, so the closed form holds exactly: the raw per-frame coherent
/// fluxes differ by the bias, the debiased ones (per cycle of four patterns and for the exposure)
/// are equal. In closed loop the tracker of the biased recording locks the biased phase on each
/// pattern's set point, which changes the fringes themselves at second order in the bias; that is
/// a property of the recording, not of the debiasing, and is why both replays share one.
#[test]
fn debiasing_removes_an_additive_bias_on_output_a() {
    let bias = 400.0;
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 6.0;
    cfg.detector.output_a_bias_adu = bias;
    let (rec_path, truth_path, truth) = simulate("bias", &cfg, 21);
    let replay = |instrument| replay_visibilities(&rec_path, &truth, instrument);
    let gain = FitsRecording::open(&rec_path)
        .unwrap()
        .header()
        .gain()
        .unwrap();
    let layout = FitsRecording::open(&rec_path).unwrap().layout().clone();
    let plain = read_instrument(&truth_path, &layout, gain).unwrap();
    let mut corrected = plain.clone();
    for p in 0..corrected.npol() {
        for j in 0..corrected.nwave() {
            for r in 0..corrected.regions.len() {
                if corrected.regions[r].output == 0 {
                    let first = corrected.pixel_index(r, j, p);
                    for px in first..first + corrected.nx {
                        corrected.background_mean[px] += bias;
                    }
                }
            }
        }
    }
    let biased = replay(plain);
    let clean = replay(corrected);
    assert_eq!(biased.frames.len(), clean.frames.len());
    // Raw: the per-frame coherent fluxes differ by the bias, relative to the fringe.
    let n = clean.frames[0].gamma_mean.len();
    let mut raw = 0.0;
    let mut count = 0;
    for (fc, fb) in clean.frames.iter().zip(&biased.frames) {
        for k in 0..n {
            raw += (fc.gamma_mean[k] - fb.gamma_mean[k]).norm() / fc.gamma_mean[k].norm();
            count += 1;
        }
    }
    raw /= count as f64;
    assert!(
        raw > 0.05,
        "the bias did not bias the raw coherent fluxes ({raw})"
    );
    // Debiased: equal to rounding, per cycle and for the exposure.
    let worst = |a: &[num_complex::Complex64], b: &[num_complex::Complex64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).norm() / x.norm())
            .fold(0.0, f64::max)
    };
    let (ec, eb) = (
        clean.exposure.as_ref().unwrap(),
        biased.exposure.as_ref().unwrap(),
    );
    let e = worst(&ec.gamma, &eb.gamma);
    assert!(
        e < 1e-6,
        "exposure: debiased coherent fluxes differ by {e} (raw {raw})"
    );
    assert!(!clean.cycles.is_empty() && clean.cycles.len() == biased.cycles.len());
    for (cc, cb) in clean.cycles.iter().zip(&biased.cycles) {
        let e = worst(&cc.gamma, &cb.gamma);
        assert!(e < 1e-6, "cycle {}: {e}", cc.first_frame);
    }
}

/// Everything a DIT hands over, to compare a threaded with a direct replay.
#[derive(Default, PartialEq, Debug)]
struct Everything {
    index: Vec<usize>,
    time_us: Vec<i64>,
    telemetry: Vec<gravity_ft::rt::Telemetry>,
    recorded: Vec<Option<gravity_ft::replay::RecordedRow>>,
    pol_bits: Vec<[u64; N_BASE]>,
    residual: Vec<[f64; N_BASE]>,
    coherent_flux: Vec<num_complex::Complex64>,
    channel_flux: Vec<f64>,
    /// Fail at this DIT.
    fail_at: Option<usize>,
}

impl ReplayObserver for Everything {
    fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
        if self.fail_at == Some(d.index) {
            return Err(format!("stopped at DIT {}", d.index));
        }
        self.index.push(d.index);
        self.time_us.push(d.time_us);
        self.telemetry.push(*d.telemetry);
        self.recorded.push(d.recorded.copied());
        // POL is NaN at the start: compare bits.
        self.pol_bits.push(d.pol.pol.map(f64::to_bits));
        self.residual.push(d.residual);
        self.coherent_flux.extend_from_slice(d.coherent_flux);
        self.channel_flux.extend_from_slice(d.channel_flux);
        Ok(())
    }
}

/// The products observer runs on a thread of its own (`ThreadedObserver`) and the frames are
/// read on another: it must see exactly the DITs, in order, that a direct observer sees —
/// across several hand-off batches and frame blocks — and an observer that fails part-way
/// stops the replay with its error (no hang, no partial success).
#[test]
fn threaded_observer_sees_what_a_direct_one_sees() {
    use gravity_ft::replay::{ReplayError, ThreadedObserver};
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 2.5; // 2273 DITs: 9 hand-off batches, 3 frame blocks
    let (rec_path, truth_path, truth) = simulate("threaded", &cfg, 8);
    let open = || {
        let rec = FitsRecording::open(&rec_path).unwrap();
        let setup = truth_setup(&rec, &truth_path, None);
        (rec, setup)
    };
    let (mut rec, setup) = open();
    let mut direct = Everything::default();
    run(&mut rec, setup, &mut direct, &mut |_, _| {}).unwrap();
    let n = truth.time_us.len();
    assert!(n > 2048, "{n} DITs: too few for several blocks");
    assert!(
        direct.index == (0..n).collect::<Vec<_>>(),
        "direct run: DITs out of order"
    );

    let (mut rec, setup) = open();
    let mut threaded = ThreadedObserver::spawn(Everything::default());
    run(&mut rec, setup, &mut threaded, &mut |_, _| {}).unwrap();
    let threaded = threaded.finish().unwrap();
    assert!(threaded == direct, "the threaded observer saw other DITs");

    // Failing in the first hand-off batch (256 DITs): the queue holds six more, and the
    // exposure has eight full ones, so the eighth send must find the observer gone, whatever
    // the threads' timing — `run` itself returns the error.
    let (mut rec, setup) = open();
    let mut failing = ThreadedObserver::spawn(Everything {
        fail_at: Some(100),
        ..Everything::default()
    });
    match run(&mut rec, setup, &mut failing, &mut |_, _| {}) {
        Err(ReplayError::Observer(m)) => assert_eq!(m, "stopped at DIT 100"),
        other => panic!("expected the observer's error from run, got {other:?}"),
    }

    // Failing later: the replay may have handed over all its full batches before the observer
    // reaches DIT 1000 (they fit in the queue), so the error comes from `run` or, at the
    // latest, from `finish` — never a success.
    let (mut rec, setup) = open();
    let mut failing = ThreadedObserver::spawn(Everything {
        fail_at: Some(1000),
        ..Everything::default()
    });
    let message = match run(&mut rec, setup, &mut failing, &mut |_, _| {}) {
        Err(ReplayError::Observer(m)) => m,
        Ok(_) => match failing.finish() {
            Err(m) => m,
            Ok(_) => panic!("the observer failed at DIT 1000, but finish succeeded"),
        },
        Err(other) => panic!("expected the observer's error, got {other:?}"),
    };
    assert_eq!(message, "stopped at DIT 1000");
}
