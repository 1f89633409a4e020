//! Streamed tables (`gravity_ft::io::columnar`, DESIGN.md §7): round trips of every column kind
//! through CSV and Parquet in several batches (bit-for-bit), atomic and refusing writers, bad
//! batches and corrupt files, independent readers (pyarrow and polars in Python, through
//! tests/python/check_parquet.py), and fit-atmosphere on a Parquet POL table.

use gravity_ft::io::columnar::{
    read_table, write_table, ColumnSpec, ColumnValues, ColumnarError, TableFormat, TableWriter,
};
use gravity_ft::io::table::read_baseline_table;
use std::path::{Path, PathBuf};

fn dir(name: &str) -> PathBuf {
    crate::scratch::sweep_dead();
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("columnar")
        .join(format!("{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn specs() -> Vec<ColumnSpec> {
    vec![
        ColumnSpec::f64("x"),
        ColumnSpec::i64("n"),
        ColumnSpec::bool("flag"),
        ColumnSpec::str("name"),
    ]
}

/// Rows `k0..k0+len` of the table tests/python/check_parquet.py expects (same formulas there).
fn rows(k0: usize, len: usize) -> Vec<ColumnValues> {
    let ks = k0..k0 + len;
    vec![
        ColumnValues::F64(
            ks.clone()
                .map(|k| {
                    if k % 5 == 0 {
                        f64::NAN
                    } else {
                        k as f64 / 7.0 - 3.0
                    }
                })
                .collect(),
        ),
        ColumnValues::I64(
            ks.clone()
                .map(|k| match k {
                    1 => i64::MIN,
                    2 => i64::MAX,
                    _ => (k * k) as i64 - 1000,
                })
                .collect(),
        ),
        ColumnValues::Bool(ks.clone().map(|k| k % 3 == 0).collect()),
        ColumnValues::Str(
            ks.map(|k| match k {
                0 => "12".to_string(),
                1 => "a,\"b\"".to_string(),
                2 => String::new(),
                _ => format!("s{k}"),
            })
            .collect(),
        ),
    ]
}

/// Writes batches of `sizes` rows (consecutive k).
fn write_batches(path: &Path, format: TableFormat, sizes: &[usize]) {
    let mut w = TableWriter::create(path, format, specs(), false).unwrap();
    let mut k = 0;
    for &s in sizes {
        w.write_batch(&rows(k, s)).unwrap();
        k += s;
        assert_eq!(w.rows_written(), k);
    }
    w.finish().unwrap();
}

/// Values equal bit for bit (NaN payload included) and names in order.
fn assert_same(got: &[(String, ColumnValues)], want: &[ColumnValues]) {
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["x", "n", "flag", "name"]);
    for ((name, g), w) in got.iter().zip(want) {
        match (g, w) {
            (ColumnValues::F64(a), ColumnValues::F64(b)) => {
                let a: Vec<u64> = a.iter().map(|x| x.to_bits()).collect();
                let b: Vec<u64> = b.iter().map(|x| x.to_bits()).collect();
                assert_eq!(a, b, "column {name}");
            }
            _ => assert_eq!(g, w, "column {name}"),
        }
    }
}

const SIZES: [usize; 4] = [7, 0, 13, 1];

#[test]
fn csv_round_trip_in_batches_is_exact() {
    let d = dir("csv");
    let path = d.join("t.csv");
    write_batches(&path, TableFormat::Csv, &SIZES);
    let back = read_table(&path).unwrap();
    assert_same(&back, &rows(0, 21));
    // The text itself: header, shortest floats with a `.`, NaN, extreme integers, quoted strings.
    let text = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1 + 21);
    assert_eq!(lines[0], "x,n,flag,name");
    assert_eq!(lines[1], "NaN,-1000,true,\"12\"");
    assert_eq!(
        lines[2],
        format!("{:?},{},false,\"a,\"\"b\"\"\"", 1.0 / 7.0 - 3.0, i64::MIN)
    );
    assert_eq!(
        lines[3],
        format!("{:?},{},false,\"\"", 2.0 / 7.0 - 3.0, i64::MAX)
    );
    // k = 7: 7/7 - 3 = -2 exactly, written with a `.` so it reads back as f64.
    assert_eq!(lines[8], "-2.0,-951,false,\"s7\"");
}

#[test]
fn csv_special_floats_and_kind_inference() {
    let d = dir("csv-special");
    let path = d.join("t.csv");
    let xs = vec![
        0.1,
        -0.0,
        f64::MIN_POSITIVE / 4.0, // subnormal
        f64::MAX,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e-300,
        12.0,
    ];
    write_table(
        &path,
        TableFormat::Csv,
        vec![
            (ColumnSpec::f64("x"), ColumnValues::F64(xs.clone())),
            (
                ColumnSpec::str("s"),
                ColumnValues::Str((0..8).map(|i| format!("{i}")).collect()),
            ),
        ],
        false,
    )
    .unwrap();
    let back = read_table(&path).unwrap();
    let ColumnValues::F64(got) = &back[0].1 else {
        panic!("x read as {:?}", back[0].1)
    };
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(got), bits(&xs));
    // ±∞ spelled as an overflowing literal, which DuckDB's sniffer takes for a number even as a
    // column's first value (it types a column starting with `inf` as text).
    let text = std::fs::read_to_string(&path).unwrap();
    let cells: Vec<&str> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(&cells[4..6], &["1e999", "-1e999"]);
    assert!(!text.contains("inf"), "{text}");
    // Quoted digits stay strings.
    assert_eq!(
        back[1].1,
        ColumnValues::Str((0..8).map(|i| format!("{i}")).collect())
    );
}

#[test]
fn unfinished_writer_leaves_no_file() {
    let d = dir("unfinished");
    for format in [TableFormat::Csv, TableFormat::Parquet] {
        let path = d.join(format!("t.{}", format.extension()));
        match TableWriter::create(&path, format, specs(), false) {
            Ok(mut w) => {
                w.write_batch(&rows(0, 10)).unwrap();
                assert_eq!(w.rows_written(), 10);
                // A temporary file exists while writing, in the product's directory.
                assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1);
                drop(w);
            }
            Err(e) => {
                assert!(cfg!(not(feature = "parquet")) && format == TableFormat::Parquet);
                assert!(matches!(e, ColumnarError::NoParquet { .. }), "{e}");
            }
        }
        assert!(!path.exists());
        let left: Vec<_> = std::fs::read_dir(&d).unwrap().collect();
        assert!(left.is_empty(), "left behind: {left:?}");
    }
}

#[test]
fn existing_file_needs_force() {
    let d = dir("force");
    let path = d.join("t.csv");
    std::fs::write(&path, "old\n").unwrap();
    let e = TableWriter::create(&path, TableFormat::Csv, specs(), false).unwrap_err();
    assert!(matches!(e, ColumnarError::Exists { .. }));
    assert!(
        e.to_string().contains("t.csv") && e.to_string().contains("--force"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "old\n");
    let mut w = TableWriter::create(&path, TableFormat::Csv, specs(), true).unwrap();
    // The old file stays until finish.
    w.write_batch(&rows(0, 3)).unwrap();
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "old\n");
    w.finish().unwrap();
    assert_same(&read_table(&path).unwrap(), &rows(0, 3));
}

#[test]
fn bad_batches_are_rejected_and_write_nothing() {
    let d = dir("bad-batch");
    let path = d.join("t.csv");
    let mut w = TableWriter::create(&path, TableFormat::Csv, specs(), false).unwrap();
    w.write_batch(&rows(0, 2)).unwrap();
    // Too few columns.
    let mut short = rows(2, 2);
    short.pop();
    let e = w.write_batch(&short).unwrap_err();
    assert!(e.to_string().contains("3 columns, the table has 4"), "{e}");
    // Wrong kind (order swapped).
    let mut swapped = rows(2, 2);
    swapped.swap(0, 1);
    let e = w.write_batch(&swapped).unwrap_err();
    assert!(e.to_string().contains("column `x` is f64"), "{e}");
    // Unequal lengths.
    let mut uneven = rows(2, 2);
    uneven[2] = ColumnValues::Bool(vec![true]);
    let e = w.write_batch(&uneven).unwrap_err();
    assert!(e.to_string().contains("column `flag` has 1 values"), "{e}");
    assert!(matches!(e, ColumnarError::Schema { ref file, .. } if file == &path));
    assert_eq!(w.rows_written(), 2);
    w.write_batch(&rows(2, 3)).unwrap();
    w.finish().unwrap();
    assert_same(&read_table(&path).unwrap(), &rows(0, 5));
    // Bad schemas.
    let e = TableWriter::create(
        &d.join("u.csv"),
        TableFormat::Csv,
        vec![ColumnSpec::f64("a"), ColumnSpec::i64("a")],
        false,
    )
    .unwrap_err();
    assert!(e.to_string().contains("`a` appears twice"), "{e}");
    assert!(TableWriter::create(&d.join("v.csv"), TableFormat::Csv, vec![], false).is_err());
}

#[test]
fn missing_and_malformed_files_are_errors_naming_them() {
    let d = dir("malformed");
    let e = read_table(&d.join("none.csv")).unwrap_err();
    assert!(e.to_string().contains("none.csv"), "{e}");
    let e = read_table(&d.join("t.xlsx")).unwrap_err();
    assert!(matches!(e, ColumnarError::UnknownFormat { .. }));
    let p = d.join("ragged.csv");
    std::fs::write(&p, "a,b\n1,2\n3\n").unwrap();
    let e = read_table(&p).unwrap_err();
    assert!(
        e.to_string()
            .contains("ragged.csv: line 3: 1 cells, the header has 2"),
        "{e}"
    );
    assert_eq!(TableFormat::parse("PARQUET"), Some(TableFormat::Parquet));
    assert_eq!(TableFormat::parse(".csv"), Some(TableFormat::Csv));
    assert_eq!(TableFormat::parse("fits"), None);
}

#[cfg(not(feature = "parquet"))]
#[test]
fn parquet_needs_the_feature() {
    let d = dir("no-parquet");
    let p = d.join("t.parquet");
    let e = TableWriter::create(&p, TableFormat::Parquet, specs(), false).unwrap_err();
    assert!(
        e.to_string().contains("t.parquet") && e.to_string().contains("without Parquet support"),
        "{e}"
    );
    std::fs::write(&p, b"PAR1").unwrap();
    let e = read_table(&p).unwrap_err();
    assert!(matches!(e, ColumnarError::NoParquet { .. }));
    let e = read_baseline_table(&p, 2.2).unwrap_err();
    assert!(e.to_string().contains("without Parquet support"), "{e}");
}

#[cfg(feature = "parquet")]
mod parquet {
    use super::*;
    use gravity_ft::geometry::BASELINE_NAMES;
    use gravity_ft::ident::atmosphere_fit::{fit_atmosphere, AtmosphereFitConfig};

    /// Key-value metadata (what a table is of, docs/formats.md) goes into the footer as given,
    /// in order, and reads back; a CSV has none; a table without it has none.
    #[test]
    fn parquet_key_value_metadata_round_trip() {
        use gravity_ft::io::columnar::{read_metadata, write_table_with_metadata};
        let d = dir("parquet-metadata");
        let kv: Vec<(String, String)> = [
            ("product", "residuals"),
            ("night", "2026-12-13"),
            ("target", "HD 1234 ∗"),
            ("empty", ""),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        for format in [TableFormat::Parquet, TableFormat::Csv] {
            let path = d.join(format!("t.{}", format.extension()));
            let cols = vec![(ColumnSpec::i64("n"), ColumnValues::I64(vec![1, 2]))];
            write_table_with_metadata(&path, format, cols, kv.clone(), false).unwrap();
            let want = if format == TableFormat::Parquet {
                kv.clone()
            } else {
                vec![]
            };
            assert_eq!(read_metadata(&path).unwrap(), want);
            assert_eq!(
                read_table(&path).unwrap()[0].1,
                ColumnValues::I64(vec![1, 2])
            );
        }
        // Streamed, set after the rows: still in the footer.
        let path = d.join("streamed.parquet");
        let mut w = TableWriter::create(&path, TableFormat::Parquet, specs(), false).unwrap();
        w.write_batch(&rows(0, 5)).unwrap();
        w.set_metadata(kv[..2].to_vec());
        w.finish().unwrap();
        assert_eq!(read_metadata(&path).unwrap(), kv[..2].to_vec());
        let plain = d.join("plain.parquet");
        write_table(
            &plain,
            TableFormat::Parquet,
            vec![(ColumnSpec::f64("x"), ColumnValues::F64(vec![0.5]))],
            false,
        )
        .unwrap();
        assert!(read_metadata(&plain).unwrap().is_empty());
    }

    #[test]
    fn parquet_round_trip_in_batches_is_exact() {
        let d = dir("parquet");
        let path = d.join("t.parquet");
        write_batches(&path, TableFormat::Parquet, &SIZES);
        let back = read_table(&path).unwrap();
        assert_same(&back, &rows(0, 21));
        // Many batches: the file holds every row (streamed, one row group per batch).
        let p2 = d.join("many.parquet");
        let sizes = vec![50; 200];
        write_batches(&p2, TableFormat::Parquet, &sizes);
        assert_same(&read_table(&p2).unwrap(), &rows(0, 10_000));
    }

    #[test]
    fn corrupt_or_truncated_parquet_is_an_error_naming_the_file() {
        let d = dir("corrupt");
        let good = d.join("good.parquet");
        write_batches(&good, TableFormat::Parquet, &[100, 100]);
        let bytes = std::fs::read(&good).unwrap();
        assert_eq!(&bytes[..4], b"PAR1");
        let cases: [(&str, Vec<u8>); 4] = [
            ("truncated.parquet", bytes[..bytes.len() / 2].to_vec()),
            ("nofooter.parquet", bytes[..bytes.len() - 4].to_vec()),
            (
                "garbage.parquet",
                b"this is not a parquet file at all".to_vec(),
            ),
            ("empty.parquet", Vec::new()),
        ];
        for (name, content) in cases {
            let p = d.join(name);
            std::fs::write(&p, content).unwrap();
            let e = read_table(&p).unwrap_err();
            assert!(e.to_string().contains(name), "{e}");
            let e = read_baseline_table(&p, 2.2).unwrap_err();
            assert!(e.to_string().contains(name), "{e}");
        }
        let e = read_table(&d.join("missing.parquet")).unwrap_err();
        assert!(matches!(e, ColumnarError::Io { .. }) && e.to_string().contains("missing.parquet"));
    }

    #[test]
    fn pyarrow_and_polars_read_what_we_write() {
        let Some(py) = crate::python_fits::python() else {
            return;
        };
        let d = dir("python");
        let path = d.join("t.parquet");
        write_batches(&path, TableFormat::Parquet, &SIZES);
        let sizes: Vec<String> = SIZES.iter().map(|s| s.to_string()).collect();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_parquet.py");
        let out = std::process::Command::new(py)
            .arg(script)
            .arg(&path)
            .arg(sizes.join(","))
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // 21 rows in 3 row groups: the empty batch wrote none.
        assert!(stdout.starts_with("OK 21 rows, 3 row groups"), "{stdout}");
    }

    /// Files written by pyarrow, as users' own tables are (snappy, nullable columns, int32,
    /// uint32, float32, several row groups; zstd as polars writes): read with nulls as NaN in
    /// float columns; a null integer is an error naming its row in the file, and a date column
    /// is refused rather than read as bare integers.
    #[test]
    fn reads_what_pyarrow_writes() {
        let Some(py) = crate::python_fits::python() else {
            return;
        };
        let d = dir("foreign");
        let script =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/write_foreign_parquet.py");
        let out = std::process::Command::new(py)
            .arg(script)
            .arg(&d)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let t = read_table(&d.join("ok.parquet")).unwrap();
        let names: Vec<&str> = t.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["x", "y", "n", "u", "b", "s"]);
        let ColumnValues::F64(x) = &t[0].1 else {
            panic!("x: {:?}", t[0].1)
        };
        assert_eq!(x[..4], [0.5, 1.5, 2.5, 3.5]);
        assert!(x[4].is_nan() && x[5] == 5.5);
        assert_eq!(
            t[1].1,
            ColumnValues::F64(vec![0.25, -1.0, 2.0, 3.0, 4.0, 1e-3f32 as f64])
        );
        assert_eq!(t[2].1, ColumnValues::I64(vec![1, -2, 3, 4, 5, 2147483647]));
        assert_eq!(t[3].1, ColumnValues::I64(vec![0, 1, 2, 3, 4, 4294967295]));
        assert_eq!(
            t[4].1,
            ColumnValues::Bool(vec![true, false, true, true, false, false])
        );
        let strings = ["a", "b,c", "", "d", "e", "f"].map(String::from).to_vec();
        assert_eq!(t[5].1, ColumnValues::Str(strings));
        let e = read_table(&d.join("null_int.parquet"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("column `k`") && e.contains("null in row 4"),
            "{e}"
        );
        let e = read_table(&d.join("date.parquet")).unwrap_err().to_string();
        assert!(
            e.contains("column `day`") && e.contains("unsupported type"),
            "{e}"
        );
        let z = read_table(&d.join("zstd.parquet")).unwrap();
        assert_eq!(z[0].1, ColumnValues::F64(vec![1.0, 2.0]));
    }

    /// Replay's `pol.parquet` layout: time, pol_* (µm), res_* (µm), var_* (rad²).
    fn pol_columns(n: usize) -> (Vec<ColumnSpec>, Vec<ColumnValues>) {
        let mut specs = vec![ColumnSpec::f64("time")];
        let mut values = vec![ColumnValues::F64(
            (0..n).map(|k| k as f64 / 1000.0).collect(),
        )];
        let mut state: u64 = 99;
        let mut noise = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for (b, name) in BASELINE_NAMES.iter().enumerate() {
            let (mut d, mut x) = (0.0, 0.0);
            let pol: Vec<f64> = (0..n)
                .map(|_| {
                    d = 0.8 * d + 0.01 * noise();
                    x += d;
                    x
                })
                .collect();
            specs.push(ColumnSpec::f64(format!("pol_{name}")));
            values.push(ColumnValues::F64(pol));
            specs.push(ColumnSpec::f64(format!("res_{name}")));
            values.push(ColumnValues::F64((0..n).map(|_| 0.001 * noise()).collect()));
            specs.push(ColumnSpec::f64(format!("var_{name}")));
            values.push(ColumnValues::F64(vec![1e-3 * (b + 1) as f64; n]));
        }
        (specs, values)
    }

    #[test]
    fn fit_atmosphere_reads_parquet_like_csv() {
        let d = dir("pol");
        let n = 5000;
        let (specs, values) = pol_columns(n);
        // Parquet in 5 row groups, CSV in one batch.
        let pq = d.join("pol.parquet");
        let mut w = TableWriter::create(&pq, TableFormat::Parquet, specs.clone(), false).unwrap();
        for b in 0..5 {
            let part: Vec<ColumnValues> = values
                .iter()
                .map(|v| match v {
                    ColumnValues::F64(x) => ColumnValues::F64(x[b * 1000..(b + 1) * 1000].to_vec()),
                    _ => unreachable!(),
                })
                .collect();
            w.write_batch(&part).unwrap();
        }
        w.finish().unwrap();
        let csv = d.join("pol.csv");
        write_table(
            &csv,
            TableFormat::Csv,
            specs.into_iter().zip(values.clone()).collect(),
            false,
        )
        .unwrap();
        let tp = read_baseline_table(&pq, 2.2).unwrap();
        let tc = read_baseline_table(&csv, 2.2).unwrap();
        assert!(tp.from_um && tc.from_um);
        assert_eq!(tp.time_s.len(), n);
        // The µm → rad conversion: phase = 2π/λ0 · pol.
        let ColumnValues::F64(pol12) = &values[1] else {
            unreachable!()
        };
        let scale = 2.0 * std::f64::consts::PI / 2.2;
        for k in [0, 1234, n - 1] {
            assert_eq!(tp.phase_rad[0][k], pol12[k] * scale);
        }
        let nv = tp.noise_var.as_ref().unwrap();
        assert_eq!(nv[5][17], 6e-3);
        assert_eq!(tp, tc);
        let cfg = AtmosphereFitConfig {
            window_s: 2.0,
            step_s: 1.0,
            ..Default::default()
        };
        let fp = fit_atmosphere(&tp.time_s, &tp.phase_rad, tp.noise_var.as_ref(), &cfg).unwrap();
        let fc = fit_atmosphere(&tc.time_s, &tc.phase_rad, tc.noise_var.as_ref(), &cfg).unwrap();
        assert_eq!(fp.n_windows, 4);
        assert_eq!(fp.rows.len(), fc.rows.len());
        for (a, b) in fp.rows.iter().zip(&fc.rows) {
            for (x, y) in a.v.iter().zip(&b.v).chain(a.gain.iter().zip(&b.gain)) {
                assert!((x - y).abs() <= 1e-12, "{x} vs {y}");
            }
            assert!((a.sigma2 - b.sigma2).abs() <= 1e-12 * b.sigma2.abs());
            assert_eq!(a.noise_var, b.noise_var);
        }
        // Replay's Parquet with the var_* columns: Σ_w is the median of each window.
        assert_eq!(fp.rows[0].noise_var, 1e-3);
        assert_eq!(fp.rows[5].noise_var, 6e-3);
    }
}

/// Rows given row-major (replay's telemetry) read back as the same rows given by columns: 101
/// columns of four kinds (f32 keeping the nearest float32), chunks of rows across the end of a
/// row group (16384 rows), given in one array of doubles (`write_rows`) or with the float32
/// columns apart (`write_rows_split`, every other chunk), integers up to 2⁵³ and NaN kept bit
/// for bit, in both formats; a string column, a cut row or split arrays of different numbers of
/// rows are refused.
#[cfg(feature = "parquet")]
#[test]
fn row_major_batches_equal_column_batches() {
    use gravity_ft::io::columnar::ColumnKind;
    let d = dir("rows");
    let ncol = 101;
    let wide: Vec<ColumnSpec> = (0..ncol)
        .map(|j| match j % 4 {
            0 => ColumnSpec::f64(format!("f{j}")),
            1 => ColumnSpec::i64(format!("i{j}")),
            2 => ColumnSpec::bool(format!("b{j}")),
            _ => ColumnSpec::f32(format!("s{j}")),
        })
        .collect();
    let value = |r: usize, j: usize| -> f64 {
        match j % 4 {
            0 if (r + j).is_multiple_of(11) => f64::NAN,
            0 => (r * ncol + j) as f64 / 3.0 - 50.0,
            1 if r == 1 => (1i64 << 53) as f64,
            1 => (r as i64 * 1000 - j as i64) as f64,
            2 => ((r + j) % 2) as f64,
            // A single-precision column is given doubles and keeps their nearest f32.
            _ if r == 2 => f64::INFINITY,
            _ => (r * ncol + j) as f64 / 7.0,
        }
    };
    // The last batch crosses the end of the first row group (16384 rows).
    let batches = [200usize, 1, 70, 20000];
    for format in [TableFormat::Parquet, TableFormat::Csv] {
        let by_rows = d.join(format!("rows.{}", format.extension()));
        let mut w = TableWriter::create(&by_rows, format, wide.clone(), false).unwrap();
        let mut r0 = 0;
        let mut want: Vec<ColumnValues> = wide
            .iter()
            .map(|s| match s.kind {
                gravity_ft::io::columnar::ColumnKind::I64 => ColumnValues::I64(vec![]),
                gravity_ft::io::columnar::ColumnKind::Bool => ColumnValues::Bool(vec![]),
                _ => ColumnValues::F64(vec![]),
            })
            .collect();
        for (i, &n) in batches.iter().enumerate() {
            let rows: Vec<f64> = (r0..r0 + n)
                .flat_map(|r| (0..ncol).map(move |j| value(r, j)))
                .collect();
            if i % 2 == 0 {
                w.write_rows(&rows).unwrap();
            } else {
                let (mut doubles, mut singles) = (vec![], vec![]);
                for (k, &x) in rows.iter().enumerate() {
                    if wide[k % ncol].kind == ColumnKind::F32 {
                        singles.push(x as f32);
                    } else {
                        doubles.push(x);
                    }
                }
                w.write_rows_split(&doubles, &singles).unwrap();
            }
            for (j, c) in want.iter_mut().enumerate() {
                for r in r0..r0 + n {
                    match c {
                        ColumnValues::F64(v) if wide[j].kind == ColumnKind::F32 => {
                            v.push(value(r, j) as f32 as f64)
                        }
                        ColumnValues::F64(v) => v.push(value(r, j)),
                        ColumnValues::I64(v) => v.push(value(r, j) as i64),
                        ColumnValues::Bool(v) => v.push(value(r, j) != 0.0),
                        ColumnValues::Str(_) => unreachable!(),
                    }
                }
            }
            r0 += n;
        }
        assert_eq!(w.rows_written(), r0);
        let e = w.write_rows(&[1.0; 100]).unwrap_err().to_string();
        assert!(e.contains("not a whole number of rows"), "{e}");
        // 76 doubles and 25 singles per row: two rows of one, one of the other.
        let e = w
            .write_rows_split(&[1.0; 152], &[1.0; 25])
            .unwrap_err()
            .to_string();
        assert!(e.contains("not the same whole number of rows"), "{e}");
        assert_eq!(w.rows_written(), r0);
        w.finish().unwrap();
        let got = read_table(&by_rows).unwrap();
        assert_eq!(got.len(), ncol);
        for ((name, g), (s, w)) in got.iter().zip(wide.iter().zip(&want)) {
            assert_eq!(name, &s.name);
            match (g, w) {
                (ColumnValues::F64(a), ColumnValues::F64(b)) if s.kind == ColumnKind::F32 => {
                    // CSV holds the f32's shortest decimal, which reads back as the f64
                    // nearest to it: the f32 is what is kept.
                    let a: Vec<u32> = a.iter().map(|&x| (x as f32).to_bits()).collect();
                    let b: Vec<u32> = b.iter().map(|&x| (x as f32).to_bits()).collect();
                    assert_eq!(a, b, "{format:?} column {name}");
                }
                (ColumnValues::F64(a), ColumnValues::F64(b)) => {
                    let a: Vec<u64> = a.iter().map(|x| x.to_bits()).collect();
                    let b: Vec<u64> = b.iter().map(|x| x.to_bits()).collect();
                    assert_eq!(a, b, "{format:?} column {name}");
                }
                _ => assert_eq!(g, w, "{format:?} column {name}"),
            }
        }
    }
    let mut w = TableWriter::create(&d.join("s.csv"), TableFormat::Csv, specs(), false).unwrap();
    let e = w.write_rows(&[0.0; 4]).unwrap_err().to_string();
    assert!(e.contains("column `name` is a string"), "{e}");
}

/// The split row-major path with one of its arrays empty: a table of float32 columns only, and
/// one without any, each across the end of a row group, read back as written (the float32
/// values bit for bit), in both formats.
#[cfg(feature = "parquet")]
#[test]
fn split_rows_of_a_single_kind() {
    let d = dir("split");
    let n = 20_000;
    for format in [TableFormat::Parquet, TableFormat::Csv] {
        let ext = format.extension();
        let singles_only: Vec<ColumnSpec> =
            (0..3).map(|j| ColumnSpec::f32(format!("s{j}"))).collect();
        let values: Vec<f32> = (0..n * 3).map(|k| k as f32 / 3.0 - 7.0).collect();
        let path = d.join(format!("singles.{ext}"));
        let mut w = TableWriter::create(&path, format, singles_only, false).unwrap();
        let (a, b) = values.split_at(3 * 123);
        w.write_rows_split(&[], a).unwrap();
        w.write_rows_split(&[], b).unwrap();
        w.write_rows_split(&[], &[]).unwrap();
        assert_eq!(w.rows_written(), n);
        w.finish().unwrap();
        let got = read_table(&path).unwrap();
        for (j, (_, c)) in got.iter().enumerate() {
            let ColumnValues::F64(v) = c else {
                panic!("{format:?}: column {j} is {c:?}")
            };
            let want: Vec<u32> = (0..n).map(|r| values[r * 3 + j].to_bits()).collect();
            let have: Vec<u32> = v.iter().map(|&x| (x as f32).to_bits()).collect();
            assert_eq!(have, want, "{format:?} column {j}");
        }
        let doubles_only = vec![ColumnSpec::f64("x"), ColumnSpec::i64("k")];
        let path = d.join(format!("doubles.{ext}"));
        let mut w = TableWriter::create(&path, format, doubles_only, false).unwrap();
        let rows: Vec<f64> = (0..n).flat_map(|r| [r as f64 / 7.0, r as f64]).collect();
        w.write_rows_split(&rows, &[]).unwrap();
        let e = w
            .write_rows_split(&rows[..2], &[1.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("not the same whole number of rows"), "{e}");
        w.finish().unwrap();
        let got = read_table(&path).unwrap();
        let (ColumnValues::F64(x), ColumnValues::I64(k)) = (&got[0].1, &got[1].1) else {
            panic!("{format:?}: {got:?}")
        };
        assert_eq!(x.len(), n);
        assert!((0..n).all(|r| x[r].to_bits() == (r as f64 / 7.0).to_bits() && k[r] == r as i64));
    }
}

/// Floating-point columns are compressed only where LZ4 finds something: at least a quarter of
/// the first row group's values repeating the one before (held commands, references).
#[cfg(feature = "parquet")]
#[test]
fn only_float_columns_that_repeat_are_compressed() {
    use ::parquet::basic::Compression;
    use ::parquet::file::reader::{FileReader, SerializedFileReader};
    let d = dir("lz4");
    let path = d.join("t.parquet");
    let specs = vec![
        ColumnSpec::f64("noise"),
        ColumnSpec::f64("held"),
        ColumnSpec::f64("few_repeats"),
        ColumnSpec::f32("noise32"),
        ColumnSpec::i64("count"),
    ];
    let n = 5000;
    let mut w = TableWriter::create(&path, TableFormat::Parquet, specs, false).unwrap();
    let mut rows = vec![];
    for r in 0..n {
        let x = ((r * 7919) % 10007) as f64 * 1.37e-3;
        rows.extend([
            x,
            (r / 10) as f64,
            // one value in five repeats the one before: below a quarter
            if r % 5 == 1 {
                ((r - 1) * 3) as f64
            } else {
                (r * 3) as f64
            },
            x,
            (r % 3) as f64,
        ]);
    }
    w.write_rows(&rows).unwrap();
    w.finish().unwrap();
    let reader = SerializedFileReader::new(std::fs::File::open(&path).unwrap()).unwrap();
    let rg = reader.metadata().row_group(0);
    let got: Vec<(String, Compression)> = (0..rg.num_columns())
        .map(|i| {
            (
                rg.column(i).column_path().string(),
                rg.column(i).compression(),
            )
        })
        .collect();
    let want = [
        ("noise", Compression::UNCOMPRESSED),
        ("held", Compression::LZ4_RAW),
        ("few_repeats", Compression::UNCOMPRESSED),
        ("noise32", Compression::UNCOMPRESSED),
        ("count", Compression::LZ4_RAW),
    ];
    for ((name, c), (wn, wc)) in got.iter().zip(want) {
        assert_eq!((name.as_str(), *c), (wn, wc));
    }
    // and the values are all there
    let t = read_table(&path).unwrap();
    assert_eq!(
        t[1].1,
        ColumnValues::F64((0..n).map(|r| (r / 10) as f64).collect())
    );
}

/// Rows given row-major and batches given by columns may be mixed: the pending rows become a
/// row group before the batch, and `finish` writes the last ones, so every row is there, in
/// order, in row groups of at most 16384 rows.
#[cfg(feature = "parquet")]
#[test]
fn rows_and_batches_mix_in_order() {
    use ::parquet::file::reader::{FileReader, SerializedFileReader};
    let d = dir("mix");
    let path = d.join("m.parquet");
    let specs = vec![ColumnSpec::f64("x"), ColumnSpec::i64("k")];
    let mut w = TableWriter::create(&path, TableFormat::Parquet, specs, false).unwrap();
    let rows = |a: usize, b: usize| -> Vec<f64> {
        (a..b).flat_map(|r| [r as f64 * 0.5, r as f64]).collect()
    };
    w.write_rows(&rows(0, 20_000)).unwrap();
    w.write_batch(&[
        ColumnValues::F64((20_000..20_010).map(|r| r as f64 * 0.5).collect()),
        ColumnValues::I64((20_000..20_010).collect()),
    ])
    .unwrap();
    w.write_rows(&rows(20_010, 20_013)).unwrap();
    assert_eq!(w.rows_written(), 20_013);
    w.finish().unwrap();
    let t = read_table(&path).unwrap();
    assert_eq!(t[1].1, ColumnValues::I64((0..20_013).collect()));
    assert_eq!(
        t[0].1,
        ColumnValues::F64((0..20_013).map(|r| r as f64 * 0.5).collect())
    );
    let reader = SerializedFileReader::new(std::fs::File::open(&path).unwrap()).unwrap();
    let groups: Vec<i64> = reader
        .metadata()
        .row_groups()
        .iter()
        .map(|g| g.num_rows())
        .collect();
    assert_eq!(groups, vec![16384, 3616, 10, 3]);
}

#[cfg(feature = "parquet")]
#[test]
fn a_footer_declaring_more_rows_than_the_file_holds_is_refused() {
    // Found by fuzzing (fuzz/README.md): 2.4 kB whose footer declares 1.6e11 rows; the reader
    // asked for 1.3 TB and aborted. It is refused from the footer, before any decoding.
    let f = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/regressions/parquet/oom_declared_rows.parquet");
    let started = std::time::Instant::now();
    let e = gravity_ft::io::columnar::read_table(&f)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("declares") && e.contains("oom_declared_rows.parquet"),
        "{e}"
    );
    assert!(
        started.elapsed().as_secs_f64() < 1.0,
        "{:?}",
        started.elapsed()
    );
}

#[cfg(feature = "parquet")]
#[test]
fn page_headers_declaring_impossible_sizes_are_refused() {
    // Found by fuzzing (fuzz/README.md): a dictionary page declaring 5.4e9 values (the
    // `parquet` crate asked for 43 GB and the process aborted) and pages declaring 1.36 GB
    // uncompressed from a few hundred bytes (seconds of decompression). The page headers are
    // read before the crate decodes them (`io::parquet_pages`).
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/parquet");
    for (name, what) in [
        // Its pages' headers are not even valid Thrift (a type 13).
        ("oom_dictionary_values.parquet", "page header"),
        ("slow_declared_rows.parquet", "uncompressed"),
        ("slow_page_size_2.parquet", "uncompressed"),
    ] {
        let started = std::time::Instant::now();
        let e = gravity_ft::io::columnar::read_table(&dir.join(name))
            .unwrap_err()
            .to_string();
        assert!(e.contains(what) && e.contains(name), "{name}: {e}");
        assert!(
            started.elapsed().as_secs_f64() < 1.0,
            "{name}: {:?}",
            started.elapsed()
        );
    }
}

#[cfg(feature = "parquet")]
#[test]
fn tables_written_by_pyarrow_pass_the_page_checks() {
    // The page-header reader (`io::parquet_pages`) against another writer's pages: the
    // compressions the reader supports (not gzip), format 1.0 and 2.6, data pages v1 and v2, statistics, a
    // dictionary-encoded constant column, a string column, small pages (many per chunk).
    let Some(py) = crate::python_fits::python() else {
        return;
    };
    let d = dir("pyarrow-pages");
    let script = r#"
import sys, numpy as np, pyarrow as pa, pyarrow.parquet as pq
rng = np.random.default_rng(1)
n = 20000
cols = {"time": np.arange(n) / 909.0, "const": np.zeros(n), "label": ["x"] * n,
        "count": np.arange(n, dtype=np.int64)}
for b in ["12", "13", "14", "23", "24", "34"]:
    cols[b] = np.cumsum(rng.normal(0, 0.05, n))
t = pa.table(cols)
for comp in ["zstd", "snappy", "lz4", "none"]:
    for v in ["1.0", "2.6"]:
        for dpv in ["1.0", "2.0"]:
            pq.write_table(t, f"{sys.argv[1]}/{comp}_{v}_{dpv}.parquet", compression=comp,
                           version=v, data_page_version=dpv, data_page_size=4096)
"#;
    let o = std::process::Command::new(py)
        .args(["-c", script, d.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut n = 0;
    for e in std::fs::read_dir(&d).unwrap() {
        let f = e.unwrap().path();
        let cols = read_table(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let count = cols.iter().find(|(name, _)| name == "count").unwrap();
        match &count.1 {
            ColumnValues::I64(v) => assert_eq!(v.len(), 20000),
            _ => panic!("count"),
        }
        n += 1;
    }
    assert_eq!(n, 16);
}
