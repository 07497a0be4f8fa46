#!/usr/bin/env python3
"""Copies the committable part of a results grid's trials (logs, configs, build records, curves;
never checkpoints or binaries) from the grid's --root into the repository.

    python results/export_logs.py /work/grid/runs results/grid1m

Trials keep running from the root; run this again to refresh the copies before a commit.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

KEEP = ("progress.csv", "config.toml", "runtime.toml", "BUILD", "DONE", "curve.png")


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    root, dest = Path(sys.argv[1]), Path(sys.argv[2])
    copied = 0
    for trial in sorted(p for p in root.glob("*/*") if p.is_dir() and (p / "progress.csv").exists()):
        out = dest / trial.parent.name / trial.name
        out.mkdir(parents=True, exist_ok=True)
        for name in KEEP:
            if (trial / name).exists():
                shutil.copy2(trial / name, out / name)
                copied += 1
    print(f"copied {copied} files into {dest}")


if __name__ == "__main__":
    main()
