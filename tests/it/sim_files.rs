//! Simulated files through the readers: the core sees the pixels exactly as stored, and the
//! snapshot in the truth file lets a fresh core reproduce the simulator's commands.

use gravity_ft::config::CoreConfig;
use gravity_ft::io::fits::{write_tables, FitsRecording, FitsWriter, PixelType};
use gravity_ft::io::{FrameBlock, IoError, Recording};
use gravity_ft::rt::{Core, CoreState, Frame};
use gravity_ft::sim::scenario::{run, FrameSink, Scenario, SimConfig};
use gravity_ft::sim::truth::{read_text, truth_tables};

struct Sink<'a>(&'a mut FitsWriter);

impl FrameSink for Sink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

fn replay_reproduces(integer_pixels: bool) {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "gft-simfiles-{}-{integer_pixels}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rec_path = dir.join("obs.fits");
    let truth_path = dir.join("obs.truth.fits");
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 2.0;
    cfg.detector.integer_pixels = integer_pixels;
    let inst = gravity_ft::sim::scenario::simulated_instrument(&cfg, 3);
    let layout = gravity_ft::sim::scenario::exposure_layout(&inst);
    let header = gravity_ft::sim::scenario::exposure_header(
        Scenario::Observation,
        &cfg,
        0,
        gravity_ft::io::UtcTime::DEFAULT_START,
    );
    let px = if integer_pixels {
        PixelType::I16
    } else {
        PixelType::F32
    };
    let mut w = FitsWriter::create(&rec_path, &header, &layout, px, false).unwrap();
    let (_h, _l, opdc, truth) = run(
        Scenario::Observation,
        &cfg,
        9,
        3,
        &mut Sink(&mut w),
        &mut |_, _| {},
    )
    .unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
    write_tables(&truth_path, &header, &truth_tables(&truth), false).unwrap();

    // A fresh core from the truth's configuration, instrument and snapshot.
    let core_cfg = CoreConfig::from_toml(&read_text(&truth_path, "CORE_CONFIG").unwrap()).unwrap();
    let state: CoreState = toml::from_str(&read_text(&truth_path, "CORE_STATE").unwrap()).unwrap();
    let mut core = Core::new(core_cfg, &truth.instrument).unwrap();
    core.restore(state).unwrap();

    let mut rec = FitsRecording::open(&rec_path).unwrap();
    let npix = rec.layout().npix();
    let recorded = rec.opdc().unwrap().unwrap();
    let exact = recorded.sim_u_piezo.as_ref().expect("SIM_U_PIEZO");
    let volts = recorded.piezo_dl_offset.as_ref().unwrap();
    let mut block = FrameBlock::default();
    let mut k = 0;
    let mut worst: f64 = 0.0;
    while rec.read_frames(k, 500, &mut block).unwrap() > 0 {
        for i in 0..block.len() {
            let tm = core
                .step(&Frame {
                    time_s: block.time_us[i] as f64 * 1e-6,
                    pixels: block.frame(i, npix),
                })
                .unwrap();
            for t in 0..4 {
                worst = worst.max((tm.u_piezo[t] - exact[k + i][t]).abs());
                // The float32 OPDC column to its precision.
                let v = volts[k + i][t] as f64;
                assert!(
                    (tm.piezo_volts[t] - v).abs() <= 1e-6 * v.abs().max(1.0),
                    "DIT {}: {} V vs {v}",
                    k + i,
                    tm.piezo_volts[t]
                );
            }
        }
        k += block.len();
    }
    assert_eq!(k, opdc.len());
    assert!(
        worst < 1e-9,
        "recomputed commands differ from the simulator's by {worst} rad"
    );
}

#[test]
fn replay_from_truth_snapshot_reproduces_float_pixels() {
    replay_reproduces(false);
}

#[test]
fn replay_from_truth_snapshot_reproduces_integer_pixels() {
    replay_reproduces(true);
}

/// A recording whose `ESO DPR TYPE` is present but unknown is refused, naming the file, the
/// primary header and the keyword; a missing one (pipeline products) is accepted.
#[test]
fn unknown_dpr_type_is_an_error() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-dpr-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bias.fits");
    let cfg = SimConfig::default();
    let inst = gravity_ft::sim::scenario::simulated_instrument(&cfg, 1);
    let layout = gravity_ft::sim::scenario::exposure_layout(&inst);
    let mut header = gravity_ft::sim::scenario::exposure_header(
        Scenario::Dark,
        &cfg,
        0,
        gravity_ft::io::UtcTime::DEFAULT_START,
    );
    header.set(
        "ESO DPR TYPE",
        gravity_ft::io::KeyValue::Str("BIAS".into()),
        "",
    );
    let mut w = FitsWriter::create(&path, &header, &layout, PixelType::F32, false).unwrap();
    w.write_frames(&FrameBlock {
        time_us: vec![0, 1100],
        pix: vec![0.0; 2 * layout.npix()],
    })
    .unwrap();
    w.finish(None, &[]).unwrap();
    let e = FitsRecording::open(&path).unwrap_err().to_string();
    assert!(
        e.contains("bias.fits")
            && e.contains("primary header")
            && e.contains("ESO DPR TYPE")
            && e.contains("BIAS"),
        "{e}"
    );
    assert!(FitsRecording::open(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/testdata/eso/gravi_dark_map.fits"
    )))
    .is_ok());
}

/// The shipped calibration (testdata/sim/p2vm.fits, made by `calibrate` from simulated
/// calibration files of the same instrument) turns the shipped observation's pixels into fringes:
/// a core built from it reaches TRACKING on the recorded frames, with the S/N the simulator's own
/// instrument gives to within 10 %.
#[test]
fn shipped_p2vm_calibrates_the_shipped_observation() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/sim");
    let product = gravity_ft::calib::load_p2vm(&root.join("p2vm.fits")).unwrap();
    let inst = product.instrument(None, None).unwrap();
    let truth_cfg = CoreConfig::from_toml(
        &read_text(&root.join("obs_at_good.truth.fits"), "CORE_CONFIG").unwrap(),
    )
    .unwrap();
    let mut rec = FitsRecording::open(&root.join("obs_at_good.fits")).unwrap();
    let npix = rec.layout().npix();
    let mut calibrated = Core::new(truth_cfg.clone(), &inst).unwrap();
    let mut block = FrameBlock::default();
    rec.read_frames(0, rec.n_frames(), &mut block).unwrap();
    let mut snr = 0.0;
    let mut last = None;
    for i in 0..block.len() {
        let tm = calibrated
            .step(&Frame {
                time_s: block.time_us[i] as f64 * 1e-6,
                pixels: block.frame(i, npix),
            })
            .unwrap();
        if i >= block.len() - 909 {
            snr += tm.snr.iter().sum::<f64>() / 6.0 / 909.0;
        }
        last = Some(tm);
    }
    assert_eq!(last.unwrap().state, gravity_ft::rt::TrackState::Tracking);
    let truth = gravity_ft::io::fits::read_table(&root.join("obs_at_good.truth.fits"), "TRUTH_DIT")
        .unwrap();
    let (snr_truth, _) = truth.f64_values("SNR").unwrap();
    let n = snr_truth.len() / 6;
    let expect: f64 = snr_truth[(n - 909) * 6..].iter().sum::<f64>() / (909.0 * 6.0);
    assert!(
        (snr / expect - 1.0).abs() < 0.1,
        "S/N with the shipped P2VM {snr:.1}, with the true V2PM {expect:.1}"
    );
}
