//! From inputs to work: the exposures found in night logs and folders, grouped into
//! calibration sets per night and setup, each observation with the nearest set and SKY of its
//! setup in its night (DESIGN.md §11 "Batch"). Pure given the headers: every shard of a batch
//! plans the same way and so agrees on who does what.

use super::exposure::{BatchRole, ExposureMeta, Setup};
use crate::calib::Role;
use crate::geometry::{BASELINES, N_TEL};
use crate::io::fits::{is_truth_file, FitsRecording};
use crate::io::mcap::NightLog;
use crate::io::{is_mcap, ExposureSource, Recording};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A file that could not be read as a whole (a corrupt FITS, a night log without its index).
#[derive(Debug, Clone, PartialEq)]
pub struct Unreadable {
    /// The file.
    pub path: PathBuf,
    /// Why.
    pub message: String,
}

/// What the inputs contain.
#[derive(Debug, Clone, Default)]
pub struct Inventory {
    /// Every readable exposure, in input order (folders sorted by name).
    pub exposures: Vec<ExposureMeta>,
    /// Files that could not be read.
    pub unreadable: Vec<Unreadable>,
    /// Files left out on purpose (truth files, products), with the reason.
    pub ignored: Vec<(PathBuf, String)>,
}

fn is_fits(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("fits") || e.eq_ignore_ascii_case("fit"))
}

/// Add one file to the inventory.
fn scan_file(path: &Path, inv: &mut Inventory) {
    if is_mcap(path) {
        match NightLog::open(path) {
            Ok(night) => {
                // A log whose writer died: its whole exposures are reduced, the one it ends
                // in is a failed entry saying what it lacks.
                for (k, info) in night.exposures().iter().enumerate() {
                    match &info.incomplete {
                        None => inv
                            .exposures
                            .push(ExposureMeta::of_night_exposure(path, info)),
                        Some(what) => inv.unreadable.push(Unreadable {
                            path: path.into(),
                            message: format!("{}: exposure {k} is {what}", path.display()),
                        }),
                    }
                }
            }
            Err(e) => inv.unreadable.push(Unreadable {
                path: path.into(),
                message: e.to_string(),
            }),
        }
        return;
    }
    if is_truth_file(path) {
        inv.ignored
            .push((path.into(), "a simulator truth file".into()));
        return;
    }
    match FitsRecording::open(path) {
        Ok(rec) => {
            if let Some(catg) = rec.header().string("ESO PRO CATG") {
                inv.ignored.push((
                    path.into(),
                    format!(
                        "a product (ESO PRO CATG = {}), not a raw exposure",
                        catg.trim()
                    ),
                ));
                return;
            }
            inv.exposures.push(ExposureMeta::new(
                ExposureSource {
                    path: path.into(),
                    exposure: None,
                },
                rec.header(),
                rec.layout(),
                rec.n_frames(),
                None,
            ))
        }
        Err(e) => inv.unreadable.push(Unreadable {
            path: path.into(),
            message: e.to_string(),
        }),
    }
}

/// Find the exposures in `inputs`: night logs (`.mcap`), FITS recordings, and folders walked
/// recursively for both (in name order, symbolic links followed; hidden entries and `exclude`,
/// the batch's own output, left out).
///
/// # Errors
/// An input that does not exist or a folder that cannot be listed.
pub fn scan(inputs: &[PathBuf], exclude: Option<&Path>) -> Result<Inventory, super::BatchError> {
    let exclude = exclude.and_then(|p| p.canonicalize().ok());
    let mut inv = Inventory::default();
    for input in inputs {
        let meta = std::fs::metadata(input).map_err(|e| super::BatchError::Input {
            path: input.clone(),
            message: e.to_string(),
        })?;
        if !meta.is_dir() {
            scan_file(input, &mut inv);
            continue;
        }
        // Archives are often trees of links into storage: follow them (walkdir stops loops).
        let walker = walkdir::WalkDir::new(input)
            .follow_links(true)
            .sort_by_file_name()
            .into_iter()
            .filter_entry(|e| {
                let hidden = e.depth() > 0 && e.file_name().to_string_lossy().starts_with('.');
                let excluded = exclude
                    .as_ref()
                    .is_some_and(|x| e.path().canonicalize().is_ok_and(|p| &p == x));
                !hidden && !excluded
            });
        for entry in walker {
            let entry = entry.map_err(|e| super::BatchError::Input {
                path: input.clone(),
                message: e.to_string(),
            })?;
            let p = entry.path();
            if entry.file_type().is_file() && (is_mcap(p) || is_fits(p)) {
                scan_file(p, &mut inv);
            }
        }
    }
    Ok(inv)
}

/// A calibration set: the calibrations of one night and setup taken together, and the
/// PIEZOTF nearest to them.
#[derive(Debug, Clone)]
pub struct CalibSet {
    /// Its name, unique in its night: its first exposure's time, rate and a hash of its setup
    /// (`set_210000_909Hz_3fa2c1`).
    pub id: String,
    /// Night.
    pub night: String,
    /// Setup.
    pub setup: Setup,
    /// Its exposures (indices into [`Plan::exposures`]), by role.
    pub members: Vec<usize>,
    /// The PIEZOTF used for its piezo model.
    pub piezo: Option<usize>,
    /// What it lacks to be complete (empty: `calibrate` can run).
    pub missing: Vec<String>,
}

impl CalibSet {
    /// It has every role `calibrate` needs.
    pub fn complete(&self) -> bool {
        self.missing.is_empty()
    }
}

/// What the batch does with one observation.
#[derive(Debug, Clone)]
pub struct Observation {
    /// The exposure (index into [`Plan::exposures`]).
    pub exposure: usize,
    /// Its calibration set (index into [`Plan::sets`]), or why there is none.
    pub set: Result<usize, String>,
    /// The SKY exposure nearest in time of the same setup and night (its background).
    pub sky: Option<usize>,
}

/// The batch's work, decided from the headers alone.
#[derive(Debug, Clone, Default)]
pub struct Plan {
    /// Every exposure found (duplicates included).
    pub exposures: Vec<ExposureMeta>,
    /// Files that could not be read.
    pub unreadable: Vec<Unreadable>,
    /// Files left out on purpose.
    pub ignored: Vec<(PathBuf, String)>,
    /// Calibration sets.
    pub sets: Vec<CalibSet>,
    /// Observations.
    pub observations: Vec<Observation>,
    /// Exposures that are not reduced and why (duplicates, SKY, types the batch does not use);
    /// calibration members and observations are not listed here.
    pub not_reduced: Vec<(usize, String)>,
}

/// What `calibrate` needs in a set.
fn missing_roles(roles: &[Role]) -> Vec<String> {
    let mut missing = vec![];
    if !roles.contains(&Role::Dark) {
        missing.push("DARK".to_string());
    }
    for b in 1..=N_TEL {
        if !roles.contains(&Role::Flat(b)) {
            missing.push(format!("FLAT beam {b}"));
        }
    }
    for &(i, j) in BASELINES.iter() {
        if !roles.contains(&Role::Pair(i + 1, j + 1)) {
            missing.push(format!("P2VM pair {}{}", i + 1, j + 1));
        }
    }
    missing
}

/// Group the inventory into calibration sets and observations.
///
/// Calibrations of one night and setup are taken in time order into one set until a role comes
/// back (a second DARK starts a second set): a night calibrated twice has two sets. Each set
/// takes the PIEZOTF of its night and setup nearest in time. An observation takes the complete
/// set of its night and setup nearest in time (none: the reason), and the nearest SKY.
pub fn plan(inv: Inventory) -> Plan {
    let Inventory {
        mut exposures,
        unreadable,
        ignored,
    } = inv;
    let mut not_reduced = vec![];
    // An exposure that is the same as an earlier one of its name (the same file given twice,
    // or copied into two folders: same role, frames, start and setup) is a duplicate.
    // Different exposures that share a name (files written without their own ARCFILE) are all
    // kept, each identity suffixed with a hash of its place, so that batches given the inputs
    // in another order name them alike.
    let mut by_name: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    let mut unique = vec![];
    for i in 0..exposures.len() {
        let same = |a: &ExposureMeta, b: &ExposureMeta| {
            a.role == b.role && a.n_frames == b.n_frames && a.start == b.start && a.setup == b.setup
        };
        let name = exposures[i].identity.clone();
        let earlier = by_name.entry(name.clone()).or_default();
        if let Some(&first) = earlier
            .iter()
            .find(|&&k| same(&exposures[k], &exposures[i]))
        {
            not_reduced.push((
                i,
                format!("a duplicate of {} ({name})", exposures[first].source),
            ));
            continue;
        }
        earlier.push(i);
        unique.push(i);
    }
    for members in by_name.values().filter(|m| m.len() > 1) {
        for &i in members {
            let e = &exposures[i];
            let place = e
                .source
                .path
                .canonicalize()
                .unwrap_or_else(|_| e.source.path.clone());
            let h = blake3::hash(format!("{}#{:?}", place.display(), e.source.exposure).as_bytes());
            exposures[i].identity =
                crate::io::identity::file_safe(&format!("{}_{}", e.identity, &h.to_hex()[..8]));
        }
    }
    let by_time = |list: &mut Vec<usize>| {
        list.sort_by(|&a, &b| {
            exposures[a]
                .start
                .cmp(&exposures[b].start)
                .then_with(|| exposures[a].identity.cmp(&exposures[b].identity))
        })
    };
    // Calibrations and PIEZOTFs per (night, setup).
    let mut groups: BTreeMap<(String, Setup), (Vec<usize>, Vec<usize>)> = BTreeMap::new();
    let mut objects = vec![];
    let mut skies = vec![];
    for &i in &unique {
        let e = &exposures[i];
        let key = (e.night.clone(), e.setup.clone());
        match e.role {
            BatchRole::Calibration(_) => groups.entry(key).or_default().0.push(i),
            BatchRole::Piezo => groups.entry(key).or_default().1.push(i),
            BatchRole::Object => objects.push(i),
            BatchRole::Sky => skies.push(i),
            BatchRole::Other => not_reduced.push((
                i,
                format!(
                    "ESO DPR TYPE = {}: not reduced by batch",
                    e.dpr_type.map_or("(none)", |t| t.as_str())
                ),
            )),
        }
    }
    let mut sets: Vec<CalibSet> = vec![];
    for ((night, setup), (mut cals, piezos)) in groups {
        by_time(&mut cals);
        let mut chunks: Vec<Vec<usize>> = vec![];
        for i in cals {
            let BatchRole::Calibration(role) = exposures[i].role else {
                continue;
            };
            let repeat = chunks.last().is_some_and(|c| {
                c.iter()
                    .any(|&m| exposures[m].role == BatchRole::Calibration(role))
            });
            match chunks.last_mut() {
                Some(c) if !repeat => c.push(i),
                _ => chunks.push(vec![i]),
            }
        }
        if chunks.is_empty() && !piezos.is_empty() {
            // PIEZOTFs alone still give piezo models (used with --p2vm).
            chunks.push(vec![]);
        }
        for members in chunks {
            let first = members.first().or(piezos.first()).copied();
            let time = first
                .and_then(|f| exposures[f].start)
                .map_or("nostart".into(), |t| t.format("%H%M%S").to_string());
            let roles: Vec<Role> = members
                .iter()
                .filter_map(|&m| match exposures[m].role {
                    BatchRole::Calibration(r) => Some(r),
                    _ => None,
                })
                .collect();
            let piezo = first.and_then(|f| {
                piezos.iter().copied().min_by(|&a, &b| {
                    exposures[a]
                        .seconds_to(&exposures[f])
                        .total_cmp(&exposures[b].seconds_to(&exposures[f]))
                })
            });
            sets.push(CalibSet {
                // Named by what it is (its first exposure's time, its setup), not by a count,
                // so that another input of the night does not rename it.
                id: format!(
                    "set_{time}_{}Hz_{}",
                    setup.rate_hz,
                    &blake3::hash(format!("{setup:?}").as_bytes()).to_hex()[..6]
                ),
                night: night.clone(),
                setup: setup.clone(),
                missing: missing_roles(&roles),
                members,
                piezo,
            });
        }
    }
    by_time(&mut objects);
    let observations = objects
        .into_iter()
        .map(|i| {
            let e = &exposures[i];
            let candidates: Vec<usize> = (0..sets.len())
                .filter(|&s| sets[s].night == e.night && sets[s].setup == e.setup)
                .collect();
            let nearest = candidates
                .iter()
                .copied()
                .filter(|&s| sets[s].complete() && sets[s].piezo.is_some())
                .min_by(|&a, &b| {
                    let d = |s: usize| exposures[sets[s].members[0]].seconds_to(e);
                    d(a).total_cmp(&d(b)).then(a.cmp(&b))
                });
            let set = nearest.ok_or_else(|| {
                if candidates.is_empty() {
                    format!(
                        "no calibration set of its setup ({}) in the night of {}",
                        e.setup, e.night
                    )
                } else {
                    let why: Vec<String> = candidates
                        .iter()
                        .map(|&s| {
                            let mut lacks = sets[s].missing.clone();
                            if sets[s].piezo.is_none() {
                                lacks.push("PIEZOTF".into());
                            }
                            format!("{} lacks {}", sets[s].id, lacks.join(", "))
                        })
                        .collect();
                    format!(
                        "no complete calibration set of its setup in the night of {}: {}",
                        e.night,
                        why.join("; ")
                    )
                }
            });
            let sky = skies
                .iter()
                .copied()
                .filter(|&s| exposures[s].night == e.night && exposures[s].setup == e.setup)
                .min_by(|&a, &b| {
                    exposures[a]
                        .seconds_to(e)
                        .total_cmp(&exposures[b].seconds_to(e))
                        .then(a.cmp(&b))
                });
            Observation {
                exposure: i,
                set,
                sky,
            }
        })
        .collect();
    for s in skies {
        not_reduced.push((
            s,
            "a SKY: the background of the observations near it".into(),
        ));
    }
    not_reduced.sort_by_key(|&(i, _)| i);
    Plan {
        exposures,
        unreadable,
        ignored,
        sets,
        observations,
        not_reduced,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::UtcTime;

    fn meta(path: &str, identity: &str, role: BatchRole, n_frames: usize, t: i64) -> ExposureMeta {
        ExposureMeta {
            source: ExposureSource {
                path: path.into(),
                exposure: None,
            },
            identity: identity.into(),
            night: "2026-12-13".into(),
            dpr_type: None,
            role,
            setup: Setup {
                rate_hz: 909,
                channels: 6,
                polarization: "COMBINED".into(),
                nx: 1,
                stations: String::new(),
            },
            start: Some(UtcTime(UtcTime::DEFAULT_START.0 + t * 1_000_000_000)),
            n_frames,
            duration_s: n_frames as f64 / 909.0,
            target: None,
        }
    }

    /// The same exposure twice is a duplicate (of the first, or of a later namesake); different
    /// exposures sharing a name are all kept, named by their place whatever the order.
    #[test]
    fn duplicates_and_namesakes() {
        let a = meta("a/obs.fits", "GRAVI.X", BatchRole::Object, 900, 0);
        let b = meta("b/obs.fits", "GRAVI.X", BatchRole::Object, 1800, 0);
        let dup_a = meta("c/obs.fits", "GRAVI.X", BatchRole::Object, 900, 0);
        let dup_b = meta("d/obs.fits", "GRAVI.X", BatchRole::Object, 1800, 0);
        let dark = meta(
            "e/dark.fits",
            "GRAVI.X",
            BatchRole::Calibration(Role::Dark),
            900,
            0,
        );
        let alone = meta("f/one.fits", "GRAVI.Y", BatchRole::Object, 900, 0);
        let p = plan(Inventory {
            exposures: vec![a.clone(), b.clone(), dup_a, dup_b, dark, alone],
            ..Inventory::default()
        });
        let ids: Vec<&str> = p.exposures.iter().map(|e| e.identity.as_str()).collect();
        for k in [0, 1, 4] {
            assert!(
                ids[k].starts_with("GRAVI.X_") && ids[k].len() == "GRAVI.X_".len() + 8,
                "{ids:?}"
            );
        }
        assert!(
            ids[0] != ids[1] && ids[1] != ids[4] && ids[0] != ids[4],
            "{ids:?}"
        );
        assert_eq!(ids[5], "GRAVI.Y", "a name of its own is kept as it is");
        let dups: Vec<usize> = p.not_reduced.iter().map(|(i, _)| *i).collect();
        assert_eq!(dups, [2, 3], "{:?}", p.not_reduced);
        assert!(p.not_reduced[0].1.contains("a duplicate of a/obs.fits"));
        assert!(p.not_reduced[1].1.contains("a duplicate of b/obs.fits"));
        assert_eq!(p.observations.len(), 3);
        // The order of the inputs does not change the names.
        let q = plan(Inventory {
            exposures: vec![b, a],
            ..Inventory::default()
        });
        assert_eq!(q.exposures[0].identity, ids[1]);
        assert_eq!(q.exposures[1].identity, ids[0]);
        // No complete set: the observations say why.
        for o in &p.observations {
            let why = o.set.as_ref().unwrap_err();
            assert!(why.contains("set_"), "{why}");
            assert!(why.contains("lacks FLAT beam 1"), "{why}");
        }
    }

    /// A night calibrated twice has two sets; each observation takes the nearer complete one.
    #[test]
    fn the_nearest_complete_set() {
        let mut exposures = vec![];
        for (base, t0) in [("early", 0), ("late", 20_000)] {
            let mut roles = vec![Role::Dark, Role::Wave];
            roles.extend((1..=4).map(Role::Flat));
            roles.extend(BASELINES.iter().map(|&(i, j)| Role::Pair(i + 1, j + 1)));
            for (k, r) in roles.into_iter().enumerate() {
                exposures.push(meta(
                    &format!("{base}{k}.fits"),
                    &format!("{base}{k}"),
                    BatchRole::Calibration(r),
                    100,
                    t0 + k as i64,
                ));
            }
            exposures.push(meta(
                &format!("{base}-pz.fits"),
                &format!("{base}-pz"),
                BatchRole::Piezo,
                100,
                t0 + 50,
            ));
        }
        exposures.push(meta("o1.fits", "o1", BatchRole::Object, 100, 5_000));
        exposures.push(meta("o2.fits", "o2", BatchRole::Object, 100, 15_000));
        let p = plan(Inventory {
            exposures,
            ..Inventory::default()
        });
        assert_eq!(p.sets.len(), 2);
        assert!(p.sets.iter().all(CalibSet::complete));
        let set_of = |id: &str| {
            let o = p
                .observations
                .iter()
                .find(|o| p.exposures[o.exposure].identity == id)
                .unwrap();
            p.sets[*o.set.as_ref().unwrap()].members[0]
        };
        assert_eq!(p.exposures[set_of("o1")].identity, "early0");
        assert_eq!(p.exposures[set_of("o2")].identity, "late0");
        assert_eq!(p.exposures[p.sets[1].piezo.unwrap()].identity, "late-pz");
    }
}
