//! The fuzz targets of gravity-ft's readers (fuzz/README.md); the entry points are in
//! `targets.rs`, which the normal test suite also includes to replay `fuzz/regressions/`.

#[path = "targets.rs"]
pub mod targets;
