#!/usr/bin/env bash
# Copies GAC seed 0's checkpoint right after each evaluation, tagged with the step and return,
# so that policies of both modes can be examined later.
d=/work/grid/runs/Hopper-v5/gac-fast-s0
last=""
while true; do
  row=$(awk -F, '$7!="" {r=$0} END {print r}' $d/progress.csv)
  step=${row%%,*}
  if [ -n "$step" ] && [ "$step" != "$last" ]; then
    sleep 3
    ret=$(echo "$row" | cut -d, -f7 | cut -d. -f1)
    cp $d/checkpoint.safetensors /work/modes/ckpt-$step-$ret.safetensors
    # keep the disk use bounded: the newest 12 only
    ls -t /work/modes/ckpt-*.safetensors | tail -n +13 | xargs -r rm -f
    last=$step
  fi
  sleep 20
done
