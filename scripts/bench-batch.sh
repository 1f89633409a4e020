#!/usr/bin/env bash
# Batch over a night against the standalone subcommands on the same files (issue #15 "Measure"):
# a folder with one calibration set, a PIEZOTF and N observations of D s (default 12 × 300 s,
# an hour of observations at 909 Hz), then
#   1. the standalone subcommands one after the other (calibrate, identify-piezo, and for each
#      observation replay + fit-atmosphere, as batch runs them), summed;
#   2. `batch --jobs 1` and `batch --jobs 2` into fresh OUTs;
# printing wall times, the orchestration's cost (batch --jobs 1 over the sum), peak RSS and
# DIT/s. A benchmark, not a test: run it on a quiet machine.
#
#   scripts/bench-batch.sh [N_OBS] [DURATION_S] [WORKDIR]
set -euo pipefail
cd "$(dirname "$0")/.."
n_obs=${1:-12}
dur=${2:-300}
work=${3:-${TMPDIR:-/tmp}/gft-bench-batch}
cargo build --release -q -p gravity-ft-cli --no-default-features
bin=$PWD/target/release/gravity-ft
mkdir -p "$work/night"
cd "$work"

# Each exposure its own start (and so its own ARCFILE), as at the telescope: 60 s apart for
# the calibrations from 21:00, the observations from 01:00.
t=0
sim() {
  "$bin" simulate "$@" --instrument-seed 7 -q --force \
    --start "$(date -u -d "@$((1797195600 + t))" +%Y-%m-%dT%H:%M:%S)"
  t=$((t + 60))
}
if [ ! -f night/.complete-$n_obs-$dur ]; then
  rm -rf night && mkdir night
  echo "== simulating the night: calibrations, a PIEZOTF, $n_obs × $dur s observations"
  sim dark --duration 2 -o night/dark.fits
  for b in 1 2 3 4; do sim flat --beam $b --duration 2 -o night/flat$b.fits; done
  for p in 12 13 14 23 24 34; do sim p2vm --pair $p --duration 4 -o night/p2vm$p.fits; done
  sim wave --duration 4 -o night/wave.fits
  sim piezotf --duration 40 -o night/piezotf.fits
  t=14400
  for k in $(seq 1 "$n_obs"); do
    sim observation --preset at-good --duration "$dur" --seed "$k" -o "$(printf 'night/obs%02d.fits' "$k")"
    t=$((t + dur))
  done
  touch night/.complete-$n_obs-$dur
fi
du -sh night

# Wall time (s) and peak RSS (kB) of a command, from GNU time.
measure() {
  local log=$1; shift
  /usr/bin/time -f '%e %M' -o "$log.time" "$@" >"$log.out" 2>"$log.err"
  cat "$log.time"
}

echo "== standalone subcommands, one after the other"
rm -rf alone && mkdir alone
total=0
peak=0
add() { read -r w m <<<"$1"; total=$(echo "$total + $w" | bc); [ "$m" -gt "$peak" ] && peak=$m; true; }
add "$(measure alone/calibrate "$bin" calibrate night/dark.fits night/flat*.fits night/p2vm*.fits night/wave.fits -o alone/p2vm.fits)"
add "$(measure alone/piezo "$bin" identify-piezo night/piezotf.fits -o alone/piezo.fits)"
for f in night/obs[0-9][0-9].fits; do
  s=$(basename "$f" .fits)
  add "$(measure "alone/$s-replay" "$bin" replay "$f" --p2vm alone/p2vm.fits --piezo alone/piezo.fits -o "alone/$s" -q)"
  window=40; [ "$dur" -lt 40 ] && window=0
  add "$(measure "alone/$s-ar" "$bin" fit-atmosphere "alone/$s/pol.parquet" --window "$window" -o "alone/$s/ar.fits")"
done
echo "sum of the standalone subcommands: $total s (peak RSS $((peak / 1024)) MB)"

dits=$(( n_obs * dur * 909 ))
for jobs in 1 2; do
  rm -rf "out$jobs"
  read -r w m <<<"$(measure "batch$jobs" "$bin" batch night -o "out$jobs" -q --jobs "$jobs")"
  ratio=$(echo "scale=3; $w / $total" | bc)
  echo "batch --jobs $jobs: $w s, peak RSS $((m / 1024)) MB, $(echo "$dits / $w" | bc) DIT/s, ×$ratio of the standalone sum"
  tail -1 "batch$jobs.err"
done
