#!/usr/bin/env python3
"""Looks for NaN or infinity in trials' checkpoints: every float tensor (weights, target networks,
optimiser moments, the replay buffer) of each safetensors file given or found under a grid root.

    python results/check_checkpoints.py /work/grid/runs          # every trial's checkpoint and best
    python results/check_checkpoints.py run/checkpoint.safetensors

Binaries built before 2026-12-22 (up to 7efa74f) neither stop on a diverged agent nor can show
one in their actions (tanh turned NaN into -1); this reads what they saved. Read-only; a file a
trial is replacing is safe to read (checkpoints are written to a temporary file and renamed).
Exit status 1 if any tensor is not finite.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np

DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16}


def non_finite_tensors(path: Path) -> tuple[str, int, list[str]]:
    """The file's trainer step (its metadata), how many floats it holds, and the names of the
    tensors with a NaN or an infinity."""
    with path.open("rb") as f:
        size = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(size))
        data = f.read()
    bad, count = [], 0
    for name, info in header.items():
        if name == "__metadata__" or info["dtype"] not in DTYPES:
            continue
        start, end = info["data_offsets"]
        values = np.frombuffer(data[start:end], dtype=DTYPES[info["dtype"]])
        count += values.size
        if not np.isfinite(values).all():
            bad.append(name)
    return header.get("__metadata__", {}).get("trainer.step", "?"), count, sorted(bad)


def main() -> int:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    files = []
    for arg in map(Path, sys.argv[1:]):
        files += sorted(arg.glob("*/*/*.safetensors")) if arg.is_dir() else [arg]
    if not files:
        sys.exit(f"no safetensors files in {' '.join(sys.argv[1:])}")
    failed = False
    for path in files:
        step, count, bad = non_finite_tensors(path)
        failed |= bool(bad)
        print(f"{path}: step {step}, {count:,} floats; " + (f"NOT FINITE: {', '.join(bad)}" if bad else "all finite"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
