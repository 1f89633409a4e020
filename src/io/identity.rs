//! Who an exposure is, from its header alone (DESIGN.md §11 "Batch", "Products"): its identity
//! (the ARCFILE-like name that names its OUTDIR), its night (DATE-OBS − 12 h), its DPR TYPE,
//! target, coordinates, MJD, stations, telescope type and frame rate.
//!
//! One function, [`ExposureIdentity::from_header`], so that the batch's plan (which names the
//! OUTDIRs, `crate::batch::exposure`) and the products' tables (their key-value metadata and
//! their `night`/`exposure_id` columns, `crate::products`) cannot disagree. Here, in `io`, and
//! not in the `batch` feature, because a standalone `replay` needs it as much as a batch.

use super::recording::{DprType, Header};
use super::selection::ExposureSource;
use super::UtcTime;

/// What an exposure is, from its header (and, for a night log, its place and start).
#[derive(Debug, Clone, PartialEq)]
pub struct ExposureIdentity {
    /// The identity: `ARCFILE` without `.fits` where the header has one, else night + file (+
    /// exposure index) + DPR TYPE + start time; file-system safe (it names the OUTDIR).
    pub exposure_id: String,
    /// `YYYY-MM-DD`, the date of the exposure's evening (its start − 12 h); `unknown-night`
    /// without a start.
    pub night: String,
    /// `ESO DPR TYPE`, its first word as the readers classify it (`OBJECT` for
    /// `OBJECT,SINGLE`); None when absent or unknown.
    pub dpr_type: Option<DprType>,
    /// `ESO FT ROBJ NAME`, else `OBJECT` (None when both are absent or blank).
    pub target: Option<String>,
    /// `RA` (deg, J2000), NaN when absent.
    pub ra_deg: f64,
    /// `DEC` (deg, J2000), NaN when absent.
    pub dec_deg: f64,
    /// `MJD-OBS`, else the MJD of the start, else NaN.
    pub mjd_obs: f64,
    /// `ESO ISS CONF STATION1..4` joined by `-` (empty when absent).
    pub stations: String,
    /// `UT` or `AT` (from `TELESCOP`, else the stations), empty when neither says.
    pub telescope: String,
    /// Frame rate (Hz) from `ESO FT RATE` (the frame period), NaN when absent.
    pub rate_hz: f64,
    /// Start (UTC): `DATE-OBS`, else `ESO PCR ACQ START`, else a night log's acquisition start.
    pub start: Option<UtcTime>,
}

/// Keeps letters, digits and `._-` of `s` (others become `_`), so that an identity taken from
/// a header can name a directory and never a path elsewhere.
pub fn file_safe(s: &str) -> String {
    let t: String = s
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let t = t.trim_start_matches('.').to_string();
    if t.is_empty() {
        "exposure".into()
    } else {
        t
    }
}

/// The start of an exposure: `DATE-OBS`, else `ESO PCR ACQ START`.
pub fn start_of(header: &Header) -> Option<UtcTime> {
    header
        .string("DATE-OBS")
        .and_then(UtcTime::parse_iso)
        .or_else(|| {
            header
                .string("ESO PCR ACQ START")
                .and_then(UtcTime::parse_iso)
        })
}

/// `UT` or `AT`: ESO's `TELESCOP` (`ESO-VLTI-U1234`, `ESO-VLTI-A1234`), else the stations
/// (`U1`…`U4` are the unit telescopes' own; every other VLTI station is an AT's).
fn telescope_type(header: &Header, stations: &[String]) -> String {
    if let Some(t) = header.string("TELESCOP").map(str::trim) {
        if let Some(kind) = t.strip_prefix("ESO-VLTI-").and_then(|r| r.chars().next()) {
            match kind {
                'U' => return "UT".into(),
                'A' => return "AT".into(),
                _ => {}
            }
        }
    }
    if stations.len() == 4 {
        let ut = |s: &String| s.starts_with('U') && s[1..].parse::<u8>().is_ok_and(|n| n <= 4);
        return if stations.iter().all(ut) { "UT" } else { "AT" }.into();
    }
    String::new()
}

impl ExposureIdentity {
    /// The identity of the exposure at `source` with primary header `header`;
    /// `acquisition_start_ns` is a night log's start of the exposure (ns since the Unix epoch),
    /// used when the header gives none.
    pub fn from_header(
        header: &Header,
        source: &ExposureSource,
        acquisition_start_ns: Option<u64>,
    ) -> ExposureIdentity {
        let start = start_of(header).or_else(|| acquisition_start_ns.map(|ns| UtcTime(ns as i64)));
        let dpr_type = header.dpr_type();
        let night = start.map_or_else(|| "unknown-night".to_string(), UtcTime::night);
        let kind = dpr_type.map_or("UNKNOWN", |t| t.as_str());
        let exposure_id = match header.string("ARCFILE").map(str::trim) {
            Some(a) if !a.is_empty() => file_safe(a.strip_suffix(".fits").unwrap_or(a)),
            _ => {
                let stem = |default: &str| {
                    source
                        .path
                        .file_stem()
                        .map_or(default.into(), |s| s.to_string_lossy().to_string())
                };
                let place = match source.exposure {
                    Some(k) => format!("{}-{k:03}", stem("night")),
                    None => stem("exposure"),
                };
                let time = start.map_or("nostart".into(), |t| t.format("%H%M%S"));
                file_safe(&format!("{night}_{place}_{kind}_{time}"))
            }
        };
        let target = header
            .string("ESO FT ROBJ NAME")
            .or_else(|| header.string("OBJECT"))
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty());
        let stations: Vec<String> = (1..=4)
            .filter_map(|t| header.string(&format!("ESO ISS CONF STATION{t}")))
            .map(|s| s.trim().to_string())
            .collect();
        let finite = |x: Option<f64>| x.filter(|v| v.is_finite()).unwrap_or(f64::NAN);
        let mjd_obs = header
            .float("MJD-OBS")
            .filter(|m| m.is_finite() && *m > 0.0)
            .or_else(|| start.map(UtcTime::mjd))
            .unwrap_or(f64::NAN);
        ExposureIdentity {
            exposure_id,
            night,
            dpr_type,
            target,
            ra_deg: finite(header.float("RA")),
            dec_deg: finite(header.float("DEC")),
            mjd_obs,
            telescope: telescope_type(header, &stations),
            stations: stations.join("-"),
            rate_hz: finite(header.ft_period_s().filter(|p| *p > 0.0).map(|p| 1.0 / p)),
            start,
        }
    }

    /// The identity as the key-value metadata of a table product (docs/formats.md "Identity
    /// of a table"): every key always present, so that tables of real and simulated
    /// exposures, with and without a target, have the same keys; an unknown text is empty, an
    /// unknown number `NaN`; numbers in Rust's shortest round-trip form.
    pub fn key_values(&self) -> Vec<(String, String)> {
        let num = |x: f64| format!("{x:?}");
        vec![
            ("night".into(), self.night.clone()),
            ("exposure_id".into(), self.exposure_id.clone()),
            (
                "dpr_type".into(),
                self.dpr_type.map_or(String::new(), |t| t.as_str().into()),
            ),
            ("target".into(), self.target.clone().unwrap_or_default()),
            ("ra_deg".into(), num(self.ra_deg)),
            ("dec_deg".into(), num(self.dec_deg)),
            ("mjd_obs".into(), num(self.mjd_obs)),
            (
                "date_obs".into(),
                self.start.map_or(String::new(), UtcTime::iso_ms),
            ),
            ("stations".into(), self.stations.clone()),
            ("telescope".into(), self.telescope.clone()),
            ("rate_hz".into(), num(self.rate_hz)),
        ]
    }
}

/// The keys of [`ExposureIdentity::key_values`], in their order.
pub const IDENTITY_KEYS: [&str; 11] = [
    "night",
    "exposure_id",
    "dpr_type",
    "target",
    "ra_deg",
    "dec_deg",
    "mjd_obs",
    "date_obs",
    "stations",
    "telescope",
    "rate_hz",
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::KeyValue;
    use std::path::PathBuf;

    fn header(cards: &[(&str, KeyValue)]) -> Header {
        let mut h = Header::default();
        for (k, v) in cards {
            h.set(k, v.clone(), "");
        }
        h
    }

    fn fits(name: &str) -> ExposureSource {
        ExposureSource {
            path: PathBuf::from(name),
            exposure: None,
        }
    }

    #[test]
    fn identities_are_safe_names() {
        assert_eq!(
            file_safe("GRAVI.2026-12-14T00:00:00.000"),
            "GRAVI.2026-12-14T00_00_00.000"
        );
        assert_eq!(file_safe("../../etc/passwd"), "_.._etc_passwd");
        assert_eq!(file_safe("..."), "exposure");
        assert_eq!(file_safe(" "), "exposure");
    }

    #[test]
    fn identity_of_an_eso_header() {
        let s = |x: &str| KeyValue::Str(x.into());
        let h = header(&[
            ("ARCFILE", s("GRAVI.2026-12-11T00:15:00.000.fits")),
            ("DATE-OBS", s("2026-12-11T00:15:00.000")),
            ("MJD-OBS", KeyValue::Float(61385.0104166667)),
            ("ESO DPR TYPE", s("OBJECT,SINGLE")),
            ("OBJECT", s("HD 1234")),
            ("ESO FT ROBJ NAME", s("HD 1234 A")),
            ("RA", KeyValue::Float(83.5)),
            ("DEC", KeyValue::Float(-5.25)),
            ("TELESCOP", s("ESO-VLTI-A1234")),
            ("ESO FT RATE", KeyValue::Float(0.0011)),
            ("ESO ISS CONF STATION1", s("A0")),
            ("ESO ISS CONF STATION2", s("G1")),
            ("ESO ISS CONF STATION3", s("J2")),
            ("ESO ISS CONF STATION4", s("K0")),
        ]);
        let id = ExposureIdentity::from_header(&h, &fits("/data/x.fits"), None);
        // The ARCFILE without `.fits`, made file-system safe; the night of 00:15 UTC is the
        // evening before.
        assert_eq!(id.exposure_id, "GRAVI.2026-12-11T00_15_00.000");
        assert_eq!(id.night, "2026-12-10");
        assert_eq!(id.dpr_type, Some(DprType::Object));
        assert_eq!(id.target.as_deref(), Some("HD 1234 A"));
        assert_eq!((id.ra_deg, id.dec_deg), (83.5, -5.25));
        assert_eq!(id.mjd_obs, 61385.0104166667);
        assert_eq!(id.stations, "A0-G1-J2-K0");
        assert_eq!(id.telescope, "AT");
        assert!((id.rate_hz - 909.0909).abs() < 1e-3);
        let kv = id.key_values();
        let keys: Vec<&str> = kv.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(keys, IDENTITY_KEYS);
        assert_eq!(kv[6].1, "61385.0104166667");
        assert_eq!(kv[7].1, "2026-12-11T00:15:00.000");
    }

    #[test]
    fn identity_without_arcfile_or_coordinates() {
        let s = |x: &str| KeyValue::Str(x.into());
        // A UT configuration told by its stations alone; no MJD-OBS: the start's MJD.
        let h = header(&[
            ("ESO PCR ACQ START", s("2026-12-10T23:00:00")),
            ("ESO DPR TYPE", s("SKY")),
            ("ESO ISS CONF STATION1", s("U1")),
            ("ESO ISS CONF STATION2", s("U2")),
            ("ESO ISS CONF STATION3", s("U3")),
            ("ESO ISS CONF STATION4", s("U4")),
        ]);
        let source = ExposureSource {
            path: PathBuf::from("/n/night.mcap"),
            exposure: Some(7),
        };
        let id = ExposureIdentity::from_header(&h, &source, None);
        assert_eq!(id.exposure_id, "2026-12-10_night-007_SKY_230000");
        assert_eq!(id.telescope, "UT");
        assert!(id.ra_deg.is_nan() && id.rate_hz.is_nan());
        // 2026-12-10T23:00 UTC: MJD 61384 + 23/24.
        assert!((id.mjd_obs - (61384.0 + 23.0 / 24.0)).abs() < 1e-9);
        let kv = id.key_values();
        assert_eq!(kv[3], ("target".into(), String::new()));
        assert_eq!(kv[4], ("ra_deg".into(), "NaN".into()));
        // Nothing at all: a night log's start, else no night.
        let empty = ExposureIdentity::from_header(&Header::default(), &fits("a.fits"), None);
        assert_eq!(empty.night, "unknown-night");
        assert_eq!(empty.exposure_id, "unknown-night_a_UNKNOWN_nostart");
        assert_eq!(empty.telescope, "");
        let ns = 1_796_947_200_000_000_000u64; // 2026-12-11T00:00:00Z
        let logged = ExposureIdentity::from_header(&Header::default(), &source, Some(ns));
        assert_eq!(logged.night, "2026-12-10");
    }
}
