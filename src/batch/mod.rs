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
    crate::io::atomic::write_bytes(path, bytes, true).map_err(|e| BatchError::Output {
        path: path.into(),
        message: e.message,
    })
}
