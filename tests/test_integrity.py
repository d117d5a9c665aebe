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
