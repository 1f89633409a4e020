//! The products layer as a batch runs it: several replays at once in one process, each into its
//! own OUTDIR (`gravity_ft::products`). They share the staging registry and nothing else, so
//! what each writes is what a replay alone writes, byte for byte (the provenance that differs
//! from one run to the next aside: the OIFITS `DATE` card, when it was written, and
//! `summary.json`'s `started`, `command_line` and `host`). Every FITS product records its
//! provenance; a P2VM older than `p2vm_max_age_days` before the recording gets a note.

use gravity_ft::products::replay::{run, ReplayJob};
use gravity_ft::products::staging;
use std::path::{Path, PathBuf};

/// Every file under `dir`, relative to it, sorted.
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

/// The file's bytes with FITS `DATE` cards (provenance: when it was written) blanked.
fn without_date(mut bytes: Vec<u8>) -> Vec<u8> {
    let mut i = 0;
    while i + 80 <= bytes.len() {
        if bytes[i..].starts_with(b"DATE    =") {
            bytes[i..i + 80].fill(b' ');
        }
        i += 80;
    }
    bytes
}

/// A summary (`summary.json`, or the one returned) as JSON without its provenance fields.
fn summary_without_provenance(text: &str) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
    let o = v.as_object_mut().unwrap();
    for k in ["command_line", "started", "host"] {
        assert!(o.remove(k).is_some(), "the summary has {k}");
    }
    v
}

#[test]
fn replays_in_parallel_write_what_a_replay_alone_writes() {
    let sim = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/sim");
    let dir = std::env::temp_dir().join(format!("gft-products-parallel-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let job = |k: usize| ReplayJob {
        plots: false,
        ..ReplayJob::new(
            sim.join("obs_at_good.fits"),
            sim.join("p2vm.fits"),
            sim.join("piezo.fits"),
            dir.join(format!("out{k}")),
        )
    };
    let alone = run(&job(0), &mut |_, _| {}).unwrap();
    let together: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = (1..=2)
            .map(|k| {
                let j = job(k);
                s.spawn(move || run(&j, &mut |_, _| {}))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap().unwrap())
            .collect()
    });
    let json = |s| summary_without_provenance(&serde_json::to_string(s).unwrap());
    let reference = files(&dir.join("out0"));
    assert!(
        reference.contains(&PathBuf::from("telemetry.parquet"))
            && reference.contains(&PathBuf::from("vis.oifits")),
        "{reference:?}"
    );
    for (k, summary) in (1..=2).zip(&together) {
        assert_eq!(json(summary), json(&alone), "summary of out{k}");
        let out = dir.join(format!("out{k}"));
        assert_eq!(files(&out), reference, "files of out{k}");
        for f in &reference {
            if f == Path::new("summary.json") {
                let read = |d: &Path| std::fs::read_to_string(d.join(f)).unwrap();
                assert_eq!(
                    summary_without_provenance(&read(&dir.join("out0"))),
                    summary_without_provenance(&read(&out)),
                    "out{k}/summary.json differs from the replay alone's"
                );
                continue;
            }
            let a = without_date(std::fs::read(dir.join("out0").join(f)).unwrap());
            let b = without_date(std::fs::read(out.join(f)).unwrap());
            assert!(
                a == b,
                "out{k}/{} differs from the replay alone's",
                f.display()
            );
        }
    }
    // Every staging directory left the registry; none is left on disk.
    assert!(!staging::live().iter().any(|d| d.starts_with(&dir)));
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    assert!(names.iter().all(|n| n.starts_with("out")), "{names:?}");
    // A second job into an OUTDIR being written is refused, not allowed to remove the first's
    // staging directory.
    let first = staging::Staging::new(&dir.join("busy"), false, &[]).unwrap();
    let e = staging::Staging::new(&dir.join("busy"), false, &[]).unwrap_err();
    assert!(e.to_string().contains("another replay"), "{e}");
    drop(first);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The shipped P2VM written again as `calibrate` writes it, dated `mjd_obs`.
fn dated_p2vm(path: &Path, mjd_obs: f64) {
    use gravity_ft::io::KeyValue;
    let sim = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/sim");
    let product = gravity_ft::calib::load_p2vm(&sim.join("p2vm.fits")).unwrap();
    let mut h = gravity_ft::io::fits::read_primary_header(&sim.join("p2vm.fits")).unwrap();
    h.set("MJD-OBS", KeyValue::Float(mjd_obs), "");
    gravity_ft::calib::write_p2vm(path, &product, &h, true).unwrap();
}

/// A P2VM taken 10 days before the recording gets a note (with the default 3 days, and with
/// `p2vm_max_age_days` = 12 none); one of the day before does not; one of an unknown phase
/// convention is read as ESO's with a note. vis.oifits records the
/// replay's provenance and the recording's ESO keywords, summary.json its command line, start
/// and host.
#[test]
fn replay_notes_an_old_p2vm_and_records_provenance() {
    let sim = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/sim");
    let dir = std::env::temp_dir().join(format!("gft-products-age-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rec = sim.join("obs_at_good.fits");
    let mjd = gravity_ft::io::fits::read_primary_header(&rec)
        .unwrap()
        .float("MJD-OBS")
        .unwrap();
    let (old, fresh) = (dir.join("old.fits"), dir.join("fresh.fits"));
    dated_p2vm(&old, mjd - 10.0);
    dated_p2vm(&fresh, mjd - 1.0);
    let job = |p2vm: &Path, out: &str, max_age: f64| ReplayJob {
        plots: false,
        command_line: vec!["gravity-ft".into(), "replay".into(), "with a space".into()],
        p2vm_max_age_days: max_age,
        ..ReplayJob::new(
            rec.clone(),
            p2vm.to_path_buf(),
            sim.join("piezo.fits"),
            dir.join(out),
        )
    };
    let aged = |s: &gravity_ft::products::summary::Summary| {
        s.notes
            .iter()
            .filter(|n| n.contains("days before the recording"))
            .count()
    };
    let s_old = run(&job(&old, "old", 3.0), &mut |_, _| {}).unwrap();
    assert_eq!(aged(&s_old), 1, "{:?}", s_old.notes);
    assert!(
        s_old.notes.iter().any(|n| n.contains("10.0 days")),
        "{:?}",
        s_old.notes
    );
    let s_fresh = run(&job(&fresh, "fresh", 3.0), &mut |_, _| {}).unwrap();
    assert_eq!(aged(&s_fresh), 0, "{:?}", s_fresh.notes);
    let s_lenient = run(&job(&old, "lenient", 12.0), &mut |_, _| {}).unwrap();
    assert_eq!(aged(&s_lenient), 0, "{:?}", s_lenient.notes);
    // A P2VM of an unknown phase convention is read as ESO's, and the summary says so.
    let odd = dir.join("odd.fits");
    let mut h = gravity_ft::io::fits::read_primary_header(&fresh).unwrap();
    h.set(
        "ESO PRO P2VM PHASE CONV",
        gravity_ft::io::KeyValue::Str("SOMETHING".into()),
        "",
    );
    let product = gravity_ft::calib::load_p2vm(&fresh).unwrap();
    gravity_ft::io::fits::write_tables(
        &odd,
        &h,
        &gravity_ft::calib::product::product_tables(&product),
        false,
    )
    .unwrap();
    let s_odd = run(&job(&odd, "odd", 3.0), &mut |_, _| {}).unwrap();
    assert!(
        s_odd
            .notes
            .iter()
            .any(|n| n.contains("unknown ESO PRO P2VM PHASE CONV = 'SOMETHING'")),
        "{:?}",
        s_odd.notes
    );
    assert_eq!(
        s_odd.baselines[0].residual_rms_nm, s_fresh.baselines[0].residual_rms_nm,
        "read as ESO's: the same instrument as the fresh P2VM's"
    );
    // summary.json's provenance.
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("old/summary.json")).unwrap())
            .unwrap();
    assert_eq!(v["command_line"], "gravity-ft replay 'with a space'");
    assert!(gravity_ft::io::UtcTime::parse_iso(v["started"].as_str().unwrap()).is_some());
    assert!(!v["host"].as_str().unwrap().is_empty());
    // vis.oifits: the provenance and the recording's ESO keywords.
    let h = gravity_ft::io::fits::read_primary_header(&dir.join("old/vis.oifits")).unwrap();
    let r = gravity_ft::io::fits::read_primary_header(&rec).unwrap();
    assert_eq!(h.string("ESO PRO CATG"), Some("GRAVITY_FT_VIS"));
    assert_eq!(h.string("ESO PRO REC1 ID"), Some("replay"));
    assert_eq!(h.string("ESO PRO REC1 DRS ID"), Some("gravity-ft/0.1.0"));
    assert_eq!(h.string("GRAVITY-FT VERSION"), Some("0.1.0"));
    assert_eq!(
        h.string("GRAVITY-FT CMDLINE"),
        Some("gravity-ft replay 'with a space'")
    );
    assert_eq!(h.string("ESO PRO REC1 RAW1 NAME"), Some("obs_at_good.fits"));
    assert_eq!(h.string("ESO PRO REC1 CAL1 NAME"), Some("old.fits"));
    assert_eq!(h.string("ESO PRO REC1 CAL1 CATG"), Some("P2VM"));
    assert_eq!(h.string("ESO PRO REC1 CAL2 NAME"), Some("piezo.fits"));
    assert_eq!(h.string("GRAVITY-FT RAW1 BLAKE3").map(str::len), Some(64));
    let sums = &s_old.inputs;
    assert_eq!(
        h.string("GRAVITY-FT RAW1 BLAKE3"),
        sums.iter()
            .find(|i| i.role == "recording")
            .and_then(|i| i.blake3.as_deref())
    );
    assert!(gravity_ft::io::UtcTime::parse_iso(h.string("DATE").unwrap()).is_some());
    let mut copied = 0;
    for k in r.keywords.iter().filter(|k| k.name.starts_with("ESO ")) {
        if k.name.starts_with("ESO DPR ") {
            assert!(h.string(&k.name).is_none(), "{} copied", k.name);
        } else {
            let got = h.keywords.iter().find(|x| x.name == k.name);
            assert_eq!(got.map(|x| &x.value), Some(&k.value), "{}", k.name);
            copied += 1;
        }
    }
    assert!(copied > 20, "{copied}");
    std::fs::remove_dir_all(&dir).unwrap();
}
