//! Input and output at the edges: recordings in the ESO FITS layout, MCAP night logs, products.
//!
//! - [`recording`]: the container-independent model of an exposure and the [`Recording`] trait;
//! - [`fits`]: ESO-layout FITS exposures (read and write) and generic FITS binary tables;
//! - [`mcap`]: night logs in MCAP with protobuf messages and embedded schemas.

pub mod columnar;
pub mod fits;
pub mod mcap;
pub mod oifits;
pub mod recording;
pub mod table;

pub use recording::{
    DetectorRegion, DprType, FrameBlock, Header, IoError, KeyValue, Keyword, Layout, Opdc,
    Recording,
};

use std::path::Path;

/// Open an exposure by its file name: `.fits`/`.fit` (ESO layout), or a night log `.mcap` with
/// `exposure` selecting one of its exposures (0-based; required when the night has several).
pub fn open_recording(path: &Path, exposure: Option<usize>) -> Result<Box<dyn Recording>, IoError> {
    if is_mcap(path) {
        let night = mcap::NightLog::open(path)?;
        let n = night.exposures().len();
        let i = match (exposure, n) {
            (Some(i), _) if i < n => i,
            (Some(i), _) => {
                return Err(IoError::File {
                    file: path.into(),
                    message: format!("exposure {i} requested, the night log has {n} (0..{n})"),
                })
            }
            (None, 1) => 0,
            (None, _) => {
                return Err(IoError::File {
                    file: path.into(),
                    message: format!("the night log has {n} exposures: choose one with --exposure"),
                })
            }
        };
        Ok(Box::new(night.exposure(i)?))
    } else {
        Ok(Box::new(fits::FitsRecording::open(path)?))
    }
}

/// True when the file name says MCAP.
pub fn is_mcap(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}
