#!/usr/bin/env bash
# Fuzz one target with AFL++ for SECONDS (fuzz/README.md): run.sh TARGET SECONDS.
# Corpus in corpus/TARGET, output in out/TARGET (not committed). One process, not pinned to a
# core (AFL_NO_AFFINITY): the machine is shared.
set -euo pipefail
cd "$(dirname "$0")"
target=$1
seconds=$2
export AFL_SKIP_CPUFREQ=1 AFL_NO_AFFINITY=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 \
    AFL_NO_UI=1 AFL_STATSD=0
mkdir -p out
out=out/$target
# A rerun goes on from where the last one stopped ("-i -" resumes).
if [ -d "$out/default/queue" ]; then input=-; else input=corpus/$target; fi
# FITS targets get a dictionary of header tokens (dict/fits.dict).
dict=()
case $target in
    fits_mapped | fits_cfitsio | p2vm | dark | truth) dict=(-x dict/fits.dict) ;;
esac
exec cargo afl fuzz -i "$input" -o "$out" "${dict[@]}" -V "$seconds" -- "target/release/$target"
