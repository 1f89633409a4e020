#!/usr/bin/env bash
# End-to-end benchmark of `gravity-ft replay` (issue #5): throughput on a 300 s at-good exposure
# (272 700 DITs at 909 Hz) and peak memory for 1 min against 10 min of the same preset.
#
#   scripts/bench-replay.sh [RUNS]        (default 5 runs of each; needs GNU /usr/bin/time)
#   BASELINE=/path/to/other/gravity-ft scripts/bench-replay.sh [RUNS]
#
# With BASELINE, the throughput runs alternate between that binary and this build (baseline
# first in each pair), so that both see the same state of a noisy machine, and the medians'
# ratio is printed; the memory runs are this build's only.
#
# Builds the release binary, simulates the exposures once into $BENCH_DIR (default
# /tmp/gravity-ft-bench, about 650 MB), reads each one so that it is in the page cache, then
# replays each RUNS times with `sync` before every run (the previous run's products would
# otherwise be written back to disk during the next one) and into an output directory that does
# not exist yet: the previous run's products are deleted before the clock starts (with --force,
# replay itself deletes them after writing the new ones, 70 ms of kernel time for 300 MB that
# is not part of replaying). Prints every run, the best and median wall clock with DIT/s, and
# the ratio of the peak RSS for 10 min over 1 min.
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
. scripts/bench-inputs.sh
cat "$dir"/obs60.fits "$dir"/obs300.fits "$dir"/obs600.fits > /dev/null

# One replay of obs$1.fits by binary $2, its "wall user sys peak_rss_kB" line appended to $3.
once() {
  rm -rf "$dir/r$1"
  sync
  /usr/bin/time -o "$dir/time.tmp" -f "%e %U %S %M" "$2" replay "$dir/obs$1.fits" \
    --p2vm testdata/sim/p2vm.fits --piezo testdata/sim/piezo.fits -o "$dir/r$1" -q \
    > /dev/null 2> /dev/null
  tail -n 1 "$dir/time.tmp" >> "$3"
}

# The runs of file $1 (lines as `once` writes them), for $2 DITs, labelled $3.
report() {
  sort -n "$1" | awk -v s="$3" -v n="$2" '
    { w[NR] = $1; printf "  %8s: wall %.2f s, user %.2f s, sys %.2f s, peak RSS %d kB\n", s, $1, $2, $3, $4 }
    END { m = w[int((NR + 1) / 2)]
          printf "  %8s: best %.2f s (%.0f DIT/s), median %.2f s (%.0f DIT/s)\n", s, w[1], n / w[1], m, n / m }'
}
median() { sort -n "$1" | awk '{ w[NR] = $1 } END { print w[int((NR + 1) / 2)] }'; }

# RUNS replays of obs$1.fits, one "wall user sys peak_rss_kB" line each, into $dir/times$1.
measure() {
  : > "$dir/times$1"
  for _ in $(seq "$runs"); do
    once "$1" "$bin" "$dir/times$1"
  done
  report "$dir/times$1" "$2" "$1 s"
}
peak() { sort -n -k4 "$dir/times$1" | tail -n 1 | awk '{ print $4 }'; }

echo "throughput:"
if [ -n "${BASELINE:-}" ]; then
  : > "$dir/times300"
  : > "$dir/times300.baseline"
  for _ in $(seq "$runs"); do
    once 300 "$BASELINE" "$dir/times300.baseline"
    once 300 "$bin" "$dir/times300"
  done
  report "$dir/times300.baseline" 272700 baseline
  report "$dir/times300" 272700 "this"
  awk -v a="$(median "$dir/times300.baseline")" -v b="$(median "$dir/times300")" \
    'BEGIN { printf "  median wall, this / baseline: %.3f\n", b / a }'
else
  measure 300 272700
fi
echo "memory, 1 min against 10 min:"
measure 60 54540
measure 600 545400
awk -v a="$(peak 60)" -v b="$(peak 600)" \
  'BEGIN { printf "  highest peak RSS: %d kB (1 min), %d kB (10 min): %+.1f %%\n", a, b, 100 * (b / a - 1) }'
