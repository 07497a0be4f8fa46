#!/usr/bin/env python3
"""The results grid: (algorithm, environment, seed, preset) trials, on Ray Tune or one after another.

Each trial is one run of the hopper example's training program (`gac.run` from the wheel, or the
example's binary with `--via binary`), writing its CSV, curve and checkpoints under
    <root>/<env>/<algo>-<preset>-s<seed>/
(`<algo>-<preset>-bf16-s<seed>` for --precision bf16) and a file DONE holding the step count once it has finished. Running the same grid again resumes
it trial by trial: finished trials are skipped, interrupted ones continue bit-identically from
their last checkpoint (written at every evaluation), new ones start. A trial whose agent diverged
(its action, or at an evaluation one of its tensors, came out non-finite: the runner writes
DIVERGED and exits with status 3) has ended there: it is not run again, and the grid goes on to
the next. So a grid longer than one
session is run by starting this script again in the next.

    # the Hopper grid of results/RESULTS.md, one trial at a time, 1 thread each, no Ray
    python results/grid.py --backend sequential
    # the same on a local Ray cluster started here (2 trials at once on 2 cores)
    python results/grid.py --backend ray --concurrent 2
    # on an existing multi-machine cluster: --address auto, with --root on storage every node sees
    python results/grid.py --backend ray --address auto --root /shared/gac-results
    # where each trial of a selection stands: step, last and best evaluation, pace, time left
    python results/grid.py --status --root /work/grid/runs --algos gac,td3,sac --steps 1000000

With `--via binary` each trial pins the binary it starts on: a copy under <root>/bin/ named by
the checkout's commit, recorded in the trial's BUILD file (commit and path), and every resume of
the trial runs that copy, so later code changes never mix into a running trial. Before a trial
pins the default binary (a new trial, or one whose BUILD file or pinned copy is gone), `cargo
build --release --example hopper` brings it up to the checkout (a no-op when it is), so that the
name's commit is the one it was built from.

Several workers may share a grid (for example `--backend sequential` in two shells, one per
core): a trial's folder is locked while it runs, and a worker skips trials locked by another.

Threads: each trial uses --threads threads for its products and sampler (default 1), and Ray is
told so (`resources={"cpu": threads}`), so trials never share a core unless asked to.
"""

from __future__ import annotations

import argparse
import csv
import functools
import hashlib
import fcntl
import itertools
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DEFAULT_BINARY = REPO / "target/release/examples/hopper"


def trial_dir(root: Path, t: dict) -> Path:
    # f32 trials carry no precision in their name (the runs made before the knob existed).
    precision = "" if t.get("precision", "f32") == "f32" else f"-{t['precision']}"
    return root / t["env"] / f"{t['algo']}-{t['preset']}{precision}-s{t['seed']}"


@functools.cache
def knows_precision(binary: str) -> bool:
    """Whether the hopper binary has the --precision flag (its --help names it)."""
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, timeout=60).stdout
    return "--precision" in help_text


# The runner's record and exit status of a diverged agent (gac_py::runner::{DIVERGED, DIVERGED_STATUS}).
DIVERGED = "DIVERGED"
DIVERGED_STATUS = 3


def finished(out: Path, steps: int) -> bool:
    done = out / "DONE"
    try:
        return int(done.read_text().strip()) >= steps
    except (OSError, ValueError):
        return False


def diverged_at(out: Path) -> int | None:
    """The training step at which the trial's agent diverged (its DIVERGED record), if it did."""
    try:
        text = (out / DIVERGED).read_text()
    except OSError:
        return None
    found = re.search(r"^\s*step\s*=\s*(\d+)\s*$", text, re.MULTILINE)
    return int(found.group(1)) if found else 0


def ended(out: Path, steps: int) -> bool:
    """Finished, or diverged: either way there is nothing left to run."""
    return finished(out, steps) or diverged_at(out) is not None


def is_running(out: Path) -> bool:
    """Whether a worker holds the trial's lock now (tried, and let go at once if free)."""
    try:
        lock = open(out / "LOCK", "r")
    except OSError:
        return False
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(lock, fcntl.LOCK_UN)
        return False


def warmup_steps(config: Path) -> int:
    """The trial's `train.warmup_steps` (0 where the config is missing or unreadable)."""
    try:
        text = config.read_text()
    except OSError:
        return 0
    try:
        import tomllib
    except ImportError:  # Python < 3.11: the runner writes the key on a line of its own
        found = re.search(r"^\s*warmup_steps\s*=\s*([\d_]+)\s*$", text, re.MULTILINE)
        return int(found.group(1).replace("_", "")) if found else 0
    try:
        return int(tomllib.loads(text)["train"]["warmup_steps"])
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError):
        return 0


def trial_status(out: Path, steps: int, window: int = 10_000) -> dict:
    """Where one trial stands, from its folder alone: its state, the last step logged, the last and
    best evaluations, the pace over the last `window` steps logged, and the hours left at it.
    The CSV's wall clock goes on across resumes (a checkpoint carries it), so the window's pace
    leaves out the time a trial was stopped; the warm-up is left out of it too."""
    status = {"state": "not started", "step": 0, "last_eval": None, "best_eval": None, "steps_per_s": None, "hours_left": None}
    progress = out / "progress.csv"
    if is_running(out):
        status["state"] = "running"
    elif finished(out, steps):
        status["state"] = "finished"
    elif (at := diverged_at(out)) is not None:
        status["state"] = f"diverged at {at:,}"
    elif progress.exists():
        status["state"] = "stopped"
    if not progress.exists():
        return status
    with progress.open(newline="") as f:
        rows = [(int(r["step"]), float(r["wall_clock_s"]), r.get("eval_return") or "") for r in csv.DictReader(f) if r.get("step")]
    if not rows:
        return status
    step, wall, _ = rows[-1]
    status["step"] = step
    evals = [(s, float(e)) for s, _, e in rows if e]
    if evals:
        status["last_eval"] = evals[-1]
        status["best_eval"] = max(evals, key=lambda se: se[1])
    # The warm-up's uniform-random steps run far faster than learning: leave them out of the pace.
    start = max(step - window, warmup_steps(out / "config.toml"))
    since = next(((s, w) for s, w, _ in rows if s >= start), None)
    if since is not None and step > since[0] and wall > since[1]:
        pace = (step - since[0]) / (wall - since[1])
        status["steps_per_s"] = pace
        if status["state"] == "running" or status["state"] == "stopped":
            status["hours_left"] = max(steps - step, 0) / pace / 3600
    return status


def print_status(trials: list[dict], steps: int) -> None:
    def evaluation(se):
        return "-" if se is None else f"{se[1]:.0f} @ {se[0]:,}"

    header = ("trial", "state", "step", "last evaluation", "best evaluation", "steps/s", "hours left")
    lines = []
    for t in trials:
        out = trial_dir(Path(t["root"]), t)
        s = trial_status(out, steps)
        pace = "-" if s["steps_per_s"] is None else f"{s['steps_per_s']:.1f}"
        left = "-" if s["hours_left"] is None else f"{s['hours_left']:.1f}"
        lines.append((f"{t['env']}/{out.name}", s["state"], f"{s['step']:,}", evaluation(s["last_eval"]), evaluation(s["best_eval"]), pace, left))
    widths = [max(len(row[i]) for row in [header, *lines]) for i in range(len(header))]
    for row in [header, *lines]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    print(f"(steps/s: over the last 10,000 steps logged after the warm-up; hours left: to {steps:,} steps at that pace)")


def run_trial(t: dict) -> dict:
    """Runs (or resumes, or skips) one trial; returns what it reached."""
    out = trial_dir(Path(t["root"]), t)
    steps = int(t["steps"])
    if finished(out, steps):
        return {"outcome": "already finished", "step": steps, "out": str(out)}
    if (at := diverged_at(out)) is not None:
        return {"outcome": "diverged earlier", "step": at, "out": str(out)}
    # One process per trial folder: several workers (shells, Ray processes) can share one grid.
    # The lock is the kernel's, so it goes with a worker that dies (and with its trial's process,
    # which holds it too).
    out.mkdir(parents=True, exist_ok=True)
    lock = open(out / "LOCK", "w")
    # A few tries: `--status` holds the lock shared for an instant when it asks.
    for attempt in range(5):
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if attempt == 4:
                lock.close()
                return {"outcome": "running elsewhere", "out": str(out)}
            time.sleep(0.2)
    try:
        return _run_locked(t, out, steps, lock)
    finally:
        lock.close()


def commit_of_tree() -> str:
    """The checkout's commit (short), with `-dirty` when tracked files differ from it."""
    head = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], cwd=REPO, capture_output=True, text=True)
    commit = head.stdout.strip() or "unknown"
    dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", ".", ":!results"], cwd=REPO).returncode != 0
    return commit + ("-dirty" if dirty else "")


def pinned_binary(t: dict, out: Path) -> str:
    """The binary a trial runs on: the one it started with (its folder's BUILD file), so that a
    trial resumed after code changes goes on with the code it began on. A new trial pins a copy
    of --binary under <root>/bin/, named by the commit the checkout is at."""
    build = out / "BUILD"
    if build.exists():
        fields = dict(line.split("=", 1) for line in build.read_text().splitlines() if "=" in line)
        if Path(fields.get("binary", "")).exists():
            return fields["binary"]
        print(f"   {out}: the pinned binary {fields.get('binary')} is gone; using {t['binary']}", flush=True)
    if Path(t["binary"]).resolve() == DEFAULT_BINARY.resolve():
        # The copy is named by the checkout's commit, so the binary must be built from it: cargo
        # rebuilds it if the sources changed since, and does nothing (a second) if not. The
        # target folder is named so that a CARGO_TARGET_DIR elsewhere cannot leave it stale.
        cmd = ["cargo", "build", "--release", "--example", "hopper", "--target-dir", str(REPO / "target")]
        try:
            cargo = subprocess.run(cmd, cwd=REPO)
        except FileNotFoundError:
            raise RuntimeError("cargo is not on PATH: the trial needs a binary built from the checkout") from None
        if cargo.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: the trial needs a binary built from the checkout")
    else:
        print(f"   {out}: pinning {t['binary']} under the checkout's commit; it should be built from it", flush=True)
    commit = commit_of_tree()
    if commit.endswith("-dirty"):
        # A dirty tree's binaries differ under one commit name: tell them apart by content.
        digest = hashlib.sha256(Path(t["binary"]).read_bytes()).hexdigest()[:10]
        commit = f"{commit}-{digest}"
    pinned = Path(t["root"]) / "bin" / f"hopper-{commit}"
    if not pinned.exists():
        # Workers may pin at once: each copies to a file of its own, then renames it into place
        # (atomic; a binary another trial already runs keeps its inode).
        pinned.parent.mkdir(parents=True, exist_ok=True)
        tmp = pinned.with_name(f"{pinned.name}.{os.getpid()}.tmp")
        shutil.copy2(t["binary"], tmp)
        os.replace(tmp, pinned)
    build.write_text(f"commit={commit}\nbinary={pinned}\n")
    return str(pinned)


def _run_locked(t: dict, out: Path, steps: int, lock) -> dict:
    if finished(out, steps):
        return {"outcome": "already finished", "step": steps, "out": str(out)}
    if (at := diverged_at(out)) is not None:
        return {"outcome": "diverged earlier", "step": at, "out": str(out)}
    resume = (out / "checkpoint.safetensors").exists()
    start = time.time()
    if t["via"] == "wheel":
        import gac  # the wheel: pip install ./crates/gac-py

        kwargs = dict(steps=steps, threads=int(t["threads"]), out=str(out), resume=resume)
        if not resume:
            kwargs.update(env=t["env"], algo=t["algo"], preset=t["preset"], seed=int(t["seed"]), precision=t["precision"])
            kwargs.update({k: t[k] for k in ("eval_every", "eval_episodes") if t.get(k) is not None})
        try:
            result = dict(gac.run(**kwargs))
        except RuntimeError:
            if diverged_at(out) is None:
                raise
            result = {"outcome": "diverged", "step": diverged_at(out), "out": str(out)}
    else:
        binary = pinned_binary(t, out)
        cmd = [binary, "--out", str(out), "--steps", str(steps), "--threads", str(t["threads"])]
        if resume:
            cmd.append("--resume")
        else:
            cmd += ["--env", t["env"], "--algo", t["algo"], "--preset", t["preset"], "--seed", str(t["seed"])]
            # Always named, since the binary's default may differ from f32; binaries built before
            # the flag existed ran everything in f32 and are only given f32 trials.
            if knows_precision(binary):
                cmd += ["--precision", t["precision"]]
            elif t["precision"] != "f32":
                raise RuntimeError(f"{binary} has no --precision flag (it predates bf16)")
            cmd += [f"--{k.replace('_', '-')}={t[k]}" for k in ("eval_every", "eval_episodes") if t.get(k) is not None]
        # The trial's process holds the lock too (the same open file), so that a worker killed
        # while its trial runs on leaves the folder locked until the trial ends.
        rc = subprocess.call(cmd, cwd=REPO, pass_fds=(lock.fileno(),))
        if rc == DIVERGED_STATUS and diverged_at(out) is not None:
            result = {"outcome": "diverged", "step": diverged_at(out), "out": str(out)}
        elif rc not in (0, 130):
            raise RuntimeError(f"{' '.join(cmd)} exited with status {rc}")
        else:
            result = {"outcome": "finished" if rc == 0 else "interrupted", "out": str(out)}
    if result.get("outcome") == "finished":
        (out / "DONE").write_text(f"{steps}\n")
    result["seconds"] = round(time.time() - start, 1)
    return result


def ray_trainable(config: dict) -> dict:
    # Tune passes the grid point under "trial"; the return value becomes the trial's last result.
    return run_trial(config["trial"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", choices=["sequential", "ray"], default="sequential")
    ap.add_argument("--via", choices=["wheel", "binary"], default="wheel", help="gac.run (the wheel) or the example's binary")
    ap.add_argument("--binary", default=str(DEFAULT_BINARY),
                    help="for --via binary; the default is rebuilt (cargo, a no-op when current) before a new trial pins it")
    ap.add_argument("--envs", default="Hopper-v5")
    ap.add_argument("--algos", default="td3,gac", help="gac, td3, sac")
    ap.add_argument("--presets", default="fast", help="paper, reference, fast (per task from the env), paper-<task>, ...")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--threads", type=int, default=1, help="threads per trial")
    ap.add_argument("--precision", choices=["f32", "bf16"], default="f32", help="the products' operands")
    ap.add_argument("--eval-every", type=int, default=None)
    ap.add_argument("--eval-episodes", type=int, default=None)
    ap.add_argument("--root", type=Path, default=HERE / "runs", help="where trials write (shared storage on a cluster)")
    ap.add_argument("--concurrent", type=int, default=1, help="ray: trials at once")
    ap.add_argument("--address", default=None, help="ray: an existing cluster (default: start a local one)")
    ap.add_argument("--status", action="store_true", help="print where each selected trial stands and exit; runs nothing")
    args = ap.parse_args()

    if args.via == "binary" and not args.status and not Path(args.binary).exists():
        print(f"error: {args.binary} does not exist: cargo build --release --example hopper", file=sys.stderr)
        return 2
    if args.via == "wheel" and not args.status:
        try:
            import gac  # noqa: F401
        except ImportError as e:
            print(f"error: the gac wheel is not importable ({e}): pip install ./crates/gac-py", file=sys.stderr)
            return 2
    split = lambda s: [x for x in s.split(",") if x]  # noqa: E731
    # Seed-major order: an interrupted grid has comparable seeds of every algorithm.
    trials = [
        dict(env=env, algo=algo, preset=preset, seed=int(seed), steps=args.steps, threads=args.threads,
             eval_every=args.eval_every, eval_episodes=args.eval_episodes, root=str(args.root.resolve()),
             via=args.via, binary=str(Path(args.binary).resolve()), precision=args.precision)
        for env, preset, seed, algo in itertools.product(
            split(args.envs), split(args.presets), split(args.seeds), split(args.algos)
        )
    ]
    if args.status:
        try:
            print_status(trials, args.steps)
            sys.stdout.flush()
        except BrokenPipeError:  # `| head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    todo = [t for t in trials if not ended(trial_dir(Path(t["root"]), t), args.steps)]
    print(f"grid: {len(trials)} trials, {len(trials) - len(todo)} ended (finished or diverged), {len(todo)} to run "
          f"({args.backend})")

    if not todo:
        return 0
    if args.backend == "sequential":
        for t in todo:
            print(f"== {t['env']} {t['algo']} {t['preset']} seed {t['seed']}", flush=True)
            result = run_trial(t)
            print(f"   {result}", flush=True)
            if result.get("outcome") == "interrupted":
                return 130
        return 0

    try:
        import ray
        from ray import tune
    except ImportError:
        print('error: the ray backend needs Ray Tune: pip install "ray[tune]==2.60.0"', file=sys.stderr)
        return 2
    # Trials write under --root by absolute path; keep Tune from moving them into its own folders.
    os.environ.setdefault("RAY_CHDIR_TO_TRIAL_DIR", "0")
    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False)
    storage = args.root.resolve().parent / "ray"
    tuner = tune.Tuner(
        tune.with_resources(ray_trainable, {"cpu": args.threads}),
        param_space={"trial": tune.grid_search(todo)},
        tune_config=tune.TuneConfig(max_concurrent_trials=args.concurrent),
        run_config=tune.RunConfig(name="grid", storage_path=str(storage), verbose=1),
    )
    grid = tuner.fit()
    failed = [r for r in grid if r.error]
    for r in grid:
        print(r.metrics.get("out"), r.metrics.get("outcome"), r.error or "")
    ray.shutdown()
    shutil.rmtree(storage / "grid", ignore_errors=True)  # Tune's own records: the trials' folders hold everything
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
