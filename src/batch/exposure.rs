//! What `batch` needs to know of one exposure before reducing it: its identity, night, role,
//! instrument setup and start time, all from the headers (DESIGN.md §11 "Batch").

use crate::calib::{classify, Role};
use crate::io::mcap::ExposureInfo;
use crate::io::{DprType, ExposureSource, Header, Layout};
use crate::io::{ExposureIdentity, UtcTime};
use serde::Serialize;
use std::fmt;

/// What an exposure is for in a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchRole {
    /// Part of a calibration set (DARK, a FLAT, a P2VM pair, WAVE).
    Calibration(Role),
    /// A piezo (or delay-line) transfer function: `identify-piezo`.
    Piezo,
    /// An observation: `replay`, `fit-atmosphere`.
    Object,
    /// A background for the observations near it.
    Sky,
    /// Nothing the batch reduces (VLTITF, an unknown type).
    Other,
}

impl fmt::Display for BatchRole {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BatchRole::Calibration(r) => write!(f, "{r}"),
            BatchRole::Piezo => f.write_str("PIEZOTF"),
            BatchRole::Object => f.write_str("OBJECT"),
            BatchRole::Sky => f.write_str("SKY"),
            BatchRole::Other => f.write_str("other"),
        }
    }
}

/// The instrument setup a calibration set is valid for (DESIGN.md §11): frame rate, channels,
/// polarization, pixels per output, stations. Observations use sets of the same setup only.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct Setup {
    /// Frame rate (Hz, rounded to the integer: 909, 303, 97), 0 when the header has none.
    pub rate_hz: u32,
    /// Spectral channels.
    pub channels: usize,
    /// `COMBINED` or `SPLIT`.
    pub polarization: String,
    /// Pixels per output.
    pub nx: usize,
    /// `ESO ISS CONF STATION1..4`, joined by `-` (empty when absent).
    pub stations: String,
}

impl fmt::Display for Setup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} Hz, {} channels, {}, nx {}{}",
            self.rate_hz,
            self.channels,
            self.polarization,
            self.nx,
            if self.stations.is_empty() {
                String::new()
            } else {
                format!(", {}", self.stations)
            }
        )
    }
}

/// One exposure as the batch plans it.
#[derive(Debug, Clone)]
pub struct ExposureMeta {
    /// Where it is.
    pub source: ExposureSource,
    /// Its identity (file-system safe: it names the exposure's OUTDIR).
    pub identity: String,
    /// The night it belongs to (`YYYY-MM-DD`, the date of its evening).
    pub night: String,
    /// `ESO DPR TYPE`.
    pub dpr_type: Option<DprType>,
    /// Its role.
    pub role: BatchRole,
    /// Its instrument setup.
    pub setup: Setup,
    /// Start (UTC), when the header says.
    pub start: Option<UtcTime>,
    /// Frames.
    pub n_frames: usize,
    /// Duration (s): frames over the rate.
    pub duration_s: f64,
    /// `ESO FT ROBJ NAME`, else `OBJECT`.
    pub target: Option<String>,
}

impl ExposureMeta {
    /// Describe an exposure from its header and layout. `night_log_start_ns` is a night log's
    /// start of the exposure (ns since the Unix epoch), used when the header gives none.
    pub fn new(
        source: ExposureSource,
        header: &Header,
        layout: &Layout,
        n_frames: usize,
        night_log_start_ns: Option<u64>,
    ) -> ExposureMeta {
        let id = ExposureIdentity::from_header(header, &source, night_log_start_ns);
        let start = id.start;
        let dpr_type = id.dpr_type;
        let role = match classify(header) {
            Ok(r) => BatchRole::Calibration(r),
            Err(_) => match dpr_type {
                Some(DprType::Piezotf) => BatchRole::Piezo,
                Some(DprType::Object) => BatchRole::Object,
                Some(DprType::Sky) => BatchRole::Sky,
                _ => BatchRole::Other,
            },
        };
        let period = header.ft_period_s().filter(|p| *p > 0.0);
        let rate_hz = period.map_or(0, |p| (1.0 / p).round() as u32);
        let setup = Setup {
            rate_hz,
            channels: layout.wavelengths_m.len(),
            polarization: match layout.polarization {
                crate::instrument::Polarization::Combined => "COMBINED".into(),
                crate::instrument::Polarization::Split => "SPLIT".into(),
            },
            nx: layout.nx,
            stations: id.stations.clone(),
        };
        ExposureMeta {
            source,
            identity: id.exposure_id,
            night: id.night,
            dpr_type,
            role,
            setup,
            start,
            n_frames,
            duration_s: period.map_or(0.0, |p| n_frames as f64 * p),
            target: id.target,
        }
    }

    /// Describe exposure `info` of a night log (no frame is read).
    pub fn of_night_exposure(path: &std::path::Path, info: &ExposureInfo) -> ExposureMeta {
        ExposureMeta::new(
            ExposureSource {
                path: path.to_path_buf(),
                exposure: Some(info.index),
            },
            &info.header,
            &info.layout,
            info.n_frames,
            Some(info.start_ns),
        )
    }

    /// Seconds between the starts of two exposures (infinite when either has none).
    pub fn seconds_to(&self, other: &ExposureMeta) -> f64 {
        match (self.start, other.start) {
            (Some(a), Some(b)) => (a.ns() as f64 - b.ns() as f64).abs() * 1e-9,
            _ => f64::INFINITY,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nights_are_named_by_their_evening() {
        let night = |s| UtcTime::parse_iso(s).unwrap().night();
        assert_eq!(night("2026-12-11T00:15:00"), "2026-12-10");
        assert_eq!(night("2026-12-10T23:59:59.999"), "2026-12-10");
        assert_eq!(night("2026-12-11T11:59:59"), "2026-12-10");
        assert_eq!(night("2026-12-11T12:00:00"), "2026-12-11");
        assert_eq!(night("2027-01-01T03:00:00.000000Z"), "2026-12-31");
        assert!(UtcTime::parse_iso("2026-13-01T00:00:00").is_none());
        assert!(UtcTime::parse_iso("yesterday").is_none());
    }
}
