//! `gravity-ft fit-atmosphere`: the product is written and the JSON has the model of each baseline;
//! the Parquet (or CSV) copy next to it has the FITS product's rows; a Parquet input gives the fit
//! of the equivalent CSV.

use gravity_ft::io::columnar::{read_table, write_table, ColumnSpec, ColumnValues, TableFormat};
use gravity_ft::io::fits;
use serde_json::Value;
use std::path::Path;
use std::process::Command;

/// Every column of the FITS product's `AR_FIT` table equals the copy's columns: scalar cells by
/// name in lower case (but `WINDOW` as `fit_window`: `window` is a reserved word of SQL), vector
/// cells element k as `name_k` (bit for bit: both are f64); `BASELINE` as the integer 12…34.
fn assert_copy_equals_fits(fits_path: &Path, copy: &Path) {
    let t = fits::read_table(fits_path, "AR_FIT").unwrap();
    let c = read_table(copy).unwrap();
    let get = |n: &str| {
        c.iter()
            .find(|(m, _)| m == n)
            .map(|(_, v)| v.clone())
            .unwrap_or_else(|| panic!("{}: no column {n}", copy.display()))
    };
    let nrows = t.nrows();
    assert_eq!(nrows, 18, "3 windows × 6 baselines");
    let mut expected_columns = 0;
    for col in &t.columns {
        let name = match col.name.to_lowercase() {
            n if n == "window" => "fit_window".to_string(),
            n => n,
        };
        if let Some(s) = col.strings() {
            expected_columns += 1;
            let want: Vec<String> = s.iter().map(|x| x.trim_end().to_string()).collect();
            if name == "baseline" {
                let numbers = want.iter().map(|b| b.parse::<i64>().unwrap()).collect();
                assert_eq!(get(&name), ColumnValues::I64(numbers), "{name}");
                assert!(want.iter().all(|b| b.len() == 2), "{want:?}");
            } else {
                assert_eq!(get(&name), ColumnValues::Str(want), "{name}");
            }
            continue;
        }
        let (v, repeat) = col.f64_values().unwrap();
        expected_columns += repeat;
        for k in 0..repeat {
            let cname = if repeat == 1 {
                name.clone()
            } else {
                format!("{name}_{}", k + 1)
            };
            let want: Vec<u64> = (0..nrows).map(|r| v[r * repeat + k].to_bits()).collect();
            let got: Vec<u64> = get(&cname)
                .to_f64()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            assert_eq!(got, want, "{cname}");
        }
    }
    // 1 + 2 + 1 + 29 + 30 + 2 + 30 + 5 + 4 columns, no more.
    assert_eq!(expected_columns, 104);
    assert_eq!(c.len(), expected_columns);
    assert_eq!(
        get("fit_window"),
        ColumnValues::I64((0..18).map(|r| r / 6).collect())
    );
}

#[test]
fn fit_atmosphere_writes_product_and_json() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("fit-atmosphere-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let input = dir.join("pol.csv");
    let out = dir.join("ar.fits");
    // An integrated AR(1) per baseline, driven by a small LCG (uniform noise is fine here).
    let mut state: u64 = 12345;
    let mut noise = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let n = 6000;
    let mut s = String::from("time,pol_12,pol_13,pol_14,pol_23,pol_24,pol_34\n");
    let mut d = [0.0; 6];
    let mut x = [0.0; 6];
    for k in 0..n {
        s.push_str(&format!("{}", k as f64 / 1000.0));
        for b in 0..6 {
            d[b] = 0.9 * d[b] + 0.01 * noise();
            x[b] += d[b];
            s.push_str(&format!(",{}", x[b]));
        }
        s.push('\n');
    }
    std::fs::write(&input, s).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(["--json", "fit-atmosphere"])
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .args([
            "--window",
            "4",
            "--step",
            "1",
            "--noise-var",
            "0.01",
            "--force",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.exists());
    let copy = dir.join("ar.parquet");
    assert_copy_equals_fits(&out, &copy);
    let j: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["table"].as_str().unwrap(), copy.to_str().unwrap());
    assert_eq!(j["command"], "fit-atmosphere");
    assert_eq!(j["windows"], 3);
    let bl = j["baselines"].as_array().unwrap();
    assert_eq!(bl.len(), 6);
    for b in bl {
        assert_eq!(b["p"].as_array().unwrap().len(), 29);
        assert_eq!(b["v"].as_array().unwrap().len(), 30);
        assert_eq!(b["kalman_gain"].as_array().unwrap().len(), 30);
        assert!(b["sigma2"].as_f64().unwrap() > 0.0);
    }
    // Without --force the product is not overwritten; a missing column names the file.
    let o = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(["fit-atmosphere"])
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .args(["--noise-var", "0.01"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--force"));
    // An existing table copy alone is refused too, before anything is written.
    let out2 = dir.join("ar2.fits");
    std::fs::write(dir.join("ar2.parquet"), "keep").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(["fit-atmosphere"])
        .arg(&input)
        .arg("-o")
        .arg(&out2)
        .args(["--noise-var", "0.01"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("ar2.parquet") && e.contains("--force"),
        "{e}"
    );
    assert!(!out2.exists());
    assert_eq!(
        std::fs::read_to_string(dir.join("ar2.parquet")).unwrap(),
        "keep"
    );

    // The same POL table as Parquet (replay's layout, with res_* columns that are ignored), and
    // the copy as CSV: same fit (JSON numbers equal to 1e-12), same rows as the FITS product.
    let (names, values): (Vec<String>, Vec<ColumnValues>) =
        read_table(&input).unwrap().into_iter().unzip();
    let mut cols: Vec<(ColumnSpec, ColumnValues)> = names
        .iter()
        .zip(&values)
        .map(|(n, v)| {
            (
                ColumnSpec::f64(n.as_str()),
                ColumnValues::F64(v.to_f64().unwrap()),
            )
        })
        .collect();
    for n in ["12", "13", "14", "23", "24", "34"] {
        cols.push((
            ColumnSpec::f64(format!("res_{n}")),
            ColumnValues::F64(vec![0.5; values[0].len()]),
        ));
    }
    let input_pq = dir.join("pol.parquet");
    write_table(&input_pq, TableFormat::Parquet, cols, true).unwrap();
    let out3 = dir.join("ar3.fits");
    let o3 = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(["--json", "fit-atmosphere"])
        .arg(&input_pq)
        .arg("-o")
        .arg(&out3)
        .args([
            "--window",
            "4",
            "--step",
            "1",
            "--noise-var",
            "0.01",
            "--format",
            "csv",
            "--force",
        ])
        .output()
        .unwrap();
    assert!(
        o3.status.success(),
        "{}",
        String::from_utf8_lossy(&o3.stderr)
    );
    assert!(!dir.join("ar3.parquet").exists());
    assert_copy_equals_fits(&out3, &dir.join("ar3.csv"));
    let j3: Value = serde_json::from_slice(&o3.stdout).unwrap();
    assert_eq!(j3["windows"], 3);
    for (a, b) in j["baselines"]
        .as_array()
        .unwrap()
        .iter()
        .zip(j3["baselines"].as_array().unwrap())
    {
        for key in ["v", "kalman_gain", "p"] {
            for (x, y) in a[key]
                .as_array()
                .unwrap()
                .iter()
                .zip(b[key].as_array().unwrap())
            {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                assert!((x - y).abs() <= 1e-12, "{key}: {x} vs {y}");
            }
        }
        let (x, y) = (a["sigma2"].as_f64().unwrap(), b["sigma2"].as_f64().unwrap());
        assert!((x - y).abs() <= 1e-12 * x, "σ²: {x} vs {y}");
    }
    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "time,pol_12\n0,1\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(["fit-atmosphere"])
        .arg(&bad)
        .arg("-o")
        .arg(dir.join("bad.fits"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("bad.csv") && e.contains("pol_13"),
        "{e}"
    );
}
