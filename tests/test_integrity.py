"""Integrity under concurrent writers, damaged files and reruns: folder locks, checkpoint checksums,
deterministic episode files, pipeline reruns, dataset info validation, one-line user errors."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nativemem_rl.cli import main
from nativemem_rl.collectors.folder_lock import LOCK_FILE, FolderInUseError, lock_folder

ROOT = Path(__file__).resolve().parents[1]
TASK = "PutBackBlock-v1"

HOLD = ("import sys, time; from nativemem_rl.collectors.folder_lock import lock_folder; "
        "lock = lock_folder(sys.argv[1], 'test holder'); print('locked', flush=True); time.sleep(120)")


def _holder(folder: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_writer_into_a_held_folder_refuses_naming_the_pid_and_a_dead_holder_is_taken_over(
        tmp_path, capsys):
    folder, src = tmp_path / "held", tmp_path / "src"
    src.mkdir()
    (src / "episode_000000.mcap").write_bytes(b"never read: the lock refuses first")
    holder = _holder(folder)
    try:
        commands = {"collect": ["collect", "--task", TASK, "--episodes", "1", "--out", str(folder)],
                    "dataset": ["dataset", "build", str(src), "--out", str(folder)],
                    "train": ["train", "--config", str(ROOT / "configs/train/stage0.yaml"), f"run.out={folder}",
                              f"data.cache={tmp_path / 'no_cache'}"]}
        for name, argv in commands.items():
            capsys.readouterr()
            assert main(argv) == 2, name
            err = capsys.readouterr().err
            assert f"in use by process {holder.pid} (test holder)" in err and len(err.splitlines()) == 1, (name, err)
        assert not list(folder.glob("episode_*")) and not (folder / "manifest.json").exists()
    finally:
        holder.kill()
        holder.wait()
    with lock_folder(folder, "after"):  # the dead holder's lock is taken over
        assert (folder / LOCK_FILE).read_text().startswith(f"process {os.getpid()} (after)")
        assert lock_folder(folder, "nested") is not None  # this process may hold it again
    again = _holder(folder)  # released: another process takes it
    try:
        with pytest.raises(FolderInUseError, match=str(again.pid)):
            lock_folder(folder, "third")
    finally:
        again.kill()
        again.wait()


def test_flipped_bytes_in_the_weights_are_an_error_naming_the_file_and_an_old_checkpoint_still_loads(tmp_path):
    import json
    import warnings

    from safetensors.torch import load_file

    from nativemem_rl.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from tiny_models import tiny_policy

    folder = save_checkpoint(tmp_path / "ckpt", tiny_policy())
    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 256] = bytes(b ^ 0xFF for b in data[middle:middle + 256])
    weights.write_bytes(bytes(data))
    load_file(str(weights))  # safetensors alone reads the damaged file without complaint
    with pytest.raises(CheckpointError, match=r"model\.safetensors is damaged or was altered"):
        load_checkpoint(folder)
    vocab = folder / "vocabulary.json"
    save_checkpoint(folder, tiny_policy())
    vocab.write_text(vocab.read_text().replace("red", "rod"))
    with pytest.raises(CheckpointError, match=r"vocabulary\.json is damaged"):
        load_checkpoint(folder)
    save_checkpoint(folder, tiny_policy())
    meta = json.loads((folder / "config.json").read_text())
    del meta["sha256"]  # as written before checksums were recorded
    (folder / "config.json").write_text(json.dumps(meta))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_checkpoint(folder)
    assert any("records no checksums" in str(w.message) for w in caught)


COLLECT_SAME = ("import sys; from nativemem_rl.collectors.collect import CollectConfig, collect; "
                "collect(CollectConfig(task='PutBackBlock-v1', episodes=2, out=sys.argv[1], image_size=32, "
                "progress=False, task_kwargs={'max_episode_steps': 6}))")


def test_the_same_episodes_collected_twice_are_byte_identical_files(tmp_path):
    # two processes: a protobuf map's order follows the process's string hashing, which differs per process
    for run in ("a", "b"):
        subprocess.run([sys.executable, "-c", COLLECT_SAME, str(tmp_path / run)], check=True, timeout=300)
    names = sorted(p.name for p in (tmp_path / "a").glob("episode_*.mcap"))
    assert names == ["episode_000000.mcap", "episode_000001.mcap"]
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_a_pipeline_rerun_with_other_settings_is_refused_naming_the_key_and_restart_from_trains_anew(
        tiny_run, tmp_path, capsys, monkeypatch):
    import json
    import shutil

    from nativemem_rl.eval import pipeline
    from nativemem_rl.train.checkpointing import completed_model

    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)  # a moved run folder is still a finished run
    kept = [out / "pipeline.json", out / "stage0" / "model" / "model.safetensors",
            out / "stage2" / "model" / "model.safetensors"]
    before = {p: p.read_bytes() for p in kept}
    argv = ["pipeline", "--task", TASK, "--preset", "tiny", "--out", str(out), "--no-progress"]
    capsys.readouterr()
    assert main(argv + ["model.width=64", "optim.lr=1e-2"]) == 2
    err = capsys.readouterr().err
    assert "stage0 was trained with other settings: model.width (was 32, now 64)" in err, err
    assert "--restart-from stage0" in err and len(err.splitlines()) == 1
    assert main(argv + ["--restart-from", "stage2", "optim.lr=1e-2"]) == 2  # stage 0 and 1 are kept: still refused
    assert "optim.lr (was 0.003, now 0.01)" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in kept} == before and not list(out.glob("stage*.replaced-*"))
    load_preset = pipeline.load_preset

    def stage2_changed(name):  # the tiny preset with other stage 2 settings only
        preset = load_preset(name)
        return {**preset, "stages": {**preset["stages"], 2: ["optim.steps=6", "memory.capacity=6"]}}
    monkeypatch.setattr(pipeline, "load_preset", stage2_changed)
    assert main(argv) == 2
    assert "stage2 was trained with other settings: optim.steps (was 20, now 6)" in capsys.readouterr().err
    assert main(argv + ["--restart-from", "stage2"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {s["step"]: s["skipped"] for s in report["steps"]} == {
        "collect": True, "dataset": True, "stage0": True, "stage1": True, "cache-tokens": True, "stage2": False}
    assert completed_model(out / "stage2") and json.loads((out / "stage2" / "result.json").read_text())["steps"] == 6
    old = out / "stage2.replaced-1" / "model" / "model.safetensors"  # the old stage 2, kept, not deleted
    assert old.read_bytes() == before[kept[2]]
    assert (out / "stage0" / "model" / "model.safetensors").read_bytes() == before[kept[1]]


def _env_error(**kwargs):
    from nativemem_rl.envs import make_env

    make_env(TASK, **kwargs)


def _wrong_action_shape():
    import torch

    from nativemem_rl.envs import make_env

    env = make_env(TASK, obs_mode="state", seed=0)
    try:
        td = env.reset()
        td["action"] = torch.zeros(1, 3)
        env.step(td)
    finally:
        env.close()


BAD_YAML = "task: PutBackBlock-v1\nepisodes: [1, 2\n"


@pytest.mark.parametrize("case,expected", [
    ("image_size=0", "image_size=0: must be a positive integer"),
    ("image_size=64.5", "image_size=64.5: must be a positive integer"),
    ("views=base", "views='base' is a string; give a list of views"),
    ("action shape", "action of shape [1, 3]; this env takes [1, 4]"),
    ("train bad.yaml", "bad.yaml: not valid YAML ("),
    ("collect bad.yaml", "bad.yaml: not valid YAML ("),
    ("train override", "override 'optim.lr=[': the value is not valid YAML"),
    ("collect --out /sys", "cannot create the folder /sys/nativemem_test/demos: Operation not permitted"),
    ("collect --episodes 1e14", "collect at most 4294967296 episodes"),
    ("dataset info FILE", "is a file; give the folder of episode_*.mcap files"),
])
def test_bad_values_are_one_clear_line_naming_the_value(case, expected, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(BAD_YAML)
    afile = tmp_path / "notes.txt"
    afile.write_text("x")
    api = {"image_size=0": lambda: _env_error(image_size=0), "image_size=64.5": lambda: _env_error(image_size=64.5),
           "views=base": lambda: _env_error(views="base"), "action shape": _wrong_action_shape}
    cli = {"train bad.yaml": ["train", "--config", str(bad)],
           "collect bad.yaml": ["collect", "--config", str(bad)],
           "train override": ["train", "--config", str(ROOT / "configs/train/stage0.yaml"), "optim.lr=["],
           "collect --out /sys": ["collect", "--task", TASK, "--episodes", "1", "--out", "/sys/nativemem_test/demos"],
           "collect --episodes 1e14": ["collect", "--task", TASK, "--episodes", str(10 ** 14), "--out",
                                       str(tmp_path / "demos")],
           "dataset info FILE": ["dataset", "info", str(afile)]}
    if case in api:
        with pytest.raises(ValueError) as err:
            api[case]()
        message = str(err.value)
    else:
        capsys.readouterr()
        assert main(cli[case]) == 2
        message = capsys.readouterr().err
        assert len(message.strip().splitlines()) == 1 and "Traceback" not in message, message
    assert expected in message, message
    assert "<=" not in message or "-" not in message.split("<=")[-1][:3], message  # no negative seed advised


def test_ctrl_c_during_collect_ends_with_one_line_and_keeps_complete_files(tmp_path):
    from nativemem_rl.collectors.mcap_episodes import read_metadata

    out, cfg = tmp_path / "demos", tmp_path / "collect.yaml"
    cfg.write_text(f"task: {TASK}\nepisodes: 40\nworkers: 2\nimage_size: 32\nprogress: false\n"
                   "task_kwargs: {max_episode_steps: 10}\n")
    proc = subprocess.Popen([sys.executable, "-m", "nativemem_rl.cli", "collect", "--config", str(cfg), "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # its own process group, as a terminal's Ctrl-C reaches it
    deadline = time.monotonic() + 600
    while not list(out.glob("episode_*.mcap")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    began = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)  # the parent and its env workers, as Ctrl-C does
    stdout, stderr = proc.communicate(timeout=60)
    seconds = time.monotonic() - began
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr
    assert seconds < 45, seconds  # measured 9.5-25 s on the loaded 2-core machine; the goal is a few seconds
    # the resource tracker (its own process) still notes the ended workers' semaphores, which it then frees
    lines = [line for line in stderr.splitlines() if line.strip() and "resource_tracker" not in line
             and "warnings.warn(" not in line]
    assert len(lines) == 1 and "interrupted" in lines[0] and "--resume" in lines[0], stderr
    assert seconds < 45, seconds  # measured 9.5-25 s on the loaded 2-core machine; the goal is a few seconds
    files = sorted(out.glob("episode_*.mcap"))
    assert files and not list(out.glob(".*.tmp")) and f"the {len(files)} complete episode file(s)" in lines[0]
    for path in files:
        read_metadata(path)
