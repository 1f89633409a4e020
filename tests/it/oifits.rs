//! OIFITS v2 product (DESIGN.md §7, §10): the file holds what was computed, astropy reads every
//! required table and column (tests/python/check_oifits.py), fitsverify finds no error, and an
//! existing file is not overwritten without force.

use gravity_ft::analysis::debias::{DebiasedVis, FrameVis, VisAccumulator, VisResult};
use gravity_ft::geometry::{pistons_to_opd, BASELINES, N_BASE, N_TEL};
use gravity_ft::instrument::Polarization;
use gravity_ft::io::fits::{read_primary_header, read_table_version, ColumnData};
use gravity_ft::io::oifits::{
    write_oifits, write_oifits_with, Apart, NoParts, OifitsProduct, PartSource,
};
use gravity_ft::io::{Header, IoError, KeyValue};
use gravity_ft::rt::gd::modulation;
use num_complex::Complex64;
use serde_json::{json, Value};
use std::path::PathBuf;

const NWAVE: usize = 5;
const MJD: f64 = 60000.25;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-oifits-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Eight science frames (two cycles) of 6 DITs with a bias and a small deterministic jitter.
fn result(npol: usize) -> VisResult {
    result_of(npol, 8)
}

/// [`result`] with `frames` science frames.
fn result_of(npol: usize, frames: u64) -> VisResult {
    let nk = NWAVE * npol;
    let mut acc = VisAccumulator::new(NWAVE, npol);
    for f in 0..frames {
        let u = modulation(f);
        let ph = pistons_to_opd(&u);
        for n in 0..6 {
            let d = (f * 6 + n) as f64;
            let mut g = Vec::new();
            for (b, _) in BASELINES.iter().enumerate() {
                for k in 0..nk {
                    let v = Complex64::from_polar(
                        0.5 + 0.02 * k as f64,
                        0.3 * b as f64 - 0.1 * k as f64,
                    );
                    let jitter =
                        Complex64::new((d * 1.7 + k as f64).sin(), (d * 0.9 + b as f64).cos());
                    g.push(
                        v * 1000.0 * Complex64::from_polar(1.0, ph[b])
                            + Complex64::new(25.0, -12.0)
                            + jitter,
                    );
                }
            }
            let fl: Vec<f64> = (0..N_TEL * nk)
                .map(|i| 1000.0 + (d + i as f64).sin())
                .collect();
            acc.push(f, f as f64 * 0.5 + n as f64 * 0.01, &g, &fl, &u, true);
        }
    }
    acc.finish()
}

fn header() -> Header {
    let mut h = Header::default();
    h.set("OBJECT", KeyValue::Str("HD 12345".into()), "");
    h.set("MJD-OBS", KeyValue::Float(MJD), "");
    for (n, (s, t)) in [("U1", "UT1"), ("U2", "UT2"), ("U3", "UT3"), ("U4", "UT4")]
        .iter()
        .enumerate()
    {
        h.set(
            &format!("ESO ISS CONF STATION{}", n + 1),
            KeyValue::Str(s.to_string()),
            "",
        );
        h.set(
            &format!("ESO ISS CONF T{}NAME", n + 1),
            KeyValue::Str(t.to_string()),
            "",
        );
    }
    h
}

fn product(pol: Polarization) -> OifitsProduct {
    let wl: Vec<f64> = (0..NWAVE).map(|i| 2.0e-6 + 0.09e-6 * i as f64).collect();
    let bw = vec![0.09e-6; NWAVE];
    OifitsProduct::from_header(&header(), &wl, &bw, pol, result(pol.count()), "e")
}

fn f64_col(t: &gravity_ft::io::fits::Table, name: &str) -> Vec<f64> {
    t.f64_values(name)
        .unwrap_or_else(|| panic!("column {name}"))
        .0
}

fn deg(v: &[f64]) -> Vec<f64> {
    v.iter().map(|x| x.to_degrees()).collect()
}

/// Per-row channel values of per-`(item, k)` data for polarization `pol`, items in order.
fn rows(v: &[f64], nitems: usize, npol: usize, pol: usize) -> Vec<f64> {
    let nk = NWAVE * npol;
    (0..nitems)
        .flat_map(|x| v[x * nk + pol * NWAVE..x * nk + pol * NWAVE + NWAVE].to_vec())
        .collect()
}

#[test]
fn written_values_read_back() {
    let dir = tmpdir("values");
    let path = dir.join("vis.fits");
    let p = product(Polarization::Combined);
    write_oifits(&path, &p, false).unwrap();
    let e = p.vis.exposure.as_ref().unwrap();

    let vis = read_table_version(&path, "OI_VIS", 20).unwrap();
    assert_eq!(vis.nrows(), N_BASE);
    assert_eq!(
        vis.keyword("INSNAME"),
        Some(&KeyValue::Str("GRAVITY_FT".into()))
    );
    assert_eq!(vis.keyword("OI_REVN"), Some(&KeyValue::Int(2)));
    assert_eq!(
        vis.keyword("VISKIND"),
        Some(&KeyValue::Str("DEBIASED_EXPOSURE".into()))
    );
    assert_eq!(f64_col(&vis, "VISPHI"), deg(&e.vis_phi));
    assert_eq!(f64_col(&vis, "VISAMP"), e.vis_amp);
    assert_eq!(
        f64_col(&vis, "STA_INDEX"),
        vec![100., 101., 100., 102., 100., 103., 101., 102., 101., 103., 102., 103.]
    );
    // VISDATA (complex, single precision) holds the debiased coherent flux.
    let vd = f64_col(&vis, "VISDATA");
    for (i, g) in e.gamma.iter().enumerate() {
        assert!(
            (vd[2 * i] - g.re).abs() <= 1e-6 * g.norm()
                && (vd[2 * i + 1] - g.im).abs() <= 1e-6 * g.norm()
        );
    }
    // MJD of the exposure: start + mid time.
    let mjd = f64_col(&vis, "MJD");
    assert!((mjd[0] - (MJD + e.time_s / 86400.0)).abs() < 1e-12);
    let time = f64_col(&vis, "TIME");
    assert!((time[0] - (0.25 * 86400.0 + e.time_s)).abs() < 1e-9);

    let raw = read_table_version(&path, "OI_VIS", 220).unwrap();
    assert_eq!(raw.nrows(), 8 * N_BASE);
    let mut want = Vec::new();
    let mut modp = Vec::new();
    for f in &p.vis.frames {
        want.extend(deg(&f.vis_phi));
        modp.extend(deg(&f.modulation_phase));
    }
    assert_eq!(f64_col(&raw, "VISPHI"), want);
    assert_eq!(f64_col(&raw, "MOD_PHASE"), modp);
    let cyc = read_table_version(&path, "OI_VIS2", 120).unwrap();
    assert_eq!(cyc.nrows(), 2 * N_BASE);
    let want: Vec<f64> = p.vis.cycles.iter().flat_map(|c| c.vis2.clone()).collect();
    assert_eq!(f64_col(&cyc, "VIS2DATA"), want);
    assert_eq!(
        f64_col(&cyc, "SCI_FRAME"),
        [0.0; 6].into_iter().chain([4.0; 6]).collect::<Vec<_>>()
    );
    let t3 = read_table_version(&path, "OI_T3", 20).unwrap();
    assert_eq!(f64_col(&t3, "T3PHI"), deg(&e.t3_phi));
    let flux = read_table_version(&path, "OI_FLUX", 20).unwrap();
    assert_eq!(flux.keyword("OI_REVN"), Some(&KeyValue::Int(1)));
    assert_eq!(f64_col(&flux, "FLUXDATA"), e.flux);
    // FLAG: nothing flagged here (every value finite).
    match &read_table_version(&path, "OI_VIS", 20)
        .unwrap()
        .column("FLAG")
        .unwrap()
        .data
    {
        ColumnData::I32 { values, repeat } => {
            assert_eq!(*repeat, NWAVE);
            assert!(values.iter().all(|&v| v == 0));
        }
        d => panic!("FLAG read as {d:?}"),
    }
    let h = read_primary_header(&path).unwrap();
    assert_eq!(h.string("CONTENT"), Some("OIFITS2"));
    assert_eq!(h.string("DATE-OBS"), Some("2023-02-25T06:00:00.000"));
    assert_eq!(h.string("OBJECT"), Some("HD 12345"));
    // Positions are not in the header: those of ESO's station table for U1..U4, and a note in
    // the file; without RA/DEC the baselines are still unknown (another note).
    assert!(p.notes.iter().any(|n| n.contains("VLTI station table")));
    assert!(h.keywords.iter().any(|k| k.name == "HISTORY"
        && matches!(&k.value, KeyValue::Str(s) if s.contains("target coordinates unknown"))));
    assert!(!p.baselines_known);
    let arr = gravity_ft::io::fits::read_table(&path, "OI_ARRAY").unwrap();
    let names: Vec<&str> = arr
        .column("STA_NAME")
        .unwrap()
        .strings()
        .unwrap()
        .iter()
        .map(|s| s.trim())
        .collect();
    assert_eq!(names, vec!["U1", "U2", "U3", "U4"]);
    let table: Vec<f64> = names
        .iter()
        .flat_map(|n| gravity_ft::astro::vlti_station_wsu(n).unwrap())
        .collect();
    assert_eq!(f64_col(&arr, "STAXYZ"), table);
    assert_eq!(f64_col(&arr, "DIAMETER"), vec![8.0; 4]);
}

/// A station neither in the header's `ESO ISS CONF T{n}X/Y/Z` nor in ESO's station table: no
/// position is invented (STAXYZ = 0, a note, baselines unknown), even with RA/DEC known.
#[test]
fn unknown_station_positions_stay_zero() {
    let mut h = header();
    h.set("ESO ISS CONF STATION4", KeyValue::Str("X9".into()), "");
    h.set("RA", KeyValue::Float(83.8221), "");
    h.set("DEC", KeyValue::Float(-5.3911), "");
    let wl: Vec<f64> = (0..NWAVE).map(|i| 2.0e-6 + 0.09e-6 * i as f64).collect();
    let p = OifitsProduct::from_header(&h, &wl, &wl, Polarization::Combined, result(1), "e");
    assert!(!p.baselines_known);
    assert!(
        p.notes.iter().any(|n| n.contains("positions unknown")),
        "{:?}",
        p.notes
    );
    let dir = tmpdir("unknown-station");
    let path = dir.join("vis.fits");
    write_oifits(&path, &p, false).unwrap();
    let hh = read_primary_header(&path).unwrap();
    assert!(hh.keywords.iter().any(|k| k.name == "HISTORY"
        && matches!(&k.value, KeyValue::Str(s) if s.contains("positions unknown"))));
    // The known stations keep their coordinates; the unknown one is 0, never invented.
    let arr = gravity_ft::io::fits::read_table(&path, "OI_ARRAY").unwrap();
    let xyz = f64_col(&arr, "STAXYZ");
    assert_eq!(&xyz[9..], &[0.0; 3]);
    assert_eq!(
        &xyz[..3],
        &gravity_ft::astro::vlti_station_wsu("U1").unwrap()
    );
    let vis = read_table_version(&path, "OI_VIS", 20).unwrap();
    assert!(f64_col(&vis, "UCOORD").iter().all(|&u| u == 0.0));
}

#[test]
fn refuses_to_overwrite_without_force() {
    let dir = tmpdir("force");
    let path = dir.join("vis.fits");
    let p = product(Polarization::Combined);
    write_oifits(&path, &p, false).unwrap();
    let before = std::fs::read(&path).unwrap();
    let err = write_oifits(&path, &p, false).unwrap_err().to_string();
    assert!(err.contains("vis.fits"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
    write_oifits(&path, &p, true).unwrap();
}

#[test]
fn bad_products_are_refused() {
    let dir = tmpdir("bad");
    let path = dir.join("vis.fits");
    let mut p = product(Polarization::Combined);
    p.wavelengths_m.pop();
    let err = write_oifits(&path, &p, false).unwrap_err().to_string();
    assert!(err.contains("OI_WAVELENGTH"), "{err}");
    // Split mode with one-polarization visibilities.
    let mut p = product(Polarization::Combined);
    p.polarization = Polarization::Split;
    assert!(write_oifits(&path, &p, false).is_err());
    assert!(!path.exists());
}

#[test]
fn split_polarization_uses_extver_21_22() {
    let dir = tmpdir("split");
    let path = dir.join("vis.fits");
    let p = product(Polarization::Split);
    write_oifits(&path, &p, false).unwrap();
    let e = p.vis.exposure.as_ref().unwrap();
    for (pol, ver, ins) in [(0, 21, "GRAVITY_FT_P1"), (1, 22, "GRAVITY_FT_P2")] {
        let w = read_table_version(&path, "OI_WAVELENGTH", ver).unwrap();
        assert_eq!(w.keyword("INSNAME"), Some(&KeyValue::Str(ins.into())));
        let v = read_table_version(&path, "OI_VIS", ver).unwrap();
        assert_eq!(v.keyword("INSNAME"), Some(&KeyValue::Str(ins.into())));
        assert_eq!(f64_col(&v, "VISAMP"), rows(&e.vis_amp, N_BASE, 2, pol));
        let raw = read_table_version(&path, "OI_VIS2", 200 + ver).unwrap();
        let frame_ins = format!("{ins}_FRAME");
        assert_eq!(
            raw.keyword("INSNAME"),
            Some(&KeyValue::Str(frame_ins.clone()))
        );
        let w = read_table_version(&path, "OI_WAVELENGTH", 200 + ver).unwrap();
        assert_eq!(w.keyword("INSNAME"), Some(&KeyValue::Str(frame_ins)));
        assert_eq!(raw.nrows(), 8 * N_BASE);
    }
}

/// The expectations handed to the Python checker.
fn expect(p: &OifitsProduct) -> Value {
    let npol = p.polarization.count();
    let e = p.vis.exposure.as_ref().unwrap();
    let (ins, off): (Vec<&str>, Vec<i64>) = match p.polarization {
        Polarization::Combined => (vec!["GRAVITY_FT"], vec![0]),
        Polarization::Split => (vec!["GRAVITY_FT_P1", "GRAVITY_FT_P2"], vec![1, 2]),
    };
    let mut tables = Vec::new();
    for (pol, &o) in off.iter().enumerate() {
        let r = |v: &[f64], n: usize| rows(v, n, npol, pol);
        let gam: Vec<f64> = {
            let re: Vec<f64> = e.gamma.iter().map(|g| g.re).collect();
            let im: Vec<f64> = e.gamma.iter().map(|g| g.im).collect();
            let (re, im) = (r(&re, N_BASE), r(&im, N_BASE));
            re.iter().zip(&im).flat_map(|(a, b)| [*a, *b]).collect()
        };
        tables.push(
            json!({"extname": "OI_VIS", "extver": 20 + o, "nrows": N_BASE,
            "keywords": {"INSNAME": ins[pol], "OI_REVN": 2, "VISKIND": "DEBIASED_EXPOSURE"},
            "columns": {"VISAMP": r(&e.vis_amp, N_BASE), "VISAMPERR": r(&e.vis_amp_err, N_BASE),
                "VISPHI": deg(&r(&e.vis_phi, N_BASE)), "VISPHIERR": deg(&r(&e.vis_phi_err, N_BASE)),
                "VISDATA": gam}}),
        );
        tables.push(
            json!({"extname": "OI_VIS2", "extver": 20 + o, "nrows": N_BASE,
            "columns": {"VIS2DATA": r(&e.vis2, N_BASE), "VIS2ERR": r(&e.vis2_err, N_BASE)}}),
        );
        tables.push(json!({"extname": "OI_T3", "extver": 20 + o, "nrows": 4,
            "columns": {"T3PHI": deg(&r(&e.t3_phi, 4)), "T3AMP": r(&e.t3_amp, 4),
                "STA_INDEX": [100, 101, 102, 100, 101, 103, 100, 102, 103, 101, 102, 103]}}));
        tables.push(
            json!({"extname": "OI_FLUX", "extver": 20 + o, "nrows": N_TEL,
            "keywords": {"CALSTAT": "U", "OI_REVN": 1},
            "columns": {"FLUXDATA": r(&e.flux, N_TEL), "FLUXERR": r(&e.flux_err, N_TEL),
                "STA_INDEX": [100, 101, 102, 103]}}),
        );
        let raw_phi: Vec<f64> = p
            .vis
            .frames
            .iter()
            .flat_map(|f| deg(&r(&f.vis_phi, N_BASE)))
            .collect();
        let raw_mjd: Vec<f64> = p
            .vis
            .frames
            .iter()
            .flat_map(|f| [MJD + f.time_s / 86400.0; N_BASE])
            .collect();
        tables.push(
            json!({"extname": "OI_VIS", "extver": 220 + o, "nrows": 8 * N_BASE,
            "keywords": {"VISKIND": "RAW_FRAME", "INSNAME": format!("{}_FRAME", ins[pol])},
            "columns": {"VISPHI": raw_phi, "MJD": raw_mjd}}),
        );
        let cyc_t3: Vec<f64> = p
            .vis
            .cycles
            .iter()
            .flat_map(|c| deg(&r(&c.t3_phi, 4)))
            .collect();
        tables.push(
            json!({"extname": "OI_T3", "extver": 120 + o, "nrows": 2 * 4,
            "keywords": {"VISKIND": "DEBIASED_CYCLE", "INSNAME": format!("{}_CYCLE", ins[pol])},
            "columns": {"T3PHI": cyc_t3}}),
        );
        for (k, base) in [("_CYCLE", 120), ("_FRAME", 220)] {
            tables.push(
                json!({"extname": "OI_WAVELENGTH", "extver": base + o, "nrows": NWAVE,
                "keywords": {"INSNAME": format!("{}{k}", ins[pol])},
                "columns": {"EFF_WAVE": p.wavelengths_m, "EFF_BAND": p.bandwidths_m}}),
            );
        }
        tables.push(
            json!({"extname": "OI_WAVELENGTH", "extver": 20 + o, "nrows": NWAVE,
            "keywords": {"INSNAME": ins[pol]},
            "columns": {"EFF_WAVE": p.wavelengths_m, "EFF_BAND": p.bandwidths_m}}),
        );
    }
    // Exposure, cycle and frame results each have their INSNAME and OI_WAVELENGTH.
    let all: Vec<String> = ins
        .iter()
        .flat_map(|n| ["", "_CYCLE", "_FRAME"].map(|k| format!("{n}{k}")))
        .collect();
    json!({"nwave": NWAVE, "flux_unit": p.flux_unit, "insnames": all,
        "primary": {"CONTENT": "OIFITS2", "OBJECT": "HD 12345", "DATE-OBS": "2023-02-25T06:00:00.000",
            "INSTRUME": "GRAVITY", "MJD-OBS": MJD},
        "tables": tables})
}

#[test]
fn astropy_reads_every_required_table_and_column() {
    let Some(py) = crate::python_fits::python() else {
        return;
    };
    let dir = tmpdir("astropy");
    for pol in [Polarization::Combined, Polarization::Split] {
        let path = dir.join(format!("{pol:?}.fits"));
        let p = product(pol);
        write_oifits(&path, &p, false).unwrap();
        let exp = dir.join(format!("{pol:?}.json"));
        std::fs::write(&exp, serde_json::to_string(&expect(&p)).unwrap()).unwrap();
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/check_oifits.py");
        let out = std::process::Command::new(&py)
            .arg(script)
            .arg(&path)
            .arg(&exp)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() && text.contains("OK"),
            "{pol:?}: {text}"
        );
        eprintln!("{pol:?}: {}", text.trim());
    }
}

/// fitsverify (HEASARC) finds no error and no warning; skipped with a note when absent.
#[test]
fn written_file_passes_fitsverify() {
    if std::process::Command::new("fitsverify")
        .arg("-h")
        .output()
        .is_err()
    {
        eprintln!("NOTE: fitsverify not installed (apt-get install -y fitsverify): check skipped");
        return;
    }
    let dir = tmpdir("verify");
    for pol in [Polarization::Combined, Polarization::Split] {
        let path = dir.join(format!("{pol:?}.fits"));
        write_oifits(&path, &product(pol), false).unwrap();
        let out = std::process::Command::new("fitsverify")
            .arg(&path)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(text.contains("0 warning(s) and 0 error(s)"), "{text}");
    }
}

/// The header of a recording with the stations of the ESO products (A1, H0, G1, J5, with
/// `ESO ISS CONF T{n}X/Y/Z` from the VLTI station table when asked), a target and the site.
fn sky_header(with_xyz: bool) -> Header {
    let mut h = header();
    h.set("RA", KeyValue::Float(83.8221), "");
    h.set("DEC", KeyValue::Float(-5.3911), "");
    h.set("ESO ISS GEOLAT", KeyValue::Float(-24.62743941), "");
    h.set("ESO ISS GEOLON", KeyValue::Float(-70.40498688), "");
    h.set("ESO ISS GEOELEV", KeyValue::Float(2681.0), "");
    for (n, s) in ["A1", "H0", "G1", "J5"].iter().enumerate() {
        h.set(
            &format!("ESO ISS CONF STATION{}", n + 1),
            KeyValue::Str(s.to_string()),
            "",
        );
        h.set(
            &format!("ESO ISS CONF T{}NAME", n + 1),
            KeyValue::Str(format!("AT{}", n + 1)),
            "",
        );
        if with_xyz {
            let p = gravity_ft::astro::vlti_station_wsu(s).unwrap();
            for (a, v) in ["X", "Y", "Z"].iter().zip(p) {
                h.set(
                    &format!("ESO ISS CONF T{}{a}", n + 1),
                    KeyValue::Float(v),
                    "",
                );
            }
        }
    }
    h
}

fn sky_product(with_xyz: bool) -> OifitsProduct {
    let wl: Vec<f64> = (0..NWAVE).map(|i| 2.0e-6 + 0.09e-6 * i as f64).collect();
    let bw = vec![0.09e-6; NWAVE];
    let vis = result(1);
    OifitsProduct::from_header(
        &sky_header(with_xyz),
        &wl,
        &bw,
        Polarization::Combined,
        vis,
        "adu",
    )
}

#[test]
fn projected_baselines_are_written_and_unknown_ones_stay_zero() {
    let dir = tmpdir("uv");
    // Stations by keyword and by name (the VLTI station table) give the same baselines.
    for with_xyz in [true, false] {
        let path = dir.join(format!("uv-{with_xyz}.fits"));
        let p = sky_product(with_xyz);
        assert!(p.baselines_known);
        write_oifits(&path, &p, false).unwrap();
        let arr = gravity_ft::io::fits::read_table(&path, "OI_ARRAY").unwrap();
        let xyz = f64_col(&arr, "STAXYZ");
        assert_eq!(
            &xyz[..3],
            &gravity_ft::astro::vlti_station_wsu("A1").unwrap()
        );
        let g = p.geometry().unwrap();
        for ver in [20, 120, 220] {
            let vis = read_table_version(&path, "OI_VIS", ver).unwrap();
            let (u, v, mjd) = (
                f64_col(&vis, "UCOORD"),
                f64_col(&vis, "VCOORD"),
                f64_col(&vis, "MJD"),
            );
            for r in 0..vis.nrows() {
                let (i, j) = BASELINES[r % N_BASE];
                let w = g.uvw(mjd[r], i, j);
                assert!((u[r] - w[0]).abs() < 1e-9 && (v[r] - w[1]).abs() < 1e-9);
                // A projection never lengthens the ground baseline.
                let (a, b) = (g.staxyz_wsu[i], g.staxyz_wsu[j]);
                let len = (0..3).map(|k| (b[k] - a[k]).powi(2)).sum::<f64>().sqrt();
                assert!(u[r].hypot(v[r]) <= len + 1e-9 && u[r].hypot(v[r]) > 0.0);
            }
            // Triangle ijk: (u1, v1) = baseline ij, (u2, v2) = baseline jk.
            let t3 = read_table_version(&path, "OI_T3", ver).unwrap();
            let (u1, u2, mjd) = (
                f64_col(&t3, "U1COORD"),
                f64_col(&t3, "U2COORD"),
                f64_col(&t3, "MJD"),
            );
            for r in 0..t3.nrows() {
                let (i, j, k) = gravity_ft::geometry::TRIANGLES[r % 4];
                assert!((u1[r] - g.uvw(mjd[r], i, j)[0]).abs() < 1e-9);
                assert!((u2[r] - g.uvw(mjd[r], j, k)[0]).abs() < 1e-9);
            }
        }
    }
    // An unknown station (neither coordinates nor in ESO's table) or no RA/DEC: zeros and a
    // note.
    let mut h = sky_header(false);
    h.set("ESO ISS CONF STATION2", KeyValue::Str("X9".into()), "");
    let wl = vec![2.2e-6; NWAVE];
    for hdr in [h, header()] {
        let p =
            OifitsProduct::from_header(&hdr, &wl, &wl, Polarization::Combined, result(1), "adu");
        assert!(!p.baselines_known);
        let path = dir.join("unknown.fits");
        write_oifits(&path, &p, true).unwrap();
        let vis = read_table_version(&path, "OI_VIS", 20).unwrap();
        assert!(f64_col(&vis, "UCOORD").iter().all(|&x| x == 0.0));
        let hist = read_primary_header(&path).unwrap();
        assert!(
            hist.keywords
                .iter()
                .any(|k| matches!(&k.value, KeyValue::Str(s) if s.contains("projected baselines unknown"))),
            "no note"
        );
    }
}

#[test]
fn coherent_fluxes_in_electrons_when_the_gain_is_known() {
    let dir = tmpdir("electrons");
    let p = sky_product(true);
    let adu = p.vis.exposure.as_ref().unwrap().flux.clone();
    let e = p.clone().to_electrons(2.5);
    assert_eq!(e.flux_unit, "e");
    let path = dir.join("e.fits");
    write_oifits(&path, &e, false).unwrap();
    let t = read_table_version(&path, "OI_FLUX", 20).unwrap();
    let got = f64_col(&t, "FLUXDATA");
    for (g, a) in got.iter().zip(&adu) {
        assert!((g - a / 2.5).abs() <= 1e-12 * a.abs());
    }
    let vis = read_table_version(&path, "OI_VIS", 20).unwrap();
    let unit = vis.columns.iter().find(|c| c.name == "VISDATA").unwrap();
    assert_eq!(unit.unit, "e");
    // Normalised amplitudes do not change.
    assert_eq!(
        f64_col(&vis, "VISAMP"),
        p.vis.exposure.as_ref().unwrap().vis_amp
    );
}

/// The projected baselines against astropy's (tests/python/check_uv.py): apparent sidereal
/// time and apparent place (TETE) with dUT1 = 0 and no polar motion, within 1 cm.
#[test]
fn projected_baselines_agree_with_astropy() {
    let Some(py) = crate::python_fits::python() else {
        return;
    };
    let dir = tmpdir("uv-astropy");
    for (ra, dec, mjd) in [
        (83.8221, -5.3911, 60000.25),
        (266.4168, -29.0078, 61388.1),
        (10.0, -70.0, 57396.45),
    ] {
        let mut h = sky_header(true);
        h.set("RA", KeyValue::Float(ra), "");
        h.set("DEC", KeyValue::Float(dec), "");
        h.set("MJD-OBS", KeyValue::Float(mjd), "");
        let wl: Vec<f64> = (0..NWAVE).map(|i| 2.0e-6 + 0.09e-6 * i as f64).collect();
        let p = OifitsProduct::from_header(&h, &wl, &wl, Polarization::Combined, result(1), "adu");
        let path = dir.join(format!("uv-{mjd}.fits"));
        write_oifits(&path, &p, true).unwrap();
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/check_uv.py");
        let out = std::process::Command::new(&py)
            .arg(script)
            .arg(&path)
            .args(["-24.62743941", "-70.40498688", "2681.0"])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && text.contains("OK"), "{text}");
        eprintln!("{}", text.trim());
    }
}

/// Items given in parts of `.1`, as a scratch file gives them; `.2`: fail after that many parts
/// over all calls (`.3` counts them).
struct Parts<T>(Vec<T>, usize, Option<usize>, usize);

impl<T: Clone> PartSource<T> for Parts<T> {
    fn for_each_part(
        &mut self,
        each: &mut dyn FnMut(&mut [T]) -> Result<(), IoError>,
    ) -> Result<(), IoError> {
        for part in self.0.chunks(self.1) {
            self.3 += 1;
            if self.2 == Some(self.3) {
                return Err(IoError::File {
                    file: "scratch".into(),
                    message: "cut short".into(),
                });
            }
            each(&mut part.to_vec())?;
        }
        Ok(())
    }
}

/// A file's bytes with the value of its `DATE` card (the time it was written) blanked.
fn undated(path: &std::path::Path) -> Vec<u8> {
    let mut b = std::fs::read(path).unwrap();
    let at = b
        .windows(11)
        .position(|w| w == b"DATE    = '")
        .expect("a DATE card");
    b[at + 11..at + 30].fill(b' ');
    b
}

/// The raw frames and cycles given apart (a replay's scratch files, read a part at a time and
/// converted to electrons as they come) make the same file, byte for byte, as those held in
/// the product: parts of any size, across the writer's own parts of 64, in both polarization
/// modes. An error of a source is passed on and no file appears.
#[test]
fn frames_and_cycles_given_apart_make_the_same_file() {
    let dir = tmpdir("apart");
    let wl: Vec<f64> = (0..NWAVE).map(|i| 2.0e-6 + 0.09e-6 * i as f64).collect();
    let bw = vec![0.09e-6; NWAVE];
    let gain = 2.5;
    for pol in [Polarization::Combined, Polarization::Split] {
        // 300 frames make 75 cycles: both cross the parts of 64.
        let all = result_of(pol.count(), 300);
        assert_eq!((all.frames.len(), all.cycles.len()), (300, 75));
        let product = |vis: VisResult| {
            OifitsProduct::from_header(&header(), &wl, &bw, pol, vis, "adu").to_electrons(gain)
        };
        let whole = dir.join(format!("whole-{pol:?}.fits"));
        write_oifits(&whole, &product(all.clone()), false).unwrap();
        for (held, part) in [(100, 7), (0, 64), (299, 1), (300, 5)] {
            let mut rest = all.clone();
            let frames: Vec<FrameVis> = rest.frames.drain(..300 - held).collect();
            let cycles: Vec<DebiasedVis> = rest.cycles.drain(..75 - held / 4).collect();
            let path = dir.join(format!("apart-{pol:?}-{held}.fits"));
            let apart = Apart {
                frames: &mut Parts(frames, part, None, 0),
                cycles: &mut Parts(cycles, part, None, 0),
            };
            write_oifits_with(&path, &product(rest), apart, false).unwrap();
            assert!(
                undated(&path) == undated(&whole),
                "{pol:?}: {held} frames held, parts of {part}"
            );
        }
        for failing in ["frames", "cycles"] {
            let mut rest = all.clone();
            let frames: Vec<FrameVis> = rest.frames.drain(..100).collect();
            let cycles: Vec<DebiasedVis> = rest.cycles.drain(..25).collect();
            // In the second pass over each: the first table made of them.
            let fail = |what: &str, at: usize| (failing == what).then_some(at);
            let path = dir.join(format!("failed-{pol:?}-{failing}.fits"));
            let apart = Apart {
                frames: &mut Parts(frames, 10, fail("frames", 15), 0),
                cycles: &mut Parts(cycles, 5, fail("cycles", 8), 0),
            };
            let err = write_oifits_with(&path, &product(rest), apart, false)
                .unwrap_err()
                .to_string();
            assert_eq!(err, "scratch: cut short");
            assert!(!path.exists());
        }
        // Frames that change between passes (a scratch file cut by someone else) are refused.
        let mut rest = all.clone();
        let frames: Vec<FrameVis> = rest.frames.drain(..100).collect();
        let path = dir.join(format!("changed-{pol:?}.fits"));
        let apart = Apart {
            frames: &mut Shrinking(frames, 0),
            cycles: &mut NoParts,
        };
        let err = write_oifits_with(&path, &product(rest), apart, false)
            .unwrap_err()
            .to_string();
        assert!(
            err.ends_with("RAW_FRAME: 299 rows given where 300 were counted"),
            "{err}"
        );
        assert!(!path.exists());
    }
}

/// Frames of which every pass after the first gives one less.
struct Shrinking(Vec<FrameVis>, usize);

impl PartSource<FrameVis> for Shrinking {
    fn for_each_part(
        &mut self,
        each: &mut dyn FnMut(&mut [FrameVis]) -> Result<(), IoError>,
    ) -> Result<(), IoError> {
        self.1 += 1;
        let n = self.0.len() - usize::from(self.1 > 1);
        each(&mut self.0[..n].to_vec())
    }
}
