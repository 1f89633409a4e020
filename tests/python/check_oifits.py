"""Independent check (astropy) of an OIFITS v2 file written by gravity-ft (tests/it/oifits.rs).

Usage: check_oifits.py FILE EXPECT.json

Checks that every table and column OIFITS v2 (Duvert et al. 2017) requires is present with its
format and unit, the revision numbers, the INSNAME / ARRNAME / STA_INDEX cross-references, and
that the values equal what the test says it wrote (EXPECT.json: {"nwave", "insnames",
"extvers", "tables": [{"extname", "extver", "nrows", "keywords": {...}, "columns": {name:
flat list}}]}). Exits non-zero with a message on the first failure; prints "OK ..." otherwise.
"""

import json
import math
import re
import sys

import numpy as np
from astropy.io import fits

PRIMARY = ["ORIGIN", "DATE", "DATE-OBS", "CONTENT", "TELESCOP", "INSTRUME", "OBSERVER",
           "OBJECT", "INSMODE", "REFERENC", "PROG_ID", "PROCSOFT", "OBSTECH"]

# (name, format letter, repeat or "nwave", unit or None for none)
COLUMNS = {
    "OI_TARGET": [
        ("TARGET_ID", "I", 1, None), ("TARGET", "A", None, None), ("RAEP0", "D", 1, "deg"),
        ("DECEP0", "D", 1, "deg"), ("EQUINOX", "E", 1, "yr"), ("RA_ERR", "D", 1, "deg"),
        ("DEC_ERR", "D", 1, "deg"), ("SYSVEL", "D", 1, "m/s"), ("VELTYP", "A", None, None),
        ("VELDEF", "A", None, None), ("PMRA", "D", 1, "deg/yr"), ("PMDEC", "D", 1, "deg/yr"),
        ("PMRA_ERR", "D", 1, "deg/yr"), ("PMDEC_ERR", "D", 1, "deg/yr"),
        ("PARALLAX", "E", 1, "deg"), ("PARA_ERR", "E", 1, "deg"), ("SPECTYP", "A", None, None),
    ],
    "OI_ARRAY": [
        ("TEL_NAME", "A", None, None), ("STA_NAME", "A", None, None), ("STA_INDEX", "I", 1, None),
        ("DIAMETER", "E", 1, "m"), ("STAXYZ", "D", 3, "m"), ("FOV", "D", 1, "arcsec"),
        ("FOVTYPE", "A", None, None),
    ],
    "OI_WAVELENGTH": [("EFF_WAVE", "E", 1, "m"), ("EFF_BAND", "E", 1, "m")],
    "OI_VIS": [
        ("TARGET_ID", "I", 1, None), ("TIME", "D", 1, "s"), ("MJD", "D", 1, "day"),
        ("INT_TIME", "D", 1, "s"), ("VISAMP", "D", "nwave", None),
        ("VISAMPERR", "D", "nwave", None), ("VISPHI", "D", "nwave", "deg"),
        ("VISPHIERR", "D", "nwave", "deg"), ("UCOORD", "D", 1, "m"), ("VCOORD", "D", 1, "m"),
        ("STA_INDEX", "I", 2, None), ("FLAG", "L", "nwave", None),
        # GRAVITY convention (vis_data.fits): complex coherent flux.
        ("VISDATA", "C", "nwave", "flux"), ("VISERR", "C", "nwave", "flux"),
    ],
    "OI_VIS2": [
        ("TARGET_ID", "I", 1, None), ("TIME", "D", 1, "s"), ("MJD", "D", 1, "day"),
        ("INT_TIME", "D", 1, "s"), ("VIS2DATA", "D", "nwave", None),
        ("VIS2ERR", "D", "nwave", None), ("UCOORD", "D", 1, "m"), ("VCOORD", "D", 1, "m"),
        ("STA_INDEX", "I", 2, None), ("FLAG", "L", "nwave", None),
    ],
    "OI_T3": [
        ("TARGET_ID", "I", 1, None), ("TIME", "D", 1, "s"), ("MJD", "D", 1, "day"),
        ("INT_TIME", "D", 1, "s"), ("T3AMP", "D", "nwave", None), ("T3AMPERR", "D", "nwave", None),
        ("T3PHI", "D", "nwave", "deg"), ("T3PHIERR", "D", "nwave", "deg"),
        ("U1COORD", "D", 1, "m"), ("V1COORD", "D", 1, "m"), ("U2COORD", "D", 1, "m"),
        ("V2COORD", "D", 1, "m"), ("STA_INDEX", "I", 3, None), ("FLAG", "L", "nwave", None),
    ],
    "OI_FLUX": [
        ("TARGET_ID", "I", 1, None), ("MJD", "D", 1, "day"), ("INT_TIME", "D", 1, "s"),
        ("FLUXDATA", "D", "nwave", "flux"), ("FLUXERR", "D", "nwave", "flux"),
        ("STA_INDEX", "I", 1, None), ("FLAG", "L", "nwave", None),
    ],
}
DATA_KEYS = ["OI_REVN", "DATE-OBS", "ARRNAME", "INSNAME"]


def fail(msg):
    print("FAIL: " + msg)
    sys.exit(1)


def tform(fmt):
    m = re.fullmatch(r"(\d*)([A-Z])(\(.*\))?", fmt.strip())
    if not m:
        fail("unparsable TFORM " + fmt)
    return (int(m.group(1)) if m.group(1) else 1), m.group(2)


def main():
    path, expect_path = sys.argv[1], sys.argv[2]
    with open(expect_path) as f:
        exp = json.load(f)
    nwave = exp["nwave"]
    flux_unit = exp["flux_unit"]
    hdul = fits.open(path)
    prim = hdul[0].header
    for k in PRIMARY:
        if k not in prim:
            fail("primary header lacks " + k)
    if prim["CONTENT"] != "OIFITS2":
        fail("CONTENT = %r" % prim["CONTENT"])
    for k, v in exp["primary"].items():
        if prim[k] != v:
            fail("primary %s = %r, expected %r" % (k, prim[k], v))

    names = [h.name for h in hdul[1:]]
    for req in ["OI_TARGET", "OI_ARRAY", "OI_WAVELENGTH", "OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX"]:
        if req not in names:
            fail("no " + req + " table (have %s)" % names)

    insnames = set()
    sta_indices = None
    arrnames = set()
    seen = set()
    for h in hdul[1:]:
        name = h.name
        ver = h.header.get("EXTVER", 1)
        if (name, ver) in seen:
            fail("two %s tables with EXTVER %s" % (name, ver))
        seen.add((name, ver))
        if name not in COLUMNS:
            fail("unexpected extension " + name)
        revn = h.header.get("OI_REVN")
        want_revn = 1 if name == "OI_FLUX" else 2
        if revn != want_revn:
            fail("%s EXTVER %s: OI_REVN = %r, expected %d" % (name, ver, revn, want_revn))
        for cname, letter, rep, unit in COLUMNS[name]:
            if cname not in h.columns.names:
                fail("%s EXTVER %s lacks column %s" % (name, ver, cname))
            c = h.columns[cname]
            r, l = tform(c.format)
            if l != letter:
                fail("%s.%s has format %s, expected %s" % (name, cname, c.format, letter))
            want_rep = nwave if rep == "nwave" else rep
            if want_rep is not None and r != want_rep:
                fail("%s.%s repeat %d, expected %d" % (name, cname, r, want_rep))
            want_unit = flux_unit if unit == "flux" else unit
            got_unit = (c.unit or None)
            if want_unit is not None and got_unit != want_unit:
                fail("%s.%s unit %r, expected %r" % (name, cname, got_unit, want_unit))
        if name == "OI_WAVELENGTH":
            insnames.add(h.header["INSNAME"])
        if name == "OI_ARRAY":
            for k in ["ARRNAME", "FRAME", "ARRAYX", "ARRAYY", "ARRAYZ"]:
                if k not in h.header:
                    fail("OI_ARRAY lacks " + k)
            arrnames.add(h.header["ARRNAME"])
            sta_indices = set(int(x) for x in h.data["STA_INDEX"])
        if name in ("OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX"):
            for k in DATA_KEYS:
                if k not in h.header:
                    fail("%s EXTVER %s lacks keyword %s" % (name, ver, k))
            if name == "OI_FLUX" and h.header.get("CALSTAT") not in ("U", "C"):
                fail("OI_FLUX CALSTAT = %r" % h.header.get("CALSTAT"))

    # Cross-references.
    if insnames != set(exp["insnames"]):
        fail("OI_WAVELENGTH INSNAMEs %s, expected %s" % (insnames, exp["insnames"]))
    for h in hdul[1:]:
        if h.name in ("OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX"):
            if h.header["INSNAME"] not in insnames:
                fail("%s INSNAME %s has no OI_WAVELENGTH" % (h.name, h.header["INSNAME"]))
            if h.header["ARRNAME"] not in arrnames:
                fail("%s ARRNAME %s has no OI_ARRAY" % (h.name, h.header["ARRNAME"]))
            used = set(int(x) for x in np.ravel(h.data["STA_INDEX"]))
            if not used <= sta_indices:
                fail("%s STA_INDEX %s not in OI_ARRAY %s" % (h.name, used, sta_indices))
            if np.any(h.data["TARGET_ID"] != 1):
                fail(h.name + " TARGET_ID not 1")

    # Values.
    for t in exp["tables"]:
        try:
            h = hdul[t["extname"], t["extver"]]
        except KeyError:
            fail("no %s EXTVER %s" % (t["extname"], t["extver"]))
        if len(h.data) != t["nrows"]:
            fail("%s %s: %d rows, expected %d" % (t["extname"], t["extver"], len(h.data), t["nrows"]))
        for k, v in t.get("keywords", {}).items():
            if h.header.get(k) != v:
                fail("%s %s: %s = %r, expected %r" % (t["extname"], t["extver"], k, h.header.get(k), v))
        for cname, want in t["columns"].items():
            got = np.ravel(h.data[cname])
            if np.iscomplexobj(got):
                got = np.ravel(np.column_stack([got.real, got.imag]))
                rtol = 1e-6  # single-precision complex
            else:
                rtol = 1e-6 if h.columns[cname].format.endswith("E") else 1e-13
            want = np.array([np.nan if x is None else x for x in want], dtype=float)
            if got.shape != want.shape:
                fail("%s %s.%s: %d values, expected %d" % (t["extname"], t["extver"], cname, got.size, want.size))
            got = got.astype(float)
            ok = np.isclose(got, want, rtol=rtol, atol=0.0, equal_nan=True) | ((got == 0) & (want == 0))
            if not np.all(ok):
                i = int(np.argmin(ok))
                fail("%s %s.%s[%d] = %r, expected %r" % (t["extname"], t["extver"], cname, i, got[i], want[i]))
    print("OK %d HDUs, %d value sets" % (len(hdul), len(exp["tables"])))


if __name__ == "__main__":
    main()
