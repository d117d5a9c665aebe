"""`nativemem bench --quick` imports every benchmark module and writes valid JSON, Markdown and PNGs (the one
smoke call of the benchmarks in the suite; their timing runs are not tests); the dense-history model reads its
history keys and trains through the same objective."""

import json
import math

import torch

from nativemem_rl.baselines.dense_history import DenseHistoryLoss, DenseHistoryPolicy
from nativemem_rl.cli import main
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.policy import NativeMemPolicy
from tiny_models import one_thread  # noqa: F401  (module fixture)
from tiny_models import INSTRUCTIONS, random_batch, tiny_config


def numbers(tree, path=""):
    """Every int/float leaf of a JSON tree, with its path."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from numbers(value, f"{path}.{key}")
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            yield from numbers(value, f"{path}[{i}]")
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        yield path, tree


def test_bench_quick_writes_every_benchmark(tmp_path):
    assert main(["bench", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    result = json.loads((tmp_path / "bench" / "benchmarks.json").read_text())
    assert all(math.isfinite(v) for _, v in numbers(result)), [p for p, v in numbers(result) if not math.isfinite(v)]
    lat = result["latency"]
    assert [r["T"] for r in lat["rows"]] == lat["lengths"] and lat["lengths"][0] == 0
    for row in lat["rows"]:
        native = row["native"]
        assert native["median_ms"] > 0 and native["p95_ms"] >= native["median_ms"] and native["peak_mb"] > 0
        assert row["native_tokens"] == 57 + (1 + 2 * row["T"] if row["T"] else 0)
        assert row["dense_tokens"] == 57 + (1 + 32 * row["T"] if row["T"] else 0)
        assert "median_ms" in row["dense"] or row["dense"]["skipped"].startswith("skipped")
    tok = result["tokenizer"]
    assert tok["costs"]["update"]["median_ms"] > 0 and tok["update_over_vision"] > 0
    assert tok["sustainable_updates_per_s"] > 0 and tok["policy_chunks_per_s_beside_it"] > 0
    train = result["train"]
    assert train["stage2"] and train["stage1"]
    for row in train["stage2"]:
        assert row["cached"]["steps_per_s"] > 0 and row["reencoded"]["steps_per_s"] > 0
    for t in lat["targets"] + train["targets"]:
        assert isinstance(t["met"], bool) and math.isfinite(t["value"])
    md = (tmp_path / "BENCHMARKS.md").read_text()
    assert "nativemem bench --quick" in md and "cores" in md and "no GPU" not in md
    for png in ("latency_memory.png", "train_throughput.png"):
        assert (tmp_path / "bench" / png).read_bytes()[:4] == b"\x89PNG"


def test_dense_history_reads_its_keys_and_trains():
    torch.manual_seed(0)
    vocab = Vocabulary.from_instructions(INSTRUCTIONS)
    dense = DenseHistoryPolicy(tiny_config(), vocab)
    td = random_batch(dense, 3, frames=3)
    td.set("action_is_pad", torch.zeros(3, dense.config.chunk_size, dtype=torch.bool))
    loss = DenseHistoryLoss(dense)
    loss(td)["loss_action"].backward()
    assert dense.vision.patchify.weight.grad.abs().sum() > 0 and dense.b_mem.grad.abs().sum() > 0
    dense.eval()
    with torch.no_grad():
        from_images = dense(td.clone())["vla_action", "chunk"]
        patches = td.clone()
        patches.set(("history", "patches"), dense.history_patches(td.get(("history", "images"))))
        del patches["history", "images"]
        assert torch.equal(dense(patches)["vla_action", "chunk"], from_images)
        no_history = td.clone().exclude("history")
        native = NativeMemPolicy(tiny_config(), vocab)
        native.load_state_dict(dense.state_dict())
        native.eval()
        assert torch.equal(dense(no_history.clone())["vla_action", "chunk"],
                           native(no_history.clone())["vla_action", "chunk"])
        assert not torch.allclose(from_images, dense(no_history.clone())["vla_action", "chunk"])
        # the history is all patch tokens: 3 frames x 2 views x 4 patches (+ b_mem)
        tokens, valid = dense.memory_tokens(dense.read_memory(patches))
        assert tokens.shape[1] == 1 + 3 * 2 * dense.config.tokens_per_view and valid.all()
