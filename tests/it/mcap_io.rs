//! Night logs in MCAP (DESIGN.md §7): a night written and read back field by field, streaming
//! reads, bad files (truncated, corrupt, missing channel, wrong pixel count), atomic writing, and
//! a cross-check with the generic PyPI readers when `GRAVITY_FT_PYTHON` is set.

use gravity_ft::instrument::{Polarization, ESO_REGION_ORDER};
use gravity_ft::io::mcap::{
    proto, NightLog, NightLogWriter, EVENT_EXPOSURE_END, EVENT_EXPOSURE_START, EVENT_STATE,
    TOPIC_EVENTS, TOPIC_EXPOSURE, TOPIC_FRAMES, TOPIC_OPDC,
};
use gravity_ft::io::{
    DetectorRegion, DprType, FrameBlock, Header, IoError, KeyValue, Layout, Opdc, Recording,
};
use prost::Message;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A fresh, empty directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gravity-ft-mcap-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Deterministic pseudo-random numbers in [0, 1).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        // splitmix64
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn layout(polarization: Polarization, nx: usize, nwave: usize) -> Layout {
    let suffixes: &[&str] = match polarization {
        Polarization::Combined => &["C"],
        Polarization::Split => &["S", "P"],
    };
    let mut regions = vec![];
    for (r, name) in ESO_REGION_ORDER.iter().enumerate() {
        let b = name.as_bytes();
        for (p, s) in suffixes.iter().enumerate() {
            regions.push(DetectorRegion {
                region: regions.len() as i32 + 1,
                detector: 1,
                ports: [(b[0] - b'0') as i32, (b[1] - b'0') as i32],
                correlation: 1 + (r % 4) as i32,
                regname: format!("{name}-{s}"),
                center: [(r * nx) as f64 + 0.5, 3.25 + p as f64],
            });
        }
    }
    Layout {
        regions,
        wavelengths_m: (0..nwave)
            .map(|j| 1.982e-6 + j as f64 * 0.0883e-6)
            .collect(),
        bandwidths_m: (0..nwave).map(|j| 0.0912e-6 + j as f64 * 1.3e-9).collect(),
        nx,
        polarization,
    }
}

fn header(dpr: &str, pola: &str, i: i64) -> Header {
    let mut h = Header::default();
    h.set(
        "ESO DPR TYPE",
        KeyValue::Str(dpr.into()),
        "Observation type",
    );
    h.set("ESO DPR CATG", KeyValue::Str("CALIB".into()), "");
    h.set(
        "ESO FT POLA MODE",
        KeyValue::Str(pola.into()),
        "Polarization mode",
    );
    h.set("ESO DET3 SEQ1 DIT", KeyValue::Float(0.00085), "[s] FT DIT");
    h.set("ESO FT RATE", KeyValue::Float(0.0011), "[s] frame period");
    h.set("ESO INS DET3 GAIN", KeyValue::Float(7.0), "ADU/e-");
    h.set("ESO DET2 NDIT", KeyValue::Int(12 + i), "");
    h.set("ESO DET2 SEQ1 DIT", KeyValue::Float(0.3), "[s]");
    h.set(
        "ESO PCR ACQ START",
        KeyValue::Str(format!("2019-03-02T01:0{i}:03.4567")),
        "",
    );
    for t in 1..=4 {
        h.set(
            &format!("ESO INS SHUT1{t} ST"),
            KeyValue::Bool(t as i64 != i + 1),
            "shutter",
        );
        h.set(
            &format!("ESO ISS CONF STATION{t}"),
            KeyValue::Str(format!("U{t}")),
            "",
        );
    }
    h.set(
        "ESO FT KAL P1_RESP1",
        KeyValue::Float(-1.234_567_890_123e-300),
        "tiny",
    );
    h.set("ESO TPL NEXP", KeyValue::Int(-42), "negative");
    h.set(
        "ORIGIN",
        KeyValue::Str("ESO-PARANAL  ".into()),
        "trailing blanks kept",
    );
    h
}

/// One exposure as written: header, layout, start, frames, OPDC (all rows), in write pieces.
struct Exp {
    header: Header,
    layout: Layout,
    start_ns: u64,
    frames: FrameBlock,
    opdc: Option<Opdc>,
}

fn frames(rng: &mut Rng, n: usize, npix: usize, t0: i64, nan_every: usize) -> FrameBlock {
    let mut b = FrameBlock::default();
    let mut t = t0;
    for k in 0..n {
        // A gap of three frames at k = n/3.
        t += if k == n / 3 { 4 * 1100 } else { 1100 } + (rng.next() * 3.0) as i64 - 1;
        b.time_us.push(t);
        for p in 0..npix {
            let v = if nan_every > 0 && (k * npix + p) % nan_every == 7 {
                f32::NAN
            } else {
                ((rng.next() - 0.3) * 4000.0) as f32 + 0.125
            };
            b.pix.push(v);
        }
    }
    b
}

fn opdc_full(rng: &mut Rng, times: &[i64]) -> Opdc {
    let n = times.len();
    let mut v6 = || -> Vec<[f32; 6]> {
        (0..n)
            .map(|_| std::array::from_fn(|_| (rng.next() * 6.0 - 3.0) as f32))
            .collect()
    };
    let opd = v6();
    let kalman_opd = v6();
    let mut v4 = || -> Vec<[f32; 4]> {
        (0..n)
            .map(|_| std::array::from_fn(|_| (rng.next() * 2.0 - 1.0) as f32))
            .collect()
    };
    let piezo = v4();
    let vlti: Vec<[f32; 4]> = v4().iter().map(|r| r.map(|x| x * 1e-6)).collect();
    let kalman_piezo = v4();
    Opdc {
        time_us: times.to_vec(),
        state: Some((0..n).map(|k| (k * 3 / n) as i32).collect()),
        opd: Some(opd),
        piezo_dl_offset: Some(piezo),
        vlti_dl_offset: Some(vlti),
        kalman_opd: Some(kalman_opd),
        kalman_piezo: Some(kalman_piezo),
        steps: Some(
            (0..n)
                .map(|k| gravity_ft::io::recording::encode_steps(&[k as f64; 4]))
                .collect(),
        ),
        baseline_state: Some((0..n).map(|k| (k as i32 * 977) & 0x7FF).collect()),
        sim_u_piezo: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| k as f64 * 1e-3 + t as f64))
                .collect(),
        ),
        sim_dl: Some(
            (0..n)
                .map(|k| std::array::from_fn(|t| -(k as f64) * 1e-9 * t as f64))
                .collect(),
        ),
    }
}

fn rows(o: &Opdc, r: std::ops::Range<usize>) -> Opdc {
    fn sl<T: Clone>(c: &Option<Vec<T>>, r: &std::ops::Range<usize>) -> Option<Vec<T>> {
        c.as_ref().map(|c| c[r.clone()].to_vec())
    }
    Opdc {
        time_us: o.time_us[r.clone()].to_vec(),
        state: sl(&o.state, &r),
        opd: sl(&o.opd, &r),
        piezo_dl_offset: sl(&o.piezo_dl_offset, &r),
        vlti_dl_offset: sl(&o.vlti_dl_offset, &r),
        kalman_opd: sl(&o.kalman_opd, &r),
        kalman_piezo: sl(&o.kalman_piezo, &r),
        steps: sl(&o.steps, &r),
        baseline_state: sl(&o.baseline_state, &r),
        sim_u_piezo: sl(&o.sim_u_piezo, &r),
        sim_dl: sl(&o.sim_dl, &r),
    }
}

fn block(b: &FrameBlock, r: std::ops::Range<usize>, npix: usize) -> FrameBlock {
    FrameBlock {
        time_us: b.time_us[r.clone()].to_vec(),
        pix: b.pix[r.start * npix..r.end * npix].to_vec(),
    }
}

const NIGHT_START_NS: u64 = 1_551_488_523_456_700_000; // 2019-03-02T01:02:03.4567

/// The test night: a DARK (combined, nx 1, all OPDC columns, frames and OPDC interleaved in
/// pieces), a P2VM (split, nx 2, some OPDC columns missing), an OBJECT (combined, nx 2, several
/// chunks of frames, no OPDC, state events mid-way).
fn night() -> Vec<Exp> {
    let mut rng = Rng(2019);
    let l0 = layout(Polarization::Combined, 1, 6);
    let f0 = frames(&mut rng, 2500, l0.npix(), -3000, 997);
    let o0 = opdc_full(&mut rng, &f0.time_us);
    let l1 = layout(Polarization::Split, 2, 5);
    let f1 = frames(&mut rng, 150, l1.npix(), 0, 0);
    let mut o1 = opdc_full(&mut rng, &f1.time_us[..140]);
    o1.vlti_dl_offset = None;
    o1.kalman_opd = None;
    o1.kalman_piezo = None;
    o1.steps = None;
    o1.sim_u_piezo = None;
    o1.sim_dl = None;
    let l2 = layout(Polarization::Combined, 2, 6);
    let f2 = frames(&mut rng, 3000, l2.npix(), 500, 0);
    vec![
        Exp {
            header: header("DARK", "COMBINED", 0),
            layout: l0,
            start_ns: NIGHT_START_NS,
            frames: f0,
            opdc: Some(o0),
        },
        Exp {
            header: header("P2VM", "SPLIT", 1),
            layout: l1,
            start_ns: NIGHT_START_NS + 600_000_000_000,
            frames: f1,
            opdc: Some(o1),
        },
        Exp {
            header: header("OBJECT,SINGLE", "COMBINED", 2),
            layout: l2,
            start_ns: NIGHT_START_NS + 1_200_000_000_123,
            frames: f2,
            opdc: None,
        },
    ]
}

/// Events the test writes itself (time, kind, text) after the given frame of exposure 2.
fn state_events(e: &Exp) -> Vec<(usize, u64, &'static str, &'static str)> {
    let at = |k: usize| e.start_ns + e.frames.time_us[k] as u64 * 1000;
    vec![
        (999, at(999), EVENT_STATE, "SEARCHING"),
        (1500, at(1500), EVENT_STATE, "TRACKING"),
        (2999, at(2999), EVENT_STATE, "IDLE"),
    ]
}

fn write_night(path: &Path, exps: &[Exp]) {
    let mut w = NightLogWriter::create(path, false).unwrap();
    for (i, e) in exps.iter().enumerate() {
        assert_eq!(
            w.begin_exposure(&e.header, &e.layout, e.start_ns).unwrap(),
            i
        );
        let npix = e.layout.npix();
        let n = e.frames.len();
        match i {
            0 => {
                // Frames and OPDC interleaved, in pieces.
                let o = e.opdc.as_ref().unwrap();
                for s in (0..n).step_by(500) {
                    w.write_frames(&block(&e.frames, s..(s + 500).min(n), npix))
                        .unwrap();
                    w.write_opdc(&rows(o, s..(s + 500).min(n))).unwrap();
                }
            }
            1 => {
                w.write_opdc(e.opdc.as_ref().unwrap()).unwrap();
                w.write_frames(&e.frames).unwrap();
            }
            _ => {
                let ev = state_events(e);
                let mut s = 0;
                for (k, t, kind, text) in ev {
                    w.write_frames(&block(&e.frames, s..k + 1, npix)).unwrap();
                    w.event(t, kind, text).unwrap();
                    s = k + 1;
                }
                w.write_frames(&block(&e.frames, s..n, npix)).unwrap();
            }
        }
        w.end_exposure().unwrap();
        if i == 1 {
            w.event(
                e.start_ns + 300_000_000_000,
                "NOTE",
                "between exposures: clouds",
            )
            .unwrap();
        }
    }
    w.finish().unwrap();
}

fn same_pixels(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn night_round_trip() {
    let dir = scratch("roundtrip");
    let path = dir.join("night.mcap");
    let exps = night();
    write_night(&path, &exps);
    // Only the final file remains (the temporary file was renamed).
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("night.mcap")]);

    let log = NightLog::open(&path).unwrap();
    let infos = log.exposures();
    assert_eq!(infos.len(), 3);
    let types = [DprType::Dark, DprType::P2vm, DprType::Object];
    for (i, (info, e)) in infos.iter().zip(&exps).enumerate() {
        assert_eq!(info.index, i);
        assert_eq!(info.dpr_type, Some(types[i]));
        assert_eq!(info.start_ns, e.start_ns);
        assert_eq!(info.n_frames, e.frames.len());
        assert_eq!(info.n_opdc, e.opdc.as_ref().map_or(0, Opdc::len));
        // Every keyword (name, typed value, comment, order), region, wavelength.
        assert_eq!(info.header, e.header);
        assert_eq!(info.layout, e.layout);

        let mut rec = log.exposure(i).unwrap();
        assert_eq!(rec.header(), &e.header);
        assert_eq!(rec.layout(), &e.layout);
        assert_eq!(rec.n_frames(), e.frames.len());
        assert!(
            rec.source().ends_with(&format!("night.mcap#{i}")),
            "{}",
            rec.source()
        );
        let npix = e.layout.npix();
        let mut got = FrameBlock::default();
        let mut all = FrameBlock::default();
        let mut start = 0;
        loop {
            let n = rec.read_frames(start, 777, &mut got).unwrap();
            if n == 0 {
                break;
            }
            assert_eq!(got.len(), n);
            assert_eq!(got.pix.len(), n * npix);
            all.time_us.extend_from_slice(&got.time_us);
            all.pix.extend_from_slice(&got.pix);
            start += n;
        }
        assert_eq!(all.time_us, e.frames.time_us, "exposure {i}: TIME");
        assert!(same_pixels(&all.pix, &e.frames.pix), "exposure {i}: PIX");
        assert_eq!(rec.frame_times().unwrap(), e.frames.time_us);
        assert_eq!(rec.opdc().unwrap(), e.opdc, "exposure {i}: OPDC");
    }
    // The P2VM's OPDC has only some columns.
    let o1 = log.exposure(1).unwrap().opdc().unwrap().unwrap();
    assert_eq!(
        o1.columns_present(),
        ["TIME", "STATE", "OPD", "PIEZO_DL_OFFSET", "BASELINE_STATE"]
    );

    // Events: automatic start/end, the state changes inside exposure 2, a note between.
    let ev = log.events();
    let kinds: Vec<(&str, Option<usize>)> =
        ev.iter().map(|e| (e.kind.as_str(), e.exposure)).collect();
    assert_eq!(
        kinds,
        [
            (EVENT_EXPOSURE_START, Some(0)),
            (EVENT_EXPOSURE_END, Some(0)),
            (EVENT_EXPOSURE_START, Some(1)),
            (EVENT_EXPOSURE_END, Some(1)),
            ("NOTE", None),
            (EVENT_EXPOSURE_START, Some(2)),
            (EVENT_STATE, Some(2)),
            (EVENT_STATE, Some(2)),
            (EVENT_STATE, Some(2)),
            (EVENT_EXPOSURE_END, Some(2)),
        ]
    );
    assert_eq!(ev[0].time_ns, exps[0].start_ns);
    assert_eq!(ev[4].text, "between exposures: clouds");
    for (k, (_, t, _, text)) in state_events(&exps[2]).into_iter().enumerate() {
        assert_eq!((ev[6 + k].time_ns, ev[6 + k].text.as_str()), (t, text));
    }
    // An exposure ends at its last message: exposure 0's last frame (its OPDC has the same TIME).
    let last0 = *exps[0].frames.time_us.last().unwrap();
    assert_eq!(
        ev[1].time_ns as i128,
        exps[0].start_ns as i128 + last0 as i128 * 1000
    );
    assert!(log.exposure(3).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn streaming_reads_in_the_middle() {
    let dir = scratch("stream");
    let path = dir.join("night.mcap");
    let exps = night();
    write_night(&path, &exps);
    let log = NightLog::open(&path).unwrap();
    let e = &exps[2];
    let npix = e.layout.npix();
    let mut rec = log.exposure(2).unwrap();
    let mut b = FrameBlock::default();
    // A block across chunk boundaries (≈ 1 MiB chunks hold ≈ 900 frames of 288 pixels), read
    // backwards and forwards.
    for (start, max) in [
        (1234, 1000),
        (17, 1),
        (800, 900),
        (0, 5),
        (2990, 100),
        (2999, 1),
    ] {
        let n = rec.read_frames(start, max, &mut b).unwrap();
        let expect = max.min(e.frames.len() - start);
        assert_eq!(n, expect, "start {start}");
        assert_eq!(b.time_us, e.frames.time_us[start..start + n]);
        assert!(same_pixels(
            &b.pix,
            &e.frames.pix[start * npix..(start + n) * npix]
        ));
    }
    assert_eq!(rec.read_frames(3000, 10, &mut b).unwrap(), 0);
    assert!(b.is_empty());
    assert_eq!(rec.read_frames(usize::MAX, usize::MAX, &mut b).unwrap(), 0);
    // Two recordings of the same night are independent.
    let mut other = log.exposure(0).unwrap();
    assert_eq!(other.read_frames(2499, 10, &mut b).unwrap(), 1);
    assert_eq!(b.time_us[0], *exps[0].frames.time_us.last().unwrap());
    assert_eq!(rec.read_frames(1, 1, &mut b).unwrap(), 1);
    assert_eq!(b.time_us[0], e.frames.time_us[1]);
    let _ = std::fs::remove_dir_all(&dir);
}

fn names_file(e: &IoError, path: &Path) -> bool {
    e.to_string().contains(&path.display().to_string())
}

#[test]
fn truncated_and_corrupt_files_are_errors() {
    let dir = scratch("bad");
    let path = dir.join("night.mcap");
    write_night(&path, &night());
    let bytes = std::fs::read(&path).unwrap();
    let whole = NightLog::open(&path).unwrap();
    // Cut before the first whole chunk: an error naming the file. Cut later (a writer that
    // died): the exposures held whole are those of the complete log, the last one may be
    // incomplete and says so (issue #18 item 3).
    for keep in [0, 7, 30] {
        let cut = dir.join(format!("cut-{keep}.mcap"));
        std::fs::write(&cut, &bytes[..keep]).unwrap();
        let e = NightLog::open(&cut).unwrap_err();
        assert!(names_file(&e, &cut), "{e}");
        assert!(e.to_string().contains("truncated"), "{e}");
    }
    for keep in [bytes.len() / 3, bytes.len() - 40, bytes.len() - 1] {
        let cut = dir.join(format!("cut-{keep}.mcap"));
        std::fs::write(&cut, &bytes[..keep]).unwrap();
        let log = NightLog::open(&cut).unwrap_or_else(|e| panic!("{keep}: {e}"));
        let n = log.exposures().len();
        assert!(n >= 1, "{keep}");
        for (k, info) in log.exposures().iter().enumerate() {
            match &info.incomplete {
                None => assert_eq!(info, &whole.exposures()[k], "{keep}: exposure {k}"),
                Some(what) => {
                    assert_eq!(k, n - 1, "{keep}: {what}");
                    let e = log
                        .exposure(k)
                        .err()
                        .expect("an incomplete exposure opened");
                    assert!(
                        names_file(&e, &cut) && e.to_string().contains("incomplete"),
                        "{e}"
                    );
                }
            }
        }
    }
    let e = NightLog::open(&dir.join("absent.mcap")).unwrap_err();
    assert!(matches!(e, IoError::File { .. }), "{e}");
    // Bytes flipped inside the data section: an error when opening or reading, never a panic.
    let mut failures = 0;
    for k in 1..40 {
        let mut b = bytes.clone();
        let at = 200 + k * (bytes.len() - 400) / 40;
        for x in &mut b[at..at + 16] {
            *x ^= 0x5A;
        }
        let bad = dir.join(format!("flip-{k}.mcap"));
        std::fs::write(&bad, &b).unwrap();
        let result = (|| -> Result<(), IoError> {
            let log = NightLog::open(&bad)?;
            for i in 0..log.exposures().len() {
                let mut rec = log.exposure(i)?;
                let mut blk = FrameBlock::default();
                let mut s = 0;
                loop {
                    let n = rec.read_frames(s, 1000, &mut blk)?;
                    if n == 0 {
                        break;
                    }
                    s += n;
                }
                rec.opdc()?;
            }
            Ok(())
        })();
        if let Err(e) = result {
            assert!(names_file(&e, &bad), "{e}");
            failures += 1;
        }
    }
    assert!(failures > 30, "{failures} of 39 corruptions detected");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn overwrite_needs_force_and_a_dropped_writer_leaves_nothing() {
    let dir = scratch("force");
    let path = dir.join("night.mcap");
    std::fs::write(&path, b"precious").unwrap();
    let e = NightLogWriter::create(&path, false).err().expect("refused");
    assert!(
        matches!(e, IoError::File { .. }) && names_file(&e, &path),
        "{e}"
    );
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");

    // Dropped before finish: the temporary file goes, the old file stays.
    {
        let exps = night();
        let mut w = NightLogWriter::create(&path, true).unwrap();
        w.begin_exposure(&exps[0].header, &exps[0].layout, exps[0].start_ns)
            .unwrap();
        w.write_frames(&exps[0].frames).unwrap();
    }
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("night.mcap")]);
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");

    // With force, the file is replaced at finish (an exposure left open is closed).
    let exps = night();
    let mut w = NightLogWriter::create(&path, true).unwrap();
    w.begin_exposure(&exps[1].header, &exps[1].layout, exps[1].start_ns)
        .unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");
    w.write_frames(&exps[1].frames).unwrap();
    w.finish().unwrap();
    let log = NightLog::open(&path).unwrap();
    assert_eq!(log.exposures().len(), 1);
    assert_eq!(log.exposures()[0].n_frames, exps[1].frames.len());
    assert_eq!(log.events().last().unwrap().kind, EVENT_EXPOSURE_END);

    // A writer dropped in a fresh place leaves no file at all.
    let fresh = dir.join("fresh.mcap");
    drop(NightLogWriter::create(&fresh, false).unwrap());
    assert!(!fresh.exists());
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn writer_rejects_inconsistent_input() {
    let dir = scratch("reject");
    let path = dir.join("night.mcap");
    let exps = night();
    let mut w = NightLogWriter::create(&path, false).unwrap();
    assert!(
        w.write_frames(&exps[0].frames).is_err(),
        "frames outside an exposure"
    );
    w.begin_exposure(&exps[0].header, &exps[0].layout, exps[0].start_ns)
        .unwrap();
    assert!(
        w.begin_exposure(&exps[1].header, &exps[1].layout, 0)
            .is_err(),
        "nested exposure"
    );
    let wrong = block(&exps[1].frames, 0..3, exps[1].layout.npix());
    let e = w.write_frames(&wrong).unwrap_err();
    assert!(
        e.to_string().contains(TOPIC_FRAMES) && e.to_string().contains("PIX"),
        "{e}"
    );
    let mut o = rows(exps[0].opdc.as_ref().unwrap(), 0..10);
    w.write_opdc(&o).unwrap();
    o.sim_dl = None;
    let e = w.write_opdc(&o).unwrap_err();
    assert!(e.to_string().contains(TOPIC_OPDC), "{e}");
    let mut o = rows(exps[0].opdc.as_ref().unwrap(), 0..10);
    o.opd.as_mut().unwrap().pop();
    let e = w.write_opdc(&o).unwrap_err();
    assert!(e.to_string().contains("column OPD"), "{e}");
    // TIME before the start of the log time scale.
    w.end_exposure().unwrap();
    w.begin_exposure(&exps[0].header, &exps[0].layout, 5)
        .unwrap();
    let e = w
        .write_frames(&block(&exps[0].frames, 0..1, 144))
        .unwrap_err();
    assert!(e.to_string().contains("TIME"), "{e}");
    drop(w);
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Write a night log by hand with the raw `mcap` writer: `skip` leaves out a topic,
/// `npix_written` is the number of pixels put in each frame.
fn handmade(path: &Path, skip: Option<&str>, npix_written: usize) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::Writer::new(file).unwrap();
    let schema = proto::file_descriptor_set().encode_to_vec();
    let mut ids = BTreeMap::new();
    for (topic, name) in [
        (TOPIC_FRAMES, proto::FRAME),
        (TOPIC_OPDC, proto::OPDC_ROW),
        (TOPIC_EXPOSURE, proto::EXPOSURE),
        (TOPIC_EVENTS, proto::EVENT),
    ] {
        if Some(topic) == skip {
            continue;
        }
        let s = w.add_schema(name, "protobuf", &schema).unwrap();
        ids.insert(
            topic,
            w.add_channel(s, topic, "protobuf", &BTreeMap::new())
                .unwrap(),
        );
    }
    let l = layout(Polarization::Combined, 1, 6);
    let exposure = proto::Exposure {
        index: 0,
        start_ns: 1000,
        dpr_type: "DARK".into(),
        keywords: vec![],
        regions: l
            .regions
            .iter()
            .map(|r| proto::DetectorRegion {
                region: r.region,
                detector: r.detector,
                ports: r.ports.to_vec(),
                correlation: r.correlation,
                regname: r.regname.clone(),
                center: r.center.to_vec(),
            })
            .collect(),
        wavelengths_m: l.wavelengths_m.clone(),
        bandwidths_m: l.bandwidths_m.clone(),
        nx: 1,
        polarization: proto::Polarization::Combined as i32,
        sizex: 24,
        sizey: 6,
    };
    let put = |w: &mut mcap::Writer<_>, topic: &str, t: u64, data: Vec<u8>| {
        if let Some(&channel_id) = ids.get(topic) {
            let h = mcap::records::MessageHeader {
                channel_id,
                sequence: 0,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&h, &data).unwrap();
        }
    };
    put(&mut w, TOPIC_EXPOSURE, 1000, exposure.encode_to_vec());
    for k in 0..5 {
        let f = proto::Frame {
            exposure: 0,
            time_us: k,
            pix: vec![1.5; npix_written],
        };
        put(
            &mut w,
            TOPIC_FRAMES,
            1000 + k as u64 * 1000,
            f.encode_to_vec(),
        );
    }
    w.finish().unwrap();
}

#[test]
fn missing_channel_and_wrong_pixel_count() {
    let dir = scratch("handmade");
    let good = dir.join("good.mcap");
    handmade(&good, None, 144);
    let log = NightLog::open(&good).unwrap();
    let mut rec = log.exposure(0).unwrap();
    let mut b = FrameBlock::default();
    assert_eq!(rec.read_frames(0, 10, &mut b).unwrap(), 5);
    assert_eq!(rec.opdc().unwrap(), None);

    let no_opdc = dir.join("no-opdc.mcap");
    handmade(&no_opdc, Some(TOPIC_OPDC), 144);
    let e = NightLog::open(&no_opdc).unwrap_err();
    assert!(
        names_file(&e, &no_opdc) && e.to_string().contains(TOPIC_OPDC),
        "{e}"
    );

    let wrong = dir.join("wrong.mcap");
    handmade(&wrong, None, 143);
    let log = NightLog::open(&wrong).unwrap();
    let mut rec = log.exposure(0).unwrap();
    let e = rec.read_frames(0, 10, &mut b).unwrap_err();
    let s = e.to_string();
    assert!(
        names_file(&e, &wrong)
            && s.contains(TOPIC_FRAMES)
            && s.contains("PIX")
            && s.contains("143"),
        "{s}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// What `tests/python/check_mcap.py --expect` compares: one `key<TAB>value` per line.
fn expectations(exps: &[Exp], n_events: usize) -> String {
    let mut s = format!("exposures\t{}\nevents\t{n_events}\n", exps.len());
    for (i, e) in exps.iter().enumerate() {
        let finite: Vec<f64> = e
            .frames
            .pix
            .iter()
            .filter(|x| x.is_finite())
            .map(|&x| x as f64)
            .collect();
        let o = e.opdc.as_ref();
        let opd_sum: f64 = o
            .and_then(|o| o.opd.as_ref())
            .map_or(0.0, |c| c.iter().flatten().map(|&x| x as f64).sum());
        let mut lines = vec![
            (
                "dpr_type",
                e.header.string("ESO DPR TYPE").unwrap().to_string(),
            ),
            ("start_ns", e.start_ns.to_string()),
            ("frames", e.frames.len().to_string()),
            ("opdc", o.map_or(0, Opdc::len).to_string()),
            ("npix", e.layout.npix().to_string()),
            ("nx", e.layout.nx.to_string()),
            ("regions", e.layout.regions.len().to_string()),
            ("keywords", e.header.keywords.len().to_string()),
            ("first_time_us", e.frames.time_us[0].to_string()),
            ("last_time_us", e.frames.time_us.last().unwrap().to_string()),
            ("pix_sum", format!("{:e}", finite.iter().sum::<f64>())),
            ("pix_nan", (e.frames.pix.len() - finite.len()).to_string()),
            ("opd_sum", format!("{opd_sum:e}")),
            (
                "opdc_columns",
                o.map_or(String::new(), |o| o.columns_present().join(",")),
            ),
            ("wavelength0", format!("{:e}", e.layout.wavelengths_m[0])),
            ("regname0", e.layout.regions[0].regname.clone()),
        ];
        for k in &e.header.keywords {
            let v = match &k.value {
                KeyValue::Bool(b) => b.to_string(),
                KeyValue::Int(x) => x.to_string(),
                KeyValue::Float(x) => format!("{x:e}"),
                KeyValue::Str(x) => format!("{x:?}"),
            };
            lines.push(("keyword", format!("{}\t{v}", k.name)));
        }
        for (k, v) in lines {
            if k == "keyword" {
                let (name, v) = v.split_once('\t').unwrap();
                s += &format!("exposure.{i}.keyword.{name}\t{v}\n");
            } else {
                s += &format!("exposure.{i}.{k}\t{v}\n");
            }
        }
    }
    s
}

#[test]
fn generic_python_readers_decode_the_night() {
    let Some(python) = crate::python_fits::python() else {
        return;
    };
    let dir = scratch("python");
    let path = dir.join("night.mcap");
    let exps = night();
    write_night(&path, &exps);
    let n_events = NightLog::open(&path).unwrap().events().len();
    let expect = dir.join("expect.tsv");
    std::fs::write(&expect, expectations(&exps, n_events)).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_mcap.py");
    let out = std::process::Command::new(&python)
        .arg(&script)
        .arg(&path)
        .arg("--expect")
        .arg(&expect)
        .output()
        .expect("run the python check");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "check_mcap.py failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(stdout.contains("OK"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
