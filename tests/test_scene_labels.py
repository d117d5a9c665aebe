"""Scene labels: where things are, recorded at collection and learned by the vision encoder (stage.scene_weight)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import EpisodeDataset, _pad_scene_labels, build_cache
from nativemem_rl.collectors.mcap_episodes import read_episode, write_episode
from nativemem_rl.envs import SCENE_LABEL_KEY, make_env, scene_labels
from nativemem_rl.envs.privileged import scene_label_names
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.train.config import load_train_config
from nativemem_rl.train.data_checks import scene_statistics
from nativemem_rl.train.losses import ActionLoss
from nativemem_rl.train.trainer import train

from tiny_models import TINY_MODEL, one_thread, tiny_policy  # noqa: F401  (module fixture)

TASK = "PutBackBlock-v1"
FAST = ["data.batch_size=8", "optim.warmup_steps=5", "optim.lr=3e-3", "run.log_every=5", "run.threads=1",
        "run.progress=false", "run.checkpoint_every=20"]


def test_collected_scene_labels_are_where_the_things_are_and_hold_no_progress(tmp_path):
    collect(CollectConfig(task=TASK, episodes=1, out=str(tmp_path), expert_labels=True, noise_std=0.05,
                          obs_mode="state", progress=False))
    td, meta = read_episode(tmp_path / "episode_000000.mcap")  # written to MCAP and read back
    assert "/label/scene" in meta["topics"]
    labels = td.get(SCENE_LABEL_KEY)
    # replay the stored actions from the same seed: the labels are the privileged positions at those states
    env = make_env(TASK, obs_mode="state")
    env.set_seed(meta["seed"])
    state = env.reset()
    names = scene_label_names(state["privileged"])
    assert names == ["block_pos", "button_xy", "centre_xy", "pad_xy"]  # no stage, original_pad or tcp_pos
    assert labels.shape == (td.shape[0], 3 + 2 + 2 + 6)
    for t in range(0, 40):
        assert torch.allclose(scene_labels(state["privileged"])[0], labels[t], atol=1e-6), t
        state["action"] = td["action"][t][None]
        state = env.step(state)["next"]
    env.close()
    assert (labels[:, 0:3] - labels[0, 0:3]).abs().max() > 0.02  # the block was carried (labels follow it)


def test_tasks_with_different_labels_pad_with_nan_and_the_loss_skips_the_padding():
    rows = [TensorDict({SCENE_LABEL_KEY: torch.ones(4, 13)}, [4]), TensorDict({SCENE_LABEL_KEY: torch.ones(3, 6)}, [3])]
    padded = _pad_scene_labels(rows)
    assert [r.get(SCENE_LABEL_KEY).shape[-1] for r in padded] == [13, 13]
    assert padded[1].get(SCENE_LABEL_KEY)[:, 6:].isnan().all() and not padded[1].get(SCENE_LABEL_KEY)[:, :6].isnan().any()
    labels = torch.tensor([[1.0, 2.0, float("nan")], [3.0, 6.0, 5.0]])
    mean, std = scene_statistics(labels)
    assert torch.allclose(mean, torch.tensor([2.0, 4.0, 5.0])) and torch.allclose(std, torch.tensor([1.0, 2.0, 0.0]))
    policy = tiny_policy(scene_dim=3)
    policy.set_scene_statistics(mean, std)
    patches = torch.randn(2 * len(policy.config.views), policy.config.tokens_per_view, policy.config.vision_width)
    loss = policy.scene_objective(patches, labels)
    assert torch.isfinite(loss).all()
    with torch.no_grad():
        pred = policy.scene_head(patches.reshape(2, -1))
    target = (labels[0, :2] - mean[:2]) / std.clamp_min(1e-6)[:2]
    assert torch.allclose(loss[0], ((pred[0, :2] - target) ** 2).mean())  # the NaN entry is not counted


def test_scene_weight_needs_a_read_out_head():
    with pytest.raises(ValueError, match="model.scene_dim"):
        ActionLoss(tiny_policy(), scene_weight=1.0)
    loss = ActionLoss(tiny_policy(scene_dim=5), scene_weight=1.0)
    heads = {id(p) for _, p in loss.policy.parameter_groups()["scene"]}
    assert heads and heads <= {id(p) for p in loss.trainable_parameters()}
    assert not {id(p) for p in ActionLoss(tiny_policy(scene_dim=5)).trainable_parameters()} & heads


def test_the_scene_token_gives_the_action_the_read_out_estimate_without_training_the_read_out():
    from tiny_models import random_batch

    with pytest.raises(ValueError, match="model.scene_token needs a scene read-out"):
        tiny_policy(scene_token=True)
    policy = tiny_policy(scene_dim=5, scene_token=True)
    td = random_batch(policy, 4)
    images, state, words, _ = policy.read_observation(td)
    context, valid = policy.encode(images, state, words)
    assert context.shape[1] == tiny_policy(scene_dim=5).encode(images, state, words)[0].shape[1] + 1
    before = policy.sample_chunk(images, state, words)
    with torch.no_grad():
        policy.scene_head[-1].bias.add_(1.0)  # another estimate of where things are ...
    assert not torch.allclose(policy.sample_chunk(images, state, words), before)  # ... another action
    loss = ActionLoss(policy)  # the action loss alone: it reaches the token's projection, not the read-out
    loss(td)["loss_action"].backward()
    assert policy.scene_in.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.scene_head.parameters())


def stage0(cache, out, *extra):
    cfg, _ = load_train_config(None, [*TINY_MODEL, f"data.cache={cache}", *FAST, f"run.out={out}", *extra],
                               base={"stage": {"stage": 0}})
    return cfg


def block_rms(policy, data) -> float:
    images = torch.stack([data.get(("observation", v)) for v in policy.config.views], 1)
    with torch.no_grad():
        pred = policy.predict_scene(policy.view_patches(images), images.shape[0])
    return float(((pred[:, :3] - data.get(SCENE_LABEL_KEY)[:, :3]) ** 2).mean().sqrt())


def test_stage0_learns_to_read_the_block_position_off_its_views_and_resumes(tiny_run, tmp_path):
    from nativemem_rl.model.checkpoint import load_checkpoint

    cache = tiny_run / "cache"  # the tiny pipeline's real rendered noisy-expert episodes, with scene labels
    data = EpisodeDataset(cache).data[:]
    spread = float(((data.get(SCENE_LABEL_KEY)[:, :3] - data.get(SCENE_LABEL_KEY)[:, :3].mean(0)) ** 2).mean().sqrt())
    cfg = stage0(cache, tmp_path / "s0", "stage.scene_weight=1", "optim.steps=150")
    train(cfg, stop_after=30)  # killed after its first checkpoint ...
    result = train(stage0(cache, tmp_path / "s0", "stage.scene_weight=1", "optim.steps=150"))  # ... resumed
    assert result["resumed_from"] and result["steps"] == 150
    rows = [r.split(",") for r in (tmp_path / "s0/logs/stage0/scalars/loss_scene.csv").read_text().splitlines()]
    assert float(rows[-1][1]) < 0.5 * float(rows[0][1])
    policy, _, _ = load_checkpoint(result["model"])
    assert policy.config.scene_dim == 13  # sized from the data
    trained = block_rms(policy, data)
    untrained = tiny_policy(vocabulary=policy.vocabulary, **{k: getattr(policy.config, k) for k in (
        "image_size", "patch_size", "vision_width", "vision_depth", "vision_heads", "width", "depth", "heads",
        "head_depth", "chunk_size", "mlp_ratio", "state_dim", "max_words", "scene_dim")})
    untrained.set_scene_statistics(policy.scene_mean, policy.scene_std)
    assert trained < 0.5 * spread and trained < 0.5 * block_rms(untrained, data), (trained, spread)


def test_scene_weight_on_episodes_without_labels_names_the_cache(tiny_run, tmp_path):
    td, meta = read_episode(sorted((tiny_run / "demos").glob("episode_*.mcap"))[0])
    (tmp_path / "demos").mkdir()
    write_episode(tmp_path / "demos" / "episode_000000.mcap", td.exclude(SCENE_LABEL_KEY), meta)
    build_cache(tmp_path / "demos", tmp_path / "cache")
    with pytest.raises(ValueError, match=f"{tmp_path / 'cache'}.*no scene labels"):
        train(stage0(tmp_path / "cache", tmp_path / "s0", "stage.scene_weight=1", "optim.steps=5"))
    assert not (tmp_path / "s0" / "model").exists()


def test_the_progress_label_is_the_stage_reached_before_each_step(tiny_run):
    from nativemem_rl.train.batches import loss_batch

    dataset = EpisodeDataset(tiny_run / "cache")
    index = torch.arange(len(dataset))
    rows = dataset.data[index]
    rows.set("index", index)
    batch = loss_batch(dataset.data, rows, lengths=dataset.lengths, vocabulary=Vocabulary.from_instructions(
        dataset.instructions), instructions=dataset.instructions, horizon=4, max_words=24)
    stage, reached = batch.get(("label", "stage")), dataset.data.get(("next", "stage")).reshape(-1)
    for start, length in zip(dataset.starts.tolist(), dataset.lengths.tolist()):
        assert stage[start] == 0  # nothing reached before an episode's first step
        assert torch.equal(stage[start + 1:start + length], reached[start:start + length - 1])
    # the tiny run's expert episodes reach every stage of PutBackBlock, S3 (success) with their last step
    assert int(stage.max()) == 2 and int(reached.max()) == 3


def test_the_progress_read_out_trains_the_tokenizer_through_the_frozen_vla_and_needs_memory():
    from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
    from nativemem_rl.train.losses import Stage1MemoryLoss
    from tiny_models import random_batch

    policy = tiny_policy()
    with pytest.raises(ValueError, match="model.progress_classes"):
        Stage1MemoryLoss(policy, MemoryTokenizer.from_policy(policy), progress_weight=1.0)
    policy.add_progress_head(4)
    tokenizer = MemoryTokenizer.from_policy(policy)
    loss = Stage1MemoryLoss(policy, tokenizer, progress_weight=1.0)
    trainable = {id(p) for p in loss.trainable_parameters()}
    assert {id(p) for p in policy.progress_head.parameters()} <= trainable
    assert not {id(p) for p in policy.blocks.parameters()} & trainable  # the VLA stays frozen
    td = random_batch(policy, 6, frames=3)
    td.set(("label", "stage"), torch.tensor([0, 1, 2, 3, 0, 1]))
    out = loss(td)
    out["loss_progress"].backward()  # the progress loss alone reaches E_mem (through the frozen backbone)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in tokenizer.parameters())
    td.set(("history", "mask"), torch.zeros(6, 3, dtype=torch.bool))  # no memory: nothing to read progress from
    assert loss(td)["loss_progress"].item() == 0.0


def test_scene_and_progress_read_outs_and_the_scene_token_train_through_the_pipeline_and_the_policy_evaluates(
        tiny_run, tmp_path, capfd):
    import shutil

    from nativemem_rl.cli import main
    from nativemem_rl.eval.pipeline import run_pipeline
    from nativemem_rl.model.checkpoint import load_checkpoint

    shutil.copytree(tiny_run / "demos", tmp_path / "run" / "demos")  # the same episodes, collected once
    run_pipeline(TASK, "tiny", tmp_path / "run", progress=False,
                 overrides=["stage.scene_weight=1", "stage.progress_weight=1", "model.scene_token=true"])
    for stage in (1, 2):
        rows = [r.split(",") for r in (tmp_path / f"run/stage{stage}/logs/stage{stage}/scalars/loss_progress.csv")
                .read_text().splitlines()]
        assert rows and all(math.isfinite(float(v)) for _, v in rows)
    rows = [r.split(",") for r in (tmp_path / "run/stage2/logs/stage2/scalars/loss_scene.csv").read_text().splitlines()]
    assert rows
    policy, tokenizer, _ = load_checkpoint(tmp_path / "run" / "stage2" / "model")
    assert (policy.config.scene_dim, policy.config.progress_classes) == (13, 4) and tokenizer is not None
    assert policy.config.scene_token and policy.scene_in.weight.shape == (policy.config.width, 13)
    capfd.readouterr()
    assert main(["eval", "--policy", str(tmp_path / "run" / "stage2" / "model"), "--task", TASK, "--episodes", "1",
                 "--num-envs", "1", "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    assert (tmp_path / "eval" / "eval.json").is_file()
