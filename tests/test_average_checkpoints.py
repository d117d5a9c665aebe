"""``scripts/average_checkpoints.py``: the weight average of checkpoints of one training chain."""

import importlib.util
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from nativemem_rl.model.checkpoint import load_checkpoint, read_meta, save_checkpoint
from nativemem_rl.model.config import NativeMemConfig
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
from nativemem_rl.model.policy import NativeMemPolicy

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "average_checkpoints.py"
spec = importlib.util.spec_from_file_location("average_checkpoints", SCRIPT)
average = importlib.util.module_from_spec(spec)
spec.loader.exec_module(average)

CONFIG = NativeMemConfig(image_size=32, patch_size=16, vision_width=16, vision_depth=1, vision_heads=2, width=16,
                         depth=1, heads=2, head_depth=1, chunk_size=4, flow_steps=2)
VOCABULARY = Vocabulary.from_instructions(["move the block"])


def _policy(seed: int) -> NativeMemPolicy:
    torch.manual_seed(seed)
    return NativeMemPolicy(CONFIG, VOCABULARY)


def _save(folder, policy, tokenizer, init=None):
    return save_checkpoint(folder, policy, tokenizer, extra={"train_config": {"stage": {"stage": 2, "init": init}}})


def test_average_of_a_chain_is_the_mean_and_strangers_are_refused(tmp_path, capsys):
    tokenizer = MemoryTokenizer.from_policy(_policy(0))
    first = _save(tmp_path / "first", _policy(1), tokenizer)
    second = _save(tmp_path / "second", _policy(2), tokenizer, init=str(first))
    assert average.main([str(tmp_path / "soup"), str(first), str(second)]) == 0
    soup, soup_tokenizer, meta = load_checkpoint(tmp_path / "soup")
    one, two = load_file(str(first / "model.safetensors")), load_file(str(second / "model.safetensors"))
    got = load_file(str(tmp_path / "soup" / "model.safetensors"))
    assert got.keys() == two.keys()
    assert all(torch.allclose(got[k], (one[k] + two[k]) / 2) for k in got if k.startswith("policy."))
    assert any(not torch.equal(got[k], two[k]) for k in got if k.startswith("policy."))
    assert all(torch.equal(got[k], two[k]) for k in got if k.startswith("tokenizer."))
    assert meta["extra"]["averaged_from"] == [str(first), str(second)]
    assert read_meta(tmp_path / "soup")["extra"]["train_config"]["stage"]["init"] == str(first)
    # not of one chain, or another tokenizer: refused with the folder named, nothing written
    stranger = _save(tmp_path / "stranger", _policy(3), tokenizer)
    assert average.main([str(tmp_path / "refused"), str(stranger), str(second)]) == 2
    assert f"{stranger} is not in the stage.init chain of {second}" in capsys.readouterr().err
    retrained = _save(tmp_path / "retrained", _policy(4), MemoryTokenizer.from_policy(_policy(5)), init=str(first))
    with pytest.raises(ValueError, match=f"{first} has another memory tokenizer"):
        average.average_checkpoints([str(first), str(retrained)], tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
