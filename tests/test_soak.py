"""The soak script's short mode: 12 episodes, 2 env workers SIGKILLed and the parent SIGKILLed once
(then resumed); every episode there once, bit-identical to an undisturbed run's (scripts/soak.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(1200)
def test_soak_short_survives_worker_and_parent_kills(tmp_path):
    out = tmp_path / "soak"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--short", "--out", str(out)],
                          capture_output=True, text=True, timeout=1150, cwd=ROOT)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    report = json.loads((out / "soak.json").read_text())
    assert report["passed"] and report["failures"] == []
    assert report["kills_survived"] == {"worker": 2, "parent": 1}
    assert report["restarts"] == 2 and report["restart_signals"] == [9, 9]
    assert report["episodes_lost"] == 0 and report["duplicates"] == 0 and report["mismatched"] == []
    assert report["temp_files"] == [] and report["dataset_build"] == "ok"
