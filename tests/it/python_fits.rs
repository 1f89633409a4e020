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
    let header = exposure_header(
        Scenario::Observation,
        &cfg,
        0,
        gravity_ft::io::UtcTime::DEFAULT_START,
    );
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
    // 16-bit integer storage clips at 32767: replay's default saturation level.
    assert_eq!(rec.pixel_ceiling(), integer.then_some(f64::from(i16::MAX)));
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
        "TELESCOP",
        "OBJECT",
        "RA",
        "DEC",
        "EQUINOX",
        "DATE-OBS",
        "MJD-OBS",
        "EXPTIME",
        "ARCFILE",
        "ESO DPR TECH",
        "ESO TPL START",
        "ESO PCR ACQ START",
        "ESO PCR ACQ END",
        "ESO FT ROBJ NAME",
        "ESO FT ROBJ ALPHA",
        "ESO FT ROBJ DELTA",
        "ESO FT ROBJ MAG",
        "ESO ISS AMBI TAU0 START",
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
        // astropy's own reading of the times: MJD-OBS is the MJD of DATE-OBS and of ACQ START.
        "mjd_of_date_obs": header.float("MJD-OBS").unwrap(),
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

/// Unsigned 16-bit pixels as astropy writes them (`I` with `TZERO = 32768`): read as the values
/// written, and their ceiling is 65535, not the 32767 of the raw signed storage.
#[test]
fn unsigned_16_bit_pixels_from_astropy_and_their_ceiling() {
    let Some(py) = python() else { return };
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-astropy-u16-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/sim/obs_at_good.fits");
    let dst = dir.join("u16.fits");
    let script = r#"
import sys
import numpy as np
from astropy.io import fits
src, dst = sys.argv[1], sys.argv[2]
with fits.open(src) as h:
    t = h["IMAGING_DATA_FT"]
    pix = t.data["PIX"]
    u = np.clip(np.round(pix[:50]) + 40000, 0, 65535).astype(np.uint16)
    u[3, 0, 5] = 65535
    cols = [fits.Column(name="TIME", format="1J", array=t.data["TIME"][:50]),
            fits.Column(name="PIX", format=f"{u[0].size}I", dim=t.columns["PIX"].dim,
                        bzero=32768, array=u)]
    new = fits.BinTableHDU.from_columns(cols, header=fits.Header([("EXTNAME", "IMAGING_DATA_FT")]))
    hdus = [new if x.name == "IMAGING_DATA_FT" else x for x in h if x.name != "OPDC"]
    fits.HDUList(hdus).writeto(dst)
"#;
    let out = std::process::Command::new(&py)
        .arg("-c")
        .arg(script)
        .arg(&src)
        .arg(&dst)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "astropy failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut original = FitsRecording::open(&src).unwrap();
    let mut rec = FitsRecording::open(&dst).unwrap();
    assert_eq!(rec.pixel_ceiling(), Some(f64::from(u16::MAX)));
    assert_eq!(
        original.pixel_ceiling(),
        None,
        "the sample stores float32 pixels"
    );
    let npix = rec.layout().npix();
    let (mut a, mut b) = (FrameBlock::default(), FrameBlock::default());
    assert_eq!(rec.read_frames(0, 50, &mut b).unwrap(), 50);
    original.read_frames(0, 50, &mut a).unwrap();
    for (i, (x, y)) in a.pix.iter().zip(&b.pix).enumerate() {
        let want = if i == 3 * npix + 5 {
            65535.0
        } else {
            (x.round() + 40000.0).clamp(0.0, 65535.0)
        };
        assert_eq!(*y, want as f32, "pixel {i}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
