//! `batch`: a night, a folder or an archive of nights in one command (DESIGN.md §1 item 5,
//! §11 "Batch"; issue #15).
//!
//! - [`exposure`]: what one exposure is (identity, night, role, setup, start) from its headers;
//! - [`plan`]: the inputs scanned and grouped into calibration sets and observations;
//! - [`shard`]: which part of the plan this process does (`--shard`, Slurm, Kubernetes);
//! - [`lock`]: one lock per unit of work, with a heartbeat, for batches sharing one OUT.

pub mod exposure;
pub mod lock;
pub mod plan;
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
