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

/// Civil date (year, month 1–12, day 1–31) of a day count since 1970-01-01 (proleptic
/// Gregorian, the 400-year-era arithmetic of the civil calendar).
fn civil_from_days(days: i64) -> (i64, i64, i64) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// Days since 1970-01-01 of a civil date (the inverse of [`civil_from_days`]).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y.rem_euclid(400);
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

impl UtcTime {
    /// 2026-12-14T00:00:00 UTC: the start of a simulated exposure unless told otherwise.
    pub const DEFAULT_START: UtcTime = UtcTime(1_797_206_400 * NS_PER_S);

    /// From a civil date and time of day (UTC).
    pub fn from_civil(y: i64, m: i64, d: i64, hh: i64, mm: i64, ss: i64) -> UtcTime {
        UtcTime((days_from_civil(y, m, d) * 86_400 + hh * 3600 + mm * 60 + ss) * NS_PER_S)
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

    fn parts(self) -> (i64, i64, i64, i64, i64, i64, i64) {
        let days = self.0.div_euclid(NS_PER_DAY);
        let rem = self.0.rem_euclid(NS_PER_DAY);
        let (y, m, d) = civil_from_days(days);
        let s = rem / NS_PER_S;
        (y, m, d, s / 3600, s / 60 % 60, s % 60, rem % NS_PER_S)
    }

    /// `YYYY-MM-DDThh:mm:ss.ffffff` (microseconds, truncated): `ESO PCR ACQ START` and
    /// `DATE-OBS` of a simulated exposure.
    pub fn iso_us(self) -> String {
        let (y, m, d, hh, mm, ss, ns) = self.parts();
        format!(
            "{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}.{:06}",
            ns / 1000
        )
    }

    /// `YYYY-MM-DDThh:mm:ss.fff` (milliseconds, truncated): the form of an ESO ARCFILE's time.
    pub fn iso_ms(self) -> String {
        let (y, m, d, hh, mm, ss, ns) = self.parts();
        format!(
            "{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}.{:03}",
            ns / 1_000_000
        )
    }

    /// `YYYY-MM-DDThh:mm:ss` (whole seconds, truncated): `ESO TPL START`.
    pub fn iso_s(self) -> String {
        let (y, m, d, hh, mm, ss, _) = self.parts();
        format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}")
    }

    /// The ESO archive name of an exposure starting now: `GRAVI.YYYY-MM-DDThh:mm:ss.fff`.
    pub fn arcfile_stem(self) -> String {
        format!("GRAVI.{}", self.iso_ms())
    }

    /// The night this instant belongs to, `YYYY-MM-DD`: the date of the instant minus 12 h, as
    /// ESO's archive groups the nights at Paranal (DESIGN.md §11 "Batch").
    pub fn night(self) -> String {
        let (y, m, d, ..) = UtcTime(self.0 - NS_PER_DAY / 2).parts();
        format!("{y:04}-{m:02}-{d:02}")
    }

    /// Parse `YYYY-MM-DDThh:mm:ss[.f…]` (UTC, up to nanoseconds); `None` for anything else.
    pub fn parse_iso(s: &str) -> Option<UtcTime> {
        let s = s.trim();
        let (date, time) = s.split_once('T')?;
        let mut d = date.splitn(3, '-');
        let y: i64 = d.next()?.parse().ok()?;
        let m: i64 = d.next()?.parse().ok()?;
        let day: i64 = d.next()?.parse().ok()?;
        let mut t = time.splitn(3, ':');
        let hh: i64 = t.next()?.parse().ok()?;
        let mm: i64 = t.next()?.parse().ok()?;
        let sec = t.next()?;
        let (whole, frac) = sec.split_once('.').unwrap_or((sec, ""));
        let ss: i64 = whole.parse().ok()?;
        if !(1..=12).contains(&m)
            || !(1..=31).contains(&day)
            || !(0..24).contains(&hh)
            || !(0..60).contains(&mm)
            || !(0..61).contains(&ss)
            || frac.len() > 9
            || !frac.bytes().all(|b| b.is_ascii_digit())
        {
            return None;
        }
        let ns: i64 = if frac.is_empty() {
            0
        } else {
            format!("{frac:0<9}").parse().ok()?
        };
        Some(UtcTime(UtcTime::from_civil(y, m, day, hh, mm, ss).0 + ns))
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
        assert_eq!(UtcTime::from_civil(2026, 12, 14, 0, 0, 0), t);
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
        for bad in [
            "",
            "2026-12-14",
            "2026-13-01T00:00:00",
            "2026-12-14T24:00:00",
            "x",
        ] {
            assert_eq!(UtcTime::parse_iso(bad), None, "{bad}");
        }
    }
}
