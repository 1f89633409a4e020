//! The tests' scratch folders under `CARGO_TARGET_TMPDIR` are named after the process that made
//! them (`…-PID`, `…-PID-…`, `columnar/PID-…`) and kept after a run for inspection. Each test
//! process removes, once, those of test processes that are gone and that nothing changed for
//! [`KEEP_MINUTES`] (so that a failed run's folders outlive the rest of its run), and a
//! developer's machine keeps the last runs' worth (a run of the suite leaves about 1 GB) instead
//! of every run's. Included by path in the CLI's test binaries too.

use std::path::Path;

/// Folders of gone processes changed more recently than this are kept.
pub const KEEP_MINUTES: u64 = 20;

fn stale(path: &Path) -> bool {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_some_and(|age| age.as_secs() > 60 * KEEP_MINUTES)
}

/// Remove the scratch folders of test processes that are gone (once per process).
pub fn sweep_dead() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR"));
        for e in std::fs::read_dir(root).into_iter().flatten().flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if !path.is_dir() {
                continue;
            }
            if owner_gone(&name) && stale(&path) {
                let _ = std::fs::remove_dir_all(&path);
                continue;
            }
            // Folders of folders named by process: `columnar/PID-name`.
            for s in std::fs::read_dir(&path).into_iter().flatten().flatten() {
                let n = s.file_name().to_string_lossy().into_owned();
                if owner_gone(&n) && s.path().is_dir() && stale(&s.path()) {
                    let _ = std::fs::remove_dir_all(s.path());
                }
            }
        }
    });
}

/// The name holds the id of a process that is gone ([`gravity_ft::io::atomic::process_gone`]):
/// a number of at least 300 between `-` (the names' other numbers are small parameters such as
/// `nx`).
fn owner_gone(name: &str) -> bool {
    name.split('-')
        .filter_map(|t| t.parse::<u32>().ok())
        .filter(|&p| p >= 300)
        .any(gravity_ft::io::atomic::process_gone)
}
