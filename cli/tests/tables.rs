//! Tables that know what they are (issue 16 item 1): the table products of a replay of the
//! simulated sample and of a "real" recording (the sample without the simulator's OPDC columns,
//! under another ARCFILE, date and target) read with DuckDB and polars (`tests/python/
//! check_tables.py`): identical telemetry schemas through one glob, `WHERE scope = 'exposure'`,
//! the identity in every Parquet file's key-value metadata against the header, the same types
//! from CSV and Parquet, one type per column name, no column named after an SQL keyword. The
//! Rust side checks what needs no Python: the metadata through our own reader, the columns of
//! the residual and baseline tables.

#[path = "../../tests/it/scratch.rs"]
mod scratch;

use gravity_ft::io::columnar::{read_metadata, read_table, ColumnValues};
use gravity_ft::io::fits::{FitsRecording, FitsWriter, PixelType};
use gravity_ft::io::{FrameBlock, KeyValue, Recording, UtcTime};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn tmpdir(name: &str) -> PathBuf {
    scratch::sweep_dead();
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gravity-ft-tables-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn gravity_ft(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn replay(rec: &Path, out: &Path, extra: &[&str]) {
    let r = root();
    let path = |p: &Path| p.to_str().unwrap().to_string();
    let mut args: Vec<String> = vec![
        "replay".into(),
        path(rec),
        "--p2vm".into(),
        path(&r.join("testdata/sim/p2vm.fits")),
        "--piezo".into(),
        path(&r.join("testdata/sim/piezo.fits")),
        "-o".into(),
        path(out),
        "-q".into(),
        "--no-plots".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    gravity_ft(&args.iter().map(String::as_str).collect::<Vec<_>>());
}

/// The shipped sample as a real recording would be: no `SIM_U_PIEZO`/`SIM_DL` in OPDC, another
/// exposure (ARCFILE, DATE-OBS, MJD-OBS) of another night and another target.
fn real_like(path: &Path) {
    let mut rec = FitsRecording::open(&root().join("testdata/sim/obs_at_good.fits")).unwrap();
    let mut block = FrameBlock::default();
    rec.read_frames(0, rec.n_frames(), &mut block).unwrap();
    let mut opdc = rec.opdc().unwrap().unwrap();
    assert!(opdc.sim_u_piezo.is_some(), "the sample is simulated");
    opdc.sim_u_piezo = None;
    opdc.sim_dl = None;
    let mut h = rec.header().clone();
    let s = |x: &str| KeyValue::Str(x.into());
    let start = "2027-03-02T03:04:05.678";
    h.set("DATE-OBS", s(start), "");
    h.set(
        "MJD-OBS",
        KeyValue::Float(UtcTime::parse_iso(start).unwrap().mjd()),
        "",
    );
    h.set("ARCFILE", s(&format!("GRAVI.{start}.fits")), "");
    h.set("OBJECT", s("HD 100546"), "");
    h.set("ESO FT ROBJ NAME", s("HD 100546"), "");
    h.set("RA", KeyValue::Float(173.355625), "");
    h.set("DEC", KeyValue::Float(-70.194739), "");
    let mut w = FitsWriter::create(path, &h, rec.layout(), PixelType::F32, false).unwrap();
    w.write_frames(&block).unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
}

fn column<'a>(t: &'a [(String, ColumnValues)], name: &str) -> &'a ColumnValues {
    &t.iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("no column {name}"))
        .1
}

#[test]
fn table_products_know_their_exposure() {
    let dir = tmpdir("identity");
    let replays = dir.join("replays");
    // Replay writes its OUTDIR into a folder that exists (it creates no tree).
    std::fs::create_dir_all(&replays).unwrap();
    let (sim_out, real_out) = (replays.join("sim"), replays.join("real"));
    let sim_rec = root().join("testdata/sim/obs_at_good.fits");
    let real_rec = dir.join("real.fits");
    real_like(&real_rec);
    replay(&sim_rec, &sim_out, &[]);
    replay(&real_rec, &real_out, &[]);
    let (csv_out, real_csv_out) = (dir.join("csv"), dir.join("csv-real"));
    replay(&sim_rec, &csv_out, &["--format", "csv"]);
    replay(&real_rec, &real_csv_out, &["--format", "csv"]);
    let ar = dir.join("ar.fits");
    gravity_ft(&[
        "fit-atmosphere",
        sim_out.join("pol.parquet").to_str().unwrap(),
        "--window",
        "0",
        "-o",
        ar.to_str().unwrap(),
    ]);

    // Our reader: the identity of the real recording in every table's metadata; its night is
    // the evening before 03:04 UTC.
    for product in ["telemetry", "pol", "psd", "residuals", "baselines"] {
        let kv = read_metadata(&real_out.join(format!("{product}.parquet"))).unwrap();
        let get = |k: &str| kv.iter().find(|(key, _)| key == k).unwrap().1.clone();
        assert_eq!(get("product"), product);
        assert_eq!(get("night"), "2027-03-01");
        assert_eq!(get("exposure_id"), "GRAVI.2027-03-02T03_04_05.678");
        assert_eq!(get("target"), "HD 100546");
        assert_eq!(get("dpr_type"), "OBJECT");
        assert_eq!(get("gravity_ft_version"), env!("CARGO_PKG_VERSION"));
    }
    // A CSV has no metadata.
    assert!(read_metadata(&csv_out.join("telemetry.csv"))
        .unwrap()
        .is_empty());
    let ar_kv = read_metadata(&dir.join("ar.parquet")).unwrap();
    let sim_kv = read_metadata(&sim_out.join("pol.parquet")).unwrap();
    for key in ["night", "exposure_id", "mjd_obs", "core_config_hash"] {
        let get = |kv: &[(String, String)]| kv.iter().find(|(k, _)| k == key).unwrap().1.clone();
        assert_eq!(
            get(&ar_kv),
            get(&sim_kv),
            "{key}: ar.parquet inherits pol.parquet's"
        );
    }

    // The residual and baseline tables: identity columns, integer baselines, scope.
    let res = read_table(&real_out.join("residuals.csv")).unwrap();
    let n = column(&res, "scope").len();
    assert_eq!(
        column(&res, "night"),
        &ColumnValues::Str(vec!["2027-03-01".into(); n])
    );
    let ColumnValues::Str(scope) = column(&res, "scope") else {
        panic!("scope is text")
    };
    let ColumnValues::I64(frames) = column(&res, "science_frame") else {
        panic!("science_frame is an integer")
    };
    for (s, f) in scope.iter().zip(frames) {
        assert_eq!(s == "exposure", *f == -1, "{s} {f}");
        if s != "exposure" {
            assert_eq!(*s, format!("frame {f}"));
        }
    }
    let b = read_table(&real_out.join("baselines.parquet")).unwrap();
    assert_eq!(
        column(&b, "baseline"),
        &ColumnValues::I64(vec![12, 13, 14, 23, 24, 34])
    );
    assert!(b.iter().all(|(n, _)| n != "scope" && n != "science_frame"));
    let sim_tel = read_table(&sim_out.join("telemetry.parquet")).unwrap();
    let real_tel = read_table(&real_out.join("telemetry.parquet")).unwrap();
    let names = |t: &[(String, ColumnValues)]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&sim_tel), names(&real_tel));
    let ColumnValues::F64(sim_u) = column(&real_tel, "sim_u_piezo_1") else {
        panic!("a float column")
    };
    assert!(sim_u.iter().all(|x| x.is_nan()));

    match std::env::var_os("GRAVITY_FT_PYTHON") {
        Some(py) => {
            let o = Command::new(py)
                .arg(root().join("tests/python/check_tables.py"))
                .args([&sim_out, &sim_rec, &real_out, &real_rec, &csv_out])
                .arg(dir.join("ar.parquet"))
                .arg(&real_csv_out)
                .output()
                .unwrap();
            assert!(
                o.status.success() && String::from_utf8_lossy(&o.stdout).contains("OK"),
                "check_tables.py: {}{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        None if std::env::var_os("CI").is_some() => panic!("CI must set GRAVITY_FT_PYTHON"),
        None => eprintln!("skipped the Python checks: GRAVITY_FT_PYTHON unset"),
    }
}
