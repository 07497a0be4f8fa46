#!/bin/bash
# callgrind instruction counts: td3, sac, sampling collect inside `measured*` (main thread);
# gac runs its update on its own rayon pool's thread, so whole-program counts at N and at 0,
# differenced.
cd /work/ab/cg
ir() { grep -m1 '^summary:\|^totals:' "$1" | awk '{print $2}'; }
for w in "td3 hopper 2" "sac hopper 2" "sampling hopper 2"; do
  for b in ab-old-efe9361 ab-new-625f9b3 ab-tiles-wip; do
    tag=$(echo "$b $w" | tr ' ' '_')
    RAYON_NUM_THREADS=1 valgrind --tool=callgrind --collect-atstart=no --toggle-collect='*measured*' --callgrind-out-file=out.$tag ./$b $w > log.$tag 2>&1
    echo "$b | $w | $(ir out.$tag)"
  done
done
for w in "gac hopper" "gac walker2d"; do
  for b in ab-old-efe9361 ab-new-625f9b3 ab-tiles-wip; do
    for n in 0 2; do
      tag=$(echo "$b $w $n" | tr ' ' '_')
      RAYON_NUM_THREADS=1 valgrind --tool=callgrind --callgrind-out-file=out.$tag ./$b $w $n > log.$tag 2>&1
    done
    t0=$(echo "$b $w 0" | tr ' ' '_'); t2=$(echo "$b $w 2" | tr ' ' '_')
    echo "$b | $w 2 (whole program 2 minus 0) | $(( $(ir out.$t2) - $(ir out.$t0) )) | $(ir out.$t2) $(ir out.$t0)"
  done
done
