#!/usr/bin/env bash
# Minimise a target's queue (out/TARGET/default/queue) with afl-cmin into out/cmin/TARGET, then
# add its smallest entries, up to BUDGET_KB (default 512) in all, to corpus/TARGET/ as
# cmin-NNN files (fuzz/README.md): the regression test replays them in CI, and the whole
# minimised queue (tens of MB for the FITS targets) stays out of git.
#   cmin.sh TARGET [BUDGET_KB]
set -euo pipefail
cd "$(dirname "$0")"
here=$PWD
target=$1
budget=$((${2:-512} * 1024))
# afl-cmin calls afl-showmap by name: the one of cargo-afl's bundled AFL++ must come first,
# not Debian's older /usr/bin/afl-showmap (it has no -I, and afl-cmin then fails with
# "FileNotFoundError: ... .showmap.PID").
aflbin=$(dirname "$(ls ~/.local/share/afl.rs/rustc-*/afl.rs-*/afl/bin/afl-fuzz | head -n 1)")
export PATH="$aflbin:$PATH" AFL_SKIP_CPUFREQ=1 AFL_NO_AFFINITY=1 \
    AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1
rm -rf "$here/out/cmin/$target"
mkdir -p "$here/out/cmin"
cargo afl cmin -i "$here/out/$target/default/queue" -o "$here/out/cmin/$target" \
    -- "$here/target/release/$target" > "$here/out/cmin-$target.log" 2>&1
ext=$(ls "corpus/$target" | head -n 1 | sed 's/.*\.//')
rm -f "corpus/$target"/cmin-*
total=0
n=0
while read -r size file; do
  [ $((total + size)) -gt "$budget" ] && break
  n=$((n + 1))
  cp "$file" "corpus/$target/$(printf 'cmin-%03d' "$n").$ext"
  total=$((total + size))
done < <(find "$here/out/cmin/$target" -maxdepth 1 -type f -printf '%s %p\n' | sort -n)
echo "$target: $(ls "$here/out/cmin/$target" | wc -l) minimised entries ($(du -sh "$here/out/cmin/$target" | cut -f1)); $n smallest ($((total / 1024)) kB) into corpus/$target/"
