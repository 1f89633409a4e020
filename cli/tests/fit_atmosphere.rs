//! `gravity-ft fit-atmosphere`: the product is written and the JSON has the model of each baseline.

use serde_json::Value;
use std::process::Command;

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
    let j: Value = serde_json::from_slice(&o.stdout).unwrap();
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
