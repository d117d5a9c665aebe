"""`make run`'s job end to end: expert demonstrations to MCAP, dataset info, contact sheet."""

import json
import subprocess
import sys

from PIL import Image

from nativemem_rl.collectors.mcap_episodes import read_episode


def test_quickstart_collects_mcap_demos_and_draws_a_contact_sheet(tmp_path):
    out = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "quickstart", "--episodes", "2",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    files = sorted((tmp_path / "demos").glob("episode_*.mcap"))
    assert [f.name for f in files] == ["episode_000000.mcap", "episode_000001.mcap"]
    episode, meta = read_episode(files[0])
    assert bool(episode["next", "success"][-1]) and meta["task"] == "PutBackBlock-v1"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["dataset"]["tasks"]["PutBackBlock-v1"]["episodes"] == 2
    sheet = Image.open(tmp_path / "contact_sheet.png")
    assert sheet.size[0] > 400 and sheet.size[1] > 300
    assert "| PutBackBlock-v1 | 2 | 1.00 |" in out.stdout and "success rate 1.00" in out.stdout


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for verb in ("quickstart", "collect", "dataset"):
        assert verb in out.stdout
    for verb in (["collect", "--help"], ["dataset", "--help"]):
        sub = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", *verb], capture_output=True, text=True)
        assert sub.returncode == 0 and "usage" in sub.stdout
