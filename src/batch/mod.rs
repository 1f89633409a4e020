//! `batch`: a night, a folder or an archive of nights in one command (DESIGN.md §1 item 5,
//! §11 "Batch"; issue #15).
//!
//! - [`exposure`]: what one exposure is (identity, night, role, setup, start) from its headers;
//! - [`plan`]: the inputs scanned and grouped into calibration sets and observations;
//! - [`shard`]: which part of the plan this process does (`--shard`, Slurm, Kubernetes);
//! - [`lock`]: one lock per unit of work, with a heartbeat, for batches sharing one OUT;
//! - [`manifest`]: every exposure's status, checksums, configuration hash and products.
//! - [`run`]: the plan carried out — sets, then observations, in parallel, resumable.

pub mod exposure;
pub mod lock;
pub mod manifest;
pub mod plan;
pub mod run;
pub mod shard;

use std::path::PathBuf;

/// An error that stops a whole batch (an exposure's own failure is recorded in the manifest
/// instead).
#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    /// An input that does not exist or cannot be listed.
    #[error("{path}: {message}")]
    Input {
        /// The input.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The output cannot be written.
    #[error("{path}: {message}")]
    Output {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Write `bytes` to `path` through a sibling temporary file renamed into place: the file is
/// complete or absent, never half-written.
///
/// # Errors
/// The file cannot be written.
pub fn atomic_write(path: &std::path::Path, bytes: &[u8]) -> Result<(), BatchError> {
    use std::io::Write;
    let err = |e: std::io::Error| BatchError::Output {
        path: path.into(),
        message: e.to_string(),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    // Unique across hosts sharing OUT (two pods are both process 1): host, process, time.
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let tmp = path.with_file_name(format!(
        ".{name}.{}-{}-{stamp}.tmp",
        lock::host_name(),
        std::process::id()
    ));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        err(e)
    })
}
