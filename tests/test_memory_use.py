"""The memory-use diagnostic (``nativemem diag memory``) on the session's tiny PutBackBlock pipeline run: its
cache of rendered noisy-expert episodes and its stage 2 checkpoint."""

from __future__ import annotations

import pytest
import torch

from nativemem_rl.cli import main
from nativemem_rl.model.checkpoint import load_checkpoint, read_meta, save_checkpoint
from nativemem_rl.tools.memory_use import memory_use

TASK = "PutBackBlock-v1"


def test_the_memory_diagnostic_tells_a_policy_that_reads_its_memory_from_one_that_only_sees_it_there(
        tiny_run, tmp_path):
    stage2 = tiny_run / "stage2" / "model"
    reads = memory_use(str(stage2), str(tiny_run / "cache"), task=TASK, rows=24)
    policy, tokenizer, _ = load_checkpoint(stage2)
    with torch.no_grad():  # W_mem = 0: every memory token is b_mem, the view and the step, whatever the frames
        policy.w_mem.weight.zero_()
        policy.w_mem.bias.zero_()
    save_checkpoint(tmp_path / "blind", policy, tokenizer, extra=read_meta(stage2)["extra"])
    blind = memory_use(str(tmp_path / "blind"), str(tiny_run / "cache"), task=TASK, rows=24)
    assert reads["rows"] == blind["rows"] == 24
    assert reads["relative_change"] > 0.0 and blind["relative_change"] == 0.0
    assert blind["error_own"] == blind["error_other"]
    assert blind["relative_change_none"] > 0.0  # the memory tokens are still there, only their content is gone


def test_the_memory_diagnostic_refuses_what_it_cannot_swap(tiny_run, tmp_path):
    cache = str(tiny_run / "cache")
    with pytest.raises(ValueError, match="memory-free checkpoint"):
        memory_use(str(tiny_run / "stage0" / "model"), cache)
    with pytest.raises(ValueError, match="--task PickCube-v1.*has no episodes of it"):
        memory_use(str(tiny_run / "stage2" / "model"), cache, task="PickCube-v1")
    with pytest.raises(ValueError, match="no row at step >= 100000"):
        memory_use(str(tiny_run / "stage2" / "model"), cache, from_step=100_000)
    out = tmp_path / "report.json"
    assert main(["diag", "memory", "--policy", str(tiny_run / "stage2" / "model"), "--data", cache,
                 "--rows", "8", "--from-step", "5", "--json", str(out)]) == 0
    assert '"from_step": 5' in out.read_text()
