"""scripts/gpu_check.sh on a CPU machine: it refuses (exit 2) and, in a dry run, every step's command line parses."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for machines without CUDA")
def test_without_cuda_it_exits_2_naming_the_reason(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NATIVEMEM_GPU_CHECK_DRY"}
    done = subprocess.run([str(ROOT / "scripts" / "gpu_check.sh"), str(tmp_path)], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and "no CUDA device: " in done.stderr
    assert not (tmp_path / "gpu_check.json").exists()


def test_dry_run_checks_every_steps_command_line(tmp_path):
    done = subprocess.run([str(ROOT / "scripts" / "gpu_check.sh"), str(tmp_path)], capture_output=True, text=True,
                          env={**os.environ, "NATIVEMEM_GPU_CHECK_DRY": "1"}, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["dry"] and report["passed"]
    names = [s["name"] for s in report["steps"]]
    assert names == ["env", "collect", "dataset_build", "train_stage0", "train_stage1", "cache_tokens",
                     "train_stage2", "eval", "latency"]
    commands = {s["name"]: s["command"] for s in report["steps"]}
    assert all("run.device=cuda" in commands[f"train_stage{i}"] for i in range(3))
    assert "--device cuda" in commands["latency"] and " --episodes 1 " in commands["eval"]
