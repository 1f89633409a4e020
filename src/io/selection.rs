//! Which exposures a command works on: `--exposure` over night logs, and the inputs a list of
//! files and night logs expands to (issue #15 "Night logs everywhere").
//!
//! A night log holds a whole night; FITS recordings hold one exposure each. Commands that
//! combine exposures (`calibrate`, `info`, `extract`) take a selection of several; commands that
//! reduce one (`identify-piezo`, `replay`, `fit-atmosphere`) take a selection that names exactly
//! one, and a wider one is an error that points to `gravity-ft batch`, the command for many.

use super::mcap::NightLog;
use super::recording::{DprType, IoError};
use super::{fits, is_mcap, Recording};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// `--exposure`: indices (`3`, `0-11`, `1,4,7-9`, 0-based) or a DPR TYPE (`type=P2VM`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ExposureSelection {
    /// These exposures, ascending, each once.
    Indices(Vec<usize>),
    /// Every exposure with this `ESO DPR TYPE` (the first word: `OBJECT,SINGLE` is `OBJECT`).
    Type(DprType),
}

/// A range written `a-b` larger than this is a typo, not a night (a night has tens of
/// exposures); refusing it keeps a `0-4000000000` from becoming a 32 GB list.
const MAX_RANGE: usize = 100_000;

impl FromStr for ExposureSelection {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if let Some(t) = s.strip_prefix("type=").or_else(|| s.strip_prefix("TYPE=")) {
            return DprType::parse(t)
                .map(ExposureSelection::Type)
                .ok_or_else(|| {
                    format!(
                        "unknown DPR TYPE {t:?} (one of {})",
                        DprType::ALL.map(DprType::as_str).join(", ")
                    )
                });
        }
        let number = |x: &str| {
            x.trim().parse::<usize>().map_err(|_| {
                format!(
                    "{s:?} is not an exposure selection: give an index (3), a list or range \
                     (1,4,7-9), or a type (type=P2VM)"
                )
            })
        };
        let mut v = vec![];
        for part in s.split(',') {
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b) = (number(a)?, number(b)?);
                    if b < a {
                        return Err(format!("range {part:?} runs backwards"));
                    }
                    if b - a >= MAX_RANGE {
                        return Err(format!("range {part:?} is longer than {MAX_RANGE}"));
                    }
                    v.extend(a..=b);
                }
                None => v.push(number(part)?),
            }
        }
        v.sort_unstable();
        v.dedup();
        Ok(ExposureSelection::Indices(v))
    }
}

impl fmt::Display for ExposureSelection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExposureSelection::Type(t) => write!(f, "type={t}"),
            ExposureSelection::Indices(v) => {
                // Runs of consecutive indices written as ranges, as a user would.
                let mut parts = vec![];
                let mut i = 0;
                while i < v.len() {
                    let mut j = i;
                    while j + 1 < v.len() && v[j + 1] == v[j] + 1 {
                        j += 1;
                    }
                    parts.push(if j > i {
                        format!("{}-{}", v[i], v[j])
                    } else {
                        v[i].to_string()
                    });
                    i = j + 1;
                }
                f.write_str(&parts.join(","))
            }
        }
    }
}

impl ExposureSelection {
    /// The indices this selects among a night's exposures, whose DPR TYPEs are `types`.
    ///
    /// # Errors
    /// An index beyond the night (naming `path` and the night's size).
    pub fn resolve(&self, path: &Path, types: &[Option<DprType>]) -> Result<Vec<usize>, IoError> {
        let n = types.len();
        match self {
            ExposureSelection::Type(t) => Ok((0..n).filter(|&i| types[i] == Some(*t)).collect()),
            ExposureSelection::Indices(v) => {
                if let Some(&i) = v.iter().find(|&&i| i >= n) {
                    return Err(IoError::File {
                        file: path.into(),
                        message: format!(
                            "exposure {i} requested, the night log has {n} (0 to {})",
                            n.saturating_sub(1)
                        ),
                    });
                }
                Ok(v.clone())
            }
        }
    }
}

/// One exposure: a FITS recording, or exposure `k` of a night log.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ExposureSource {
    /// The file.
    pub path: PathBuf,
    /// The exposure of a night log (0-based); `None` for a FITS recording.
    pub exposure: Option<usize>,
}

impl fmt::Display for ExposureSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.exposure {
            Some(k) => write!(f, "{} exposure {k}", self.path.display()),
            None => write!(f, "{}", self.path.display()),
        }
    }
}

impl ExposureSource {
    /// Open it.
    ///
    /// # Errors
    /// As [`super::open_recording`].
    pub fn open(&self) -> Result<Box<dyn Recording>, IoError> {
        super::open_recording(&self.path, self.exposure)
    }
}

/// The one exposure a command that reduces one exposure works on: `None` for a FITS file (a
/// selection is then an error), the selected index of a night log (a selection naming none
/// or several is an error pointing to `batch`; without a selection a night of one exposure is
/// that exposure).
///
/// # Errors
/// Unreadable night log, a selection that names no or several exposures.
pub fn select_one(
    path: &Path,
    selection: Option<&ExposureSelection>,
) -> Result<Option<usize>, IoError> {
    let err = |message: String| IoError::File {
        file: path.into(),
        message,
    };
    if !is_mcap(path) {
        return match selection {
            None => Ok(None),
            Some(s) => Err(err(format!(
                "--exposure {s} is for night logs (.mcap); a FITS recording is one exposure"
            ))),
        };
    }
    let night = NightLog::open(path)?;
    let types: Vec<Option<DprType>> = night.exposures().iter().map(|e| e.dpr_type).collect();
    let n = types.len();
    let Some(selection) = selection else {
        return match n {
            1 => Ok(Some(0)),
            _ => Err(err(format!(
                "the night log has {n} exposures: choose one with --exposure \
                 (`gravity-ft info` lists them; `gravity-ft batch` reduces them all)"
            ))),
        };
    };
    let chosen = selection.resolve(path, &types)?;
    match chosen.as_slice() {
        [i] => Ok(Some(*i)),
        [] => Err(err(format!("--exposure {selection} selects no exposure"))),
        more => Err(err(format!(
            "--exposure {selection} selects {} exposures ({}); this command reduces one: \
             choose one, or run `gravity-ft batch`",
            more.len(),
            ExposureSelection::Indices(more.to_vec())
        ))),
    }
}

/// The exposures that `paths` and `selection` name, in the order given: every exposure of a
/// night log (or those selected), every FITS recording (with `type=…`, those of that type;
/// with indices, an error: a FITS file is one exposure).
///
/// # Errors
/// An unreadable night log or FITS header, an index beyond a night.
pub fn expand(
    paths: &[PathBuf],
    selection: Option<&ExposureSelection>,
) -> Result<Vec<ExposureSource>, IoError> {
    let mut out = vec![];
    for path in paths {
        if is_mcap(path) {
            let night = NightLog::open(path)?;
            let types: Vec<Option<DprType>> =
                night.exposures().iter().map(|e| e.dpr_type).collect();
            let chosen = match selection {
                Some(s) => s.resolve(path, &types)?,
                None => (0..types.len()).collect(),
            };
            out.extend(chosen.into_iter().map(|k| ExposureSource {
                path: path.clone(),
                exposure: Some(k),
            }));
        } else {
            match selection {
                None => {}
                Some(ExposureSelection::Type(t)) => {
                    let h = fits::read_primary_header(path)?;
                    if h.dpr_type() != Some(*t) {
                        continue;
                    }
                }
                Some(s @ ExposureSelection::Indices(_)) => {
                    return Err(IoError::File {
                        file: path.clone(),
                        message: format!(
                            "--exposure {s} is for night logs (.mcap); a FITS recording is one \
                             exposure"
                        ),
                    })
                }
            }
            out.push(ExposureSource {
                path: path.clone(),
                exposure: None,
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> ExposureSelection {
        s.parse().unwrap()
    }

    #[test]
    fn indices_lists_and_ranges() {
        assert_eq!(parse("3"), ExposureSelection::Indices(vec![3]));
        assert_eq!(
            parse("7-9,1, 4,8"),
            ExposureSelection::Indices(vec![1, 4, 7, 8, 9])
        );
        assert_eq!(parse("0-11").to_string(), "0-11");
        assert_eq!(parse("1,2,3,5,7-8").to_string(), "1-3,5,7-8");
        assert_eq!(parse("type=P2VM"), ExposureSelection::Type(DprType::P2vm));
        assert_eq!(
            parse("type=object,single"),
            ExposureSelection::Type(DprType::Object)
        );
        assert_eq!(parse("type=SKY").to_string(), "type=SKY");
        for bad in [
            "",
            "a",
            "3-1",
            "1-",
            "-2",
            "type=LAMP",
            "1;2",
            "0-4000000000",
        ] {
            assert!(bad.parse::<ExposureSelection>().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn resolution_against_a_night() {
        let types = [
            Some(DprType::Dark),
            Some(DprType::P2vm),
            None,
            Some(DprType::P2vm),
        ];
        let p = Path::new("n.mcap");
        assert_eq!(parse("type=P2VM").resolve(p, &types).unwrap(), [1, 3]);
        assert!(parse("type=OBJECT").resolve(p, &types).unwrap().is_empty());
        assert_eq!(parse("0,2").resolve(p, &types).unwrap(), [0, 2]);
        let e = parse("2-4").resolve(p, &types).unwrap_err().to_string();
        assert!(
            e.contains("exposure 4 requested, the night log has 4 (0 to 3)"),
            "{e}"
        );
    }
}
