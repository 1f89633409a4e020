//! UTC instants as the headers write them (DESIGN.md §11 "Raw files"): `ESO PCR ACQ START`,
//! `DATE-OBS`, `MJD-OBS`, `ESO TPL START`, and the night an exposure belongs to ("Batch": the
//! date of DATE-OBS minus 12 h).
//!
//! [`UtcTime`] counts nanoseconds since 1970-01-01T00:00:00 UTC without leap seconds (the MCAP
//! log time of a night log is the same count), so that the MJD is the closed form
//! `40587 + ns / 86 400 × 10⁹` (MJD 40587 = 1970-01-01).

use serde::{Deserialize, Serialize};
use std::fmt;

const NS_PER_S: i64 = 1_000_000_000;
const NS_PER_DAY: i64 = 86_400 * NS_PER_S;
/// MJD of 1970-01-01T00:00:00 UTC.
pub const MJD_UNIX_EPOCH: f64 = 40587.0;

/// A UTC instant, nanoseconds since the Unix epoch (no leap seconds).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct UtcTime(pub i64);

/// The instant as chrono's calendar sees it (proleptic Gregorian, no leap seconds).
fn naive(t: UtcTime) -> chrono::NaiveDateTime {
    chrono::DateTime::from_timestamp_nanos(t.0).naive_utc()
}

impl UtcTime {
    /// 2026-12-14T00:00:00 UTC: the start of a simulated exposure unless told otherwise.
    pub const DEFAULT_START: UtcTime = UtcTime(1_797_206_400 * NS_PER_S);

    /// From a civil date and time of day (UTC); `None` for a date or time that does not exist.
    pub fn from_civil(y: i32, m: u32, d: u32, hh: u32, mm: u32, ss: u32) -> Option<UtcTime> {
        chrono::NaiveDate::from_ymd_opt(y, m, d)?
            .and_hms_opt(hh, mm, ss)?
            .and_utc()
            .timestamp_nanos_opt()
            .map(UtcTime)
    }

    /// From a modified Julian date (days), to the nanosecond.
    pub fn from_mjd(mjd: f64) -> UtcTime {
        UtcTime(((mjd - MJD_UNIX_EPOCH) * NS_PER_DAY as f64).round() as i64)
    }

    /// Nanoseconds since the Unix epoch.
    pub fn ns(self) -> i64 {
        self.0
    }

    /// This instant plus `s` seconds (rounded to the nanosecond).
    pub fn plus_seconds(self, s: f64) -> UtcTime {
        UtcTime(self.0 + (s * 1e9).round() as i64)
    }

    /// Rounded to the nearest millisecond (the precision of an ARCFILE name, so that a start
    /// written to the µs in `ESO PCR ACQ START` is exact).
    pub fn round_ms(self) -> UtcTime {
        UtcTime((self.0 as f64 / 1e6).round() as i64 * 1_000_000)
    }

    /// Modified Julian date (days).
    pub fn mjd(self) -> f64 {
        let days = self.0.div_euclid(NS_PER_DAY);
        let rem = self.0.rem_euclid(NS_PER_DAY);
        MJD_UNIX_EPOCH + days as f64 + rem as f64 / NS_PER_DAY as f64
    }

    /// The instant written with a chrono `strftime` pattern (UTC), e.g. `%H%M%S`.
    pub fn format(self, pattern: &str) -> String {
        naive(self).format(pattern).to_string()
    }

    /// `YYYY-MM-DDThh:mm:ss.ffffff` (microseconds, truncated): `ESO PCR ACQ START` and
    /// `DATE-OBS` of a simulated exposure.
    pub fn iso_us(self) -> String {
        self.format("%Y-%m-%dT%H:%M:%S%.6f")
    }

    /// `YYYY-MM-DDThh:mm:ss.fff` (milliseconds, truncated): the form of an ESO ARCFILE's time.
    pub fn iso_ms(self) -> String {
        self.format("%Y-%m-%dT%H:%M:%S%.3f")
    }

    /// `YYYY-MM-DDThh:mm:ss` (whole seconds, truncated): `ESO TPL START`.
    pub fn iso_s(self) -> String {
        self.format("%Y-%m-%dT%H:%M:%S")
    }

    /// The ESO archive name of an exposure starting now: `GRAVI.YYYY-MM-DDThh:mm:ss.fff`.
    pub fn arcfile_stem(self) -> String {
        format!("GRAVI.{}", self.iso_ms())
    }

    /// The night this instant belongs to, `YYYY-MM-DD`: the date of the instant minus 12 h, as
    /// ESO's archive groups the nights at Paranal (DESIGN.md §11 "Batch").
    pub fn night(self) -> String {
        UtcTime(self.0 - NS_PER_DAY / 2).format("%Y-%m-%d")
    }

    /// Parse `YYYY-MM-DD[Thh:mm:ss[.f…]]` (UTC, up to nanoseconds; a trailing `Z` allowed), the
    /// forms of `DATE-OBS` and `ESO PCR ACQ START`; `None` for anything else, a date that does
    /// not exist (30 February) included.
    pub fn parse_iso(s: &str) -> Option<UtcTime> {
        let s = s.trim();
        let s = s.strip_suffix('Z').unwrap_or(s);
        let t = chrono::NaiveDateTime::parse_from_str(s, "%Y-%m-%dT%H:%M:%S%.f")
            .ok()
            .or_else(|| {
                chrono::NaiveDate::parse_from_str(s, "%Y-%m-%d")
                    .ok()
                    .and_then(|d| d.and_hms_opt(0, 0, 0))
            })?;
        t.and_utc().timestamp_nanos_opt().map(UtcTime)
    }
}

impl fmt::Display for UtcTime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.iso_us())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::oifits::iso_to_mjd;

    #[test]
    fn default_start_is_mjd_61388() {
        let t = UtcTime::DEFAULT_START;
        assert_eq!(t.iso_us(), "2026-12-14T00:00:00.000000");
        // 2026-12-14 is 20 801 days after 1970-01-01 (56 years with 14 leap days, 1972…2024,
        // = 20 454, plus the 347 days of 2026 before 14 December): MJD 40587 + 20801 = 61388.
        assert_eq!(t.mjd(), 61388.0);
        assert_eq!(UtcTime::from_civil(2026, 12, 14, 0, 0, 0), Some(t));
        assert_eq!(UtcTime::from_civil(2026, 2, 30, 0, 0, 0), None);
        assert_eq!(UtcTime::from_mjd(61388.5).iso_s(), "2026-12-14T12:00:00");
        assert_eq!(t.night(), "2026-12-13");
        assert_eq!(t.plus_seconds(12.0 * 3600.0).night(), "2026-12-14");
        assert_eq!(t.arcfile_stem(), "GRAVI.2026-12-14T00:00:00.000");
        assert_eq!(t.iso_s(), "2026-12-14T00:00:00");
    }

    #[test]
    fn iso_round_trip_and_mjd_agree_with_the_oifits_closed_form() {
        for ns in [
            0i64,
            1_797_206_400_123_456_789,
            1_797_206_400_000_000_000 + 86_399_999_999_999,
            951_782_400_000_000_000, // 2000-02-29
            -86_400_000_000_000,
        ] {
            let t = UtcTime(ns);
            let back = UtcTime::parse_iso(&t.iso_us()).unwrap();
            assert_eq!(back.0, ns - ns.rem_euclid(1000), "{t}");
            let m = iso_to_mjd(&t.iso_us()).unwrap();
            assert!(
                (m - t.mjd()).abs() * 86_400.0 < 1e-5,
                "{t}: {m} vs {}",
                t.mjd()
            );
        }
        assert_eq!(
            UtcTime(951_782_400_000_000_000).iso_s(),
            "2000-02-29T00:00:00"
        );
        // A date alone is its midnight (old FITS headers write DATE-OBS so).
        assert_eq!(
            UtcTime::parse_iso("2026-12-14"),
            Some(UtcTime::DEFAULT_START)
        );
        for bad in [
            "",
            "2026-12",
            "2026-13-01T00:00:00",
            "2026-12-14T24:00:00",
            "2026-02-30T00:00:00",
            "x",
        ] {
            assert_eq!(UtcTime::parse_iso(bad), None, "{bad}");
        }
    }
}
