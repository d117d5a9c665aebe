"""A full disk, for every writer: MCAP episode, dataset build, q̂ token cache, checkpoint (a save that fails
half-way, then a resume), eval report, and the CLI's one line.

How ENOSPC is produced: every test writes onto a real small filesystem, a tmpfs of 16 kB to 8 MB
mounted for the test (``small_disk``; it needs root or CAP_SYS_ADMIN, and the tests are skipped where no
filesystem can be mounted). A shortage found before writing comes from the disk's real free space; a
write that runs out of space half-way is made by filling the disk (``fill``) from a hook at a chosen
point of the writer (e.g. between the weights and the trainer state of a checkpoint), as another
process filling the disk meanwhile would: the writer then meets the kernel's own ENOSPC. Nothing is
injected into the write path itself.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from tensordict import TensorDict

from nativemem_rl.cli import main
from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache
from nativemem_rl.collectors.folder_lock import LOCK_FILE
from nativemem_rl.collectors.disk import DiskFullError, atomic_file, atomic_folder, free_space, write_bytes
from nativemem_rl.collectors.mcap_episodes import read_episode, write_episode
from tiny_models import TINY_MODEL, mount_tmpfs, one_thread, synthetic_steps, tiny_policy  # noqa: F401  (fixture)

TASK = "PutBackBlock-v1"
CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"


@pytest.fixture
def small_disk(tmp_path):
    """``small_disk(size)``: a folder on a tmpfs of ``size`` bytes, unmounted after the test."""
    mounts = []

    def mount(size: int) -> Path:
        where = tmp_path / f"disk{len(mounts)}"
        where.mkdir()
        mount_tmpfs(where, size)
        mounts.append(where)
        return where

    yield mount
    for where in reversed(mounts):
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(folder: Path, leave: int = 0) -> Path:
    """Take all but ``leave`` bytes of the free space of ``folder``'s filesystem (a real file)."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_RDWR | os.O_CREAT)
    try:
        size = max(0, free_space(folder) - leave) + (os.fstat(fd).st_size)
        if size:
            os.posix_fallocate(fd, 0, size)
    finally:
        os.close(fd)
    return filler


def disk_usage(folder: Path) -> int:
    """The blocks the files of ``folder`` take (what ``du`` counts)."""
    return sum(p.stat().st_blocks * 512 for p in folder.rglob("*") if p.is_file())


def listing(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` and its bytes (but the test's filler and a writer's lock, which holds its pid)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
            and p.name not in ("filler", LOCK_FILE)}


def synthetic_episode(seed: int, n: int = 8) -> TensorDict:
    return synthetic_steps(n, torch.Generator().manual_seed(seed))


def write_demos(folder: Path, count: int, n: int = 8) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        write_episode(folder / f"episode_{i:06d}.mcap", synthetic_episode(i, n),
                      {"task": TASK, "instruction": "put the block back", "control_freq": 20, "episode_index": i})
    return folder


# -- the shared helper ----------------------------------------------------------------------------------
def test_a_file_that_does_not_fit_keeps_the_previous_one_and_names_the_file_and_the_space(small_disk):
    root = small_disk(64 * 1024)
    path = write_bytes(root / "data.bin", b"old")
    with pytest.raises(DiskFullError) as up_front:  # the size is known: refused before anything is written
        write_bytes(path, b"x" * 200_000)
    assert f"{path}" in str(up_front.value) and "needs 200,000 bytes" in str(up_front.value)
    assert "checked before writing" in str(up_front.value) and "previous version is kept" in str(up_front.value)
    assert listing(root) == {"data.bin": b"old"}

    # sizes not known up front; each library's own way of reporting ENOSPC is recognised
    def torch_save(tmp):
        with open(tmp, "wb") as f:
            torch.save(torch.zeros(50_000), f)

    writers = {"plain write": lambda tmp: tmp.write_bytes(b"x" * 200_000),
               "torch.save (a RuntimeError)": torch_save,
               "safetensors (its own error type)": lambda tmp: save_file({"x": torch.zeros(50_000)}, str(tmp))}
    for name, write in writers.items():
        with pytest.raises(DiskFullError, match="the write ran out of space") as late:
            with atomic_file(path, what=name) as tmp:
                write(tmp)
        assert str(late.value).startswith(f"no space left on the device for {path} ({name})")
        assert listing(root) == {"data.bin": b"old"}, name  # no partial file, under any name
    # a folder (a checkpoint): the previous one stays whole
    old = root / "ckpt"
    old.mkdir()
    (old / "a").write_bytes(b"a")
    with pytest.raises(DiskFullError):
        with atomic_folder(old, what="checkpoint") as tmp:
            (tmp / "a").write_bytes(b"new")
            (tmp / "b").write_bytes(b"x" * 200_000)
    assert listing(root) == {"data.bin": b"old", "ckpt/a": b"a"}


# -- MCAP episodes and the collect CLI --------------------------------------------------------------------
def test_an_episode_that_does_not_fit_is_refused_naming_it_and_its_size(small_disk, tmp_path):
    size = write_episode(tmp_path / "episode_000000.mcap", synthetic_episode(1), {"task": TASK}).stat().st_size
    root = small_disk(256 * 1024)
    kept = write_episode(root / "episode_000000.mcap", synthetic_episode(0), {"task": TASK})
    before = listing(root)
    fill(root, leave=size // 2)
    for path in (kept, root / "episode_000001.mcap"):  # over a good file, and a new one
        with pytest.raises(DiskFullError) as err:
            write_episode(path, synthetic_episode(1), {"task": TASK})
        assert f"{path} (episode file): it needs {size:,} bytes" in str(err.value)
        assert "checked before writing" in str(err.value)
        assert listing(root) == before
    assert read_episode(kept)[0]["action"].shape == (8, 4)


@pytest.mark.timeout(300)
def test_collect_on_a_full_disk_is_one_line_naming_the_episode_file(small_disk, tmp_path, monkeypatch, capfd):
    """The real collect CLI (one worker, state observations): the disk fills after the first episode."""
    import nativemem_rl.collectors.collect as collect_module

    root = small_disk(512 * 1024)
    out = root / "demos"
    real = collect_module.write_episode

    def write_then_fill(path, *args, **kwargs):
        if Path(path).name == "episode_000001.mcap":
            fill(root, leave=1024)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(collect_module, "write_episode", write_then_fill)
    (tmp_path / "quiet.yaml").write_text("progress: false\n")
    rc = main(["collect", "--config", str(tmp_path / "quiet.yaml"), "--task", TASK, "--episodes", "3", "--out",
               str(out), "--workers", "1", "--obs-mode", "state"])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert err[0].startswith(f"nativemem collect: error: no space left on the device for {out / 'episode_000001.mcap'}")
    assert "rerun with --resume" in err[0] and "Traceback" not in err[0]
    assert sorted(p.name for p in out.iterdir()) == [".nativemem.lock", "episode_000000.mcap"]
    read_episode(out / "episode_000000.mcap")


# -- the dataset build -------------------------------------------------------------------------------------
def test_a_rebuild_without_room_for_the_new_build_keeps_the_old_cache(small_disk, tmp_path, capfd):
    demos = write_demos(tmp_path / "demos", 3)
    probe = build_cache(demos, tmp_path / "probe")
    root = small_disk(int(disk_usage(tmp_path / "probe") * 1.6))  # room for one build, not for a second beside it
    cache = root / "cache"
    filler = fill(root, leave=8192)  # a first build: no previous version, and no folder left behind
    with pytest.raises(DiskFullError) as err:
        build_cache(demos, cache)
    assert "checked before writing); nothing was written under that name" in str(err.value)
    assert "previous version" not in str(err.value) and sorted(p.name for p in root.iterdir()) == ["filler"]
    filler.unlink()
    build_cache(demos, cache)
    before = listing(root)
    with pytest.raises(DiskFullError) as err:
        build_cache(demos, cache, force=True)
    assert f"{cache} (dataset build): it needs " in str(err.value) and "checked before writing" in str(err.value)
    assert listing(root) == before and sorted(p.name for p in root.iterdir()) == ["cache"]
    assert len(EpisodeDataset(cache)) == probe.steps
    # the CLI: one line, exit 1
    assert main(["dataset", "build", str(demos), "--out", str(cache), "--force"]) == 1
    lines = capfd.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"nativemem dataset: error: no space left on the device for {cache}")
    assert listing(root) == before


BUILD_WITHOUT_THE_CHECK = """
import sys
from nativemem_rl.collectors import dataset
from nativemem_rl.collectors.folder_lock import LOCK_FILE
from nativemem_rl.collectors.disk import DiskFullError
dataset.check_space = lambda *args, **kwargs: None  # as if another process filled the disk after the check
try:
    dataset.build_cache(sys.argv[1], sys.argv[2], force=True)
except DiskFullError as err:
    print(err)
    sys.exit(3)
"""


def test_a_build_whose_space_goes_after_the_check_fails_cleanly_not_with_sigbus(small_disk, tmp_path):
    """The storage is memory-mapped: a write through the map of a sparse file onto a full disk ends the
    process with SIGBUS. The build allocates its files first, so the shortage is a DiskFullError."""
    demos = write_demos(tmp_path / "demos", 3)
    build_cache(demos, tmp_path / "probe")
    root = small_disk(int(disk_usage(tmp_path / "probe") * 1.6))
    cache = root / "cache"
    build_cache(demos, cache)
    before = listing(root)
    done = subprocess.run([sys.executable, "-c", BUILD_WITHOUT_THE_CHECK, str(demos), str(cache)],
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 3, (done.returncode, done.stderr[-2000:])  # -7: SIGBUS
    assert done.stdout.startswith(f"no space left on the device for {cache} (dataset build)")
    assert listing(root) == before and sorted(p.name for p in root.iterdir()) == ["cache"]


# -- the q̂ token cache ----------------------------------------------------------------------------------
def test_a_token_cache_that_does_not_fit_keeps_the_previous_file(small_disk, tmp_path, monkeypatch):
    from nativemem_rl.model.checkpoint import save_checkpoint
    from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
    from nativemem_rl.train import token_cache

    policy = tiny_policy()
    stage1 = save_checkpoint(tmp_path / "stage1", policy, MemoryTokenizer.from_policy(policy))
    demos = write_demos(tmp_path / "demos", 2)
    root = small_disk(1024 * 1024)
    cache = root / "cache"
    build_cache(demos, cache)
    made = token_cache.write_token_cache(stage1, cache)
    before = listing(root)
    need = Path(made["path"]).stat().st_size
    # up front: the size is known before any row is computed
    filler = fill(root, leave=need // 2)
    computed = []
    monkeypatch.setattr(token_cache, "compute_tokens", lambda *a, **k: computed.append(1))
    with pytest.raises(DiskFullError, match="checked before writing") as err:
        token_cache.write_token_cache(stage1, cache, force=True)
    assert f"{made['path']} (q̂ token cache): it needs " in str(err.value) and not computed
    assert listing(root) == before
    # half-way: the disk fills after the check, as safetensors writes the file
    filler.unlink()
    monkeypatch.undo()
    real = token_cache.save_file

    def fill_then_save(*args, **kwargs):
        fill(root, leave=need // 2)
        return real(*args, **kwargs)

    monkeypatch.setattr(token_cache, "save_file", fill_then_save)
    with pytest.raises(DiskFullError, match="the write ran out of space"):
        token_cache.write_token_cache(stage1, cache, force=True)
    assert listing(root) == before
    assert token_cache.read_token_cache(made["path"], cache, expect_hash=made["tokenizer_hash"])[0].shape[0] == 16


# -- checkpoints: a save that fails half-way, then a resume -------------------------------------------------
@pytest.mark.timeout(300)
def test_a_checkpoint_save_that_fails_half_way_keeps_the_previous_one_and_resume_reproduces_the_losses(
        small_disk, tmp_path, monkeypatch):
    """The disk fills between the weights and the trainer state of the step-4 checkpoint."""
    from nativemem_rl.model.checkpoint import load_checkpoint
    from nativemem_rl.train import checkpointing
    from nativemem_rl.train.config import load_train_config
    from nativemem_rl.train.trainer import train

    demos = write_demos(tmp_path / "demos", 2)
    build_cache(demos, tmp_path / "cache")

    def config(out):
        return load_train_config(CONFIGS / "stage0.yaml", [
            *TINY_MODEL, f"data.cache={tmp_path / 'cache'}", "data.batch_size=4", "optim.steps=6",
            "optim.warmup_steps=2", "run.checkpoint_every=2", "run.log_every=1", "run.threads=1",
            "run.progress=false", "run.tensorboard=false", f"run.out={out}"])[0]

    whole = train(config(tmp_path / "whole"))["losses"]
    root = small_disk(8 * 1024 * 1024)
    out = root / "run"
    real = checkpointing.save_checkpoint

    def weights_then_fill(folder, *args, **kwargs):
        written = real(folder, *args, **kwargs)
        if ".step_0000004" in str(folder):  # the weights are in; trainer_state.pt comes next
            fill(root, leave=16 * 1024)
        return written

    monkeypatch.setattr(checkpointing, "save_checkpoint", weights_then_fill)
    with pytest.raises(DiskFullError) as err:
        train(config(out))
    assert str(err.value).startswith(f"no space left on the device for {out / 'checkpoints' / 'step_0000004'} "
                                     "(checkpoint of step 4): it needs ")
    assert "the write ran out of space" in str(err.value)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_0000002"]  # no half-written one
    assert checkpointing.latest_checkpoint(out).name == "step_0000002"
    load_checkpoint(out / "checkpoints" / "step_0000002")  # its files' SHA-256 are checked on load
    assert checkpointing.load_trainer_state(out / "checkpoints" / "step_0000002")["step"] == 2
    monkeypatch.undo()
    (root / "filler").unlink()
    resumed = train(config(out))
    assert resumed["resumed_from"].endswith("step_0000002") and resumed["losses"] == whole  # bit-identical
    # the finished model: a new run into the folder fills the disk as it writes out/model; the old one stays
    model = listing(out / "model")
    again = config(out)
    again.run.resume = False

    def fill_at_the_model(folder, *args, **kwargs):
        if ".model.tmp" in str(folder):
            fill(root, leave=16 * 1024)
        return real(folder, *args, **kwargs)

    monkeypatch.setattr(checkpointing, "save_checkpoint", fill_at_the_model)
    with pytest.raises(DiskFullError, match=f"for {out / 'model'} \\(the finished model\\)"):
        train(again)
    assert listing(out / "model") == model and checkpointing.completed_model(out)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".model")]


# -- the eval report --------------------------------------------------------------------------------------
def report(success: bool) -> dict:
    from nativemem_rl.eval.report import summarize

    records = [{"episode_index": i, "seed": i, "success": success, "stage": 2 if success else 0, "length": 30,
                "failure": None if success else "timeout", "failure_detail": None, "stuck_steps": 0}
               for i in range(4)]
    return {**summarize(records, 2, [0.01]), "task": TASK, "policy": "expert", "seed": 0, "num_envs": 1,
            "query_every": 1, "env_steps_per_s": 0, "heldout": {"checked": False}, "episode_records": records}


def test_an_eval_report_that_does_not_fit_leaves_the_whole_previous_report(small_disk, monkeypatch):
    from nativemem_rl.eval import report as report_module

    root = small_disk(1024 * 1024)
    out = root / "eval"
    report_module.write_report(report(True), [], out)
    before = listing(root)
    assert sorted(before) == ["eval/eval.json", "eval/eval.md", "eval/eval.png"]
    filler = fill(root, leave=2048)  # up front: less than the text files and a figure
    with pytest.raises(DiskFullError, match="checked before writing"):
        report_module.write_report(report(False), [], out)
    assert listing(root) == before
    filler.unlink()
    real = report_module.plot_report

    def fill_then_plot(*args):  # eval.json and eval.md are written by now: the figure meets a full disk
        fill(root, leave=0)
        return real(*args)

    monkeypatch.setattr(report_module, "plot_report", fill_then_plot)
    with pytest.raises(DiskFullError, match="the write ran out of space") as err:
        report_module.write_report(report(False), [], out)
    assert str(err.value).startswith(f"no space left on the device for {out / 'eval.json'} (eval report)")
    assert listing(root) == before  # not a new eval.json beside an old figure


def test_the_cli_reports_the_os_enospc_of_any_other_writer_in_one_line(small_disk, capfd, monkeypatch):
    """A writer outside the helper (e.g. TorchRL's CSV logger appending a row) meets the OS's own ENOSPC: one
    line and no traceback at the CLI (a stand-in verb writes onto the full disk; the parser is the only thing
    replaced). The OS names no file for a failed write(), so neither can the line."""
    root = small_disk(16 * 1024)
    fill(root)

    def verb(args):
        (root / "log.csv").write_text("x" * 10_000)

    class Parser:
        def parse_args(self, argv):
            return argparse.Namespace(command=argv[0], func=verb)

    monkeypatch.setattr("nativemem_rl.cli.build_parser", Parser)
    assert main(["train"]) == 1
    lines = capfd.readouterr().err.strip().splitlines()
    assert lines == ["nativemem train: error: no space left on the device (No space left on device); the last "
                     "complete checkpoint is kept: free space, then rerun the same command to resume"]


def test_a_video_that_does_not_fit_keeps_the_previous_one(small_disk):
    from nativemem_rl.collectors.video import write_video

    root = small_disk(256 * 1024)
    frames = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    path = write_video(root / "videos" / "episode_000000.mp4", frames, fps=20)
    before = listing(root)
    fill(root, leave=0)
    with pytest.raises(DiskFullError, match=f"for {path} \\(video\\): it needs more than"):
        write_video(path, frames.flip(0), fps=20)
    assert listing(root) == before


def test_run_summaries_that_do_not_fit_keep_the_previous_file(small_disk):
    """The run summaries (a results page's generated section, the trainer's CSV log cut back on resume) go
    through the same helper: a full disk names the file and leaves the previous version whole."""
    from nativemem_rl.eval.experiment import write_marked_section
    from nativemem_rl.train.hooks import Loggers

    root = small_disk(256 * 1024)
    results = root / "RESULTS.md"
    results.write_text("# hand-written\n")
    write_marked_section(results, "nativemem experiment ours", "| task | success |\n| a | 1/2 |")
    logs = Loggers(root / "logs", "stage0", tensorboard=False)
    logs.csv_dir.mkdir(parents=True, exist_ok=True)
    csv = logs.csv_dir / "loss.csv"
    csv.write_text("".join(f"{step},0.5\n" for step in range(0, 4000, 10)))
    before = listing(root)
    fill(root, leave=0)
    with pytest.raises(DiskFullError, match=f"for {results}: it needs"):
        write_marked_section(results, "nativemem experiment ours", "| task | success |\n| a | 2/2 |" * 100)
    with pytest.raises(DiskFullError, match=f"for {csv}: it needs"):
        logs.truncate_after(2000)
    (root / "filler").unlink()
    assert listing(root) == before


def test_the_set_up_stops_before_pip_when_the_disk_is_too_small_for_the_venv(small_disk):
    """``scripts/bootstrap.sh`` on a checkout whose disk has less than the fresh ``.venv``'s 4 GiB: one message
    naming the folder and the need, exit 1, and no half-made ``.venv`` (pip would fail halfway with ENOSPC)."""
    checkout = small_disk(8 * 1024 * 1024)
    (checkout / "scripts").mkdir()
    script = Path(__file__).resolve().parents[1] / "scripts" / "bootstrap.sh"
    (checkout / "scripts" / "bootstrap.sh").write_text(script.read_text())
    (checkout / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    done = subprocess.run(["bash", "scripts/bootstrap.sh"], cwd=checkout, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1, done.stdout + done.stderr
    assert f"free on the disk holding {checkout}; the .venv needs about 4 GiB" in done.stderr
    assert not (checkout / ".venv" / ".nativemem-installed").exists()
    assert not (checkout / ".venv" / "bin" / "pip").exists()
