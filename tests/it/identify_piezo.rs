//! Piezo identification (`gravity_ft::ident::piezo_fit`) on simulated PIEZOTF and VLTITF
//! recordings, through the FITS writer and reader, against the simulator's truth
//! (`TRUTH_MODEL` `TAPS`): Table "tb:gain" and the −90° frequencies of Fig. "fig:bode".
//!
//! Noise budget. The PIEZOTF scenario has 0.1 V top hats (4 per beam in 8 s) and ≈ 0.05 rad of
//! phase noise per DIT and baseline: the formal 1σ of a tap is ≈ 0.15 rad/V at 8 s (0.85 % of
//! G_piezo), so "each tap within 2 % of G_piezo" would be a 2.4σ test over 20 taps. The 2 % test
//! therefore runs on 40 s (σ ≈ 0.07 rad/V, 2 % ≈ 5σ); the 8 s run is checked against its own
//! formal errors (4σ) and for the gains and −90° frequencies, which are well determined at 8 s.
//!
//! Effective wavelength. Φ = arg Σ_λ Γ_λ is the phase at the band's effective wavelength: for
//! the simulated channels (1.98–2.45 µm, equal flux) Φ ≈ mean(λ0/λ)·OPD·2π/λ0 with
//! mean(λ0/λ) ≈ 0.9985, so the identified gains are ≈ 0.15 % below the true OPD gains. The test
//! checks that factor too.

use gravity_ft::config::TABLE_GAIN_TAPS;
use gravity_ft::ident::piezo::{minus90_frequency, static_gain};
use gravity_ft::ident::piezo_fit::{
    identify, identify_with_phases, phases_from_pixels, product_tables, Actuator, PiezoFit,
    PiezoFitConfig, PiezoFitError,
};
use gravity_ft::io::fits::{read_table, write_tables, FitsWriter, PixelType};
use gravity_ft::io::{open_recording, FrameBlock, Header, IoError, KeyValue, Opdc};
use gravity_ft::sim::scenario::{
    exposure_header, exposure_layout, run, simulated_instrument, FrameSink, Scenario, SimConfig,
};
use gravity_ft::sim::truth::truth_tables;
use std::path::{Path, PathBuf};

/// Fig. "fig:bode" (DESIGN.md §4: 61.5, 56.4, 53.9, 59.0 Hz from Table "tb:gain" at 909 Hz).
const F_MINUS90_HZ: [f64; 4] = [61.5, 56.4, 53.9, 59.0];

struct Sink<'a>(&'a mut FitsWriter);

impl FrameSink for Sink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

fn tmpdir(tag: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-idpiezo-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Simulate `scenario` to `dir/name.fits` (+ truth), return the path of the recording.
fn simulate(dir: &Path, name: &str, scenario: Scenario, cfg: &SimConfig, seed: u64) -> PathBuf {
    let path = dir.join(format!("{name}.fits"));
    let truth_path = dir.join(format!("{name}.truth.fits"));
    let inst = simulated_instrument(cfg, 1);
    let layout = exposure_layout(&inst);
    let n = (cfg.duration_s * cfg.rate_hz).round() as usize;
    let header = exposure_header(scenario, cfg, n, gravity_ft::io::UtcTime::DEFAULT_START);
    let mut w = FitsWriter::create(&path, &header, &layout, PixelType::F32, false).unwrap();
    let (_h, _l, opdc, truth) =
        run(scenario, cfg, seed, 1, &mut Sink(&mut w), &mut |_, _| {}).unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
    write_tables(&truth_path, &header, &truth_tables(&truth), false).unwrap();
    path
}

fn truth_taps(path: &Path) -> [[f64; 5]; 4] {
    let truth = path.with_file_name(format!(
        "{}.truth.fits",
        path.file_stem().unwrap().to_string_lossy()
    ));
    let t = read_table(&truth, "TRUTH_MODEL").unwrap();
    let (v, r) = t.f64_values("TAPS").unwrap();
    assert_eq!((v.len(), r), (20, 5), "TAPS is 4 rows of 5 taps");
    std::array::from_fn(|b| std::array::from_fn(|k| v[b * 5 + k]))
}

fn identify_file(path: &Path) -> (PiezoFit, Header, Opdc) {
    let mut rec = open_recording(path, None).unwrap();
    let header = rec.header().clone();
    let opdc = rec.opdc().unwrap().unwrap();
    let fit = identify(&header, Some(&opdc), &PiezoFitConfig::default()).unwrap();
    (fit, header, opdc)
}

/// mean(λ0/λ) over the simulated channels: the ratio of the measured phase delay to the phase
/// of the OPD at λ0.
fn effective_factor(cfg: &SimConfig) -> f64 {
    let inst = simulated_instrument(cfg, 1);
    let l0 = cfg.core.lambda0_um * 1e-6;
    inst.wavelengths_m.iter().map(|l| l0 / l).sum::<f64>() / inst.wavelengths_m.len() as f64
}

fn piezotf(duration_s: f64) -> SimConfig {
    SimConfig {
        duration_s,
        ..SimConfig::default()
    }
}

/// The test: Table "tb:gain" comes back, each tap within 2 % of G_piezo, G_piezo within
/// 1 %, the −90° frequencies within 1 Hz.
#[test]
fn recovers_table_gain_taps_from_a_40_s_piezotf() {
    let dir = tmpdir("tbgain");
    let cfg = piezotf(40.0);
    assert_eq!(cfg.piezo_taps, TABLE_GAIN_TAPS);
    let path = simulate(&dir, "ptf", Scenario::Piezotf, &cfg, 11);
    let truth = truth_taps(&path);
    assert_eq!(truth, TABLE_GAIN_TAPS);
    let (fit, _h, _o) = identify_file(&path);
    assert_eq!(fit.actuator, Actuator::Piezo);
    assert_eq!(fit.tap_unit, "rad/V");
    assert!((fit.rate_hz - 909.0).abs() < 0.01, "rate {}", fit.rate_hz);
    let factor = effective_factor(&cfg);
    eprintln!("effective-wavelength factor mean(λ0/λ) = {factor:.5}");
    for (t, b) in fit.beams.iter().enumerate() {
        let g = static_gain(&truth[t]);
        let worst = (0..5)
            .map(|k| (b.taps[k] - truth[t][k]).abs())
            .fold(0.0, f64::max);
        let f_true = minus90_frequency(&truth[t], 909.0).unwrap();
        let f = b.f_minus90_hz.unwrap();
        eprintln!(
            "beam {}: taps {:?} (σ {:.3}), worst |Δa| = {worst:.3} rad/V = {:.2} % of G; \
             G = {:.4} vs {g:.4} ({:+.3} %, ratio/factor − 1 = {:+.3} %); −90° {f:.2} Hz vs {:.1} \
             (truth {f_true:.2}); delay {:.3} DIT; residual {:.4} rad",
            b.beam,
            b.taps
                .iter()
                .map(|a| (a * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            b.tap_sigma[2],
            100.0 * worst / g,
            b.gain,
            100.0 * (b.gain / g - 1.0),
            100.0 * (b.gain / (g * factor) - 1.0),
            F_MINUS90_HZ[t],
            b.delay_dit,
            b.residual_rms_rad,
        );
        for k in 0..5 {
            assert!(
                (b.taps[k] - truth[t][k]).abs() < 0.02 * g,
                "beam {} tap {}: {} vs {}",
                b.beam,
                k + 1,
                b.taps[k],
                truth[t][k]
            );
        }
        assert!(
            (b.gain - g).abs() < 0.01 * g,
            "beam {}: G {}",
            b.beam,
            b.gain
        );
        // The small bias is the effective wavelength (module doc), within 4σ of the formal error.
        assert!(
            (b.gain - g * factor).abs() < 4.0 * b.gain_sigma + 1e-3 * g,
            "beam {}: G {} vs {} · {factor}",
            b.beam,
            b.gain,
            g
        );
        assert!(
            (f - F_MINUS90_HZ[t]).abs() < 1.0,
            "beam {}: −90° at {f} Hz",
            b.beam
        );
        // The header carries Table "tb:gain" too: the difference is the estimation error.
        let h = b.header_taps.as_ref().expect("header taps");
        let d = b.taps_minus_header.as_ref().unwrap();
        for k in 0..5 {
            assert_eq!(h[k], TABLE_GAIN_TAPS[t][k]);
            assert!((d[k] - (b.taps[k] - h[k])).abs() < 1e-12);
        }
        assert!(b.residual_rms_rad > 0.0 && b.residual_rms_rad < 0.2);
    }
}

/// At 8 s (the CLI example) the taps agree with the truth within 4 formal σ, the gains within
/// 1 % and the −90° frequencies within 1 Hz; the product tables carry the numbers.
#[test]
fn eight_second_piezotf_within_its_formal_errors() {
    let dir = tmpdir("8s");
    let path = simulate(&dir, "ptf", Scenario::Piezotf, &piezotf(8.0), 1);
    let truth = truth_taps(&path);
    let (fit, _h, opdc) = identify_file(&path);
    assert_eq!(fit.frames, opdc.len());
    assert_eq!(fit.samples_used, opdc.len() - 200 - 5);
    for (t, b) in fit.beams.iter().enumerate() {
        let g = static_gain(&truth[t]);
        for k in 0..5 {
            let e = b.taps[k] - truth[t][k];
            eprintln!(
                "beam {} tap {}: {:.3} vs {:.3} ({:+.2} σ)",
                b.beam,
                k + 1,
                b.taps[k],
                truth[t][k],
                e / b.tap_sigma[k]
            );
            assert!(
                e.abs() < 4.0 * b.tap_sigma[k],
                "beam {} tap {}",
                b.beam,
                k + 1
            );
        }
        assert!(
            (b.gain - g).abs() < 0.01 * g,
            "beam {}: G {}",
            b.beam,
            b.gain
        );
        let f = b.f_minus90_hz.unwrap();
        assert!((f - F_MINUS90_HZ[t]).abs() < 1.0, "beam {}: {f}", b.beam);
    }
    let tables = product_tables(&fit, 1.0);
    let pf = &tables[0];
    assert_eq!(pf.extname, "PIEZO_FIT");
    assert_eq!(pf.nrows(), 4);
    assert_eq!(pf.row_f64("TAPS", 2).unwrap(), fit.beams[2].taps);
    assert_eq!(
        pf.row_f64("HEADER_TAPS", 3).unwrap(),
        TABLE_GAIN_TAPS[3].to_vec()
    );
    let bode = &tables[1];
    assert_eq!(bode.extname, "BODE");
    assert_eq!(bode.nrows(), 454);
    // Round trip through a FITS product.
    let out = dir.join("piezo.fits");
    write_tables(&out, &Header::default(), &tables, false).unwrap();
    let back = read_table(&out, "PIEZO_FIT").unwrap();
    assert_eq!(back.row_f64("GAIN", 0).unwrap(), vec![fit.beams[0].gain]);
}

/// Truth taps different from the header's: the fit follows the plant, and the difference with
/// `ESO FT KAL P{t}_RESP{k}` is what changed.
#[test]
fn follows_the_plant_not_the_header() {
    let dir = tmpdir("plant");
    let mut cfg = piezotf(40.0);
    cfg.piezo_taps[1] = [0.0, 0.5, 5.0, 8.0, 4.0]; // G = 17.5, earlier than the table's
    cfg.piezo_taps[2] = TABLE_GAIN_TAPS[2].map(|a| 1.1 * a); // 10 % more gain
    let path = simulate(&dir, "ptf", Scenario::Piezotf, &cfg, 5);
    let truth = truth_taps(&path);
    assert_eq!(truth, cfg.piezo_taps);
    let (fit, _h, _o) = identify_file(&path);
    for (t, b) in fit.beams.iter().enumerate() {
        let g = static_gain(&truth[t]);
        for k in 0..5 {
            assert!(
                (b.taps[k] - truth[t][k]).abs() < 0.02 * g,
                "beam {} tap {}: {} vs {}",
                b.beam,
                k + 1,
                b.taps[k],
                truth[t][k]
            );
        }
        assert!((b.gain - g).abs() < 0.01 * g);
        let f_true = minus90_frequency(&truth[t], 909.0).unwrap();
        assert!((b.f_minus90_hz.unwrap() - f_true).abs() < 1.0);
    }
    let b3 = &fit.beams[2];
    let dg = b3.gain - b3.header_gain.unwrap();
    eprintln!(
        "beam 3: identified − header gain = {dg:.3} rad/V (truth {:.3})",
        0.1 * 17.62
    );
    assert!((dg - 1.762).abs() < 0.2, "{dg}");
}

/// VLTITF: the delay lines are a pure delay of 2 DIT (DESIGN.md §10), taps ≈ (0, 1, 0, 0, 0)
/// rad/rad up to the effective-wavelength factor; −90° at f_s/8.
#[test]
fn vltitf_gives_a_two_dit_delay_line() {
    let dir = tmpdir("vltitf");
    let cfg = piezotf(8.0);
    let path = simulate(&dir, "vtf", Scenario::Vltitf, &cfg, 2);
    let (fit, _h, _o) = identify_file(&path);
    assert_eq!(fit.actuator, Actuator::DelayLine);
    assert_eq!(fit.tap_unit, "rad/rad");
    let factor = effective_factor(&cfg);
    for b in &fit.beams {
        eprintln!(
            "beam {}: taps {:?} rad/rad (σ {:?}), G = {:.4} (factor {factor:.4}), delay {:.3} DIT, −90° {:?} Hz",
            b.beam, b.taps, b.tap_sigma, b.gain, b.delay_dit, b.f_minus90_hz
        );
        assert!(b.header_taps.is_none());
        // Taps (0, factor, 0, 0, 0) within 4 formal σ (≈ 0.012 rad/rad at 8 s).
        for k in 0..5 {
            let expect = if k == 1 { factor } else { 0.0 };
            assert!(
                (b.taps[k] - expect).abs() < 4.0 * b.tap_sigma[k],
                "beam {} tap {}: {} (σ {})",
                b.beam,
                k + 1,
                b.taps[k],
                b.tap_sigma[k]
            );
        }
        // Gain 1 within 1 % (and within 4 formal σ of the effective-wavelength factor).
        assert!((b.gain - 1.0).abs() < 0.01, "beam {}: G {}", b.beam, b.gain);
        assert!(
            (b.gain - factor).abs() < 4.0 * b.gain_sigma,
            "beam {}: G {} (σ {})",
            b.beam,
            b.gain,
            b.gain_sigma
        );
        assert!((b.delay_dit - 2.0).abs() < 0.05);
        assert!((b.f_minus90_hz.unwrap() - 909.0 / 8.0).abs() < 2.0);
    }
}

fn remove_rows<T>(v: &mut Vec<T>) {
    v.drain(3000..3100);
}

/// A gap in TIME splits the recording into two segments; the fit still recovers the gains.
#[test]
fn time_gap_splits_the_fit() {
    let cfg = piezotf(8.0);
    let mut sink: Vec<FrameBlock> = vec![];
    let (header, _l, mut opdc, truth) =
        run(Scenario::Piezotf, &cfg, 3, 1, &mut sink, &mut |_, _| {}).unwrap();
    // Drop rows 3000..3100 of every column used.
    remove_rows(&mut opdc.time_us);
    remove_rows(opdc.opd.as_mut().unwrap());
    remove_rows(opdc.piezo_dl_offset.as_mut().unwrap());
    let fit = identify(&header, Some(&opdc), &PiezoFitConfig::default()).unwrap();
    assert_eq!(fit.segments, 2);
    assert_eq!(fit.samples_used, opdc.len() - 2 * (200 + 5));
    for (t, b) in fit.beams.iter().enumerate() {
        let g = static_gain(&truth.piezo_taps[t]);
        assert!((b.gain - g).abs() < 0.01 * g, "beam {}: {}", b.beam, b.gain);
    }
}

/// Bad input: wrong DPR TYPE, no OPDC, missing OPDC columns, too short, bad parameters.
#[test]
fn bad_input_gives_clear_errors() {
    let cfg = piezotf(0.25);
    let mut sink: Vec<FrameBlock> = vec![];
    let (header, _l, opdc, _t) =
        run(Scenario::Piezotf, &cfg, 1, 1, &mut sink, &mut |_, _| {}).unwrap();
    let p = PiezoFitConfig::default();

    // 0.5 s: long enough, but only beam 1 has been injected.
    let (h2, _l, o2, _t) = run(
        Scenario::Piezotf,
        &piezotf(0.5),
        1,
        1,
        &mut Vec::<FrameBlock>::new(),
        &mut |_, _| {},
    )
    .unwrap();
    let e = identify(&h2, Some(&o2), &p).unwrap_err();
    assert_eq!(e, PiezoFitError::NotExcited(2));
    assert!(e.to_string().contains("beam 2"), "{e}");

    let e = identify(&header, Some(&opdc), &p).unwrap_err();
    assert!(matches!(e, PiezoFitError::TooShort { .. }), "{e}");
    let msg = e.to_string();
    let rows = format!("{} rows", opdc.len());
    assert!(msg.contains("too short") && msg.contains(&rows), "{msg}");

    let mut obs = header.clone();
    obs.set("ESO DPR TYPE", KeyValue::Str("OBJECT".into()), "");
    let msg = identify(&obs, Some(&opdc), &p).unwrap_err().to_string();
    assert!(
        msg.contains("OBJECT") && msg.contains("PIEZOTF or VLTITF"),
        "{msg}"
    );
    let none = Header {
        keywords: header
            .keywords
            .iter()
            .filter(|k| k.name != "ESO DPR TYPE")
            .cloned()
            .collect(),
    };
    let msg = identify(&none, Some(&opdc), &p).unwrap_err().to_string();
    assert!(msg.contains("absent"), "{msg}");

    let msg = identify(&header, None, &p).unwrap_err().to_string();
    assert!(msg.contains("no OPDC table"), "{msg}");

    let mut o = opdc.clone();
    o.opd = None;
    assert_eq!(
        identify(&header, Some(&o), &p).unwrap_err(),
        PiezoFitError::MissingColumn("OPD")
    );
    let mut o = opdc.clone();
    o.piezo_dl_offset = None;
    let msg = identify(&header, Some(&o), &p).unwrap_err().to_string();
    assert!(
        msg.contains("PIEZO_DL_OFFSET") && msg.contains("missing"),
        "{msg}"
    );
    let mut vh = header.clone();
    vh.set("ESO DPR TYPE", KeyValue::Str("VLTITF".into()), "");
    let mut o = opdc.clone();
    o.vlti_dl_offset = None;
    let msg = identify(&vh, Some(&o), &p).unwrap_err().to_string();
    assert!(msg.contains("VLTI_DL_OFFSET"), "{msg}");
    let mut o = opdc.clone();
    o.opd.as_mut().unwrap().pop();
    let msg = identify(&header, Some(&o), &p).unwrap_err().to_string();
    assert!(msg.contains("different lengths"), "{msg}");

    let even = PiezoFitConfig {
        highpass_len: 200,
        ..PiezoFitConfig::default()
    };
    let msg = identify(&header, Some(&opdc), &even)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("odd"), "{msg}");
}

/// `--from-pixels`: the core's estimators on the stored pixels, with the simulator's instrument,
/// give the OPDC `OPD` back (to its float32 precision), aligned by TIME, and the same fit.
#[test]
fn phases_from_pixels_reproduce_opdc_opd() {
    let dir = tmpdir("pixels");
    let cfg = piezotf(8.0);
    let path = simulate(&dir, "ptf", Scenario::Piezotf, &cfg, 1);
    let mut rec = open_recording(&path, None).unwrap();
    let header = rec.header().clone();
    let opdc = rec.opdc().unwrap().unwrap();
    let inst = simulated_instrument(&cfg, 1);
    let phases = phases_from_pixels(rec.as_mut(), &inst, cfg.core.clone(), &opdc.time_us).unwrap();
    assert_eq!(phases.len(), opdc.len());
    let recorded = opdc.opd.as_ref().unwrap();
    let mut worst: f64 = 0.0;
    for (p, r) in phases.iter().zip(recorded) {
        for b in 0..6 {
            worst = worst.max(gravity_ft::geometry::wrap(p[b] - r[b] as f64).abs());
        }
    }
    eprintln!("pixels vs OPDC OPD: worst {worst:.2e} rad");
    assert!(worst < 1e-5, "{worst}");
    let p = PiezoFitConfig::default();
    let a = identify(&header, Some(&opdc), &p).unwrap();
    let b = identify_with_phases(&header, Some(&opdc), Some(&phases), &p).unwrap();
    for (x, y) in a.beams.iter().zip(&b.beams) {
        for k in 0..5 {
            assert!((x.taps[k] - y.taps[k]).abs() < 1e-3);
        }
    }
    // OPDC rows without a frame (here: TIME shifted by 10 periods at the end) get NaN.
    let mut late = opdc.time_us.clone();
    late.iter_mut().rev().take(3).for_each(|t| *t += 11_000_000);
    let phases = phases_from_pixels(rec.as_mut(), &inst, cfg.core.clone(), &late).unwrap();
    assert!(phases[..late.len() - 3].iter().all(|r| r[0].is_finite()));
    assert!(phases[late.len() - 3..].iter().all(|r| r[0].is_nan()));
    // A P2VM of another layout is refused.
    let mut other = cfg.clone();
    other.detector.nwave = 5;
    let msg = phases_from_pixels(
        rec.as_mut(),
        &simulated_instrument(&other, 1),
        cfg.core.clone(),
        &opdc.time_us,
    )
    .unwrap_err()
    .to_string();
    assert!(msg.contains("pixels per frame"), "{msg}");
}

/// A FITS recording whose OPDC lacks `OPD`: a clear error naming the column.
#[test]
fn file_without_opdc_opd_is_refused() {
    let dir = tmpdir("noopd");
    let cfg = piezotf(1.0);
    let path = dir.join("ptf.fits");
    let inst = simulated_instrument(&cfg, 1);
    let header = exposure_header(
        Scenario::Piezotf,
        &cfg,
        909,
        gravity_ft::io::UtcTime::DEFAULT_START,
    );
    let mut w = FitsWriter::create(
        &path,
        &header,
        &exposure_layout(&inst),
        PixelType::F32,
        false,
    )
    .unwrap();
    let (_h, _l, mut opdc, _t) = run(
        Scenario::Piezotf,
        &cfg,
        1,
        1,
        &mut Sink(&mut w),
        &mut |_, _| {},
    )
    .unwrap();
    opdc.opd = None;
    w.finish(Some(&opdc), &[]).unwrap();
    let mut rec = open_recording(&path, None).unwrap();
    let header = rec.header().clone();
    let opdc = rec.opdc().unwrap().unwrap();
    assert!(opdc.opd.is_none());
    let e = identify(&header, Some(&opdc), &PiezoFitConfig::default()).unwrap_err();
    assert_eq!(e, PiezoFitError::MissingColumn("OPD"));
    assert_eq!(e.to_string(), "OPDC: column OPD is missing");
}
