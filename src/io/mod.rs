//! Input and output at the edges: recordings in the ESO FITS layout, MCAP night logs, products.
//!
//! - [`recording`]: the container-independent model of an exposure and the [`Recording`] trait;
//! - [`fits`]: ESO-layout FITS exposures (read and write) and generic FITS binary tables;
//! - [`mcap`]: night logs in MCAP with protobuf messages and embedded schemas;
//! - [`selection`]: `--exposure` over night logs, and the exposures a list of inputs names;
//! - `parquet_pages` (feature `parquet`): the page headers of Parquet column chunks, checked
//!   before the `parquet` crate decodes them.

pub mod atomic;
pub mod columnar;
pub mod fits;
pub mod identity;
pub mod mcap;
pub mod oifits;
#[cfg(feature = "parquet")]
pub mod parquet_pages;
pub mod recording;
pub mod selection;
pub mod table;
pub mod utc;

pub use identity::ExposureIdentity;
pub use recording::{
    DetectorRegion, DprType, FrameBlock, Header, IoError, KeyValue, Keyword, Layout, Opdc,
    Recording,
};
pub use selection::{ExposureSelection, ExposureSource};
pub use utc::UtcTime;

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
                    message: format!(
                        "exposure {i} requested, the night log has {n} (0 to {})",
                        n.saturating_sub(1)
                    ),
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
        // A FITS file is one exposure: an exposure number would be silently ignored and then
        // recorded as if it had chosen something.
        if let Some(i) = exposure {
            return Err(IoError::File {
                file: path.into(),
                message: format!(
                    "--exposure {i} is for night logs (.mcap); a FITS recording is one exposure"
                ),
            });
        }
        Ok(Box::new(fits::FitsRecording::open(path)?))
    }
}

/// True when the file name says MCAP.
pub fn is_mcap(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

/// Hands a whole file to `f`, in order, in pieces of at most 1 MiB, and returns its length: for
/// checksums of inputs that are hundreds of MB. The pieces are read into one buffer, reused,
/// rather than handed out from a memory map released behind the checksum: the copy costs no
/// more than the page faults of a second mapping of the file (a replay of a 206 MB exposure
/// took 1.4 to 2.7 % less CPU time on average over three runs of 8 to 12 alternating pairs,
/// within the machine's noise), there is no `unsafe`, and a file truncated meanwhile is an
/// error rather than the end of the process (`SIGBUS`).
///
/// # Errors
/// The file cannot be opened or read.
pub fn for_each_piece(path: &Path, f: &mut dyn FnMut(&[u8])) -> std::io::Result<u64> {
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = match file.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if n == 0 {
            return Ok(bytes);
        }
        bytes += n as u64;
        f(&buf[..n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every byte, in order, whatever the size (empty, one piece, several and a partial one).
    #[test]
    fn for_each_piece_hands_over_the_whole_file() {
        let dir = std::env::temp_dir().join(format!("gft-pieces-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for len in [
            0usize,
            1,
            4096,
            (1 << 20) + 4099,
            3 * (1 << 20),
            (8 << 20) + 17,
        ] {
            let want: Vec<u8> = (0..len).map(|i| (i * 31 % 251) as u8).collect();
            let path = dir.join(format!("f{len}"));
            std::fs::write(&path, &want).unwrap();
            let mut got = Vec::with_capacity(len);
            let mut pieces = 0;
            let n = for_each_piece(&path, &mut |p| {
                assert!(!p.is_empty() && p.len() <= 1 << 20);
                pieces += 1;
                got.extend_from_slice(p);
            })
            .unwrap();
            assert_eq!(n, len as u64);
            assert_eq!(got, want, "{len} bytes");
            // A read may return less than asked for, never more.
            assert!(pieces >= len.div_ceil(1 << 20), "{len} bytes");
        }
        // Not a regular file.
        let n = for_each_piece(Path::new("/dev/null"), &mut |_| panic!("no bytes")).unwrap();
        assert_eq!(n, 0);
        let e = for_each_piece(&dir.join("missing"), &mut |_| {}).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::NotFound);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
