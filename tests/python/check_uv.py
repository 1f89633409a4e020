"""Projected baselines of an OIFITS file against astropy's (DESIGN.md §11 "Products").

usage: check_uv.py FILE.oifits LAT_DEG LON_DEG ELEV_M

For every OI_VIS and OI_T3 row: the baseline STAXYZ[STA_INDEX[1]] - STAXYZ[STA_INDEX[0]] of
OI_ARRAY ([West, South, Up] -> [East, North, Up]), the target's apparent place from astropy
(SkyCoord ICRS -> TETE, geocentric: true equator and equinox of date, with aberration and light
deflection), the Greenwich apparent sidereal time from astropy (IAU 2006/2000A, UT1 = UTC, i.e.
dUT1 = 0, without the TIO locator and polar motion), the hour angle H = GAST + lon - RA_app, and
(u, v) of the hour-angle formula. A second, formula-free check: the
target's direction s in [East, North, Up] from astropy's AltAz at the site (no refraction),
u = B.e and v = B.n with e the sky's east (pole x s) and n = s x e. Prints OK and the largest
differences when every (u, v) is within 1 cm of the file's by both.
"""
import sys

import numpy as np
from astropy import units as u
from astropy.coordinates import TETE, AltAz, EarthLocation, Longitude, SkyCoord
from astropy.io import fits
from astropy.time import Time
from astropy.utils import iers

iers.conf.auto_download = False

path, lat, lon, elev = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
site = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, elev * u.m)
phi = np.radians(lat)


def uv(b_enu, ha, dec):
    e, n, up = b_enu
    x = -np.sin(phi) * n + np.cos(phi) * up
    y = e
    z = np.cos(phi) * n + np.sin(phi) * up
    return (np.sin(ha) * x + np.cos(ha) * y,
            -np.sin(dec) * np.cos(ha) * x + np.sin(dec) * np.sin(ha) * y + np.cos(dec) * z)


with fits.open(path) as h:
    arr = h["OI_ARRAY"].data
    xyz = {int(i): np.array(p, dtype=float) for i, p in zip(arr["STA_INDEX"], arr["STAXYZ"])}
    tgt = h["OI_TARGET"].data
    ra, dec = float(tgt["RAEP0"][0]), float(tgt["DECEP0"][0])
    worst = 0.0
    worst_altaz = 0.0
    nrows = 0
    for x in h[1:]:
        if x.name not in ("OI_VIS", "OI_T3"):
            continue
        mjd = np.asarray(x.data["MJD"], dtype=float)
        t = Time(mjd, format="mjd", scale="utc")
        t.delta_ut1_utc = np.zeros(len(mjd))
        app = SkyCoord(ra=ra * u.deg, dec=dec * u.deg, frame="icrs").transform_to(TETE(obstime=t))
        # 'greenwich': the ERFA GAST itself (eraGst06a), without TIO locator or polar motion.
        gast = t.sidereal_time("apparent", longitude="greenwich", model="IAU2006A")
        ha = (gast + Longitude(lon * u.deg) - app.ra).to_value(u.rad)
        d = app.dec.to_value(u.rad)
        # Independently of the formula: the direction s of the target in [E, N, U] from
        # astropy's AltAz (no refraction), e = the sky's east (pole x s, normalised), n = s x e;
        # u = B.e, v = B.n.
        aa = SkyCoord(ra=ra * u.deg, dec=dec * u.deg, frame="icrs").transform_to(
            AltAz(obstime=t, location=site, pressure=0 * u.hPa))
        alt, az = aa.alt.to_value(u.rad), aa.az.to_value(u.rad)
        s_enu = np.stack([np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)], -1)
        pole = np.array([0.0, np.cos(phi), np.sin(phi)])
        east = np.cross(pole, s_enu)
        east /= np.linalg.norm(east, axis=-1)[:, None]
        north = np.cross(s_enu, east)
        sta = np.asarray(x.data["STA_INDEX"])
        pairs = ([("UCOORD", "VCOORD", 0, 1)] if x.name == "OI_VIS"
                 else [("U1COORD", "V1COORD", 0, 1), ("U2COORD", "V2COORD", 1, 2)])
        for cu, cv, a, b in pairs:
            for r in range(len(mjd)):
                w = xyz[int(sta[r][b])] - xyz[int(sta[r][a])]
                b_enu = np.array([-w[0], -w[1], w[2]])
                want = uv(b_enu, ha[r], d[r])
                got = (float(x.data[cu][r]), float(x.data[cv][r]))
                diff = max(abs(got[0] - want[0]), abs(got[1] - want[1]))
                worst = max(worst, diff)
                geo = (b_enu @ east[r], b_enu @ north[r])
                worst_altaz = max(worst_altaz, abs(got[0] - geo[0]), abs(got[1] - geo[1]))
                if not np.hypot(*want) > 1.0:
                    sys.exit("row %d of %s: astropy's baseline is %r m" % (r, x.name, want))
                nrows += 1
    if nrows == 0:
        sys.exit("no rows")
    if worst > 0.01:
        sys.exit("largest (u, v) difference %.4g m > 1 cm" % worst)
    if worst_altaz > 0.01:
        sys.exit("largest (u, v) difference from AltAz %.4g m > 1 cm" % worst_altaz)
    print("OK %d baselines, largest (u, v) difference %.3g m (hour-angle formula), %.3g m (AltAz)"
          % (nrows, worst, worst_altaz))
