//! One way to write a product file (issue #18 "Crash-safe writers, one mechanism"; DESIGN.md
//! §7 "Products are written atomically"): the bytes go to a temporary sibling,
//! `.NAME.HOST-PID-N.tmp`, renamed onto `NAME` only when complete. So a file is there whole or
//! not at all, whatever stops the writer:
//!
//! - an error: the temporary file is removed when its [`AtomicFile`] is dropped uncommitted;
//! - Ctrl-C, SIGTERM, SIGHUP: the CLI's handler calls [`remove_all_live`], which removes every
//!   temporary file of the process still being written (and holds the registry until the
//!   process exits, so nothing is renamed meanwhile);
//! - SIGKILL, a power cut: nothing runs, and the leftover is removed by the next writer of the
//!   same `NAME` in the same folder, which sweeps temporary files whose process is gone (same
//!   host only: a process id says nothing about another host's processes).
//!
//! Folders that are products (replay's OUTDIR, a report) are staged the same way, whole, by
//! `products::staging`. A file is only written into a folder that exists: `-o
//! /nonexistent/deep/out.fits` is an error, not a tree created by accident.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};

/// A product file that could not be written: the file and why.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct AtomicError {
    /// The product.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

fn err(path: &Path, message: impl Into<String>) -> AtomicError {
    AtomicError {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

static COUNTER: AtomicU64 = AtomicU64::new(0);
static LIVE: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn live() -> MutexGuard<'static, Vec<PathBuf>> {
    LIVE.lock().unwrap_or_else(PoisonError::into_inner)
}

/// This host's name as the temporary files carry it (letters, digits, `-` only).
fn host() -> String {
    let h = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .unwrap_or_else(|_| "host".into());
    let h: String = h
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    if h.is_empty() {
        "host".into()
    } else {
        h
    }
}

/// Whether `pid` names a process of this host that has ended: never this process, and never
/// where `/proc` does not say which processes run (nothing is then taken for gone). The one
/// test of the sweeps of leftovers (temporary files, staging directories) and of a batch's
/// locks.
pub fn process_gone(pid: u32) -> bool {
    pid != std::process::id()
        && Path::new("/proc/self").exists()
        && !Path::new(&format!("/proc/{pid}")).exists()
}

/// Temporary files of `name` in `dir` left by processes of this host that no longer run:
/// removed ([`process_gone`]).
fn sweep(dir: &Path, name: &str, host: &str) {
    let prefix = format!(".{name}.{host}-");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().to_string();
        let Some(rest) = file
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".tmp"))
        else {
            continue;
        };
        let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
        if pid.is_some_and(process_gone) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// A product file being written: its temporary sibling, renamed into place by
/// [`AtomicFile::commit`], removed if dropped before.
#[derive(Debug)]
pub struct AtomicFile {
    tmp: PathBuf,
    path: PathBuf,
    force: bool,
    done: bool,
}

impl AtomicFile {
    /// Start writing `path`. Without `force` an existing `path` is an error; the folder must
    /// exist. Leftovers of killed writers of the same name are removed first.
    pub fn new(path: &Path, force: bool) -> Result<AtomicFile, AtomicError> {
        if !force && std::fs::symlink_metadata(path).is_ok() {
            return Err(err(path, "already exists; not overwritten without --force"));
        }
        let name = match path.file_name() {
            Some(n) => n.to_string_lossy().to_string(),
            None => return Err(err(path, "names no file")),
        };
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            return Err(err(
                path,
                format!("the folder {} does not exist", dir.display()),
            ));
        }
        let host = host();
        sweep(&dir, &name, &host);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = dir.join(format!(".{name}.{host}-{}-{n}.tmp", std::process::id()));
        let mut reg = live();
        let _ = std::fs::remove_file(&tmp);
        reg.push(tmp.clone());
        Ok(AtomicFile {
            tmp,
            path: path.to_path_buf(),
            force,
            done: false,
        })
    }

    /// Where the bytes go until [`AtomicFile::commit`].
    pub fn tmp(&self) -> &Path {
        &self.tmp
    }

    /// The product's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Create (truncate) the temporary file for writing.
    pub fn create(&self) -> Result<File, AtomicError> {
        File::create(&self.tmp).map_err(|e| {
            err(
                &self.path,
                format!(
                    "cannot create the temporary file {}: {e}",
                    self.tmp.display()
                ),
            )
        })
    }

    /// Move the completed file into place (the caller has flushed and closed it). Without
    /// `force`, a file that appeared at `path` meanwhile is an error and is kept.
    pub fn commit(mut self) -> Result<(), AtomicError> {
        let mut reg = live();
        if !self.force && std::fs::symlink_metadata(&self.path).is_ok() {
            return Err(err(
                &self.path,
                "appeared while being written; not overwritten without --force",
            ));
        }
        std::fs::rename(&self.tmp, &self.path).map_err(|e| {
            err(
                &self.path,
                format!("cannot move the completed file into place: {e}"),
            )
        })?;
        reg.retain(|p| p != &self.tmp);
        self.done = true;
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.done {
            let mut reg = live();
            let _ = std::fs::remove_file(&self.tmp);
            reg.retain(|p| p != &self.tmp);
        }
    }
}

/// Write `bytes` as `path`, whole or not at all (synced before the rename).
pub fn write_bytes(path: &Path, bytes: &[u8], force: bool) -> Result<(), AtomicError> {
    use std::io::Write;
    let f = AtomicFile::new(path, force)?;
    let mut file = f.create()?;
    file.write_all(bytes)
        .and_then(|_| file.sync_all())
        .map_err(|e| err(path, e.to_string()))?;
    drop(file);
    f.commit()
}

/// What [`remove_all_live`] removed. Holds the registry until dropped: keep it until the
/// process exits, so that no writer renames a file into place meanwhile.
pub struct Interrupted {
    _guard: MutexGuard<'static, Vec<PathBuf>>,
    removed: Vec<PathBuf>,
}

impl Interrupted {
    /// The temporary files removed.
    pub fn removed(&self) -> &[PathBuf] {
        &self.removed
    }
}

/// Remove every temporary file of this process still being written (for a signal handler,
/// which then exits).
pub fn remove_all_live() -> Interrupted {
    let mut guard = live();
    let removed: Vec<PathBuf> = guard.drain(..).collect();
    for p in &removed {
        let _ = std::fs::remove_file(p);
    }
    Interrupted {
        _guard: guard,
        removed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gft-atomic-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn whole_or_nothing() {
        let d = dir("whole");
        let p = d.join("a.bin");
        write_bytes(&p, b"abc", false).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"abc");
        // Not overwritten without force; overwritten with it.
        let e = write_bytes(&p, b"x", false).unwrap_err().to_string();
        assert!(e.contains("a.bin") && e.contains("--force"), "{e}");
        write_bytes(&p, b"xyz", true).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"xyz");
        // Dropped before commit: nothing left, the product untouched.
        {
            let f = AtomicFile::new(&p, true).unwrap();
            std::fs::write(f.tmp(), b"half").unwrap();
        }
        let names: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.bin")]);
        assert_eq!(std::fs::read(&p).unwrap(), b"xyz");
        // Into a folder that does not exist: an error naming it, nothing created.
        let deep = d.join("no/such/dir/b.bin");
        let e = write_bytes(&deep, b"x", true).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        assert!(!d.join("no").exists());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn leftovers_of_dead_writers_are_swept() {
        let d = dir("sweep");
        let h = host();
        // A process id that does not run (the kernel's maximum is below 2^22).
        let dead = d.join(format!(".c.fits.{h}-4194399-0.tmp"));
        // Another host's leftover, and this process's own file of another product: kept.
        let other_host = d.join(".c.fits.elsewhere-4194399-0.tmp");
        let other_name = d.join(format!(".d.fits.{h}-4194399-0.tmp"));
        for f in [&dead, &other_host, &other_name] {
            std::fs::write(f, b"x").unwrap();
        }
        write_bytes(&d.join("c.fits"), b"ok", false).unwrap();
        assert!(!dead.exists());
        assert!(other_host.exists() && other_name.exists());
        let _ = std::fs::remove_dir_all(&d);
    }
}
