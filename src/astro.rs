//! Projected baselines: the (u, v, w) of a pair of VLTI stations towards a target at an instant
//! (DESIGN.md §11 "Products", OIFITS bullet).
//!
//! The convention is the one DESIGN.md §11 states for the ESO GRAVITY pipeline's
//! `gravi_eop_pointing_uv` (`gravi_eop.c`):
//!
//! - station coordinates `STAXYZ` are in ESO's [West, South, Up] frame (m, relative to the
//!   array centre); the baseline of a row is `STAXYZ[STA_INDEX[1]] − STAXYZ[STA_INDEX[0]]`,
//!   turned to local [East, North, Up] by `E = −W`, `N = −S` ([`wsu_to_enu`]);
//! - the target's apparent place (true equator and equinox of date) from its ICRS (J2000)
//!   RA/DEC through ERFA — here the pure-Rust `erfa` crate (0.2), which has the IAU 2006/2000A
//!   bias-precession-nutation matrix (`eraPnm06a`), the Greenwich apparent sidereal time
//!   (`eraGst06a`) and the Earth's barycentric velocity (`eraEpv00`) but no apparent-place
//!   routine (`eraAtci13`): [`apparent_ra_dec`] applies the annual aberration (the Lorentz
//!   transformation of `eraAb`, without the Sun's light deflection: at most a few mas away from
//!   the Sun, under 0.002 mm on a 130 m baseline) and then that matrix;
//! - dUT1 = 0 (UT1 = UTC) and no polar motion (no EOP table); TT = UTC + (TAI − UTC) + 32.184 s;
//! - the hour angle `H = GAST + λ − α_app` with λ the site's east longitude (`ESO ISS GEOLON`,
//!   default Paranal 70°24′15″ W) and the latitude φ (`ESO ISS GEOLAT`, default 24°37′38″ S);
//! - the baseline in equatorial components, `X` towards (H = 0, δ = 0), `Y` towards
//!   (H = −6 h, δ = 0), `Z` towards the pole:
//!   `X = −sin φ·N + cos φ·U`, `Y = E`, `Z = cos φ·N + sin φ·U`, and
//!
//!   ```text
//!   u =  sin H·X + cos H·Y
//!   v = −sin δ cos H·X + sin δ sin H·Y + cos δ·Z
//!   w =  cos δ cos H·X − cos δ sin H·Y + sin δ·Z
//!   ```
//!
//!   (u towards the east and v towards the north on the plane of the sky, w towards the
//!   target; Thompson, Moran & Swenson, "Interferometry and Synthesis in Radio Astronomy",
//!   Eq. 4.1).
//!
//! Station coordinates of named VLTI stations ([`vlti_station_wsu`]) come from ESO's public
//! "VLTI Station Position Technical Data" (<https://www.eso.org/observing/etc/doc/viscalc/vltistations.html>):
//! each station's platform coordinates (p, q), turned to the geographic grid by the platform
//! rotation ν = −18.984° as that page gives it (`e = p cos ν + q sin ν`, `n = q cos ν − p sin ν`),
//! then to [W, S, U] = (−e, −n, up). The page gives no height: the AT stations take
//! `ESO ISS CONF T{n}Z` = 4.5397 m of the ESO pipeline's products in `testdata/eso/`; the UTs 0
//! (all four alike, so that no UT baseline depends on it). A header's own `ESO ISS CONF
//! T{n}X/Y/Z` always take precedence (the ESO test products in `testdata/eso/` carry
//! coordinates that are not those of the stations they name). Other stations are unknown
//! (`None`): their baselines are never invented.

use crate::io::recording::Header;
use std::f64::consts::PI;

/// Site of the array (geodetic, WGS84).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Site {
    /// Geodetic latitude (deg, north positive).
    pub lat_deg: f64,
    /// Longitude (deg, east positive).
    pub lon_deg: f64,
    /// Height above the ellipsoid (m).
    pub elev_m: f64,
}

/// Paranal as DESIGN.md §11 states it: 24°37′38″ S, 70°24′15″ W, 2635 m.
pub const PARANAL: Site = Site {
    lat_deg: -(24.0 + 37.0 / 60.0 + 38.0 / 3600.0),
    lon_deg: -(70.0 + 24.0 / 60.0 + 15.0 / 3600.0),
    elev_m: 2635.0,
};

impl Site {
    /// The site of a recording: `ESO ISS GEOLAT/GEOLON/GEOELEV`, each defaulting to
    /// [`PARANAL`]'s value when absent or not finite.
    pub fn from_header(h: &Header) -> Site {
        let get = |k: &str, d: f64| h.float(k).filter(|v| v.is_finite()).unwrap_or(d);
        Site {
            lat_deg: get("ESO ISS GEOLAT", PARANAL.lat_deg),
            lon_deg: get("ESO ISS GEOLON", PARANAL.lon_deg),
            elev_m: get("ESO ISS GEOELEV", PARANAL.elev_m),
        }
    }
}

/// Platform coordinates (p, q) (m) of the VLTI stations, from ESO's "VLTI Station Position
/// Technical Data" (see the module documentation).
const VLTI_STATIONS_PQ: [(&str, f64, f64); 38] = [
    ("A0", -32.001, -48.013),
    ("A1", -32.001, -64.021),
    ("B0", -23.991, -48.019),
    ("B1", -23.991, -64.011),
    ("B2", -23.991, -72.011),
    ("B3", -23.991, -80.029),
    ("B4", -23.991, -88.013),
    ("B5", -23.991, -96.012),
    ("C0", -16.002, -48.013),
    ("C1", -16.002, -64.011),
    ("C2", -16.002, -72.019),
    ("C3", -16.002, -80.010),
    ("D0", 0.010, -48.012),
    ("D1", 0.010, -80.015),
    ("D2", 0.010, -96.012),
    ("E0", 16.011, -48.016),
    ("G0", 32.017, -48.0172),
    ("G1", 32.020, -112.010),
    ("G2", 31.995, -24.003),
    ("H0", 64.015, -48.007),
    ("I1", 72.001, -87.997),
    ("J1", 88.016, -71.992),
    ("J2", 88.016, -96.005),
    ("J3", 88.016, 7.996),
    ("J4", 88.016, 23.993),
    ("J5", 88.016, 47.987),
    ("J6", 88.016, 71.990),
    ("K0", 96.002, -48.006),
    ("L0", 104.021, -47.998),
    ("M0", 112.013, -48.000),
    ("U1", -16.000, -16.000),
    ("U2", 24.000, 24.000),
    ("U3", 64.0013, 47.9725),
    ("U4", 112.000, 8.000),
    // The UTs' names as `ESO ISS CONF STATION{n}` may also spell them.
    ("UT1", -16.000, -16.000),
    ("UT2", 24.000, 24.000),
    ("UT3", 64.0013, 47.9725),
    ("UT4", 112.000, 8.000),
];

/// Rotation of the station platform from geographic north (deg, clockwise), as ESO gives it.
const VLTI_PLATFORM_NU_DEG: f64 = -18.984;

/// Height (m) of the AT stations' `ESO ISS CONF T{n}Z` in ESO's headers (`testdata/eso/`).
const AT_STATION_UP_M: f64 = 4.5397;

/// Coordinates [West, South, Up] (m, relative to the VLTI array centre) of a named VLTI
/// station (`A0` … `M0`, `U1` … `U4`; case and surrounding blanks ignored), from ESO's station
/// table (module documentation). `None` for a name not in the table.
pub fn vlti_station_wsu(name: &str) -> Option<[f64; 3]> {
    let name = name.trim().to_ascii_uppercase();
    let &(_, p, q) = VLTI_STATIONS_PQ.iter().find(|s| s.0 == name)?;
    let (s, c) = VLTI_PLATFORM_NU_DEG.to_radians().sin_cos();
    let (e, n) = (p * c + q * s, q * c - p * s);
    let up = if name.starts_with('U') {
        0.0
    } else {
        AT_STATION_UP_M
    };
    Some([-e, -n, up])
}

/// ESO's [West, South, Up] to local [East, North, Up].
pub fn wsu_to_enu(wsu: [f64; 3]) -> [f64; 3] {
    [-wsu[0], -wsu[1], wsu[2]]
}

/// TAI − UTC (s) at a UTC MJD, from the leap seconds since 1999 (32 s before: the error of a
/// wrong count on the precession-nutation is below 1e-10 rad).
pub fn tai_minus_utc_s(mjd_utc: f64) -> f64 {
    const STEPS: [(f64, f64); 5] = [
        (53736.0, 33.0), // 2006-01-01
        (54832.0, 34.0), // 2009-01-01
        (56109.0, 35.0), // 2012-07-01
        (57204.0, 36.0), // 2015-07-01
        (57754.0, 37.0), // 2017-01-01
    ];
    STEPS
        .iter()
        .rev()
        .find(|(m, _)| mjd_utc >= *m)
        .map_or(32.0, |s| s.1)
}

const MJD_ZERO: f64 = 2_400_000.5;
/// Speed of light in AU per day (ERFA's `ERFA_CMPS`·86400/`ERFA_DAU`).
const C_AU_PER_DAY: f64 = 173.144_632_674_240_3;

/// Apparent right ascension and declination (rad; true equator and equinox of date,
/// geocentric) of an ICRS direction (`ra_deg`, `dec_deg`, J2000) at a UTC MJD: annual
/// aberration from the Earth's barycentric velocity (`eraEpv00`, Lorentz form as `eraAb`,
/// no light deflection) then the IAU 2006/2000A bias-precession-nutation matrix (`eraPnm06a`).
pub fn apparent_ra_dec(ra_deg: f64, dec_deg: f64, mjd_utc: f64) -> (f64, f64) {
    let tt = mjd_utc + (tai_minus_utc_s(mjd_utc) + 32.184) / 86400.0;
    let (ra, dec) = (ra_deg.to_radians(), dec_deg.to_radians());
    let p = [dec.cos() * ra.cos(), dec.cos() * ra.sin(), dec.sin()];
    // Earth's barycentric velocity (AU/day), in units of c.
    let (_, _pvh, pvb) = erfa::earth::position_velocity_00(MJD_ZERO, tt);
    let v = pvb[1].map(|x| x / C_AU_PER_DAY);
    let v2 = v.iter().map(|x| x * x).sum::<f64>();
    let bm1 = (1.0 - v2).sqrt();
    let pdv = p.iter().zip(&v).map(|(a, b)| a * b).sum::<f64>();
    let w1 = 1.0 + pdv / (1.0 + bm1);
    let mut q = [0.0; 3];
    for k in 0..3 {
        q[k] = (bm1 * p[k] + w1 * v[k]) / (1.0 + pdv);
    }
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let q = q.map(|x| x / n);
    let r = erfa::prenut::pn_matrix_06a(MJD_ZERO, tt);
    let a: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| r[i][k] * q[k]).sum());
    (
        a[1].atan2(a[0]).rem_euclid(2.0 * PI),
        a[2].clamp(-1.0, 1.0).asin(),
    )
}

/// Greenwich apparent sidereal time (rad) at a UTC MJD, UT1 = UTC (`eraGst06a`).
pub fn gast_rad(mjd_utc: f64) -> f64 {
    let tt = mjd_utc + (tai_minus_utc_s(mjd_utc) + 32.184) / 86400.0;
    erfa::time::gst06a(MJD_ZERO, mjd_utc, MJD_ZERO, tt)
}

/// Hour angle and apparent declination (rad) of the target seen from `site` at a UTC MJD.
pub fn hour_angle_dec(ra_deg: f64, dec_deg: f64, mjd_utc: f64, site: &Site) -> (f64, f64) {
    let (ra, dec) = apparent_ra_dec(ra_deg, dec_deg, mjd_utc);
    let h = (gast_rad(mjd_utc) + site.lon_deg.to_radians() - ra).rem_euclid(2.0 * PI);
    (h, dec)
}

/// (u, v, w) (m) of a baseline given in local [East, North, Up] (m) for hour angle `ha`,
/// declination `dec` and latitude `lat` (rad), by the equations of the module documentation.
pub fn project_enu(b_enu: [f64; 3], ha: f64, dec: f64, lat: f64) -> [f64; 3] {
    let [e, n, up] = b_enu;
    let (sl, cl) = lat.sin_cos();
    let x = -sl * n + cl * up;
    let y = e;
    let z = cl * n + sl * up;
    let (sh, ch) = ha.sin_cos();
    let (sd, cd) = dec.sin_cos();
    [
        sh * x + ch * y,
        -sd * ch * x + sd * sh * y + cd * z,
        cd * ch * x - cd * sh * y + sd * z,
    ]
}

/// What the projection needs: the target (ICRS, deg), the site and the stations ([W, S, U], m).
#[derive(Debug, Clone, PartialEq)]
pub struct Geometry {
    /// Target RA, DEC (deg, J2000/ICRS).
    pub ra_dec_deg: (f64, f64),
    /// The site.
    pub site: Site,
    /// Station coordinates in ESO's [West, South, Up] frame (m), by beam.
    pub staxyz_wsu: Vec<[f64; 3]>,
}

impl Geometry {
    /// (u, v, w) (m) of the baseline from station `i` to station `j` (`STAXYZ[j] − STAXYZ[i]`,
    /// `STA_INDEX = (i, j)`) at a UTC MJD.
    pub fn uvw(&self, mjd_utc: f64, i: usize, j: usize) -> [f64; 3] {
        let (ha, dec) = hour_angle_dec(self.ra_dec_deg.0, self.ra_dec_deg.1, mjd_utc, &self.site);
        self.uvw_at(ha, dec, i, j)
    }

    /// (u, v, w) (m) of baseline `i → j` for an hour angle and apparent declination (rad)
    /// already computed (all baselines of one instant share them).
    pub fn uvw_at(&self, ha: f64, dec: f64, i: usize, j: usize) -> [f64; 3] {
        let (a, b) = (self.staxyz_wsu[i], self.staxyz_wsu[j]);
        let d = wsu_to_enu([b[0] - a[0], b[1] - a[1], b[2] - a[2]]);
        project_enu(d, ha, dec, self.site.lat_deg.to_radians())
    }

    /// Hour angle and apparent declination (rad) at a UTC MJD.
    pub fn pointing(&self, mjd_utc: f64) -> (f64, f64) {
        hour_angle_dec(self.ra_dec_deg.0, self.ra_dec_deg.1, mjd_utc, &self.site)
    }
}

/// The pointing of a target over a span of time from ERFA at its two ends, interpolated
/// linearly in between: the hour angle and apparent declination of an exposure's rows for two
/// ERFA evaluations instead of one per row (each is the IAU 2000A nutation series and the
/// Earth's ephemeris, about a million instructions).
///
/// Over a span, the hour angle is the Earth's rotation (linear in UT1) less the apparent right
/// ascension and plus the equation of the equinoxes, which move by nutation and aberration
/// whose shortest periods are days (the 13.7-day nutation term: 0.2″); the declination likewise.
/// Their curvature over a few hours is below 1e-9 rad, a micrometre of (u, v) on a 130 m
/// baseline (tested against one ERFA evaluation per row over two hours).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointingTrack {
    mjd_a: f64,
    ha_a: f64,
    dec_a: f64,
    /// Changes per day from `mjd_a` (the hour angle's unwrapped).
    dha: f64,
    ddec: f64,
}

impl PointingTrack {
    /// The track of `geometry`'s target over UTC MJDs `mjd_a ..= mjd_b` (equal ends: the
    /// sidereal rate from that instant).
    pub fn new(geometry: &Geometry, mjd_a: f64, mjd_b: f64) -> PointingTrack {
        let (ha_a, dec_a) = geometry.pointing(mjd_a);
        let span = mjd_b - mjd_a;
        let (dha, ddec) = if span > 1e-9 {
            let (ha_b, dec_b) = geometry.pointing(mjd_b);
            // The hour angle turns once per sidereal day: unwrap the end about that.
            let expected = ha_a + SIDEREAL_RATE_RAD_PER_DAY * span;
            let ha_b = expected + crate::geometry::wrap(ha_b - expected);
            ((ha_b - ha_a) / span, (dec_b - dec_a) / span)
        } else {
            (SIDEREAL_RATE_RAD_PER_DAY, 0.0)
        };
        PointingTrack {
            mjd_a,
            ha_a,
            dec_a,
            dha,
            ddec,
        }
    }

    /// Hour angle (rad, not reduced to [0, 2π)) and apparent declination (rad) `t_s` seconds
    /// after the span's start, for a caller that counts time from there (the simulator's
    /// `TIME`): no MJD arithmetic, whose resolution is 1 µs.
    pub fn after_s(&self, t_s: f64) -> (f64, f64) {
        (
            self.ha_a + self.dha / 86_400.0 * t_s,
            self.dec_a + self.ddec / 86_400.0 * t_s,
        )
    }

    /// Hour angle (rad, in [0, 2π)) and apparent declination (rad) at a UTC MJD of the span.
    pub fn at(&self, mjd_utc: f64) -> (f64, f64) {
        let d = mjd_utc - self.mjd_a;
        (
            (self.ha_a + self.dha * d).rem_euclid(2.0 * PI),
            self.dec_a + self.ddec * d,
        )
    }
}

/// The Earth's rotation rate against the equinox (rad per UT1 day).
pub const SIDEREAL_RATE_RAD_PER_DAY: f64 = 2.0 * PI * 1.002_737_909_350_795;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_limits() {
        // A target at the zenith at transit sees the ground baseline as it is (u = E, v = N).
        let lat = PARANAL.lat_deg.to_radians();
        let uvw = project_enu([30.0, 40.0, 0.0], 0.0, lat, lat);
        assert!(
            (uvw[0] - 30.0).abs() < 1e-9 && (uvw[1] - 40.0).abs() < 1e-9,
            "{uvw:?}"
        );
        assert!(uvw[2].abs() < 1e-9);
        // The length is kept: |(u, v, w)| = |B|.
        let b = [12.0, -70.0, 3.0];
        let uvw = project_enu(b, 1.1, -0.7, lat);
        let n = |x: [f64; 3]| x.iter().map(|a| a * a).sum::<f64>().sqrt();
        assert!((n(uvw) - n(b)).abs() < 1e-9);
    }

    #[test]
    fn stations_reproduce_esos_east_north_grid() {
        // The (E, N) columns ESO lists next to (p, q), rounded to the mm there (U4's N was cut
        // after "43.9" in the copy read here: 43.999 is this rotation's value, rounded).
        for (name, e, n) in [
            ("A0", -14.642, -55.812),
            ("B2", 0.739, -75.899),
            ("C1", 5.691, -65.735),
            ("D0", 15.628, -45.397),
            ("G1", 66.716, -95.501),
            ("J5", 67.618, 74.009),
            ("U1", -9.925, -20.335),
            ("U2", 14.887, 30.502),
            ("U3", 44.915, 66.183),
            ("U4", 103.306, 43.999),
        ] {
            let wsu = vlti_station_wsu(name).unwrap();
            let enu = wsu_to_enu(wsu);
            assert!(
                (enu[0] - e).abs() < 1.5e-3 && (enu[1] - n).abs() < 1.5e-3,
                "{name}: {enu:?} against ({e}, {n})"
            );
        }
        // G2 in ESO's [W, S] frame is what the pipeline's test products write as T1X/T1Y.
        let g2 = vlti_station_wsu(" g2 ").unwrap();
        assert!((g2[0] + 38.063049).abs() < 1e-3 && (g2[1] - 12.289359).abs() < 1e-3);
        assert_eq!(g2[2], 4.5397);
        assert_eq!(vlti_station_wsu("UT4"), vlti_station_wsu("U4"));
        assert_eq!(vlti_station_wsu("Z9"), None);
        assert_eq!(wsu_to_enu([1.0, 2.0, 3.0]), [-1.0, -2.0, 3.0]);
    }

    #[test]
    fn pointing_track_equals_erfa_per_row() {
        // Two hours of rows on the longest UT baseline (U1–U4, 130 m), targets from the
        // south pole's side to the north's: the interpolated (u, v) against one ERFA
        // evaluation per row.
        let stations: Vec<[f64; 3]> = ["U1", "U2", "U3", "U4"]
            .iter()
            .map(|s| vlti_station_wsu(s).unwrap())
            .collect();
        for (ra, dec) in [(83.8, -5.4), (266.4, -29.0), (10.0, -80.0), (200.0, 15.0)] {
            let g = Geometry {
                ra_dec_deg: (ra, dec),
                site: Site {
                    lat_deg: -24.627_5,
                    lon_deg: -70.404_2,
                    elev_m: 2635.0,
                },
                staxyz_wsu: stations.clone(),
            };
            let (a, b) = (61_000.1, 61_000.1 + 2.0 / 24.0);
            let track = PointingTrack::new(&g, a, b);
            let mut worst: f64 = 0.0;
            for k in 0..=48 {
                let mjd = a + (b - a) * k as f64 / 48.0;
                let (ha, dec) = track.at(mjd);
                let t = g.uvw_at(ha, dec, 0, 3);
                let e = g.uvw(mjd, 0, 3);
                worst = worst.max((t[0] - e[0]).hypot(t[1] - e[1]));
            }
            assert!(worst < 1e-6, "({ra}, {dec}): {worst} m");
        }
        // A span of one instant advances at the sidereal rate.
        let g = Geometry {
            ra_dec_deg: (83.8, -5.4),
            site: Site {
                lat_deg: -24.627_5,
                lon_deg: -70.404_2,
                elev_m: 2635.0,
            },
            staxyz_wsu: stations,
        };
        let t = PointingTrack::new(&g, 61_000.1, 61_000.1);
        let (h0, _) = t.at(61_000.1);
        let (h1, _) = t.at(61_000.1 + 1.0 / 1440.0);
        let step = crate::geometry::wrap(h1 - h0);
        // An MJD near 61000 resolves 7e-12 day: 5e-11 rad of hour angle.
        assert!(
            (step - SIDEREAL_RATE_RAD_PER_DAY / 1440.0).abs() < 1e-9,
            "{step}"
        );
    }

    #[test]
    fn sidereal_time_and_aberration_magnitudes() {
        // GAST at J2000.0 (UT1 = UTC) is 280.46° within the equation of the equinoxes.
        let g = gast_rad(51544.5).to_degrees();
        assert!((g - 280.46).abs() < 0.01, "{g}");
        // The apparent place differs from J2000 by precession (~0.35° in 25 years) plus
        // aberration (< 21″): a check of magnitude, not of the value.
        let (ra, dec) = apparent_ra_dec(0.0, 0.0, 60_000.0);
        assert!(
            ra.to_degrees() > 0.2 && ra.to_degrees() < 0.5,
            "{}",
            ra.to_degrees()
        );
        assert!(dec.to_degrees().abs() < 0.2);
    }
}
