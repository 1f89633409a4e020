#!/usr/bin/env bash
# `gravity-ft report` over N exposures (issue #16 "Measure"; default 1000), each with the tables
# a 300 s replay writes: one real batch of a 300 s at-good observation (its calibration set
# too), whose OBJECT OUTDIR is then cloned N times under other identities across 10 nights.
# The clones' small files that carry the identity (summary.json, baselines.parquet) are
# rewritten per clone; the large ones (pol, residuals, psd, vis.oifits) are hard links, so
# the N OUTDIRs take almost no disk. The manifest lists the N clones. Prints the report's wall
# time and peak RSS (GNU time). A benchmark, not a test: run it on a quiet machine.
#
#   scripts/bench-report.sh [N] [DURATION_S] [WORKDIR] [PYTHON]
#
# PYTHON needs polars (the venv .ci/run makes has it).
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-1000}
dur=${2:-300}
work=${3:-${TMPDIR:-/tmp}/gft-bench-report}
py=${4:-${GRAVITY_FT_PYTHON:-${TMPDIR:-/tmp}/gravity-ft-ci-venv/bin/python}}
cargo build --release -q -p gravity-ft-cli
bin=$PWD/target/release/gravity-ft
mkdir -p "$work"
cd "$work"

if [ ! -f one/.complete-$dur ]; then
  rm -rf one night.mcap night.truth.fits
  echo "== a night with one $dur s observation, through batch"
  "$bin" simulate night --duration "$dur" --observations at-good -q -o night.mcap
  "$bin" batch night.mcap -o one -q
  touch one/.complete-$dur
fi

echo "== $n clones of its OBJECT OUTDIR"
rm -rf many
"$py" - "$n" <<'EOF'
import json, os, shutil, sys
import polars as pl

n = int(sys.argv[1])
m = pl.read_parquet("one/manifest.parquet")
obj = m.filter(pl.col("role") == "OBJECT").row(0, named=True)
src = os.path.join("one", obj["night"], obj["exposure_id"])
rows = []
for k in range(n):
    night = f"2027-01-{1 + k % 10:02d}"
    ident = f"GRAVI.bench-{k:05d}"
    dst = os.path.join("many", night, ident)
    os.makedirs(dst)
    for f in os.listdir(src):
        p = os.path.join(src, f)
        if os.path.isdir(p) or f in ("summary.json", "baselines.parquet", "baselines.csv"):
            continue
        os.link(p, os.path.join(dst, f))
    s = json.load(open(os.path.join(src, "summary.json")))
    s["identity"]["night"] = night
    s["identity"]["exposure_id"] = ident
    s["exposure_stats"]["kmag"] = 4.0 + 6.0 * k / n
    json.dump(s, open(os.path.join(dst, "summary.json"), "w"))
    (pl.read_parquet(os.path.join(src, "baselines.parquet"))
       .with_columns(pl.lit(night).alias("night"), pl.lit(ident).alias("exposure_id"))
       .write_parquet(os.path.join(dst, "baselines.parquet")))
    rows.append({**obj, "night": night, "exposure_id": ident})
pl.DataFrame(rows, schema=m.schema).write_parquet("many/manifest.parquet")
EOF
du -sh --apparent-size many | sed 's/^/apparent size of the clones: /'
du -sh many | sed 's/^/on disk: /'

echo "== report over $n exposures"
rm -rf report
/usr/bin/time -f '%e s wall, %M kB peak RSS' "$bin" report many -o report -q
"$py" -c "import polars as pl; print(pl.read_parquet('report/baselines.parquet').shape, 'baseline rows')"
