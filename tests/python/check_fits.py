#!/usr/bin/env python3
"""Independent reading of a gravity-ft FITS recording with astropy (DESIGN.md §7).

    check_fits.py RECORDING.fits EXPECT.json

EXPECT.json (written by the Rust test) holds what the file must contain: primary keywords,
region names, wavelengths, frame count, TIME values, pixel values of a few frames, OPDC columns
with their TFORMs and first rows. Exit 0 with "OK" when everything matches, 1 on a mismatch, 2 if
astropy or the file cannot be used.
"""
import json
import sys

try:
    import numpy as np
    from astropy.io import fits
except ImportError as e:  # pragma: no cover
    print(f"cannot import astropy/numpy: {e}", file=sys.stderr)
    sys.exit(2)

failures = []


def fail(msg):
    failures.append(msg)


def close(a, b, rel=1e-6, abs_=1e-6):
    return abs(a - b) <= max(abs_, rel * max(abs(a), abs(b)))


def main():
    path, expect_path = sys.argv[1], sys.argv[2]
    with open(expect_path) as f:
        exp = json.load(f)
    try:
        hdul = fits.open(path, memmap=False)
    except Exception as e:
        print(f"astropy cannot open {path}: {e}", file=sys.stderr)
        sys.exit(2)
    names = [h.name for h in hdul]
    for ext in ["IMAGING_DETECTOR_FT", "OI_WAVELENGTH", "IMAGING_DATA_FT", "OPDC"]:
        if ext not in names:
            fail(f"missing extension {ext} (have {names})")
    if failures:
        report()
    prim = hdul[0].header
    for key, value in exp["keywords"].items():
        got = prim.get(key)
        if isinstance(value, float):
            if got is None or not close(float(got), value):
                fail(f"keyword {key}: expected {value}, got {got}")
        elif got != value:
            fail(f"keyword {key}: expected {value!r}, got {got!r}")

    if "mjd_of_date_obs" in exp:
        try:
            from astropy.time import Time
        except ImportError as e:  # pragma: no cover
            print(f"cannot import astropy.time: {e}", file=sys.stderr)
            sys.exit(2)
        want = exp["mjd_of_date_obs"]
        for key in ["DATE-OBS", "ESO PCR ACQ START", "ESO INS TIM1 START"]:
            mjd = Time(prim[key], format="isot", scale="utc").mjd
            if abs(mjd - want) * 86400.0 > 1e-5:
                fail(f"{key} = {prim[key]}: MJD {mjd}, expected {want}")
        if not close(float(prim["MJD-OBS"]), want, rel=1e-12, abs_=1e-10):
            fail(f"MJD-OBS {prim['MJD-OBS']} != {want}")
        end = Time(prim["ESO PCR ACQ END"], format="isot", scale="utc").mjd
        if end <= want:
            fail(f"ESO PCR ACQ END {prim['ESO PCR ACQ END']} not after the start")

    det = hdul["IMAGING_DETECTOR_FT"].data
    regnames = [str(r).strip() for r in det["REGNAME"]]
    if regnames != exp["regnames"]:
        fail(f"REGNAME: expected {exp['regnames'][:4]}…, got {regnames[:4]}…")
    ports = det["PORTS"]
    if ports.shape != (len(exp["regnames"]), 2):
        fail(f"PORTS shape {ports.shape}")

    wl_hdus = [h for h in hdul if h.name == "OI_WAVELENGTH"]
    extvers = sorted(h.header.get("EXTVER") for h in wl_hdus)
    if extvers != exp["wavelength_extvers"]:
        fail(f"OI_WAVELENGTH EXTVER {extvers}, expected {exp['wavelength_extvers']}")
    wl = wl_hdus[0].data["EFF_WAVE"]
    if len(wl) != len(exp["wavelengths_m"]) or any(not close(float(a), b, 1e-6) for a, b in zip(wl, exp["wavelengths_m"])):
        fail(f"EFF_WAVE {list(wl)} vs {exp['wavelengths_m']}")

    data_hdu = hdul["IMAGING_DATA_FT"]
    data = data_hdu.data
    if len(data) != exp["frames"]:
        fail(f"IMAGING_DATA_FT has {len(data)} rows, expected {exp['frames']}")
    cols = {c.name: c for c in data_hdu.columns}
    if cols["TIME"].format != "1J":
        fail(f"TIME format {cols['TIME'].format}")
    pix = data["PIX"]
    sizey, sizex = exp["sizey"], exp["sizex"]
    if pix.shape[1:] != (sizey, sizex):
        fail(f"PIX cells have shape {pix.shape[1:]}, expected (sizey, sizex) = ({sizey}, {sizex})")
    for row, t in exp["times"].items():
        if int(data["TIME"][int(row)]) != t:
            fail(f"TIME[{row}] = {data['TIME'][int(row)]}, expected {t}")
    for row, values in exp["pixels"].items():
        got = np.asarray(pix[int(row)], dtype=np.float64).ravel()
        want = np.asarray(values, dtype=np.float64)
        if got.shape != want.shape or not np.allclose(got, want, rtol=1e-6, atol=1e-3):
            fail(f"PIX row {row} differs (max |Δ| {np.max(np.abs(got - want)) if got.shape == want.shape else 'shape'})")

    opdc_hdu = hdul["OPDC"]
    ocols = {c.name: c.format for c in opdc_hdu.columns}
    for name, form in exp["opdc_formats"].items():
        if ocols.get(name) != form:
            fail(f"OPDC {name}: format {ocols.get(name)}, expected {form}")
    odata = opdc_hdu.data
    for name, first in exp["opdc_first_row"].items():
        got = np.atleast_1d(np.asarray(odata[name][0], dtype=np.float64))
        if got.shape != (len(first),) or not np.allclose(got, first, rtol=1e-6, atol=1e-9):
            fail(f"OPDC {name}[0] = {got}, expected {first}")
    report()


def report():
    if failures:
        for f in failures:
            print("MISMATCH", f)
        sys.exit(1)
    print("OK")
    sys.exit(0)


if __name__ == "__main__":
    main()
