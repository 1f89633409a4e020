//! `calib`: the V2PM/P2VM calibration on simulated calibration sets against the simulator's
//! truth, the product's round trip, the ESO pipeline's P2VM, and bad calibration sets.
//!
//! Tolerances from the noise: the lamp gives 20 000 photons per DIT per beam (≈ 3300 per channel,
//! ≈ 280 e⁻ per output), F² = 1.5, σ_sky = 4 ADU = 0.57 e⁻. A 4 s flat (3636 DIT) measures an
//! output's mean to √(1.5·280)/√3636 ≈ 0.34 e⁻, 0.12 %: transmissions within 1 % is > 8σ. A
//! 4 s scan has an amplitude A ≈ 2·(1/12)·0.93·3300 ≈ 510 e⁻ against ≈ 29 e⁻ of noise per DIT:
//! σ_φ ≈ 29/(510·√(3636/2)) ≈ 1.3e-3 rad = 0.08° (limit 1°), σ_A/A ≈ 0.13 % (limit 2 %).

use gravity_ft::calib::product::product_tables;
use gravity_ft::calib::{
    calibrate, classify, load_p2vm, write_p2vm, CalibError, CalibOptions, P2vmProduct, Role,
};
use gravity_ft::geometry::{pistons_to_opd, BASELINES, N_BASE, N_TEL};
use gravity_ft::instrument::{Instrument, Polarization, V2pm, N_OUT};
use gravity_ft::io::fits::{FitsWriter, PixelType};
use gravity_ft::io::{FrameBlock, IoError};
use gravity_ft::sim::scenario::{run, DetectorConfig, FrameSink, Scenario, SimConfig, Truth};
use nalgebra::SMatrix;
use num_complex::Complex64;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

struct Sink<'a>(&'a mut FitsWriter);

impl FrameSink for Sink<'_> {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        self.0.write_frames(block)
    }
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gft-calib-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn config(duration_s: f64, nwave: usize, polarization: Polarization, nx: usize) -> SimConfig {
    SimConfig {
        duration_s,
        photons_per_dit: 20000.0,
        detector: DetectorConfig {
            nwave,
            polarization,
            nx,
            ..DetectorConfig::default()
        },
        ..SimConfig::default()
    }
}

/// What to change when writing one file (bad-input tests).
#[derive(Default, Clone, Copy)]
struct Tamper {
    /// Frames of this scenario instead (same times), header and OPDC of the named one.
    frames_from: Option<Scenario>,
    /// Scale the wavelengths of the layout.
    wave_scale: Option<f64>,
    /// Do not write the OPDC table.
    no_opdc: bool,
}

fn sim_file(
    dir: &Path,
    name: &str,
    scenario: Scenario,
    cfg: &SimConfig,
    seed: u64,
    tamper: Tamper,
) -> (PathBuf, Truth) {
    let path = dir.join(format!("{name}.fits"));
    let iseed = 11;
    let inst = gravity_ft::sim::scenario::simulated_instrument(cfg, iseed);
    let mut layout = gravity_ft::sim::scenario::exposure_layout(&inst);
    if let Some(s) = tamper.wave_scale {
        for w in layout.wavelengths_m.iter_mut() {
            *w *= s;
        }
    }
    let header = gravity_ft::sim::scenario::exposure_header(
        scenario,
        cfg,
        0,
        gravity_ft::io::UtcTime::DEFAULT_START,
    );
    let mut w = FitsWriter::create(&path, &header, &layout, PixelType::F32, false).unwrap();
    let (opdc, truth) = if let Some(other) = tamper.frames_from {
        let (_h, _l, _o, _t) =
            run(other, cfg, seed, iseed, &mut Sink(&mut w), &mut |_, _| {}).unwrap();
        let mut none: Vec<FrameBlock> = vec![];
        let (_h, _l, o, t) = run(scenario, cfg, seed, iseed, &mut none, &mut |_, _| {}).unwrap();
        (o, t)
    } else {
        let (_h, _l, o, t) = run(
            scenario,
            cfg,
            seed,
            iseed,
            &mut Sink(&mut w),
            &mut |_, _| {},
        )
        .unwrap();
        (o, t)
    };
    w.finish(if tamper.no_opdc { None } else { Some(&opdc) }, &[])
        .unwrap();
    (path, truth)
}

/// The whole set (DARK, FLAT 1..4, six pairs), in a scrambled order.
fn write_set(dir: &Path, cfg: &SimConfig) -> (Vec<PathBuf>, Truth) {
    write_set_with(dir, cfg, Tamper::default())
}

/// [`write_set`] with the six pairs written under `pairs` (e.g. without their OPDC).
fn write_set_with(dir: &Path, cfg: &SimConfig, pairs: Tamper) -> (Vec<PathBuf>, Truth) {
    let mut paths = vec![];
    let mut truth = None;
    for (n, &(i, j)) in BASELINES.iter().enumerate().rev() {
        let (p, t) = sim_file(
            dir,
            &format!("p2vm{}{}", i + 1, j + 1),
            Scenario::P2vm(i + 1, j + 1),
            cfg,
            100 + n as u64,
            pairs,
        );
        paths.push(p);
        truth = Some(t);
    }
    for b in 1..=N_TEL {
        let (p, _) = sim_file(
            dir,
            &format!("flat{b}"),
            Scenario::Flat(b),
            cfg,
            200 + b as u64,
            Tamper::default(),
        );
        paths.insert(b, p);
    }
    let (p, _) = sim_file(dir, "dark", Scenario::Dark, cfg, 300, Tamper::default());
    paths.insert(3, p);
    (paths, truth.unwrap())
}

fn wrap(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// Truth per channel: transmissions normalised like ours, contrast, phases relative to A.
struct TrueRow {
    t: [f64; N_TEL],
    c: f64,
    phi: f64,
}

fn truth_rows(inst: &Instrument, m: &V2pm, absolute: bool) -> Vec<TrueRow> {
    let mut sum = [0.0; N_TEL];
    for r in 0..N_OUT {
        for t in 0..N_TEL {
            sum[t] += m[(r, t)];
        }
    }
    let mut phase_a = [0.0; N_BASE];
    for (r, reg) in inst.regions.iter().enumerate() {
        let b = reg.baseline;
        if reg.output == 0 && !absolute {
            phase_a[b] = m[(r, 10 + b)].atan2(m[(r, 4 + b)]);
        }
    }
    inst.regions
        .iter()
        .enumerate()
        .map(|(r, reg)| {
            let b = reg.baseline;
            let (i, j) = BASELINES[b];
            let t: [f64; N_TEL] = std::array::from_fn(|k| m[(r, k)] / sum[k]);
            let coh = m[(r, 4 + b)].hypot(m[(r, 10 + b)]);
            let c = coh / (2.0 * (m[(r, i)] * m[(r, j)]).sqrt());
            let phi = wrap(m[(r, 10 + b)].atan2(m[(r, 4 + b)]) - phase_a[b]);
            TrueRow { t, c, phi }
        })
        .collect()
}

fn check_against_truth(label: &str, cfg: &SimConfig, with_wave: bool) {
    check_against_truth_with(label, cfg, with_wave, false)
}

/// `no_commands`: the six P2VM scans are written without their OPDC table (the ellipse method).
fn check_against_truth_with(label: &str, cfg: &SimConfig, with_wave: bool, no_commands: bool) {
    let dir = tmpdir(label);
    let (mut paths, truth) = write_set_with(
        &dir,
        cfg,
        Tamper {
            no_opdc: no_commands,
            ..Tamper::default()
        },
    );
    if with_wave {
        let (w, _) = sim_file(&dir, "wave", Scenario::Wave, cfg, 400, Tamper::default());
        paths.insert(5, w);
    }
    let cal = calibrate(&paths, &CalibOptions::default()).unwrap();
    if no_commands {
        let n = cal
            .quality
            .notes
            .iter()
            .filter(|n| n.contains("ellipse method"))
            .count();
        assert_eq!(n, N_BASE, "{:?}", cal.quality.notes);
    }
    let inst = &cal.instrument;
    let ti = &truth.instrument;
    let nk = inst.v2pm.len();
    assert_eq!(nk, truth.v2pm.len());
    let (mut wt, mut wc, mut wp): (f64, f64, f64) = (0.0, 0.0, 0.0);
    for k in 0..nk {
        let rows = truth_rows(ti, &truth.v2pm[k], with_wave);
        let coef = &cal.product.coefficients[k];
        for (r, reg) in inst.regions.iter().enumerate() {
            let b = reg.baseline;
            let (i, j) = BASELINES[b];
            for t in [i, j] {
                let e = (coef[r].transmission[t] / rows[r].t[t] - 1.0).abs();
                wt = wt.max(e);
            }
            let c = coef[r].coherence[b]
                / (2.0 * (coef[r].transmission[i] * coef[r].transmission[j]).sqrt());
            wc = wc.max((c / rows[r].c - 1.0).abs());
            wp = wp.max(wrap(coef[r].phase[b] - rows[r].phi).abs().to_degrees());
        }
    }
    eprintln!(
        "{label}: worst transmission {:.3} %, contrast {:.3} %, phase {:.3}°",
        100.0 * wt,
        100.0 * wc,
        wp
    );
    assert!(wt < 0.01, "transmission error {wt}");
    assert!(wc < 0.02, "contrast error {wc}");
    assert!(wp < 1.0, "phase error {wp}°");

    // P2VM · V2PM = I.
    let mut worst_id: f64 = 0.0;
    for k in 0..nk {
        let id = cal.p2vm[k] * inst.v2pm[k];
        worst_id = worst_id.max((id - SMatrix::<f64, 16, 16>::identity()).abs().max());
    }
    eprintln!(
        "{label}: |P2VM·V2PM − I| ≤ {worst_id:.2e}; condition numbers {:?}",
        cal.quality.condition_number
    );
    assert!(worst_id < 1e-9);
    eprintln!("{label}: quality {:?}", cal.quality);

    // Visibilities of new (noise-free) frames through the true instrument.
    let vis: [Complex64; N_BASE] =
        std::array::from_fn(|b| Complex64::from_polar(0.5 + 0.08 * b as f64, 0.4 * b as f64 - 1.0));
    let pistons = [0.0, 0.3, -0.7, 1.1];
    let opd = pistons_to_opd(&pistons);
    let flux = [1000.0, 1500.0, 800.0, 1200.0];
    let mut pix = vec![0.0f32; ti.npix()];
    gravity_ft::sim::synthesize(ti, 2.2, &opd, &flux, &vis, &mut pix);
    let nwave = inst.nwave();
    let (mut wa, mut wph): (f64, f64) = (0.0, 0.0);
    for k in 0..nk {
        let (j, p) = (k % nwave, k / nwave);
        let mut q = nalgebra::SVector::<f64, 24>::zeros();
        for r in 0..N_OUT {
            let first = inst.pixel_index(r, j, p);
            for s in 0..inst.nx {
                q[r] +=
                    (pix[first + s] as f64 - inst.background_mean[first + s]) / inst.gain_adu_per_e;
            }
        }
        let x = cal.p2vm[k] * q;
        let rows = truth_rows(ti, &truth.v2pm[k], with_wave);
        let m = &truth.v2pm[k];
        for (b, &(i, jj)) in BASELINES.iter().enumerate() {
            let g = Complex64::new(x[4 + b], x[10 + b]);
            let v = g / (x[i] * x[jj]).sqrt();
            // The reference: output A of the baseline, whose true phase our convention zeroes.
            let ra = ti
                .regions
                .iter()
                .position(|reg| reg.baseline == b && reg.output == 0)
                .unwrap();
            let phase_a = if with_wave {
                0.0
            } else {
                m[(ra, 10 + b)].atan2(m[(ra, 4 + b)])
            };
            let scale = 2.2e-6 / ti.wavelengths_m[j];
            let expect = vis[b] * Complex64::from_polar(1.0, opd[b] * scale - phase_a);
            wa = wa.max((v.norm() / expect.norm() - 1.0).abs());
            wph = wph.max(wrap(v.arg() - expect.arg()).abs().to_degrees());
            let _ = &rows;
        }
    }
    eprintln!(
        "{label}: visibilities: amplitude {:.3} %, phase {:.3}°",
        100.0 * wa,
        wph
    );
    assert!(wa < 0.02, "visibility amplitude error {wa}");
    assert!(wph < 1.0, "visibility phase error {wph}°");

    // The product round trip.
    let out = dir.join("p2vm.fits");
    write_p2vm(&out, &cal.product, &cal.header, false).unwrap();
    let back = load_p2vm(&out).unwrap();
    let h = gravity_ft::io::fits::read_primary_header(&out).unwrap();
    assert!(
        h.string("ESO DPR TYPE").is_none(),
        "the product is not a raw exposure"
    );
    assert_eq!(
        h.string("ESO PRO P2VM PHASE CONV").map(str::trim),
        Some("ESO")
    );
    let qc = h.float("ESO QC P2VM_COHERENCE_AVG_FT").unwrap();
    assert!((qc - cal.quality.coherence_avg).abs() < 1e-9);
    assert!(back.eso_convention);
    assert!(back.notes.is_empty(), "{:?}", back.notes);
    // The instrument read back is the calibration's: its V2PM per channel to float32 rounding.
    assert_same_v2pm(label, "written product", &back, inst);
    // A product of the earlier convention (PHASE with our sign, PHASE CONV = 'GRAVITY-FT')
    // still reads as the same instrument.
    let legacy = dir.join("p2vm-legacy.fits");
    write_legacy_p2vm(&legacy, &cal.product, &cal.header);
    let old = load_p2vm(&legacy).unwrap();
    assert!(!old.eso_convention);
    assert!(old.notes.is_empty(), "{:?}", old.notes);
    assert_same_v2pm(label, "legacy product", &old, inst);
    // An unknown convention is read as ESO's, with a note for the caller.
    let odd = dir.join("p2vm-odd.fits");
    let mut hodd = h.clone();
    hodd.set(
        "ESO PRO P2VM PHASE CONV",
        gravity_ft::io::KeyValue::Str("SOMETHING".into()),
        "",
    );
    gravity_ft::io::fits::write_tables(&odd, &hodd, &product_tables(&cal.product), false).unwrap();
    let unknown = load_p2vm(&odd).unwrap();
    assert!(unknown.eso_convention);
    assert!(
        unknown.notes.len() == 1 && unknown.notes[0].contains("'SOMETHING'"),
        "{:?}",
        unknown.notes
    );
    assert_same_v2pm(label, "product of an unknown convention", &unknown, inst);
    // Output B sits on the same side of A in our file as in the ESO pipeline's map.
    assert_b_side_as_eso(label, &out);
    assert_eq!(back.nx, inst.nx);
    assert_eq!(back.polarization, inst.polarization);
    let inst2 = back.instrument(None, None).unwrap();
    let mut worst_rt: f64 = 0.0;
    for (k, (p, _)) in back.p2vm().iter().enumerate() {
        let d = (p - cal.p2vm[k]).abs().max() / cal.p2vm[k].abs().max();
        worst_rt = worst_rt.max(d);
    }
    eprintln!("{label}: loaded P2VM differs by {worst_rt:.2e} (relative, float32 columns)");
    assert!(worst_rt < 1e-4);
    assert_eq!(inst2.background_mean.len(), inst.background_mean.len());
    for (a, b) in inst2.background_mean.iter().zip(&inst.background_mean) {
        assert!((a - b).abs() < 1e-9);
    }
    // Usable by the core.
    gravity_ft::rt::Core::new(gravity_ft::config::CoreConfig::default(), &inst2).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrate_recovers_true_v2pm_combined() {
    check_against_truth(
        "combined",
        &config(4.0, 6, Polarization::Combined, 1),
        false,
    );
}

#[test]
fn calibrate_recovers_true_v2pm_split_nx2() {
    check_against_truth("split", &config(4.0, 5, Polarization::Split, 2), false);
}

#[test]
fn eso_p2vm_loads_and_inverts() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/eso/gravi_p2vm_map.fits");
    let p = load_p2vm(&path).unwrap();
    assert!(p.eso_convention);
    assert_eq!(p.nwave(), 5);
    assert_eq!(p.polarization, Polarization::Combined);
    assert!(p.dark_mean.is_none());
    // Phases in radians, in [0, 2π): with our sign, B = A + π/2 on the non-reversed 34.
    let rows = &p.coefficients[0];
    let a = rows[0].phase[5];
    let b = rows[2].phase[5];
    assert_eq!(p.detector[2].regname, "34-B-C");
    let d = wrap(b - a);
    assert!((d - PI / 2.0).abs() < 0.2, "34: B − A = {d} rad");
    let qc = p.coherence_avg();
    eprintln!("ESO P2VM: coherence avg {qc:.5} (QC 0.93586)");
    assert!((qc - 0.93586456733078).abs() < 1e-3, "{qc}");
    let v = p.v2pm();
    for (k, (p2vm, q)) in p.p2vm().iter().enumerate() {
        let id = p2vm * v[k];
        let e = (id - SMatrix::<f64, 16, 16>::identity()).abs().max();
        eprintln!(
            "ESO channel {k}: condition {:.2}, |P2VM·V2PM − I| = {e:.2e}",
            q.condition_number
        );
        assert!(e < 1e-9);
    }
    let npix = 24 * 5;
    let inst = p
        .instrument(Some((&vec![0.0; npix], &vec![1.0; npix], 1)), None)
        .unwrap();
    gravity_ft::rt::Core::new(gravity_ft::config::CoreConfig::default(), &inst).unwrap();
}

/// The V2PM of `p` against the calibration's, per channel and polarization, to float32
/// rounding of the file's columns.
fn assert_same_v2pm(label: &str, what: &str, p: &P2vmProduct, inst: &Instrument) {
    let v = p.v2pm();
    assert_eq!(v.len(), inst.v2pm.len());
    for (k, (a, b)) in v.iter().zip(&inst.v2pm).enumerate() {
        let d = (a - b).abs().max() / b.abs().max();
        assert!(d < 1e-6, "{label}: {what}: V2PM {k} differs by {d:.2e}");
    }
    let back = p.instrument(None, None).unwrap();
    for (a, b) in back.v2pm.iter().zip(&inst.v2pm) {
        assert!((a - b).abs().max() < 1e-6 * b.abs().max());
    }
}

/// `product` written as the earlier versions wrote it: PHASE with this project's sign,
/// flagged `ESO PRO P2VM PHASE CONV = 'GRAVITY-FT'`.
fn write_legacy_p2vm(path: &Path, product: &P2vmProduct, header: &gravity_ft::io::Header) {
    let mut tables = product_tables(product);
    let t = tables.iter_mut().find(|t| t.extname == "P2VM_FT").unwrap();
    let c = t.columns.iter_mut().find(|c| c.name == "PHASE").unwrap();
    match &mut c.data {
        gravity_ft::io::fits::ColumnData::F32 { values, .. } => {
            for v in values.iter_mut() {
                *v = (-f64::from(*v)).rem_euclid(2.0 * PI) as f32;
            }
        }
        other => panic!("PHASE is {other:?}"),
    }
    let mut h = header.clone();
    h.set(
        "ESO PRO P2VM PHASE CONV",
        gravity_ft::io::KeyValue::Str("GRAVITY-FT".into()),
        "",
    );
    gravity_ft::io::fits::write_tables(path, &h, &tables, false).unwrap();
}

/// The stored PHASE of output B relative to A on each region's own baseline, by region
/// (`34-B`, ...) and channel: `(name, sign of wrap(B − A) per channel)`.
fn b_side(path: &Path) -> Vec<(String, Vec<f64>)> {
    let t = gravity_ft::io::fits::read_table(path, "P2VM_FT").unwrap();
    let names: Vec<String> = t.column("REGNAME").unwrap().strings().unwrap().to_vec();
    let nwave = t.dims("PHASE").unwrap()[0];
    let (ph, rep) = t.f64_values("PHASE").unwrap();
    let mut out = vec![];
    for (rb, n) in names.iter().enumerate() {
        let reg = gravity_ft::geometry::parse_regname(n.trim()).unwrap();
        if reg.output != 1 {
            continue;
        }
        // Output A of the same baseline and polarization (the same suffix).
        let stem = |x: &str| x.trim()[..3].to_string() + &x.trim()[4..];
        let ra = names
            .iter()
            .position(|m| m.trim().as_bytes()[3] == b'A' && stem(m) == stem(n))
            .unwrap();
        let b = reg.baseline;
        let signs = (0..nwave)
            .map(|j| {
                let k = b * nwave + j;
                wrap(ph[rb * rep + k] - ph[ra * rep + k]).signum()
            })
            .collect();
        out.push((n.trim()[..4].to_string(), signs));
    }
    out
}

/// Output B on the same side of A, region by region and channel by channel, in our product
/// and in the ESO pipeline's map (`testdata/eso/gravi_p2vm_map.fits`).
fn assert_b_side_as_eso(label: &str, ours: &Path) {
    let eso =
        b_side(&Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/eso/gravi_p2vm_map.fits"));
    let mine = b_side(ours);
    assert_eq!(eso.len(), 6);
    let mut compared = 0;
    for (name, signs) in &mine {
        let (_, e) = eso.iter().find(|(n, _)| n == name).unwrap();
        for (j, s) in signs.iter().enumerate() {
            assert_eq!(*s, e[0], "{label}: region {name} channel {j}: B − A sign");
            assert!(e.iter().all(|x| x == &e[0]), "ESO {name}: {e:?}");
            compared += 1;
        }
    }
    assert!(compared >= 6 * 5, "{compared}");
}

fn expect_err(paths: &[PathBuf], needle: &str, file: Option<&Path>) -> String {
    let e = calibrate(paths, &CalibOptions::default()).unwrap_err();
    let s = e.to_string();
    assert!(s.contains(needle), "error {s:?} does not say {needle:?}");
    if let Some(f) = file {
        assert!(
            s.contains(&f.display().to_string()),
            "error {s:?} does not name {}",
            f.display()
        );
    }
    if let CalibError::Set(_) = e {
        assert!(file.is_none());
    }
    s
}

#[test]
fn bad_calibration_sets_are_named() {
    let dir = tmpdir("bad");
    let cfg = config(0.3, 6, Polarization::Combined, 1);
    let (paths, _) = write_set(&dir, &cfg);
    // Roles.
    let h = gravity_ft::io::fits::read_primary_header(&paths[1]).unwrap();
    assert!(matches!(
        classify(&h).unwrap(),
        Role::Flat(_) | Role::Pair(..) | Role::Dark
    ));
    // Missing role.
    let flat3 = dir.join("flat3.fits");
    let without: Vec<PathBuf> = paths.iter().filter(|p| **p != flat3).cloned().collect();
    expect_err(&without, "missing FLAT beam 3", None);
    // Duplicated role.
    let (dup, _) = sim_file(
        &dir,
        "flat3bis",
        Scenario::Flat(3),
        &cfg,
        9,
        Tamper::default(),
    );
    let mut twice = paths.clone();
    twice.push(dup.clone());
    expect_err(&twice, "appears twice", Some(&dup));
    // Inconsistent wavelengths.
    let (wv, _) = sim_file(
        &dir,
        "flat2wave",
        Scenario::Flat(2),
        &cfg,
        9,
        Tamper {
            wave_scale: Some(1.01),
            ..Tamper::default()
        },
    );
    let swapped: Vec<PathBuf> = paths
        .iter()
        .map(|p| {
            if *p == dir.join("flat2.fits") {
                wv.clone()
            } else {
                p.clone()
            }
        })
        .collect();
    expect_err(&swapped, "inconsistent wavelengths", Some(&wv));
    // Singular pair: the P2VM 24 header and commands, but beam 4's shutter stayed closed.
    let (sing, _) = sim_file(
        &dir,
        "p2vm24closed",
        Scenario::P2vm(2, 4),
        &cfg,
        9,
        Tamper {
            frames_from: Some(Scenario::Flat(2)),
            ..Tamper::default()
        },
    );
    let swapped: Vec<PathBuf> = paths
        .iter()
        .map(|p| {
            if *p == dir.join("p2vm24.fits") {
                sing.clone()
            } else {
                p.clone()
            }
        })
        .collect();
    let s = expect_err(&swapped, "beam 4", Some(&sing));
    assert!(s.contains("shutter"), "{s}");
    // A flat whose shutter did not open (dark frames under a FLAT header).
    let (dead, _) = sim_file(
        &dir,
        "flat1closed",
        Scenario::Flat(1),
        &cfg,
        9,
        Tamper {
            frames_from: Some(Scenario::Dark),
            ..Tamper::default()
        },
    );
    let swapped: Vec<PathBuf> = paths
        .iter()
        .map(|p| {
            if *p == dir.join("flat1.fits") {
                dead.clone()
            } else {
                p.clone()
            }
        })
        .collect();
    expect_err(&swapped, "no flux", Some(&dead));
    // No recorded commands: the ellipse method would need a WAVE file.
    let (nocmd, _) = sim_file(
        &dir,
        "p2vm13nocmd",
        Scenario::P2vm(1, 3),
        &cfg,
        9,
        Tamper {
            no_opdc: true,
            ..Tamper::default()
        },
    );
    let swapped: Vec<PathBuf> = paths
        .iter()
        .map(|p| {
            if *p == dir.join("p2vm13.fits") {
                nocmd.clone()
            } else {
                p.clone()
            }
        })
        .collect();
    let s = expect_err(&swapped, "PIEZO_DL_OFFSET", Some(&nocmd));
    assert!(s.contains("WAVE"), "{s}");
    // An observation is not a calibration file.
    let (obs, _) = sim_file(&dir, "obs", Scenario::Piezotf, &cfg, 9, Tamper::default());
    let mut extra = paths.clone();
    extra.push(obs.clone());
    expect_err(&extra, "not part of a calibration set", Some(&obs));
    let _ = std::fs::remove_dir_all(&dir);
}

/// An ESO dark map is accepted as the DARK (DESIGN.md §10): role from `ESO PRO CATG`, mean and
/// σ taken as they are. The set is simulated with the ESO layout (5 channels, ESO region order).
#[test]
fn eso_dark_map_is_accepted_as_the_dark() {
    let dir = tmpdir("esodark");
    let cfg = config(0.3, 5, Polarization::Combined, 1);
    let (paths, _) = write_set(&dir, &cfg);
    let map = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/eso/gravi_dark_map.fits");
    let h = gravity_ft::io::fits::read_primary_header(&map).unwrap();
    assert_eq!(classify(&h).unwrap(), Role::Dark);
    let set: Vec<PathBuf> = paths
        .iter()
        .map(|p| {
            if *p == dir.join("dark.fits") {
                map.clone()
            } else {
                p.clone()
            }
        })
        .collect();
    let r = calibrate(&set, &CalibOptions::default());
    match r {
        Ok(cal) => {
            let (m, _, _) = gravity_ft::io::fits::read_dark_map(&map).unwrap();
            assert_eq!(cal.product.dark_mean.as_deref(), Some(&m[..]));
            assert!(cal.quality.notes.iter().any(|n| n.contains("dark map")));
        }
        Err(e) => panic!("{e}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// With a WAVE in the set the phases are absolute: the output phases and the visibility phases
/// match the truth without the output-A reference.
#[test]
fn calibrate_with_wave_phase_reference_is_absolute() {
    check_against_truth("wave", &config(4.0, 6, Polarization::Combined, 1), true);
}

/// Without recorded commands (no OPDC in the six P2VM scans) the OPD comes from the ellipse
/// method, its sign from the WAVE: the V2PM is recovered within the same limits. The ellipse
/// angle of one channel has the noise of the two differences C − A, D − B (≈ 41 e⁻ against a
/// radius ≈ 1000 e⁻ per DIT, 0.04 rad), averaged over the channels: ≈ 0.02 rad per DIT on Φ, a
/// regressor noise that biases the fitted amplitudes by σ²/2 ≈ 2e-4 and the phases not at all.
#[test]
fn calibrate_ellipse_method_without_commands() {
    check_against_truth_with(
        "ellipse",
        &config(4.0, 6, Polarization::Combined, 1),
        true,
        true,
    );
}

#[test]
fn calibrate_ellipse_method_split_nx2() {
    check_against_truth_with(
        "ellipse-split",
        &config(4.0, 5, Polarization::Split, 2),
        true,
        true,
    );
}
