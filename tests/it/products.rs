//! The products layer as a batch runs it: several replays at once in one process, each into its
//! own OUTDIR (`gravity_ft::products`). They share the staging registry and nothing else, so
//! what each writes is what a replay alone writes, byte for byte (the OIFITS `DATE` card, the
//! time it was written, aside).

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
    let json = |s| serde_json::to_string(s).unwrap();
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
