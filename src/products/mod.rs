//! The products layer: what `gravity-ft replay` writes into its OUTDIR (per-DIT tables, PSDs,
//! residual tables, OIFITS, plots, `summary.json`), and what `fit-atmosphere` and
//! `identify-piezo` write, as library functions that take a job and return its summary,
//! without printing.
//!
//! It lived in the CLI until a batch had to run many replays in one process, in parallel
//! (DESIGN.md §11 "Batch"), and write exactly what the command writes: the CLI now only parses
//! flags into a job ([`replay::ReplayJob`]), shows progress and prints the
//! [`Summary`](summary::Summary). Errors are [`ProductError`]s that carry the same context the
//! CLI's messages always had. Behind the `products` feature (tables need `parquet`, summaries
//! `serde_json`, checksums `blake3`/`sha2`), so that the numerical core builds without them.
//!
//! - [`replay`]: the job, the core's setup from the calibrations, and [`replay::run`].
//! - [`observer`]: the streaming observer of the replayed DITs and the end of a replay.
//! - [`summary`]: `summary.json`, its text, the inputs' checksums.
//! - [`plots`]: the figures of `plots/`.
//! - [`atmosphere`]: `fit-atmosphere`'s `ar.fits` and its table copy.
//! - [`piezo`]: `identify-piezo`'s PIEZO_FIT product and Bode PNGs.
//! - [`identity`]: what a table product is of, in its key-value metadata.
//! - [`provenance`]: what made a FITS product, from what and when, in its primary header.
//! - [`staging`]: OUTDIR written atomically, and the registry of the staging directories being
//!   written that a signal handler empties.
//! - [`error`]: [`ProductError`] and the context it is built with.

pub mod atmosphere;
pub mod error;
pub mod identity;
pub mod observer;
pub mod piezo;
pub mod plots;
pub mod provenance;
pub mod replay;
pub mod staging;
pub mod summary;

pub use error::ProductError;
