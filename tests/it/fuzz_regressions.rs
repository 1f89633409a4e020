//! The fuzzers' regression corpus, replayed without a fuzzer: every file of
//! `fuzz/regressions/<target>/` (and of the minimised seed corpus `fuzz/corpus/<target>/`, so
//! that valid files go the whole way through the readers too) goes through the same entry point as the AFL harness of that
//! target (`fuzz/src/targets.rs`, included here by path, not copied) and must come back, with
//! `Ok` or `Err`, without a panic. A signal (a crash inside cfitsio) ends the test process,
//! which fails the run as well. Files are added there for every crash the fuzzers found
//! (fuzz/README.md), beside a few hand-made bad files and the minimised seeds.

#[path = "../../fuzz/src/targets.rs"]
mod targets;

use std::path::Path;

#[test]
fn fuzz_regressions_replay_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut failures = vec![];
    let mut replayed = 0;
    for (folder, target) in ["regressions", "corpus"]
        .iter()
        .flat_map(|f| targets::TARGETS.iter().map(move |t| (f, t)))
    {
        let dir = root.join(folder).join(target);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<_> = entries.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        files.sort();
        for file in files.into_iter().filter(|f| f.is_file()) {
            let data = std::fs::read(&file).unwrap();
            let run = std::panic::catch_unwind(|| targets::run(target, &data));
            match run {
                Ok(known) => assert!(known, "{target}: not a target"),
                Err(_) => failures.push(format!("{target}: {}", file.display())),
            }
            replayed += 1;
        }
    }
    assert!(
        replayed >= targets::TARGETS.len(),
        "only {replayed} files in {}",
        root.display()
    );
    assert!(failures.is_empty(), "panicked on:\n{}", failures.join("\n"));
}
