#!/usr/bin/env bash
# Point Slurm's clients (sbatch, squeue, sinfo, scancel, scontrol) at the test cluster that
# `scripts/slurm/cluster.sh start DIR` runs:
#
#   source scripts/slurm/env.sh DIR          # in bash: exports SLURM_CONF=DIR/slurm.conf
#   eval "$(scripts/slurm/env.sh DIR)"       # from any POSIX shell: prints the export line
#
# The one line it amounts to: export SLURM_CONF="$DIR/slurm.conf". A program that starts the
# clients itself (a Rust test) sets SLURM_CONF in their environment instead.
# Sourced, it leaves the caller's shell options (set -e and so on) as they were.

_gft_slurm_dir=${1:?usage: source scripts/slurm/env.sh DIR}
if [ ! -f "$_gft_slurm_dir/slurm.conf" ]; then
  echo "env.sh: no $_gft_slurm_dir/slurm.conf (run scripts/slurm/cluster.sh start $_gft_slurm_dir)" >&2
  unset _gft_slurm_dir
  # shellcheck disable=SC2317 # exit when executed, return when sourced
  return 1 2>/dev/null || exit 1
fi
_gft_slurm_conf="$(cd "$_gft_slurm_dir" && pwd -P)/slurm.conf"
unset _gft_slurm_dir
if [ "${BASH_SOURCE[0]:-$0}" = "$0" ]; then
  # Executed: print the line for eval.
  printf 'export SLURM_CONF=%q\n' "$_gft_slurm_conf"
else
  export SLURM_CONF="$_gft_slurm_conf"
fi
unset _gft_slurm_conf
