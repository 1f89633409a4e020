//! `OUT/manifest.json` and `OUT/manifest.parquet`: every exposure of a batch with its status
//! (done, skipped, failed and why), identity, input checksums, configuration hash, products and
//! wall time (issue #15 item 2). A shard writes `manifest-shard-I-of-N.*` with the entries it
//! owns, so that the shards' manifests together are one batch's.

use crate::io::columnar::{write_table_with_metadata, ColumnSpec, ColumnValues, TableFormat};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What became of an exposure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Its products are in OUT.
    Done,
    /// Not reduced, on purpose (no calibration set, a SKY, a duplicate); not a failure.
    Skipped,
    /// Its reduction failed: `message` says why.
    Failed,
}

impl Status {
    /// The word written in the manifest.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Done => "done",
            Status::Skipped => "skipped",
            Status::Failed => "failed",
        }
    }
}

/// An input's checksum.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Checksum {
    /// `recording`, `p2vm`, `piezo`, `dark`, a calibration role.
    pub role: String,
    /// The file.
    pub path: PathBuf,
    /// `blake3:HEX`.
    pub digest: String,
}

/// One exposure (or unreadable file) of the batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Night (`YYYY-MM-DD`, the date of its evening).
    pub night: String,
    /// Identity (its OUTDIR's name; the file's name for an unreadable file).
    pub identity: String,
    /// The file.
    pub path: PathBuf,
    /// Its exposure in a night log.
    pub exposure: Option<usize>,
    /// `ESO DPR TYPE`.
    pub dpr_type: String,
    /// Role in the batch (`DARK`, `FLAT beam 2`, `P2VM pair 13`, `PIEZOTF`, `OBJECT`, `SKY`).
    pub role: String,
    /// Start (UTC, ISO 8601).
    pub start: Option<String>,
    /// Status.
    pub status: Status,
    /// Why skipped or failed; notes of a done one.
    pub message: String,
    /// The calibration set it belongs to or was reduced with.
    pub calib_set: Option<String>,
    /// The SKY used as its background.
    pub sky: Option<String>,
    /// Checksums of the inputs of its products.
    pub checksums: Vec<Checksum>,
    /// Hash of the configuration its products were made with.
    pub config_hash: String,
    /// Its products (relative to OUT).
    pub products: Vec<String>,
    /// DITs replayed (observations).
    pub dits: usize,
    /// Wall time spent on it in this run (s; 0 when it was found done).
    pub wall_s: f64,
    /// True when this run made its products, false when an earlier run had.
    pub ran: bool,
}

/// A batch's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `gravity-ft` version.
    pub version: String,
    /// The shard that wrote it (`0/1` for a whole batch).
    pub shard: String,
    /// Entries in the order of their night and identity.
    pub entries: Vec<Entry>,
}

impl Manifest {
    /// Entries with this status.
    pub fn count(&self, status: Status) -> usize {
        self.entries.iter().filter(|e| e.status == status).count()
    }

    /// The manifest's file names (without extension) in OUT for `shard` of `count`.
    pub fn stem(index: usize, count: usize) -> String {
        if count == 1 {
            "manifest".into()
        } else {
            format!("manifest-shard-{index}-of-{count}")
        }
    }

    /// Write `DIR/STEM.json` and `DIR/STEM.parquet`, each complete or not at all.
    ///
    /// # Errors
    /// The files cannot be written.
    pub fn write(&self, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, super::BatchError> {
        let err = |path: &Path, e: String| super::BatchError::Output {
            path: path.into(),
            message: e,
        };
        let json = dir.join(format!("{stem}.json"));
        let text = serde_json::to_string_pretty(self).map_err(|e| err(&json, e.to_string()))?;
        super::atomic_write(&json, (text + "\n").as_bytes())?;
        let parquet = dir.join(format!("{stem}.parquet"));
        write_table_with_metadata(
            &parquet,
            TableFormat::Parquet,
            self.columns(),
            self.metadata(),
            true,
        )
        .map_err(|e| err(&parquet, e.to_string()))?;
        Ok(vec![json, parquet])
    }

    /// The key-value metadata of `manifest.parquet`: the table is of many exposures, whose
    /// identities are its rows, so it says what it is, who wrote it and which shard
    /// (docs/formats.md "Identity of a table").
    fn metadata(&self) -> Vec<(String, String)> {
        use crate::products::identity::{PRODUCT_KEY, VERSION_KEY};
        vec![
            (PRODUCT_KEY.into(), "manifest".into()),
            ("shard".into(), self.shard.clone()),
            (VERSION_KEY.into(), self.version.clone()),
        ]
    }

    /// The table: one row per entry; lists joined by `;` (checksums as `role=digest`),
    /// a missing exposure index as −1, a missing start as an empty string.
    fn columns(&self) -> Vec<(ColumnSpec, ColumnValues)> {
        let e = &self.entries;
        let s = |f: &dyn Fn(&Entry) -> String| ColumnValues::Str(e.iter().map(f).collect());
        vec![
            (ColumnSpec::str("night"), s(&|x| x.night.clone())),
            (ColumnSpec::str("exposure_id"), s(&|x| x.identity.clone())),
            (
                ColumnSpec::str("path"),
                s(&|x| x.path.display().to_string()),
            ),
            (
                ColumnSpec::i64("exposure_index"),
                ColumnValues::I64(
                    e.iter()
                        .map(|x| x.exposure.map_or(-1, |k| k as i64))
                        .collect(),
                ),
            ),
            (ColumnSpec::str("dpr_type"), s(&|x| x.dpr_type.clone())),
            (ColumnSpec::str("role"), s(&|x| x.role.clone())),
            (
                ColumnSpec::str("start"),
                s(&|x| x.start.clone().unwrap_or_default()),
            ),
            (ColumnSpec::str("status"), s(&|x| x.status.as_str().into())),
            (ColumnSpec::str("message"), s(&|x| x.message.clone())),
            (
                ColumnSpec::str("calib_set"),
                s(&|x| x.calib_set.clone().unwrap_or_default()),
            ),
            (
                ColumnSpec::str("sky"),
                s(&|x| x.sky.clone().unwrap_or_default()),
            ),
            (
                ColumnSpec::str("checksums"),
                s(&|x| {
                    x.checksums
                        .iter()
                        .map(|c| format!("{}={}", c.role, c.digest))
                        .collect::<Vec<_>>()
                        .join(";")
                }),
            ),
            (
                ColumnSpec::str("config_hash"),
                s(&|x| x.config_hash.clone()),
            ),
            (ColumnSpec::str("products"), s(&|x| x.products.join(";"))),
            (
                ColumnSpec::i64("dits"),
                ColumnValues::I64(e.iter().map(|x| x.dits as i64).collect()),
            ),
            (
                ColumnSpec::f64("wall_s"),
                ColumnValues::F64(e.iter().map(|x| x.wall_s).collect()),
            ),
            (
                ColumnSpec::bool("ran"),
                ColumnValues::Bool(e.iter().map(|x| x.ran).collect()),
            ),
        ]
    }
}
