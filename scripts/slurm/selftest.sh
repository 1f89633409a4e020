#!/usr/bin/env bash
# Check of the one-node test cluster with a trivial job array:
#
#   scripts/slurm/selftest.sh [DIR]      # DIR: a fresh temporary folder by default
#
# Starts the cluster, runs `sbatch --wait --array=0-3` and `--array=1-4` of a job that writes
# "$SLURM_ARRAY_TASK_ID $SLURM_ARRAY_TASK_MIN $SLURM_ARRAY_TASK_COUNT $(hostname)" to a file per
# task, checks the files, runs scripts/slurm/batch.sbatch with a stand-in GRAVITY_FT, and stops
# the cluster (also when a check fails). Prints "N passed, N failed".
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd -P)
dir=${1:-$(mktemp -d "${TMPDIR:-/tmp}/gft-slurm.XXXXXX")}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd -P)
passed=0
failed=0

check() { # check NAME COMMAND...
  local name=$1
  shift
  if "$@"; then
    echo "ok   $name"
    passed=$((passed + 1))
  else
    echo "FAIL $name"
    failed=$((failed + 1))
  fi
}

cleanup() { "$here/cluster.sh" stop "$dir" >/dev/null 2>&1 || true; }
trap cleanup EXIT

"$here/cluster.sh" start "$dir"
# shellcheck source=SCRIPTDIR/env.sh
source "$here/env.sh" "$dir"

cat >"$dir/trivial.sh" <<'EOF'
#!/bin/bash
#SBATCH --job-name=trivial
#SBATCH --cpus-per-task=1
echo "$SLURM_ARRAY_TASK_ID $SLURM_ARRAY_TASK_MIN $SLURM_ARRAY_TASK_COUNT $(hostname)" \
  >"$OUT/task-$SLURM_ARRAY_TASK_ID.txt"
EOF

# expect_tasks OUT MIN: files for the tasks MIN..MIN+3, each "ID MIN 4 HOST".
expect_tasks() {
  local out=$1 min=$2 id want got ok=0
  for id in $(seq "$min" $((min + 3))); do
    want="$id $min 4 $(hostname)"
    got=$(cat "$out/task-$id.txt" 2>/dev/null || echo missing)
    if [ "$got" != "$want" ]; then
      echo "  $out/task-$id.txt: '$got', expected '$want'" >&2
      ok=1
    fi
  done
  [ "$(find "$out" -name 'task-*.txt' | wc -l)" -eq 4 ] || { echo "  not 4 files in $out" >&2; ok=1; }
  return "$ok"
}

for min in 0 1; do
  out="$dir/array-$min"
  mkdir -p "$out"
  start=$SECONDS
  (cd "$dir" && OUT="$out" sbatch --wait --array="$min-$((min + 3))" \
    --output="$dir/slurm-%A_%a.out" trivial.sh)
  echo "  array $min-$((min + 3)) done in $((SECONDS - start)) s:"
  sed 's/^/    /' "$out"/task-*.txt
  check "array $min-$((min + 3)): four tasks, MIN = $min, COUNT = 4" expect_tasks "$out" "$min"
done

# batch.sbatch with a stand-in binary that records its arguments and the array variables.
cat >"$dir/fake-gravity-ft" <<'EOF'
#!/bin/bash
echo "$* | $SLURM_ARRAY_TASK_ID $SLURM_ARRAY_TASK_MIN $SLURM_ARRAY_TASK_COUNT" \
  >"$OUT/batch-$SLURM_ARRAY_TASK_ID.txt"
EOF
chmod +x "$dir/fake-gravity-ft"
mkdir -p "$dir/batch"
jid=$(cd "$dir" && OUT="$dir/batch" GRAVITY_FT="$dir/fake-gravity-ft" \
  sbatch --parsable --wait --array=0-1 "$here/batch.sbatch" IN --out "OUT DIR")
batch_ok() {
  [ "$(cat "$dir/batch/batch-0.txt" 2>/dev/null)" = "batch IN --out OUT DIR | 0 0 2" ] &&
    [ "$(cat "$dir/batch/batch-1.txt" 2>/dev/null)" = "batch IN --out OUT DIR | 1 0 2" ] &&
    grep -q "batch.sbatch: job $jid task 1" "$dir/slurm-${jid}_1.out"
}
check "batch.sbatch runs \$GRAVITY_FT batch with its arguments, slurm-%A_%a.out" batch_ok

stop_start=$SECONDS
"$here/cluster.sh" stop "$dir"
"$here/cluster.sh" start "$dir"
check "restart after stop: node idle" test "$(sinfo -h -N -o %t)" = idle
"$here/cluster.sh" stop "$dir"
echo "  stop + start + stop: $((SECONDS - stop_start)) s"
none_left() {
  ! "$here/cluster.sh" status "$dir" >/dev/null 2>&1 && [ ! -e "$dir/run/munge.socket" ]
}
check "stopped: no daemons, no socket" none_left

echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
