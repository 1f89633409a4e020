//! OUTDIR written atomically: the products go into a staging directory next to it, renamed into
//! place at the end, so that a failed or interrupted replay leaves nothing half-written.
//!
//! Several replays may write at once in one process (a batch), so the directories being
//! written are kept in a process-wide registry rather than in one slot: each [`Staging`]
//! registers on creation and leaves on commit or drop, and [`remove_all_live`] (called by the
//! CLI's single Ctrl-C/SIGTERM handler before it exits) removes every one still registered.
//! Every change of the registry and every file operation on a staging directory or an OUTDIR
//! happens under the registry's lock, and [`remove_all_live`] hands the lock to its caller, to
//! be held until the process exits: an interruption waits for a rename instead of cutting it in
//! two, and nothing moves after the handler has looked.

use super::error::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard, PoisonError};

/// The staging directories of this process.
struct Registry {
    /// Being written: removed on interruption.
    live: Vec<PathBuf>,
    /// The last OUTDIR completed, which an interruption from then on leaves.
    committed: Option<PathBuf>,
}

static REGISTRY: Mutex<Registry> = Mutex::new(Registry {
    live: vec![],
    committed: None,
});

fn registry() -> MutexGuard<'static, Registry> {
    REGISTRY.lock().unwrap_or_else(PoisonError::into_inner)
}

/// What [`remove_all_live`] did. Holds the registry's lock: keep it until the process exits, so
/// that no other thread creates, renames or removes a staging directory meanwhile.
pub struct Interruption {
    guard: MutexGuard<'static, Registry>,
    removed: Vec<PathBuf>,
}

impl Interruption {
    /// The staging directories removed (products being written when the interruption came).
    pub fn removed(&self) -> &[PathBuf] {
        &self.removed
    }

    /// The last OUTDIR this process completed, if any: left in place.
    pub fn committed(&self) -> Option<&Path> {
        self.guard.committed.as_deref()
    }
}

/// Removes every staging directory still being written (for a signal handler, which then
/// exits). The registry stays locked while the returned [`Interruption`] lives.
pub fn remove_all_live() -> Interruption {
    let mut guard = registry();
    let removed = std::mem::take(&mut guard.live);
    for dir in &removed {
        // The writer threads may still be adding files: a second pass removes those.
        for _ in 0..2 {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
    Interruption { guard, removed }
}

/// The staging directories being written in this process.
pub fn live() -> Vec<PathBuf> {
    registry().live.clone()
}

/// Staging directories of replays into `name` that no running process owns (killed by a signal
/// the handler cannot catch): removed before a new one starts. Only where `/proc` says which
/// processes run ([`crate::io::atomic::process_gone`]).
fn remove_stale_staging(parent: &Path, name: &str) {
    let prefix = format!(".{name}.partial-");
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file_name = e.file_name().to_string_lossy().to_string();
        let Some(pid) = file_name.strip_prefix(&prefix) else {
            continue;
        };
        if pid
            .parse::<u32>()
            .is_ok_and(crate::io::atomic::process_gone)
        {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A staging directory next to OUTDIR, removed unless committed (and by [`remove_all_live`]).
#[derive(Debug)]
pub struct Staging {
    dir: PathBuf,
    /// Where an earlier OUTDIR waits while `--force` replaces it (named for this process).
    old: PathBuf,
    target: PathBuf,
    done: bool,
}

impl Staging {
    /// The staging directory for `target`. `--force` replaces only an earlier replay's OUTDIR
    /// (a directory with a `summary.json`) that holds none of `inputs`: a mistyped `-o` must not
    /// delete a recording or a folder of them.
    pub fn new(target: &Path, force: bool, inputs: &[&Path]) -> Result<Staging> {
        Staging::with_marker(target, force, inputs, "summary.json")
    }

    /// [`Staging::new`] for an output folder that another product's `marker` file identifies
    /// (a report's `report.json`): `--force` replaces only a folder holding it.
    pub fn with_marker(
        target: &Path,
        force: bool,
        inputs: &[&Path],
        marker: &str,
    ) -> Result<Staging> {
        if target.exists() && !force {
            bail!("{} exists: give --force to replace it", target.display());
        }
        if target.exists() {
            if !target.is_dir() {
                bail!(
                    "{} is a file, not an earlier replay's OUTDIR: --force replaces only those",
                    target.display()
                );
            }
            if !target.join(marker).is_file() {
                bail!(
                    "{} has no {marker}: it is not an earlier output of this kind, and --force \
                     replaces only those",
                    target.display()
                );
            }
            let outdir = target
                .canonicalize()
                .with_context(|| format!("resolving {}", target.display()))?;
            for input in inputs {
                if input.canonicalize().is_ok_and(|p| p.starts_with(&outdir)) {
                    bail!(
                        "{} is inside OUTDIR {}: --force would delete it",
                        input.display(),
                        target.display()
                    );
                }
            }
        }
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        // The folder is the product; the one it goes into must exist (a mistyped `-o` must not
        // create a tree).
        if !parent.is_dir() {
            bail!(
                "{}: the folder {} does not exist",
                target.display(),
                parent.display()
            );
        }
        let name = target
            .file_name()
            .with_context(|| {
                format!(
                    "OUTDIR {} names no directory of its own: give one, e.g. replay-out",
                    target.display()
                )
            })?
            .to_string_lossy()
            .to_string();
        remove_stale_staging(&parent, &name);
        let pid = std::process::id();
        let dir = parent.join(format!(".{name}.partial-{pid}"));
        {
            // Created and registered under one lock: an interruption sees both or neither.
            let mut reg = registry();
            if reg.live.contains(&dir) {
                // Another job of this process writes the same OUTDIR: removing its staging
                // directory would destroy its products.
                bail!(
                    "{} is being written by another replay of this process",
                    target.display()
                );
            }
            if dir.exists() {
                std::fs::remove_dir_all(&dir).ok();
            }
            std::fs::create_dir_all(dir.join("plots")).with_context(|| {
                format!(
                    "creating OUTDIR {} (its products are written first into {})",
                    target.display(),
                    dir.display()
                )
            })?;
            reg.live.push(dir.clone());
        }
        Ok(Staging {
            old: parent.join(format!(".{name}.old-{pid}")),
            dir,
            target: target.to_path_buf(),
            done: false,
        })
    }

    /// Where the products are written until [`Staging::commit`].
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Renames the staging directory into OUTDIR (an earlier OUTDIR, with `--force`, is moved
    /// away first and removed after).
    pub fn commit(mut self) -> Result<()> {
        let mut reg = registry();
        if self.target.exists() {
            std::fs::rename(&self.target, &self.old)
                .with_context(|| format!("moving the old {} away", self.target.display()))?;
            if let Err(e) = std::fs::rename(&self.dir, &self.target) {
                // The earlier OUTDIR goes back where it was.
                let _ = std::fs::rename(&self.old, &self.target);
                return Err(e)
                    .with_context(|| format!("moving the products to {}", self.target.display()));
            }
            std::fs::remove_dir_all(&self.old).ok();
        } else {
            std::fs::rename(&self.dir, &self.target)
                .with_context(|| format!("moving the products to {}", self.target.display()))?;
        }
        reg.live.retain(|d| d != &self.dir);
        reg.committed = Some(self.target.clone());
        self.done = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            // Under the lock, so that an interruption does not exit halfway through.
            let mut reg = registry();
            std::fs::remove_dir_all(&self.dir).ok();
            reg.live.retain(|d| d != &self.dir);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three staging directories at once, as in a batch: each registered, each leaving the
    /// registry on its own commit or drop, and `remove_all_live` removing only those still
    /// being written. (No other test of this binary creates a staging directory, which
    /// `remove_all_live` would remove.)
    #[test]
    fn the_registry_holds_every_staging_directory_being_written() {
        let dir = std::env::temp_dir().join(format!("gft-staging-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b, c) = (dir.join("a"), dir.join("b"), dir.join("c"));
        let sa = Staging::new(&a, false, &[]).unwrap();
        let sb = Staging::new(&b, false, &[]).unwrap();
        let sc = Staging::new(&c, false, &[]).unwrap();
        let (a_dir, b_dir, c_dir) = (
            sa.dir().to_path_buf(),
            sb.dir().to_path_buf(),
            sc.dir().to_path_buf(),
        );
        let registered = live();
        for d in [&a_dir, &b_dir, &c_dir] {
            assert!(d.is_dir() && registered.contains(d), "{}", d.display());
        }
        std::fs::write(a_dir.join("summary.json"), "{}").unwrap();
        sa.commit().unwrap();
        assert!(a.join("summary.json").is_file() && !a_dir.exists());
        drop(sb);
        assert!(!b_dir.exists());
        assert!(!live().contains(&a_dir) && !live().contains(&b_dir));
        {
            let interruption = remove_all_live();
            assert!(interruption.removed().contains(&c_dir));
            assert!(!interruption.removed().contains(&b_dir));
            assert!(interruption.committed().is_some());
        }
        assert!(!c_dir.exists() && !live().contains(&c_dir));
        // Its directory is gone already: dropping it is harmless.
        drop(sc);
        assert!(a.join("summary.json").is_file());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
