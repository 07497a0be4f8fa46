#!/usr/bin/env bash
# Starts the 1M-step grid's two workers in the background, as RESULTS.md's "How" runs them: one
# a core, at nice 19, each trial resuming on its pinned binary. The first worker takes GAC's,
# TD3's and SAC's trials in grid order; the second the baselines first, then GAC's once those are
# done. Logs go to <log dir>/worker-{A,B}.log (appended). A new trial pins a binary built from
# the checkout (grid.py runs cargo build first).
#
#     bash results/start_grid_workers.sh <root> <log dir>    # e.g. /work/grid/runs /work/logs
#
# Stop them with SIGINT to the trials (each saves at its episode's end, and its worker ends
# there rather than going on to its next list):
#     pkill -INT -f '<root>/bin/hopper-'
set -euo pipefail
# Paths as the caller meant them, before the cd to the checkout.
root=$(realpath -m "${1:?usage: start_grid_workers.sh <root> <log dir>}")
logs=$(realpath -m "${2:?usage: start_grid_workers.sh <root> <log dir>}")
cd "$(dirname "$0")/.."
# Workers already on this root: grid.py processes whose --root argument is it, exactly.
running=$(pgrep -f "results/grid.py" | while read -r pid; do
  tr '\0' '\n' <"/proc/$pid/cmdline" 2>/dev/null | grep -qxF -- "$root" && echo "$pid"
done || true)
if [ -n "$running" ]; then
  echo "grid workers for $root are already running (pids: $(echo $running)); stop them first" >&2
  exit 1
fi
mkdir -p "$logs"
# One worker: its algorithm lists in turn (each `grid.py` returns once its trials are done).
worker() {
  local log=$1
  shift
  local cmd="true" algos quoted
  printf -v quoted %q "$root"
  # `&&`: a list runs only once the one before it returned 0 (all its trials done); an
  # interrupted trial (grid.py's 130, as from the pkill below) or a failure ends the worker.
  for algos in "$@"; do
    cmd+=" && nice -n 19 python3 results/grid.py --via binary --binary target/release/examples/hopper --root $quoted"
    cmd+=" --envs Hopper-v5,Walker2d-v5,HalfCheetah-v5 --seeds 0,1,2 --steps 1000000 --algos $algos"
  done
  nohup bash -c "$cmd" >>"$log" 2>&1 &
}
worker "$logs/worker-A.log" gac,td3,sac
sleep 20  # the first worker locks its trial before the second looks
worker "$logs/worker-B.log" td3,sac gac,td3,sac
echo "started: worker A (gac,td3,sac) and worker B (td3,sac, then gac,td3,sac) on $root; logs in $logs"
