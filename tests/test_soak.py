"""The soak script's short mode (scripts/soak.py --short): a 2-worker collection of 6 episodes in which one
env worker is SIGKILLed; every episode is there once, byte-identical to an undisturbed run's, the restart
is counted (signal 9, the killed pid) in the collect summary JSON, and ``dataset build`` takes them all.
The full soak (200 episodes, 5 worker kills, a parent kill, a full disk) and its figures: docs/RELIABILITY.md."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(900)
def test_soak_short_survives_a_worker_kill_with_the_set_intact(tmp_path):
    out = tmp_path / "soak"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--short", "--out", str(out)],
                          capture_output=True, text=True, timeout=850, cwd=ROOT)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    report = json.loads((out / "soak.json").read_text())
    assert report["passed"] and report["failures"] == []
    assert report["kills_survived"] == {"worker": 1, "parent": 0}
    assert report["restarts"] == report["restarts_in_summaries"] == 1 and report["restart_signals"] == [9]
    assert report["episodes_lost"] == 0 and report["duplicates"] == 0 and report["byte_identical"] == 6
    assert report["temp_files"] == [] and report["unexpected_files"] == []
    assert report["dataset_build"] == "ok" and report["dataset_episodes"] == 6
