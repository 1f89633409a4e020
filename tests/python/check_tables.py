"""Tables that know what they are (issue 16 item 1), checked with the readers users query them
with, DuckDB and polars (pyarrow and astropy for the expectations):

- a glob over the telemetry of a simulated and of a real (no simulator columns) replay reads as
  one table, with identical schemas, in DuckDB and polars; the simulator's columns are NaN in the
  real one and finite in the simulated one;
- `WHERE scope = 'exposure'` works in DuckDB, and the residual and baseline tables carry the
  exposure's `night` and `exposure_id`; baselines.parquet holds the residual table's exposure rows;
- every Parquet product carries the identity as key-value metadata, the same keys everywhere,
  the values those of the recording's header (night = DATE-OBS − 12 h, MJD-OBS, ARCFILE, DPR TYPE,
  target, RA/DEC, stations, telescope type, rate), read through pyarrow and DuckDB alike;
- CSV and Parquet of one table give the same types in polars and in DuckDB with their defaults
  (float32 columns read as 64-bit floats from CSV, which has no width; DuckDB's CSV sniffer types
  the `YYYY-MM-DD` night as DATE, docs/formats.md);
- one type per column name over every product, and no column named after a DuckDB keyword that
  cannot name a column unquoted.

usage: check_tables.py SIM_OUT SIM_REC REAL_OUT REAL_REC CSV_OUT AR_PARQUET REAL_CSV_OUT
(CSV_OUT, REAL_CSV_OUT: `--format csv` replays of SIM_REC and REAL_REC.) Prints OK, or raises.
"""
import datetime
import glob
import math
import os
import re
import sys

import duckdb
import polars as pl
import pyarrow.parquet as pq
from astropy.io import fits

sim_out, sim_rec, real_out, real_rec, csv_out, ar_parquet, real_csv_out = sys.argv[1:8]
baselines = [12, 13, 14, 23, 24, 34]
con = duckdb.connect()


def q(path):
    return "'" + path.replace("'", "''") + "'"


# --- What the header says (the expectations, computed here from astropy's reading) -----------
def expected_identity(rec):
    h = fits.getheader(rec)
    date_obs = h["DATE-OBS"]
    start = datetime.datetime.fromisoformat(date_obs)
    night = (start - datetime.timedelta(hours=12)).date().isoformat()
    arcfile = h["ARCFILE"].strip()
    arcfile = arcfile[: -len(".fits")] if arcfile.endswith(".fits") else arcfile
    stations = "-".join(h[f"HIERARCH ESO ISS CONF STATION{t}"].strip() for t in range(1, 5))
    target = h.get("HIERARCH ESO FT ROBJ NAME", h.get("OBJECT", "")).strip()
    telescop = h["TELESCOP"]
    return {
        "night": night,
        "exposure_id": re.sub(r"[^A-Za-z0-9._-]", "_", arcfile),
        "dpr_type": h["HIERARCH ESO DPR TYPE"].split(",")[0].strip(),
        "target": target,
        "ra_deg": float(h["RA"]),
        "dec_deg": float(h["DEC"]),
        "mjd_obs": float(h["MJD-OBS"]),
        "stations": stations,
        "telescope": {"U": "UT", "A": "AT"}[telescop.split("-")[2][0]],
        "rate_hz": 1.0 / float(h["HIERARCH ESO FT RATE"]),
    }


sim_id, real_id = expected_identity(sim_rec), expected_identity(real_rec)
assert sim_id["exposure_id"] != real_id["exposure_id"], "the two recordings must differ"
assert sim_id["night"] != real_id["night"], "the two recordings must differ"

# --- Key-value metadata ----------------------------------------------------------------------
IDENTITY_KEYS = ["night", "exposure_id", "dpr_type", "target", "ra_deg", "dec_deg", "mjd_obs",
                 "date_obs", "stations", "telescope", "rate_hz"]
ALL_KEYS = ["product"] + IDENTITY_KEYS + ["core_config_hash", "gravity_ft_version"]


def kv_pyarrow(path):
    md = pq.read_metadata(path).metadata or {}
    return {k.decode(): v.decode() for k, v in md.items()}


def kv_duckdb(path):
    rows = con.execute(
        f"SELECT key::VARCHAR, value::VARCHAR FROM parquet_kv_metadata({q(path)})"
    ).fetchall()
    return dict(rows)


def check_identity(path, want, product):
    kv = kv_pyarrow(path)
    assert kv == kv_duckdb(path), (path, kv, kv_duckdb(path))
    assert sorted(kv) == sorted(ALL_KEYS), (path, sorted(kv))
    assert kv["product"] == product, (path, kv["product"])
    for k in ["night", "exposure_id", "dpr_type", "target", "stations", "telescope"]:
        assert kv[k] == want[k], (path, k, kv[k], want[k])
    # Numbers: the shortest round-trip form, so the header's value comes back exactly (the
    # rate is 1/period, to rounding).
    for k in ["ra_deg", "dec_deg", "mjd_obs"]:
        assert float(kv[k]) == want[k], (path, k, kv[k], want[k])
    assert math.isclose(float(kv["rate_hz"]), want["rate_hz"], rel_tol=1e-12), (path, kv["rate_hz"])
    assert kv["core_config_hash"].startswith("blake3:") and len(kv["core_config_hash"]) == 23, kv
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", kv["gravity_ft_version"]), kv
    return kv


hashes = set()
for out, want in [(sim_out, sim_id), (real_out, real_id)]:
    for product in ["telemetry", "pol", "psd", "residuals", "baselines"]:
        kv = check_identity(f"{out}/{product}.parquet", want, product)
        hashes.add((out, kv["core_config_hash"]))
# One configuration hash per replay, the same in each of its tables.
assert len(hashes) == 2, hashes
# fit-atmosphere on replay's pol.parquet: the model says which exposure it is of.
check_identity(ar_parquet, sim_id, "ar")

# --- A glob over simulated and real telemetry ------------------------------------------------
tel = [f"{sim_out}/telemetry.parquet", f"{real_out}/telemetry.parquet"]
schemas = [
    con.execute(f"DESCRIBE SELECT * FROM read_parquet({q(p)})").fetchall() for p in tel
]
assert schemas[0] == schemas[1], "telemetry schemas differ between simulated and real"
for p in tel:
    assert pl.read_parquet_schema(p) == pl.read_parquet_schema(tel[0]), p
parent = os.path.commonpath([sim_out, real_out])
pattern = f"{parent}/*/telemetry.parquet"
assert sorted(glob.glob(pattern)) == sorted(tel), (pattern, glob.glob(pattern))
n_sim = pl.read_parquet(tel[0]).height
n_real = pl.read_parquet(tel[1]).height
both = pl.scan_parquet(pattern).collect()
assert both.height == n_sim + n_real, (both.height, n_sim, n_real)
sim_cols = [f"sim_u_piezo_{t}" for t in range(1, 5)]
counts = con.execute(
    f"SELECT count(*), "
    + ", ".join(f"count(*) FILTER (WHERE isnan({c}))" for c in sim_cols)
    + f" FROM read_parquet({q(pattern)}, filename = true) GROUP BY filename ORDER BY filename"
).fetchall()
by_file = dict(zip(sorted(tel), counts))
# The real recording has no simulator commands: NaN everywhere; the simulated one has them.
assert all(n == by_file[tel[1]][0] for n in by_file[tel[1]][1:]), by_file
assert all(n == 0 for n in by_file[tel[0]][1:]), by_file

# --- residuals and baselines: scope, night, exposure_id ------------------------------------
for out, want in [(sim_out, sim_id), (real_out, real_id)]:
    rows = con.execute(
        f"SELECT night, exposure_id, baseline, science_frame FROM read_parquet({q(out + '/residuals.parquet')}) "
        "WHERE scope = 'exposure' ORDER BY baseline"
    ).fetchall()
    assert [r[2] for r in rows] == baselines, rows
    assert all(r[0] == want["night"] and r[1] == want["exposure_id"] for r in rows), rows
    assert all(r[3] == -1 for r in rows), rows
    frames = con.execute(
        f"SELECT min(science_frame), count(DISTINCT night), count(DISTINCT exposure_id) "
        f"FROM read_parquet({q(out + '/residuals.parquet')}) WHERE scope <> 'exposure'"
    ).fetchone()
    assert frames == (0, 1, 1), frames
    # baselines.parquet: the residual table's exposure rows, one per baseline, same values.
    b = pl.read_parquet(f"{out}/baselines.parquet")
    r = pl.read_parquet(f"{out}/residuals.parquet").filter(pl.col("scope") == "exposure")
    assert b["baseline"].to_list() == baselines, b
    shared = [c for c in b.columns]
    assert set(shared) <= set(r.columns), set(shared) - set(r.columns)
    assert b.equals(r.select(shared)), (b, r.select(shared))
    for c in ["median_snr", "rms_nm", "rms_nm_noise_subtracted", "tracking_ratio", "fringe_jumps"]:
        assert c in b.columns, c
# Over both replays at once, by night.
per_night = con.execute(
    f"SELECT night, count(*) FROM read_parquet({q(parent + '/*/baselines.parquet')}) "
    "GROUP BY night ORDER BY night"
).fetchall()
assert per_night == sorted([(sim_id["night"], 6), (real_id["night"], 6)]), per_night

# --- CSV and Parquet: the same types with the readers' defaults ------------------------------
def kind_polars(dtype):
    return pl.Float64 if dtype == pl.Float32 else dtype


def kind_duckdb(t):
    return "DOUBLE" if t == "FLOAT" else t


pairs = [(f"{sim_out}/{p}.parquet", f"{sim_out}/{p}.csv") for p in ["residuals", "baselines"]]
# The real recording's recorded-only columns (sim_u_piezo_*) are NaN throughout: still floats.
pairs += [
    (f"{o}/{p}.parquet", f"{c}/{p}.csv")
    for o, c in [(sim_out, csv_out), (real_out, real_csv_out)]
    for p in ["telemetry", "pol", "psd"]
]
for pq_path, csv_path in pairs:
    a = pl.read_parquet_schema(pq_path)
    b = pl.read_csv(csv_path).schema
    assert list(a) == list(b), (csv_path, list(a), list(b))
    bad = {c: (a[c], b[c]) for c in a if kind_polars(a[c]) != b[c]}
    assert not bad, (csv_path, bad)
    ta = dict((r[0], r[1]) for r in con.execute(f"DESCRIBE SELECT * FROM read_parquet({q(pq_path)})").fetchall())
    tb = dict((r[0], r[1]) for r in con.execute(f"DESCRIBE SELECT * FROM read_csv({q(csv_path)})").fetchall())
    assert list(ta) == list(tb), csv_path
    bad = {c: (ta[c], tb[c]) for c in ta if kind_duckdb(ta[c]) != tb[c]}
    # The one documented difference: DuckDB's sniffer reads a YYYY-MM-DD string as a DATE.
    if "night" in ta:
        assert bad.pop("night") == ("VARCHAR", "DATE"), (csv_path, ta["night"], tb["night"])
    assert not bad, (csv_path, bad)
    # Baselines are integers in both (a quoted "12" used to read as a string in one reader and
    # an integer in the other).
    if "baseline" in a:
        assert a["baseline"] == pl.Int64 and tb["baseline"] == "BIGINT", (a["baseline"], tb["baseline"])

# --- One type per column name, no column named after a keyword -------------------------------
products = glob.glob(f"{sim_out}/*.parquet") + glob.glob(f"{real_out}/*.parquet") + [ar_parquet]
assert len(products) == 11, products
types = {}
for p in products:
    for name, dtype in pl.read_parquet_schema(p).items():
        types.setdefault(name, set()).add(dtype)
mixed = {n: t for n, t in types.items() if len(t) > 1}
assert not mixed, mixed
assert types["science_frame"] == {pl.Int64} and types["baseline"] == {pl.Int64}, types
assert types["night"] == {pl.String} and types["exposure_id"] == {pl.String}, types
forbidden = {
    k for (k,) in con.execute(
        "SELECT keyword_name FROM duckdb_keywords() "
        "WHERE keyword_category IN ('reserved', 'type_function')"
    ).fetchall()
}
assert "window" in forbidden and "end" in forbidden, "DuckDB's keyword list changed"
names = set(types)
for c in glob.glob(f"{csv_out}/*.csv") + glob.glob(f"{real_csv_out}/*.csv"):
    names |= set(pl.read_csv(c, n_rows=1).columns)
clash = sorted(n for n in names if n.lower() in forbidden)
assert not clash, clash
# Every column can be named unquoted in DuckDB.
for p in products:
    cols = ", ".join(pl.read_parquet_schema(p))
    con.execute(f"SELECT {cols} FROM read_parquet({q(p)}) LIMIT 1").fetchall()

print("OK")
