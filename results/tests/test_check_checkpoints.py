"""results/check_checkpoints.py on safetensors files whose answers are known."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "check_checkpoints.py"


def write_safetensors(path: Path, tensors: dict[str, np.ndarray], step: str) -> None:
    header, blobs, offset = {"__metadata__": {"trainer.step": step}}, [], 0
    for name, x in tensors.items():
        blob = x.tobytes()
        header[name] = {"dtype": {np.float32: "F32", np.float64: "F64", np.uint8: "U8"}[x.dtype.type],
                        "shape": list(x.shape), "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header).encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(blobs))


def test_a_nan_anywhere_is_named_and_fails(tmp_path: Path) -> None:
    sound = tmp_path / "runs" / "Hopper-v5" / "td3-fast-s0" / "checkpoint.safetensors"
    write_safetensors(sound, {"agent.actor.w": np.ones((2, 3), np.float32), "rng": np.arange(4, dtype=np.uint8)}, "5000")
    broken = tmp_path / "runs" / "Hopper-v5" / "gac-fast-s0" / "checkpoint.safetensors"
    write_safetensors(broken, {"agent.critic.w": np.array([1.0, np.nan], np.float32),
                               "agent.critic.m": np.array([np.inf], np.float64),
                               "agent.value.w": np.zeros(3, np.float32)}, "10000")
    run = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "runs")], capture_output=True, text=True)
    assert run.returncode == 1, run.stderr
    lines = run.stdout.splitlines()
    assert f"{broken}: step 10000, 6 floats; NOT FINITE: agent.critic.m, agent.critic.w" in lines
    assert f"{sound}: step 5000, 6 floats; all finite" in lines
    alone = subprocess.run([sys.executable, str(SCRIPT), str(sound)], capture_output=True, text=True)
    assert alone.returncode == 0 and "all finite" in alone.stdout
