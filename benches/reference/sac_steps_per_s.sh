#!/usr/bin/env bash
# Learning-phase environment steps per second of SAC on Hopper-v5 at one thread: gac's example
# binary against Stable-Baselines3 2.9.2, one after the other in the same sitting, no evaluations.
#
#   bash benches/reference/sac_steps_per_s.sh SB3_PYTHON [STEPS] [WARMUP]
#
# SB3_PYTHON: a Python with stable-baselines3==2.9.2, torch, gymnasium[mujoco]==1.4.0 (see
# sb3_baseline.py). Run it with nothing else on the machine; BENCHMARKS.md quotes its output.
set -euo pipefail
cd "$(dirname "$0")/../.."
sb3_python=${1:?the Python that has stable-baselines3}
steps=${2:-16000}
warmup=${3:-1000}
out=$(mktemp -d)
cargo build --release --example hopper >/dev/null 2>&1
for round in 1 2; do
  rm -rf "$out/gac"
  target/release/examples/hopper --env Hopper-v5 --algo sac --steps "$steps" --warmup "$warmup" --eval-every 0 \
    --threads 1 --no-tensorboard --out "$out/gac" >/dev/null 2>&1
  python3 - "$out/gac/progress.csv" "$warmup" <<'EOF'
import csv, sys
rows = [r for r in csv.DictReader(open(sys.argv[1])) if r["episode"]]
learning = [r for r in rows if int(r["step"]) > int(sys.argv[2])]
a, b = learning[0], learning[-1]
rate = (int(b["step"]) - int(a["step"])) / (float(b["wall_clock_s"]) - float(a["wall_clock_s"]))
print(f"gac SAC: learning phase {rate:.1f} steps/s")
EOF
  "$sb3_python" benches/reference/sb3_baseline.py --algo sac --env Hopper-v5 --steps "$steps" \
    --learning-starts "$warmup" --eval-every 100000000 --out "$out/sb3.csv" | grep "learning phase" | sed 's/^/SB3 SAC: /'
done
rm -rf "$out"
