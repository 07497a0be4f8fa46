#!/usr/bin/env python3
"""The 1M-step grid's report (issue 19): per task and across tasks, from the trials' CSV logs.

    python results/grid_report.py [--logs results/grid1m] [--final-step 1000000]

Reads the logs that `results/export_logs.py` copies out of the grid's run folders
(`<logs>/<env>/<algo>-<preset>-s<seed>/progress.csv` and `config.toml`) and writes
  <logs>/<env>_curves.png   evaluation return against steps, every trial that started
  <logs>/aggregate.png      across tasks: interval estimates and performance profiles
  <logs>/summary.csv        one row per trial
  results/RESULTS.md        the part between the GENERATED GRID markers (the prose is kept)

A trial counts as finished once it has an evaluation at `--final-step` (its DONE file may be left
from an earlier, shorter stage of the grid); finished trials make the numbers, and every trial
that started is listed and drawn. Per task, as the paper's table: the final return (the
evaluation at the final step; mean +- sd over seeds) and the max-average return (the maximum over
evaluation steps of the seed-averaged curve, +- the seeds' sd at that step), the IQM of the final
returns with a 95% stratified-bootstrap interval, and the paper's number beside them; then, per
trial, its evaluations in the second half of the budget (mean, median, 10th percentile, and how
many fell below half its late median), which say how often a learned policy is lost again, and
the mean of its last 10 evaluations.

A trial whose checkpoints were lost (a new machine) restarts from step 0 with its seed; its earlier
run's logs stay beside it as `<trial>/lost-<n>/` (with a LOST file saying what happened) and it
counts as a trial that started, restarted or not. Lost runs are drawn dotted, get their own rows
in the late table and summary.csv, and each is compared with its restart at every evaluation
step both reached: the two agree to the last bit only on the same binary and instruction set
(the line names both runs' commits; the LOST note says where the lost one ran).

Across tasks (rliable, Agarwal et al. 2021): final returns normalised per task from a random
policy (0: the mean return of the episodes the trials' warm-ups played with uniform random
actions) to the paper's GAC AIQN (1: its max-average return on gym v2, a fixed reference), on the
tasks where every algorithm has finished trials, each algorithm with as many runs on every task
(its lowest finished seeds; the others are named as waiting); IQM, mean, median and optimality
gap (below 1) with 95% stratified-bootstrap intervals, performance profiles, and the probability
that one algorithm's trial beats another's. Trials that started but have no evaluation yet are
listed. A trial whose agent diverged (the runner's DIVERGED record: its action, or at an
evaluation one of its tensors, came out non-finite, and the trial ended there; or a non-finite
evaluation) has ended too: it is named, and
its final return counts as the task's random score (normalised 0) in the final-return statistics
and the aggregate, so that a failure weighs as one rather than vanishing; the curve statistics
(max-average, best evaluation) are the finished trials'. Last, what is left of the planned
grid (issue 19's tasks, the three algorithms, seeds 0-2) and the core-hours it needs.

Needs results/requirements.txt (rliable with the arch and pandas it works with).
"""

from __future__ import annotations

import argparse
import csv
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import grid
import report
from report import TRIAL_DIR, Trial, fmt, read_trial, read_warmup

HERE = Path(__file__).resolve().parent
BEGIN = "<!-- BEGIN GENERATED GRID (results/grid_report.py) -->"
END = "<!-- END GENERATED GRID -->"
# The headline table at the top of RESULTS.md (optional: written where its markers are).
HEAD_BEGIN = "<!-- BEGIN GENERATED HEADLINE (results/grid_report.py) -->"
HEAD_END = "<!-- END GENERATED HEADLINE -->"
ORDER = ["GAC", "TD3", "SAC"]
COLOURS = {"GAC": "tab:red", "TD3": "tab:blue", "SAC": "tab:green"}
# Resamples of every bootstrap; `--reps` changes it (rliable's probability of improvement takes
# about 1 s per 200 resamples and pair of algorithms on a 2-core machine).
BOOTSTRAP_REPS = 10_000
# The paper's table ("the maximal attained value across training", 1M steps, 5 seeds, gym v2), as
# (mean, sd): GAC AIQN and TD3 as the paper ran it. The paper has no SAC.
PAPER_GAC = {"Hopper": (3234, 122), "Walker2d": (4357, 160), "HalfCheetah": (9300, 515), "Ant": (5064, 208),
             "Humanoid": (4056, 878), "Swimmer": (238, 3)}
PAPER_TD3 = {"Hopper": (2521, 1429), "Walker2d": (3824, 995), "HalfCheetah": (9681, 908), "Ant": (5508, 191),
             "Humanoid": (184, 67), "Swimmer": (60, 20)}
# The late table's last column: the mean of a trial's last evaluations (the final return is one).
LAST_EVALUATIONS = 10
# The smoothed figure: each trial's evaluations averaged over its last this many.
SMOOTH_EVALUATIONS = 10
# Steps per second of one trial on one quiet thread (f32), per machine the grid has run on, from
# RESULTS.md's "What the 1M-step grid costs" (measured on Hopper for all three, and on Zen 4 GAC on
# Walker2d and Humanoid; the rest estimated there): what "What is left" prices the remaining steps at.
QUIET_STEPS_PER_S = {
    "Zen 4 (AVX-512)": {
        "Hopper": {"GAC": 35.8, "TD3": 101, "SAC": 96},
        "Walker2d": {"GAC": 16.7, "TD3": 94, "SAC": 93},
        "HalfCheetah": {"GAC": 19, "TD3": 99, "SAC": 91},
        "Ant": {"GAC": 14, "TD3": 84, "SAC": 71},
        "Humanoid": {"GAC": 4.1, "TD3": 54, "SAC": 45},
        "Swimmer": {"GAC": 49, "TD3": 95, "SAC": 107},
    },
    "Zen 3 (AVX2)": {
        # Measured on Hopper, Walker2d and HalfCheetah (GAC on Hopper at its later rate, 52.5k-58k
        # steps; its first steps ran 19.4, as Walker2d's and HalfCheetah's early rates here); the
        # other tasks estimated from the update bench.
        "Hopper": {"GAC": 30.4, "TD3": 61, "SAC": 68},
        "Walker2d": {"GAC": 12.5, "TD3": 68.5, "SAC": 69.3},
        "HalfCheetah": {"GAC": 14.1, "TD3": 63.2, "SAC": 80.4},
        "Ant": {"GAC": 6.8, "TD3": 47, "SAC": 62},
        "Humanoid": {"GAC": 4.0, "TD3": 28, "SAC": 31},
        "Swimmer": {"GAC": 30, "TD3": 60, "SAC": 67},
    },
}
# The cells of QUIET_STEPS_PER_S that were measured (the hopper example's learning phase, trials
# paused); the others are estimates from the update bench, and "What is left" marks them.
MEASURED = {
    "Zen 4 (AVX-512)": {("Hopper", "GAC"), ("Hopper", "TD3"), ("Hopper", "SAC"), ("Walker2d", "GAC"),
                        ("Humanoid", "GAC")},
    "Zen 3 (AVX2)": {(task, algo) for task in ("Hopper", "Walker2d", "HalfCheetah") for algo in ("GAC", "TD3", "SAC")},
}
# Issue 19's grid: the first stage's tasks, then the second's; every algorithm on seeds 0-2.
STAGES = [["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"], ["Ant-v5", "Humanoid-v5", "Swimmer-v5"]]
PLAN_SEEDS = [0, 1, 2]
TASK_ORDER = ["Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid", "Swimmer"]


def rliable():
    # rliable 1.2 passes arch's deprecated `random_state`; the warning is about arch's future.
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError as e:
        sys.exit(f"grid_report.py needs rliable: pip install -r {HERE / 'requirements.txt'} ({e})")
    return rly, metrics


def algorithm_name(algo: str, preset: str, precision: str | None = None) -> str:
    """The row name: the algorithm, with GAC's preset family when it is not the per-task `fast`,
    and the precision when it is not f32 (a bf16 trial is another row, never a seed of f32's)."""
    name = algo.upper() if algo != "gac" else ("GAC" if preset == "fast" else f"GAC {preset}")
    return name if precision in (None, "f32") else f"{name} {precision}"


def algorithm(t: Trial) -> str:
    return algorithm_name(t.algo, t.preset, t.precision)


def family(env: str) -> str:
    return env.split("-v")[0]


def final_return(t: Trial, final_step: int) -> float | None:
    hit = np.nonzero(t.eval_steps == final_step)[0]
    return float(t.eval_returns[hit[0]]) if len(hit) else None


def trailing_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Each value replaced by the mean of it and the `window - 1` before it (fewer at the start),
    along the last axis."""
    values = np.asarray(values, dtype=float)
    if window <= 1:
        return values
    sums = np.cumsum(values, axis=-1)
    # The sum of the window: all so far, less what had been summed `window` values before.
    sums[..., window:] -= sums[..., :-window].copy()
    return sums / np.minimum(np.arange(1, values.shape[-1] + 1), window)


def first_non_finite(t: Trial, final_step: int) -> int | None:
    """The first evaluation step within the budget whose return is not finite (a diverged trial)."""
    bad = np.nonzero(~np.isfinite(t.eval_returns) & (t.eval_steps <= final_step))[0]
    return int(t.eval_steps[bad[0]]) if len(bad) else None


# The step of a trial folder's DIVERGED record (0 where it names none; None without one): the
# grid's own reading of it.
diverged_record = grid.diverged_at


def diverged_at(t: Trial, final_step: int) -> int | None:
    """The training step at which the trial's agent diverged within the budget: its DIVERGED
    record, unless the log has evaluations after it (a stale record), or a non-finite evaluation."""
    step = diverged_record(t.path)
    if step is not None and step <= final_step and not (t.eval_steps > step).any():
        return step
    return first_non_finite(t, final_step)


def best_return(t: Trial, final_step: int) -> float | None:
    """The trial's largest finite evaluation within the budget."""
    within = t.eval_returns[(t.eval_steps <= final_step) & np.isfinite(t.eval_returns)]
    return float(within.max()) if len(within) else None


@dataclass
class Unevaluated:
    """A trial that has started (its progress.csv has rows) but not reached its first evaluation."""

    name: str
    algorithm: str
    seed: int
    last_step: int
    # The step its agent diverged at (its DIVERGED record), before any evaluation; None if not.
    diverged_at: int | None = None


def unevaluated(env: str, folders: list[Path]) -> list[Unevaluated]:
    out = []
    for d in folders:
        m = TRIAL_DIR.match(d.name)
        csv_path = d / "progress.csv"
        if not m or not csv_path.exists() or read_trial(env, d) is not None:
            continue
        with csv_path.open() as f:
            steps = [int(row["step"]) for row in csv.DictReader(f)]
        if steps:
            precision = report.read_precision(d / "config.toml") if (d / "config.toml").exists() else m["precision"]
            out.append(Unevaluated(d.name, algorithm_name(m["algo"], m["preset"], precision), int(m["seed"]), steps[-1],
                                   diverged_record(d)))
    return out


def warmup_returns(folder: Path) -> list[float]:
    """The returns of the episodes a trial's warm-up played out whole (uniform random actions, the
    episode over by the warm-up's last step): what a random policy scores on the task."""
    csv_path = folder / "progress.csv"
    if not csv_path.exists():
        return []
    warmup = read_warmup(folder / "config.toml")
    with csv_path.open() as f:
        return [float(row["episode_return"]) for row in csv.DictReader(f)
                if row.get("episode_return") and int(row["step"]) <= warmup]


def interval(rly, scores: dict[str, np.ndarray], func, reps: int, seed: int = 0):
    """rliable's stratified-bootstrap point estimates and 95% intervals (score arrays are
    runs x tasks), with a fixed generator so the report is reproducible."""
    return rly.get_interval_estimates(
        scores, func, reps=reps, random_state=np.random.RandomState(seed)
    )


def projected_hours(t: report.Trial, final_step: int) -> float:
    """A trial's wall-clock hours for `final_step` steps: its own once it got there, else the hours
    so far plus the steps left at its learning-phase pace (the warm-up's pace would flatter it)."""
    if t.last_step >= final_step:
        return t.wall_clock_s / 3600
    rate = t.learning_steps_per_s
    if not rate > 0:
        return float("nan")
    return (t.wall_clock_s + (final_step - t.last_step) / rate) / 3600


def late_stability(t: Trial, final_step: int) -> list[str]:
    """One trial's evaluations in the second half of the budget (after `final_step` / 2): how many,
    their mean, median and 10th percentile, and how many fell below half the trial's own late
    median. The final and max-average returns read one step each; this reads how often a policy
    that has learned the task loses it again. Last, the mean of its last `LAST_EVALUATIONS`
    evaluations within the budget: a final return that one unlucky evaluation does not decide."""
    in_budget = t.eval_returns[t.eval_steps <= final_step]
    last = in_budget[-LAST_EVALUATIONS:]
    last_mean = "-" if not len(last) else fmt(float(last.mean())) + ("" if len(last) == LAST_EVALUATIONS else f" (of {len(last)})")
    window = (t.eval_steps > final_step // 2) & (t.eval_steps <= final_step)
    late = t.eval_returns[window]
    if not len(late):
        return ["0", "-", "-", "-", "-", last_mean]
    median = float(np.median(late))
    drops = int(np.sum(late < 0.5 * median))
    return [f"{len(late)} (to {t.eval_steps[window][-1]:,})", fmt(float(late.mean())), fmt(median),
            fmt(float(np.percentile(late, 10))), f"{drops} ({drops / len(late):.0%})", last_mean]


@dataclass
class LostRun:
    """An earlier run of a trial whose checkpoints were lost: `<trial>/lost-<number>/`."""

    trial_name: str
    number: int
    trial: Trial
    note: str
    commit: str


def build_commit(folder: Path) -> str:
    """The commit a run's binary was built from (its BUILD file), or "?"."""
    try:
        fields = dict(line.split("=", 1) for line in (folder / "BUILD").read_text().splitlines() if "=" in line)
    except OSError:
        return "?"
    return fields.get("commit", "?")


def lost_runs(env: str, folder: Path) -> list[LostRun]:
    """The lost earlier runs of the trial in `folder`, by their folders' numbers."""
    runs = []
    for d in folder.glob("lost-*"):
        number = d.name.removeprefix("lost-")
        if not number.isdigit() or (t := read_trial(env, d, name=folder.name)) is None:
            continue
        note = (d / "LOST").read_text().strip() if (d / "LOST").exists() else ""
        runs.append(LostRun(folder.name, int(number), t, note, build_commit(d)))
    return sorted(runs, key=lambda r: r.number)


def compare_restart(restart: Trial | None, lost: LostRun) -> str:
    """Whether a restarted trial's evaluations equal its lost run's wherever both evaluated."""
    if restart is None:
        return "not restarted yet"
    builds = f"lost run on {lost.commit}, restart on {build_commit(restart.path)}"
    before = dict(zip(lost.trial.eval_steps.tolist(), lost.trial.eval_returns.tolist()))
    shared = [(s, r) for s, r in zip(restart.eval_steps.tolist(), restart.eval_returns.tolist()) if s in before]
    if not shared:
        return f"no evaluation step in common yet ({builds})"
    for i, (step, ret) in enumerate(shared):
        if ret != before[step]:
            return (f"**differ** first at step {step:,} ({before[step]!r} lost, {ret!r} restarted), "
                    f"after {i} equal evaluations ({builds})")
    return f"equal to the last bit at all {len(shared)} evaluation steps both reached, to {shared[-1][0]:,} ({builds})"


def task_section(env: str, trials: list[Trial], out: Path, final_step: int, rly, metrics,
                 reps: int, lost: dict[str, list[LostRun]] | None = None,
                 waiting_eval: list[Unevaluated] | None = None,
                 random_score: float | None = None) -> tuple[list[str], dict, list[str]]:
    """The task's table and curves; returns the lines, {algorithm: {seed: final return}} (a
    diverged trial's is `random_score`, 0 where the task has none) and the headline's rows. `lost` holds the lost earlier
    runs of trials, by trial folder name; `waiting_eval` the trials that started but have no
    evaluation yet."""
    diverged_score = 0.0 if random_score is None else random_score
    lost = lost or {}
    waiting_eval = waiting_eval or []
    current = {t.path.name: t for t in trials}
    restarted = set(current) | {u.name for u in waiting_eval}
    # Trials whose only runs were lost still started: they are listed, and they lack a final return.
    # One restarted but not yet evaluated is listed once, as waiting for its first evaluation.
    lost_only = {name: runs[-1] for name, runs in lost.items() if name not in restarted}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    groups: dict[str, list[Trial]] = {}
    for t in sorted(trials, key=lambda t: (ORDER.index(t.algo.upper()) if t.algo.upper() in ORDER else 9, t.preset,
                                            t.seed)):
        groups.setdefault(algorithm(t), []).append(t)
    for run in lost_only.values():
        groups.setdefault(algorithm(run.trial), [])
    for u in waiting_eval:
        groups.setdefault(u.algorithm, [])
    task = family(env)
    lines = [
        f"### {env}",
        "",
        f"| algorithm | seeds started | finished ({final_step:,} steps) | final return: mean +- sd | final IQM [95% CI] "
        "| max-average return +- sd (step) | best evaluation per trial: mean +- sd "
        "| the paper (gym v2, 5 seeds: max-average) | learning steps/s (median of its trials, as they ran) "
        "| hours per 1M steps (so far, the rest at the learning pace) "
        "| not finished (last evaluation step: return) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    finals: dict[str, dict[int, float]] = {}
    headline: list[str] = []
    # (name, colour, its trials, its finished trials) of every algorithm with a trial to draw.
    drawn: list[tuple[str, str, list[Trial], list[Trial]]] = []
    interpolated: list[str] = []
    small: list[str] = []
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=110)
    colours = {}
    for i, (name, group) in enumerate(groups.items()):
        colour = colours[name] = COLOURS.get(name, f"C{i + 3}")
        diverged = {t.seed: step for t in group if (step := diverged_at(t, final_step)) is not None} | {
            u.seed: u.diverged_at for u in waiting_eval
            if u.algorithm == name and u.diverged_at is not None and u.diverged_at <= final_step}
        done = [t for t in group if final_return(t, final_step) is not None and t.seed not in diverged]
        running = [t for t in group if t not in done and t.seed not in diverged]
        waiting = sorted((r for r in lost_only.values() if algorithm(r.trial) == name), key=lambda r: r.trial.seed)
        no_eval = sorted((u for u in waiting_eval if u.algorithm == name and u.seed not in diverged), key=lambda u: u.seed)
        seeds = sorted({t.seed for t in group} | {r.trial.seed for r in waiting} | {u.seed for u in no_eval} | set(diverged))
        finals[name] = {t.seed: final_return(t, final_step) for t in done} | {seed: diverged_score for seed in diverged}
        paper = "-"
        if name == "GAC" and task in PAPER_GAC:
            paper = f"GAC AIQN {PAPER_GAC[task][0]} +- {PAPER_GAC[task][1]}"
        elif name == "TD3" and task in PAPER_TD3:
            paper = f"TD3 {PAPER_TD3[task][0]} +- {PAPER_TD3[task][1]}"
        final_cells = ["-", "-", "-", "-"]
        sd = lambda x: fmt(float(np.std(x, ddof=1))) if len(x) > 1 else "-"  # noqa: E731
        if done or diverged:
            # The ended trials' final returns: the finished ones', and a random policy's for each
            # diverged one.
            final = np.array([final_return(t, final_step) for t in done] + [diverged_score] * len(diverged))
            point, ci = interval(rly, {name: final[:, None]}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps)
            if len(final) == 1:
                ci_text = "(one seed)"
            elif len(final) <= 4:
                # A percentile bootstrap of 4 or fewer seeds returns their range (all-lowest
                # resamples alone are 1/27 of 3 seeds' draws): say so rather than call it a CI.
                ci_text = f"[{fmt(final.min())}, {fmt(final.max())}] ({len(final)} seeds: their range)"
            else:
                ci_text = f"[{fmt(ci[name][0][0])}, {fmt(ci[name][1][0])}]"
            if len(final) < 4:
                small.append(name)
            final_cells = [
                f"{fmt(final.mean())} +- {sd(final)}" if len(final) > 1 else f"{fmt(final[0])} (one seed)",
                f"{fmt(point[name][0])} {ci_text}",
                "-",
                "-",
            ]
        if done:
            steps, curves, filled = report.common_curve(done)
            interpolated += [f"{name} {f}" for f in filled]
            keep = steps <= final_step
            steps, curves = steps[keep], curves[:, keep]
            mean_curve = curves.mean(axis=0)
            at = int(mean_curve.argmax())
            # Each trial's own best evaluation up to the final step: the paper's other reading.
            best = curves.max(axis=1)
            final_cells[2:] = [
                f"{fmt(mean_curve[at])} +- {sd(curves[:, at])} ({steps[at]:,})" if len(done) > 1
                else f"{fmt(mean_curve[at])} ({steps[at]:,})",
                f"{fmt(best.mean())} +- {sd(best)}" if len(done) > 1 else f"{fmt(best[0])} (one seed)",
            ]
        learn_sps = np.median([t.learning_steps_per_s for t in group]) if group else float("nan")
        hours = np.median([projected_hours(t, final_step) for t in group]) if group else float("nan")
        not_ended = [f"seed {t.seed}: {t.eval_steps[-1]:,}: {fmt(float(t.eval_returns[-1]))}" for t in running] + [
            f"seed {r.trial.seed}: lost at {r.trial.last_step:,} ({fmt(float(r.trial.eval_returns[-1]))}), "
            "not restarted yet" for r in waiting] + [
            f"seed {u.seed}: no evaluation yet (at step {u.last_step:,})" for u in no_eval]
        unfinished = not_ended + [
            f"seed {seed}: diverged at step {step:,} (ended; its final return counted as a random policy's, "
            f"{fmt(diverged_score)})" for seed, step in sorted(diverged.items())]
        each = [f"{fmt(final_return(t, final_step))} (seed {t.seed})" for t in done] + [
            f"{fmt(diverged_score)} (seed {seed}, diverged)" for seed in sorted(diverged)]
        headline.append(
            f"| {env} | {name} | {len(done) + len(diverged)} of {len(seeds)} | {', '.join(each) or '-'} "
            f"| {final_cells[0]} | {paper} | {'; '.join(not_ended) or '-'} |")
        lines.append(
            f"| {name} | {len(seeds)} ({', '.join(map(str, seeds))}) "
            f"| {len(done)} ({', '.join(str(t.seed) for t in done) or '-'})"
            + (f"; diverged: {len(diverged)} ({', '.join(map(str, sorted(diverged)))})" if diverged else "")
            + f" | {' | '.join(final_cells)} | {paper} "
            f"| {fmt(learn_sps, 1)} | {fmt(hours, 1)} | {'; '.join(unfinished) or '-'} |"
        )
        if group:
            drawn.append((name, colour, group, done))

    def draw(ax, window: int) -> None:
        """The curves, each trial's evaluations first averaged over its last `window` (1: as logged)."""
        for name, colour, group, done in drawn:
            # The mean and its band over the finished trials (an unfinished one would cut them
            # short at its step); while none has finished, each trial drawn plainly instead.
            trials_text = f"{len(group)} trial{'s' if len(group) > 1 else ''}"
            if done:
                steps, curves, _ = report.common_curve(done)
                curves = trailing_mean(curves, window)
                if len(done) > 1:
                    lo, hi = report.seed_band(curves)
                    ax.fill_between(steps, lo, hi, color=colour, alpha=0.2, linewidth=0)
                ax.plot(steps, curves.mean(axis=0), color=colour, lw=1.8,
                        label=f"{name} ({trials_text}; mean of the {len(done)} finished)")
            for i, t in enumerate(group):
                plain = not done
                ax.plot(t.eval_steps, trailing_mean(t.eval_returns, window), color=colour, alpha=0.8 if plain else 0.3,
                        lw=1.0 if plain else 0.7,
                        label=f"{name} ({trials_text}, none finished; each)" if plain and i == 0 else None)
        labelled = False
        for runs in lost.values():
            for r in runs:
                ax.plot(r.trial.eval_steps, trailing_mean(r.trial.eval_returns, window),
                        color=colours.get(algorithm(r.trial), "grey"), alpha=0.5, lw=0.8, ls=":",
                        label=None if labelled else "lost runs (their checkpoints gone)")
                labelled = True
        if task in PAPER_GAC:
            ax.axhline(PAPER_GAC[task][0], color=COLOURS["GAC"], ls=":", lw=1)
            ax.text(final_step, PAPER_GAC[task][0], "the paper's GAC (v2) ", color=COLOURS["GAC"], va="bottom",
                    ha="right", fontsize=7)
        ax.set_xlim(0, final_step)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:.0f}k" if x else "0"))
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return (mean of 10 episodes)" if window == 1 else
                      f"evaluation return, mean of the last {window} evaluations")

    draw(ax, 1)
    ax.set_title(f"{env}: mean of each algorithm's finished trials, 95% bootstrap band over seeds (with 4 or fewer,\n"
                 "their range); thin: each trial; an algorithm with none finished: each trial, plain", fontsize=8)
    png = out / f"{env}_curves.png"
    report.save_figure(fig, ax, png)
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=110)
    draw(ax, SMOOTH_EVALUATIONS)
    every = [int(np.median(np.diff(t.eval_steps))) for t in trials if len(t.eval_steps) > 1]
    span = f" ({SMOOTH_EVALUATIONS * every[0]:,} steps)" if every else ""
    ax.set_title(f"{env}: the same, each trial's evaluations first averaged over its last {SMOOTH_EVALUATIONS}{span},\n"
                 "so that the levels show through the swings from one evaluation to the next", fontsize=8)
    smoothed_png = out / f"{env}_curves_smoothed.png"
    report.save_figure(fig, ax, smoothed_png)
    lines += [
        "",
        "Final return: the evaluation at the last step (10 episodes). Max-average: the largest value of the "
        "seed-averaged curve of the finished trials, with the seeds' sd at that step (the paper's \"maximal "
        "attained value across training\" read the same way). Best evaluation per trial: each finished "
        "trial's largest evaluation, averaged over seeds (the other reading, never below the max-average; "
        "both are biased upwards by the maximum over evaluations; the paper's are gym v2's, 5 seeds, with 64 candidates a state (256 on Walker2d and "
        "HalfCheetah) against the `fast` presets' 16 and smaller networks: \"The 1M-step grid\" above). IQM: the mean of the middle half of the seeds' final returns"
        + (f"; with fewer than 4 seeds ({', '.join(small)}) it trims nothing and is their mean" if small else "")
        + ". Learning steps/s and hours are the trials' own, on whatever machine and load they ran; the quiet "
        "rates are under \"What the 1M-step grid costs\"."
        + (f" Interpolated evaluations (a CSV row missing inside a trial's range): {', '.join(interpolated)}."
           if interpolated else ""),
        "",
        f"![{env} learning curves]({out.name}/{png.name})",
        "",
        f"![{env} learning curves, each trial averaged over {SMOOTH_EVALUATIONS} evaluations]"
        f"({out.name}/{smoothed_png.name})",
        "",
    ]
    unevaluated_at = {u.name: u.last_step for u in waiting_eval}

    def restart_text(name: str, r: LostRun) -> str:
        if name in unevaluated_at:
            return f"restarted, no evaluation yet (at step {unevaluated_at[name]:,})"
        return compare_restart(current.get(name), r)

    if lost:
        lines += ["Lost runs (their checkpoints went with a machine; dotted in the figure; each trial counts once, "
                  "as a trial that started, and restarts from step 0):", ""]
        for name, runs in sorted(lost.items()):
            for r in runs:
                t = r.trial
                lines.append(f"- {algorithm(t)} seed {t.seed}, lost run {r.number} (logged to {t.last_step:,} steps; "
                             f"last evaluation {fmt(float(t.eval_returns[-1]))}, best {fmt(float(t.eval_returns.max()))})"
                             f"{': ' + r.note if r.note else ''}. Against the restart: "
                             f"{restart_text(name, r)}.")
        lines.append("")
    half = final_step // 2
    lines += [
        f"Late training, per trial: the evaluations after {half:,} steps (finished or not).",
        "",
        f"| trial | evaluations after {half:,} | mean | median | 10th percentile | below half the median "
        f"| mean of the last {LAST_EVALUATIONS} evaluations |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, group in groups.items():
        for t in group:
            lines.append(f"| {name} seed {t.seed} | {' | '.join(late_stability(t, final_step))} |")
    for name, runs in sorted(lost.items()):
        for r in runs:
            lines.append(f"| {algorithm(r.trial)} seed {r.trial.seed}, lost run {r.number} "
                         f"| {' | '.join(late_stability(r.trial, final_step))} |")
    lines.append("")
    return lines, finals, headline


def aggregate_section(finals: dict[str, dict[str, dict[int, float]]], out: Path, rly, metrics, reps: int,
                      random_scores: dict[str, float] | None = None) -> list[str]:
    """Across tasks: rliable's aggregates of final returns normalised per task from a random
    policy's score (0) to the paper's GAC (1)."""
    random_scores = random_scores or {}
    # The three algorithms of the grid; variants (the `paper` preset's GAC on one task) stay in
    # their task's table, so that one of them cannot hold the aggregate back.
    algos = [a for a in ORDER if any(a in per_task for per_task in finals.values())]
    lines = ["### Across tasks", ""]
    tasks = [env for env, per in finals.items() if family(env) in PAPER_GAC and all(per.get(a) for a in algos)]
    left_out_tasks = [f"{env} (no finished trial of {', '.join(a for a in algos if not per.get(a))})"
                      for env, per in finals.items() if env not in tasks]
    if "TD3" not in algos or not tasks:
        return lines + [
            "Not yet: the aggregate needs a task on which every algorithm (TD3 among them) has ended trials "
            "(finished or diverged). The tasks so far: "
            + "; ".join(f"{env}: " + ", ".join(f"{a} {len(per.get(a, {}))} ended" for a in algos)
                        for env, per in finals.items()) + ".",
            "",
        ]
    # rliable's score matrices are runs x tasks, bootstrapped within each task, so an algorithm's
    # runs need not be the same seeds on every task, but it needs as many on each: its n lowest
    # finished seeds on each, n the fewest it has finished on any task. The rest wait, named.
    runs = {a: min(len(finals[env][a]) for env in tasks) for a in algos}
    chosen = {a: {env: sorted(finals[env][a])[:runs[a]] for env in tasks} for a in algos}
    waiting = [f"{a} seed {seed} on {env}" for a in algos for env in tasks
               for seed in sorted(finals[env][a]) if seed not in chosen[a][env]]
    lo = {env: random_scores.get(env, 0.0) for env in tasks}
    hi = {env: float(PAPER_GAC[family(env)][0]) for env in tasks}
    for env in tasks:
        assert hi[env] > lo[env], f"{env}: the paper's GAC ({hi[env]}) is not above the random score ({lo[env]})"
    scores = {a: np.array([[(finals[env][a][chosen[a][env][i]] - lo[env]) / (hi[env] - lo[env]) for env in tasks]
                           for i in range(runs[a])]) for a in algos}
    def aggregates(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x),
                         metrics.aggregate_optimality_gap(x, 1.0)])

    point, ci = interval(rly, scores, aggregates, reps)
    random_text = ", ".join(f"{env} {fmt(lo[env])}" + ("" if env in random_scores else " (no warm-up episodes: 0)")
                            for env in tasks)
    # Too few draws for the bootstrap to leave the runs' range: 2 runs a task, or one task of 4 or fewer.
    few = [a for a in algos if runs[a] < 3 or (len(tasks) == 1 and runs[a] <= 4)]
    lines += [
        "Final returns at the last step, normalised per task: 0 is a random policy (the mean return of the "
        f"episodes the trials' warm-ups played with uniform random actions: {random_text}), 1 the paper's GAC "
        "AIQN (its max-average return on gym v2, a fixed reference, so no trial's noise sets the scale; "
        "1 is the paper's claim, and the optimality gap the mean shortfall below it, lower is better). "
        f"Tasks: {', '.join(tasks)}"
        + (f"; left out: {'; '.join(left_out_tasks)}" if left_out_tasks else "")
        + ". Runs per task: " + ", ".join(f"{a} {runs[a]}" for a in algos)
        + (f"; finished trials waiting for as many on the other tasks: {', '.join(waiting)}" if waiting else "")
        + f". 95% stratified-bootstrap intervals over runs ({reps:,} resamples, rliable). IQM: the mean of the "
        "middle half of all runs' scores, tasks pooled; median: rliable's, the median over tasks of each task's "
        "mean score."
        + (f" With fewer than 3 runs a task, or 4 or fewer on a single task ({', '.join(few)}), the intervals "
           "are little more than the runs' own range: provisional." if few else ""),
        "",
        "| algorithm | IQM | mean | median | optimality gap |",
        "|---|---|---|---|---|",
    ]
    for a in algos:
        cells = [f"{point[a][j]:.2f} [{ci[a][0][j]:.2f}, {ci[a][1][j]:.2f}]" for j in range(4)]
        lines.append(f"| {a} | {' | '.join(cells)} |")
    pairs = [(a, b) for a in algos for b in algos if a != b and a.startswith("GAC")] + (
        [("SAC", "TD3")] if {"SAC", "TD3"} <= set(algos) else [])
    if pairs:
        p_point, p_ci = interval(rly, {f"{a},{b}": (scores[a], scores[b]) for a, b in pairs},
                                 metrics.probability_of_improvement, reps)
        lines += ["", "| P(X > Y): a trial of X beats one of Y on a task | estimate [95% CI] |", "|---|---|"]
        for a, b in pairs:
            k = f"{a},{b}"
            lines.append(f"| P({a} > {b}) | {float(np.squeeze(p_point[k])):.2f} "
                         f"[{float(np.squeeze(p_ci[k][0])):.2f}, {float(np.squeeze(p_ci[k][1])):.2f}] |")
    top = max(1.5, float(np.ceil(max(float(x.max()) for x in scores.values()) * 10) / 10))
    taus = np.linspace(0.0, top, 81)
    # rliable's create_performance_profile takes no generator: the same bootstrap, seeded.
    profiles, profile_cis = interval(rly, scores, lambda x: rly.score_distributions(x, taus), reps)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_iv, ax_pp) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    names = ["IQM", "mean", "median", "optimality gap"]
    for i, a in enumerate(algos):
        y = np.arange(len(names)) + 0.25 * (i - (len(algos) - 1) / 2)
        ax_iv.errorbar(point[a], y, xerr=[point[a] - ci[a][0], ci[a][1] - point[a]], fmt="o",
                       color=COLOURS.get(a, f"C{i}"), label=a, capsize=3)
        ax_pp.plot(taus, profiles[a], color=COLOURS.get(a, f"C{i}"), label=a)
        ax_pp.fill_between(taus, profile_cis[a][0], profile_cis[a][1], color=COLOURS.get(a, f"C{i}"), alpha=0.2)
    ax_iv.set_yticks(range(len(names)), names)
    ax_iv.set_xlabel("normalised final return (0 random, 1 the paper's GAC)")
    ax_iv.set_title("aggregates, 95% stratified-bootstrap intervals", fontsize=9)
    ax_iv.grid(alpha=0.3)
    ax_iv.legend(fontsize=8)
    ax_pp.set_xlabel("normalised final return tau (0 random, 1 the paper's GAC)")
    ax_pp.set_ylabel("fraction of trials with score > tau")
    ax_pp.set_title("performance profiles", fontsize=9)
    ax_pp.grid(alpha=0.3)
    ax_pp.legend(fontsize=8)
    fig.tight_layout()
    png = out / "aggregate.png"
    fig.savefig(png)
    plt.close(fig)
    return lines + ["", f"![across tasks]({out.name}/{png.name})", ""]


def left_section(trials_by_env: dict[str, list[Trial]], final_step: int,
                 lost_by_env: dict[str, dict[str, list[LostRun]]] | None = None,
                 unevaluated_by_env: dict[str, list[Unevaluated]] | None = None) -> list[str]:
    """The planned grid (STAGES x ORDER x PLAN_SEEDS) against the trials in the logs: per task, how
    many trials have finished, started or not, and the core-hours their remaining steps need at
    each machine's quiet one-thread rates (a started trial is priced from its last logged step; one
    whose only run was lost has started, and is priced from step 0)."""
    lost_by_env = lost_by_env or {}
    unevaluated_by_env = unevaluated_by_env or {}
    machines = list(QUIET_STEPS_PER_S)
    lines = [
        "### What is left",
        "",
        f"The grid of issue 19: GAC, TD3 and SAC on seeds {', '.join(map(str, PLAN_SEEDS))} of every task, "
        f"{final_step:,} steps each. Core-hours at the quiet one-thread rates of \"What the 1M-step grid costs\" "
        f"(f32; on {' and on '.join(machines)}), so the wall time at two trials at a time is about half the total, "
        "and more on a busy machine. A cell marked * prices some of its trials at an estimated rate (from the "
        "update bench) rather than a measured one.",
        "",
        "| stage | task | ended (finished or diverged) | started, not ended | not started | "
        + " | ".join(f"core-hours left, {m} (GAC, TD3, SAC)" for m in machines) + " |",
        "|---|---|---|---|---|" + "---|" * len(machines),
    ]
    totals = {m: [] for m in machines}
    for stage, envs in enumerate(STAGES, 1):
        stage_hours = {m: 0.0 for m in machines}
        for env in envs:
            started = {(algorithm(t), t.seed): t for t in trials_by_env.get(env, [])}
            lost_only = {(algorithm(runs[-1].trial), runs[-1].trial.seed) for runs in lost_by_env.get(env, {}).values()}
            no_eval = {(u.algorithm, u.seed): u.last_step for u in unevaluated_by_env.get(env, [])}
            ended_unevaluated = {(u.algorithm, u.seed) for u in unevaluated_by_env.get(env, [])
                                 if u.diverged_at is not None and u.diverged_at <= final_step}
            counts = {"finished": 0, "started": 0, "not started": 0}
            per_algo = {m: [] for m in machines}
            for algo in ORDER:
                steps_left = []
                for seed in PLAN_SEEDS:
                    t = started.get((algo, seed))
                    if (algo, seed) in ended_unevaluated or t is not None and (
                            final_return(t, final_step) is not None or diverged_at(t, final_step) is not None):
                        counts["finished"] += 1
                        continue
                    began = t is not None or (algo, seed) in lost_only or (algo, seed) in no_eval
                    counts["started" if began else "not started"] += 1
                    done_steps = t.last_step if t is not None else no_eval.get((algo, seed), 0)
                    steps_left.append(final_step - min(done_steps, final_step))
                for m in machines:
                    per_algo[m].append(sum(steps_left) / QUIET_STEPS_PER_S[m][family(env)][algo] / 3600)
            cells = []
            for m in machines:
                stage_hours[m] += sum(per_algo[m])
                marks = ["*" if h > 0 and (family(env), algo) not in MEASURED[m] else ""
                         for h, algo in zip(per_algo[m], ORDER)]
                cells.append(f"{sum(per_algo[m]):.1f}{'*' if any(marks) else ''} "
                             f"({', '.join(f'{h:.1f}{mark}' for h, mark in zip(per_algo[m], marks))})")
            lines.append(f"| {stage} | {env} | {counts['finished']} | {counts['started']} | {counts['not started']} | "
                         + " | ".join(cells) + " |")
        for m in machines:
            totals[m].append(stage_hours[m])
    for m in machines:
        lines.append(f"\nCore-hours left on {m}: " + "; ".join(f"stage {i}: {h:.0f}" for i, h in enumerate(totals[m], 1))
                     + f"; in all {sum(totals[m]):.0f} (about {sum(totals[m]) / 2:.0f} hours of wall time at two trials "
                     "at a time).")
    lines.append("")
    return lines


def build(logs: Path, final_step: int, reps: int = BOOTSTRAP_REPS) -> tuple[list[str], list[str]]:
    """The grid's section and the headline table, as lines."""
    rly, metrics = rliable()
    headline: list[str] = []
    envs = sorted((p for p in logs.iterdir() if p.is_dir()),
                  key=lambda p: (TASK_ORDER + [family(p.name)]).index(family(p.name)))
    lines = [BEGIN, ""]
    finals: dict[str, dict] = {}
    trials_by_env: dict[str, list[Trial]] = {}
    lost_by_env: dict[str, dict[str, list[LostRun]]] = {}
    unevaluated_by_env: dict[str, list[Unevaluated]] = {}
    random_scores: dict[str, float] = {}
    rows = []
    for env_dir in envs:
        folders = [d for d in sorted(env_dir.iterdir()) if d.is_dir()]
        trials = [t for d in folders if (t := read_trial(env_dir.name, d))]
        lost = {d.name: runs for d in folders if (runs := lost_runs(env_dir.name, d))}
        waiting_eval = unevaluated(env_dir.name, folders)
        if not trials and not lost and not waiting_eval:
            continue
        trials_by_env[env_dir.name] = trials
        lost_by_env[env_dir.name] = lost
        unevaluated_by_env[env_dir.name] = waiting_eval
        played = [r for d in folders for run in [d, *sorted(d.glob("lost-*"))] for r in warmup_returns(run)]
        if played:
            random_scores[env_dir.name] = float(np.mean(played))
        section, finals[env_dir.name], rows_of_task = task_section(
            env_dir.name, trials, logs, final_step, rly, metrics, reps, lost, waiting_eval, random_scores.get(env_dir.name))
        headline += rows_of_task
        lines += section
        runs = [(t, "current") for t in trials] + [(r.trial, f"lost-{r.number}") for rs in lost.values() for r in rs]
        rows += [[env_dir.name, algorithm(t), t.seed, run, t.eval_steps[-1], t.eval_returns[-1],
                  final_return(t, final_step), best_return(t, final_step), t.learning_steps_per_s, t.wall_clock_s,
                  diverged_at(t, final_step)]
                 for t, run in runs]
        # Started, not yet evaluated: a row all the same (every trial that started is listed).
        rows += [[env_dir.name, u.algorithm, u.seed, "current", "", "", "", "", "", "",
                  "" if u.diverged_at is None else u.diverged_at] for u in waiting_eval]
    if finals:
        lines += aggregate_section(finals, logs, rly, metrics, reps, random_scores)
    lines += left_section(trials_by_env, final_step, lost_by_env, unevaluated_by_env)
    with (logs / "summary.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env", "algorithm", "seed", "run", "last_eval_step", "last_return", "final_return", "best_return",
                    "learning_steps_per_s", "wall_clock_s", "diverged_at_step"])
        w.writerows(rows)
    lines += [f"Per trial: [summary.csv]({logs.name}/summary.csv).", "", END]
    head = [
        HEAD_BEGIN,
        "",
        f"| task | algorithm | ended ({final_step:,} steps or diverged) of started | final return of each | "
        "mean +- sd | the paper (gym v2, 5 seeds: max-average) | not ended yet (last evaluation step: return) |",
        "|---|---|---|---|---|---|---|",
        *headline,
        "",
        "Generated from the trials' logs (the grid's own section below has the curves, IQM, both max-average "
        "readings, the lost runs and the cost); differences from the paper's protocol are stated there.",
        "",
        HEAD_END,
    ]
    return lines, head


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=Path, default=HERE / "grid1m")
    ap.add_argument("--results", type=Path, default=HERE / "RESULTS.md")
    ap.add_argument("--final-step", type=int, default=1_000_000)
    ap.add_argument("--reps", type=int, default=BOOTSTRAP_REPS, help="bootstrap resamples")
    args = ap.parse_args()
    if not args.logs.is_dir():
        sys.exit(f"no grid logs at {args.logs} (python results/export_logs.py <grid root> {args.logs})")
    lines, headline = build(args.logs, args.final_step, args.reps)
    text = args.results.read_text() if args.results.exists() else f"# Results\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        print(f"error: {args.results} lacks the markers {BEGIN!r} ... {END!r}", file=sys.stderr)
        return 1
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    if HEAD_BEGIN in head and HEAD_END in head:
        before, after = head.split(HEAD_BEGIN, 1)
        head = before + "\n".join(headline) + after.split(HEAD_END, 1)[1]
    args.results.write_text(head + "\n".join(lines) + tail)
    print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
