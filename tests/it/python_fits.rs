//! An independent reader (astropy) reads what `simulate` writes (DESIGN.md §7): run when
//! `GRAVITY_FT_PYTHON` names a python with astropy and numpy (`.ci/run` makes one); outside CI
//! the test says it is skipped, in CI (`CI` set) a missing interpreter is a failure.

use gravity_ft::instrument::Polarization;
use gravity_ft::io::fits::{FitsRecording, FitsWriter, PixelType};
use gravity_ft::io::{FrameBlock, IoError, KeyValue, Recording};
use gravity_ft::sim::scenario::{
    exposure_header, exposure_layout, run, simulated_instrument, FrameSink, Scenario, SimConfig,
};
use serde_json::json;
use std::path::Path;

struct Sink<'a>(&'a mut FitsWriter);

impl FrameSink for Sink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

pub fn python() -> Option<std::ffi::OsString> {
    match std::env::var_os("GRAVITY_FT_PYTHON") {
        Some(p) => Some(p),
        None if std::env::var_os("CI").is_some() => {
            panic!("CI must set GRAVITY_FT_PYTHON (see .ci/run)")
        }
        None => {
            eprintln!("skipped: set GRAVITY_FT_PYTHON to a python with astropy and numpy");
            None
        }
    }
}

fn check(split: bool, nx: usize, integer: bool) {
    let Some(py) = python() else { return };
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "gft-astropy-{}-{split}-{nx}-{integer}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("obs.fits");
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 0.3;
    cfg.detector.nx = nx;
    cfg.detector.integer_pixels = integer;
    if split {
        cfg.detector.polarization = Polarization::Split;
    }
    let inst = simulated_instrument(&cfg, 1);
    let layout = exposure_layout(&inst);
    let header = exposure_header(Scenario::Observation, &cfg, 0);
    let px = if integer {
        PixelType::I16
    } else {
        PixelType::F32
    };
    let mut w = FitsWriter::create(&path, &header, &layout, px, false).unwrap();
    let (_h, _l, opdc, _t) = run(
        Scenario::Observation,
        &cfg,
        2,
        1,
        &mut Sink(&mut w),
        &mut |_, _| {},
    )
    .unwrap();
    w.finish(Some(&opdc), &[]).unwrap();

    // Expectations from what we wrote, read back through our own reader for the pixels.
    let mut rec = FitsRecording::open(&path).unwrap();
    let npix = rec.layout().npix();
    let mut block = FrameBlock::default();
    rec.read_frames(0, rec.n_frames(), &mut block).unwrap();
    let last = block.len() - 1;
    let mut keywords = serde_json::Map::new();
    for key in [
        "ESO DPR TYPE",
        "ESO FT RATE",
        "ESO FT POLA MODE",
        "ESO INS DET3 GAIN",
        "ESO DET2 SEQ1 DIT",
        "ESO INS SHUT11 ST",
        "ESO FT KAL P1_RESP3",
    ] {
        let v = match header.get(key).unwrap() {
            KeyValue::Str(s) => json!(s),
            KeyValue::Float(x) => json!(x),
            KeyValue::Int(i) => json!(i),
            KeyValue::Bool(b) => json!(b),
        };
        keywords.insert(key.to_string(), v);
    }
    let expect = json!({
        "keywords": keywords,
        "regnames": layout.regions.iter().map(|r| r.regname.clone()).collect::<Vec<_>>(),
        "wavelength_extvers": if split { vec![21, 22] } else { vec![20] },
        "wavelengths_m": layout.wavelengths_m,
        "frames": opdc.len(),
        "sizex": layout.sizex(),
        "sizey": layout.sizey(),
        "times": { "0": block.time_us[0], last.to_string(): block.time_us[last] },
        "pixels": { "0": block.frame(0, npix), last.to_string(): block.frame(last, npix) },
        "opdc_formats": { "TIME": "1J", "STATE": "1J", "OPD": "6E", "PIEZO_DL_OFFSET": "4E", "VLTI_DL_OFFSET": "4E",
                           "KALMAN_OPD": "6E", "KALMAN_PIEZO": "4E", "STEPS": "1J", "BASELINE_STATE": "1J" },
        "opdc_first_row": {
            "OPD": opdc.opd.as_ref().unwrap()[0],
            "PIEZO_DL_OFFSET": opdc.piezo_dl_offset.as_ref().unwrap()[0],
            "STEPS": [opdc.steps.as_ref().unwrap()[0]],
        },
    });
    let expect_path = dir.join("expect.json");
    std::fs::write(&expect_path, serde_json::to_string(&expect).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_fits.py");
    let out = std::process::Command::new(&py)
        .arg(&script)
        .arg(&path)
        .arg(&expect_path)
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "check_fits.py failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("OK"));
}

#[test]
fn astropy_reads_combined_nx1_float() {
    check(false, 1, false);
}

#[test]
fn astropy_reads_split_nx2_integer() {
    check(true, 2, true);
}
