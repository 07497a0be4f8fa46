"""results/grid.py: --status on trial folders whose answers are known, and how a trial pins its binary.

    python -m pytest results/tests
"""

from __future__ import annotations

import csv
import fcntl
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import grid  # noqa: E402


def write_progress(folder: Path, warmup: int, rows: list[tuple[int, float, float | None]]) -> None:
    folder.mkdir(parents=True)
    (folder / "config.toml").write_text(f"[train]\nwarmup_steps = {warmup}\n")
    with (folder / "progress.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "wall_clock_s", "eval_return"])
        for step, wall, ret in rows:
            w.writerow([step, f"{wall:.3f}", "" if ret is None else ret])


def fake_binary(tmp_path: Path, body: str) -> Path:
    """A stand-in for the hopper binary: a shell script that answers --help, then runs `body`
    (its $2 is the trial's --out)."""
    fake = tmp_path / "hopper"
    fake.write_text(f'#!/bin/sh\n[ "$1" = "--help" ] && exit 0\n{body}')
    fake.chmod(0o755)
    return fake


def worker(fake: Path, root: Path, seeds: str) -> list[str]:
    """A grid worker's command over TD3's trials on `seeds`, 1000 steps each, on `fake`."""
    return [sys.executable, str(Path(grid.__file__)), "--via", "binary", "--binary", str(fake), "--root", str(root),
            "--algos", "td3", "--seeds", seeds, "--steps", "1000"]


def test_status_of_a_stopped_trial_leaves_the_warm_up_out_of_its_pace(tmp_path):
    # Warm-up to 10k at 1000 steps/s, then 10 steps/s: a window reaching into the warm-up would
    # give a pace far above 10.
    rows = [(s, s / 1000, None) for s in range(1000, 10_001, 1000)]
    rows += [(s, 10 + (s - 10_000) / 10, None) for s in range(11_000, 15_001, 1000)]
    rows[-1] = (15_000, rows[-1][1], 250.0)
    rows[11] = (12_000, rows[11][1], 400.0)
    out = tmp_path / "Hopper-v5" / "gac-fast-s0"
    write_progress(out, 10_000, rows)
    s = grid.trial_status(out, steps=20_000)
    assert s["state"] == "stopped"
    assert s["step"] == 15_000
    assert s["last_eval"] == (15_000, 250.0)
    assert s["best_eval"] == (12_000, 400.0)
    assert s["steps_per_s"] == pytest.approx(10.0)
    assert s["hours_left"] == pytest.approx(5_000 / 10 / 3600)


def test_status_names_running_finished_and_not_started(tmp_path):
    out = tmp_path / "Hopper-v5" / "td3-fast-s1"
    write_progress(out, 0, [(1000, 10.0, None), (2000, 20.0, 50.0)])
    with open(out / "LOCK", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert grid.trial_status(out, steps=2000)["state"] == "running"
    # The lock went with its holder; a DONE file at the budget makes it finished, with no time left.
    (out / "DONE").write_text("2000\n")
    s = grid.trial_status(out, steps=2000)
    assert s["state"] == "finished" and s["hours_left"] is None
    # A DONE from a shorter stage of the grid does not finish a longer one.
    assert grid.trial_status(out, steps=1_000_000)["state"] == "stopped"
    missing = grid.trial_status(tmp_path / "Hopper-v5" / "sac-fast-s9", steps=2000)
    assert missing["state"] == "not started" and missing["step"] == 0 and missing["last_eval"] is None
    # Asking leaves the lock free for a worker.
    with open(out / "LOCK", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_a_new_trial_pins_a_copy_after_bringing_the_default_binary_up_to_date(tmp_path, monkeypatch):
    binary = tmp_path / "hopper"
    binary.write_bytes(b"built from the checkout")
    monkeypatch.setattr(grid, "DEFAULT_BINARY", binary)
    real_run = grid.subprocess.run
    cargo_calls = []

    def run(cmd, *args, **kwargs):
        if cmd[0] == "cargo":
            cargo_calls.append(cmd)
            return grid.subprocess.CompletedProcess(cmd, 0)
        return real_run(cmd, *args, **kwargs)

    monkeypatch.setattr(grid.subprocess, "run", run)
    root = tmp_path / "runs"
    t = dict(root=str(root), binary=str(binary))
    out = root / "Hopper-v5" / "td3-fast-s1"
    out.mkdir(parents=True)
    pinned = Path(grid.pinned_binary(t, out))
    assert cargo_calls == [["cargo", "build", "--release", "--example", "hopper", "--target-dir", str(grid.REPO / "target")]]
    assert pinned.parent == root / "bin" and pinned.read_bytes() == b"built from the checkout"
    fields = dict(line.split("=", 1) for line in (out / "BUILD").read_text().splitlines())
    assert fields["binary"] == str(pinned) and pinned.name == f"hopper-{fields['commit']}"
    # A resume runs the copy it started with, even after the binary was rebuilt, and builds nothing.
    binary.write_bytes(b"built later")
    assert grid.pinned_binary(t, out) == str(pinned) and pinned.read_bytes() == b"built from the checkout"
    assert len(cargo_calls) == 1


def test_a_failed_build_pins_nothing(tmp_path, monkeypatch):
    binary = tmp_path / "hopper"
    binary.write_bytes(b"stale")
    monkeypatch.setattr(grid, "DEFAULT_BINARY", binary)
    real_run = grid.subprocess.run
    monkeypatch.setattr(grid.subprocess, "run", lambda cmd, *a, **k: grid.subprocess.CompletedProcess(cmd, 101)
                        if cmd[0] == "cargo" else real_run(cmd, *a, **k))
    out = tmp_path / "runs" / "Hopper-v5" / "td3-fast-s1"
    out.mkdir(parents=True)
    with pytest.raises(RuntimeError, match="cargo build"):
        grid.pinned_binary(dict(root=str(tmp_path / "runs"), binary=str(binary)), out)
    assert not (out / "BUILD").exists() and not (tmp_path / "runs" / "bin").exists()


def test_a_trial_keeps_its_folder_locked_when_its_worker_is_killed(tmp_path):
    import os
    import signal
    import subprocess
    import time

    # The trial records its pid and sleeps.
    fake = fake_binary(tmp_path, 'echo $$ > "$2/pid"\nexec sleep 30\n')
    root = tmp_path / "runs"
    worker_process = subprocess.Popen(worker(fake, root, "0"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = root / "Hopper-v5" / "td3-fast-s0"
    try:
        for _ in range(100):
            if (out / "pid").exists() and (out / "pid").read_text().strip():
                break
            time.sleep(0.1)
        trial = int((out / "pid").read_text())
        assert grid.is_running(out)
        worker_process.kill()
        worker_process.wait()
        assert grid.is_running(out), "the worker's death freed a folder whose trial still runs"
        os.kill(trial, signal.SIGKILL)
        for _ in range(50):
            if not grid.is_running(out):
                break
            time.sleep(0.1)
        assert not grid.is_running(out)
    finally:
        worker_process.kill()
        if (out / "pid").exists():
            try:
                os.kill(int((out / "pid").read_text()), signal.SIGKILL)
            except (OSError, ValueError):
                pass


def test_a_diverged_trial_ends_there_and_the_worker_goes_on(tmp_path):
    import subprocess

    # Seed 0's agent diverges (the runner's DIVERGED record and exit status 3), seed 1's trains to
    # the end; each start is counted in its folder.
    fake = fake_binary(tmp_path, 'echo start >> "$2/starts"\n'
                       'case "$2" in *-s0) printf \'step = 4321\\nmessage = "the agent diverged"\\n\' > "$2/DIVERGED"; '
                       'exit 3;; esac\nexit 0\n')
    root = tmp_path / "runs"
    cmd = worker(fake, root, "0,1")
    first = subprocess.run(cmd, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    s0, s1 = root / "Hopper-v5" / "td3-fast-s0", root / "Hopper-v5" / "td3-fast-s1"
    assert "'outcome': 'diverged', 'step': 4321" in first.stdout
    assert (s1 / "DONE").read_text() == "1000\n", "the worker stopped at the diverged trial"
    assert not (s0 / "DONE").exists()
    assert grid.trial_status(s0, steps=1000)["state"] == "diverged at 4,321"
    # Run again: the diverged trial is not started a second time.
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 0 and "0 to run" in again.stdout, again.stdout
    assert (s0 / "starts").read_text() == "start\n" and (s1 / "starts").read_text() == "start\n"


def test_any_other_failure_of_the_binary_stops_the_worker(tmp_path):
    import subprocess

    # Status 3 without a DIVERGED record is not a divergence: the worker stops, as on any failure.
    root = tmp_path / "runs"
    run = subprocess.run(worker(fake_binary(tmp_path, "exit 3\n"), root, "0,1"), capture_output=True, text=True)
    assert run.returncode != 0 and "exited with status 3" in run.stderr
    assert not (root / "Hopper-v5" / "td3-fast-s1").exists(), "the worker went on after a failure"
