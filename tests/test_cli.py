"""`make run`'s job end to end: expert episodes, contact sheet, summary."""

import json
import subprocess
import sys

from PIL import Image


def test_quickstart_writes_contact_sheet_and_summary(tmp_path):
    out = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "quickstart", "--episodes", "1",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"][0]["success"] and summary["episodes"][0]["stage"] == 3
    sheet = Image.open(tmp_path / "contact_sheet.png")
    assert sheet.size[0] > 400 and sheet.size[1] > 150
    assert "success rate 1.00" in out.stdout


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "quickstart" in out.stdout
