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

pol = pl.read_parquet(f"{out}/pol.parquet")
assert pol.height == tel.num_rows
psd = pl.read_parquet(f"{out}/psd.parquet")

# The PSD starts at the first row where every POL is finite; scipy on the same samples.
P = np.column_stack([pol[f"pol_{b}"].to_numpy() for b in baselines])
start = int(np.argmax(np.all(np.isfinite(P), axis=1)))
n = pol.height - start
nperseg = min(4096, n)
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
exp = r_pq.filter(pl.col("window") == "exposure")
assert exp.height == 6, exp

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
print("OK")
