#!/usr/bin/env python3
"""gac's SAC against Stable-Baselines3's SAC on one task, with the same settings and seeds.

Reads
  results/grid1m/<env>/sac-fast-s<seed>/progress.csv   gac (the results grid's 1M-step trials: their
                                                       evaluations up to --steps)
  results/sb3/<env>/sac-s<seed>.csv                     benches/reference/sb3_baseline.py --algo sac
and prints a markdown table (per seed: the evaluation at --steps and the mean of the last three
evaluations up to it; the mean over seeds) and writes results/sac_vs_sb3_<env>.png (every seed's
curve, both implementations).

    python results/sac_vs_sb3.py --env Hopper-v5 --steps 100000
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def gac_curve(path: Path, until: int) -> list[tuple[int, float]]:
    with path.open() as f:
        rows = [(int(r["step"]), float(r["eval_return"])) for r in csv.DictReader(f) if r.get("eval_return")]
    return [(s, r) for s, r in rows if s <= until]


def sb3_curve(path: Path, until: int) -> list[tuple[int, float]]:
    with path.open() as f:
        rows = [(int(r["step"]), float(r["eval_return"])) for r in csv.DictReader(f)]
    return [(s, r) for s, r in rows if s <= until]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seeds", default="0,1,2")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    sources = {
        "gac": lambda s: gac_curve(HERE / "grid1m" / args.env / f"sac-fast-s{s}" / "progress.csv", args.steps),
        "SB3 2.9.2": lambda s: sb3_curve(HERE / "sb3" / args.env / f"sac-s{s}.csv", args.steps),
    }
    curves: dict[str, dict[int, list[tuple[int, float]]]] = {}
    for name, read in sources.items():
        curves[name] = {}
        for s in seeds:
            try:
                c = read(s)
            except FileNotFoundError:
                continue
            if c and c[-1][0] == args.steps:
                curves[name][s] = c
            else:
                got = c[-1][0] if c else 0
                print(f"{name} seed {s}: evaluated up to step {got} only, left out of the table")

    print(f"| {args.env}, SAC, {args.steps} steps | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |")
    print("|---|" + "---|" * (len(seeds) + 1))
    for name, by_seed in curves.items():
        for label, metric in [("final evaluation", lambda c: c[-1][1]),
                              ("mean of the last 3 evaluations", lambda c: float(np.mean([r for _, r in c[-3:]])))]:
            values = [metric(by_seed[s]) if s in by_seed else None for s in seeds]
            present = [v for v in values if v is not None]
            cells = ["-" if v is None else f"{v:.0f}" for v in values]
            mean = f"{np.mean(present):.0f}" if present else "-"
            print(f"| {name}: {label} | " + " | ".join(cells) + f" | {mean} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for (name, by_seed), color in zip(curves.items(), ["tab:blue", "tab:orange"]):
        for i, (s, c) in enumerate(sorted(by_seed.items())):
            steps, returns = zip(*c)
            ax.plot(steps, returns, color=color, alpha=0.8, label=name if i == 0 else None)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (10 episodes, deterministic)")
    ax.set_title(f"SAC on {args.env}: gac and Stable-Baselines3, seeds {args.seeds}")
    ax.legend()
    ax.grid(alpha=0.3)
    out = HERE / f"sac_vs_sb3_{args.env}.png"
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
