//! FITS recordings and tables: round trips, the ESO pipeline's files, bad input, fitsverify.

use gravity_ft::instrument::{Polarization, ESO_REGION_ORDER};
use gravity_ft::io::fits::{
    read_dark_map, read_primary_header, read_table, read_table_version, write_tables, Column,
    ColumnData, FitsRecording, FitsWriter, PixelType, Table, TablesWriter,
};
use gravity_ft::io::{
    DetectorRegion, FrameBlock, Header, IoError, KeyValue, Layout, Opdc, Recording,
};
use std::path::{Path, PathBuf};

const ESO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/eso");

/// A fresh directory for one test, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("gft-fits-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }

    fn file(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    fn entries(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&self.0)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn layout(nwave: usize, nx: usize, polarization: Polarization) -> Layout {
    let mut regions = Vec::new();
    for name in ESO_REGION_ORDER {
        let b = name.as_bytes();
        let ports = [(b[0] - b'0') as i32, (b[1] - b'0') as i32];
        let suffixes: &[&str] = match polarization {
            Polarization::Combined => &["C"],
            Polarization::Split => &["S", "P"],
        };
        for s in suffixes {
            regions.push(DetectorRegion {
                region: regions.len() as i32 + 1,
                detector: 3,
                ports,
                correlation: 2,
                regname: format!("{name}-{s}"),
                center: [60.0, 1.0 + 5.0 * regions.len() as f64],
            });
        }
    }
    Layout {
        regions,
        wavelengths_m: (0..nwave)
            .map(|j| 1.99e-6 + 0.46e-6 * j as f64 / (nwave - 1) as f64)
            .collect(),
        bandwidths_m: vec![0.085e-6; nwave],
        nx,
        polarization,
    }
}

/// A header with every kind of keyword.
fn header(pol: Polarization) -> Header {
    let mut h = Header::default();
    let mode = match pol {
        Polarization::Combined => "COMBINED",
        Polarization::Split => "SPLIT",
    };
    h.set("OBJECT", KeyValue::Str("HD 12345".into()), "target");
    h.set("EQUINOX", KeyValue::Int(2000), "");
    h.set("MJD-OBS", KeyValue::Float(57650.69030669), "Obs start");
    h.set("ESO DPR TYPE", KeyValue::Str("OBJECT".into()), "DPR type");
    h.set("ESO FT POLA MODE", KeyValue::Str(mode.into()), "");
    h.set(
        "ESO FT RATE",
        KeyValue::Float(0.0011),
        "Fringe tracker rate",
    );
    h.set(
        "ESO DET3 SEQ1 DIT",
        KeyValue::Float(0.00085),
        "[s] Integration time",
    );
    h.set(
        "ESO INS DET3 GAIN",
        KeyValue::Float(0.038),
        "Gain in e-/ADU",
    );
    h.set("ESO INS SHUT11 ST", KeyValue::Bool(true), "Shutter open.");
    h.set("ESO INS SHUT12 ST", KeyValue::Bool(false), "Shutter open.");
    h.set("ESO DET3 SEQ1 NX", KeyValue::Int(32), "");
    h.set("ESO FT KAL P1_RESP1", KeyValue::Float(-1.25e-7), "tap");
    h.set("ESO TEST BIG", KeyValue::Int(-9_007_199_254_740_993), "");
    h.set("ESO TEST AVOGADRO", KeyValue::Float(6.02214076e23), "");
    h.set(
        "ESO TEST QUOTE",
        KeyValue::Str("it's 'quoted'".into()),
        "µs and ±",
    );
    h.set("ESO TEST EMPTY", KeyValue::Str(String::new()), "");
    h.set(
        "ESO TEST LONG",
        KeyValue::Str("x".repeat(150) + "-end"),
        "a long string",
    );
    h.set("LONGNAME9", KeyValue::Int(9), "more than 8 characters");
    h.set(
        "ESO PCR ACQ START",
        KeyValue::Str("2016-09-19T16:34:02.497933".into()),
        "",
    );
    for n in 1..=4 {
        h.set(
            &format!("ESO ISS CONF STATION{n}"),
            KeyValue::Str(["A0", "G1", "J2", "K0"][n - 1].into()),
            "",
        );
        h.set(
            &format!("ESO ISS CONF T{n}NAME"),
            KeyValue::Str(format!("AT{n}")),
            "",
        );
    }
    h.keywords.push(gravity_ft::io::Keyword {
        name: "COMMENT".into(),
        value: KeyValue::Str("written by the gravity-ft tests".into()),
        comment: String::new(),
    });
    h.keywords.push(gravity_ft::io::Keyword {
        name: "HISTORY".into(),
        value: KeyValue::Str("step 1".into()),
        comment: String::new(),
    });
    h
}

/// Pixel p of frame k (+0.25 for float pixels): distinct values within the 1I range.
fn pixel(k: usize, p: usize, frac: f32) -> f32 {
    ((k * 1000 + p) % 30_000) as f32 + frac - 5000.0
}

/// Frames with distinct values.
fn frames(l: &Layout, start: usize, n: usize, frac: f32) -> FrameBlock {
    let npix = l.npix();
    FrameBlock {
        time_us: (start..start + n).map(|k| 1000 + 1100 * k as i64).collect(),
        pix: (start..start + n)
            .flat_map(|k| (0..npix).map(move |p| pixel(k, p, frac)))
            .collect(),
    }
}

fn full_opdc(n: usize) -> Opdc {
    Opdc {
        time_us: (0..n).map(|k| 1000 + 1100 * k as i64).collect(),
        state: Some((0..n).map(|k| (k % 3) as i32).collect()),
        opd: Some(
            (0..n)
                .map(|k| std::array::from_fn(|b| k as f32 * 0.01 + b as f32))
                .collect(),
        ),
        piezo_dl_offset: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| k as f32 * 1e-3 - t as f32))
                .collect(),
        ),
        vlti_dl_offset: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| k as f32 * 1e-7 + t as f32 * 1e-6))
                .collect(),
        ),
        kalman_opd: Some(
            (0..n)
                .map(|k| std::array::from_fn(|b| -(k as f32) - b as f32 * 0.5))
                .collect(),
        ),
        kalman_piezo: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| (k * t) as f32))
                .collect(),
        ),
        steps: Some((0..n).map(|k| (k as i32 * 0x1111) & 0xF_FFFF).collect()),
        baseline_state: Some((0..n).map(|k| (k as i32) & 0x7FF).collect()),
        sim_u_piezo: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| std::f64::consts::PI * k as f64 / (t + 3) as f64))
                .collect(),
        ),
        sim_dl: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| 1e-7 / 3.0 * (k + t) as f64))
                .collect(),
        ),
    }
}

fn assert_layout_eq(got: &Layout, want: &Layout) {
    assert_eq!(got.regions, want.regions);
    assert_eq!(got.nx, want.nx);
    assert_eq!(got.polarization, want.polarization);
    assert_eq!(got.wavelengths_m.len(), want.wavelengths_m.len());
    // OI_WAVELENGTH is 1E, as in ESO files.
    for (a, b) in got.wavelengths_m.iter().zip(&want.wavelengths_m) {
        assert!((a - b).abs() < 1e-7 * b, "{a} vs {b}");
    }
    for (a, b) in got.bandwidths_m.iter().zip(&want.bandwidths_m) {
        assert!((a - b).abs() < 1e-7 * b, "{a} vs {b}");
    }
}

fn write_recording(
    path: &Path,
    l: &Layout,
    pixels: PixelType,
    n: usize,
    opdc: Option<&Opdc>,
    frac: f32,
) {
    let mut w = FitsWriter::create(path, &header(l.polarization), l, pixels, false).unwrap();
    let mut k = 0;
    while k < n {
        let m = 37.min(n - k);
        w.write_frames(&frames(l, k, m, frac)).unwrap();
        k += m;
    }
    assert_eq!(w.frames_written(), n);
    w.finish(opdc, &[]).unwrap();
}

fn err_text<T: std::fmt::Debug>(r: Result<T, IoError>) -> String {
    r.expect_err("expected an error").to_string()
}

#[test]
fn header_keywords_of_every_type_round_trip() {
    let dir = TempDir::new("header");
    let path = dir.file("h.fits");
    let h = header(Polarization::Combined);
    write_tables(&path, &h, &[], false).unwrap();
    let back = read_primary_header(&path).unwrap();
    assert_eq!(
        back.keywords.len(),
        h.keywords.len(),
        "{:#?}",
        back.keywords
    );
    for (a, b) in back.keywords.iter().zip(&h.keywords) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.value, b.value, "{}", a.name);
    }
    // Comments are free text: non-ASCII characters are transliterated.
    assert_eq!(
        back.keywords
            .iter()
            .find(|k| k.name == "ESO TEST QUOTE")
            .unwrap()
            .comment,
        "us and ?"
    );
    assert_eq!(back.float("ESO FT RATE"), Some(0.0011));
    assert_eq!(back.shutters(), [Some(true), Some(false), None, None]);
    // On disk: HIERARCH cards and logical values as T/F.
    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    assert!(
        text.contains("HIERARCH ESO DPR TYPE = 'OBJECT"),
        "HIERARCH card"
    );
    assert!(
        text.contains("HIERARCH ESO INS SHUT11 ST = T"),
        "logical card"
    );
    assert!(
        text.contains("HIERARCH LONGNAME9 =         9"),
        "long standard-looking name"
    );
    assert!(text.contains("CONTINUE  'xxx"), "long string");
}

#[test]
fn recordings_round_trip_in_every_layout_and_pixel_type() {
    let dir = TempDir::new("layouts");
    for pol in [Polarization::Combined, Polarization::Split] {
        for nx in [1, 2] {
            for (pixels, frac) in [
                (PixelType::F32, 0.25),
                (PixelType::I16, 0.0),
                (PixelType::I32, 0.0),
            ] {
                let l = layout(if pol == Polarization::Split { 5 } else { 6 }, nx, pol);
                let path = dir.file(&format!("{pol:?}-{nx}-{pixels:?}.fits"));
                let n = 90;
                write_recording(&path, &l, pixels, n, None, frac);
                let mut r = FitsRecording::open(&path).unwrap();
                assert!(r.wavelengths_known());
                assert_layout_eq(r.layout(), &l);
                assert_eq!(
                    r.layout().npix(),
                    24 * nx * l.wavelengths_m.len() * pol.count()
                );
                assert_eq!(r.n_frames(), n);
                assert_eq!(r.header().polarization(), pol);
                assert_eq!(r.header().string("ESO DPR TYPE"), Some("OBJECT"));
                let mut b = FrameBlock::default();
                assert_eq!(r.read_frames(0, n + 10, &mut b).unwrap(), n);
                let want = frames(&l, 0, n, frac);
                if pixels == PixelType::I16 {
                    // 16-bit: values beyond the range do not occur in these frames.
                    assert!(
                        want.pix.iter().all(|x| x.abs() < 32767.0),
                        "test frames fit in 1I"
                    );
                }
                assert_eq!(b, want, "{pol:?} nx={nx} {pixels:?}");
                assert_eq!(r.frame_times().unwrap(), want.time_us);
                // The memory-mapped reader and cfitsio's agree, from any first row.
                assert!(r.reads_mapped());
                let mut u = FitsRecording::open_unmapped(&path).unwrap();
                assert!(!u.reads_mapped());
                let mut c = FrameBlock::default();
                for start in [0, 1, 37, 89] {
                    r.read_frames(start, 40, &mut b).unwrap();
                    u.read_frames(start, 40, &mut c).unwrap();
                    assert_eq!(b, c, "{pol:?} nx={nx} {pixels:?} from {start}");
                }
                assert!(r.opdc().unwrap().is_none());
                // Split polarization: OI_WAVELENGTH 21 and 22 share the channels.
                if pol == Polarization::Split {
                    let w21 = read_table_version(&path, "OI_WAVELENGTH", 21).unwrap();
                    let w22 = read_table_version(&path, "OI_WAVELENGTH", 22).unwrap();
                    assert_eq!(w21.columns, w22.columns);
                } else {
                    read_table_version(&path, "OI_WAVELENGTH", 20).unwrap();
                }
            }
        }
    }
}

#[test]
fn integer_pixels_that_do_not_fit_are_refused() {
    let dir = TempDir::new("i16");
    let l = layout(5, 1, Polarization::Combined);
    let path = dir.file("x.fits");
    let mut w =
        FitsWriter::create(&path, &header(l.polarization), &l, PixelType::I16, false).unwrap();
    let mut b = frames(&l, 0, 2, 0.0);
    b.pix[130] = 40000.0;
    let m = err_text(w.write_frames(&b));
    assert!(
        m.contains("x.fits") && m.contains("IMAGING_DATA_FT") && m.contains("PIX"),
        "{m}"
    );
    b.pix[130] = f32::NAN;
    assert!(err_text(w.write_frames(&b)).contains("PIX"));
    drop(w);
    assert!(dir.entries().is_empty(), "{:?}", dir.entries());
}

#[test]
fn opdc_round_trips_with_all_and_with_some_columns() {
    let dir = TempDir::new("opdc");
    let l = layout(6, 1, Polarization::Combined);
    let n = 50;
    let full = full_opdc(n);
    let mut partial = Opdc {
        time_us: full.time_us.clone(),
        ..Default::default()
    };
    partial.state = full.state.clone();
    partial.piezo_dl_offset = full.piezo_dl_offset.clone();
    partial.sim_dl = full.sim_dl.clone();
    let time_only = Opdc {
        time_us: full.time_us.clone(),
        ..Default::default()
    };
    for (name, o) in [("full", &full), ("partial", &partial), ("time", &time_only)] {
        let path = dir.file(&format!("{name}.fits"));
        write_recording(&path, &l, PixelType::F32, n, Some(o), 0.5);
        let mut r = FitsRecording::open(&path).unwrap();
        assert!(r.has_opdc());
        let back = r.opdc().unwrap().unwrap();
        assert_eq!(&back, o, "{name}");
        assert_eq!(back.columns_present(), o.columns_present());
        // The same from the memory map and through cfitsio, from any row.
        let mut u = FitsRecording::open_unmapped(&path).unwrap();
        for start in [0, 1, 17, 49] {
            assert_eq!(
                r.read_opdc(start, 20).unwrap(),
                u.read_opdc(start, 20).unwrap(),
                "{name} from {start}"
            );
        }
    }
    // The double-precision columns are exact.
    let path = dir.file("full.fits");
    let t = read_table(&path, "OPDC").unwrap();
    assert!(matches!(
        t.column("SIM_U_PIEZO").unwrap().data,
        ColumnData::F64 { repeat: 4, .. }
    ));
    assert!(matches!(
        t.column("OPD").unwrap().data,
        ColumnData::F32 { repeat: 6, .. }
    ));
    assert_eq!(t.column("PIEZO_DL_OFFSET").unwrap().unit, "V");
    // A column with the wrong length is refused, naming OPDC and the column.
    let mut bad = full.clone();
    bad.kalman_opd.as_mut().unwrap().pop();
    let path = dir.file("bad.fits");
    let mut w =
        FitsWriter::create(&path, &header(l.polarization), &l, PixelType::F32, false).unwrap();
    w.write_frames(&frames(&l, 0, n, 0.0)).unwrap();
    let m = err_text(w.finish(Some(&bad), &[]));
    assert!(
        m.contains("bad.fits") && m.contains("OPDC") && m.contains("KALMAN_OPD"),
        "{m}"
    );
    assert!(!path.exists());
}

#[test]
fn streaming_reads_only_the_requested_block() {
    let dir = TempDir::new("stream");
    let l = layout(5, 2, Polarization::Combined);
    let path = dir.file("s.fits");
    let n = 1000;
    write_recording(&path, &l, PixelType::F32, n, None, 0.25);
    let mut r = FitsRecording::open(&path).unwrap();
    let mut b = FrameBlock::default();
    assert_eq!(r.read_frames(400, 128, &mut b).unwrap(), 128);
    assert_eq!(b, frames(&l, 400, 128, 0.25));
    assert_eq!(b.frame(3, l.npix())[7], pixel(403, 7, 0.25));
    // The end: a short block, then nothing (and the block is cleared).
    assert_eq!(r.read_frames(990, 128, &mut b).unwrap(), 10);
    assert_eq!(b.len(), 10);
    assert_eq!(r.read_frames(1000, 128, &mut b).unwrap(), 0);
    assert!(b.is_empty() && b.pix.is_empty());
    assert_eq!(r.read_frames(5, 0, &mut b).unwrap(), 0);
}

#[test]
fn generic_tables_round_trip_every_column_type() {
    let dir = TempDir::new("tables");
    let path = dir.file("t.fits");
    let mut t = Table::new("TRUTH")
        .with_column(Column::new(
            "F64",
            "rad",
            ColumnData::F64 {
                values: vec![1.0 / 3.0, -2.5e-300, 7.0, 8.0, 9.0, 10.0],
                repeat: 2,
            },
        ))
        .with_column(Column::new(
            "F32",
            "m",
            ColumnData::F32 {
                values: vec![0.1, 0.2, 0.3],
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "I32",
            "",
            ColumnData::I32 {
                values: vec![i32::MIN, 0, i32::MAX],
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "I64",
            "us",
            ColumnData::I64 {
                values: vec![i64::MIN + 1, 1 << 40, i64::MAX, 1, 2, 3],
                repeat: 2,
            },
        ))
        .with_column(Column::new(
            "NAME",
            "",
            ColumnData::Str {
                values: vec!["34-A-C".into(), "".into(), "a b".into()],
                width: 8,
            },
        ))
        .with_column(Column::new(
            "C MATRIX",
            "",
            ColumnData::F32 {
                values: (0..18).map(|x| x as f32).collect(),
                repeat: 6,
            },
        ));
    t.set_keyword("EXTVER", KeyValue::Int(20), "");
    t.set_keyword("INSNAME", KeyValue::Str("GRAVITY_FT".into()), "");
    t.set_keyword(
        "ESO QC TEST VALUE",
        KeyValue::Float(0.936),
        "HIERARCH in a table",
    );
    t.set_keyword("FLAGGED", KeyValue::Bool(false), "");
    assert!(t.set_dims("C MATRIX", &[3, 2]));
    let empty = Table::new("EMPTY").with_column(Column::new(
        "X",
        "",
        ColumnData::F64 {
            values: vec![],
            repeat: 3,
        },
    ));
    write_tables(
        &path,
        &header(Polarization::Combined),
        &[t.clone(), empty.clone()],
        false,
    )
    .unwrap();
    let back = read_table(&path, "TRUTH").unwrap();
    assert_eq!(back.extname, "TRUTH");
    assert_eq!(back.columns, t.columns);
    assert_eq!(back.nrows(), 3);
    assert_eq!(back.dims("C MATRIX"), Some(vec![3, 2]));
    assert_eq!(
        back.keyword("ESO QC TEST VALUE"),
        Some(&KeyValue::Float(0.936))
    );
    assert_eq!(back.keyword("FLAGGED"), Some(&KeyValue::Bool(false)));
    assert_eq!(back.keyword("EXTVER"), Some(&KeyValue::Int(20)));
    assert_eq!(
        back.f64_values("I32").unwrap(),
        (vec![i32::MIN as f64, 0.0, i32::MAX as f64], 1)
    );
    assert_eq!(back.row_f64("F64", 1), Some(vec![7.0, 8.0]));
    assert_eq!(back.column("name").unwrap().strings().unwrap()[0], "34-A-C");
    let e = read_table(&path, "EMPTY").unwrap();
    assert_eq!(e.columns, empty.columns);
    assert_eq!(
        read_table_version(&path, "truth", 20).unwrap().columns,
        t.columns
    );
    // Mismatched rows and wrong TDIM are refused before anything is written.
    let ragged = Table::new("RAGGED")
        .with_column(Column::new(
            "A",
            "",
            ColumnData::F64 {
                values: vec![1.0, 2.0],
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "B",
            "",
            ColumnData::F64 {
                values: vec![1.0],
                repeat: 1,
            },
        ));
    let m = err_text(write_tables(
        &dir.file("r.fits"),
        &Header::default(),
        &[ragged],
        false,
    ));
    assert!(
        m.contains("r.fits") && m.contains("RAGGED") && m.contains("column B"),
        "{m}"
    );
    let mut bad_dims = t.clone();
    bad_dims.set_dims("C MATRIX", &[4, 2]);
    let m = err_text(write_tables(
        &dir.file("d.fits"),
        &Header::default(),
        &[bad_dims],
        false,
    ));
    assert!(
        m.contains("TRUTH") && m.contains("C MATRIX") && m.contains("TDIM6"),
        "{m}"
    );
    assert_eq!(dir.entries(), vec!["t.fits"]);
}

/// Rows `a..b` of `t`, with its keywords.
fn rows_of(t: &Table, a: usize, b: usize) -> Table {
    macro_rules! cut {
        ($data:expr, $($kind:ident),*) => {
            match $data {
                $(ColumnData::$kind { values, repeat } => ColumnData::$kind {
                    values: values[a * repeat..b * repeat].to_vec(),
                    repeat: *repeat,
                },)*
                ColumnData::Str { values, width } => ColumnData::Str {
                    values: values[a..b].to_vec(),
                    width: *width,
                },
            }
        };
    }
    let columns = t
        .columns
        .iter()
        .map(|c| {
            let data = cut!(&c.data, F64, F32, I32, I64, I16, C32, C64, Bool);
            Column::new(&c.name, &c.unit, data)
        })
        .collect();
    Table {
        extname: t.extname.clone(),
        keywords: t.keywords.clone(),
        columns,
    }
}

/// A table of many cfitsio record buffers (it is written in blocks of rows, each column after
/// the other within a block) reads back value for value, in every column type, across the
/// block boundaries.
#[test]
fn tables_larger_than_the_write_buffers_round_trip() {
    let dir = TempDir::new("big-table");
    let path = dir.file("big.fits");
    // 111 bytes per row: blocks of 518 rows; 5000 rows make 10 blocks, the last one short.
    let n = 5000;
    let f64s: Vec<f64> = (0..3 * n).map(|i| i as f64 * 0.25 - 1e5).collect();
    let f32s: Vec<f32> = (0..n).map(|i| -(i as f32) / 7.0).collect();
    let i32s: Vec<i32> = (0..2 * n).map(|i| (i as i32 - 4000) * 977).collect();
    let i64s: Vec<i64> = (0..n).map(|i| (i as i64) << 33).collect();
    let i16s: Vec<i16> = (0..4 * n).map(|i| (i % 60000) as i16).collect();
    let c64s: Vec<num_complex::Complex64> = (0..3 * n)
        .map(|i| num_complex::Complex64::new(i as f64, -(i as f64) * 0.5))
        .collect();
    let bools: Vec<bool> = (0..3 * n).map(|i| i % 3 == 1).collect();
    let strs: Vec<String> = (0..n).map(|i| format!("row{i}")).collect();
    let t = Table::new("BIG")
        .with_column(Column::new(
            "A",
            "",
            ColumnData::F64 {
                values: f64s.clone(),
                repeat: 3,
            },
        ))
        .with_column(Column::new(
            "B",
            "",
            ColumnData::F32 {
                values: f32s.clone(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "C",
            "",
            ColumnData::I32 {
                values: i32s.clone(),
                repeat: 2,
            },
        ))
        .with_column(Column::new(
            "D",
            "",
            ColumnData::I64 {
                values: i64s.clone(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "E",
            "",
            ColumnData::I16 {
                values: i16s.clone(),
                repeat: 4,
            },
        ))
        .with_column(Column::new(
            "F",
            "",
            ColumnData::C64 {
                values: c64s.clone(),
                repeat: 3,
            },
        ))
        .with_column(Column::new(
            "G",
            "",
            ColumnData::Bool {
                values: bools.clone(),
                repeat: 3,
            },
        ))
        .with_column(Column::new(
            "H",
            "",
            ColumnData::Str {
                values: strs.clone(),
                width: 8,
            },
        ));
    let mut t = t;
    t.set_keyword("EXTVER", KeyValue::Int(3), "");
    t.set_keyword("TDIM6", KeyValue::Str("(3)".into()), "");
    let after = Table::new("AFTER").with_column(Column::new(
        "X",
        "m",
        ColumnData::F64 {
            values: vec![1.5, -2.5],
            repeat: 1,
        },
    ));
    write_tables(
        &path,
        &Header::default(),
        &[t.clone(), after.clone()],
        false,
    )
    .unwrap();

    // Written in parts of rows (across the blocks and at their edges), then another table: the
    // same file, byte for byte.
    let parts_path = dir.file("parts.fits");
    let mut w = TablesWriter::create(&parts_path, &Header::default(), false).unwrap();
    let mut row0 = 0;
    for (i, rows) in [1, 517, 518, 1000, 2963, 1].into_iter().enumerate() {
        let part = rows_of(&t, row0, row0 + rows);
        if i == 0 {
            w.begin(&part).unwrap();
        } else {
            w.append(&Table {
                keywords: vec![],
                ..part
            })
            .unwrap();
        }
        row0 += rows;
    }
    assert_eq!(row0, n);
    w.write(&after).unwrap();
    w.finish().unwrap();
    assert_eq!(
        std::fs::read(&parts_path).unwrap(),
        std::fs::read(&path).unwrap()
    );
    std::fs::remove_file(&parts_path).unwrap();
    // Rows with other columns, or where no table was begun, are refused, and the file is not
    // completed.
    let refused = dir.file("refused.fits");
    let mut w = TablesWriter::create(&refused, &Header::default(), false).unwrap();
    let err = w.append(&after).unwrap_err().to_string();
    assert!(err.contains("no table was begun"), "{err}");
    assert!(w.finish().is_err());
    let mut w = TablesWriter::create(&refused, &Header::default(), false).unwrap();
    w.begin(&rows_of(&t, 0, 10)).unwrap();
    let mut other = rows_of(&t, 10, 20);
    other.columns[1].unit = "s".into();
    let err = w.append(&other).unwrap_err().to_string();
    assert!(
        err.contains("BIG") && err.contains("other columns"),
        "{err}"
    );
    assert!(w.append(&rows_of(&t, 10, 20)).is_err());
    assert!(w.finish().is_err());
    assert!(!refused.exists());

    let back = read_table(&path, "BIG").unwrap();
    assert_eq!(back.nrows(), n);
    let col = |name: &str| back.column(name).unwrap().data.clone();
    assert_eq!(
        col("A"),
        ColumnData::F64 {
            values: f64s,
            repeat: 3
        }
    );
    assert_eq!(
        col("B"),
        ColumnData::F32 {
            values: f32s,
            repeat: 1
        }
    );
    assert_eq!(
        col("C"),
        ColumnData::I32 {
            values: i32s,
            repeat: 2
        }
    );
    assert_eq!(
        col("D"),
        ColumnData::I64 {
            values: i64s,
            repeat: 1
        }
    );
    let e: Vec<i32> = i16s.iter().map(|&x| x as i32).collect();
    assert_eq!(
        col("E"),
        ColumnData::I32 {
            values: e,
            repeat: 4
        }
    );
    let f: Vec<f64> = c64s.iter().flat_map(|c| [c.re, c.im]).collect();
    assert_eq!(
        col("F"),
        ColumnData::F64 {
            values: f,
            repeat: 6
        }
    );
    let g: Vec<i32> = bools.iter().map(|&b| b as i32).collect();
    assert_eq!(
        col("G"),
        ColumnData::I32 {
            values: g,
            repeat: 3
        }
    );
    assert_eq!(back.column("H").unwrap().strings().unwrap(), &strs[..]);

    // Table by table: the same file; dropped before `finish`, nothing appears and no
    // temporary file is left.
    let t2 = Table::new("SMALL").with_column(Column::new(
        "X",
        "",
        ColumnData::F64 {
            values: vec![1.0, 2.0],
            repeat: 1,
        },
    ));
    let p2 = dir.file("one-by-one.fits");
    let mut w = TablesWriter::create(&p2, &Header::default(), false).unwrap();
    w.write(&t2).unwrap();
    w.finish().unwrap();
    assert_eq!(read_table(&p2, "SMALL").unwrap().columns, t2.columns);
    let p3 = dir.file("dropped.fits");
    let mut w = TablesWriter::create(&p3, &Header::default(), false).unwrap();
    w.write(&t2).unwrap();
    drop(w);
    // A table that cannot be written (no EXTNAME) poisons the writer: nothing is completed.
    let mut w = TablesWriter::create(&p3, &Header::default(), false).unwrap();
    assert!(w.write(&Table::new(" ")).is_err());
    assert!(w.write(&t2).is_err());
    assert!(w.finish().is_err());
    assert_eq!(dir.entries(), vec!["big.fits", "one-by-one.fits"]);
}

#[test]
fn reads_the_eso_dark_map() {
    let path = Path::new(ESO).join("gravi_dark_map.fits");
    let mut r = FitsRecording::open(&path).unwrap();
    let l = r.layout().clone();
    assert_eq!(l.regions.len(), 24);
    assert_eq!(l.regions[0].regname, "34-A-C");
    let names: Vec<String> = l
        .regions
        .iter()
        .map(|r| r.regname.strip_suffix("-C").unwrap().to_string())
        .collect();
    assert_eq!(names, ESO_REGION_ORDER);
    assert_eq!(l.regions[0].ports, [3, 4]);
    assert_eq!(l.polarization, Polarization::Combined);
    assert_eq!(l.nx, 1);
    // 5 channels from TDIM (24,5); the dark map has no OI_WAVELENGTH (see below).
    assert_eq!(l.wavelengths_m.len(), 5);
    assert!(!r.wavelengths_known());
    assert!(l.wavelengths_m.iter().all(|w| w.is_nan()));
    assert_eq!(r.n_frames(), 1);
    assert_eq!(l.npix(), 120);
    let mut b = FrameBlock::default();
    assert_eq!(r.read_frames(0, 10, &mut b).unwrap(), 1);
    assert_eq!(b.pix.len(), 120);
    assert_eq!(&b.pix[..3], &[-236.0, -17.0, 9.0]);
    assert!(r.opdc().unwrap().is_none());
    // The ESO header, typed.
    let h = r.header();
    assert_eq!(h.polarization(), Polarization::Combined);
    assert_eq!(h.string("ESO PRO CATG"), Some("DARK"));
    assert_eq!(
        h.dpr_type(),
        None,
        "a product: ESO PRO CATG, no ESO DPR TYPE"
    );
    assert_eq!(h.ft_period_s(), Some(0.0011));
    assert_eq!(h.ft_dit_s(), Some(0.00085));
    assert_eq!(h.gain(), Some(0.038));
    assert_eq!(h.get("ESO DET3 SEQ1 NX"), Some(&KeyValue::Int(32)));
    assert_eq!(h.shutters(), [Some(false); 4]);
    assert_eq!(h.string("ESO ISS CONF STATION1"), Some("A1"));

    let (mean, sigma, l2) = read_dark_map(&path).unwrap();
    assert_eq!(l2.regions, l.regions);
    assert_eq!(mean.len(), 120);
    assert_eq!(sigma.len(), 120);
    assert_eq!(mean[0], -236.0);
    assert!(sigma.iter().all(|s| s.is_finite() && *s > 0.0));

    // The wavelengths of that night's FT channels are in the P2VM map (OI_WAVELENGTH 20).
    let p2vm = Path::new(ESO).join("gravi_p2vm_map.fits");
    let w = read_table_version(&p2vm, "OI_WAVELENGTH", 20).unwrap();
    let (wave, _) = w.f64_values("EFF_WAVE").unwrap();
    assert_eq!(wave.len(), 5);
    assert!(
        wave.iter().all(|w| (1.9e-6..2.5e-6).contains(w)),
        "{wave:?}"
    );
}

#[test]
fn a_raw_dark_exposure_is_not_a_dark_map() {
    let dir = TempDir::new("notdark");
    let l = layout(5, 1, Polarization::Combined);
    let path = dir.file("raw.fits");
    write_recording(&path, &l, PixelType::F32, 3, None, 0.0);
    let m = err_text(read_dark_map(&path));
    assert!(
        m.contains("raw.fits") && m.contains("IMAGING_ERR_FT"),
        "{m}"
    );
}

#[test]
fn reads_the_eso_p2vm_map() {
    let path = Path::new(ESO).join("gravi_p2vm_map.fits");
    let t = read_table(&path, "P2VM_FT").unwrap();
    assert_eq!(t.nrows(), 24);
    for (name, k) in [
        ("TRANSMISSION", 4),
        ("COHERENCE", 6),
        ("PHASE", 6),
        ("C MATRIX", 6),
    ] {
        let c = t.column(name).unwrap_or_else(|| panic!("{name}"));
        assert!(
            matches!(c.data, ColumnData::F32 { .. }),
            "{name} is 20E/30E"
        );
        assert_eq!(c.repeat(), 5 * k, "{name}");
        assert_eq!(t.dims(name), Some(vec![5, k]), "{name}: TDIM (nwave, {k})");
    }
    assert_eq!(t.column("REGNAME").unwrap().strings().unwrap()[0], "34-A-C");
    let h = read_primary_header(&path).unwrap();
    assert!((h.float("ESO QC P2VM_COHERENCE_AVG_FT").unwrap() - 0.936).abs() < 1e-3);
    let m = err_text(read_table(&path, "P2VM_XX"));
    assert!(
        m.contains("gravi_p2vm_map.fits") && m.contains("P2VM_XX") && m.contains("P2VM_FT"),
        "{m}"
    );
}

#[test]
fn a_truncated_file_is_a_clear_error() {
    let dir = TempDir::new("trunc");
    let l = layout(5, 1, Polarization::Combined);
    let good = dir.file("good.fits");
    write_recording(&good, &l, PixelType::F32, 200, Some(&full_opdc(200)), 0.0);
    let bytes = std::fs::read(&good).unwrap();
    // Cut inside the frames, inside the last table, and inside a header.
    for (name, cut) in [
        ("cut-data.fits", bytes.len() / 2),
        ("cut-end.fits", bytes.len() - 3000),
        ("cut-hdr.fits", 2880 + 100),
    ] {
        let path = dir.file(name);
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let m = err_text(FitsRecording::open(&path));
        assert!(m.contains(name), "{m}");
        assert!(m.contains("truncated"), "{m}");
    }
    let m = err_text(FitsRecording::open(&dir.file("cut-data.fits")));
    assert!(m.contains("IMAGING_DATA_FT"), "names the extension: {m}");
    // Not FITS at all, and missing.
    let junk = dir.file("junk.fits");
    std::fs::write(&junk, b"not a FITS file").unwrap();
    let m = err_text(FitsRecording::open(&junk));
    assert!(m.contains("junk.fits") && m.contains("FITS"), "{m}");
    let m = err_text(FitsRecording::open(&dir.file("absent.fits")));
    assert!(m.contains("absent.fits"), "{m}");
    // A gzip-compressed file (its magic bytes) is named as such, not called truncated.
    let gz = dir.file("obs.fits.gz");
    let mut g = vec![0x1f, 0x8b, 0x08, 0x00];
    g.extend_from_slice(&bytes[..4096]);
    std::fs::write(&gz, &g).unwrap();
    let m = err_text(FitsRecording::open(&gz));
    assert!(m.contains("obs.fits.gz") && m.contains("gzip"), "{m}");
}

/// A file in the ESO layout built from generic tables, to make inconsistent ones.
fn eso_tables(l: &Layout, time: Vec<i32>, tdim: &str, npix: usize) -> Vec<Table> {
    let mut det = Table::new("IMAGING_DETECTOR_FT")
        .with_column(Column::new(
            "REGION",
            "",
            ColumnData::I32 {
                values: l.regions.iter().map(|r| r.region).collect(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "PORTS",
            "",
            ColumnData::I32 {
                values: l.regions.iter().flat_map(|r| r.ports).collect(),
                repeat: 2,
            },
        ))
        .with_column(Column::new(
            "REGNAME",
            "",
            ColumnData::Str {
                values: l.regions.iter().map(|r| r.regname.clone()).collect(),
                width: 6,
            },
        ));
    det.set_keyword("NREGION", KeyValue::Int(l.regions.len() as i64), "");
    let wave = Table::new("OI_WAVELENGTH")
        .with_column(Column::new(
            "EFF_WAVE",
            "m",
            ColumnData::F64 {
                values: l.wavelengths_m.clone(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "EFF_BAND",
            "m",
            ColumnData::F64 {
                values: l.bandwidths_m.clone(),
                repeat: 1,
            },
        ));
    let n = time.len();
    let mut data = Table::new("IMAGING_DATA_FT")
        .with_column(Column::new(
            "TIME",
            "usec",
            ColumnData::I32 {
                values: time,
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "PIX",
            "ADU",
            ColumnData::F32 {
                values: vec![1.0; n * npix],
                repeat: npix,
            },
        ));
    data.set_keyword("TDIM2", KeyValue::Str(tdim.into()), "");
    vec![det, wave, data]
}

#[test]
fn inconsistent_files_are_clear_errors() {
    let dir = TempDir::new("bad");
    let l = layout(5, 1, Polarization::Combined);
    let h = header(Polarization::Combined);
    let ok = eso_tables(&l, vec![0, 1100, 2200], "(24,5)", 120);
    let p = dir.file("ok.fits");
    write_tables(&p, &h, &ok, false).unwrap();
    let r = FitsRecording::open(&p).unwrap();
    assert_eq!(
        r.layout().regions,
        l.regions
            .iter()
            .map(|r| DetectorRegion {
                detector: 0,
                correlation: 0,
                center: [0.0; 2],
                ..r.clone()
            })
            .collect::<Vec<_>>(),
        "DETECTOR, CORRELATION and CENTER are optional"
    );

    // Missing IMAGING_DATA_FT.
    let p = dir.file("nodata.fits");
    write_tables(&p, &h, &ok[..2], false).unwrap();
    let m = err_text(FitsRecording::open(&p));
    assert!(
        m.contains("nodata.fits") && m.contains("IMAGING_DATA_FT") && m.contains("missing"),
        "{m}"
    );

    // TDIM that contradicts the regions (sizex 30 is not 24·nx) or the wavelengths (6 rows).
    for (name, tdim, npix, what) in [
        ("x.fits", "(30,4)", 120, "24·nx"),
        ("y.fits", "(24,6)", 144, "OI_WAVELENGTH has 5"),
        ("z.fits", "(120)", 120, "not a 2-D image"),
    ] {
        let p = dir.file(name);
        write_tables(&p, &h, &eso_tables(&l, vec![0, 1100], tdim, npix), false).unwrap();
        let m = err_text(FitsRecording::open(&p));
        assert!(
            m.contains(name)
                && m.contains("IMAGING_DATA_FT")
                && m.contains("column PIX")
                && m.contains(what),
            "{m}"
        );
    }

    // 24 regions but ESO FT POLA MODE = SPLIT.
    let p = dir.file("pol.fits");
    write_tables(&p, &header(Polarization::Split), &ok, false).unwrap();
    let m = err_text(FitsRecording::open(&p));
    assert!(
        m.contains("pol.fits") && m.contains("IMAGING_DETECTOR_FT") && m.contains("SPLIT"),
        "{m}"
    );

    // TIME not increasing: the read that reaches row 3 fails, naming it, whether it starts
    // before it or after it (the rows before a read are checked first); so does every later one.
    let p = dir.file("time.fits");
    write_tables(
        &p,
        &h,
        &eso_tables(&l, vec![0, 1100, 1100, 3300], "(24,5)", 120),
        false,
    )
    .unwrap();
    let time_error = |m: &str| {
        m.contains("time.fits")
            && m.contains("IMAGING_DATA_FT")
            && m.contains("column TIME")
            && m.contains("row 3")
    };
    for open in [FitsRecording::open, FitsRecording::open_unmapped] {
        let mut r = open(&p).unwrap();
        let mut b = FrameBlock::default();
        assert_eq!(r.read_frames(0, 2, &mut b).unwrap(), 2);
        let m = err_text(r.read_frames(2, 2, &mut b));
        assert!(time_error(&m), "{m}");
        let m = err_text(r.frame_times());
        assert!(time_error(&m), "{m}");
        let mut r = open(&p).unwrap();
        let m = err_text(r.read_frames(3, 1, &mut b));
        assert!(time_error(&m), "{m}");
    }

    // A 1J TIME that wrapped after 35.8 min is unwrapped, not an error.
    let p = dir.file("wrap.fits");
    write_tables(
        &p,
        &h,
        &eso_tables(
            &l,
            vec![i32::MAX - 1000, i32::MAX - 10, i32::MIN + 90],
            "(24,5)",
            120,
        ),
        false,
    )
    .unwrap();
    let mut r = FitsRecording::open(&p).unwrap();
    let t = r.frame_times().unwrap();
    assert_eq!(t[2] - t[1], 101);

    // The writer refuses a TIME that does not fit in 1J, or goes backwards.
    let p = dir.file("w.fits");
    let mut w = FitsWriter::create(&p, &h, &l, PixelType::F32, false).unwrap();
    let mut b = frames(&l, 0, 2, 0.0);
    b.time_us[1] = 1 << 31;
    let m = err_text(w.write_frames(&b));
    assert!(
        m.contains("w.fits") && m.contains("IMAGING_DATA_FT") && m.contains("TIME"),
        "{m}"
    );
    b.time_us[1] = 0;
    assert!(err_text(w.write_frames(&b)).contains("not after"));
}

#[test]
fn products_are_atomic_and_not_overwritten_without_force() {
    let dir = TempDir::new("atomic");
    let l = layout(5, 1, Polarization::Combined);
    let path = dir.file("exp.fits");
    write_recording(&path, &l, PixelType::F32, 10, None, 0.0);
    let before = std::fs::read(&path).unwrap();
    let m = err_text(FitsWriter::create(
        &path,
        &header(l.polarization),
        &l,
        PixelType::F32,
        false,
    ));
    assert!(
        m.contains("exp.fits") && m.contains("already exists") && m.contains("force"),
        "{m}"
    );
    let m = err_text(write_tables(&path, &Header::default(), &[], false));
    assert!(
        m.contains("exp.fits") && m.contains("already exists"),
        "{m}"
    );
    assert_eq!(std::fs::read(&path).unwrap(), before);
    // With force: replaced.
    let mut w =
        FitsWriter::create(&path, &header(l.polarization), &l, PixelType::F32, true).unwrap();
    w.write_frames(&frames(&l, 0, 3, 0.0)).unwrap();
    // While writing, the target still holds the old file.
    assert_eq!(std::fs::read(&path).unwrap(), before);
    w.finish(None, &[]).unwrap();
    assert_eq!(FitsRecording::open(&path).unwrap().n_frames(), 3);
    assert_eq!(dir.entries(), vec!["exp.fits"]);

    // A dropped writer leaves no file at all.
    let other = dir.file("dropped.fits");
    let mut w =
        FitsWriter::create(&other, &header(l.polarization), &l, PixelType::I32, false).unwrap();
    w.write_frames(&frames(&l, 0, 3, 0.0)).unwrap();
    assert_eq!(
        dir.entries().len(),
        2,
        "the temporary file exists while writing"
    );
    drop(w);
    assert!(!other.exists());
    assert_eq!(dir.entries(), vec!["exp.fits"]);

    // Polarization in the header must agree with the layout.
    let m = err_text(FitsWriter::create(
        &other,
        &header(Polarization::Split),
        &l,
        PixelType::F32,
        false,
    ));
    assert!(m.contains("dropped.fits") && m.contains("POLA MODE"), "{m}");
    assert_eq!(dir.entries(), vec!["exp.fits"]);
}

#[test]
fn array_geometry_and_extra_tables_are_written() {
    let dir = TempDir::new("extra");
    let l = layout(6, 1, Polarization::Split);
    let path = dir.file("e.fits");
    let mut w =
        FitsWriter::create(&path, &header(l.polarization), &l, PixelType::F32, false).unwrap();
    w.write_frames(&frames(&l, 0, 4, 0.0)).unwrap();
    let extra = Table::new("KALMAN_GAINS").with_column(Column::new(
        "K",
        "",
        ColumnData::F64 {
            values: vec![0.5; 8],
            repeat: 4,
        },
    ));
    w.finish(Some(&full_opdc(4)), std::slice::from_ref(&extra))
        .unwrap();
    let g = read_table(&path, "ARRAY_GEOMETRY").unwrap();
    assert_eq!(
        g.column("STA_NAME").unwrap().strings().unwrap(),
        ["A0", "G1", "J2", "K0"]
    );
    assert_eq!(
        g.column("TEL_NAME").unwrap().strings().unwrap(),
        ["AT1", "AT2", "AT3", "AT4"]
    );
    assert_eq!(g.f64_values("DIAMETER").unwrap().0, vec![1.8f32 as f64; 4]);
    assert_eq!(
        g.f64_values("STA_INDEX").unwrap().0,
        vec![1.0, 2.0, 3.0, 4.0]
    );
    assert_eq!(
        read_table(&path, "KALMAN_GAINS").unwrap().columns,
        extra.columns
    );
    // No stations, no ARRAY_GEOMETRY.
    let p2 = dir.file("nostation.fits");
    let mut h = header(l.polarization);
    h.keywords
        .retain(|k| !k.name.starts_with("ESO ISS CONF STATION"));
    let w = FitsWriter::create(&p2, &h, &l, PixelType::F32, false).unwrap();
    w.finish(None, &[]).unwrap();
    let m = err_text(read_table(&p2, "ARRAY_GEOMETRY"));
    assert!(m.contains("ARRAY_GEOMETRY"), "{m}");
    assert_eq!(FitsRecording::open(&p2).unwrap().n_frames(), 0);
}

#[test]
fn eso_header_copies_into_a_new_recording() {
    // All 941 keywords of a real ESO header (HIERARCH, logicals, long comments) written back.
    let dark = Path::new(ESO).join("gravi_dark_map.fits");
    let h = read_primary_header(&dark).unwrap();
    let dir = TempDir::new("esohdr");
    let path = dir.file("copy.fits");
    let l = layout(5, 1, Polarization::Combined);
    let mut w = FitsWriter::create(&path, &h, &l, PixelType::F32, false).unwrap();
    w.write_frames(&frames(&l, 0, 2, 0.0)).unwrap();
    w.finish(None, &[]).unwrap();
    let back = FitsRecording::open(&path).unwrap();
    let got: Vec<_> = back
        .header()
        .keywords
        .iter()
        .map(|k| (&k.name, &k.value))
        .collect();
    let want: Vec<_> = h
        .keywords
        .iter()
        .filter(|k| !matches!(k.name.as_str(), "CHECKSUM" | "DATASUM"))
        .map(|k| (&k.name, &k.value))
        .collect();
    assert_eq!(got, want);
}

/// Runs `fitsverify` on written files; skipped (with a note) when the binary is absent.
#[test]
fn written_files_pass_fitsverify() {
    let Ok(out) = std::process::Command::new("fitsverify").arg("-h").output() else {
        eprintln!("NOTE: fitsverify not installed (apt-get install -y fitsverify): check skipped");
        return;
    };
    let _ = out;
    let dir = TempDir::new("verify");
    let mut files = Vec::new();
    for (pol, nx, pixels) in [
        (Polarization::Combined, 1, PixelType::I16),
        (Polarization::Split, 2, PixelType::F32),
    ] {
        let l = layout(6, nx, pol);
        let path = dir.file(&format!("{pol:?}.fits"));
        let mut w = FitsWriter::create(&path, &header(pol), &l, pixels, false).unwrap();
        w.write_frames(&frames(&l, 0, 20, 0.0)).unwrap();
        let mut extra = Table::new("P2VM_FT").with_column(Column::new(
            "TRANSMISSION",
            "",
            ColumnData::F32 {
                values: vec![0.5; 24 * 24],
                repeat: 24,
            },
        ));
        extra.set_dims("TRANSMISSION", &[6, 4]);
        w.finish(Some(&full_opdc(20)), &[extra]).unwrap();
        files.push(path);
    }
    // A real ESO header (941 keywords) copied into a new recording.
    let eso = read_primary_header(&Path::new(ESO).join("gravi_dark_map.fits")).unwrap();
    let l = layout(5, 1, Polarization::Combined);
    let path = dir.file("eso-header.fits");
    let mut w = FitsWriter::create(&path, &eso, &l, PixelType::I32, false).unwrap();
    w.write_frames(&frames(&l, 0, 3, 0.0)).unwrap();
    w.finish(None, &[]).unwrap();
    files.push(path);
    let t = dir.file("tables.fits");
    let table = Table::new("T")
        .with_column(Column::new(
            "S",
            "",
            ColumnData::Str {
                values: vec!["a".into(), "b".into()],
                width: 4,
            },
        ))
        .with_column(Column::new(
            "K",
            "",
            ColumnData::I64 {
                values: vec![1, 2],
                repeat: 1,
            },
        ));
    write_tables(&t, &header(Polarization::Combined), &[table], false).unwrap();
    files.push(t);
    for f in &files {
        let out = std::process::Command::new("fitsverify")
            .arg("-q")
            .arg(f)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        // `-q` prints "verification OK" for 0 warnings and 0 errors.
        assert!(text.contains("verification OK"), "{}: {text}", f.display());
        let full = std::process::Command::new("fitsverify")
            .arg(f)
            .output()
            .unwrap();
        let full = String::from_utf8_lossy(&full.stdout);
        assert!(full.contains("0 warning(s) and 0 error(s)"), "{full}");
        eprintln!("fitsverify {}: {}", f.display(), text.trim());
    }
}

/// A 1J TIME wraps after 2³¹ µs (35.8 min): the reader keeps only where it wraps, and every
/// block, wherever it starts (before, across or after the wrap), reads the unwrapped times — of
/// the frames and of the OPDC rows alike.
#[test]
fn a_1j_time_that_wraps_is_unwrapped_in_every_block() {
    let dir = TempDir::new("wrap");
    let l = layout(5, 1, Polarization::Combined);
    let h = header(Polarization::Combined);
    let n = 3000usize;
    let t0 = (1i64 << 31) - 1_000_000;
    let want: Vec<i64> = (0..n as i64).map(|i| t0 + 1100 * i).collect();
    // What a 32-bit counter stores: the low 32 bits, as a signed integer.
    let stored: Vec<i32> = want.iter().map(|&t| t as u32 as i32).collect();
    assert!(
        stored[0] > 0 && stored[n - 1] < 0,
        "the test must cross the wrap"
    );
    let mut tables = eso_tables(&l, stored.clone(), "(24,5)", 120);
    tables.push(Table::new("OPDC").with_column(Column::new(
        "TIME",
        "usec",
        ColumnData::I32 {
            values: stored,
            repeat: 1,
        },
    )));
    let p = dir.file("wrap.fits");
    write_tables(&p, &h, &tables, false).unwrap();
    for mut r in [
        FitsRecording::open(&p).unwrap(),
        FitsRecording::open_unmapped(&p).unwrap(),
    ] {
        assert_eq!(r.n_frames(), n);
        assert_eq!(r.frame_times().unwrap(), want);
        let mut b = FrameBlock::default();
        for start in [0, 500, 850, 909, 910, 2000, 2900] {
            let got = r.read_frames(start, 300, &mut b).unwrap();
            assert_eq!(b.time_us, want[start..start + got], "frames from {start}");
            let o = r.read_opdc(start, 300).unwrap().unwrap();
            assert_eq!(o.time_us, want[start..start + got], "OPDC from {start}");
        }
    }
}

/// Pixels as cfitsio gives them: the memory-mapped reader applies `TSCAL`/`TZERO` as cfitsio
/// does and keeps NaN and infinities of float pixels bit for bit.
#[test]
fn mapped_pixels_are_cfitsio_pixels() {
    let dir = TempDir::new("mapped");
    let l = layout(6, 1, Polarization::Combined);
    let n = 50;

    // Float pixels with the values a night gives: NaN, ±inf, subnormals, −0.
    let path = dir.file("float.fits");
    let mut w =
        FitsWriter::create(&path, &header(l.polarization), &l, PixelType::F32, false).unwrap();
    let mut f = frames(&l, 0, n, 0.25);
    let specials = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::from_bits(1),
        -0.0,
    ];
    for (i, x) in specials.iter().enumerate() {
        f.pix[7 * i + 3] = *x;
    }
    w.write_frames(&f).unwrap();
    w.finish(None, &[]).unwrap();
    let bits = |b: &FrameBlock| b.pix.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let (mut a, mut c) = (FrameBlock::default(), FrameBlock::default());
    let mut r = FitsRecording::open(&path).unwrap();
    assert!(r.reads_mapped());
    r.read_frames(0, n, &mut a).unwrap();
    FitsRecording::open_unmapped(&path)
        .unwrap()
        .read_frames(0, n, &mut c)
        .unwrap();
    assert_eq!(bits(&a), bits(&f), "as written");
    assert_eq!(bits(&a), bits(&c), "mapped against cfitsio");

    // 16-bit pixels with a scale and an offset added to the header afterwards.
    let path = dir.file("scaled.fits");
    write_recording(&path, &l, PixelType::I16, n, None, 0.0);
    let mut raw = FrameBlock::default();
    FitsRecording::open(&path)
        .unwrap()
        .read_frames(0, n, &mut raw)
        .unwrap();
    {
        let mut file = fitsio::FitsFile::edit(&path).unwrap();
        let hdu = file.hdu("IMAGING_DATA_FT").unwrap();
        let pix = (1..=2)
            .find(|i| {
                hdu.read_key::<String>(&mut file, &format!("TTYPE{i}"))
                    .unwrap()
                    .trim()
                    == "PIX"
            })
            .unwrap();
        hdu.write_key(&mut file, &format!("TSCAL{pix}"), 0.3)
            .unwrap();
        hdu.write_key(&mut file, &format!("TZERO{pix}"), 32768.0)
            .unwrap();
    }
    let mut r = FitsRecording::open(&path).unwrap();
    assert!(r.reads_mapped(), "a scaled column is mapped too");
    r.read_frames(0, n, &mut a).unwrap();
    FitsRecording::open_unmapped(&path)
        .unwrap()
        .read_frames(0, n, &mut c)
        .unwrap();
    let want: Vec<u32> = raw
        .pix
        .iter()
        .map(|&q| ((q as f64) * 0.3 + 32768.0) as f32)
        .map(f32::to_bits)
        .collect();
    assert_eq!(bits(&c), want, "cfitsio applies TSCAL and TZERO");
    assert_eq!(bits(&a), want, "and so does the mapped reader");
}
