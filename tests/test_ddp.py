"""Data-parallel training is ``nativemem train`` under torchrun: 2 gloo processes on this machine, each
sampling its own rows, ending with identical weights; only rank 0 writes; data.target=expert trains on
the expert labels (the drifted separate DDP loop trained on the executed actions)."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache
from nativemem_rl.collectors.mcap_episodes import write_episode
from nativemem_rl.model.checkpoint import load_checkpoint, weights_hash
from tiny_models import TINY_MODEL, folder_bytes, mount_tmpfs

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"
TORCHRUN = Path(sys.executable).with_name("torchrun")
TASK = "PutBackBlock-v1"


def synthetic_cache(root: Path, *, swap: bool) -> Path:
    """Two 32x32 episodes whose expert labels differ from the executed actions; ``swap``: the same
    episodes with the expert labels as the executed actions (and the actions as the labels)."""
    gen = torch.Generator().manual_seed(0)
    for i in range(2):
        n = 24
        images = torch.randint(0, 256, (n + 1, 3, 32, 32), dtype=torch.uint8, generator=gen)
        state = torch.randn(n + 1, 16, generator=gen)
        executed = torch.rand(n, 4, generator=gen) * 2 - 1
        expert = (executed * 0.3 + 0.5).clamp(-1, 1)  # what the expert would have done there
        action, label = (expert, executed) if swap else (executed, expert)
        flags = torch.zeros(n, 1, dtype=torch.bool)
        last = flags.clone()
        last[-1] = True
        stage = torch.zeros(n, 1, dtype=torch.long)
        td = TensorDict({"observation": {"image": images[:-1], "wrist_image": images[:-1].flip(-1),
                                         "state": state[:-1]},
                         "action": action, "expert": {"action": label}, "stage": stage, "success": flags,
                         "fail": flags, "done": flags, "terminated": flags, "truncated": flags,
                         "next": {"observation": {"image": images[1:], "wrist_image": images[1:].flip(-1),
                                                  "state": state[1:]},
                                  "reward": torch.zeros(n, 1), "stage": stage, "success": last, "fail": flags,
                                  "done": last, "terminated": last, "truncated": flags}}, [n])
        write_episode(root / "demos" / f"episode_{i:06d}.mcap", td,
                      {"task": TASK, "instruction": "put the block back", "control_freq": 20, "episode_index": i})
    build_cache(root / "demos", root / "cache")
    return root / "cache"


def torchrun_train(cache: Path, out: Path, *overrides: str) -> dict:
    """``torchrun --nproc_per_node 2 -m nativemem_rl.cli train`` on gloo; -> rank 0's result line."""
    proc = torchrun_process(cache, out, *overrides)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1, proc.stdout[-2000:]  # rank 0 alone reports
    return json.loads(lines[0])


def torchrun_process(cache: Path, out: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [str(TORCHRUN), "--standalone", "--nproc_per_node", "2", "-m", "nativemem_rl.cli", "train",
           "--config", str(CONFIGS / "stage0.yaml"), *TINY_MODEL, f"data.cache={cache}", f"run.out={out}",
           "data.batch_size=8", "optim.steps=12", "optim.warmup_steps=2", "optim.lr=3e-3", "run.threads=1",
           "run.progress=false", "run.checkpoint_every=6", "run.log_every=1", *overrides]
    env = dict(os.environ, OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=280, env=env)


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    (root / "a" / "demos").mkdir(parents=True)
    (root / "b" / "demos").mkdir(parents=True)
    return synthetic_cache(root / "a", swap=False), synthetic_cache(root / "b", swap=True)


@pytest.fixture(scope="module")
def on_actions(caches, tmp_path_factory):
    """DDP on cache b's executed actions (= cache a's expert labels)."""
    out = tmp_path_factory.mktemp("ddp_b") / "s0"
    return out, torchrun_train(caches[1], out)


@pytest.mark.timeout(300)
def test_torchrun_two_gloo_ranks_train_stage0_and_end_identical(on_actions):
    out, result = on_actions
    assert result["world_size"] == 2 and result["backend"] == "gloo" and result["steps"] == 12
    assert result["rows_per_step"] == 16
    ranks = {r["rank"]: r for r in result["ranks"]}
    assert sorted(ranks) == [0, 1]
    # each rank drew its own shard of rows, yet DDP's gradient averaging kept the weights in step
    assert not set(ranks[0]["first_rows"]) & set(ranks[1]["first_rows"])
    assert ranks[0]["weights_hash"] == ranks[1]["weights_hash"]
    # rank 0 alone wrote the model, checkpoints and logs, and the model is the one both ranks hold
    policy, _, _ = load_checkpoint(out / "model")
    assert weights_hash(policy) == ranks[0]["weights_hash"]
    assert json.loads((out / "result.json").read_text())["rank"] == 0
    assert len((out / "logs" / "stage0" / "scalars" / "loss_action.csv").read_text().splitlines()) == 12
    assert [Path(c).name for c in result["checkpoints"]] == ["step_0000006", "step_0000012"]


@pytest.mark.timeout(300)
def test_ddp_with_target_expert_trains_on_the_expert_labels(caches, on_actions, tmp_path):
    a, b = (EpisodeDataset(c).data for c in caches)
    assert not torch.equal(a.get("action")[:], b.get("action")[:])
    assert torch.equal(a.get(("expert", "action"))[:], b.get("action")[:])
    result = torchrun_train(caches[0], tmp_path / "s0", "data.target=expert")
    # bit-identical to training on those labels as the executed actions: the loss target was the label
    assert result["ranks"][0]["weights_hash"] == on_actions[1]["ranks"][0]["weights_hash"]
    assert result["ranks"][0]["weights_hash"] == result["ranks"][1]["weights_hash"]


def test_without_torchrun_the_error_says_how_to_start_it(monkeypatch):
    from nativemem_rl.train.ddp import init_from_env

    for key in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(RuntimeError, match="torchrun"):
        init_from_env()


def train_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode != 0
    errors = [line for line in proc.stderr.splitlines() if line.startswith("nativemem train: error:")]
    assert len(errors) == 1 and "no space left on the device" in errors[0], proc.stderr[-3000:]
    return errors[0]


@pytest.mark.timeout(300)
def test_ddp_ranks_on_a_full_disk_stop_with_one_line_and_resume_from_the_last_checkpoint(caches, on_actions,
                                                                                           tmp_path):
    """torchrun's two ranks with run.out on a tmpfs. Too small for one checkpoint: rank 0 refuses the first save
    up front, naming its size, and torchrun ends both ranks (rank 1 does not wait forever in the next
    all-reduce). Then with room for that size plus half a checkpoint: step 6 is saved, step 12 refused, step 6
    stays whole, and on a larger disk the same command resumes from it to the weights of an undisturbed run."""
    done, result = on_actions
    disk = tmp_path / "disk"
    disk.mkdir()
    mount_tmpfs(disk, folder_bytes(done) // 2)
    try:
        out = disk / "s0"
        error = train_error(torchrun_process(caches[1], out))
        assert f"for {out / 'checkpoints' / 'step_0000006'} (checkpoint of step 6)" in error
        assert not list((out / "checkpoints").iterdir())
        need = int(re.search(r"it needs ([\d,]+) bytes", error).group(1).replace(",", ""))
        shutil.rmtree(out)
        checkpoint = folder_bytes(done / "checkpoints" / "step_0000006")
        mount_tmpfs(disk, need + checkpoint // 2 + 64 * 1024, remount=True)  # + 64 KB: the logs
        error = train_error(torchrun_process(caches[1], out))
        assert f"for {out / 'checkpoints' / 'step_0000012'} (checkpoint of step 12)" in error
        assert [p.name for p in (out / "checkpoints").iterdir()] == ["step_0000006"] and not (out / "model").exists()
        moved = tmp_path / "s0"
        shutil.copytree(out, moved)
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
    resumed = torchrun_train(caches[1], moved)
    assert Path(resumed["resumed_from"]) == moved / "checkpoints" / "step_0000006"
    assert resumed["ranks"][0]["weights_hash"] == result["ranks"][0]["weights_hash"]
