"""Stage 0 training under torchrun with DistributedDataParallel: 2 gloo processes on this machine, each
sampling its own rows, ending with identical weights; only rank 0 writes the model."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nativemem_rl.checkpoint import load_checkpoint, weights_hash
from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import build_cache
from nativemem_rl.pipeline import TINY_MODEL

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"
TORCHRUN = Path(sys.executable).with_name("torchrun")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    result = collect(CollectConfig(task="PutBackBlock-v1", episodes=2, out=str(root / "demos"), obs_mode="rgb",
                                   image_size=32, workers=1, progress=False))
    assert result.successes == 2
    build_cache(root / "demos", root / "cache")
    return root / "cache"


@pytest.mark.timeout(300)
def test_torchrun_two_gloo_ranks_train_stage0_and_end_identical(cache, tmp_path):
    out = tmp_path / "s0"
    cmd = [str(TORCHRUN), "--standalone", "--nproc_per_node", "2", "-m", "nativemem_rl.ddp",
           "--config", str(CONFIGS / "stage0.yaml"), *TINY_MODEL, f"data.cache={cache}", f"run.out={out}",
           "data.batch_size=8", "optim.steps=12", "optim.warmup_steps=2", "optim.lr=3e-3", "run.threads=1",
           "run.progress=false"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = {}
    for line in proc.stdout.splitlines():
        if line.startswith("ddp rank "):
            summary = json.loads(line.split(": ", 1)[1])
            ranks[summary["rank"]] = summary
    assert sorted(ranks) == [0, 1], proc.stdout[-2000:]
    assert all(r["world_size"] == 2 and r["backend"] == "gloo" and r["steps"] == 12 for r in ranks.values())
    # each rank drew its own shard of rows, yet DDP's gradient averaging kept the weights in step
    assert ranks[0]["first_rows"] != ranks[1]["first_rows"]
    assert ranks[0]["weights_hash"] == ranks[1]["weights_hash"]
    assert ranks[0]["loss_last"] < ranks[0]["loss_first"]
    # rank 0 alone wrote the model, and it is the trained one both ranks hold
    policy, _, meta = load_checkpoint(out / "model")
    assert weights_hash(policy) == ranks[0]["weights_hash"] and meta["extra"]["ddp_world_size"] == 2
    assert json.loads((out / "result.json").read_text())["rank"] == 0
    assert len((out / "logs" / "ddp_stage0.csv").read_text().splitlines()) == 12


def test_without_torchrun_the_error_says_how_to_start_it(monkeypatch):
    from nativemem_rl.ddp import init_from_env

    for key in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(RuntimeError, match="torchrun"):
        init_from_env()
