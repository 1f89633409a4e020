//! Writes the seed corpora of the fuzz targets into `fuzz/corpus/<target>/` from `testdata/`
//! (fuzz/README.md): every seed small (well under 1 MB), so that AFL's executions stay fast.
//! Run from `fuzz/`: `make_seeds` (no arguments).
//!
//! The shipped recording is 2 MB, so the FITS and MCAP seeds are its first frames rewritten
//! through the library's own writers; the truth seed is the shipped truth file without its
//! per-DIT table (which the readers under test do not open).

use std::path::{Path, PathBuf};

use gravity_ft::io::columnar::{self, ColumnSpec, ColumnValues, TableFormat};
use gravity_ft::io::fits::{self, FitsRecording};
use gravity_ft::io::{FrameBlock, Header, IoError, Layout, Opdc, Recording};

/// The first `n` frames (and OPDC rows) of a recording.
struct Head<R> {
    inner: R,
    n: usize,
}

impl<R: Recording> Recording for Head<R> {
    fn source(&self) -> String {
        self.inner.source()
    }
    fn header(&self) -> &Header {
        self.inner.header()
    }
    fn layout(&self) -> &Layout {
        self.inner.layout()
    }
    fn n_frames(&self) -> usize {
        self.inner.n_frames().min(self.n)
    }
    fn pixel_ceiling(&self) -> Option<f64> {
        self.inner.pixel_ceiling()
    }
    fn read_frames(
        &mut self,
        start: usize,
        max: usize,
        block: &mut FrameBlock,
    ) -> Result<usize, IoError> {
        let n = self.n_frames();
        if start >= n {
            block.clear();
            return Ok(0);
        }
        self.inner.read_frames(start, max.min(n - start), block)
    }
    fn frame_times(&mut self) -> Result<Vec<i64>, IoError> {
        let mut t = self.inner.frame_times()?;
        t.truncate(self.n);
        Ok(t)
    }
    fn opdc_len(&mut self) -> Result<usize, IoError> {
        Ok(self.inner.opdc_len()?.min(self.n))
    }
    fn read_opdc(&mut self, start: usize, max: usize) -> Result<Option<Opdc>, IoError> {
        let n = self.opdc_len()?;
        self.inner
            .read_opdc(start.min(n), max.min(n.saturating_sub(start)))
    }
}

fn dir(target: &str) -> PathBuf {
    let d = Path::new("corpus").join(target);
    std::fs::create_dir_all(&d).expect("corpus directory");
    d
}

fn copy(from: &str, target: &str, name: &str) {
    std::fs::copy(Path::new("../testdata").join(from), dir(target).join(name)).expect(from);
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let obs = Path::new("../testdata/sim/obs_at_good.fits");
    // FITS recordings: 12 frames of the shipped observation, with its OPDC rows.
    let small = dir("fits_mapped").join("obs12.fits");
    let mut head = Head {
        inner: FitsRecording::open(obs)?,
        n: 12,
    };
    fits::write_recording(&mut head, &small, true)?;
    std::fs::copy(&small, dir("fits_cfitsio").join("obs12.fits"))?;
    copy("eso/gravi_dark_map.fits", "fits_mapped", "dark_map.fits");
    copy("eso/gravi_dark_map.fits", "fits_cfitsio", "dark_map.fits");
    // ESO products.
    copy("eso/gravi_p2vm_map.fits", "p2vm", "eso_p2vm.fits");
    copy("sim/p2vm.fits", "p2vm", "sim_p2vm.fits");
    copy("eso/gravi_dark_map.fits", "dark", "eso_dark_map.fits");
    std::fs::copy(&small, dir("dark").join("obs12.fits"))?;

    // A night log of two exposures of 8 frames each.
    let night = dir("mcap").join("night2.mcap");
    let mut w = gravity_ft::io::mcap::NightLogWriter::create(&night, true)?;
    let mut rec = FitsRecording::open(obs)?;
    let mut block = FrameBlock::default();
    for (k, start_ns) in [(0usize, 1_000_000_000u64), (1, 2_000_000_000)] {
        w.begin_exposure(rec.header(), rec.layout(), start_ns)?;
        rec.read_frames(k * 8, 8, &mut block)?;
        let t0 = block.time_us[0];
        for t in &mut block.time_us {
            *t -= t0;
        }
        w.write_frames(&block)?;
        if let Some(mut o) = rec.read_opdc(k * 8, 8)? {
            let t0 = o.time_us[0];
            for t in &mut o.time_us {
                *t -= t0;
            }
            w.write_opdc(&o)?;
        }
        w.end_exposure()?;
    }
    w.finish()?;

    // Tables: fit-atmosphere's baseline table, in both formats, with the noise columns.
    let n = 16;
    let mut cols = vec![(
        ColumnSpec::f64("time"),
        ColumnValues::F64((0..n).map(|i| i as f64 * 0.0011).collect()),
    )];
    for b in ["12", "13", "14", "23", "24", "34"] {
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.3).sin()).collect();
        cols.push((ColumnSpec::f64(b), ColumnValues::F64(v)));
        cols.push((
            ColumnSpec::f64(format!("var_{b}")),
            ColumnValues::F64(vec![0.01; n]),
        ));
    }
    cols.push((
        ColumnSpec::str("scope"),
        ColumnValues::Str(vec!["exposure".into(); n]),
    ));
    cols.push((
        ColumnSpec::i64("frame"),
        ColumnValues::I64((0..n as i64).collect()),
    ));
    cols.push((
        ColumnSpec::bool("tracking"),
        ColumnValues::Bool(vec![true; n]),
    ));
    columnar::write_table_with_metadata(
        &dir("parquet").join("baselines.parquet"),
        TableFormat::Parquet,
        cols.clone(),
        vec![("gravity_ft.night".into(), "2026-12-24".into())],
        true,
    )?;
    columnar::write_table(
        &dir("csv").join("baselines.csv"),
        TableFormat::Csv,
        cols,
        true,
    )?;

    // TOML: the default configuration, and the configuration and snapshot of the truth file.
    let truth = Path::new("../testdata/sim/obs_at_good.truth.fits");
    let toml = dir("toml");
    std::fs::write(
        toml.join("default.toml"),
        gravity_ft::config::CoreConfig::default().to_toml(),
    )?;
    std::fs::write(
        toml.join("core_config.toml"),
        gravity_ft::sim::truth::read_text(truth, "CORE_CONFIG")?,
    )?;
    std::fs::write(
        toml.join("core_state.toml"),
        gravity_ft::sim::truth::read_text(truth, "CORE_STATE")?,
    )?;

    // The truth file without TRUTH_DIT.
    let header = fits::read_primary_header(truth)?;
    let mut tables = vec![];
    for name in fits::extension_names(truth)? {
        if name.starts_with("TRUTH_") && name != "TRUTH_DIT" {
            tables.push(fits::read_table(truth, &name)?);
        }
    }
    fits::write_tables(&dir("truth").join("truth.fits"), &header, &tables, true)?;
    Ok(())
}
