#!/usr/bin/env bash
# Instruction counts of `gravity-ft replay` on the 60 s at-good exposure, per thread, with the
# functions that take the most in each: the steady measure of the replay's work on a machine
# whose wall clock is noisy (see docs/replay.md, "Measured with").
#
#   scripts/count-instructions.sh [TOP]     (default: the 6 heaviest functions per thread)
#
# Needs valgrind (Debian package `valgrind`). Builds the release binary (without `report`, so
# without polars) for x86-64-v2 into
# $COUNT_TARGET_DIR (default /tmp/gravity-ft-target-v2): valgrind 3.19 (Debian's) cannot run
# the AVX-512 instructions of the native build (.cargo/config.toml), nor every AVX encoding of
# an x86-64-v3 build (it stops on `vmovq xmm, xmm`, VEX opcode D6, which the v3 build of the
# POL's order check emits), and the count would otherwise depend on the machine. Counts of a
# v2 build are not comparable with the v3 counts of earlier notes. Simulates the exposure once
# into $BENCH_DIR (default /tmp/gravity-ft-bench, as scripts/bench-replay.sh). About a minute of
# valgrind.
set -euo pipefail
cd "$(dirname "$0")/.."
top="${1:-6}"
command -v valgrind >/dev/null || { echo "needs valgrind (apt-get install valgrind)" >&2; exit 1; }
dir="${BENCH_DIR:-/tmp/gravity-ft-bench}"
target="${COUNT_TARGET_DIR:-/tmp/gravity-ft-target-v2}"
mkdir -p "$dir"
RUSTFLAGS="-C target-cpu=x86-64-v2" CARGO_TARGET_DIR="$target" \
  cargo build --release -q -p gravity-ft-cli --no-default-features
bin="$target/release/gravity-ft"
f="$dir/obs60.fits"
[ -f "$f" ] || "$bin" simulate observation --preset at-good --duration 60 --seed 1 \
  --instrument-seed 1 -q -o "$f"
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
valgrind --tool=callgrind --separate-threads=yes --callgrind-out-file="$out/cg.%p" \
  "$bin" replay "$f" --p2vm testdata/sim/p2vm.fits --piezo testdata/sim/piezo.fits \
  -o "$out/replay" -q > /dev/null 2> "$out/valgrind.log"
grep "I   refs" "$out/valgrind.log" | sed 's/^==[0-9]*== */total: /'
for t in "$out"/cg.*-*; do
  n=$(grep '^summary:' "$t" | awk '{ print $2 }')
  printf '\nthread %s: %s instructions\n' "${t##*-}" "$n"
  callgrind_annotate "$t" 2>/dev/null | sed -n '/file:function/,$p' | sed -n "3,$((top + 2))p" \
    | sed -E 's/ +\[.*\]$//; s/\?\?\?://'
done
