//! Properties of the readers (issue #18 item 5): a valid file with one byte changed or cut
//! short at a random place gives either the same result or a clear error naming the file,
//! never a panic; the streaming readers give, block by block for random block sizes, what one
//! whole read gives. proptest with a fixed seed (the same cases on every run: CI stays
//! deterministic), failures found saved in `tests/proptest-regressions/` and replayed.
//!
//! FITS has no checksum of its data: a changed pixel byte reads as another pixel value, which
//! no reader can tell from the true one; there the property is "no panic, and an error names
//! the file". MCAP chunks carry CRCs: there it is "the same result or an error".

use gravity_ft::config::CoreConfig;
use gravity_ft::instrument::Polarization;
use gravity_ft::io::fits::{FitsRecording, FitsWriter, PixelType};
use gravity_ft::io::mcap::{NightLog, NightLogWriter};
use gravity_ft::io::{FrameBlock, Header, KeyValue, Recording};
use gravity_ft::sim::scenario::{exposure_layout, simulated_instrument, SimConfig};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const FRAMES: usize = 120;

fn dir() -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-properties-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn block(npix: usize, n: usize) -> FrameBlock {
    let mut b = FrameBlock::default();
    for k in 0..n {
        b.time_us.push(1100 * k as i64);
        b.pix
            .extend((0..npix).map(|p| ((k * 31 + p * 7) % 1000) as f32 - 200.0));
    }
    b
}

fn header() -> Header {
    let mut h = Header::default();
    h.set("ESO DPR TYPE", KeyValue::Str("OBJECT".into()), "");
    h.set("ESO FT RATE", KeyValue::Float(0.0011), "");
    h.set("ESO INS DET3 GAIN", KeyValue::Float(7.0), "");
    h
}

/// A small valid recording (120 frames of the simulator's layout), written once.
fn fits_bytes() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let cfg = SimConfig::preset("at-good").unwrap();
        let layout = exposure_layout(&simulated_instrument(&cfg, 1));
        let path = dir().join("base.fits");
        let _ = std::fs::remove_file(&path);
        let mut w = FitsWriter::create(&path, &header(), &layout, PixelType::F32, true).unwrap();
        w.write_frames(&block(layout.npix(), FRAMES)).unwrap();
        w.finish(None, &[]).unwrap();
        std::fs::read(&path).unwrap()
    })
}

/// A small valid night log (two exposures), written once.
fn mcap_bytes() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let cfg = SimConfig::preset("at-good").unwrap();
        let layout = exposure_layout(&simulated_instrument(&cfg, 1));
        assert_eq!(layout.polarization, Polarization::Combined);
        let path = dir().join("base.mcap");
        let _ = std::fs::remove_file(&path);
        let mut w = NightLogWriter::create(&path, true).unwrap();
        for e in 0..2u64 {
            w.begin_exposure(
                &header(),
                &layout,
                1_800_000_000_000_000_000 + e * 1_000_000_000,
            )
            .unwrap();
            w.write_frames(&block(layout.npix(), FRAMES)).unwrap();
            w.end_exposure().unwrap();
        }
        w.finish().unwrap();
        std::fs::read(&path).unwrap()
    })
}

type Read = (Vec<i64>, Vec<f32>);

fn read_recording(rec: &mut dyn Recording) -> Result<Read, gravity_ft::io::IoError> {
    let mut b = FrameBlock::default();
    rec.read_frames(0, rec.n_frames(), &mut b)?;
    rec.opdc()?;
    Ok((b.time_us, b.pix))
}

fn read_fits(path: &Path, mapped: bool) -> Result<Read, gravity_ft::io::IoError> {
    let mut rec = if mapped {
        FitsRecording::open(path)?
    } else {
        FitsRecording::open_unmapped(path)?
    };
    read_recording(&mut rec)
}

fn read_mcap(path: &Path) -> Result<Vec<Read>, gravity_ft::io::IoError> {
    let log = NightLog::open(path)?;
    (0..log.exposures().len())
        .map(|k| read_recording(&mut log.exposure(k)?))
        .collect()
}

/// `bytes` with byte `pos` changed by `xor` (non-zero), or cut at `cut`.
fn damaged(bytes: &[u8], pos: usize, xor: u8, cut: Option<usize>) -> Vec<u8> {
    match cut {
        Some(c) => bytes[..c % bytes.len()].to_vec(),
        None => {
            let mut b = bytes.to_vec();
            let p = pos % b.len();
            b[p] ^= xor;
            b
        }
    }
}

fn unique(name: &str) -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    dir().join(format!("{name}-{}", N.fetch_add(1, Ordering::Relaxed)))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, rng_seed: RngSeed::Fixed(18), ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_recording_is_read_or_refused_by_name(
        pos in any::<usize>(), xor in 1u8.., cut in prop::option::weighted(0.3, any::<usize>()),
        mapped in any::<bool>(),
    ) {
        let path = unique("rec.fits");
        std::fs::write(&path, damaged(fits_bytes(), pos, xor, cut)).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| read_fits(&path, mapped)));
        let _ = std::fs::remove_file(&path);
        match r {
            Err(_) => prop_assert!(false, "the reader panicked"),
            Ok(Err(e)) => prop_assert!(e.to_string().contains("rec.fits"), "{}", e),
            Ok(Ok((t, p))) => {
                // Whatever was read has the shape of the file's frames.
                prop_assert!(t.len() <= FRAMES && p.len() % t.len().max(1) == 0);
            }
        }
    }

    #[test]
    fn a_damaged_night_log_reads_the_same_or_is_refused(
        pos in any::<usize>(), xor in 1u8.., cut in prop::option::weighted(0.3, any::<usize>()),
    ) {
        let whole = read_mcap(&{
            let p = unique("whole.mcap");
            std::fs::write(&p, mcap_bytes()).unwrap();
            p
        }).unwrap();
        let path = unique("log.mcap");
        std::fs::write(&path, damaged(mcap_bytes(), pos, xor, cut)).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| read_mcap(&path)));
        let _ = std::fs::remove_file(&path);
        match r {
            Err(_) => prop_assert!(false, "the reader panicked"),
            Ok(Err(e)) => prop_assert!(e.to_string().contains("log.mcap"), "{}", e),
            // CRC-checked chunks: what reads is what was written (a cut log may hold fewer
            // exposures, each whole).
            Ok(Ok(got)) => {
                prop_assert!(got.len() <= whole.len());
                for (a, b) in got.iter().zip(&whole) {
                    prop_assert!(a == b, "an exposure read differently");
                }
            }
        }
    }

    #[test]
    fn streaming_reads_equal_one_whole_read(
        sizes in prop::collection::vec(1usize..40, 1..12), mapped in any::<bool>(),
    ) {
        let path = unique("stream.fits");
        std::fs::write(&path, fits_bytes()).unwrap();
        let whole = read_fits(&path, mapped).unwrap();
        let log_path = unique("stream.mcap");
        std::fs::write(&log_path, mcap_bytes()).unwrap();
        let log = NightLog::open(&log_path).unwrap();
        let mut recs: Vec<Box<dyn Recording>> = vec![
            Box::new(if mapped { FitsRecording::open(&path) } else { FitsRecording::open_unmapped(&path) }.unwrap()),
            Box::new(log.exposure(1).unwrap()),
        ];
        for rec in &mut recs {
            let (mut t, mut p) = (vec![], vec![]);
            let mut b = FrameBlock::default();
            let (mut start, mut k) = (0, 0);
            loop {
                let n = rec.read_frames(start, sizes[k % sizes.len()], &mut b).unwrap();
                if n == 0 {
                    break;
                }
                t.extend_from_slice(&b.time_us);
                p.extend_from_slice(&b.pix);
                start += n;
                k += 1;
            }
            prop_assert!(t == whole.0 && p == whole.1, "blocks {:?}", sizes);
        }
        let _ = std::fs::remove_file(&path);
        let _ = std::fs::remove_file(&log_path);
    }

    #[test]
    fn any_configuration_text_is_read_or_refused(text in ".{0,400}") {
        let r = catch_unwind(|| CoreConfig::from_toml(&text));
        prop_assert!(r.is_ok(), "from_toml panicked on {:?}", text);
    }

    #[test]
    fn a_damaged_configuration_is_read_or_refused(pos in any::<usize>(), xor in 1u8..) {
        let mut b = CoreConfig::default().to_toml().into_bytes();
        let p = pos % b.len();
        b[p] ^= xor;
        let text = String::from_utf8_lossy(&b).to_string();
        let r = catch_unwind(|| CoreConfig::from_toml(&text));
        prop_assert!(r.is_ok(), "from_toml panicked");
    }
}

/// The readers of calibration products and truth files, on a damaged copy of a real file
/// (`testdata`): `read` returns Ok or an error whose text names the copy, never a panic.
fn damaged_file_is_read_or_refused(
    name: &str,
    original: &str,
    pos: usize,
    xor: u8,
    cut: Option<usize>,
    read: &dyn Fn(&Path) -> Result<(), String>,
) -> Result<(), TestCaseError> {
    static BYTES: OnceLock<std::sync::Mutex<std::collections::HashMap<String, Vec<u8>>>> =
        OnceLock::new();
    let bytes = {
        let mut m = BYTES
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        m.entry(original.to_string())
            .or_insert_with(|| std::fs::read(original).unwrap())
            .clone()
    };
    let path = unique(name);
    std::fs::write(&path, damaged(&bytes, pos, xor, cut)).unwrap();
    let r = catch_unwind(AssertUnwindSafe(|| read(&path)));
    let _ = std::fs::remove_file(&path);
    match r {
        Err(_) => prop_assert!(false, "the reader of {} panicked", name),
        Ok(Err(e)) => prop_assert!(e.contains(name), "{}", e),
        Ok(Ok(())) => {}
    }
    Ok(())
}

const SIM: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/sim");
const ESO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/eso");

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, rng_seed: RngSeed::Fixed(18), ..ProptestConfig::default() })]

    #[test]
    fn damaged_calibration_products_are_read_or_refused(
        pos in any::<usize>(), xor in 1u8.., cut in prop::option::weighted(0.3, any::<usize>()),
        which in 0usize..4,
    ) {
        let (name, original): (&str, String) = match which {
            0 => ("p2vm.fits", format!("{SIM}/p2vm.fits")),
            1 => ("eso-p2vm.fits", format!("{ESO}/gravi_p2vm_map.fits")),
            2 => ("dark.fits", format!("{ESO}/gravi_dark_map.fits")),
            _ => ("piezo.fits", format!("{SIM}/piezo.fits")),
        };
        damaged_file_is_read_or_refused(name, &original, pos, xor, cut, &|p| match which {
            0 | 1 => gravity_ft::calib::product::load_p2vm(p).map(|_| ()).map_err(|e| e.to_string()),
            2 => gravity_ft::calib::load_dark(p).map(|_| ()).map_err(|e| e.to_string()),
            _ => gravity_ft::ident::piezo_fit::load_piezo(p).map(|_| ()).map_err(|e| e.to_string()),
        })?;
    }

    #[test]
    fn a_damaged_truth_file_is_read_or_refused(
        pos in any::<usize>(), xor in 1u8.., cut in prop::option::weighted(0.3, any::<usize>()),
    ) {
        let rec = FitsRecording::open(Path::new(&format!("{SIM}/obs_at_good.fits"))).unwrap();
        let layout = rec.layout().clone();
        damaged_file_is_read_or_refused(
            "obs.truth.fits",
            &format!("{SIM}/obs_at_good.truth.fits"),
            pos,
            xor,
            cut,
            &|p| {
                gravity_ft::sim::truth::read_instrument(p, &layout, 7.0)
                    .map(|_| ())
                    .map_err(|e| e.to_string())
            },
        )?;
    }
}

/// A plain baseline table (`time`, `12`…`34` in rad, `var_12`…) as fit-atmosphere reads it, in
/// `format`, written once.
fn table_bytes(format: gravity_ft::io::columnar::TableFormat) -> &'static [u8] {
    use gravity_ft::io::columnar::{write_table, ColumnSpec, ColumnValues, TableFormat};
    static P: OnceLock<Vec<u8>> = OnceLock::new();
    static C: OnceLock<Vec<u8>> = OnceLock::new();
    let cell = if format == TableFormat::Parquet {
        &P
    } else {
        &C
    };
    cell.get_or_init(|| {
        let n = 300;
        let mut cols = vec![(
            ColumnSpec::f64("time"),
            ColumnValues::F64((0..n).map(|k| k as f64 / 909.0).collect()),
        )];
        for (b, name) in gravity_ft::geometry::BASELINE_NAMES.iter().enumerate() {
            cols.push((
                ColumnSpec::f64(name.to_string()),
                ColumnValues::F64(
                    (0..n)
                        .map(|k| ((k * (b + 1)) as f64 * 0.01).sin())
                        .collect(),
                ),
            ));
            cols.push((
                ColumnSpec::f64(format!("var_{name}")),
                ColumnValues::F64(vec![0.01; n]),
            ));
        }
        let path = dir().join(format!("base.{}", format.extension()));
        let _ = std::fs::remove_file(&path);
        write_table(&path, format, cols, true).unwrap();
        std::fs::read(&path).unwrap()
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, rng_seed: RngSeed::Fixed(18), ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_table_is_read_or_refused(
        pos in any::<usize>(), xor in 1u8.., cut in prop::option::weighted(0.3, any::<usize>()),
        parquet in any::<bool>(),
    ) {
        use gravity_ft::io::columnar::TableFormat;
        // Parquet where the library is built with it (the workspace's tests are).
        let parquet = parquet && cfg!(feature = "parquet");
        let format = if parquet { TableFormat::Parquet } else { TableFormat::Csv };
        let path = unique(&format!("table.{}", format.extension()));
        std::fs::write(&path, damaged(table_bytes(format), pos, xor, cut)).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| {
            gravity_ft::io::table::read_baseline_table(&path, 2.2)
        }));
        let _ = std::fs::remove_file(&path);
        match r {
            Err(_) => prop_assert!(false, "the table reader panicked"),
            Ok(Err(e)) => prop_assert!(e.to_string().contains("table."), "{}", e),
            Ok(Ok(t)) => prop_assert!(t.time_s.len() <= 300),
        }
    }
}
