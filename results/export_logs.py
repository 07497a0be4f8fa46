#!/usr/bin/env python3
"""Copies the committable part of a results grid's trials (logs, configs, build records, curves;
never checkpoints or binaries) from the grid's --root into the repository.

    python results/export_logs.py /work/grid/runs results/grid1m

Trials keep running from the root; run this again to refresh the copies before a commit. A copy
further along than its trial (a run whose checkpoints were lost, restarted from step 0) is left
alone with a warning: move it to `<trial>/lost-<n>/` (with a LOST note), which the report lists
as a lost run, then export again.
"""

from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path

KEEP = ("progress.csv", "config.toml", "runtime.toml", "BUILD", "DONE", "DIVERGED", "curve.png")


def last_step(csv_path: Path) -> int:
    """The step of a progress.csv's last row (0 for none)."""
    last = 0
    with csv_path.open() as f:
        for row in csv.DictReader(f):
            last = int(row["step"])
    return last


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    root, dest = Path(sys.argv[1]), Path(sys.argv[2])
    copied = skipped = removed = 0
    for trial in sorted(p for p in root.glob("*/*") if p.is_dir() and (p / "progress.csv").exists()):
        out = dest / trial.parent.name / trial.name
        copy_at = last_step(out / "progress.csv") if (out / "progress.csv").exists() else 0
        trial_at = last_step(trial / "progress.csv")
        if copy_at > trial_at:
            print(f"warning: {out} is at step {copy_at:,}, further than its trial in {root} ({trial_at:,}): not "
                  f"copied. If its run was lost, move its files to {out}/lost-<n>/ with a LOST note, then export "
                  "again.", file=sys.stderr)
            skipped += 1
            continue
        out.mkdir(parents=True, exist_ok=True)
        for name in KEEP:
            if (trial / name).exists():
                shutil.copy2(trial / name, out / name)
                copied += 1
            elif (out / name).exists():
                # Gone from the trial (a DIVERGED record a fresh start removed): the copy goes too,
                # or it would speak for a run that no longer says it.
                (out / name).unlink()
                removed += 1
    print(f"copied {copied} files into {dest}" + (f"; removed {removed} that their trials no longer have" if removed else "")
          + (f"; {skipped} trials left alone (see the warnings)" if skipped else ""))


if __name__ == "__main__":
    main()
