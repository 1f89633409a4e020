//! The fuzz targets' entry points: each feeds bytes to one of the library's public readers and
//! asks only that it returns (`Ok` or `Err`), without a panic or a signal.
//!
//! This file is shared, not copied: the AFL harnesses (`fuzz/src/bin/*.rs`) call it through
//! `gravity_ft_fuzz`, and the normal test suite includes it by path
//! (`tests/it/fuzz_regressions.rs`) to replay `fuzz/regressions/` on the same entry points, so
//! that CI needs no fuzzer. It depends on `gravity_ft` and `std` only.

use std::path::{Path, PathBuf};

use gravity_ft::io::fits::FitsRecording;
use gravity_ft::io::{FrameBlock, Recording};

/// Every target, by the name of its harness and its regression folder.
pub const TARGETS: &[&str] = &[
    "fits_mapped",
    "fits_cfitsio",
    "p2vm",
    "dark",
    "mcap",
    "parquet",
    "csv",
    "toml",
    "truth",
];

/// Frames and OPDC rows read at most per input: a crafted header may claim billions of rows,
/// and a reader that would go through them all in order is not a bug, only slow.
const MAX_ROWS: usize = 2048;

/// Run target `name` on `data`. Returns false for an unknown name.
pub fn run(name: &str, data: &[u8]) -> bool {
    match name {
        "fits_mapped" => with_file(data, "fits", |p| recording(FitsRecording::open(p))),
        "fits_cfitsio" => with_file(data, "fits", |p| recording(FitsRecording::open_unmapped(p))),
        "p2vm" => with_file(data, "fits", p2vm),
        "dark" => with_file(data, "fits", dark),
        "mcap" => with_file(data, "mcap", mcap),
        "parquet" => with_file(data, "parquet", table),
        "csv" => with_file(data, "csv", table),
        "toml" => toml(data),
        "truth" => with_file(data, "fits", truth),
        _ => return false,
    }
    true
}

/// The readers take paths: the input goes to a file of this process's own (in `/dev/shm`
/// where it exists, so that an execution costs no disk write), removed after the read, so that
/// the many processes of a fuzzing campaign leave nothing behind (AFL runs one input at a
/// time in a process, and the regression test replays its files one after the other); the
/// files of crashed executions are swept by the next process.
fn with_file(data: &[u8], ext: &str, f: impl FnOnce(&Path)) {
    let base = Path::new("/dev/shm");
    let base = if base.is_dir() {
        base.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    // An execution that crashed or was stopped for a hang left its file: once per process,
    // those of processes that are gone are removed.
    static SWEEP: std::sync::Once = std::sync::Once::new();
    SWEEP.call_once(|| {
        for e in std::fs::read_dir(&base).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let pid = name
                .strip_prefix("gravity-ft-fuzz-")
                .and_then(|r| r.split('.').next())
                .and_then(|p| p.parse::<u32>().ok());
            if pid.is_some_and(gravity_ft::io::atomic::process_gone) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    });
    let path: PathBuf = base.join(format!("gravity-ft-fuzz-{}.{ext}", std::process::id()));
    std::fs::write(&path, data).expect("the scratch directory is writable");
    f(&path);
    let _ = std::fs::remove_file(&path);
}

/// What a replay asks of a recording: its header and layout, frames in blocks, all frame
/// times, the OPDC table in blocks.
fn exercise(rec: &mut dyn Recording) {
    let _ = rec.source();
    let _ = rec.header().dpr_type();
    let _ = rec.header().polarization();
    let _ = rec.header().ft_period_s();
    let _ = rec.header().gain();
    let _ = rec.header().piezo_taps();
    let _ = rec.layout().validate();
    let _ = rec.layout().outputs();
    let _ = rec.pixel_ceiling();
    let n = rec.n_frames().min(MAX_ROWS);
    let mut block = FrameBlock::default();
    let mut start = 0;
    while start < n {
        match rec.read_frames(start, 256.min(n - start), &mut block) {
            Ok(0) | Err(_) => break,
            Ok(k) => start += k,
        }
    }
    if rec.n_frames() <= MAX_ROWS {
        let _ = rec.frame_times();
    }
    if let Ok(m) = rec.opdc_len() {
        let m = m.min(MAX_ROWS);
        let mut start = 0;
        while start < m {
            match rec.read_opdc(start, 256.min(m - start)) {
                Ok(Some(o)) if !o.is_empty() => start += o.len(),
                _ => break,
            }
        }
    }
}

/// Both FITS targets: what a replay asks, and the questions only a FITS recording answers.
fn recording(rec: Result<FitsRecording, gravity_ft::io::IoError>) {
    if let Ok(mut rec) = rec {
        let _ = (rec.reads_mapped(), rec.has_opdc(), rec.wavelengths_known());
        exercise(&mut rec);
    }
}

/// `calibrate`'s and `replay`'s use of a P2VM product: load, the V2PM and P2VM per channel,
/// the coherence average, an instrument from the product's own dark.
fn p2vm(path: &Path) {
    if let Ok(p) = gravity_ft::calib::product::load_p2vm(path) {
        let _ = p.nwave();
        let _ = p.coherence_avg();
        let v2pm = p.v2pm();
        if v2pm.len() <= 64 {
            let _ = p.p2vm();
        }
        let _ = p.instrument(None, None);
    }
}

/// `replay --dark`: the ESO dark map reader and the dark loader (dark map or DARK exposure).
fn dark(path: &Path) {
    let _ = gravity_ft::io::fits::read_dark_map(path);
    let _ = gravity_ft::calib::load_dark(path);
}

/// A night log: open it, then each exposure (at most 4) as a recording.
fn mcap(path: &Path) {
    let Ok(night) = gravity_ft::io::mcap::NightLog::open(path) else {
        return;
    };
    let _ = night.events().len();
    for i in 0..night.exposures().len().min(4) {
        if let Ok(mut rec) = night.exposure(i) {
            let _ = rec.info();
            exercise(&mut rec);
        }
    }
}

/// A table (the format from the extension): the columnar reader, its metadata, and
/// fit-atmosphere's baseline-table reader over it.
fn table(path: &Path) {
    let _ = gravity_ft::io::columnar::read_table(path);
    let _ = gravity_ft::io::columnar::read_metadata(path);
    let _ = gravity_ft::io::table::read_baseline_table(path, 2.2);
}

/// A core configuration and a core snapshot, as `--config` and `--initial-state` read them.
fn toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(cfg) = gravity_ft::config::CoreConfig::from_toml(text) {
        let _ = cfg.n_dit();
        let _ = cfg.to_toml();
    }
    let _ = ::toml::from_str::<gravity_ft::rt::CoreState>(text);
}

/// A truth file, as `replay --p2vm FILE.truth.fits --initial-state FILE.truth.fits` reads it:
/// its TOML documents, the configuration and the snapshot in them, and the instrument, on a
/// layout whose shape is taken from the file's own tables (so that the shape checks pass and
/// the reader goes on).
fn truth(path: &Path) {
    use gravity_ft::instrument::{Instrument, Polarization};
    let _ = gravity_ft::io::fits::is_truth_file(path);
    let _ = gravity_ft::sim::truth::has_exposure(path, 0);
    for name in ["CORE_STATE", "CORE_CONFIG", "SIM_CONFIG"] {
        if let Ok(text) = gravity_ft::sim::truth::read_text(path, name) {
            toml(text.as_bytes());
        }
    }
    let rows = gravity_ft::io::fits::read_table(path, "TRUTH_V2PM").map(|t| t.nrows());
    let npix = gravity_ft::io::fits::read_table(path, "TRUTH_BACKGROUND")
        .ok()
        .and_then(|t| t.f64_values("MEAN").map(|v| v.0.len()));
    let (Ok(nwave), Some(npix)) = (rows, npix) else {
        return;
    };
    if nwave == 0 || nwave > 64 {
        return;
    }
    let nx = (npix / (24 * nwave)).clamp(1, 16);
    let layout = gravity_ft::sim::scenario::exposure_layout(&Instrument::ideal(
        nwave,
        Polarization::Combined,
        nx,
    ));
    let _ = gravity_ft::sim::truth::read_instrument(path, &layout, 1.0);
}
