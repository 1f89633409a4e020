#!/usr/bin/env bash
# One shard of `gravity-ft batch` per task of a Slurm job array.
#
#   sbatch --array=0-3 scripts/slurm/batch.sbatch [gravity-ft batch arguments...]
#   GRAVITY_FT=/path/to/gravity-ft sbatch --array=0-3 scripts/slurm/batch.sbatch IN -o OUT
#
# Each task runs `gravity-ft batch "$@"` with no --shard: gravity-ft reads its shard itself from
# the array, as (SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN) / SLURM_ARRAY_TASK_COUNT, so
# --array=0-3 and --array=1-4 both give the shards 0/4..3/4. After a failed or killed task,
# submit the whole array again with the same arguments and size (a one-task array would be a
# single shard 0/1 of everything): exposures already done are skipped. Afterwards,
# `gravity-ft report` merges the shards' manifests.
#
# GRAVITY_FT: the binary, default `gravity-ft` on PATH. sbatch exports the submitting
# environment (--export=ALL, its default), so GRAVITY_FT and PATH set at submission reach here.
# Relative paths in the arguments are relative to the folder sbatch was run from (the job's
# working directory). The #SBATCH lines below are defaults; options given to sbatch win.
#
#SBATCH --job-name=gravity-ft-batch
#SBATCH --output=slurm-%A_%a.out
#SBATCH --cpus-per-task=1
# Example array (give it to sbatch; an #SBATCH --array line here would fix the shard count):
#   #SBATCH --array=0-3
set -euo pipefail

if [ -z "${SLURM_ARRAY_TASK_ID:-}" ]; then
  echo "batch.sbatch: not a job-array task (submit with sbatch --array=0-N)" >&2
  exit 2
fi

gravity_ft=${GRAVITY_FT:-gravity-ft}
command -v "$gravity_ft" >/dev/null ||
  { echo "batch.sbatch: $gravity_ft not found (set GRAVITY_FT or PATH)" >&2; exit 127; }

echo "batch.sbatch: job ${SLURM_ARRAY_JOB_ID:-?} task $SLURM_ARRAY_TASK_ID" \
  "(min ${SLURM_ARRAY_TASK_MIN:-?}, count ${SLURM_ARRAY_TASK_COUNT:-?}) on $(hostname)," \
  "${SLURM_CPUS_PER_TASK:-1} CPU(s)"
exec "$gravity_ft" batch "$@"
