"""results/export_logs.py: copies a grid's logs into the repository without losing a lost run's."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "export_logs.py"


def progress(folder: Path, last: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rows = "".join(f"{step},{step / 100}\n" for step in range(1000, last + 1, 1000))
    (folder / "progress.csv").write_text("step,wall_clock_s\n" + rows)


def test_a_copy_further_than_its_trial_is_left_alone(tmp_path: Path) -> None:
    root, dest = tmp_path / "runs", tmp_path / "grid1m"
    progress(root / "Hopper-v5" / "gac-fast-s0", 2000)  # restarted after its checkpoints were lost
    progress(root / "Hopper-v5" / "td3-fast-s0", 3000)
    progress(dest / "Hopper-v5" / "gac-fast-s0", 5000)  # the lost run's copy, not yet moved aside
    progress(dest / "Hopper-v5" / "td3-fast-s0", 1000)
    progress(dest / "Hopper-v5" / "sac-fast-s2" / "lost-1", 4000)
    done = subprocess.run([sys.executable, str(SCRIPT), str(root), str(dest)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "gac-fast-s0 is at step 5,000, further than its trial" in done.stderr
    assert "1 trials left alone" in done.stdout
    lines = lambda p: len((p / "progress.csv").read_text().splitlines())  # noqa: E731
    assert lines(dest / "Hopper-v5" / "gac-fast-s0") == 6, "the lost run's log is kept"
    assert lines(dest / "Hopper-v5" / "td3-fast-s0") == 4, "a trial further along is copied"
    assert lines(dest / "Hopper-v5" / "sac-fast-s2" / "lost-1") == 5, "lost-<n> folders are never touched"


def test_a_record_its_trial_no_longer_has_is_removed_from_the_copy(tmp_path: Path) -> None:
    root, dest = tmp_path / "runs", tmp_path / "grid1m"
    progress(root / "Hopper-v5" / "td3-fast-s0", 3000)  # started afresh: its old DIVERGED removed
    progress(root / "Hopper-v5" / "td3-fast-s1", 3000)
    (root / "Hopper-v5" / "td3-fast-s1" / "DIVERGED").write_text("step = 2500\n")
    progress(dest / "Hopper-v5" / "td3-fast-s0", 1000)
    (dest / "Hopper-v5" / "td3-fast-s0" / "DIVERGED").write_text("step = 900\n")
    done = subprocess.run([sys.executable, str(SCRIPT), str(root), str(dest)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert not (dest / "Hopper-v5" / "td3-fast-s0" / "DIVERGED").exists()
    assert (dest / "Hopper-v5" / "td3-fast-s1" / "DIVERGED").read_text() == "step = 2500\n"
    assert "removed 1 that their trials no longer have" in done.stdout
