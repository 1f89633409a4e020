"""Fit a binary with PMOIRED on gravity-ft's OIFITS, as a GRAVITY user would.

Usage: check_pmoired.py SCIENCE.oifits CALIBRATOR.oifits WORKDIR

The science target's exposure results (INSNAME GRAVITY_FT) are calibrated by a point
source's: squared visibilities divided, closure phases and differential phases subtracted,
errors added in quadrature (astropy writes the calibrated copy). PMOIRED then fits a binary
(primary at the centre, secondary with flux ratio f at x east, y north, in mas) to V2 and
T3PHI, starting from a guess away from the truth. Prints one JSON line: separation (mas),
position angle (deg east of north), flux ratio, reduced chi2, and the UCOORD/VCOORD ranges
PMOIRED saw.
"""

import json
import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
from astropy.io import fits


def table(hdul, name, insname):
    for h in hdul:
        if h.name == name and h.header.get("INSNAME") == insname:
            return h
    raise SystemExit(f"no {name} with INSNAME {insname}")


def calibrate(sci_path, cal_path, out_path, insname="GRAVITY_FT"):
    with fits.open(sci_path) as sci, fits.open(cal_path) as cal:
        out = fits.HDUList([h.copy() for h in sci])
        v2s, v2c = table(out, "OI_VIS2", insname), table(cal, "OI_VIS2", insname)
        a, b = v2s.data["VIS2DATA"], v2c.data["VIS2DATA"]
        ea, eb = v2s.data["VIS2ERR"], v2c.data["VIS2ERR"]
        r = a / b
        v2s.data["VIS2ERR"] = np.abs(r) * np.hypot(ea / a, eb / b)
        v2s.data["VIS2DATA"] = r
        t3s, t3c = table(out, "OI_T3", insname), table(cal, "OI_T3", insname)
        t3s.data["T3PHI"] = t3s.data["T3PHI"] - t3c.data["T3PHI"]
        t3s.data["T3PHIERR"] = np.hypot(t3s.data["T3PHIERR"], t3c.data["T3PHIERR"])
        t3s.data["T3AMP"] = t3s.data["T3AMP"] / t3c.data["T3AMP"]
        vs, vc = table(out, "OI_VIS", insname), table(cal, "OI_VIS", insname)
        vs.data["VISPHI"] = vs.data["VISPHI"] - vc.data["VISPHI"]
        vs.data["VISAMP"] = vs.data["VISAMP"] / vc.data["VISAMP"]
        # Only the exposure results: the cycle and frame results are other datasets.
        keep = [
            h
            for h in out
            if h.name not in ("OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX", "OI_WAVELENGTH")
            or h.header.get("INSNAME") == insname
        ]
        fits.HDUList(keep).writeto(out_path, overwrite=True)
        return float(np.min(np.hypot(v2s.data["UCOORD"], v2s.data["VCOORD"]))), float(
            np.max(np.hypot(v2s.data["UCOORD"], v2s.data["VCOORD"]))
        )


def main():
    sci, cal, work = sys.argv[1:4]
    calibrated = os.path.join(work, "calibrated.oifits")
    bmin, bmax = calibrate(sci, cal, calibrated)
    import pmoired

    oi = pmoired.OI(calibrated, insname="GRAVITY_FT", verbose=False)
    # PMOIRED keeps the ESO recipe parameters of what it loads; a header it cannot read them
    # from (a RAWn/CALn without CATG, no PIPE ID) only prints a warning, so ask directly.
    recipes = pmoired.oifits.getESOPipelineParams(fits.getheader(sci), verbose=False)
    assert recipes, "PMOIRED finds no ESO recipe parameters"
    assert all(any("(" in f for f in r["files"]) for r in recipes.values()), recipes
    oi.setupFit({"obs": ["V2", "T3PHI"]})
    # A start away from the truth (6 mas at PA 30°, f = 0.6 for the `binary` preset).
    guess = {"*,ud": 0.0, "c,f": 0.4, "c,x": 1.5, "c,y": 3.0, "c,ud": 0.0}
    oi.doFit(guess, doNotFit=["*,ud", "c,ud"], verbose=0)
    best = oi.bestfit["best"]
    x, y = best["c,x"], best["c,y"]
    sep = float(np.hypot(x, y))
    pa = float(np.degrees(np.arctan2(x, y)) % 360.0)
    print(
        json.dumps(
            {
                "separation_mas": sep,
                "position_angle_deg": pa,
                "flux_ratio": float(best["c,f"]),
                "chi2_reduced": float(oi.bestfit["chi2"]),
                "baseline_min_m": bmin,
                "baseline_max_m": bmax,
                "datasets": len(oi.data),
            }
        )
    )


if __name__ == "__main__":
    main()
