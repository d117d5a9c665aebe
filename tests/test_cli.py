"""`make run`'s job end to end: expert demonstrations to MCAP, dataset info, contact sheet."""

import json
import subprocess
import sys

import pytest

from PIL import Image

from nativemem_rl.cli import main
from nativemem_rl.collectors.mcap_episodes import read_episode


def test_quickstart_collects_mcap_demos_and_draws_a_contact_sheet(tmp_path, capsys):
    # in this process and one env process (the installed entry point's exit status is checked below, once;
    # collection with env workers in tests/test_collect.py)
    assert main(["quickstart", "--episodes", "2", "--workers", "1", "--out", str(tmp_path)]) == 0
    stdout = capsys.readouterr().out
    files = sorted((tmp_path / "demos").glob("episode_*.mcap"))
    assert [f.name for f in files] == ["episode_000000.mcap", "episode_000001.mcap"]
    episode, meta = read_episode(files[0])
    assert bool(episode["next", "success"][-1]) and meta["task"] == "PutBackBlock-v1"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["dataset"]["tasks"]["PutBackBlock-v1"]["episodes"] == 2
    sheet = Image.open(tmp_path / "contact_sheet.png")
    assert sheet.size[0] > 400 and sheet.size[1] > 300
    assert "| PutBackBlock-v1 | 2 | 1.00 |" in stdout and "success rate 1.00" in stdout


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    stdout = capsys.readouterr().out
    verbs = ("quickstart", "collect", "dataset", "tasks", "train", "cache-tokens", "pipeline", "eval", "dagger",
             "experiment", "sb3-baseline", "bench", "diag")
    for verb in verbs:
        assert verb in stdout
    for verb in verbs:  # every verb's --help renders (argparse chokes on a stray % in a help text)
        with pytest.raises(SystemExit) as exit_:
            main([verb, "--help"])
        assert exit_.value.code == 0 and "usage" in capsys.readouterr().out, verb


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "nativemem_rl.cli", *args], capture_output=True, text=True,
                          timeout=120)


def test_collect_config_errors_name_the_key_and_the_allowed_values(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("task: PutBackBlock-v1\nepsiodes: 3\nout: x\n")
    out = run_cli("collect", "--config", str(bad))  # the installed entry point's exit status, once
    assert out.returncode == 2 and "unknown key(s) ['epsiodes']" in out.stderr and "'episodes'" in out.stderr

    def error(*args) -> str:  # the rest in this process: each run_cli is a fresh Python, about 8 s here
        assert main(list(args)) == 2
        return capsys.readouterr().err

    bad.write_text("task: PutBackBlock-v1\nepisodes: many\nout: x\n")
    assert "episodes: expected an integer, got str 'many'" in error("collect", "--config", str(bad))
    assert "episodes=0 (must be >= 1)" in error("collect", "--config", "configs/collect/putback_block.yaml",
                                                "--episodes", "0")
    err = error("collect", "--task", "NoSuchTask-v0", "--episodes", "1", "--out", str(tmp_path / "o"))
    assert "unknown task id 'NoSuchTask-v0'" in err and "PutBackBlock-v1" in err
    err = error("collect", "--task", "PutBackBlock-v1", "--episodes", "1", "--out", str(tmp_path / "o"),
                "--policy", "ppo")
    assert "policy='ppo' (must be one of ['expert', 'memory-free', 'random'] or a checkpoint" in err
    assert not (tmp_path / "o").exists()  # nothing collected for a bad command
