"""results/grid_report.py on synthetic grids whose answers are known.

    pip install -r results/requirements.txt && python -m pytest results/tests
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import grid_report  # noqa: E402

STEPS = 20_000
EVERY = 5_000


def write_trial(root: Path, env: str, name: str, returns: list[float], wall_per_step: float = 0.01,
                done: int | None = None, learning_wall_per_step: float | None = None,
                random_return: float | None = None) -> None:
    """A progress.csv with one episode row per 1000 steps and the given evaluations at 5k, 10k, ...;
    seconds a step: `wall_per_step` in the 1000-step warm-up, `learning_wall_per_step` (default the
    same) after it; the warm-up's episode (the row at 1000) returned `random_return` (none logged
    if None)."""
    folder = root / env / name
    folder.mkdir(parents=True)
    (folder / "config.toml").write_text("[train]\nwarmup_steps = 1_000\n")
    if done is not None:
        (folder / "DONE").write_text(f"{done}\n")
    evals = {EVERY * (i + 1): r for i, r in enumerate(returns)}
    last = max(evals)
    with (folder / "progress.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "wall_clock_s", "episode_return", "eval_return"])
        for step in range(1000, last + 1, 1000):
            learning = learning_wall_per_step if learning_wall_per_step is not None else wall_per_step
            wall = min(step, 1000) * wall_per_step + max(step - 1000, 0) * learning
            episode = 100.0 * step if step > 1000 else ("" if random_return is None else random_return)
            w.writerow([step, f"{wall:.3f}", episode, evals.get(step, "")])


def results_md(tmp: Path) -> Path:
    p = tmp / "RESULTS.md"
    p.write_text(f"# R\n\nprose before\n\n{grid_report.BEGIN}\nold\n{grid_report.END}\n\nprose after\n")
    return p


def run(tmp: Path, logs: Path) -> str:
    md = results_md(tmp)
    sys.argv = ["grid_report.py", "--logs", str(logs), "--results", str(md), "--final-step", str(STEPS), "--reps", "300"]
    assert grid_report.main() == 0
    return md.read_text()


def table_row(text: str, env: str, algo: str) -> list[str]:
    section = text.split(f"### {env}", 1)[1].split("###", 1)[0]
    for line in section.splitlines():
        if line.startswith(f"| {algo} |"):
            return [c.strip() for c in line.strip("|").split("|")]
    raise AssertionError(f"no row for {algo} under {env}")


# The random-action episodes of the warm-ups: TD3's and SAC's trials of a task return these
# two (their mean is the task's random score: 34 on Hopper, whose paper GAC is 3234, and 357 on
# Walker2d, 4357), GAC's the mean of them, and every later episode 100 x its step (not a warm-up's).
RANDOM = {"Hopper-v5": (24.0, 44.0), "Walker2d-v5": (347.0, 367.0)}


@pytest.fixture
def grid(tmp_path: Path) -> Path:
    """Two tasks, three seeds each. On every task GAC's final return is twice TD3's seed mean
    and SAC's half of it; one GAC trial on Walker2d has not finished (and carries an old DONE)."""
    logs = tmp_path / "grid1m"
    td3 = {"Hopper-v5": [900.0, 1000.0, 1100.0], "Walker2d-v5": [1800.0, 2000.0, 2200.0]}
    for env, finals in td3.items():
        mean = float(np.mean(finals))
        low, high = RANDOM[env]
        for seed, final in enumerate(finals):
            write_trial(logs, env, f"td3-fast-s{seed}", [100.0, 200.0, 300.0, final], random_return=low)
            write_trial(logs, env, f"sac-fast-s{seed}", [50.0, 60.0, 70.0, 0.5 * mean + seed], random_return=high)
            if env == "Walker2d-v5" and seed == 2:
                write_trial(logs, env, f"gac-fast-s{seed}", [10.0, 20.0], done=10_000, random_return=(low + high) / 2)
            else:
                write_trial(logs, env, f"gac-fast-s{seed}", [300.0, 500.0, 700.0, 2.0 * mean + seed],
                            random_return=(low + high) / 2)
    # The `paper` preset on one task, far from finished: its own row, and no say in the aggregate.
    # Its warm-up ran at 1000 steps/s and its learning at 1.
    write_trial(logs, "Hopper-v5", "gac-paper-s0", [100.0], wall_per_step=0.001, learning_wall_per_step=1.0)
    return logs


def test_task_table_has_the_papers_statistics(grid: Path, tmp_path: Path) -> None:
    text = run(tmp_path, grid)
    assert text.startswith("# R\n\nprose before\n") and text.rstrip().endswith("prose after")
    assert "\nold\n" not in text
    row = table_row(text, "Hopper-v5", "TD3")
    assert row[1] == "3 (0, 1, 2)" and row[2] == "3 (0, 1, 2)"
    assert row[3] == "1000 +- 100"  # mean +- sd (ddof 1) of 900, 1000, 1100
    # Three seeds: a percentile bootstrap would return their range, so the range is printed as such.
    assert row[4] == "1000 [900, 1100] (3 seeds: their range)"
    assert row[5].startswith("1000 +- 100 (20,000)")  # the seed-mean curve peaks at the last step
    assert row[6] == "1000 +- 100"  # each seed peaks at its final evaluation
    assert row[7] == "TD3 2521 +- 1429"
    gac = table_row(text, "Hopper-v5", "GAC")
    assert gac[7] == "GAC AIQN 3234 +- 122"
    # 10 s per 1000 steps: 100 steps/s after the warm-up, 20k steps in 200 s.
    assert gac[8] == "100.0" and gac[9] == "0.1"
    # Unfinished: 4001 s for 5000 steps, then 15000 more at 1 step/s (not 4001 / 5000 * 20000 s,
    # which the fast warm-up would flatter: 4.4 h).
    paper = table_row(text, "Hopper-v5", "GAC paper")
    assert paper[8] == "1.0" and paper[9] == "5.3"


def test_unfinished_trial_is_listed_not_counted(grid: Path, tmp_path: Path) -> None:
    text = run(tmp_path, grid)
    row = table_row(text, "Walker2d-v5", "GAC")
    assert row[1] == "3 (0, 1, 2)"
    assert row[2] == "2 (0, 1)"  # its DONE file names a shorter stage; it has no evaluation at 20k
    assert row[10] == "seed 2: 10,000: 20"
    assert row[3] == "4000 +- 1"  # 4000 and 4001


def test_aggregates_from_rliable(grid: Path, tmp_path: Path) -> None:
    text = run(tmp_path, grid)
    across = text.split("### Across tasks", 1)[1]
    assert table_row(text, "Hopper-v5", "GAC paper")[2] == "0 (-)"
    assert "GAC paper" not in across
    # The random scores are the warm-up episodes' mean, the scale's top the paper's GAC.
    assert "uniform random actions: Hopper-v5 34, Walker2d-v5 357)" in across
    # GAC finished 2 seeds on Walker2d, so 2 runs a task: its seed 2 on Hopper waits, named.
    assert "Runs per task: GAC 2, TD3 3, SAC 3; finished trials waiting for as many on the other tasks: " \
           "GAC seed 2 on Hopper-v5." in across
    assert "With fewer than 3 runs a task, or 4 or fewer on a single task (GAC)" in across
    lines = {line.split("|")[1].strip(): line for line in across.splitlines() if line.startswith("| ")}
    # GAC is 2000 + seed on Hopper and 4000 + seed on Walker2d: (x - 34) / 3200 and (x - 357) / 4000.
    gac = np.array([[(2000 + s - 34) / 3200, (4000 + s - 357) / 4000] for s in (0, 1)])
    iqm = float(np.sort(gac.ravel())[1:3].mean())  # 4 scores: the middle two
    assert float(lines["GAC"].split("|")[2].split()[0]) == pytest.approx(iqm, abs=0.006)
    gap = float(np.mean(1 - gac))
    assert float(lines["GAC"].split("|")[5].split()[0]) == pytest.approx(gap, abs=0.006)
    # TD3's own seeds, all three: (900 - 34) / 3200 etc.
    td3 = np.array([[(h - 34) / 3200, (w - 357) / 4000] for h, w in zip((900, 1000, 1100), (1800, 2000, 2200))])
    assert float(lines["TD3"].split("|")[3].split()[0]) == pytest.approx(td3.mean(), abs=0.006)
    # The probability of improvement compares trials within a task, which no normalisation changes.
    assert "| P(GAC > TD3) | 1.00 [1.00, 1.00] |" in across
    assert "| P(GAC > SAC) | 1.00 [1.00, 1.00] |" in across
    assert "| P(SAC > TD3) | 0.00" in across
    assert (grid / "aggregate.png").stat().st_size > 10_000
    assert (grid / "Hopper-v5_curves.png").stat().st_size > 10_000
    with (grid / "summary.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 19


def test_no_aggregate_until_an_algorithm_finishes_everywhere(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [100.0, 200.0, 300.0, 400.0])
    write_trial(logs, "Hopper-v5", "gac-fast-s0", [100.0, 200.0])
    text = run(tmp_path, logs)
    assert "Not yet: the aggregate needs" in text
    assert "Hopper-v5: GAC 0 ended, TD3 1 ended" in text
    assert table_row(text, "Hopper-v5", "GAC")[3] == "-"


def test_late_stability_counts_the_drops(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    # After 10k (half of 20k): 1000 at 15k and 100 at 20k; the 25k evaluation is past the budget.
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [0.0, 0.0, 1000.0, 100.0, 5000.0])
    write_trial(logs, "Hopper-v5", "gac-fast-s0", [100.0, 200.0])
    text = run(tmp_path, logs)
    assert ("| trial | evaluations after 10,000 | mean | median | 10th percentile | below half the median "
            "| mean of the last 10 evaluations |") in text
    # median 550, 10th percentile 100 + 0.1 * 900, and 100 < 275 is one drop of two; the last
    # evaluations within the budget are the four to 20k (mean 275), not the 5000 after it.
    assert table_row(text, "Hopper-v5", "TD3 seed 0")[1:] == ["2 (to 20,000)", "550", "550", "190", "1 (50%)", "275 (of 4)"]
    assert table_row(text, "Hopper-v5", "GAC seed 0")[1:] == ["0", "-", "-", "-", "-", "150 (of 2)"]


def left_row(text: str, env: str) -> list[str]:
    section = text.split("### What is left", 1)[1]
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) > 1 and cells[1] == env:
            return cells
    raise AssertionError(f"no row for {env} under What is left")


def test_what_is_left_prices_the_remaining_steps_at_the_quiet_rates(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [0.0, 0.0, 0.0, 3000.0])  # finished at 20k
    write_trial(logs, "Hopper-v5", "gac-fast-s0", [100.0, 200.0])  # at 10k of 20k
    write_trial(logs, "Hopper-v5", "gac-paper-s0", [100.0])  # not in the plan: no say
    text = run(tmp_path, logs)
    cells = left_row(text, "Hopper-v5")
    assert cells[:5] == ["1", "Hopper-v5", "1", "1", "7"]
    assert len(cells) == 5 + len(grid_report.QUIET_STEPS_PER_S)
    for column, (machine, rates) in enumerate(grid_report.QUIET_STEPS_PER_S.items(), 5):
        rate = rates["Hopper"]
        gac = (10_000 + 2 * STEPS) / rate["GAC"] / 3600
        td3 = 2 * STEPS / rate["TD3"] / 3600
        sac = 3 * STEPS / rate["SAC"] / 3600
        assert cells[column] == f"{gac + td3 + sac:.1f} ({gac:.1f}, {td3:.1f}, {sac:.1f})", machine
        # A task with no logs at all: every trial still to run.
        walker = sum(3 * STEPS / r / 3600 for r in rates["Walker2d"].values())
        assert left_row(text, "Walker2d-v5")[column].replace("*", "").startswith(f"{walker:.1f} (")
        assert f"Core-hours left on {machine}: stage 1: " in text
    assert left_row(text, "Walker2d-v5")[2:5] == ["0", "0", "9"]
    # Rates estimated, not measured, are marked: Walker2d's TD3 and SAC on the Zen 4; none on the Zen 3.
    zen4, zen3 = (list(grid_report.QUIET_STEPS_PER_S).index(m) + 5 for m in ("Zen 4 (AVX-512)", "Zen 3 (AVX2)"))
    assert left_row(text, "Walker2d-v5")[zen4].count("*") == 3  # the total and two of three
    assert "*" not in left_row(text, "Walker2d-v5")[zen3] and "*" not in left_row(text, "Hopper-v5")[zen4]
    assert left_row(text, "Swimmer-v5")[0] == "2"


def test_a_lost_run_is_reported_and_compared_with_its_restart(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    # GAC seed 0's first run got to 15k before its checkpoints were lost; the restart is at 10k
    # with the same evaluations. TD3 seed 0's restart departs from its lost run at 10k.
    write_trial(logs, "Hopper-v5", "gac-fast-s0", [100.0, 200.0])
    write_trial(logs, "Hopper-v5", "gac-fast-s0/lost-1", [100.0, 200.0, 300.0])
    (logs / "Hopper-v5" / "gac-fast-s0" / "lost-1" / "LOST").write_text("machine replaced\n")
    (logs / "Hopper-v5" / "gac-fast-s0" / "lost-1" / "BUILD").write_text("commit=aaa\nbinary=/x\n")
    (logs / "Hopper-v5" / "gac-fast-s0" / "BUILD").write_text("commit=bbb\nbinary=/y\n")
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [100.0, 200.5, 400.0])
    write_trial(logs, "Hopper-v5", "td3-fast-s0/lost-2", [100.0, 200.0])
    text = run(tmp_path, logs)
    assert ("- GAC seed 0, lost run 1 (logged to 15,000 steps; last evaluation 300, best 300): machine replaced. "
            "Against the restart: equal to the last bit at all 2 evaluation steps both reached, to 10,000 "
            "(lost run on aaa, restart on bbb).") in text
    # Numbered by its folder, not by its place in the list.
    assert ("- TD3 seed 0, lost run 2 (logged to 10,000 steps; last evaluation 200, best 200). Against the restart: "
            "**differ** first at step 10,000 (200.0 lost, 200.5 restarted), after 1 equal evaluations "
            "(lost run on ?, restart on ?).") in text
    # The lost run is one trial that started, not a second seed: the table counts the restart once.
    assert table_row(text, "Hopper-v5", "GAC")[1] == "1 (0)"
    assert table_row(text, "Hopper-v5", "GAC seed 0, lost run 1")[1:3] == ["1 (to 15,000)", "300"]
    with (logs / "summary.csv").open() as f:
        runs = {(r["algorithm"], r["seed"], r["run"]) for r in csv.DictReader(f)}
    assert runs == {("GAC", "0", "current"), ("GAC", "0", "lost-1"), ("TD3", "0", "current"), ("TD3", "0", "lost-2")}


def test_a_restart_without_an_evaluation_yet_is_listed_once(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "sac-fast-s0", [0.0, 0.0, 0.0, 3000.0])
    write_trial(logs, "Hopper-v5", "sac-fast-s1/lost-1", [100.0, 250.0])
    (logs / "Hopper-v5" / "sac-fast-s1" / "progress.csv").write_text(
        "step,wall_clock_s,episode_return,eval_return\n1000,1.0,5.0,\n")
    text = run(tmp_path, logs)
    row = table_row(text, "Hopper-v5", "SAC")
    assert row[1] == "2 (0, 1)" and row[-1] == "seed 1: no evaluation yet (at step 1,000)"
    assert "- SAC seed 1, lost run 1 (logged to 10,000 steps; last evaluation 250, best 250). Against the restart: " \
           "restarted, no evaluation yet (at step 1,000)." in text
    # Every trial that started has its row in summary.csv, the one without an evaluation too.
    with (logs / "summary.csv").open() as f:
        runs = sorted((r["seed"], r["run"], r["last_eval_step"]) for r in csv.DictReader(f))
    assert runs == [("0", "current", "20000"), ("1", "current", ""), ("1", "lost-1", "10000")]


def test_a_bf16_trial_is_a_row_of_its_own(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "gac-fast-s0", [0.0, 0.0, 0.0, 2000.0])
    write_trial(logs, "Hopper-v5", "gac-fast-bf16-s0", [0.0, 0.0, 0.0, 100.0])
    with (logs / "Hopper-v5" / "gac-fast-bf16-s0" / "config.toml").open("a") as f:
        f.write('precision = "bf16"\n')
    text = run(tmp_path, logs)
    assert table_row(text, "Hopper-v5", "GAC")[1:4] == ["1 (0)", "1 (0)", "2000 (one seed)"]
    assert table_row(text, "Hopper-v5", "GAC bf16")[1:4] == ["1 (0)", "1 (0)", "100 (one seed)"]


def test_iqm_median_and_a_clipped_gap_on_skewed_seeds(tmp_path: Path) -> None:
    # Five seeds a side on one task whose random score is 34 and paper GAC 3234: GAC scores 0,
    # 0.5, 0.5, 0.5 and 3 (one run far above the paper), TD3 0.25 each. IQM trims a run from each
    # end (0.5), the mean does not (0.9); rliable's median is across tasks of the tasks' means (one
    # task: the mean); the gap clips the run above 1: (1 + 3 x 0.5 + 0) / 5.
    logs = tmp_path / "grid1m"
    for seed, score in enumerate([0.0, 0.5, 0.5, 0.5, 3.0]):
        write_trial(logs, "Hopper-v5", f"gac-fast-s{seed}", [0.0, 0.0, 0.0, 34 + 3200 * score], random_return=34.0)
        write_trial(logs, "Hopper-v5", f"td3-fast-s{seed}", [0.0, 0.0, 0.0, 34 + 3200 * 0.25], random_return=34.0)
    text = run(tmp_path, logs)
    across = text.split("### Across tasks", 1)[1]
    gac = next(line for line in across.splitlines() if line.startswith("| GAC |"))
    iqm, mean, median, gap = (float(c.split()[0]) for c in gac.strip("|").split("|")[1:5])
    assert (iqm, mean, median, gap) == (0.5, 0.9, 0.9, 0.5)
    # Five seeds: a bootstrap interval, not their range.
    cell = table_row(text, "Hopper-v5", "GAC")[4]
    assert cell.startswith("1634 [") and "their range" not in cell and cell != "1634 [34, 9634]"


def test_a_lost_run_not_yet_restarted_is_a_trial_that_started(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "sac-fast-s0", [0.0, 0.0, 0.0, 3000.0])  # finished at 20k
    write_trial(logs, "Hopper-v5", "sac-fast-s2/lost-1", [100.0, 250.0])  # lost at 10k, no restart
    write_trial(logs, "Hopper-v5", "td3-fast-s1/lost-1", [50.0])  # an algorithm with no other trial
    text = run(tmp_path, logs)
    assert table_row(text, "Hopper-v5", "SAC")[1:3] == ["2 (0, 2)", "1 (0)"]
    assert table_row(text, "Hopper-v5", "SAC")[-1] == "seed 2: lost at 10,000 (250), not restarted yet"
    assert table_row(text, "Hopper-v5", "TD3")[1:3] == ["1 (1)", "0 (-)"]
    assert "- SAC seed 2, lost run 1 (logged to 10,000 steps; last evaluation 250, best 250). Against the restart: " \
           "not restarted yet." in text
    # Started, and priced from step 0: SAC's seeds 1 and 2 need the whole budget, as does TD3's seed 1.
    cells = left_row(text, "Hopper-v5")
    assert cells[2:5] == ["1", "2", "6"]
    rate = grid_report.QUIET_STEPS_PER_S["Zen 3 (AVX2)"]["Hopper"]
    assert cells[6].endswith(f"({3 * STEPS / rate['GAC'] / 3600:.1f}, {3 * STEPS / rate['TD3'] / 3600:.1f}, "
                             f"{2 * STEPS / rate['SAC'] / 3600:.1f})")


def test_a_trial_without_an_evaluation_yet_is_listed_and_priced_from_its_step(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [0.0, 0.0, 0.0, 3000.0])
    folder = logs / "Hopper-v5" / "gac-fast-s1"
    folder.mkdir(parents=True)
    (folder / "progress.csv").write_text("step,wall_clock_s,episode_return,eval_return\n1000,1.0,5.0,\n3000,9.0,7.0,\n")
    text = run(tmp_path, logs)
    row = table_row(text, "Hopper-v5", "GAC")
    assert row[1] == "1 (1)" and row[2] == "0 (-)"
    assert row[-1] == "seed 1: no evaluation yet (at step 3,000)"
    cells = left_row(text, "Hopper-v5")
    assert cells[2:5] == ["1", "1", "7"]
    rate = grid_report.QUIET_STEPS_PER_S["Zen 3 (AVX2)"]["Hopper"]
    hours = (3 * STEPS - 3000) / rate["GAC"] / 3600 + 2 * STEPS / rate["TD3"] / 3600 + 3 * STEPS / rate["SAC"] / 3600
    assert cells[6].startswith(f"{hours:.1f} (")


def test_a_diverged_trial_ends_and_counts_as_a_random_policy(tmp_path: Path) -> None:
    # Seed 1's agent diverged at 12,345 (the runner's DIVERGED record; its log stops at 10k),
    # seed 2's evaluation at 10k is not finite: both have ended, and each final return counts as
    # the task's random score (the warm-ups' episodes: 20 and 40, so 30), not as nothing.
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [0.0, 0.0, 0.0, 3000.0], random_return=20.0)
    write_trial(logs, "Hopper-v5", "td3-fast-s1", [0.0, 500.0], random_return=40.0)
    (logs / "Hopper-v5" / "td3-fast-s1" / "DIVERGED").write_text('step = 12345\nmessage = "the agent diverged"\n')
    write_trial(logs, "Hopper-v5", "td3-fast-s2", [0.0, float("nan"), 0.0, 1000.0])
    text = run(tmp_path, logs)
    row = table_row(text, "Hopper-v5", "TD3")
    assert row[1] == "3 (0, 1, 2)" and row[2] == "1 (0); diverged: 2 (1, 2)"
    final = np.array([3000.0, 30.0, 30.0])
    assert row[3] == f"{final.mean():.0f} +- {np.std(final, ddof=1):.0f}"
    # The curve readings are the finished trial's alone.
    assert row[5] == "3000 (20,000)" and row[6] == "3000 (one seed)"
    assert row[-1] == ("seed 1: diverged at step 12,345 (ended; its final return counted as a random policy's, 30); "
                       "seed 2: diverged at step 10,000 (ended; its final return counted as a random policy's, 30)")
    # Nothing is left to run of TD3 on Hopper: the three trials have ended.
    cells = left_row(text, "Hopper-v5")
    assert cells[2:5] == ["3", "0", "6"]
    with (logs / "summary.csv").open() as f:
        by_seed = {row["seed"]: row for row in csv.DictReader(f)}
    assert by_seed["1"]["diverged_at_step"] == "12345" and by_seed["0"]["diverged_at_step"] == ""


def test_max_average_and_best_per_trial_are_the_papers_two_readings(tmp_path: Path) -> None:
    # Two seeds that peak at different evaluations: the seed-mean curve peaks at 550 (at 10k and
    # 15k; the first is named), while each trial's own best is 900.
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [100.0, 900.0, 200.0, 300.0])
    write_trial(logs, "Hopper-v5", "td3-fast-s1", [100.0, 200.0, 900.0, 300.0])
    row = table_row(run(tmp_path, logs), "Hopper-v5", "TD3")
    assert row[3] == "300 +- 0"
    assert row[5] == "550 +- 495 (10,000)"
    assert row[6] == "900 +- 0"


def test_the_headline_table_replaces_its_markers_and_lists_every_cell(tmp_path: Path) -> None:
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [0.0, 0.0, 0.0, 3000.0])
    write_trial(logs, "Hopper-v5", "td3-fast-s1", [0.0, 0.0, 0.0, 1000.0])
    write_trial(logs, "Hopper-v5", "gac-fast-s0", [0.0, 700.0])
    md = tmp_path / "RESULTS.md"
    md.write_text(f"# R\n\n{grid_report.HEAD_BEGIN}\nstale\n{grid_report.HEAD_END}\n\nprose\n\n"
                  f"{grid_report.BEGIN}\nold\n{grid_report.END}\n")
    sys.argv = ["grid_report.py", "--logs", str(logs), "--results", str(md), "--final-step", str(STEPS), "--reps", "300"]
    assert grid_report.main() == 0
    text = md.read_text()
    head = text.split(grid_report.HEAD_BEGIN, 1)[1].split(grid_report.HEAD_END, 1)[0]
    assert "stale" not in head and "prose" in text and text.index(grid_report.HEAD_END) < text.index("prose")
    rows = {cells[1]: cells for line in head.splitlines() if line.startswith("| Hopper-v5 |")
            for cells in [[c.strip() for c in line.strip("|").split("|")]]}
    assert rows["TD3"][2:5] == ["2 of 2", "3000 (seed 0), 1000 (seed 1)", "2000 +- 1414"]
    assert rows["TD3"][5] == "TD3 2521 +- 1429" and rows["TD3"][6] == "-"
    assert rows["GAC"][2:5] == ["0 of 1", "-", "-"] and rows["GAC"][6] == "seed 0: 10,000: 700"
    # Both figures, the smoothed one beside the curves as logged.
    assert (logs / "Hopper-v5_curves_smoothed.png").stat().st_size > 0
    assert "(grid1m/Hopper-v5_curves_smoothed.png)" in text and "(grid1m/Hopper-v5_curves.png)" in text
    # A RESULTS.md without the headline's markers gets the grid's section alone.
    assert "| Hopper-v5 | TD3 |" not in run(tmp_path, logs).split(grid_report.BEGIN, 1)[0]


def test_a_trial_that_diverged_before_its_first_evaluation_has_ended(tmp_path: Path) -> None:
    # TD3 seed 1 diverged at 3,500, before any evaluation; seed 2's record is stale (its log has
    # evaluations after the step it names), so seed 2 is a running trial.
    logs = tmp_path / "grid1m"
    write_trial(logs, "Hopper-v5", "td3-fast-s0", [0.0, 0.0, 0.0, 3000.0], random_return=30.0)
    folder = logs / "Hopper-v5" / "td3-fast-s1"
    folder.mkdir(parents=True)
    (folder / "progress.csv").write_text("step,wall_clock_s,episode_return,eval_return\n1000,1.0,30.0,\n3000,9.0,7.0,\n")
    (folder / "DIVERGED").write_text("step = 3500\n")
    write_trial(logs, "Hopper-v5", "td3-fast-s2", [0.0, 500.0])
    (logs / "Hopper-v5" / "td3-fast-s2" / "DIVERGED").write_text("step = 7000\n")
    text = run(tmp_path, logs)
    row = table_row(text, "Hopper-v5", "TD3")
    assert row[1] == "3 (0, 1, 2)" and row[2] == "1 (0); diverged: 1 (1)"
    assert row[3] == f"{np.mean([3000.0, 30.0]):.0f} +- {np.std([3000.0, 30.0], ddof=1):.0f}"
    assert row[-1].startswith("seed 2: 10,000: 500; seed 1: diverged at step 3,500")
    cells = left_row(text, "Hopper-v5")
    assert cells[2:5] == ["2", "1", "6"]


def test_trailing_mean_averages_over_the_evaluations_so_far_up_to_its_window() -> None:
    x = np.array([[2.0, 4.0, 6.0, 8.0, 10.0], [1.0, 1.0, 1.0, 1.0, 5.0]])
    assert np.allclose(grid_report.trailing_mean(x, 3), [[2.0, 3.0, 4.0, 6.0, 8.0], [1.0, 1.0, 1.0, 1.0, 7 / 3]])
    assert np.allclose(grid_report.trailing_mean(x[0], 1), x[0])
    assert np.allclose(grid_report.trailing_mean(x[0], 10), [2.0, 3.0, 4.0, 5.0, 6.0])
