"""Check a `gravity-ft report` of a batch over a simulated archive, as a user would, with
polars, DuckDB, numpy and an HTML5 parser.

Usage: check_report.py REPORT OUT ARCHIVE_JSON [OTHER_REPORT]

- photons per telescope per second against K: a least-squares line of log10(photons/s)
  against K per telescope type (exposures tracked > 80 %) has slope -0.4 within 0.02, and the
  UT/AT offset at equal K is the collecting-area ratio (8 / 1.8)^2 within 10 %;
- S/N against photons: each point-source baseline's median S/N over `sensitivity`'s curve
  (`snr_theory`, same rate and photons) lies in the bounds given on the command line
  (`--snr-ratio LO HI`), and the median ratio is printed;
- residual against S/N: every baseline row of the report equals its own replay's
  residuals.parquet exposure row (rms_nm, median_snr) exactly;
- the queries of docs/report.md run in DuckDB and polars and agree with the report's
  nights.parquet;
- report.html parses as HTML5 without error (html5lib, strict) and its images are all
  embedded (no file referenced that is missing);
- with OTHER_REPORT: both reports' tables are equal (a sharded batch against a whole one).

Prints one JSON line with the measured figures; exits non-zero on the first failed check.
"""

import json
import math
import os
import sys

import duckdb
import html5lib
import numpy as np
import polars as pl


def fail(msg):
    print(f"FAILED: {msg}")
    sys.exit(1)


def main():
    args = sys.argv[1:]
    lo, hi = 0.0, math.inf
    if "--snr-ratio" in args:
        i = args.index("--snr-ratio")
        lo, hi = float(args[i + 1]), float(args[i + 2])
        del args[i : i + 3]
    report, out, archive_json = args[:3]
    other = args[3] if len(args) > 3 else None
    archive = json.load(open(archive_json))
    result = {}

    exp = pl.read_parquet(os.path.join(report, "exposures.parquet"))
    bl = pl.read_parquet(os.path.join(report, "baselines.parquet"))
    nights = pl.read_parquet(os.path.join(report, "nights.parquet"))
    tri = pl.read_parquet(os.path.join(report, "triangles.parquet"))
    observations = [
        e for n in archive["nights"] for e in n["exposures"] if e["label"] == "OBJECT"
    ]
    if exp.height != len(observations):
        fail(f"{exp.height} exposures in the report, {len(observations)} in the archive")
    done = exp.filter(pl.col("status") == "done")
    result["exposures"] = exp.height
    result["done"] = done.height
    # An exposure that never tracked has no debiased visibilities (a note of the report).
    notes = json.load(open(os.path.join(report, "report.json")))["notes"]
    no_vis = sum(1 for n in notes if "no V²" in n)
    result["without_visibilities"] = no_vis
    if bl.height != 6 * done.height or tri.height != 4 * (done.height - no_vis):
        fail(f"{bl.height} baseline rows, {tri.height} triangle rows for {done.height} exposures")

    # K magnitudes are the archive's.
    by_name = {e["object"]["name"]: e for e in observations}
    for row in done.iter_rows(named=True):
        a = by_name.get(row["target"])
        if a is None:
            fail(f"{row['target']} not in the archive")
        if abs(row["kmag"] - a["kmag"]) > 1e-9 or abs(row["rate_hz"] - a["rate_hz"]) > 0.5:
            fail(f"{row['target']}: K {row['kmag']} rate {row['rate_hz']} vs {a['kmag']} {a['rate_hz']}")

    # Photons against K.
    good = done.filter(pl.col("tracking_ratio") > 0.8)
    fits = {}
    for tel in ["AT", "UT"]:
        d = good.filter(pl.col("telescope") == tel)
        if d.height < 5:
            fail(f"only {d.height} {tel} exposures tracked > 80 %")
        k = d["kmag"].to_numpy()
        y = np.log10(d["photons_per_s"].to_numpy())
        slope, intercept = np.polyfit(k, y, 1)
        fits[tel] = (slope, intercept)
        result[f"photons_slope_{tel}"] = slope
        if abs(slope + 0.4) > 0.02:
            fail(f"{tel}: photons fall by {slope:.4f} dex per magnitude, not -0.4")
    # The offset at equal K, each type on its own line of slope -0.4 (the fitted intercepts
    # with the slope fixed: mean of y + 0.4 k).
    off = {}
    for tel in ["AT", "UT"]:
        d = good.filter(pl.col("telescope") == tel)
        off[tel] = np.mean(np.log10(d["photons_per_s"].to_numpy()) + 0.4 * d["kmag"].to_numpy())
    ratio = 10 ** (off["UT"] - off["AT"])
    area = (8.0 / 1.8) ** 2
    result["ut_over_at"] = ratio
    if abs(ratio / area - 1) > 0.10:
        fail(f"UT/AT photons at equal K {ratio:.2f}, collecting areas {area:.2f}")

    # S/N against photons, point sources only (a binary's visibility lowers its S/N).
    points = {e["object"]["name"] for e in observations if e["target"]["kind"] == "point"}
    pt = bl.join(done.select(["night", "exposure_id", "target"]), on=["night", "exposure_id"])
    pt = pt.filter(pl.col("target").is_in(list(points)) & (pl.col("tracking_ratio") > 0.8))
    r = (pt["median_snr"] / pt["snr_theory"]).to_numpy()
    result["snr_ratio_median"] = float(np.median(r))
    result["snr_ratio_min"] = float(r.min())
    result["snr_ratio_max"] = float(r.max())
    result["snr_points"] = int(len(r))
    if not (lo <= r.min() and r.max() <= hi):
        fail(f"S/N over theory in [{r.min():.3f}, {r.max():.3f}], bounds [{lo}, {hi}]")

    # Residual against S/N: the report's rows are the replays' own.
    for row in bl.iter_rows(named=True):
        res = pl.read_parquet(
            os.path.join(out, row["night"], row["exposure_id"], "residuals.parquet")
        ).filter((pl.col("scope") == "exposure") & (pl.col("baseline") == row["baseline"]))
        if res.height != 1:
            fail(f"{row['exposure_id']} {row['baseline']}: {res.height} exposure rows")
        for c in ["rms_nm", "median_snr", "tracking_ratio"]:
            # The report writes a missing number as null, the replay's table as NaN.
            a, b = row[c], res[c][0]
            a = math.nan if a is None else a
            b = math.nan if b is None else b
            if not (a == b or (math.isnan(a) and math.isnan(b))):
                fail(f"{row['exposure_id']} {row['baseline']} {c}: report {a}, replay {b}")

    # docs/report.md's queries.
    con = duckdb.connect()
    q1 = con.sql(
        f"""SELECT night, baseline, median(rms_nm) AS median_rms_nm, count(*) AS n
            FROM read_parquet('{out}/*/*/baselines.parquet')
            GROUP BY night, baseline ORDER BY night, baseline"""
    ).pl()
    q1p = (
        pl.scan_parquet(f"{out}/*/*/baselines.parquet")
        .group_by(["night", "baseline"])
        .agg(pl.col("rms_nm").median().alias("median_rms_nm"), pl.len().alias("n"))
        .sort(["night", "baseline"])
        .collect()
    )
    ours = nights.sort(["night", "baseline"])
    for q in (q1, q1p):
        if q.height != ours.height:
            fail(f"per night and baseline: {q.height} rows, nights.parquet {ours.height}")
        d = np.abs(q["median_rms_nm"].to_numpy() - ours["median_rms_nm"].to_numpy())
        if d.max() > 1e-9 or list(q["n"]) != list(ours["exposures"]):
            fail(f"per night and baseline: {d.max()} nm off nights.parquet")
    q2 = con.sql(
        f"""SELECT night, exposure_id, tracking_ratio FROM read_parquet('{report}/exposures.parquet')
            WHERE status = 'done' AND tracking_ratio < 0.8 ORDER BY night, exposure_id"""
    ).pl()
    q2p = (
        pl.read_parquet(f"{report}/exposures.parquet")
        .filter((pl.col("status") == "done") & (pl.col("tracking_ratio") < 0.8))
        .select(["night", "exposure_id", "tracking_ratio"])
        .sort(["night", "exposure_id"])
    )
    if not q2.equals(q2p):
        fail("the tracking query differs between DuckDB and polars")
    flagged = exp.filter(pl.col("qc_tracking_below_80"))
    if flagged.height != q2.height:
        fail(f"{flagged.height} flagged, {q2.height} below 80 % by the query")
    result["below_80"] = q2.height

    # report.html.
    page = open(os.path.join(report, "report.html"), "rb").read()
    parser = html5lib.HTMLParser(strict=True)
    try:
        doc = parser.parse(page)
    except Exception as e:  # html5lib raises ParseError in strict mode
        fail(f"report.html: {e}")
    imgs = [el.get("src") for el in doc.iter("{http://www.w3.org/1999/xhtml}img")]
    if len(imgs) < 4 or not all(s.startswith("data:image/png;base64,") for s in imgs):
        fail(f"report.html images: {[s[:30] for s in imgs]}")
    for el in doc.iter("{http://www.w3.org/1999/xhtml}a"):
        href = el.get("href") or ""
        if href and not href.startswith(("http", "#", "data:")):
            if not os.path.exists(os.path.join(report, href)):
                fail(f"report.html links to missing {href}")
    result["images"] = len(imgs)

    if other:
        for t in ["exposures", "baselines", "triangles", "nights"]:
            a = pl.read_parquet(os.path.join(report, f"{t}.parquet"))
            b = pl.read_parquet(os.path.join(other, f"{t}.parquet"))
            if not a.equals(b):
                fail(f"{t}.parquet differs between the two reports")
        result["reports_equal"] = True
    print(json.dumps(result))


if __name__ == "__main__":
    main()
