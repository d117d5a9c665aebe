"""Recall co-training (stage.recall_weight): what the memory must name, read out where it is now, on real
ObserveAndPickup episodes (the rule on a state-only expert episode; the pipeline at the tiny preset, rendered)."""

from __future__ import annotations

import math

import pytest
import torch

from nativemem_rl.envs import make_env, make_expert, scene_labels
from nativemem_rl.envs.tasks.observe_and_pickup import ObserveAndPickupEnv
from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
from nativemem_rl.train.config import load_train_config
from nativemem_rl.train.losses import Stage2FinetuneLoss
from nativemem_rl.train.recall import RECALL_COLUMN, recall_rule, recall_table

from tiny_models import one_thread, random_batch, tiny_policy  # noqa: F401  (module fixture)

TASK = "ObserveAndPickup-v1"


def test_the_recalled_object_is_the_shown_kinds_twin_that_ends_in_the_bin():
    assert recall_rule(TASK) is ObserveAndPickupEnv.recalled_column and recall_rule("PutBackBlock-v1") is None
    env = make_env(TASK, obs_mode="state", seed=3)
    rollout = env.rollout(env.max_episode_steps, make_expert(TASK), break_when_any_done=True)[0]
    env.close()
    assert bool(rollout["next", "success"][-1].all())
    target = int(rollout["privileged", "target_kind"][0].reshape(-1)[0])
    labels = scene_labels(rollout["next", "privileged"])
    column = ObserveAndPickupEnv.recalled_column(labels)
    assert column == 2 + 3 * target
    assert ObserveAndPickupEnv.recalled_column(labels[:1]) in (2, 5, 8)  # any row: a valid column


def test_the_recall_loss_reads_the_memory_tokens_only_on_rows_with_memory_and_a_column():
    policy = tiny_policy(scene_dim=11)
    with pytest.raises(ValueError, match="model.recall_head"):
        Stage2FinetuneLoss(policy, MemoryTokenizer.from_policy(policy), recall_weight=1.0)
    with pytest.raises(ValueError, match="scene labels' statistics"):
        tiny_policy().add_recall_head()
    policy.add_recall_head()
    tokenizer = MemoryTokenizer.from_policy(policy)
    loss = Stage2FinetuneLoss(policy, tokenizer, recall_weight=1.0, reduction="none")
    assert {id(p) for p in policy.recall_head.parameters()} <= {id(p) for p in loss.trainable_parameters()}
    td = random_batch(policy, 4, frames=3)
    td.set(("label", "scene"), torch.rand(4, 11))
    td.set(RECALL_COLUMN, torch.tensor([2, 5, -1, 8]))
    td.set(("history", "mask"), torch.tensor([[True] * 3, [True] * 3, [True] * 3, [False] * 3]))
    per_sample = loss(td)["loss_recall"]
    assert per_sample.shape == (4,) and bool((per_sample[:2] > 0).all())
    assert per_sample[2] == 0 and per_sample[3] == 0  # no column; no memory
    per_sample.sum().backward()
    assert policy.recall_head.weight.grad.abs().sum() > 0 and policy.w_mem.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="only stage 2"):
        load_train_config(None, ["stage.recall_weight=1", "stage.init=x"], base={"stage": {"stage": 1}})


def test_stage2_trains_the_recall_read_out_on_observe_and_pickup_and_refuses_data_naming_nothing(tiny_run, tmp_path):
    from nativemem_rl.collectors.dataset import EpisodeDataset
    from nativemem_rl.eval.pipeline import run_pipeline
    from nativemem_rl.model.checkpoint import load_checkpoint

    report = run_pipeline(TASK, "tiny", tmp_path / "op", progress=False, episodes=2,
                          overrides=["0:stage.scene_weight=1", "0:optim.steps=10", "1:optim.steps=5",
                                     "2:optim.steps=10", "2:stage.recall_weight=1", "run.log_every=2"])
    dataset = EpisodeDataset(tmp_path / "op" / "cache")
    columns = recall_table(dataset)
    assert set(columns.tolist()) <= {2, 5, 8}  # both expert episodes succeed
    rows = [r.split(",") for r in
            (tmp_path / "op" / "stage2" / "logs" / "stage2" / "scalars" / "loss_recall.csv").read_text().splitlines()]
    assert len(rows) >= 3 and all(math.isfinite(float(v)) and float(v) > 0 for _, v in rows)
    trained, _, _ = load_checkpoint(report["model"])
    assert trained.config.recall_head and hasattr(trained, "recall_head")
    with pytest.raises(ValueError, match="no task of .* says what its memory must name.*PutBackBlock-v1"):
        recall_table(EpisodeDataset(tiny_run / "cache"))
