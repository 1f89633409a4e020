//! Plain tables of baseline phases (DESIGN.md §10 "fit-atmosphere"): a `time` column (s) and one
//! column per baseline, either `12`…`34` (POL phase, rad) or replay's `pol_12`…`pol_34` (µm,
//! converted to rad at λ0), with optional `var_12`…`var_34` (measurement-noise variance, rad²).
//!
//! CSV is read by a small hand parser (comma-separated, one header line, `#` comment lines and
//! blank lines skipped, empty cells and `nan` read as NaN). Parquet (`.parquet`/`.pq`, e.g.
//! replay's `pol.parquet` with `time`, `pol_*`, `res_*` and maybe `var_*`) is read through
//! [`crate::io::columnar::read_table`] (DESIGN.md §7) when the crate is built with the `parquet`
//! feature; integer columns are converted to f64, other columns are ignored unless needed.

use crate::geometry::{BASELINE_NAMES, N_BASE};
use crate::io::columnar::{self, ColumnValues, TableFormat};
use std::path::{Path, PathBuf};

/// Why a table cannot be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TableError {
    /// The file cannot be read or parsed.
    #[error("{file}: {message}")]
    File {
        /// The file.
        file: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A required column is missing.
    #[error("{file}: no column `{column}` (need `time` and baselines 12,13,14,23,24,34 or pol_12…pol_34)")]
    MissingColumn {
        /// The file.
        file: PathBuf,
        /// The column.
        column: String,
    },
}

/// Baseline phases read from a table.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineTable {
    /// `time` (s).
    pub time_s: Vec<f64>,
    /// Phase per baseline (rad), canonical order 12, 13, 14, 23, 24, 34.
    pub phase_rad: [Vec<f64>; N_BASE],
    /// `var_12`…: measurement-noise variance per sample (rad²), when all six are present.
    pub noise_var: Option<[Vec<f64>; N_BASE]>,
    /// Column names the phases came from (`12` or `pol_12`…).
    pub columns: [String; N_BASE],
    /// True for replay's layout (µm converted to rad).
    pub from_um: bool,
}

/// Reads `path` (CSV, or Parquet by its extension `.parquet`/`.pq`). `lambda0_um` converts
/// replay's `pol_*` columns (µm) to rad.
///
/// # Errors
/// [`TableError::File`] for unreadable, corrupt or (without the `parquet` feature) Parquet files,
/// malformed CSV cells (with line and column), non-numeric Parquet columns that are needed;
/// [`TableError::MissingColumn`] naming the first missing column.
pub fn read_baseline_table(path: &Path, lambda0_um: f64) -> Result<BaselineTable, TableError> {
    let err = |message: String| TableError::File {
        file: path.into(),
        message,
    };
    if TableFormat::from_path(path) == Some(TableFormat::Parquet) {
        let table = columnar::read_table(path).map_err(|e| err(e.reason()))?;
        let names: Vec<String> = table.iter().map(|(n, _)| n.clone()).collect();
        return assemble(path, &names, lambda0_um, |i| {
            let (name, values) = &table[i];
            match values {
                ColumnValues::F64(v) => Ok(v.clone()),
                ColumnValues::I64(v) => Ok(v.iter().map(|&x| x as f64).collect()),
                ColumnValues::Bool(_) | ColumnValues::Str(_) => {
                    Err(err(format!("column `{name}` is not numeric")))
                }
            }
        });
    }
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let (_, head) = lines.next().ok_or_else(|| err("empty file".into()))?;
    let names: Vec<String> = head
        .split(',')
        .map(|s| s.trim().trim_matches('"').to_string())
        .collect();
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for (ln, line) in lines {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != names.len() {
            return Err(err(format!(
                "line {}: {} cells, the header has {}",
                ln + 1,
                cells.len(),
                names.len()
            )));
        }
        for (c, cell) in cells.iter().enumerate() {
            let s = cell.trim().trim_matches('"');
            let v = if s.is_empty() || s.eq_ignore_ascii_case("nan") {
                f64::NAN
            } else {
                s.parse::<f64>().map_err(|_| {
                    err(format!(
                        "line {}, column `{}`: `{s}` is not a number",
                        ln + 1,
                        names[c]
                    ))
                })?
            };
            cols[c].push(v);
        }
    }
    assemble(path, &names, lambda0_um, |i| Ok(cols[i].clone()))
}

/// Picks `time`, the six baselines and the optional `var_*` columns out of the named columns;
/// `column(i)` gives the values of column `i` as f64.
fn assemble(
    path: &Path,
    names: &[String],
    lambda0_um: f64,
    column: impl Fn(usize) -> Result<Vec<f64>, TableError>,
) -> Result<BaselineTable, TableError> {
    let find = |n: &str| names.iter().position(|x| x == n);
    let missing = |column: String| TableError::MissingColumn {
        file: path.into(),
        column,
    };
    let time_s = column(find("time").ok_or_else(|| missing("time".into()))?)?;
    let from_um = find("12").is_none() && find("pol_12").is_some();
    let scale = if from_um {
        2.0 * std::f64::consts::PI / lambda0_um
    } else {
        1.0
    };
    let mut phase_rad: [Vec<f64>; N_BASE] = Default::default();
    let mut columns: [String; N_BASE] = Default::default();
    for (b, name) in BASELINE_NAMES.iter().enumerate() {
        let col = if from_um {
            format!("pol_{name}")
        } else {
            name.to_string()
        };
        let i = find(&col).ok_or_else(|| missing(col.clone()))?;
        phase_rad[b] = column(i)?.iter().map(|x| x * scale).collect();
        columns[b] = col;
    }
    let var_cols: Vec<Option<usize>> = BASELINE_NAMES
        .iter()
        .map(|n| find(&format!("var_{n}")))
        .collect();
    let noise_var = if var_cols.iter().all(Option::is_some) {
        let mut v: [Vec<f64>; N_BASE] = Default::default();
        for (b, i) in var_cols.iter().enumerate() {
            v[b] = column(i.unwrap_or(0))?;
        }
        Some(v)
    } else {
        None
    };
    Ok(BaselineTable {
        time_s,
        phase_rad,
        noise_var,
        columns,
        from_um,
    })
}

/// Writes a table in the layout [`read_baseline_table`] reads (`time`, `12`…`34` in rad, and
/// `var_12`… when given).
pub fn write_baseline_csv(
    path: &Path,
    time_s: &[f64],
    phase_rad: &[Vec<f64>; N_BASE],
    noise_var: Option<&[Vec<f64>; N_BASE]>,
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut s = String::from("time");
    for n in BASELINE_NAMES {
        let _ = write!(s, ",{n}");
    }
    if noise_var.is_some() {
        for n in BASELINE_NAMES {
            let _ = write!(s, ",var_{n}");
        }
    }
    s.push('\n');
    for (k, t) in time_s.iter().enumerate() {
        let _ = write!(s, "{t:.9}");
        for p in phase_rad {
            let _ = write!(s, ",{:e}", p[k]);
        }
        if let Some(v) = noise_var {
            for p in v {
                let _ = write!(s, ",{:e}", p[k]);
            }
        }
        s.push('\n');
    }
    super::atomic::write_bytes(path, s.as_bytes(), true).map_err(std::io::Error::other)
}
