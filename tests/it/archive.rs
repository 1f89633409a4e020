//! The archive plan (`gravity_ft::sim::archive`), the time and target keywords of simulated
//! headers (DESIGN.md §11 "Raw files"), and the faults an archive carries.

use gravity_ft::io::fits::{FitsRecording, FitsWriter, PixelType};
use gravity_ft::io::mcap::{NightLog, NightLogWriter};
use gravity_ft::io::oifits::iso_to_mjd;
use gravity_ft::io::{DprType, FrameBlock, IoError, Recording, UtcTime};
use gravity_ft::sim::archive::{
    apply_fault, calibration_scenarios, frame_rate_for, kmag_range, plan_archive, ArchiveOptions,
    ArchivePlan, Fault, SEEING_RANGE_ARCSEC, TAU0_RANGE_MS,
};
use gravity_ft::sim::scenario::{
    dec_dms, exposure_header, exposure_layout, ra_hms, run_at, simulated_instrument, FrameSink,
    Scenario, SimConfig, Target, TelescopeKind,
};
use std::path::{Path, PathBuf};

fn tmpdir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-archive-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn with_faults() -> ArchiveOptions {
    ArchiveOptions {
        faults: true,
        ..ArchiveOptions::default()
    }
}

#[test]
fn the_plan_is_deterministic_and_depends_on_the_seed() {
    for opts in [ArchiveOptions::default(), with_faults()] {
        let a = plan_archive(&opts, 7);
        assert_eq!(a, plan_archive(&opts, 7));
        assert_ne!(a, plan_archive(&opts, 8));
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&plan_archive(&opts, 7)).unwrap()
        );
    }
    // The faults add to the first night without changing what the other nights draw.
    let (a, b) = (
        plan_archive(&ArchiveOptions::default(), 3),
        plan_archive(
            &ArchiveOptions {
                nights: 3,
                faults: true,
                ..ArchiveOptions::default()
            },
            3,
        ),
    );
    assert_eq!(a.nights[1].telescope, b.nights[1].telescope);
    let obs = |p: &ArchivePlan, n: usize| -> Vec<(Option<f64>, Option<String>)> {
        p.nights[n]
            .exposures
            .iter()
            .filter(|e| e.scenario == Scenario::Observation && e.fault.is_none())
            .map(|e| (e.kmag, e.object.as_ref().map(|o| o.name.clone())))
            .collect()
    };
    assert_eq!(obs(&a, 0), obs(&b, 0));
    assert_eq!(obs(&a, 1), obs(&b, 1));
}

/// Over many seeds: every drawn quantity within its documented range, the rate the magnitude
/// rule gives, the calibrations of each rate used, a sky before the observations, starts
/// increasing within the night they name; both telescope kinds, all three rates and binaries
/// occur.
#[test]
fn the_distributions_respect_their_documented_ranges() {
    let opts = ArchiveOptions {
        nights: 3,
        observations_per_night: 3,
        ..ArchiveOptions::default()
    };
    let (mut kinds, mut rates, mut binaries, mut points) = (vec![], vec![], 0, 0);
    for seed in 0..150u64 {
        let plan = plan_archive(&opts, seed);
        assert_eq!(plan.nights.len(), 3);
        let mut previous_night_end = i64::MIN;
        for night in &plan.nights {
            kinds.push(night.telescope);
            assert!(!night.calibrations_missing);
            assert_eq!(night.stations.len(), 4);
            let (lo, hi) = kmag_range(night.telescope);
            let mut last = i64::MIN;
            let obs: Vec<_> = night
                .exposures
                .iter()
                .filter(|e| e.scenario == Scenario::Observation)
                .collect();
            assert_eq!(obs.len(), 3);
            for (k, e) in night.exposures.iter().enumerate() {
                assert_eq!(e.index, k);
                assert!(e.start_ns > last, "starts increase within a night");
                last = e.start_ns;
                let t = e.start_time();
                assert_eq!(t.night(), night.name, "{}", e.start);
                assert_eq!(e.start, t.iso_us());
                assert!((e.mjd_obs - t.mjd()).abs() < 1e-9);
                assert_eq!(DprType::parse(&e.dpr_type), Some(e.scenario.dpr_type()));
            }
            assert!(night.exposures[0].start_ns > previous_night_end);
            previous_night_end = last;
            for e in &obs {
                let kmag = e.kmag.unwrap();
                assert!((lo..hi).contains(&kmag), "{kmag} for {:?}", night.telescope);
                assert_eq!(e.rate_hz, frame_rate_for(night.telescope, kmag));
                rates.push(e.rate_hz);
                let tau0 = e.tau0_ms.unwrap();
                assert!((TAU0_RANGE_MS.0..TAU0_RANGE_MS.1).contains(&tau0));
                let seeing = e.seeing_arcsec.unwrap();
                assert!((SEEING_RANGE_ARCSEC.0..SEEING_RANGE_ARCSEC.1).contains(&seeing));
                assert!((2.0..=3.0).contains(&e.duration_s));
                let o = e.object.as_ref().unwrap();
                assert!((0.0..360.0).contains(&o.ra_deg) && (-75.0..15.0).contains(&o.dec_deg));
                match e.target.as_ref().unwrap() {
                    Target::Point => points += 1,
                    Target::Binary {
                        separation_mas,
                        position_angle_deg,
                        flux_ratio,
                    } => {
                        binaries += 1;
                        assert!((1.0..10.0).contains(separation_mas));
                        assert!((0.0..360.0).contains(position_angle_deg));
                        assert!((0.1..1.0).contains(flux_ratio));
                    }
                }
                let preset = e.preset.as_deref().unwrap();
                assert_eq!(
                    preset,
                    match night.telescope {
                        TelescopeKind::AT => "at-good",
                        TelescopeKind::UT => "ut-vibrations",
                    }
                );
                let c = e.sim_config(night.telescope);
                assert_eq!(c.kmag, Some(kmag));
                assert_eq!(c.rate_hz, e.rate_hz);
                assert_eq!(c.turbulence.tau0_ms, tau0);
            }
            // One calibration set per rate the observations use, before them, at that rate.
            let mut used: Vec<f64> = obs.iter().map(|e| e.rate_hz).collect();
            used.sort_by(|a, b| b.total_cmp(a));
            used.dedup();
            let cal: Vec<_> = night
                .exposures
                .iter()
                .filter(|e| !e.scenario.on_sky())
                .collect();
            assert_eq!(cal.len(), used.len() * calibration_scenarios().len());
            for (s, rate) in used.iter().enumerate() {
                let set = &cal[s * 13..(s + 1) * 13];
                assert!(set.iter().all(|e| e.rate_hz == *rate));
                let scen: Vec<Scenario> = set.iter().map(|e| e.scenario).collect();
                assert_eq!(scen, calibration_scenarios());
            }
            let sky = night
                .exposures
                .iter()
                .position(|e| e.scenario == Scenario::Sky)
                .unwrap();
            assert_eq!(night.exposures[sky + 1].scenario, Scenario::Observation);
            assert!(cal.iter().all(|e| e.index < sky));
        }
    }
    for kind in [TelescopeKind::AT, TelescopeKind::UT] {
        assert!(kinds.contains(&kind), "{kind:?} never drawn");
    }
    for r in [909.0, 303.0, 97.0] {
        assert!(rates.contains(&r), "{r} Hz never chosen");
    }
    // A quarter binaries: 1350 observations, expect ≈ 337 ± 16.
    let frac = binaries as f64 / (binaries + points) as f64;
    assert!((0.2..0.3).contains(&frac), "binary fraction {frac}");
}

#[test]
fn faults_are_planned_as_documented() {
    let plan = plan_archive(&with_faults(), 11);
    let faults: Vec<Fault> = plan
        .nights
        .iter()
        .flat_map(|n| n.exposures.iter().filter_map(|e| e.fault))
        .collect();
    assert_eq!(faults, vec![Fault::Truncated, Fault::Corrupt]);
    assert!(plan.nights[0].exposures.iter().any(|e| e.fault.is_some()));
    let last = plan.nights.last().unwrap();
    assert!(last.calibrations_missing);
    assert!(last.exposures.iter().all(|e| e.scenario.on_sky()));
    assert!(!plan.nights[0].calibrations_missing);
}

#[test]
fn dpr_type_strings_as_eso_writes_them_parse() {
    for (s, t) in [
        ("OBJECT,SINGLE", DprType::Object),
        ("OBJECT,DUAL", DprType::Object),
        ("SKY,SINGLE", DprType::Sky),
        ("SKY,DUAL", DprType::Sky),
        ("DARK", DprType::Dark),
        ("FLAT", DprType::Flat),
        ("P2VM", DprType::P2vm),
        ("WAVE", DprType::Wave),
        ("WAVE,LAMP", DprType::Wave),
        ("PIEZOTF", DprType::Piezotf),
        (" object,single ", DprType::Object),
    ] {
        assert_eq!(DprType::parse(s), Some(t), "{s}");
    }
    assert_eq!(DprType::parse("STD,SINGLE"), None);
    let all = [
        Scenario::Observation,
        Scenario::Sky,
        Scenario::Dark,
        Scenario::Flat(2),
        Scenario::P2vm(1, 3),
        Scenario::Piezotf,
        Scenario::Vltitf,
        Scenario::Wave,
    ];
    let cfg = SimConfig::default();
    for sc in all {
        let h = exposure_header(sc, &cfg, 909, UtcTime::DEFAULT_START);
        assert_eq!(h.dpr_type(), Some(sc.dpr_type()), "{sc:?}");
        assert!(h.check_dpr_type().is_ok());
        assert_eq!(h.string("ESO DPR TECH"), Some("INTERFEROMETRY"));
    }
    assert_eq!(
        exposure_header(Scenario::Observation, &cfg, 0, UtcTime::DEFAULT_START)
            .string("ESO DPR TYPE"),
        Some("OBJECT,SINGLE")
    );
}

#[test]
fn target_keywords_of_observations_and_calibrations() {
    let mut cfg = SimConfig::preset("ut-vibrations").unwrap();
    cfg.kmag = Some(9.25);
    cfg.object.name = "HD 100546".into();
    cfg.object.ra_deg = 173.3557;
    cfg.object.dec_deg = -70.1947;
    let h = exposure_header(Scenario::Observation, &cfg, 0, UtcTime::DEFAULT_START);
    assert_eq!(h.string("OBJECT"), Some("HD 100546"));
    assert_eq!(h.string("ESO FT ROBJ NAME"), Some("HD 100546"));
    assert_eq!(h.float("RA"), Some(173.3557));
    assert_eq!(h.float("DEC"), Some(-70.1947));
    assert_eq!(h.float("EQUINOX"), Some(2000.0));
    // 173.3557° = 11h33m25.368s; −70.1947° = −70°11′40.92″.
    assert_eq!(h.string("ESO FT ROBJ ALPHA"), Some("113325.37"));
    assert_eq!(h.string("ESO FT ROBJ DELTA"), Some("-701140.92"));
    assert_eq!(h.float("ESO FT ROBJ MAG"), Some(9.25));
    assert_eq!(h.string("TELESCOP"), Some("ESO-VLTI-U1234"));
    assert_eq!(h.float("ESO ISS AMBI TAU0 START"), Some(0.006));
    assert_eq!(ra_hms(0.0), "000000.00");
    assert_eq!(ra_hms(359.9999999), "000000.00");
    assert_eq!(dec_dms(0.5), "+003000.00");
    assert_eq!(dec_dms(-0.0001), "-000000.36");
    // Without a K magnitude, the one the photon rate implies (through `sensitivity`).
    let mut c = SimConfig::preset("at-good").unwrap();
    let k = c.kmag_in_effect();
    c.kmag = Some(k);
    assert!((c.photons() - 2000.0).abs() < 1e-6, "{k}: {}", c.photons());
    // A calibration names its type and has no target.
    let d = exposure_header(Scenario::Dark, &cfg, 0, UtcTime::DEFAULT_START);
    assert_eq!(d.string("OBJECT"), Some("DARK"));
    for k in ["RA", "DEC", "ESO FT ROBJ NAME", "ESO FT ROBJ MAG"] {
        assert!(d.get(k).is_none(), "{k} in a dark");
    }
    assert_eq!(
        exposure_header(Scenario::Sky, &cfg, 0, UtcTime::DEFAULT_START).string("OBJECT"),
        Some("HD 100546")
    );
}

struct McapSink<'a>(&'a mut NightLogWriter);
impl FrameSink for McapSink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

struct FitsSink<'a>(&'a mut FitsWriter);
impl FrameSink for FitsSink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

/// A short night of the plan written as a night log, as `simulate archive` does: each
/// exposure's ACQ START, DATE-OBS, MJD-OBS, TPL START and TIM1 START follow its own start, which
/// is the night log's `start_ns`; they increase and are distinct; MJD-OBS is the MJD of
/// DATE-OBS; ACQ END is the start plus the warm-up and the recorded duration.
#[test]
fn a_night_logs_headers_follow_each_exposures_start() {
    let d = tmpdir("night");
    let opts = ArchiveOptions {
        nights: 1,
        calibration_duration_s: 0.05,
        scan_duration_s: 0.05,
        sky_duration_s: 0.05,
        observation_duration_s: (0.1, 0.2),
        ..ArchiveOptions::default()
    };
    let plan = plan_archive(&opts, 5);
    let night = &plan.nights[0];
    let path = d.join(format!("{}.mcap", night.name));
    let mut w = NightLogWriter::create(&path, false).unwrap();
    for e in &night.exposures {
        let mut cfg = e.sim_config(night.telescope);
        cfg.warmup_s = 0.1;
        let n = (cfg.duration_s * cfg.rate_hz).round() as usize;
        let header = exposure_header(e.scenario, &cfg, n, e.start_time());
        let layout = exposure_layout(&simulated_instrument(&cfg, 1));
        w.begin_exposure(&header, &layout, e.start_ns as u64)
            .unwrap();
        let (h, _l, opdc, _t) = run_at(
            e.scenario,
            &cfg,
            e.seed,
            1,
            e.start_time(),
            &mut McapSink(&mut w),
            &mut |_, _| {},
        )
        .unwrap();
        assert_eq!(h, header, "run_at's header is the one written");
        w.write_opdc(&opdc).unwrap();
        w.end_exposure().unwrap();
    }
    w.finish().unwrap();

    let log = NightLog::open(&path).unwrap();
    assert_eq!(log.exposures().len(), night.exposures.len());
    let mut seen = std::collections::HashSet::new();
    let mut last_mjd = 0.0;
    for (info, e) in log.exposures().iter().zip(&night.exposures) {
        let h = &info.header;
        let acq = h.string("ESO PCR ACQ START").unwrap();
        assert_eq!(UtcTime::parse_iso(acq).unwrap().ns() as u64, info.start_ns);
        assert_eq!(info.start_ns as i64, e.start_ns);
        assert_eq!(h.string("DATE-OBS"), Some(acq));
        assert_eq!(h.string("ESO INS TIM1 START"), Some(acq));
        assert_eq!(h.string("ESO TPL START"), Some(&acq[..19]));
        assert_eq!(
            h.string("ARCFILE").unwrap(),
            format!("{}.fits", e.start_time().arcfile_stem())
        );
        let mjd = h.float("MJD-OBS").unwrap();
        assert!((mjd - iso_to_mjd(acq).unwrap()).abs() * 86_400.0 < 1e-5);
        assert!(mjd > last_mjd, "MJD-OBS increases: {mjd} after {last_mjd}");
        last_mjd = mjd;
        assert!(seen.insert(acq.to_string()), "{acq} twice");
        let warm = if e.scenario == Scenario::Observation {
            0.1
        } else {
            0.0
        };
        let end = UtcTime::parse_iso(h.string("ESO PCR ACQ END").unwrap()).unwrap();
        let want = e.start_time().plus_seconds(warm + e.duration_s);
        assert!((end.ns() - want.ns()).abs() < 1000, "{end} vs {want}");
        assert_eq!(e.start_ns % 1_000_000, 0, "starts on whole milliseconds");
        assert_eq!(h.float("EXPTIME"), Some(e.duration_s));
        assert_eq!(info.dpr_type, Some(e.scenario.dpr_type()));
    }
    std::fs::remove_dir_all(&d).unwrap();
}

fn write_fits(path: &Path, sc: Scenario) {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 0.3;
    let header = exposure_header(sc, &cfg, 0, UtcTime::DEFAULT_START);
    let layout = exposure_layout(&simulated_instrument(&cfg, 1));
    let mut w = FitsWriter::create(path, &header, &layout, PixelType::F32, false).unwrap();
    let (_h, _l, opdc, _t) = run_at(
        sc,
        &cfg,
        1,
        1,
        UtcTime::DEFAULT_START,
        &mut FitsSink(&mut w),
        &mut |_, _| {},
    )
    .unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
}

fn read_all(rec: &mut dyn Recording) -> Result<usize, IoError> {
    let mut block = FrameBlock::default();
    let n = rec.n_frames();
    rec.read_frames(0, n, &mut block)?;
    rec.opdc()?;
    Ok(block.len())
}

/// The damaged files of an archive are errors for the readers (FITS and MCAP), never panics;
/// the same file undamaged reads.
#[test]
fn faulty_files_are_errors_for_the_readers() {
    let d = tmpdir("faults");
    for fault in [None, Some(Fault::Truncated), Some(Fault::Corrupt)] {
        let f = d.join(format!("{fault:?}.fits"));
        write_fits(&f, Scenario::Observation);
        if let Some(fault) = fault {
            apply_fault(&f, fault, 3).unwrap();
        }
        let r =
            std::panic::catch_unwind(|| FitsRecording::open(&f).and_then(|mut r| read_all(&mut r)))
                .expect("no panic");
        match fault {
            None => assert_eq!(r.unwrap(), 273),
            Some(_) => {
                let e = r.expect_err("a damaged FITS file must not read");
                assert!(e.to_string().contains(&format!("{fault:?}")), "{e}");
            }
        }

        let m = d.join(format!("{fault:?}.mcap"));
        let mut w = NightLogWriter::create(&m, false).unwrap();
        let cfg = SimConfig {
            duration_s: 0.3,
            ..SimConfig::default()
        };
        let header = exposure_header(Scenario::Dark, &cfg, 0, UtcTime::DEFAULT_START);
        let layout = exposure_layout(&simulated_instrument(&cfg, 1));
        w.begin_exposure(&header, &layout, UtcTime::DEFAULT_START.ns() as u64)
            .unwrap();
        let (_h, _l, opdc, _t) = run_at(
            Scenario::Dark,
            &cfg,
            1,
            1,
            UtcTime::DEFAULT_START,
            &mut McapSink(&mut w),
            &mut |_, _| {},
        )
        .unwrap();
        w.write_opdc(&opdc).unwrap();
        w.end_exposure().unwrap();
        w.finish().unwrap();
        if let Some(fault) = fault {
            apply_fault(&m, fault, 3).unwrap();
        }
        let r = std::panic::catch_unwind(|| {
            NightLog::open(&m).and_then(|log| {
                let mut n = 0;
                for i in 0..log.exposures().len() {
                    n += read_all(&mut log.exposure(i)?)?;
                }
                Ok(n)
            })
        })
        .expect("no panic");
        match fault {
            None => assert_eq!(r.unwrap(), 273),
            Some(_) => {
                let e = r.expect_err("a damaged night log must not read");
                assert!(e.to_string().contains(&format!("{fault:?}")), "{e}");
            }
        }
    }
    std::fs::remove_dir_all(&d).unwrap();
}

/// The SKY scenario: shutters open, no target flux (the truth's photons are zero), the loop
/// idle, the observation's target keywords, `SKY,SINGLE`.
#[test]
fn sky_has_open_shutters_and_no_target_flux() {
    let cfg = SimConfig {
        duration_s: 0.2,
        ..SimConfig::preset("at-good").unwrap()
    };
    let mut blocks: Vec<FrameBlock> = vec![];
    let (h, _l, opdc, truth) = run_at(
        Scenario::Sky,
        &cfg,
        1,
        1,
        UtcTime::DEFAULT_START,
        &mut blocks,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(h.string("ESO DPR TYPE"), Some("SKY,SINGLE"));
    assert_eq!(h.shutters(), [Some(true); 4]);
    assert_eq!(h.string("OBJECT"), Some("SIM-TARGET"));
    assert_eq!(truth.flux.len(), 182);
    assert!(truth.flux.iter().all(|f| f.iter().all(|&x| x == 0.0)));
    assert!(
        opdc.state.unwrap().iter().all(|&s| s == 0),
        "the loop stays idle"
    );
    // Background only: the pixels scatter around the dark level.
    let pix: Vec<f32> = blocks.iter().flat_map(|b| b.pix.iter().copied()).collect();
    let mean = pix.iter().map(|&p| f64::from(p)).sum::<f64>() / pix.len() as f64;
    assert!((mean - cfg.detector.dark_level_adu).abs() < 1.0, "{mean}");
}
