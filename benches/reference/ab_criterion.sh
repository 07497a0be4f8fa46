#!/bin/bash
# Interleaved A/B of criterion bench binaries in one sitting (BENCHMARKS.md, "The interleaved A/B
# method"): every round runs each binary once per bench, the order reversed from round to round so
# that a drifting machine favours no one; prints "round bench binary time unit" per run.
#
#   BINS="/path/gac-A /path/gac-B" [MT=4] bash benches/reference/ab_criterion.sh ROUNDS BENCH...
#   python benches/reference/ab_summary.py LOG A,B      # medians and ratios as a Markdown table
#
# The binaries are `cargo bench --bench gac --no-run` outputs copied away from each checkout;
# GAC_THREADS, GAC_PRECISION and the other bench variables pass through. Pause other timed jobs.
set -euo pipefail
rounds=$1
shift
bins=${BINS:?set BINS to the bench binaries to compare}
for r in $(seq 1 "$rounds"); do
  for bench in "$@"; do
    for bin in $bins; do
      t=$("$bin" --bench "^${bench}\$" --warm-up-time 1 --measurement-time "${MT:-4}" --noplot 2>/dev/null |
        grep -E "time:" | head -1 | sed -E 's/.*\[[^ ]+ [^ ]+ ([^ ]+ [^ ]+) .*/\1/')
      echo "$r $bench $(basename "$bin") $t"
    done
  done
  bins=$(echo "$bins" | awk '{for (i = NF; i > 0; i--) printf "%s ", $i}')
done
