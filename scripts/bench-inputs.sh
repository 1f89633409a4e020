# Sourced by the replay benchmarks (bench-replay.sh, bench-speed.sh): builds the release
# binary without `report` (no polars) and simulates the at-good exposures of 1, 5 and 10 min
# (seed 1, instrument seed 1) once into $BENCH_DIR (default /tmp/gravity-ft-bench). Sets
# `dir` and `bin`.
dir="${BENCH_DIR:-/tmp/gravity-ft-bench}"
mkdir -p "$dir"
cargo build --release -q -p gravity-ft-cli --no-default-features
bin="${CARGO_TARGET_DIR:-target}/release/gravity-ft"
for s in 60 300 600; do
  f="$dir/obs$s.fits"
  [ -f "$f" ] || "$bin" simulate observation --preset at-good --duration "$s" --seed 1 \
    --instrument-seed 1 -q -o "$f"
done
