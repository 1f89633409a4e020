#!/usr/bin/env bash
# Fuzz several targets for SECONDS each, JOBS of them at a time, at a low priority (nice 10) so
# that other work on the machine goes first (fuzz/README.md):
#   campaign.sh SECONDS JOBS TARGET...
# Each target's log is out/TARGET.log; its statistics out/TARGET/default/fuzzer_stats.
set -euo pipefail
cd "$(dirname "$0")"
seconds=$1
jobs=$2
shift 2
mkdir -p out
running=0
for t in "$@"; do
  if [ "$running" -ge "$jobs" ]; then
    wait -n
    running=$((running - 1))
  fi
  echo "$(date -u +%H:%M:%S) start $t"
  nice -n 10 ./run.sh "$t" "$seconds" > "out/$t.log" 2>&1 &
  running=$((running + 1))
done
wait
echo "$(date -u +%H:%M:%S) done"
