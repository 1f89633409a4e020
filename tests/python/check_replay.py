"""Independent checks of a `gravity-ft replay` OUTDIR (issue "replay"): pyarrow and polars read
the Parquet tables, scipy.signal.welch on pol.parquet reproduces psd.parquet, the CSV residual
table equals the Parquet one, astropy reads vis.oifits as OIFITS v2, and the Python `blake3`
package gives the input checksums of summary.json.

usage: check_replay.py OUTDIR
Prints OK, or raises.
"""
import json
import sys

import blake3
import numpy as np
import polars as pl
import pyarrow.parquet as pq
from astropy.io import fits
from scipy.signal import welch

out = sys.argv[1]
summary = json.load(open(f"{out}/summary.json"))
fs = summary["config"]["rate_hz"]
baselines = ["12", "13", "14", "23", "24", "34"]

for f in summary["inputs"]:
    data = open(f["path"], "rb").read()
    assert f["bytes"] == len(data), f
    assert f["blake3"] == blake3.blake3(data).hexdigest(), f

tel = pq.read_table(f"{out}/telemetry.parquet")
assert tel.num_rows == summary["replay"]["n_frames"], (tel.num_rows, summary["replay"])
for c in ["time", "state", "rank", "flux_1", "phi_12", "snr_34", "u_piezo_4", "rec_piezo_volts_1"]:
    assert c in tel.column_names, c
assert str(tel.schema.field("state").type) == "int64"
assert str(tel.schema.field("psi_valid").type) == "bool"

# Every family of the telemetry, for every beam, baseline and triangle.
beams = ["1", "2", "3", "4"]
triangles = ["123", "124", "134", "234"]
families = {
    "flux": beams, "phi": baselines, "var_phi": baselines, "snr": baselines, "psi": baselines,
    "theta_pd": triangles, "theta_gd": triangles, "weight": baselines, "lost": beams,
    "u_gd": beams, "u_pd": beams, "u_search": beams, "u_mod": beams, "u": beams,
    "u_piezo": beams, "piezo_volts": beams, "dl_m": beams, "kalman_opd": baselines,
    "rec_piezo_volts": beams, "rec_dl_m": beams, "rec_opd": baselines,
    "rec_kalman_opd": baselines, "rec_kalman_piezo": beams, "rec_steps": beams,
}
for fam, idx in families.items():
    for i in idx:
        assert f"{fam}_{i}" in tel.column_names, f"{fam}_{i}"
T = pl.read_parquet(f"{out}/telemetry.parquet")
col = lambda c: T[c].to_numpy()
# Relations the core must hold on every DIT (DESIGN.md §4), checked from the table alone:
# S/N = 1/√(Var Φ); u = u_GD + u_PD + u_search + u_mod (step 12); u_piezo = clip(u − DL) with
# DL in rad = 2π/λ0·dl_m and the clip at half the piezo range; volts = u_piezo / G_piezo with
# G_piezo the sum of the piezo model's taps (read here from the model file); rank = 4 − the
# connected components of the telescopes joined by baselines of weight > 0 (step 6); a lost
# telescope's baselines have weight 0.
# The estimators are stored in float32 (docs/replay.md): each of S/N and Var Φ is rounded once,
# to half an ulp (2⁻²⁴ relative), and the square root halves Var Φ's, so the relation holds to
# 1.5·2⁻²⁴ in double precision; 2⁻²³ is the tolerance.
assert str(tel.schema.field("snr_12").type) == "float"
assert str(tel.schema.field("u_piezo_1").type) == "double"
for b in baselines:
    v, snr = col(f"var_phi_{b}").astype(np.float64), col(f"snr_{b}").astype(np.float64)
    m = np.isfinite(v) & (v > 0)
    assert m.sum() > 0.9 * len(v), b
    assert np.allclose(snr[m], 1 / np.sqrt(v[m]), rtol=2.0**-23, atol=0), b
cfg = summary["config"]
k = 2 * np.pi / (cfg["lambda0_um"] * 1e-6)
half = 0.5 * cfg["piezo"]["range_um"] * 2 * np.pi / cfg["lambda0_um"]
piezo_path = next(f["path"] for f in summary["inputs"] if f["role"] == "piezo")
with fits.open(piezo_path) as h:
    pf = h["PIEZO_FIT"].data
    gain = {int(bm): float(np.sum(t)) for bm, t in zip(pf["BEAM"], pf["TAPS"])}
for t in beams:
    parts = sum(col(f"{p}_{t}") for p in ["u_gd", "u_pd", "u_search", "u_mod"])
    assert np.allclose(col(f"u_{t}"), parts, rtol=0, atol=1e-9), t
    want = np.clip(col(f"u_{t}") - k * col(f"dl_m_{t}"), -half, half)
    assert np.allclose(col(f"u_piezo_{t}"), want, rtol=0, atol=1e-9), t
    assert np.allclose(col(f"piezo_volts_{t}") * gain[int(t)], col(f"u_piezo_{t}"), rtol=1e-12, atol=1e-12), t
pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
W = np.column_stack([col(f"weight_{b}") for b in baselines])
lost = np.column_stack([col(f"lost_{t}") for t in beams])
for n in range(T.height):
    parent = list(range(4))
    def root(x):
        while parent[x] != x:
            x = parent[x]
        return x
    for (i, j), w in zip(pairs, W[n]):
        if w > 0:
            parent[root(i)] = root(j)
        if lost[n, i] or lost[n, j]:
            assert w == 0, (n, i, j, w)
    assert T["rank"][n] == 4 - len({root(x) for x in range(4)}), (n, W[n], T["rank"][n])
assert set(np.unique(col("state"))) <= {0, 1, 2}

pol = pl.read_parquet(f"{out}/pol.parquet")
assert pol.height == tel.num_rows
psd = pl.read_parquet(f"{out}/psd.parquet")

# The PSD starts at the first row where every POL is finite, the loop tracks and every tracked
# baseline has a residual; scipy on the same samples.
P = np.column_stack([pol[f"pol_{b}"].to_numpy() for b in baselines])
R = np.column_stack([pol[f"res_{b}"].to_numpy() for b in baselines])
TR = np.column_stack([pol[f"tracked_{b}"].to_numpy() for b in baselines]).astype(bool)
ok = np.all(np.isfinite(P), axis=1) & (np.asarray(col("state")) == 2)
ok &= np.all(~TR | np.isfinite(R), axis=1)
start = int(np.argmax(ok))
n = pol.height - start
nperseg = min(summary["psd"]["nperseg_requested"], n)
assert summary["psd"]["first_dit"] == start, (summary["psd"], start)
assert summary["psd"]["nperseg"] == nperseg, (summary["psd"], nperseg)
worst = 0.0
for b in baselines:
    for kind in ["pol", "res"]:
        x = pol[f"{kind}_{b}"].to_numpy()[start:]
        f, p = welch(x, fs=fs, window="hann", nperseg=nperseg)
        ours = psd[f"psd_{kind}_{b}"].to_numpy()
        assert len(ours) == len(p), (len(ours), len(p))
        assert np.allclose(psd["frequency"].to_numpy(), f, rtol=1e-12, atol=0)
        m = p > 0
        rel = np.max(np.abs(ours[m] - p[m]) / p[m])
        worst = max(worst, rel)
assert worst < 1e-9, f"Welch differs from scipy by {worst}"

r_pq = pl.read_parquet(f"{out}/residuals.parquet")
r_csv = pl.read_csv(f"{out}/residuals.csv")
assert r_pq.columns == r_csv.columns
assert r_pq.height == r_csv.height > 0
for c in r_pq.columns:
    if r_pq[c].dtype == pl.Float64:
        a, b = r_pq[c].to_numpy(), r_csv[c].cast(pl.Float64).to_numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)), c
        assert np.allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=1e-15, atol=0), c
exp = r_pq.filter(pl.col("scope") == "exposure")
assert exp.height == 6, exp
# Counts are integers in both formats; the same numbers as summary.json's.
for c in ["n_dit", "n_tracked", "fringe_jumps", "dropouts"]:
    assert r_pq[c].dtype == pl.Int64 and r_csv[c].dtype == pl.Int64, (c, r_pq[c].dtype, r_csv[c].dtype)
    assert r_pq[c].to_list() == r_csv[c].to_list(), c
for b in summary["baselines"]:
    # summary.json names the baseline "12", the tables hold the integer 12.
    row = exp.filter(pl.col("baseline") == int(b["baseline"]))
    for c in ["fringe_jumps", "dropouts"]:
        assert row[c][0] == b[c], (b["baseline"], c, row[c][0], b[c])

with fits.open(f"{out}/vis.oifits") as h:
    names = [x.name for x in h]
    for t in ["OI_TARGET", "OI_ARRAY", "OI_WAVELENGTH", "OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX"]:
        assert t in names, (t, names)
    for x in h[1:]:
        if x.name.startswith("OI_"):
            # OIFITS v2 (Duvert et al. 2017): revision 2 of the v1 tables; OI_FLUX is new in v2,
            # at its revision 1.
            want = 1 if x.name == "OI_FLUX" else 2
            assert x.header["OI_REVN"] == want, (x.name, x.header["OI_REVN"])
    vis = [x for x in h if x.name == "OI_VIS"]
    for c in ["TIME", "MJD", "INT_TIME", "VISAMP", "VISAMPERR", "VISPHI", "VISPHIERR", "UCOORD", "VCOORD", "STA_INDEX", "FLAG"]:
        assert c in vis[0].columns.names, c
    assert all(np.all(np.isfinite(v.data["VISAMP"][~v.data["FLAG"]])) for v in vis)
    # Provenance (docs/formats.md "Provenance"), as astropy reads it: the command line is a
    # long string on CONTINUE cards, equal to summary.json's.
    p = h[0].header
    assert p["HIERARCH ESO PRO CATG"] == "GRAVITY_FT_VIS", p["HIERARCH ESO PRO CATG"]
    assert p["HIERARCH ESO PRO REC1 ID"] == "replay"
    assert p["HIERARCH ESO PRO REC1 DRS ID"].startswith("gravity-ft/")
    assert p["HIERARCH GRAVITY-FT CMDLINE"] == summary["command_line"], (p["HIERARCH GRAVITY-FT CMDLINE"], summary["command_line"])
    assert " replay " in summary["command_line"], summary["command_line"]
    assert p["HIERARCH ESO PRO REC1 RAW1 NAME"] == "obs_at_good.fits"
    rec_b3 = next(f["blake3"] for f in summary["inputs"] if f["role"] == "recording")
    assert p["HIERARCH GRAVITY-FT RAW1 BLAKE3"] == rec_b3
    assert p["HIERARCH ESO PRO REC1 CAL1 NAME"] == "p2vm.fits"
    assert "HIERARCH ESO ISS CONF STATION1" in p and "HIERARCH ESO DPR TYPE" not in p

# The whole OIFITS v2 check of tests/python/check_oifits.py (every required table, column,
# format, unit and cross-reference) on the replay's own file, with the FT conventions of the
# ESO product (INSNAME GRAVITY_FT, EXTVER 20 for the exposure) and the row counts the
# recording implies: raw per science frame, debiased per cycle of four and for the exposure.
rec_path = next(f["path"] for f in summary["inputs"] if f["role"] == "recording")
with fits.open(rec_path) as h:
    eff_wave = [float(x) for x in h["OI_WAVELENGTH"].data["EFF_WAVE"]]
n_frames = len(np.unique(col("science_frame")))
expect = {
    "nwave": len(eff_wave), "flux_unit": "e",
    "insnames": ["GRAVITY_FT", "GRAVITY_FT_CYCLE", "GRAVITY_FT_FRAME"],
    "primary": {"CONTENT": "OIFITS2", "INSTRUME": "GRAVITY"},
    "tables": [
        {"extname": "OI_WAVELENGTH", "extver": 20, "nrows": len(eff_wave),
         "keywords": {"INSNAME": "GRAVITY_FT"}, "columns": {"EFF_WAVE": eff_wave}},
    ] + [
        {"extname": t, "extver": ver, "nrows": rows * per,
         "keywords": {"VISKIND": kind, "INSNAME": "GRAVITY_FT" + sfx}, "columns": {}}
        for ver, kind, rows, sfx in [(20, "DEBIASED_EXPOSURE", 1, ""),
                                     (120, "DEBIASED_CYCLE", n_frames // 4, "_CYCLE"),
                                     (220, "RAW_FRAME", n_frames, "_FRAME")]
        for t, per in [("OI_VIS", 6), ("OI_VIS2", 6), ("OI_T3", 4), ("OI_FLUX", 4)]
    ],
}
import os, subprocess, tempfile
with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
    json.dump(expect, f)
script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "check_oifits.py")
r = subprocess.run([sys.executable, script, f"{out}/vis.oifits", f.name], capture_output=True, text=True)
os.unlink(f.name)
assert r.returncode == 0 and r.stdout.startswith("OK"), r.stdout + r.stderr
print("OK")
