"""The 1M-step grid's trials as they stand: each trial's evaluation curve up to its last
checkpointed evaluation, one panel per task, and a table of where each trial is.

    python results/grid1m_progress.py [--logs results/grid1m] [--out results/grid1m]

Reads the logs that `results/export_logs.py` copies out of the grid's run folders (progress.csv
and config.toml per trial). Every trial that started is drawn, finished or not; this is a
progress report, not the grid's result (that is `results/report.py`, once trials reach 1M).
"""

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
COLOURS = {"gac": "tab:red", "td3": "tab:blue", "sac": "tab:green"}


def evaluations(progress: Path) -> list[tuple[int, float]]:
    with open(progress) as f:
        return [(int(r["step"]), float(r["eval_return"])) for r in csv.DictReader(f) if r["eval_return"]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=Path, default=HERE / "grid1m")
    ap.add_argument("--out", type=Path, default=HERE / "grid1m")
    args = ap.parse_args()
    tasks = sorted(p for p in args.logs.iterdir() if p.is_dir())
    if not tasks:
        raise SystemExit(f"no task folders under {args.logs}")
    fig, axes = plt.subplots(1, len(tasks), figsize=(7 * len(tasks), 4.5), squeeze=False)
    rows = ["| task | trial | last evaluation step | last return | best return (step) |", "|---|---|---|---|---|"]
    for ax, task in zip(axes[0], tasks):
        for trial in sorted(p for p in task.iterdir() if (p / "progress.csv").exists()):
            evals = evaluations(trial / "progress.csv")
            if not evals:
                continue
            algo, seed = trial.name.split("-")[0], trial.name.rsplit("-s", 1)[-1]
            steps, returns = zip(*evals)
            ax.plot(steps, returns, color=COLOURS.get(algo, "black"), alpha=0.85, lw=1.4,
                    ls=["-", "--", ":", "-."][int(seed) % 4], label=trial.name)
            best = max(evals, key=lambda e: e[1])
            rows.append(f"| {task.name} | {trial.name} | {steps[-1]:,} | {returns[-1]:.0f} | {best[1]:.0f} ({best[0]:,}) |")
        ax.set_title(f"{task.name}: the 1M-step grid so far (evaluation, 10 episodes)")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("mean evaluation return")
        ax.set_xlim(0, 1_000_000)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "progress.png"
    fig.savefig(png, dpi=110)
    print(f"wrote {png}")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
