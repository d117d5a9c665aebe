"""The models the repository ships (models/<name>/): each loads with its checksums, keeps to the size budget
(25 MB each, 150 MB in all), and has the card a published number needs (the training commit, the data, and each
evaluation with its command), plus the training seeds the evaluator's held-out check reads on a fresh clone."""

import json
from pathlib import Path

import pytest

from nativemem_rl.eval.evaluation import training_seeds
from nativemem_rl.model.checkpoint import load_checkpoint
from tiny_models import folder_bytes

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = sorted(p for p in MODELS.iterdir() if p.is_dir()) if MODELS.is_dir() else []


def test_the_shipped_models_keep_to_the_size_budget():
    assert all(folder_bytes(m) <= 25_000_000 for m in SHIPPED), {m.name: folder_bytes(m) for m in SHIPPED}
    assert sum(folder_bytes(m) for m in SHIPPED) <= 150_000_000


@pytest.mark.parametrize("model", SHIPPED, ids=[m.name for m in SHIPPED])
def test_a_shipped_model_loads_and_its_card_names_commit_data_and_eval_commands(model):
    load_checkpoint(model)  # SHA-256 of every file checked
    card = json.loads((model / "card.json").read_text())
    assert len(card["commit"]) == 40 and int(card["commit"], 16) >= 0
    assert card["chain"] and all(stage["episodes"] > 0 and stage["steps"] > 0 for stage in card["chain"])
    assert card["evaluations"]
    for evaluation in card["evaluations"]:
        assert evaluation["command"].startswith(f"nativemem eval --policy models/{model.name} --task ")
    per_task = json.loads((model / "training_seeds.json").read_text())["seeds"]
    # every training episode of the chain, counted once (a chain's runs may share their data)
    assert sorted(per_task) == sorted({task for stage in card["chain"] for task in stage["tasks"]})
    episodes = [stage["episodes"] for stage in card["chain"]]
    assert max(episodes) <= sum(len(s) for s in per_task.values()) <= sum(episodes)
    seeds, sources = training_seeds(model)  # what the evaluator refuses to evaluate on
    assert seeds == {s for task_seeds in per_task.values() for s in task_seeds}
    assert sources == [str(model / "training_seeds.json")]


@pytest.mark.skipif(not (MODELS / "tokenizer").is_dir(), reason="no shipped tokenizer")
def test_a_conversion_from_the_shipped_tokenizer_names_the_base_it_holds():
    """A shipped checkpoint's chain paths are cleared (they named the training machine's folders), so the
    conversion's given stage 0 is the base inside the tokenizer, and says so."""
    from nativemem_rl.eval.pipeline import _given_stages

    tokenizer = str(MODELS / "tokenizer")
    assert _given_stages(None, tokenizer) == {0: f"(the base inside {tokenizer})", 1: tokenizer}
