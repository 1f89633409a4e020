#!/usr/bin/env bash
# Replay at the speed of its core (issue 19): the criterion `Core::step` benchmark and the
# end-to-end replay, back to back on one machine, and their ratios. A benchmark, not a test:
# run it on a quiet machine (absolute rates differ by 2x between machines of one kind; the
# ratios measured in one run are what compare).
#
#   scripts/bench-speed.sh [RUNS]      (default 5 replays of each kind; needs GNU /usr/bin/time)
#   BASELINE=/path/to/other/gravity-ft scripts/bench-speed.sh [RUNS]
#
# With BASELINE, every replay of this build is paired with one of that binary (alternating, so
# that both see the same state of the machine) and both are printed, with their ratio.
#
# Prints, for the 300 s at-good exposure (272 700 DITs at 909 Hz, in the page cache):
#   - Core::step (core_step/combined_6ch, criterion's median) in µs and DIT/s, before and after
#     the replays (the ratios use the mean of the two);
#   - replay with every product, and with --tables minimal: median wall clock, DIT/s, and the
#     ratio of that throughput to Core::step's;
#   - CPU time (user + sys) per DIT over Core::step's time;
#   - peak RSS of a 1 min against a 10 min replay (medians of three);
#   - batch over a folder of four such exposures (--jobs 2) in DIT/s against what it does to
#     each standalone (replay, then fit-atmosphere on its POL).
# The exposures are simulated once into $BENCH_DIR (default /tmp/gravity-ft-bench, shared
# with scripts/bench-replay.sh and scripts/count-instructions.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
command -v /usr/bin/time >/dev/null || { echo "needs GNU time (apt-get install time)" >&2; exit 1; }
. scripts/bench-inputs.sh

# Criterion's median of `Core::step` in ns. Measured before and after the replays: the
# machine's speed drifts by tens of per cent within minutes, and the ratios use the mean of
# the two (the drift is printed).
core_step_ns() {
  cargo bench -q --bench core_step -- --quiet core_step/combined_6ch > "$dir/criterion.log" 2>&1 \
    || { cat "$dir/criterion.log" >&2; exit 1; }
  python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['median']['point_estimate'])" \
    "${CARGO_TARGET_DIR:-target}/criterion/core_step/combined_6ch/new/estimates.json"
}
echo "Core::step (cargo bench --bench core_step -- core_step/combined_6ch):"
core_start=$(core_step_ns)
awk -v t="$core_start" 'BEGIN { printf "  before the replays: %.3f µs per DIT (%.0f DIT/s)\n", t / 1000, 1e9 / t }'

# One replay of obs$1.fits with extra arguments $3..., its "wall user sys peak_rss_kB" line
# appended to $2 (by $exe, default this build).
once() {
  local s=$1 log=$2
  shift 2
  cat "$dir/obs$s.fits" > /dev/null
  rm -rf "$dir/s$s"
  sync
  /usr/bin/time -o "$dir/time.tmp" -f "%e %U %S %M" "${exe:-$bin}" replay "$dir/obs$s.fits" \
    --p2vm testdata/sim/p2vm.fits --piezo testdata/sim/piezo.fits -o "$dir/s$s" -q "$@" \
    > /dev/null 2> /dev/null
  tail -n 1 "$dir/time.tmp" >> "$log"
}
median_col() { sort -n -k"$2" "$1" | awk -v c="$2" '{ v[NR] = $c } END { print v[int((NR + 1) / 2)] }'; }
median_cpu() { awk '{ print $2 + $3 }' "$1" | sort -n | awk '{ v[NR] = $1 } END { print v[int((NR + 1) / 2)] }'; }

# Full products and --tables minimal alternate (and this build with BASELINE), so that all
# see the same machine.
kinds="full minimal"
[ -n "${BASELINE:-}" ] && kinds="full minimal baseline-full baseline-minimal"
for kind in $kinds; do : > "$dir/speed.$kind"; done
for _ in $(seq "$runs"); do
  if [ -n "${BASELINE:-}" ]; then
    exe=$BASELINE once 300 "$dir/speed.baseline-full"
    exe=$BASELINE once 300 "$dir/speed.baseline-minimal" --tables minimal
  fi
  once 300 "$dir/speed.full"
  once 300 "$dir/speed.minimal" --tables minimal
done
core_end=$(core_step_ns)
core_ns=$(awk -v a="$core_start" -v b="$core_end" 'BEGIN { print (a + b) / 2 }')
awk -v a="$core_start" -v b="$core_end" -v t="$core_ns" 'BEGIN {
  printf "  after the replays: %.3f µs per DIT (drift %+.1f %%); the ratios below use the mean, %.3f µs\n",
    b / 1000, 100 * (b / a - 1), t / 1000 }'
n=272700
for kind in $kinds; do
  w=$(median_col "$dir/speed.$kind" 1)
  c=$(median_cpu "$dir/speed.$kind")
  awk -v k="$kind" -v w="$w" -v c="$c" -v n=$n -v t="$core_ns" 'BEGIN {
    printf "replay, %-16s: median wall %.3f s (%.0f DIT/s) = %.2f x Core::step; CPU %.3f s = %.2f µs per DIT = %.2f x Core::step\n",
      k, w, n / w, (n / w) / (1e9 / t), c, 1e6 * c / n, (1e9 * c / n) / t }'
done
if [ -n "${BASELINE:-}" ]; then
  for kind in full minimal; do
    awk -v a="$(median_col "$dir/speed.baseline-$kind" 1)" -v b="$(median_col "$dir/speed.$kind" 1)" \
      -v k="$kind" 'BEGIN { printf "  %s: median wall, this / baseline: %.3f\n", k, b / a }'
  done
fi

# Peak RSS: the median of three replays of each length, alternating.
: > "$dir/speed.60"
: > "$dir/speed.600"
for _ in 1 2 3; do
  once 60 "$dir/speed.60"
  once 600 "$dir/speed.600"
done
awk -v a="$(median_col "$dir/speed.60" 4)" -v b="$(median_col "$dir/speed.600" 4)" \
  'BEGIN { printf "peak RSS (median of 3): %d kB (1 min), %d kB (10 min): %+.1f %%\n", a, b, 100 * (b / a - 1) }'

# A batch over a folder of four 300 s observations, against what it does for each of them
# standalone: replay (the median above) and fit-atmosphere on its POL. The calibrations are
# given by hand, as to the replays above.
/usr/bin/time -o "$dir/time.tmp" -f "%e %U %S %M" "$bin" fit-atmosphere "$dir/s300/pol.parquet" \
  -o "$dir/s300/ar.fits" --force > /dev/null 2>&1
fw=$(tail -n 1 "$dir/time.tmp" | cut -d' ' -f1)
night="$dir/speed-night"
if [ ! -d "$night" ]; then
  rm -rf "$night.tmp"
  mkdir -p "$night.tmp"
  for i in 1 2 3 4; do
    "$bin" simulate observation --preset at-good --duration 300 --seed "$i" --instrument-seed 1 \
      --start "2026-12-10T0$i:00:00" -q -o "$night.tmp/obs$i.fits"
  done
  mv "$night.tmp" "$night"
fi
cat "$night"/*.fits > /dev/null
rm -rf "$dir/speed-batch"
sync
/usr/bin/time -o "$dir/time.tmp" -f "%e %U %S %M" "$bin" batch "$night" -o "$dir/speed-batch" \
  --p2vm testdata/sim/p2vm.fits --piezo testdata/sim/piezo.fits --jobs 2 -q > /dev/null 2>&1
bw=$(tail -n 1 "$dir/time.tmp" | cut -d' ' -f1)
w=$(median_col "$dir/speed.full" 1)
awk -v bw="$bw" -v w="$w" -v fw="$fw" -v n=$n 'BEGIN {
  printf "batch of 4 x 300 s (--jobs 2): wall %.2f s, %.0f DIT/s; standalone replay + fit-atmosphere %.2f + %.2f s per exposure, %.0f DIT/s; batch / standalone = %.2f\n",
    bw, 4 * n / bw, w, fw, n / (w + fw), (4 * n / bw) / (n / (w + fw)) }'
