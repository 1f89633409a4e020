//! Streamed columnar tables: Parquet (default) and CSV (DESIGN.md §7 "Tables: Parquet by default,
//! CSV on request. POL and per-DIT telemetry streamed in row groups", §9 on keeping the table library out of
//! the numerical core).
//!
//! A [`TableWriter`] is made with a fixed schema ([`ColumnSpec`]s) and takes the rows in batches
//! ([`TableWriter::write_batch`]): each batch becomes one Parquet row group (or a run of CSV lines)
//! and is written out at once, so memory does not grow with the number of batches; rows given
//! row-major ([`TableWriter::write_rows`], or [`TableWriter::write_rows_split`] with the float32
//! columns' values apart) fill row groups of 16384 rows. The writer
//! writes a temporary file next to the product and renames it on [`TableWriter::finish`]; a writer
//! dropped unfinished deletes its temporary file, so a half-written product never appears under
//! its name. [`read_table`] reads either format back, choosing it from the extension.
//!
//! Parquet needs the cargo feature `parquet` (the Apache `parquet` crate, without Arrow); without
//! it, Parquet is refused with [`ColumnarError::NoParquet`] and CSV works as before. CSV is written
//! and read by this module in both builds, so it is identical either way:
//!
//! - one header line with the column names (quoted only when they hold `,`, `"` or a line break);
//! - `f64` in Rust's shortest round-trip representation (`{:?}`: `0.1`, `1.0`, `1e-7`), so a value
//!   read back is bit-for-bit the one written and always has a `.` or an exponent; `NaN`, and
//!   `1e999`/`-1e999` for ±∞ (read as ±∞ by every reader; DuckDB's sniffer types a column that
//!   starts with `inf` as text);
//! - `i64` as decimal integers, `bool` as `true`/`false`;
//! - strings always in double quotes (`"` doubled inside), so `"12"` stays a string.
//!
//! Reading CSV, a column's kind is inferred from all its cells: any quoted cell → string; all
//! `true`/`false` → bool; all integers → i64; all numbers (`NaN`, `inf`, empty cells as NaN) → f64;
//! anything else → string. A table with no rows reads as f64 columns.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The container of a table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TableFormat {
    /// Apache Parquet (needs the `parquet` feature).
    Parquet,
    /// Comma-separated values.
    Csv,
}

impl TableFormat {
    /// File extension without the dot: `parquet` or `csv`.
    pub fn extension(self) -> &'static str {
        match self {
            TableFormat::Parquet => "parquet",
            TableFormat::Csv => "csv",
        }
    }

    /// `parquet`/`pq` or `csv` (case-insensitive; a leading dot is allowed), else None.
    pub fn parse(s: &str) -> Option<TableFormat> {
        let s = s.strip_prefix('.').unwrap_or(s);
        if s.eq_ignore_ascii_case("parquet") || s.eq_ignore_ascii_case("pq") {
            Some(TableFormat::Parquet)
        } else if s.eq_ignore_ascii_case("csv") {
            Some(TableFormat::Csv)
        } else {
            None
        }
    }

    /// The format a file name says by its extension.
    pub fn from_path(path: &Path) -> Option<TableFormat> {
        path.extension()
            .and_then(|e| e.to_str())
            .and_then(TableFormat::parse)
    }
}

/// The value type of a column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColumnKind {
    /// 64-bit float (Parquet DOUBLE, Arrow Float64).
    F64,
    /// A float stored in single precision (Parquet FLOAT, Arrow Float32), in half the space: for
    /// quantities recorded in single precision (the OPDC columns, whose values are then kept
    /// exactly) and for measurements whose noise is far above its resolution (replay's
    /// estimators). Given as `f64` ([`ColumnValues::F64`], [`TableWriter::write_rows`]; rounded
    /// to the nearest `f32` when written) or as `f32` ([`TableWriter::write_rows_split`]), and
    /// read back as `f64`.
    F32,
    /// 64-bit signed integer (Parquet INT64, Arrow Int64).
    I64,
    /// Boolean.
    Bool,
    /// UTF-8 string.
    Str,
}

impl ColumnKind {
    fn name(self) -> &'static str {
        match self {
            ColumnKind::F64 => "f64",
            ColumnKind::F32 => "f32",
            ColumnKind::I64 => "i64",
            ColumnKind::Bool => "bool",
            ColumnKind::Str => "str",
        }
    }

    /// The kind of [`ColumnValues`] a column of this kind takes.
    pub fn values_kind(self) -> ColumnKind {
        match self {
            ColumnKind::F32 => ColumnKind::F64,
            k => k,
        }
    }
}

/// Name and kind of one column of a table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnSpec {
    /// Column name (unique within the table).
    pub name: String,
    /// Value type.
    pub kind: ColumnKind,
}

impl ColumnSpec {
    /// An `f64` column.
    pub fn f64(name: impl Into<String>) -> ColumnSpec {
        ColumnSpec {
            name: name.into(),
            kind: ColumnKind::F64,
        }
    }

    /// A float column stored in single precision (see [`ColumnKind::F32`]).
    pub fn f32(name: impl Into<String>) -> ColumnSpec {
        ColumnSpec {
            name: name.into(),
            kind: ColumnKind::F32,
        }
    }

    /// An `i64` column.
    pub fn i64(name: impl Into<String>) -> ColumnSpec {
        ColumnSpec {
            name: name.into(),
            kind: ColumnKind::I64,
        }
    }

    /// A `bool` column.
    pub fn bool(name: impl Into<String>) -> ColumnSpec {
        ColumnSpec {
            name: name.into(),
            kind: ColumnKind::Bool,
        }
    }

    /// A string column.
    pub fn str(name: impl Into<String>) -> ColumnSpec {
        ColumnSpec {
            name: name.into(),
            kind: ColumnKind::Str,
        }
    }
}

/// The values of one column in one batch (or a whole table read back).
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnValues {
    /// `f64` values.
    F64(Vec<f64>),
    /// `i64` values.
    I64(Vec<i64>),
    /// `bool` values.
    Bool(Vec<bool>),
    /// Strings.
    Str(Vec<String>),
}

impl ColumnValues {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            ColumnValues::F64(v) => v.len(),
            ColumnValues::I64(v) => v.len(),
            ColumnValues::Bool(v) => v.len(),
            ColumnValues::Str(v) => v.len(),
        }
    }

    /// True when there is no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The kind of the values.
    pub fn kind(&self) -> ColumnKind {
        match self {
            ColumnValues::F64(_) => ColumnKind::F64,
            ColumnValues::I64(_) => ColumnKind::I64,
            ColumnValues::Bool(_) => ColumnKind::Bool,
            ColumnValues::Str(_) => ColumnKind::Str,
        }
    }

    /// Numeric values as f64 (`i64` converted; None for bool and string columns).
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        match self {
            ColumnValues::F64(v) => Some(v.clone()),
            ColumnValues::I64(v) => Some(v.iter().map(|&x| x as f64).collect()),
            ColumnValues::Bool(_) | ColumnValues::Str(_) => None,
        }
    }
}

/// Why a table cannot be written or read. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ColumnarError {
    /// The product exists and overwriting was not asked for.
    #[error("{file}: exists; use --force to overwrite")]
    Exists {
        /// The file.
        file: PathBuf,
    },
    /// An operating-system error (open, write, rename, read).
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Parquet was asked of a build without the `parquet` feature.
    #[error("{file}: this gravity-ft was built without Parquet support (cargo feature `parquet`); use CSV")]
    NoParquet {
        /// The file.
        file: PathBuf,
    },
    /// The extension names no table format.
    #[error("{file}: unknown table format: the extension must be .parquet or .csv")]
    UnknownFormat {
        /// The file.
        file: PathBuf,
    },
    /// A schema or batch that does not fit: column count, names, order, kinds or lengths.
    #[error("{file}: {message}")]
    Schema {
        /// The file.
        file: PathBuf,
        /// What does not fit.
        message: String,
    },
    /// The Parquet encoder or decoder failed (corrupt or truncated file, unsupported type).
    #[error("{file}: Parquet: {message}")]
    Parquet {
        /// The file.
        file: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A malformed CSV file.
    #[error("{file}: line {line}: {message}")]
    Csv {
        /// The file.
        file: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

impl ColumnarError {
    /// The file the error is about.
    pub fn file(&self) -> &Path {
        match self {
            ColumnarError::Exists { file }
            | ColumnarError::Io { file, .. }
            | ColumnarError::NoParquet { file }
            | ColumnarError::UnknownFormat { file }
            | ColumnarError::Schema { file, .. }
            | ColumnarError::Parquet { file, .. }
            | ColumnarError::Csv { file, .. } => file,
        }
    }

    /// What is wrong, without the file name (for callers that name the file themselves).
    pub fn reason(&self) -> String {
        let full = self.to_string();
        let prefix = format!("{}: ", self.file().display());
        full.strip_prefix(&prefix).unwrap_or(&full).to_string()
    }
}

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

/// Where the rows go.
enum Sink {
    Csv(BufWriter<File>),
    /// Boxed: the Parquet writer is much larger than the CSV one.
    #[cfg(feature = "parquet")]
    Parquet(Box<parquet::ParquetSink>),
}

/// A table written batch by batch (see the module documentation).
pub struct TableWriter {
    path: PathBuf,
    /// The file being written (`io::atomic`): renamed into place by `finish`, removed if the
    /// writer is dropped or fails.
    target: Option<super::atomic::AtomicFile>,
    force: bool,
    columns: Vec<ColumnSpec>,
    /// Values per row of [`TableWriter::write_rows_split`]: doubles (every column but the
    /// float32 ones), singles.
    split_widths: (usize, usize),
    rows: usize,
    /// Key-value metadata of the Parquet file ([`TableWriter::set_metadata`]).
    metadata: Vec<(String, String)>,
    /// None once finished (or after a failed finish, when the temporary file is gone too).
    sink: Option<Sink>,
}

impl std::fmt::Debug for TableWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TableWriter")
            .field("path", &self.path)
            .field("tmp", &self.target.as_ref().map(|t| t.tmp()))
            .field("columns", &self.columns)
            .field("rows", &self.rows)
            .finish()
    }
}

impl TableWriter {
    /// Writes to a temporary file next to `path`; `finish` renames it (atomic). Refuses an
    /// existing `path` unless `force`.
    ///
    /// # Errors
    /// [`ColumnarError::Exists`], [`ColumnarError::NoParquet`] (Parquet without the feature),
    /// [`ColumnarError::Schema`] (no column, an empty or repeated name),
    /// [`ColumnarError::Io`] (the temporary file cannot be created).
    pub fn create(
        path: &Path,
        format: TableFormat,
        columns: Vec<ColumnSpec>,
        force: bool,
    ) -> Result<TableWriter, ColumnarError> {
        let schema_err = |message: String| ColumnarError::Schema {
            file: path.into(),
            message,
        };
        if columns.is_empty() {
            return Err(schema_err("a table needs at least one column".into()));
        }
        for (i, c) in columns.iter().enumerate() {
            if c.name.is_empty() {
                return Err(schema_err(format!("column {i} has an empty name")));
            }
            if columns[..i].iter().any(|d| d.name == c.name) {
                return Err(schema_err(format!("column `{}` appears twice", c.name)));
            }
        }
        if !force && path.exists() {
            return Err(ColumnarError::Exists { file: path.into() });
        }
        #[cfg(not(feature = "parquet"))]
        if format == TableFormat::Parquet {
            return Err(ColumnarError::NoParquet { file: path.into() });
        }
        let target =
            super::atomic::AtomicFile::new(path, force).map_err(|e| ColumnarError::Io {
                file: path.into(),
                source: std::io::Error::other(e.message),
            })?;
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(target.tmp())
            .map_err(|source| ColumnarError::Io {
                file: path.into(),
                source,
            })?;
        let sink = match format {
            TableFormat::Csv => {
                let mut w = BufWriter::new(file);
                let head: Vec<String> = columns.iter().map(|c| csv_name(&c.name)).collect();
                let r = writeln!(w, "{}", head.join(","));
                let sink = Sink::Csv(w);
                if let Err(source) = r {
                    drop(sink);
                    return Err(ColumnarError::Io {
                        file: path.into(),
                        source,
                    });
                }
                sink
            }
            #[cfg(feature = "parquet")]
            TableFormat::Parquet => match parquet::ParquetSink::new(file, &columns) {
                Ok(s) => Sink::Parquet(Box::new(s)),
                Err(message) => {
                    return Err(ColumnarError::Parquet {
                        file: path.into(),
                        message,
                    });
                }
            },
            #[cfg(not(feature = "parquet"))]
            TableFormat::Parquet => {
                drop(file);
                return Err(ColumnarError::NoParquet { file: path.into() });
            }
        };
        let singles = columns.iter().filter(|c| c.kind == ColumnKind::F32).count();
        Ok(TableWriter {
            path: path.into(),
            target: Some(target),
            force,
            split_widths: (columns.len() - singles, singles),
            columns,
            rows: 0,
            metadata: vec![],
            sink: Some(sink),
        })
    }

    /// Key-value pairs for the Parquet file's footer (its key-value metadata, which pyarrow,
    /// polars and DuckDB read): what the table is of (the exposure's identity, DESIGN.md §11
    /// "Products"), which a row-oriented table could only say by repeating it in every row. A
    /// CSV file has no place for them and ignores them. Replaces what was set before; may be
    /// called until [`TableWriter::finish`].
    pub fn set_metadata(&mut self, metadata: Vec<(String, String)>) {
        self.metadata = metadata;
    }

    /// The product's path (where `finish` puts the table).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The column specs.
    pub fn columns(&self) -> &[ColumnSpec] {
        &self.columns
    }

    /// One batch = one Parquet row group (or CSV rows). Checks count, order, kinds and equal
    /// lengths of the columns against the specs. An empty batch writes nothing (no row group).
    ///
    /// # Errors
    /// [`ColumnarError::Schema`] for a batch that does not fit (nothing is written then);
    /// [`ColumnarError::Io`] / [`ColumnarError::Parquet`] when writing fails.
    pub fn write_batch(&mut self, columns: &[ColumnValues]) -> Result<(), ColumnarError> {
        let schema_err = |message: String| ColumnarError::Schema {
            file: self.path.clone(),
            message,
        };
        if columns.len() != self.columns.len() {
            return Err(schema_err(format!(
                "batch has {} columns, the table has {}",
                columns.len(),
                self.columns.len()
            )));
        }
        for (spec, values) in self.columns.iter().zip(columns) {
            if values.kind() != spec.kind.values_kind() {
                return Err(schema_err(format!(
                    "column `{}` is {}, the batch gives {}",
                    spec.name,
                    spec.kind.name(),
                    values.kind().name()
                )));
            }
        }
        let n = columns[0].len();
        if let Some((spec, values)) = self.columns.iter().zip(columns).find(|(_, v)| v.len() != n) {
            return Err(schema_err(format!(
                "column `{}` has {} values in this batch, column `{}` has {n}",
                spec.name,
                values.len(),
                self.columns[0].name
            )));
        }
        if n == 0 {
            return Ok(());
        }
        self.write_to_sink(
            n,
            |w, specs| write_csv_rows(w, specs, columns, n),
            #[cfg(feature = "parquet")]
            |p, specs| p.write_batch(specs, columns),
        )
    }

    /// Rows given row-major: `rows` holds the values of `n` rows, `columns` values each, all as
    /// `f64` (an I64 column must hold integers, exact up to 2⁵³; a Bool column 0 or 1). For
    /// tables built a row at a time (replay's per-DIT tables give their rows to
    /// [`write_rows_split`](Self::write_rows_split), which this calls after copying the float32
    /// columns' values apart). Unlike
    /// [`write_batch`](Self::write_batch), the rows are not a row group of their own: they are
    /// appended to the one being filled, which is written every 16384 rows (and by
    /// [`finish`](Self::finish)), so small chunks of rows can be handed over as they are made.
    ///
    /// # Errors
    /// [`ColumnarError::Schema`] for a table with a string column or a length that is not a
    /// whole number of rows; [`ColumnarError::Io`] / [`ColumnarError::Parquet`] when writing
    /// fails.
    pub fn write_rows(&mut self, rows: &[f64]) -> Result<(), ColumnarError> {
        self.row_major_check()?;
        let w = self.columns.len();
        if !rows.len().is_multiple_of(w) {
            return Err(self.schema_err(format!(
                "{} values are not a whole number of rows of {w} columns",
                rows.len()
            )));
        }
        // The float32 columns' values go apart, as `write_rows_split` takes them.
        let (mut doubles, mut singles) = (Vec::new(), Vec::new());
        for row in rows.chunks_exact(w) {
            for (c, &x) in self.columns.iter().zip(row) {
                match c.kind {
                    ColumnKind::F32 => singles.push(x as f32),
                    _ => doubles.push(x),
                }
            }
        }
        self.write_rows_split(&doubles, &singles)
    }

    /// Rows given row-major in two arrays, as [`write_rows`](Self::write_rows) takes them in
    /// one: `singles` holds the values of the float32 columns, `doubles` those of the others
    /// (each array in the order of its columns in the table, a row after the other). A table
    /// built a row at a time then stores each float32 value once, in four bytes, from the
    /// start: replay's telemetry is 90 such columns of 151.
    ///
    /// # Errors
    /// As [`write_rows`](Self::write_rows), and [`ColumnarError::Schema`] when the two arrays
    /// do not hold the same number of rows.
    pub fn write_rows_split(
        &mut self,
        doubles: &[f64],
        singles: &[f32],
    ) -> Result<(), ColumnarError> {
        self.row_major_check()?;
        let (w64, w32) = self.split_widths;
        // A table has at least one column, so one of the widths is not 0.
        let n = doubles
            .len()
            .checked_div(w64)
            .unwrap_or_else(|| singles.len() / w32);
        if doubles.len() != n * w64 || singles.len() != n * w32 {
            return Err(self.schema_err(format!(
                "{} double and {} single-precision values are not the same whole number of \
                 rows of {w64} and {w32} columns",
                doubles.len(),
                singles.len()
            )));
        }
        if n == 0 {
            return Ok(());
        }
        self.write_to_sink(
            n,
            |w, specs| write_csv_row_major(w, specs, doubles, singles),
            #[cfg(feature = "parquet")]
            |p, specs| p.write_rows(specs, doubles, singles, n),
        )
    }

    /// Values per row of [`write_rows_split`](Self::write_rows_split): doubles, singles.
    pub fn split_widths(&self) -> (usize, usize) {
        self.split_widths
    }

    fn schema_err(&self, message: String) -> ColumnarError {
        ColumnarError::Schema {
            file: self.path.clone(),
            message,
        }
    }

    /// A row-major table has no string column.
    fn row_major_check(&self) -> Result<(), ColumnarError> {
        match self.columns.iter().find(|c| c.kind == ColumnKind::Str) {
            Some(c) => Err(self.schema_err(format!(
                "column `{}` is a string: the table cannot be written row-major",
                c.name
            ))),
            None => Ok(()),
        }
    }

    /// `n` rows to whichever sink the table has, with the errors naming the file.
    fn write_to_sink(
        &mut self,
        n: usize,
        csv: impl FnOnce(&mut BufWriter<File>, &[ColumnSpec]) -> std::io::Result<()>,
        #[cfg(feature = "parquet")] parquet: impl FnOnce(
            &mut parquet::ParquetSink,
            &[ColumnSpec],
        ) -> Result<(), String>,
    ) -> Result<(), ColumnarError> {
        let file = self.path.clone();
        match self.sink.as_mut() {
            None => {
                return Err(ColumnarError::Schema {
                    file,
                    message: "the table is already finished".into(),
                })
            }
            Some(Sink::Csv(w)) => {
                csv(w, &self.columns).map_err(|source| ColumnarError::Io { file, source })?
            }
            #[cfg(feature = "parquet")]
            Some(Sink::Parquet(p)) => parquet(p, &self.columns)
                .map_err(|message| ColumnarError::Parquet { file, message })?,
        }
        self.rows += n;
        Ok(())
    }

    /// Rows written so far.
    pub fn rows_written(&self) -> usize {
        self.rows
    }

    /// Completes the file (Parquet footer), flushes it and renames it to the product's
    /// path. On error the temporary file is deleted and the product is not created.
    ///
    /// # Errors
    /// [`ColumnarError::Exists`] when the product appeared meanwhile (without `force`),
    /// [`ColumnarError::Io`], [`ColumnarError::Parquet`].
    pub fn finish(mut self) -> Result<(), ColumnarError> {
        let r = self.finish_inner();
        if r.is_err() {
            drop(self.target.take());
        }
        r
    }

    fn finish_inner(&mut self) -> Result<(), ColumnarError> {
        let io = |source: std::io::Error| ColumnarError::Io {
            file: self.path.clone(),
            source,
        };
        let Some(sink) = self.sink.take() else {
            return Ok(());
        };
        let file = match sink {
            Sink::Csv(w) => w.into_inner().map_err(|e| io(e.into_error()))?,
            #[cfg(feature = "parquet")]
            Sink::Parquet(p) => {
                (*p).finish(&self.columns, &self.metadata)
                    .map_err(|e| match e {
                        parquet::FinishError::Io(source) => io(source),
                        parquet::FinishError::Parquet(message) => ColumnarError::Parquet {
                            file: self.path.clone(),
                            message,
                        },
                    })?
            }
        };
        drop(file);
        if !self.force && self.path.exists() {
            return Err(ColumnarError::Exists {
                file: self.path.clone(),
            });
        }
        match self.target.take() {
            Some(t) => t.commit().map_err(|e| io(std::io::Error::other(e.message))),
            None => Ok(()),
        }
    }
}

impl Drop for TableWriter {
    fn drop(&mut self) {
        // The file closes before its temporary name goes (the target's drop).
        drop(self.sink.take());
        drop(self.target.take());
    }
}

/// Writes a whole table as one batch (one row group).
///
/// # Errors
/// As [`TableWriter::create`], [`TableWriter::write_batch`] and [`TableWriter::finish`].
pub fn write_table(
    path: &Path,
    format: TableFormat,
    columns: Vec<(ColumnSpec, ColumnValues)>,
    force: bool,
) -> Result<(), ColumnarError> {
    write_table_with_metadata(path, format, columns, vec![], force)
}

/// [`write_table`] with key-value metadata ([`TableWriter::set_metadata`]).
///
/// # Errors
/// As [`write_table`].
pub fn write_table_with_metadata(
    path: &Path,
    format: TableFormat,
    columns: Vec<(ColumnSpec, ColumnValues)>,
    metadata: Vec<(String, String)>,
    force: bool,
) -> Result<(), ColumnarError> {
    let (specs, values): (Vec<ColumnSpec>, Vec<ColumnValues>) = columns.into_iter().unzip();
    let mut w = TableWriter::create(path, format, specs, force)?;
    w.set_metadata(metadata);
    w.write_batch(&values)?;
    w.finish()
}

/// The key-value metadata of a Parquet table, in the file's order (a key without a value reads
/// as an empty string); none for CSV, which has no place for it.
///
/// # Errors
/// As [`read_table`].
pub fn read_metadata(path: &Path) -> Result<Vec<(String, String)>, ColumnarError> {
    let format = TableFormat::from_path(path)
        .ok_or_else(|| ColumnarError::UnknownFormat { file: path.into() })?;
    match format {
        TableFormat::Csv => Ok(vec![]),
        #[cfg(feature = "parquet")]
        TableFormat::Parquet => parquet::read_metadata(path),
        #[cfg(not(feature = "parquet"))]
        TableFormat::Parquet => Err(ColumnarError::NoParquet { file: path.into() }),
    }
}

/// Reads a table; the format comes from the extension (`.parquet`/`.pq` or `.csv`).
///
/// # Errors
/// [`ColumnarError::UnknownFormat`], [`ColumnarError::NoParquet`], [`ColumnarError::Io`] for a
/// missing file, [`ColumnarError::Parquet`] for a corrupt or truncated Parquet file or a column
/// type other than float, integer, boolean or string (or nulls in a non-float column),
/// [`ColumnarError::Csv`] for malformed CSV.
pub fn read_table(path: &Path) -> Result<Vec<(String, ColumnValues)>, ColumnarError> {
    let format = TableFormat::from_path(path)
        .ok_or_else(|| ColumnarError::UnknownFormat { file: path.into() })?;
    match format {
        TableFormat::Csv => {
            let text = std::fs::read_to_string(path).map_err(|source| ColumnarError::Io {
                file: path.into(),
                source,
            })?;
            parse_csv(&text).map_err(|(line, message)| ColumnarError::Csv {
                file: path.into(),
                line,
                message,
            })
        }
        #[cfg(feature = "parquet")]
        TableFormat::Parquet => parquet::read(path),
        #[cfg(not(feature = "parquet"))]
        TableFormat::Parquet => Err(ColumnarError::NoParquet { file: path.into() }),
    }
}

// ---------------------------------------------------------------------------------------------
// CSV
// ---------------------------------------------------------------------------------------------

/// A header name, quoted when it must be.
fn csv_name(name: &str) -> String {
    if name.contains([',', '"', '\n', '\r']) {
        csv_quote(name)
    } else {
        name.to_string()
    }
}

fn csv_quote(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

/// How an infinite value is written: `1e999` overflows to +∞ in every reader (ours, polars,
/// DuckDB, pyarrow, numpy, Python's `float`), whereas DuckDB's CSV sniffer types a column whose
/// first value is spelled `inf` (or `Infinity`) as text, and polars reads `Infinity` as text.
/// A replay's `var_phi_*` start at +∞ (the variance window is not full yet).
const CSV_INFINITY: &str = "1e999";

/// Shortest round-trip representation with a `.` or an exponent (`NaN`; `1e999`, `-1e999` for
/// ±∞: [`CSV_INFINITY`]).
fn fmt_f64(out: &mut String, x: f64) {
    if x.is_infinite() {
        if x < 0.0 {
            out.push('-');
        }
        out.push_str(CSV_INFINITY);
    } else {
        let _ = write!(out, "{x:?}");
    }
}

/// The shortest representation of the nearest `f32`, the value an `f32` column holds (`0.1`,
/// not `0.10000000149011612`); ±∞ and NaN as [`fmt_f64`] writes them.
fn fmt_f32(out: &mut String, x: f64) {
    let single = x as f32;
    if single.is_finite() {
        let _ = write!(out, "{single:?}");
    } else {
        fmt_f64(out, f64::from(single));
    }
}

fn write_csv_rows(
    w: &mut BufWriter<File>,
    specs: &[ColumnSpec],
    columns: &[ColumnValues],
    n: usize,
) -> std::io::Result<()> {
    let mut line = String::new();
    for r in 0..n {
        line.clear();
        for (c, (spec, col)) in specs.iter().zip(columns).enumerate() {
            if c > 0 {
                line.push(',');
            }
            match col {
                ColumnValues::F64(v) if spec.kind == ColumnKind::F32 => fmt_f32(&mut line, v[r]),
                ColumnValues::F64(v) => fmt_f64(&mut line, v[r]),
                ColumnValues::I64(v) => {
                    let _ = write!(line, "{}", v[r]);
                }
                ColumnValues::Bool(v) => line.push_str(if v[r] { "true" } else { "false" }),
                ColumnValues::Str(v) => line.push_str(&csv_quote(&v[r])),
            }
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    Ok(())
}

fn write_csv_row_major(
    w: &mut BufWriter<File>,
    columns: &[ColumnSpec],
    doubles: &[f64],
    singles: &[f32],
) -> std::io::Result<()> {
    let mut line = String::new();
    let (mut d, mut s) = (doubles.iter(), singles.iter());
    while d.len() > 0 || s.len() > 0 {
        line.clear();
        for (c, spec) in columns.iter().enumerate() {
            if c > 0 {
                line.push(',');
            }
            let x = match spec.kind {
                ColumnKind::F32 => f64::from(*s.next().expect("counted by write_rows_split")),
                _ => *d.next().expect("counted by write_rows_split"),
            };
            match spec.kind {
                ColumnKind::F64 => fmt_f64(&mut line, x),
                ColumnKind::F32 => fmt_f32(&mut line, x),
                ColumnKind::I64 => {
                    let _ = write!(line, "{}", x as i64);
                }
                ColumnKind::Bool => line.push_str(if x != 0.0 { "true" } else { "false" }),
                ColumnKind::Str => unreachable!("refused by write_rows"),
            }
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// One cell: its text and whether it was quoted.
type Cell = (String, bool);

/// Splits CSV text into records (RFC 4180 quoting; quoted cells may span lines). Returns each
/// record with the 1-based line it starts on. Blank lines are skipped.
/// CSV records: (line number, cells).
type Records = Vec<(usize, Vec<Cell>)>;

fn csv_records(text: &str) -> Result<Records, (usize, String)> {
    let mut records = Vec::new();
    let mut chars = text.chars().peekable();
    let mut line = 1usize;
    loop {
        // Skip blank lines between records.
        while let Some(&c) = chars.peek() {
            if c == '\n' {
                line += 1;
                chars.next();
            } else if c == '\r' {
                chars.next();
            } else {
                break;
            }
        }
        if chars.peek().is_none() {
            break;
        }
        let start = line;
        let mut cells: Vec<Cell> = Vec::new();
        let mut cell = String::new();
        let mut quoted = false;
        loop {
            match chars.next() {
                None => {
                    cells.push((std::mem::take(&mut cell), quoted));
                    break;
                }
                Some('"') if cell.is_empty() && !quoted => {
                    quoted = true;
                    loop {
                        match chars.next() {
                            None => return Err((start, "unterminated quoted cell".into())),
                            Some('"') if chars.peek() == Some(&'"') => {
                                chars.next();
                                cell.push('"');
                            }
                            Some('"') => break,
                            Some(c) => {
                                if c == '\n' {
                                    line += 1;
                                }
                                cell.push(c);
                            }
                        }
                    }
                    match chars.peek() {
                        None | Some(',') | Some('\n') | Some('\r') => {}
                        Some(c) => {
                            return Err((line, format!("`{c}` after a closing quote")));
                        }
                    }
                }
                Some(',') => {
                    cells.push((std::mem::take(&mut cell), quoted));
                    quoted = false;
                }
                Some('\r') => {}
                Some('\n') => {
                    line += 1;
                    cells.push((std::mem::take(&mut cell), quoted));
                    break;
                }
                Some(c) => {
                    if quoted {
                        return Err((line, "text after a closing quote".into()));
                    }
                    cell.push(c);
                }
            }
        }
        records.push((start, cells));
    }
    Ok(records)
}

fn parse_f64_cell(s: &str) -> Option<f64> {
    let t = s.trim();
    if t.is_empty() || t.eq_ignore_ascii_case("nan") {
        Some(f64::NAN)
    } else {
        t.parse::<f64>().ok()
    }
}

fn parse_csv(text: &str) -> Result<Vec<(String, ColumnValues)>, (usize, String)> {
    let records = csv_records(text)?;
    let mut it = records.into_iter();
    let Some((_, head)) = it.next() else {
        return Err((1, "empty file: no header line".into()));
    };
    let names: Vec<String> = head.into_iter().map(|(s, _)| s).collect();
    let mut cells: Vec<Vec<Cell>> = vec![Vec::new(); names.len()];
    for (line, rec) in it {
        if rec.len() != names.len() {
            return Err((
                line,
                format!("{} cells, the header has {}", rec.len(), names.len()),
            ));
        }
        for (c, cell) in rec.into_iter().enumerate() {
            cells[c].push(cell);
        }
    }
    Ok(names
        .into_iter()
        .zip(cells)
        .map(|(name, col)| (name, infer_column(col)))
        .collect())
}

fn infer_column(col: Vec<Cell>) -> ColumnValues {
    let strings = |col: Vec<Cell>| ColumnValues::Str(col.into_iter().map(|(s, _)| s).collect());
    if col.iter().any(|(_, q)| *q) {
        return strings(col);
    }
    if !col.is_empty() && col.iter().all(|(s, _)| s == "true" || s == "false") {
        return ColumnValues::Bool(col.iter().map(|(s, _)| s == "true").collect());
    }
    if !col.is_empty() {
        let ints: Option<Vec<i64>> = col
            .iter()
            .map(|(s, _)| s.trim().parse::<i64>().ok())
            .collect();
        if let Some(v) = ints {
            return ColumnValues::I64(v);
        }
    }
    let floats: Option<Vec<f64>> = col.iter().map(|(s, _)| parse_f64_cell(s)).collect();
    match floats {
        Some(v) => ColumnValues::F64(v),
        None => strings(col),
    }
}

// ---------------------------------------------------------------------------------------------
// Parquet
// ---------------------------------------------------------------------------------------------

#[cfg(feature = "parquet")]
mod parquet {
    //! The Parquet side, on the Apache `parquet` crate's column writers and readers (no Arrow).
    //!
    //! Encodings are chosen for replay's per-DIT telemetry (about 150 columns × 909 rows per
    //! second), where encoding costs as much as the core itself:
    //!
    //! - Floating-point columns are written PLAIN (no cardinality estimate, no dictionary
    //!   attempt) and without min/max statistics: they are mostly noisy measurements, for which
    //!   a dictionary never pays.
    //! - Integer columns are written DELTA_BINARY_PACKED, without a dictionary: frame numbers
    //!   rise by one and states, ranks and counts are nearly constant, so their deltas pack
    //!   into a few bits, without the hash lookup per value that a dictionary costs (on the
    //!   60 s replay, 37 M instructions of telemetry encoding went to 15 M, and the file came
    //!   out 1 % smaller). Boolean columns keep the writer's default. Both keep chunk
    //!   statistics.
    //! - Compression (`LZ4_RAW`, read by pyarrow, polars and Spark) is chosen per column when
    //!   the first row group is written: a float column is compressed when at least a quarter
    //!   of its values repeat the one before (commands held between steps, references kept
    //!   while a baseline is faint), and stored uncompressed otherwise. LZ4 finds nothing in
    //!   noise: on a 300 s exposure it left 100 of the 120 float columns as large as before and
    //!   spent 5 % of the replay doing so. Integer, boolean and string columns are always
    //!   compressed. zstd level 1 was measured too: 12 % smaller for a fifth more CPU.
    //!
    //! Row-major rows ([`ParquetSink::write_rows`]) are transposed as they arrive, a tile of
    //! rows at a time for all columns (the tile is read from memory once), into the columns of
    //! the row group being filled.
    //!
    //! No `fsync`: the rename makes the product appear whole or not at all to other processes,
    //! and the kernel writes it back on its own (forcing 240 MB to disk took 0.2 s).

    use super::{ColumnKind, ColumnSpec, ColumnValues, ColumnarError};
    use parquet::basic::{
        Compression, ConvertedType, Encoding, LogicalType, Repetition, Type as Physical,
    };
    use parquet::column::reader::ColumnReader;
    use parquet::data_type::{
        BoolType, ByteArray, ByteArrayType, DoubleType, FloatType, Int64Type,
    };
    use parquet::file::properties::{EnabledStatistics, WriterProperties};
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::file::writer::SerializedFileWriter;
    use parquet::schema::types::{ColumnPath, Type};
    use std::fs::File;
    use std::io::BufWriter;
    use std::path::Path;
    use std::sync::Arc;

    /// Rows per row group of a table written row by row (18 s of telemetry at 909 Hz).
    pub(super) const ROW_GROUP_ROWS: usize = 16384;
    /// Distance between the pending columns: one cache line more than a row group, so that
    /// the same row of consecutive columns falls in different cache sets (with a stride of a
    /// power of two, the transposition's stores all compete for one set).
    const PENDING_STRIDE: usize = ROW_GROUP_ROWS + 8;
    /// The same for the float32 columns.
    const PENDING_STRIDE_32: usize = ROW_GROUP_ROWS + 16;

    /// Values that move through [`transpose_tile`] in blocks of `LANES × LANES`.
    trait Lane: Copy {
        const LANES: usize;
        /// The `LANES × LANES` block at `tile[row·w + col]` (rows `row..`, columns `col..`),
        /// transposed into `columns[(col + j)·stride + at + row..][..LANES]` for each `j`.
        fn block(
            tile: &[Self],
            w: usize,
            row: usize,
            col: usize,
            columns: &mut [Self],
            stride: usize,
            at: usize,
        );
    }

    /// `Lane` for a float type through `wide`'s square transpose of its vector type.
    macro_rules! lane {
        ($t:ty, $v:ty, $n:literal) => {
            impl Lane for $t {
                const LANES: usize = $n;
                #[inline(always)]
                fn block(
                    tile: &[$t],
                    w: usize,
                    row: usize,
                    col: usize,
                    columns: &mut [$t],
                    stride: usize,
                    at: usize,
                ) {
                    let load = |r: usize| {
                        let first = (row + r) * w + col;
                        <$v>::new(std::array::from_fn(|i| tile[first + i]))
                    };
                    let t = <$v>::transpose(std::array::from_fn(load));
                    for (j, v) in t.iter().enumerate() {
                        columns[(col + j) * stride + at + row..][..$n]
                            .copy_from_slice(v.as_array());
                    }
                }
            }
        };
    }
    lane!(f64, wide::f64x4, 4);
    lane!(f32, wide::f32x8, 8);

    /// The rows of `tile` (row-major, `w` values each) into `columns` (value `c` of row `r`
    /// at `c·stride + at + r`). Whole blocks of `LANES` rows and columns are transposed in
    /// vector registers (four loads and four stores of four doubles, where one value at a
    /// time took a load and a store each); the rest value by value. Only moves: the columns
    /// hold the rows' values bit for bit.
    fn transpose_tile<T: Lane>(tile: &[T], w: usize, columns: &mut [T], stride: usize, at: usize) {
        if w == 0 {
            return;
        }
        let m = tile.len() / w;
        let (rows, cols) = (m - m % T::LANES, w - w % T::LANES);
        for row in (0..rows).step_by(T::LANES) {
            for col in (0..cols).step_by(T::LANES) {
                T::block(tile, w, row, col, columns, stride, at);
            }
        }
        // The columns past the last whole block, for the rows of whole blocks; then the last
        // rows, every column.
        for c in cols..w {
            let out = &mut columns[c * stride + at..][..rows];
            for (d, r) in out.iter_mut().zip(tile.chunks_exact(w)) {
                *d = r[c];
            }
        }
        for (r, row) in tile.chunks_exact(w).enumerate().skip(rows) {
            for (c, &x) in row.iter().enumerate() {
                columns[c * stride + at + r] = x;
            }
        }
    }

    /// Why finishing failed.
    pub(super) enum FinishError {
        Io(std::io::Error),
        Parquet(String),
    }

    /// The file writer, made when the first row group is written (its properties, the
    /// compression of each column, depend on the values).
    enum State {
        Waiting(File),
        Writing(Box<SerializedFileWriter<BufWriter<File>>>),
    }

    pub(super) struct ParquetSink {
        /// None only while the writer is being made.
        state: Option<State>,
        schema: Arc<Type>,
        /// Row-major rows transposed so far, until a row group is full, `filled` values per
        /// column: a float32 column in `pending_32` (rounded as it is transposed, so that the
        /// row group is read once more at half the size, without a conversion pass), the
        /// others in `pending`, each at `slot·stride` of its buffer ([`Self::place`]).
        pending: Vec<f64>,
        pending_32: Vec<f32>,
        /// Per column: in `pending_32`, and the slot.
        place: Vec<(bool, usize)>,
        /// Values per row of the doubles and of the singles given to `write_rows`.
        widths: (usize, usize),
        filled: usize,
        /// Conversions of a float column to the stored type, reused.
        scratch: Scratch,
    }

    #[derive(Default)]
    struct Scratch {
        f32s: Vec<f32>,
        i64s: Vec<i64>,
        bools: Vec<bool>,
    }

    fn column_type(c: &ColumnSpec) -> Result<Arc<Type>, String> {
        let (physical, logical) = match c.kind {
            ColumnKind::F64 => (Physical::DOUBLE, None),
            ColumnKind::F32 => (Physical::FLOAT, None),
            ColumnKind::I64 => (Physical::INT64, None),
            ColumnKind::Bool => (Physical::BOOLEAN, None),
            ColumnKind::Str => (Physical::BYTE_ARRAY, Some(LogicalType::String)),
        };
        Type::primitive_type_builder(&c.name, physical)
            .with_repetition(Repetition::REQUIRED)
            .with_logical_type(logical)
            .build()
            .map(Arc::new)
            .map_err(|e| e.to_string())
    }

    /// Whether LZ4 is worth running on a float column, judged from its first row group: at
    /// least a quarter of the values equal (bit for bit, as stored) the value before. A first
    /// row group of fewer than two values says nothing: compressed, the default.
    fn repeats_enough<T: Copy, B: PartialEq>(values: &[T], bits: impl Fn(T) -> B) -> bool {
        if values.len() < 2 {
            return true;
        }
        let repeats = values
            .windows(2)
            .filter(|w| bits(w[0]) == bits(w[1]))
            .count();
        repeats * 4 >= values.len()
    }

    impl ParquetSink {
        pub(super) fn new(file: File, columns: &[ColumnSpec]) -> Result<ParquetSink, String> {
            let fields = columns
                .iter()
                .map(column_type)
                .collect::<Result<Vec<_>, _>>()?;
            let schema = Type::group_type_builder("schema")
                .with_fields(fields)
                .build()
                .map_err(|e| e.to_string())?;
            Ok(ParquetSink {
                state: Some(State::Waiting(file)),
                schema: Arc::new(schema),
                pending: vec![],
                pending_32: vec![],
                place: vec![],
                widths: (0, 0),
                filled: 0,
                scratch: Scratch::default(),
            })
        }

        /// The file writer; made on first use, with each float column's compression chosen
        /// by `compress(column)` (see the module documentation).
        fn writer<'a>(
            state: &'a mut Option<State>,
            schema: &Arc<Type>,
            specs: &[ColumnSpec],
            compress: impl Fn(usize) -> bool,
        ) -> Result<&'a mut SerializedFileWriter<BufWriter<File>>, String> {
            if let Some(State::Waiting(_)) = state {
                let Some(State::Waiting(file)) = state.take() else {
                    unreachable!()
                };
                let mut props = WriterProperties::builder()
                    .set_created_by(format!("gravity-ft {}", env!("CARGO_PKG_VERSION")))
                    .set_compression(Compression::LZ4_RAW)
                    .set_statistics_enabled(EnabledStatistics::Chunk)
                    // One page per column chunk (a row group is far below the page size): an
                    // offset index would only repeat the chunk's offset, and it is kept in
                    // memory until the footer is written.
                    .set_offset_index_disabled(true)
                    // The row groups end where this module says.
                    .set_max_row_group_row_count(None);
                for (j, c) in specs.iter().enumerate() {
                    if c.kind == ColumnKind::I64 {
                        let path = ColumnPath::from(c.name.as_str());
                        props = props.set_column_dictionary_enabled(path.clone(), false);
                        props = props.set_column_encoding(path, Encoding::DELTA_BINARY_PACKED);
                    }
                    if matches!(c.kind, ColumnKind::F64 | ColumnKind::F32) {
                        let path = || ColumnPath::from(c.name.as_str());
                        props = props.set_column_dictionary_enabled(path(), false);
                        props =
                            props.set_column_statistics_enabled(path(), EnabledStatistics::None);
                        if !compress(j) {
                            props = props.set_column_compression(path(), Compression::UNCOMPRESSED);
                        }
                    }
                }
                let writer = SerializedFileWriter::new(
                    BufWriter::new(file),
                    schema.clone(),
                    Arc::new(props.build()),
                )
                .map_err(|e| e.to_string())?;
                *state = Some(State::Writing(Box::new(writer)));
            }
            match state.as_mut() {
                Some(State::Writing(w)) => Ok(w),
                _ => Err("the Parquet writer failed earlier".into()),
            }
        }

        /// One batch of columns = one row group (after the rows given row-major so far).
        pub(super) fn write_batch(
            &mut self,
            specs: &[ColumnSpec],
            columns: &[ColumnValues],
        ) -> Result<(), String> {
            self.flush_pending(specs)?;
            let compress = |j: usize| match (&columns[j], specs[j].kind) {
                (ColumnValues::F64(v), ColumnKind::F32) => {
                    repeats_enough(v, |x| (x as f32).to_bits())
                }
                (ColumnValues::F64(v), _) => repeats_enough(v, f64::to_bits),
                _ => true,
            };
            let e = |x: parquet::errors::ParquetError| x.to_string();
            let mut rg = Self::writer(&mut self.state, &self.schema, specs, compress)?
                .next_row_group()
                .map_err(e)?;
            for (spec, values) in specs.iter().zip(columns) {
                let f = match values {
                    ColumnValues::F64(v) => Values::Floats(v),
                    other => Values::Other(other),
                };
                write_column(&mut rg, spec, f, &mut self.scratch)?;
            }
            rg.close().map_err(e)?;
            Ok(())
        }

        /// `n` rows of `specs.len()` values, appended to the row group being filled; each full
        /// row group ([`ROW_GROUP_ROWS`]) is written at once.
        pub(super) fn write_rows(
            &mut self,
            specs: &[ColumnSpec],
            doubles: &[f64],
            singles: &[f32],
            n: usize,
        ) -> Result<(), String> {
            // Rows per tile: 64 telemetry rows (31 kB of doubles, 23 kB of singles) stay in
            // cache while every column takes its values from them.
            const TILE_ROWS: usize = 64;
            let w = specs.len();
            if self.place.len() != w {
                let (mut n64, mut n32) = (0, 0);
                self.place = specs
                    .iter()
                    .map(|c| {
                        let single = c.kind == ColumnKind::F32;
                        let n = if single { &mut n32 } else { &mut n64 };
                        *n += 1;
                        (single, *n - 1)
                    })
                    .collect();
                self.pending = vec![0.0; n64 * PENDING_STRIDE];
                self.pending_32 = vec![0.0; n32 * PENDING_STRIDE_32];
                self.widths = (n64, n32);
            }
            let (w64, w32) = self.widths;
            let mut done = 0;
            while done < n {
                let take = (ROW_GROUP_ROWS - self.filled).min(n - done);
                let mut tile_start = done;
                while tile_start < done + take {
                    let m = TILE_ROWS.min(done + take - tile_start);
                    let tile_64 = &doubles[tile_start * w64..][..m * w64];
                    let tile_32 = &singles[tile_start * w32..][..m * w32];
                    // The rows come from the thread that built them: the next tile's lines
                    // are asked for while this one is transposed.
                    let next = (tile_start + m)..(tile_start + m + TILE_ROWS).min(n);
                    crate::prefetch::prefetch(&doubles[next.start * w64..next.end * w64]);
                    crate::prefetch::prefetch(&singles[next.start * w32..next.end * w32]);
                    transpose_tile(tile_64, w64, &mut self.pending, PENDING_STRIDE, self.filled);
                    transpose_tile(
                        tile_32,
                        w32,
                        &mut self.pending_32,
                        PENDING_STRIDE_32,
                        self.filled,
                    );
                    self.filled += m;
                    tile_start += m;
                }
                done += take;
                if self.filled == ROW_GROUP_ROWS {
                    self.flush_pending(specs)?;
                }
            }
            Ok(())
        }

        /// Writes the rows given row-major so far as a row group.
        fn flush_pending(&mut self, specs: &[ColumnSpec]) -> Result<(), String> {
            let n = std::mem::take(&mut self.filled);
            if n == 0 {
                return Ok(());
            }
            let e = |x: parquet::errors::ParquetError| x.to_string();
            let (pending, pending_32, place) = (&self.pending, &self.pending_32, &self.place);
            let column = |j: usize| match place[j] {
                (true, slot) => Values::Singles(&pending_32[slot * PENDING_STRIDE_32..][..n]),
                (false, slot) => Values::Floats(&pending[slot * PENDING_STRIDE..][..n]),
            };
            let mut rg = Self::writer(&mut self.state, &self.schema, specs, |j| match column(j) {
                Values::Singles(v) => repeats_enough(v, f32::to_bits),
                Values::Floats(v) => repeats_enough(v, f64::to_bits),
                Values::Other(_) => true,
            })?
            .next_row_group()
            .map_err(e)?;
            for (j, spec) in specs.iter().enumerate() {
                write_column(&mut rg, spec, column(j), &mut self.scratch)?;
            }
            rg.close().map_err(e)?;
            Ok(())
        }

        pub(super) fn finish(
            mut self,
            specs: &[ColumnSpec],
            metadata: &[(String, String)],
        ) -> Result<File, FinishError> {
            self.flush_pending(specs).map_err(FinishError::Parquet)?;
            Self::writer(&mut self.state, &self.schema, specs, |_| true)
                .map_err(FinishError::Parquet)?;
            let Some(State::Writing(mut writer)) = self.state.take() else {
                unreachable!("made by writer()")
            };
            for (key, value) in metadata {
                writer.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
                    key.clone(),
                    value.clone(),
                ));
            }
            let w = writer
                .into_inner()
                .map_err(|e| FinishError::Parquet(e.to_string()))?;
            w.into_inner().map_err(|e| FinishError::Io(e.into_error()))
        }
    }

    /// A column's values: floats (for every kind of a row-major table but float32, and
    /// F64/F32 columns of a batch), the float32 columns of a row-major table, or the batch's
    /// own values.
    enum Values<'a> {
        Floats(&'a [f64]),
        Singles(&'a [f32]),
        Other(&'a ColumnValues),
    }

    /// The next column chunk of the row group.
    fn write_column(
        rg: &mut parquet::file::writer::SerializedRowGroupWriter<'_, BufWriter<File>>,
        spec: &ColumnSpec,
        values: Values<'_>,
        scratch: &mut Scratch,
    ) -> Result<(), String> {
        let e = |x: parquet::errors::ParquetError| x.to_string();
        let mut col = rg
            .next_column()
            .map_err(e)?
            .ok_or_else(|| format!("no column `{}` in the schema", spec.name))?;
        match (spec.kind, values) {
            (ColumnKind::F64, Values::Floats(v)) => {
                col.typed::<DoubleType>().write_batch(v, None, None)
            }
            (ColumnKind::F32, Values::Singles(v)) => {
                col.typed::<FloatType>().write_batch(v, None, None)
            }
            (ColumnKind::F32, Values::Floats(v)) => {
                scratch.f32s.clear();
                scratch.f32s.extend(v.iter().map(|&x| x as f32));
                col.typed::<FloatType>()
                    .write_batch(&scratch.f32s, None, None)
            }
            (ColumnKind::I64, Values::Floats(v)) => {
                scratch.i64s.clear();
                scratch.i64s.extend(v.iter().map(|&x| x as i64));
                col.typed::<Int64Type>()
                    .write_batch(&scratch.i64s, None, None)
            }
            (ColumnKind::Bool, Values::Floats(v)) => {
                scratch.bools.clear();
                scratch.bools.extend(v.iter().map(|&x| x != 0.0));
                col.typed::<BoolType>()
                    .write_batch(&scratch.bools, None, None)
            }
            (_, Values::Other(ColumnValues::I64(v))) => {
                col.typed::<Int64Type>().write_batch(v, None, None)
            }
            (_, Values::Other(ColumnValues::Bool(v))) => {
                col.typed::<BoolType>().write_batch(v, None, None)
            }
            (_, Values::Other(ColumnValues::Str(v))) => {
                let b: Vec<ByteArray> = v.iter().map(|s| s.as_str().into()).collect();
                col.typed::<ByteArrayType>().write_batch(&b, None, None)
            }
            (kind, _) => {
                return Err(format!(
                    "internal error: column `{}` ({}) given values of another kind",
                    spec.name,
                    kind.name()
                ))
            }
        }
        .map_err(e)?;
        col.close().map_err(e)
    }

    /// Reads a Parquet file into columns of the four kinds: every top-level primitive column
    /// (DOUBLE/FLOAT → f64 with nulls as NaN; INT32/INT64, signed or unsigned → i64; BOOLEAN;
    /// UTF-8 strings), whatever its encoding and compression (zstd, snappy, lz4, uncompressed).
    pub(super) fn read(path: &Path) -> Result<Vec<(String, ColumnValues)>, ColumnarError> {
        let perr = |message: String| ColumnarError::Parquet {
            file: path.into(),
            message,
        };
        let file = File::open(path).map_err(|source| ColumnarError::Io {
            file: path.into(),
            source,
        })?;
        // A corrupt file must give an error, not a panic in the decoder.
        decode_quietly(|| read_file(file))
            .map_err(|_| perr("the decoder failed (corrupt file)".into()))?
            .map_err(perr)
    }

    pub(super) fn read_metadata(path: &Path) -> Result<Vec<(String, String)>, ColumnarError> {
        let perr = |message: String| ColumnarError::Parquet {
            file: path.into(),
            message,
        };
        let file = File::open(path).map_err(|source| ColumnarError::Io {
            file: path.into(),
            source,
        })?;
        let reader = decode_quietly(|| SerializedFileReader::new(file).map_err(|e| e.to_string()))
            .map_err(|_| perr("the decoder failed (corrupt file)".into()))?
            .map_err(perr)?;
        Ok(reader
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .map(|kv| {
                kv.iter()
                    .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                    .collect()
            })
            .unwrap_or_default())
    }

    std::thread_local! {
        /// Set while this thread runs the `parquet` crate's decoder under [`decode_quietly`].
        static DECODING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }

    /// Runs the `parquet` crate's decoder so that a panic in it (it panics on some corrupt
    /// files: `fuzz/regressions/parquet/`) is an `Err`, and prints nothing: the caller reports
    /// the file as corrupt, and a user should not read "thread 'main' panicked" above that
    /// error. The panic hook is chained once per process: it stays silent only for a panic on
    /// a thread inside this function, so another thread's panic (a bug, which batch reports)
    /// still prints as before.
    fn decode_quietly<T>(f: impl FnOnce() -> T) -> Result<T, ()> {
        static HOOK: std::sync::Once = std::sync::Once::new();
        HOOK.call_once(|| {
            let previous = std::panic::take_hook();
            std::panic::set_hook(Box::new(move |info| {
                if !DECODING.with(|d| d.get()) {
                    previous(info)
                }
            }));
        });
        let was = DECODING.with(|d| d.replace(true));
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
        DECODING.with(|d| d.set(was));
        r.map_err(|_| ())
    }

    /// Values (rows × columns) a Parquet file may declare per byte of its size, beyond
    /// [`DECLARED_VALUES_FLOOR`]. The footer's row counts are not checked by the `parquet`
    /// crate against anything, and a 2 kB file found by fuzzing declared 1.6e11 rows (the
    /// reader then asked for 1.3 TB). The tables written here take 3.6 to 8 bytes per value
    /// (a 60 s replay's telemetry, with its constant simulator columns, 3.9); a run-length or
    /// delta encoding can pack a constant column far tighter, so the bound is generous: 1024
    /// values per byte. (What the page headers declare is checked by `io::parquet_pages`.)
    const DECLARED_VALUES_PER_BYTE: u128 = 1024;
    /// Values any file may declare (8 MB of f64).
    const DECLARED_VALUES_FLOOR: u128 = 1 << 20;

    fn read_file(file: File) -> Result<Vec<(String, ColumnValues)>, String> {
        let file_len = file.metadata().map_err(|e| e.to_string())?.len();
        let pages = file.try_clone().map_err(|e| e.to_string())?;
        let reader = SerializedFileReader::new(file).map_err(|e| e.to_string())?;
        let meta = reader.metadata();
        let schema = meta.file_metadata().schema_descr();
        let declared_rows: u128 = meta
            .row_groups()
            .iter()
            .map(|rg| rg.num_rows().max(0) as u128)
            .sum();
        let declared = declared_rows * schema.num_columns() as u128;
        if declared > DECLARED_VALUES_FLOOR + DECLARED_VALUES_PER_BYTE * u128::from(file_len) {
            return Err(format!(
                "the footer declares {declared_rows} rows of {} columns in a file of {file_len} \
                 bytes, more than any encoding holds (corrupt file)",
                schema.num_columns()
            ));
        }
        let mut out = Vec::with_capacity(schema.num_columns());
        for (ci, descr) in schema.columns().iter().enumerate() {
            let name = descr.path().string();
            let ctx = |m: String| format!("column `{name}`: {m}");
            if descr.path().parts().len() != 1 || descr.max_rep_level() > 0 {
                return Err(ctx("nested columns are not supported".into()));
            }
            let unsigned = matches!(
                descr.converted_type(),
                ConvertedType::UINT_8
                    | ConvertedType::UINT_16
                    | ConvertedType::UINT_32
                    | ConvertedType::UINT_64
            ) || matches!(
                descr.logical_type_ref(),
                Some(LogicalType::Integer(i)) if !i.is_signed
            );
            let mut col = match descr.physical_type() {
                Physical::DOUBLE | Physical::FLOAT => ColumnValues::F64(vec![]),
                // Dates, times, timestamps and decimals are INT32/INT64 too: refused rather
                // than read as bare integers.
                Physical::INT32 | Physical::INT64
                    if matches!(
                        descr.logical_type_ref(),
                        None | Some(LogicalType::Integer(_))
                    ) && matches!(
                        descr.converted_type(),
                        ConvertedType::NONE
                            | ConvertedType::INT_8
                            | ConvertedType::INT_16
                            | ConvertedType::INT_32
                            | ConvertedType::INT_64
                            | ConvertedType::UINT_8
                            | ConvertedType::UINT_16
                            | ConvertedType::UINT_32
                            | ConvertedType::UINT_64
                    ) =>
                {
                    ColumnValues::I64(vec![])
                }
                Physical::INT32 | Physical::INT64 => {
                    return Err(ctx(format!(
                        "unsupported type {:?} (an integer column must be a plain integer)",
                        descr
                            .logical_type_ref()
                            .map_or(format!("{:?}", descr.converted_type()), |l| format!(
                                "{l:?}"
                            ))
                    )))
                }
                Physical::BOOLEAN => ColumnValues::Bool(vec![]),
                Physical::BYTE_ARRAY
                    if matches!(descr.logical_type_ref(), Some(LogicalType::String))
                        || descr.converted_type() == ConvertedType::UTF8 =>
                {
                    ColumnValues::Str(vec![])
                }
                other => return Err(ctx(format!("unsupported type {other}"))),
            };
            let mut first_row = 0;
            for rgi in 0..reader.num_row_groups() {
                // The page headers first: the crate trusts their sizes (`io::parquet_pages`).
                let chunk = meta.row_group(rgi).column(ci);
                crate::io::parquet_pages::check_column_chunk(
                    &pages,
                    file_len,
                    chunk
                        .dictionary_page_offset()
                        .unwrap_or(chunk.data_page_offset()),
                    chunk.compressed_size(),
                    descr.physical_type(),
                )
                .map_err(|m| ctx(format!("row group {rgi}: {m}")))?;
                let rg = reader.get_row_group(rgi).map_err(|e| ctx(e.to_string()))?;
                let rows = rg.metadata().num_rows().max(0) as usize;
                let cr = rg.get_column_reader(ci).map_err(|e| ctx(e.to_string()))?;
                let nullable = descr.max_def_level() > 0;
                read_chunk(cr, rows, nullable, unsigned, first_row, &mut col).map_err(ctx)?;
                first_row += rows;
            }
            out.push((name, col));
        }
        Ok(out)
    }

    /// Values and definition levels of one column chunk of `rows` rows.
    fn levels<T: Default + Clone>(
        r: &mut parquet::column::reader::ColumnReaderImpl<impl parquet::data_type::DataType<T = T>>,
        rows: usize,
        nullable: bool,
    ) -> Result<(Vec<T>, Option<Vec<i16>>), String> {
        // The declared count is bounded by the file's size (`read_file`); the buffers grow
        // beyond a first row group's worth only as values actually come.
        let cap = rows.min(ROW_GROUP_ROWS);
        let mut values = Vec::with_capacity(cap);
        let mut def = nullable.then(|| Vec::with_capacity(cap));
        let mut read = 0;
        while read < rows {
            let (n, _, _) = r
                .read_records(rows - read, def.as_mut(), None, &mut values)
                .map_err(|e| e.to_string())?;
            if n == 0 {
                return Err(format!(
                    "{read} of {rows} rows in a row group (truncated file?)"
                ));
            }
            read += n;
        }
        Ok((values, def))
    }

    /// Spreads the non-null `values` over the rows (`def` level 1 = present), or says where the
    /// first null is when `fill` is `None`.
    fn spread<T: Copy>(
        values: Vec<T>,
        def: Option<Vec<i16>>,
        fill: Option<T>,
        first_row: usize,
    ) -> Result<Vec<T>, String> {
        let Some(def) = def else { return Ok(values) };
        let mut it = values.into_iter();
        def.iter()
            .enumerate()
            .map(|(i, d)| {
                if *d > 0 {
                    it.next()
                        .ok_or_else(|| "fewer values than levels".to_string())
                } else {
                    fill.ok_or_else(|| format!("null in row {} (1-based)", first_row + i + 1))
                }
            })
            .collect()
    }

    fn read_chunk(
        cr: ColumnReader,
        rows: usize,
        nullable: bool,
        unsigned: bool,
        first_row: usize,
        out: &mut ColumnValues,
    ) -> Result<(), String> {
        let to_i64 = |x: u64| i64::try_from(x).map_err(|_| format!("{x} exceeds i64"));
        match (cr, out) {
            (ColumnReader::DoubleColumnReader(mut r), ColumnValues::F64(o)) => {
                let (v, d) = levels(&mut r, rows, nullable)?;
                o.extend(spread(v, d, Some(f64::NAN), first_row)?);
            }
            (ColumnReader::FloatColumnReader(mut r), ColumnValues::F64(o)) => {
                let (v, d) = levels(&mut r, rows, nullable)?;
                o.extend(
                    spread(v, d, Some(f32::NAN), first_row)?
                        .into_iter()
                        .map(f64::from),
                );
            }
            (ColumnReader::Int64ColumnReader(mut r), ColumnValues::I64(o)) => {
                let (v, d) = levels(&mut r, rows, nullable)?;
                for x in spread(v, d, None, first_row)? {
                    o.push(if unsigned { to_i64(x as u64)? } else { x });
                }
            }
            (ColumnReader::Int32ColumnReader(mut r), ColumnValues::I64(o)) => {
                let (v, d) = levels(&mut r, rows, nullable)?;
                o.extend(spread(v, d, None, first_row)?.into_iter().map(|x| {
                    if unsigned {
                        x as u32 as i64
                    } else {
                        x as i64
                    }
                }));
            }
            (ColumnReader::BoolColumnReader(mut r), ColumnValues::Bool(o)) => {
                let (v, d) = levels(&mut r, rows, nullable)?;
                o.extend(spread(v, d, None, first_row)?);
            }
            (ColumnReader::ByteArrayColumnReader(mut r), ColumnValues::Str(o)) => {
                let (v, d) = levels(&mut r, rows, nullable)?;
                let idx: Vec<usize> = spread((0..v.len()).collect(), d, None, first_row)?;
                for i in idx {
                    let s = v[i].as_utf8().map_err(|e| e.to_string())?;
                    o.push(s.to_string());
                }
            }
            _ => return Err("the column's type changed between row groups".into()),
        }
        Ok(())
    }

    #[cfg(test)]
    mod tests {
        use super::{transpose_tile, Lane};

        /// The blocked transposition puts every value where the value-by-value one does, bit
        /// for bit (NaN payloads, signed zeros), for every shape around the block sizes, and
        /// touches nothing else.
        #[test]
        fn transpose_tile_moves_each_value_to_its_column() {
            fn check<T: Lane>(value: impl Fn(usize) -> T, fill: T, bits: fn(T) -> u64) {
                for w in 0..=19 {
                    for m in 0..=19 {
                        let (stride, at) = (m + 5, 3);
                        let tile: Vec<T> = (0..m * w).map(&value).collect();
                        let mut got = vec![fill; w * stride + at];
                        transpose_tile(&tile, w, &mut got, stride, at);
                        let mut want = vec![fill; w * stride + at];
                        for r in 0..m {
                            for c in 0..w {
                                want[c * stride + at + r] = tile[r * w + c];
                            }
                        }
                        let (got, want): (Vec<u64>, Vec<u64>) = (
                            got.into_iter().map(bits).collect(),
                            want.into_iter().map(bits).collect(),
                        );
                        assert_eq!(got, want, "{m} rows of {w}");
                    }
                }
            }
            // Distinct bit patterns, among them NaNs with payloads and −0.
            let value64 = |i: usize| {
                let b = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
                match i % 5 {
                    0 => f64::from_bits(0x7ff8_0000_0000_0000 | (b >> 13)),
                    1 => -0.0,
                    _ => f64::from_bits(b >> 2),
                }
            };
            let value32 = |i: usize| {
                let b = (i as u32).wrapping_mul(0x9e37_79b9);
                match i % 5 {
                    0 => f32::from_bits(0x7fc0_0000 | (b >> 10)),
                    1 => -0.0,
                    _ => f32::from_bits(b >> 2),
                }
            };
            check(value64, f64::INFINITY, f64::to_bits);
            check(value32, f32::INFINITY, |x| u64::from(x.to_bits()));
        }
    }
}
