//! One lock per unit of work (an exposure, a calibration set), so that batches started on one
//! OUT — on one host or on several sharing the file system — never do a unit twice at once
//! (DESIGN.md §11 "Batch").
//!
//! A lock is a small JSON file (`host`, `pid`, `run`, `heartbeat`), created with `O_EXCL` and
//! refreshed by a heartbeat thread while the work runs. Another batch takes it over only when
//! its heartbeat is older than the timeout, or when it names this host and its process is gone;
//! nothing relies on process ids across hosts. Taking over renames the stale file away first
//! (one of two racing batches wins) and checks that what it moved is the file it judged stale.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// What a lock file says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LockInfo {
    /// Host name of the holder.
    pub host: String,
    /// Its process id (meaningful on `host` only).
    pub pid: u32,
    /// A random id of the holding batch run.
    pub run: String,
    /// Last heartbeat (s since the Unix epoch).
    pub heartbeat: f64,
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// This host's name.
pub fn host_name() -> String {
    gethostname::gethostname().to_string_lossy().into_owned()
}

/// Why a lock could not be taken.
#[derive(Debug)]
pub enum LockError {
    /// Another live batch holds it.
    Held(LockInfo),
    /// The file system refused.
    Io(std::io::Error),
}

/// A held lock; released (its file removed) on drop.
#[derive(Debug)]
pub struct Lock {
    path: PathBuf,
    info: LockInfo,
    stop: Arc<(Mutex<bool>, Condvar)>,
    lost: Arc<AtomicBool>,
    heartbeat: Option<std::thread::JoinHandle<()>>,
}

fn read_info(path: &Path) -> Option<LockInfo> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

/// Create the lock file with its content at once: written to a sibling, then hard-linked to
/// `path` (which fails when `path` exists), so a lock file is never seen empty or half-written.
fn write_new(path: &Path, info: &LockInfo) -> std::io::Result<()> {
    // Threads of one batch share its pid and run id: a counter keeps their drafts apart.
    static DRAFT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = DRAFT.fetch_add(1, Ordering::Relaxed);
    let tag = &blake3::hash(info.run.as_bytes()).to_hex()[..8];
    let tmp = path.with_extension(format!("new{tag}{n}.{}", info.pid));
    std::fs::write(&tmp, serde_json::to_string(info).unwrap_or_default())?;
    let linked = std::fs::hard_link(&tmp, path);
    let _ = std::fs::remove_file(&tmp);
    linked
}

/// Replace the lock file's content atomically (write a sibling, rename over).
fn rewrite(path: &Path, info: &LockInfo) -> std::io::Result<()> {
    let tmp = path.with_extension(format!("beat.{}", info.pid));
    std::fs::write(&tmp, serde_json::to_string(info).unwrap_or_default())?;
    std::fs::rename(&tmp, path)
}

impl Lock {
    /// Take the lock at `path` for run `run`, taking over a stale one (heartbeat older than
    /// `timeout`, or a holder on this host whose process is gone). The heartbeat is refreshed
    /// every `timeout / 4` (at least every 10 s) until the lock is dropped.
    ///
    /// # Errors
    /// [`LockError::Held`] while a live batch holds it.
    pub fn acquire(path: &Path, run: &str, timeout: Duration) -> Result<Lock, LockError> {
        let host = host_name();
        let mut info = LockInfo {
            host: host.clone(),
            pid: std::process::id(),
            run: run.to_string(),
            heartbeat: now_s(),
        };
        for _attempt in 0..3 {
            match write_new(path, &info) {
                Ok(()) => return Ok(Lock::start(path, info, timeout)),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(LockError::Io(e)),
            }
            let Some(held) = read_info(path) else {
                // Being written this instant, or removed: look again, then judge it.
                std::thread::sleep(Duration::from_millis(50));
                match read_info(path) {
                    Some(_) => continue,
                    None if !path.exists() => continue,
                    None => {
                        // Unparsable for longer than a write takes: a torn file of a crash.
                        let age = std::fs::metadata(path)
                            .and_then(|m| m.modified())
                            .ok()
                            .and_then(|t| t.elapsed().ok())
                            .unwrap_or_default();
                        if age < timeout {
                            return Err(LockError::Held(LockInfo {
                                host: "?".into(),
                                pid: 0,
                                run: "?".into(),
                                heartbeat: 0.0,
                            }));
                        }
                        let _ = std::fs::remove_file(path);
                        continue;
                    }
                }
            };
            let stale = now_s() - held.heartbeat > timeout.as_secs_f64()
                || (held.host == host && crate::io::atomic::process_gone(held.pid));
            if !stale {
                return Err(LockError::Held(held));
            }
            let aside = path.with_extension(format!("stale.{}", std::process::id()));
            if std::fs::rename(path, &aside).is_err() {
                continue; // another batch moved it first
            }
            if read_info(&aside).as_ref() != Some(&held) {
                // A fresh lock replaced the stale one between reading and moving: put it back
                // (a hard link fails rather than replace a lock taken meanwhile).
                let _ = std::fs::hard_link(&aside, path);
                let _ = std::fs::remove_file(&aside);
                return Err(LockError::Held(read_info(path).unwrap_or(held)));
            }
            let _ = std::fs::remove_file(&aside);
            info.heartbeat = now_s();
        }
        Err(LockError::Held(read_info(path).unwrap_or(info)))
    }

    fn start(path: &Path, info: LockInfo, timeout: Duration) -> Lock {
        let stop = Arc::new((Mutex::new(false), Condvar::new()));
        let lost = Arc::new(AtomicBool::new(false));
        let period = (timeout / 4).min(Duration::from_secs(10));
        let heartbeat = {
            let (stop, lost, path, mut info) =
                (stop.clone(), lost.clone(), path.to_path_buf(), info.clone());
            std::thread::Builder::new()
                .name("batch-lock-heartbeat".into())
                .spawn(move || {
                    let (m, cv) = &*stop;
                    let mut stopped = m.lock().unwrap_or_else(|e| e.into_inner());
                    loop {
                        // A stop that came before this thread waited is seen here, not missed.
                        let r = cv
                            .wait_timeout_while(stopped, period, |s| !*s)
                            .unwrap_or_else(|e| e.into_inner());
                        stopped = r.0;
                        if *stopped {
                            return;
                        }
                        // Taken over (this process was judged stale): stop claiming it.
                        if read_info(&path).is_none_or(|i| i.run != info.run || i.pid != info.pid) {
                            lost.store(true, Ordering::SeqCst);
                            return;
                        }
                        info.heartbeat = now_s();
                        let _ = rewrite(&path, &info);
                    }
                })
                .ok()
        };
        Lock {
            path: path.to_path_buf(),
            info,
            stop,
            lost,
            heartbeat,
        }
    }

    /// True when another batch took the lock over (this one's heartbeat stalled longer than
    /// the timeout): its work must not be committed.
    pub fn lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }

    /// What the lock file says.
    pub fn info(&self) -> &LockInfo {
        &self.info
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        {
            let (m, cv) = &*self.stop;
            *m.lock().unwrap_or_else(|e| e.into_inner()) = true;
            cv.notify_all();
        }
        if let Some(h) = self.heartbeat.take() {
            let _ = h.join();
        }
        if read_info(&self.path).is_some_and(|i| i.run == self.info.run && i.pid == self.info.pid) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Remove from the lock folder `dir` the drafts and set-aside copies (`*.new…`, `*.beat.PID`,
/// `*.stale.PID`) that killed processes left. These live for milliseconds, so one older than a
/// minute is a leftover whatever host wrote it (process ids mean nothing across hosts);
/// lock files themselves (`*.lock`) are never touched here.
pub fn sweep(dir: &Path) {
    sweep_older_than(dir, Duration::from_secs(60));
}

fn sweep_older_than(dir: &Path, age: Duration) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.ends_with(".lock") {
            continue;
        }
        let Some((stem, pid)) = name.rsplit_once('.') else {
            continue;
        };
        let kind = stem.rsplit_once('.').map_or("", |(_, k)| k);
        let transient = pid.bytes().all(|b| b.is_ascii_digit())
            && (kind == "beat" || kind == "stale" || kind.starts_with("new"));
        let old = e
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|a| a >= age);
        if transient && old {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gft-lock-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn one_holder_at_a_time_and_released_on_drop() {
        let d = dir("one");
        let p = d.join("x.lock");
        let t = Duration::from_secs(600);
        let a = Lock::acquire(&p, "run-a", t).unwrap();
        match Lock::acquire(&p, "run-b", t) {
            Err(LockError::Held(i)) => assert_eq!(i.run, "run-a"),
            other => panic!("{other:?}"),
        }
        drop(a);
        assert!(!p.exists());
        let b = Lock::acquire(&p, "run-b", t).unwrap();
        assert_eq!(read_info(&p).unwrap().run, "run-b");
        drop(b);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn stale_locks_are_taken_over() {
        let d = dir("stale");
        let p = d.join("x.lock");
        let t = Duration::from_secs(600);
        // A dead process on this host (pid beyond pid_max).
        let dead = LockInfo {
            host: host_name(),
            pid: 4_194_304 + 17,
            run: "dead".into(),
            heartbeat: now_s(),
        };
        write_new(&p, &dead).unwrap();
        let a = Lock::acquire(&p, "run-a", t).unwrap();
        assert_eq!(read_info(&p).unwrap().run, "run-a");
        drop(a);
        // Another host: its process cannot be checked, only its heartbeat's age.
        let remote = LockInfo {
            host: "elsewhere.example".into(),
            pid: 1,
            run: "remote".into(),
            heartbeat: now_s() - 30.0,
        };
        write_new(&p, &remote).unwrap();
        assert!(matches!(
            Lock::acquire(&p, "run-b", Duration::from_secs(60)),
            Err(LockError::Held(_))
        ));
        let b = Lock::acquire(&p, "run-b", Duration::from_secs(10)).unwrap();
        assert_eq!(read_info(&p).unwrap().run, "run-b");
        drop(b);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn leftovers_are_swept_and_locks_kept() {
        let d = dir("sweep");
        for name in [
            "a.new1f2e3d4c0.77",
            "a.beat.77",
            "a.stale.77",
            "a.lock",
            "a.b.lock",
            "notes.txt",
        ] {
            std::fs::write(d.join(name), b"x").unwrap();
        }
        // Fresh ones may belong to a live process (of any host): kept.
        sweep(&d);
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 6);
        sweep_older_than(&d, Duration::ZERO);
        let mut left: Vec<String> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        left.sort();
        assert_eq!(left, ["a.b.lock", "a.lock", "notes.txt"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn the_heartbeat_is_refreshed() {
        let d = dir("beat");
        let p = d.join("x.lock");
        let a = Lock::acquire(&p, "run-a", Duration::from_millis(400)).unwrap();
        let first = read_info(&p).unwrap().heartbeat;
        std::thread::sleep(Duration::from_millis(350));
        let later = read_info(&p).unwrap().heartbeat;
        assert!(later > first, "{first} → {later}");
        assert!(!a.lost());
        drop(a);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
