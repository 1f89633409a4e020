//! Running a batch: the plan's calibration sets (`calibrate`, `identify-piezo`), then its
//! observations (`replay`, `fit-atmosphere`, optionally a replay through the fitted model), in
//! parallel, resumable and shared safely between processes (issue #15 items 2–5).
//!
//! Units of work and their products:
//! - a calibration set → `OUT/<night>/calib/<set>/` (`p2vm.fits`, `piezo.fits`, `set.json`);
//! - an observation → `OUT/<night>/<exposure id>/` (replay's OUTDIR, `ar.fits`, `with-ar/`,
//!   `batch.json`).
//!
//! A unit is done when its key file (`set.json`, `batch.json`, written last and atomically)
//! records the same input checksums and configuration hash as this run computes and its
//! products exist; a killed batch leaves a unit without its key file, which the next run does
//! again (every product is written through a temporary name, so none is half-written).
//! Units run under a [`Lock`] in `OUT/.locks/`, so two batches on one OUT never do one at
//! the same time.

use super::exposure::ExposureMeta;
use super::lock::{Lock, LockError};
use super::manifest::{Checksum, Entry, Manifest, Status};
use super::plan::{plan, scan, CalibSet, Plan};
use super::shard::Shard;
use super::{atomic_write, BatchError};
use crate::calib::{calibrate_recordings, write_p2vm, CalibOptions};
use crate::io::columnar::TableFormat;
use crate::products::atmosphere::AtmosphereJob;
use crate::products::piezo::PiezoJob;
use crate::products::provenance::calibration_provenance;
use crate::products::replay::ReplayJob;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The options of `gravity-ft batch`.
#[derive(Debug, Clone)]
pub struct BatchOptions {
    /// Night logs, FITS recordings, folders.
    pub inputs: Vec<PathBuf>,
    /// OUT.
    pub output: PathBuf,
    /// Exposures reduced at once.
    pub jobs: usize,
    /// This process's part.
    pub shard: Shard,
    /// A P2VM for every observation instead of the night's sets.
    pub p2vm: Option<PathBuf>,
    /// A piezo model for every observation instead of the night's PIEZOTFs.
    pub piezo: Option<PathBuf>,
    /// A second replay through the AR(30) model fitted on each observation.
    pub with_ar: bool,
    /// Core configuration (TOML) for the replays.
    pub config: Option<PathBuf>,
    /// Detector gain (ADU/e⁻) instead of the headers'.
    pub gain: Option<f64>,
    /// Draw the plots.
    pub plots: bool,
    /// The replays' tables (`--tables`): without the telemetry with `Minimal`.
    pub tables: crate::products::replay::Tables,
    /// A lock whose heartbeat is older than this is taken over.
    pub lock_timeout: Duration,
    /// The batch's command line: each product records it followed by `unit=NAME`, the unit
    /// (`<night>/calib/<set>`, `<night>/<exposure id>`) that made it.
    pub command_line: Vec<String>,
}

/// The batch's command line with the unit that ran (a product's `GRAVITY-FT CMDLINE`).
fn unit_command_line(batch: &[String], unit: &str) -> Vec<String> {
    let mut c = batch.to_vec();
    c.push(format!("unit={unit}"));
    c
}

/// Progress of a batch, for a progress bar.
#[derive(Debug, Clone)]
pub enum Progress {
    /// The plan is made: this many units (sets and observations) for this shard.
    Planned {
        /// Units.
        units: usize,
    },
    /// A unit is finished (done, skipped or failed).
    Finished {
        /// Its name.
        name: String,
        /// DITs it replayed.
        dits: usize,
    },
}

/// What a batch did.
#[derive(Debug, Clone, Serialize)]
pub struct BatchReport {
    /// OUT.
    pub output: PathBuf,
    /// The shard.
    pub shard: String,
    /// The manifest's files.
    pub manifest_files: Vec<PathBuf>,
    /// Entries done, skipped, failed.
    pub done: usize,
    /// Skipped.
    pub skipped: usize,
    /// Failed.
    pub failed: usize,
    /// Entries this run did (the rest were found done).
    pub ran: usize,
    /// DITs replayed in this run.
    pub dits: usize,
    /// Wall time (s).
    pub wall_s: f64,
    /// Files left out (truth files, products).
    pub ignored: usize,
    /// The manifest.
    #[serde(skip)]
    pub manifest: Manifest,
}

/// The key of a unit's products: what they were made from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Key {
    checksums: Vec<Checksum>,
    config_hash: String,
    products: Vec<String>,
    #[serde(default)]
    notes: Vec<String>,
    #[serde(default)]
    dits: usize,
}

/// BLAKE3 of files, each read once per run however many units name it.
#[derive(Default)]
struct Checksums(Mutex<HashMap<PathBuf, String>>);

impl Checksums {
    /// The checksum of `path`, named relative to `out` when it is a product of the batch (so
    /// that the key does not depend on where OUT is).
    fn of(&self, role: &str, path: &Path, out: &Path) -> Result<Checksum, String> {
        let named = PathBuf::from(rel(out, path));
        if let Some(d) = self.0.lock().unwrap_or_else(|e| e.into_inner()).get(path) {
            return Ok(Checksum {
                role: role.into(),
                path: named,
                digest: d.clone(),
            });
        }
        let mut h = blake3::Hasher::new();
        crate::io::for_each_piece(path, &mut |p| {
            h.update(p);
        })
        .map_err(|e| format!("{}: {e}", path.display()))?;
        let digest = format!("blake3:{}", h.finalize().to_hex());
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(path.into(), digest.clone());
        Ok(Checksum {
            role: role.into(),
            path: named,
            digest,
        })
    }
}

/// Everything a run shares between its threads.
struct Ctx<'a> {
    opts: &'a BatchOptions,
    plan: &'a Plan,
    run_id: String,
    config_hash: String,
    sums: Checksums,
    progress: &'a (dyn Fn(Progress) + Sync),
}

/// The outcome of a calibration set.
#[derive(Debug, Clone)]
struct SetOutcome {
    p2vm: Result<PathBuf, String>,
    piezo: Result<PathBuf, String>,
    ran: bool,
    wall_s: f64,
    checksums: Vec<Checksum>,
}

fn rel(out: &Path, p: &Path) -> String {
    p.strip_prefix(out).unwrap_or(p).display().to_string()
}

/// Remove what a killed run of a unit left in `dir`: hidden entries (temporary files of the
/// writers, `.NAME.PID-N.tmp`; staging directories, `.NAME.partial-PID`, `.NAME.old-PID`)
/// whose name starts with `.{prefix}` (all hidden entries with an empty prefix). Called under
/// the unit's lock, so nothing live writes them.
fn remove_leftovers(dir: &Path, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let start = format!(".{prefix}");
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with(&start) && name != "." && name != ".." && name != ".locks" {
            let p = e.path();
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
    }
}

fn read_key(path: &Path) -> Option<Key> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// True when the unit's key says it was made from these inputs and configuration and its
/// products are all there.
/// The inputs are the same when their roles and contents are: a path spelled otherwise (from
/// another working directory, with `./`) names the same data.
fn same_inputs(a: &[Checksum], b: &[Checksum]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.role == y.role && x.digest == y.digest)
}

fn is_done(out: &Path, key_path: &Path, checksums: &[Checksum], hash: &str) -> Option<Key> {
    let key = read_key(key_path)?;
    (same_inputs(&key.checksums, checksums)
        && key.config_hash == hash
        && key.products.iter().all(|p| out.join(p).exists()))
    .then_some(key)
}

impl Ctx<'_> {
    fn lock_path(&self, night: &str, unit: &str) -> PathBuf {
        self.opts
            .output
            .join(".locks")
            .join(format!("{night}.{unit}.lock"))
    }

    /// Take the unit's lock, waiting while another live batch holds it; `Ok(None)` when that
    /// batch finished the unit meanwhile (`done` says so).
    fn lock_or_wait(&self, path: &Path, done: &dyn Fn() -> bool) -> Result<Option<Lock>, String> {
        loop {
            if done() {
                return Ok(None);
            }
            match Lock::acquire(path, &self.run_id, self.opts.lock_timeout) {
                Ok(l) => {
                    // Finished by another batch between the check and the lock.
                    if done() {
                        return Ok(None);
                    }
                    return Ok(Some(l));
                }
                Err(LockError::Held(_)) => std::thread::sleep(Duration::from_millis(500)),
                Err(LockError::Io(e)) => {
                    return Err(format!("lock {}: {e}", path.display()));
                }
            }
        }
    }

    fn set_dir(&self, set: &CalibSet) -> PathBuf {
        self.opts
            .output
            .join(&set.night)
            .join("calib")
            .join(&set.id)
    }

    /// Calibrate a set and identify its piezo model, unless done.
    fn run_set(&self, set: &CalibSet) -> SetOutcome {
        let started = Instant::now();
        let ex = &self.plan.exposures;
        let dir = self.set_dir(set);
        let key_path = dir.join("set.json");
        let out = &self.opts.output;
        let failed = |m: String| SetOutcome {
            p2vm: Err(m.clone()),
            piezo: Err(m),
            ran: true,
            wall_s: started.elapsed().as_secs_f64(),
            checksums: vec![],
        };
        let mut checksums = vec![];
        for &m in set.members.iter().chain(set.piezo.iter()) {
            match self
                .sums
                .of(&ex[m].role.to_string(), &ex[m].source.path, out)
            {
                Ok(c) => checksums.push(c),
                Err(e) => return failed(e),
            }
        }
        let p2vm = dir.join("p2vm.fits");
        let piezo = dir.join("piezo.fits");
        let done = || is_done(out, &key_path, &checksums, &self.config_hash);
        let from_key = |key: Key, ran: bool| SetOutcome {
            p2vm: if key.products.contains(&rel(out, &p2vm)) {
                Ok(p2vm.clone())
            } else {
                Err(key
                    .notes
                    .first()
                    .cloned()
                    .unwrap_or("not calibrated".into()))
            },
            piezo: if key.products.contains(&rel(out, &piezo)) {
                Ok(piezo.clone())
            } else {
                Err(key.notes.last().cloned().unwrap_or("no piezo model".into()))
            },
            ran,
            wall_s: if ran {
                started.elapsed().as_secs_f64()
            } else {
                0.0
            },
            checksums: key.checksums,
        };
        let lock =
            match self.lock_or_wait(&self.lock_path(&set.night, &set.id), &|| done().is_some()) {
                Ok(Some(l)) => l,
                Ok(None) => {
                    return done().map_or_else(|| failed("vanished".into()), |k| from_key(k, false))
                }
                Err(e) => return failed(e),
            };
        if let Err(e) = std::fs::create_dir_all(&dir) {
            return failed(format!("{}: {e}", dir.display()));
        }
        remove_leftovers(&dir, "");
        let mut products = vec![];
        let mut notes = vec![];
        // The P2VM.
        let unit = format!("{}/calib/{}", set.night, set.id);
        let p2vm_note = if set.complete() {
            let mut recs = vec![];
            let mut sources = vec![];
            let mut open_err = None;
            for &m in &set.members {
                match ex[m].source.open() {
                    Ok(r) => {
                        recs.push((PathBuf::from(ex[m].source.to_string()), r));
                        sources.push(ex[m].source.clone());
                    }
                    Err(e) => {
                        open_err = Some(e.to_string());
                        break;
                    }
                }
            }
            match open_err {
                Some(e) => Err(e),
                None => {
                    let opts = CalibOptions {
                        gain: self.opts.gain,
                        ..CalibOptions::default()
                    };
                    calibrate_recordings(recs, &opts)
                        .map_err(|e| format!("calibrate: {e}"))
                        .and_then(|cal| {
                            let inputs: Vec<_> = sources
                                .into_iter()
                                .zip(cal.files.iter().map(|(_, r)| *r))
                                .collect();
                            let mut header = cal.header.clone();
                            calibration_provenance(
                                &unit_command_line(&self.opts.command_line, &unit),
                                &inputs,
                                &opts,
                            )
                            .apply(&mut header, "P2VM")
                            .map_err(|e| e.full_text())?;
                            write_p2vm(&p2vm, &cal.product, &header, true)
                                .map_err(|e| format!("writing {}: {e}", p2vm.display()))
                        })
                }
            }
        } else {
            Err(format!("incomplete: lacks {}", set.missing.join(", ")))
        };
        match p2vm_note {
            Ok(()) => {
                products.push(rel(out, &p2vm));
                notes.push("calibrated".into());
            }
            Err(e) => notes.push(e),
        }
        // The piezo model.
        let piezo_note = match set.piezo {
            Some(k) => {
                let src = &ex[k].source;
                let mut job = PiezoJob::new(src.path.clone(), piezo.clone());
                job.exposure = src.exposure;
                job.plots = self.opts.plots;
                job.force = true;
                job.command_line = unit_command_line(&self.opts.command_line, &unit);
                crate::products::piezo::run(&job)
                    .map(|s| {
                        if self.opts.plots {
                            products.extend(s.plots.iter().map(|p| rel(out, p)));
                        }
                    })
                    .map_err(|e| format!("identify-piezo on {src}: {}", e.full_text()))
            }
            None => Err("no PIEZOTF in its night and setup".into()),
        };
        match piezo_note {
            Ok(()) => {
                products.push(rel(out, &piezo));
                notes.push("piezo identified".into());
            }
            Err(e) => notes.push(e),
        }
        // A failure that could go away (calibrate or identify-piezo failing on what they had:
        // an I/O error, a full disk) leaves the set without its key, so that a rerun tries
        // again; what cannot change (an incomplete set, no PIEZOTF) is recorded as done.
        let p2vm_failed = set.complete() && !products.contains(&rel(out, &p2vm));
        let piezo_failed = set.piezo.is_some() && !products.contains(&rel(out, &piezo));
        let key = Key {
            checksums,
            config_hash: self.config_hash.clone(),
            products,
            notes,
            dits: 0,
        };
        if lock.lost() {
            return failed("another batch took this set's lock over".into());
        }
        if !(p2vm_failed || piezo_failed) {
            let text = serde_json::to_string_pretty(&key).unwrap_or_default() + "\n";
            if let Err(e) = atomic_write(&key_path, text.as_bytes()) {
                return failed(e.to_string());
            }
        }
        drop(lock);
        from_key(key, true)
    }

    /// The SKY `k` as a file `replay --dark` reads: the FITS itself, or a night log's exposure
    /// extracted once into `OUT/<night>/sky/`.
    fn sky_file(&self, k: usize) -> Result<PathBuf, String> {
        let e = &self.plan.exposures[k];
        if e.source.exposure.is_none() {
            return Ok(e.source.path.clone());
        }
        let dir = self.opts.output.join(&e.night).join("sky");
        let path = dir.join(format!("{}.fits", e.identity));
        // Reused only while its night log is the one it came from (a log re-downloaded or
        // completed is extracted again): the source's checksum is kept beside it.
        let source = self.sums.of("sky", &e.source.path, &self.opts.output)?;
        let stamp = dir.join(format!("{}.source", e.identity));
        let current = || {
            path.is_file()
                && std::fs::read_to_string(&stamp).is_ok_and(|d| d.trim() == source.digest)
        };
        if current() {
            return Ok(path);
        }
        std::fs::create_dir_all(&dir).map_err(|x| format!("{}: {x}", dir.display()))?;
        let lock = self.lock_or_wait(
            &self.lock_path(&e.night, &format!("sky-{}", e.identity)),
            &current,
        )?;
        if lock.is_some() {
            remove_leftovers(&dir, &format!("{}.fits.", e.identity));
            remove_leftovers(&dir, &format!("{}.source.", e.identity));
            let mut rec = e.source.open().map_err(|x| x.to_string())?;
            crate::io::fits::write_recording(rec.as_mut(), &path, true)
                .map_err(|x| x.to_string())?;
            atomic_write(&stamp, format!("{}\n", source.digest).as_bytes())
                .map_err(|x| x.to_string())?;
        }
        Ok(path)
    }

    /// Replay an observation and fit its atmosphere, unless done.
    fn run_observation(
        &self,
        obs: usize,
        p2vm: &Path,
        piezo: &Path,
        sky: Option<usize>,
    ) -> Result<(Key, bool), String> {
        let e = &self.plan.exposures[obs];
        let out = &self.opts.output;
        let dir = out.join(&e.night).join(&e.identity);
        let key_path = dir.join("batch.json");
        let dark = sky.map(|k| self.sky_file(k)).transpose()?;
        let mut checksums = vec![self.sums.of("recording", &e.source.path, out)?];
        checksums.push(self.sums.of("p2vm", p2vm, out)?);
        checksums.push(self.sums.of("piezo", piezo, out)?);
        if let Some(d) = &dark {
            checksums.push(self.sums.of("dark", d, out)?);
        }
        let done = || is_done(out, &key_path, &checksums, &self.config_hash);
        if let Some(k) = done() {
            return Ok((k, false));
        }
        let Some(lock) =
            self.lock_or_wait(&self.lock_path(&e.night, &e.identity), &|| done().is_some())?
        else {
            return done().map(|k| (k, false)).ok_or("vanished".into());
        };
        std::fs::create_dir_all(out.join(&e.night))
            .map_err(|x| format!("{}: {x}", out.join(&e.night).display()))?;
        // A killed run's staging directories of this OUTDIR (its products inside OUTDIR go
        // with the OUTDIR, which the replay replaces).
        remove_leftovers(&out.join(&e.night), &format!("{}.partial-", e.identity));
        remove_leftovers(&out.join(&e.night), &format!("{}.old-", e.identity));
        let unit = format!("{}/{}", e.night, e.identity);
        let replay_job = |ar: Option<PathBuf>, output: PathBuf| {
            let mut job = ReplayJob::new(
                e.source.path.clone(),
                p2vm.to_path_buf(),
                piezo.to_path_buf(),
                output,
            );
            job.exposure = e.source.exposure;
            job.dark = dark.clone();
            job.ar = ar;
            job.config = self.opts.config.clone();
            job.gain = self.opts.gain;
            job.plots = self.opts.plots;
            job.force = true;
            job.format = TableFormat::Parquet;
            job.command_line = unit_command_line(&self.opts.command_line, &unit);
            job.tables = self.opts.tables;
            job
        };
        let summary = crate::products::replay::run(&replay_job(None, dir.clone()), &mut |_, _| {})
            .map_err(|x| x.full_text())?;
        let mut products: Vec<String> = summary
            .products
            .iter()
            .map(|p| rel(out, &dir.join(p)))
            .collect();
        let mut notes = vec![];
        if lock.lost() {
            return Err("another batch took this exposure's lock over".into());
        }
        // The atmosphere: 40 s windows every 5 s, shortened to the exposure.
        let ar = dir.join("ar.fits");
        let mut job = AtmosphereJob::new(dir.join("pol.parquet"), ar.clone());
        job.force = true;
        job.command_line = unit_command_line(&self.opts.command_line, &unit);
        if e.duration_s > 0.0 && e.duration_s < job.window {
            notes.push(format!(
                "fit-atmosphere: window shortened from {} s to the exposure's {:.1} s",
                job.window, e.duration_s
            ));
            job.window = 0.0;
        }
        match crate::products::atmosphere::run(&job, &mut |n| notes.push(n.to_string())) {
            Ok(s) => {
                products.push(rel(out, &ar));
                products.push(rel(out, &s.table));
                if self.opts.with_ar {
                    let with = dir.join("with-ar");
                    let s2 = crate::products::replay::run(
                        &replay_job(Some(ar.clone()), with.clone()),
                        &mut |_, _| {},
                    )
                    .map_err(|x| format!("replay with the fitted model: {}", x.full_text()))?;
                    products.extend(s2.products.iter().map(|p| rel(out, &with.join(p))));
                }
            }
            Err(x) => notes.push(format!("fit-atmosphere: {}", x.full_text())),
        }
        let key = Key {
            checksums,
            config_hash: self.config_hash.clone(),
            products,
            notes,
            dits: summary.replay.n_frames,
        };
        if lock.lost() {
            return Err("another batch took this exposure's lock over".into());
        }
        let text = serde_json::to_string_pretty(&key).unwrap_or_default() + "\n";
        atomic_write(&key_path, text.as_bytes()).map_err(|x| x.to_string())?;
        Ok((key, true))
    }
}

/// Run one unit so that a bug in it (a panic) fails that unit, named in the manifest, and not
/// the whole night.
fn catch<T>(f: impl FnOnce() -> Result<T, String>) -> Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let what = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        Err(format!("internal error (please report it): {what}"))
    })
}

/// The entry of exposure `i` of the plan, before its status is known.
fn entry(e: &ExposureMeta, hash: &str) -> Entry {
    Entry {
        night: e.night.clone(),
        identity: e.identity.clone(),
        path: e.source.path.clone(),
        exposure: e.source.exposure,
        dpr_type: e.dpr_type.map_or("(none)".into(), |t| t.to_string()),
        role: e.role.to_string(),
        start: e.start.map(|t| t.iso_ms()),
        status: Status::Skipped,
        message: String::new(),
        calib_set: None,
        sky: None,
        checksums: vec![],
        config_hash: hash.into(),
        products: vec![],
        dits: 0,
        wall_s: 0.0,
        ran: false,
    }
}

/// The hash of what makes products differ besides the inputs: the version, the options that
/// reach the products, and the configuration file's content.
fn config_hash(opts: &BatchOptions) -> Result<String, BatchError> {
    let mut h = blake3::Hasher::new();
    h.update(
        format!(
            "gravity-ft {}\nwith_ar {}\ngain {:?}\nplots {}\np2vm {:?}\npiezo {:?}\n{}",
            env!("CARGO_PKG_VERSION"),
            opts.with_ar,
            opts.gain,
            opts.plots,
            opts.p2vm,
            opts.piezo,
            // Absent for the default, so that a batch done before the option existed is
            // still done (its products are what a full replay writes).
            match opts.tables {
                crate::products::replay::Tables::Full => String::new(),
                t => format!("tables {}\n", t.name()),
            }
        )
        .as_bytes(),
    );
    if let Some(c) = &opts.config {
        let text = std::fs::read(c).map_err(|e| BatchError::Input {
            path: c.clone(),
            message: e.to_string(),
        })?;
        h.update(&text);
    }
    Ok(format!("blake3:{}", &h.finalize().to_hex()[..16]))
}

/// Run a batch (see the [module documentation](self)).
///
/// # Errors
/// Inputs that do not exist, an OUT that cannot be created, a manifest that cannot be
/// written. A failing exposure is not an error: the manifest records it.
pub fn run(
    opts: &BatchOptions,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<BatchReport, BatchError> {
    let started = Instant::now();
    let out = &opts.output;
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            return Err(BatchError::Output {
                path: out.clone(),
                message: format!("its directory {} does not exist", parent.display()),
            });
        }
    }
    // An input that does not exist stops the batch before anything is written.
    for input in &opts.inputs {
        if let Err(e) = std::fs::metadata(input) {
            return Err(BatchError::Input {
                path: input.clone(),
                message: e.to_string(),
            });
        }
    }
    std::fs::create_dir_all(out.join(".locks")).map_err(|e| BatchError::Output {
        path: out.clone(),
        message: e.to_string(),
    })?;
    super::lock::sweep(&out.join(".locks"));
    let hash = config_hash(opts)?;
    let plan = plan(scan(&opts.inputs, Some(out))?);
    let ex = &plan.exposures;

    // Ownership: every entry (exposure or unreadable file) by its rank among the sorted keys.
    let mut keys: Vec<(String, String)> = ex
        .iter()
        .map(|e| (e.night.clone(), e.identity.clone()))
        .chain(
            plan.unreadable
                .iter()
                .map(|u| ("unreadable".to_string(), u.path.display().to_string())),
        )
        .collect();
    keys.sort();
    keys.dedup();
    let rank: BTreeMap<(String, String), usize> =
        keys.into_iter().enumerate().map(|(r, k)| (k, r)).collect();
    let owns_exposure = |i: usize| {
        opts.shard
            .owns(rank[&(ex[i].night.clone(), ex[i].identity.clone())])
    };

    // The sets this shard needs: for its observations, and those whose members it reports.
    let overrides = opts.p2vm.is_some() && opts.piezo.is_some();
    let mut needed: Vec<usize> = (0..plan.sets.len())
        .filter(|&s| {
            let set = &plan.sets[s];
            set.members
                .iter()
                .chain(set.piezo.iter())
                .any(|&m| owns_exposure(m))
                || (!overrides
                    && plan
                        .observations
                        .iter()
                        .any(|o| o.set == Ok(s) && owns_exposure(o.exposure)))
        })
        .collect();
    needed.sort_unstable();
    let my_obs: Vec<usize> = (0..plan.observations.len())
        .filter(|&o| owns_exposure(plan.observations[o].exposure))
        .collect();
    progress(Progress::Planned {
        units: needed.len() + my_obs.len(),
    });

    let ctx = Ctx {
        opts,
        plan: &plan,
        run_id: format!(
            "{}-{}-{:x}",
            super::lock::host_name(),
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos())
        ),
        config_hash: hash.clone(),
        sums: Checksums::default(),
        progress,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs.max(1))
        .thread_name(|i| format!("batch-{i}"))
        .build()
        .map_err(|e| BatchError::Output {
            path: out.clone(),
            message: format!("starting {} worker threads: {e}", opts.jobs),
        })?;

    let set_outcomes: BTreeMap<usize, SetOutcome> = pool.install(|| {
        needed
            .par_iter()
            .map(|&s| {
                let o = catch(|| Ok(ctx.run_set(&plan.sets[s]))).unwrap_or_else(|m| SetOutcome {
                    p2vm: Err(m.clone()),
                    piezo: Err(m),
                    ran: true,
                    wall_s: 0.0,
                    checksums: vec![],
                });
                (ctx.progress)(Progress::Finished {
                    name: plan.sets[s].id.clone(),
                    dits: 0,
                });
                (s, o)
            })
            .collect()
    });

    let obs_entries: Vec<Entry> = pool.install(|| {
        my_obs
            .par_iter()
            .map(|&o| {
                let obs = &plan.observations[o];
                let e = &ex[obs.exposure];
                let mut entry = entry(e, &hash);
                entry.sky = obs.sky.map(|k| ex[k].identity.clone());
                let t0 = Instant::now();
                let calib: Result<(PathBuf, PathBuf), String> =
                    match (&opts.p2vm, &opts.piezo) {
                        (Some(p), Some(z)) => Ok((p.clone(), z.clone())),
                        (p, z) => obs.set.clone().and_then(|s| {
                            entry.calib_set = Some(plan.sets[s].id.clone());
                            let so = &set_outcomes[&s];
                            let pp = match p {
                                Some(p) => p.clone(),
                                None => so.p2vm.clone().map_err(|m| {
                                    format!("calibration set {}: {m}", plan.sets[s].id)
                                })?,
                            };
                            let zz = match z {
                                Some(z) => z.clone(),
                                None => so.piezo.clone().map_err(|m| {
                                    format!("calibration set {}: {m}", plan.sets[s].id)
                                })?,
                            };
                            Ok((pp, zz))
                        }),
                    };
                match calib {
                    Err(m) => {
                        // No set in the night is a skip; a set that failed is a failure.
                        entry.status = if obs.set.is_ok() {
                            Status::Failed
                        } else {
                            Status::Skipped
                        };
                        entry.message = m;
                    }
                    Ok((p2vm, piezo)) => {
                        match catch(|| ctx.run_observation(obs.exposure, &p2vm, &piezo, obs.sky)) {
                            Ok((key, ran)) => {
                                entry.status = Status::Done;
                                entry.message = key.notes.join("; ");
                                entry.checksums = key.checksums;
                                entry.products = key.products;
                                entry.dits = key.dits;
                                entry.ran = ran;
                                if ran {
                                    entry.wall_s = t0.elapsed().as_secs_f64();
                                }
                            }
                            Err(m) => {
                                entry.status = Status::Failed;
                                entry.message = m;
                                entry.ran = true;
                                entry.wall_s = t0.elapsed().as_secs_f64();
                            }
                        }
                    }
                }
                (ctx.progress)(Progress::Finished {
                    name: e.identity.clone(),
                    dits: if entry.ran { entry.dits } else { 0 },
                });
                entry
            })
            .collect()
    });

    // The manifest: this shard's entries.
    let mut entries: Vec<Entry> = obs_entries;
    // Looked up once per exposure: an archive has thousands.
    let observed: std::collections::HashSet<usize> =
        plan.observations.iter().map(|o| o.exposure).collect();
    let not_reduced: HashMap<usize, &String> =
        plan.not_reduced.iter().map(|(k, why)| (*k, why)).collect();
    let mut set_of: HashMap<usize, usize> = HashMap::new();
    for (s, set) in plan.sets.iter().enumerate() {
        for &m in set.members.iter().chain(set.piezo.iter()) {
            set_of.entry(m).or_insert(s);
        }
    }
    for (i, e) in ex.iter().enumerate() {
        if !owns_exposure(i) || observed.contains(&i) {
            continue;
        }
        let mut en = entry(e, &hash);
        if let Some(why) = not_reduced.get(&i) {
            en.message = (*why).clone();
        } else if let Some(&s) = set_of.get(&i) {
            let set = &plan.sets[s];
            en.calib_set = Some(set.id.clone());
            let so = &set_outcomes[&s];
            let is_piezo = set.piezo == Some(i) && !set.members.contains(&i);
            let r = if is_piezo { &so.piezo } else { &so.p2vm };
            match r {
                Ok(p) => {
                    en.status = Status::Done;
                    en.products = vec![rel(out, p)];
                }
                Err(m) => {
                    en.status = if set.complete() || is_piezo {
                        Status::Failed
                    } else {
                        Status::Skipped
                    };
                    en.message = format!("calibration set {}: {m}", set.id);
                }
            }
            en.checksums = so
                .checksums
                .iter()
                .filter(|c| c.path == e.source.path)
                .take(1)
                .cloned()
                .collect();
            en.ran = so.ran;
            en.wall_s = if so.ran { so.wall_s } else { 0.0 };
        } else {
            en.message = "a PIEZOTF no calibration set uses".into();
        }
        entries.push(en);
    }
    for u in &plan.unreadable {
        if !opts
            .shard
            .owns(rank[&("unreadable".to_string(), u.path.display().to_string())])
        {
            continue;
        }
        entries.push(Entry {
            night: "unreadable".into(),
            identity: u
                .path
                .file_name()
                .map_or("?".into(), |n| n.to_string_lossy().to_string()),
            path: u.path.clone(),
            exposure: None,
            dpr_type: "(unreadable)".into(),
            role: "-".into(),
            start: None,
            status: Status::Failed,
            message: u.message.clone(),
            calib_set: None,
            sky: None,
            checksums: vec![],
            config_hash: hash.clone(),
            products: vec![],
            dits: 0,
            wall_s: 0.0,
            // Nothing was made: a rerun finds it failed again.
            ran: false,
        });
    }
    entries.sort_by(|a, b| {
        (&a.night, &a.identity, &a.path, a.exposure).cmp(&(
            &b.night,
            &b.identity,
            &b.path,
            b.exposure,
        ))
    });
    // Paths inside OUT are said relative to it, as the products' are: the same batch into
    // another OUT (or its shards into one) gives the same messages.
    let prefix = format!("{}/", out.display());
    for e in &mut entries {
        if e.message.contains(&prefix) {
            e.message = e.message.replace(&prefix, "");
        }
    }
    let manifest = Manifest {
        version: env!("CARGO_PKG_VERSION").into(),
        shard: opts.shard.to_string(),
        entries,
    };
    let stem = Manifest::stem(opts.shard.index, opts.shard.count);
    let manifest_files = manifest.write(out, &stem)?;
    Ok(BatchReport {
        output: out.clone(),
        shard: opts.shard.to_string(),
        manifest_files,
        done: manifest.count(Status::Done),
        skipped: manifest.count(Status::Skipped),
        failed: manifest.count(Status::Failed),
        ran: manifest.entries.iter().filter(|e| e.ran).count(),
        dits: manifest
            .entries
            .iter()
            .filter(|e| e.ran)
            .map(|e| e.dits)
            .sum(),
        wall_s: started.elapsed().as_secs_f64(),
        ignored: plan.ignored.len(),
        manifest,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::products::replay::Tables;

    /// `--tables minimal` is another configuration (its units are redone, not taken for a full
    /// replay's); the default's hash is the one batches had before the option existed.
    #[test]
    fn config_hash_includes_the_tables() {
        let mut opts = BatchOptions {
            inputs: vec![],
            output: PathBuf::from("OUT"),
            jobs: 1,
            shard: Shard::ALL,
            p2vm: None,
            piezo: None,
            with_ar: false,
            config: None,
            gain: None,
            plots: true,
            tables: Tables::Full,
            lock_timeout: Duration::from_secs(600),
            command_line: vec!["gravity-ft".into(), "batch".into()],
        };
        let full = config_hash(&opts).unwrap();
        let mut h = blake3::Hasher::new();
        h.update(
            format!(
                "gravity-ft {}\nwith_ar false\ngain None\nplots true\np2vm None\npiezo None\n",
                env!("CARGO_PKG_VERSION")
            )
            .as_bytes(),
        );
        assert_eq!(full, format!("blake3:{}", &h.finalize().to_hex()[..16]));
        opts.tables = Tables::Minimal;
        assert_ne!(config_hash(&opts).unwrap(), full);
    }
}
