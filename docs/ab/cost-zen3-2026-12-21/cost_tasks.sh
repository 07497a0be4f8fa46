#!/bin/bash
# Learning-phase steps/s of Walker2d and HalfCheetah on the Zen 3, grid trials paused.
cd /work/main
pids=$(pgrep -f 'grid/runs/bin/hopper-' | tr '\n' ' ')
trap "kill -CONT $pids" EXIT
kill -STOP $pids
date; git rev-parse --short HEAD
for env in Walker2d-v5 HalfCheetah-v5; do
for a in gac td3 sac; do
  steps=14000; [ $a = gac ] && steps=11500
  rm -rf /tmp/cost-$env-$a
  target/release/examples/hopper --env $env --algo $a --steps $steps --threads 1 --eval-every 100000 --no-tensorboard --out /tmp/cost-$env-$a > /tmp/cost-$env-$a.log 2>&1
  python3 - $env $a <<'PY'
import csv, sys
env, a = sys.argv[1:]
rows = list(csv.DictReader(open(f"/tmp/cost-{env}-{a}/progress.csv")))
first = next((r for r in rows if int(r["step"]) >= 10300 and r is not rows[-1]), [r for r in rows if int(r["step"]) <= 10300][-1])
last = rows[-1]
ds = int(last["step"]) - int(first["step"]); dt = float(last["wall_clock_s"]) - float(first["wall_clock_s"])
kept = [float(r["kept_fraction"]) for r in rows if r.get("kept_fraction") not in (None, "", "nan") and int(r["step"]) >= 10300]
k = f", kept {sum(kept)/len(kept):.2f}" if kept else ""
print(f"{env} {a}: steps {first['step']}-{last['step']}: {ds/dt:.1f} steps/s{k}", flush=True)
PY
done; done
date
