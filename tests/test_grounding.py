"""Grounding co-training (stage.grounding_weight) and the instruction-use diagnostic, on real ClickButtons
episodes rendered at 32x32."""

from __future__ import annotations

import math

import pytest
import torch

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache
from nativemem_rl.envs import make_env, scene_labels
from nativemem_rl.envs.privileged import scene_label_slice
from nativemem_rl.envs.tasks.click_buttons import BUTTON_NAMES
from nativemem_rl.model.checkpoint import load_checkpoint
from nativemem_rl.train.config import load_train_config
from nativemem_rl.train.grounding import GROUNDING_COLUMN, add_grounding_queries, referent_table, task_referents
from nativemem_rl.train.losses import ActionLoss
from nativemem_rl.train.trainer import train

from tiny_models import TINY_MODEL, one_thread, random_batch, tiny_policy  # noqa: F401  (module fixture)

TASK = "ClickButtons-v1"
FAST = ["data.batch_size=8", "optim.warmup_steps=5", "optim.lr=3e-3", "run.log_every=5", "run.threads=1",
        "run.progress=false", "run.checkpoint_every=20", "data.target=expert"]


@pytest.fixture(scope="module")
def click_cache(tmp_path_factory):
    """Two noisy-expert ClickButtons episodes (rendered, expert labels, scene labels), cut at 60 steps."""
    out = tmp_path_factory.mktemp("click")
    collect(CollectConfig(task=TASK, episodes=2, out=str(out / "demos"), obs_mode="rgb", image_size=32,
                          expert_labels=True, noise_std=0.05, task_kwargs={"max_episode_steps": 60}, progress=False))
    build_cache(out / "demos", out / "cache")
    return out / "cache"


def test_each_phrase_names_its_buttons_scene_label_columns():
    phrases = task_referents(TASK)
    assert sorted(phrases) == sorted(f"{c} button" for c in BUTTON_NAMES)
    assert task_referents("PutBackBlock-v1") == {} and task_referents("NoSuchTask-v9") == {}
    env = make_env(TASK, obs_mode="state", seed=4)
    privileged = env.reset()["privileged"]
    env.close()
    labels, where = scene_labels(privileged)[0], scene_label_slice(privileged, "button_xy")
    for i, colour in enumerate(BUTTON_NAMES):  # the buttons are built in BUTTON_NAMES order, each its colour
        column = phrases[f"{colour} button"]
        assert where.start <= column < where.stop - 1
        assert torch.equal(labels[column:column + 2], privileged["button_xy"][0, i].float())


def test_the_grounding_loss_reads_the_named_object_only_on_rows_given_a_phrase():
    policy = tiny_policy(scene_dim=6)
    with pytest.raises(ValueError, match="model.grounding_head"):
        ActionLoss(policy, grounding_weight=1.0)
    with pytest.raises(ValueError, match="model.scene_dim"):
        tiny_policy().add_grounding_head()
    policy.add_grounding_head()
    loss = ActionLoss(policy, grounding_weight=1.0, reduction="none")
    assert {id(p) for p in policy.grounding_head.parameters()} <= {id(p) for p in loss.trainable_parameters()}
    td = random_batch(policy, 6)
    td.set(("label", "scene"), torch.randn(6, 6))
    td.set(("grounding", "tokens"), policy.tokenize(["red"] * 6))
    td.set(GROUNDING_COLUMN, torch.tensor([0, 2, 4, -1, -1, 2]))
    per_sample = loss(td)["loss_grounding"]
    assert per_sample[3] == 0 and per_sample[4] == 0 and (per_sample[[0, 1, 2, 5]] > 0).all()
    images, state, _, _ = policy.read_observation(td)
    direct = policy.grounding_objective(images[:1], state[:1], td.get(("grounding", "tokens"))[:1],
                                        torch.tensor([0]), td.get(("label", "scene"))[:1],
                                        policy.view_patches(images[:1]))
    assert torch.allclose(per_sample[0], direct[0])
    per_sample.sum().backward()  # the words that name the object get a gradient
    assert policy.word_embed.weight.grad[policy.vocabulary.index["red"]].abs().sum() > 0


def test_a_fitted_grounding_read_out_finds_what_the_phrase_names():
    """Three objects per scene, each named by its own word; the read-out must return the named one's xy."""
    torch.manual_seed(0)
    policy = tiny_policy(scene_dim=6)
    policy.add_grounding_head()
    td = random_batch(policy, 16)
    images, state, _, _ = policy.read_observation(td)
    labels = torch.randn(16, 6)
    names = ["red", "blue", "block"]
    column = torch.arange(16) % 3 * 2
    phrase = policy.tokenize([names[c // 2] for c in column.tolist()])
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)

    def fit_loss():
        return policy.grounding_objective(images, state, phrase, column, labels, policy.view_patches(images)).mean()

    first = fit_loss().item()
    for _ in range(150):
        optimizer.zero_grad()
        fit_loss().backward()
        optimizer.step()
    assert fit_loss().item() < 0.2 * first


def test_stage0_trains_grounding_on_click_buttons_and_refuses_data_naming_nothing(click_cache, tiny_run, tmp_path):
    dataset = EpisodeDataset(click_cache)
    policy = tiny_policy(scene_dim=6)
    table = referent_table(dataset.manifest, policy.vocabulary, policy.config.max_words)
    assert table[1].shape == (2, 3) and sorted(table[1][0].tolist()) == [0, 2, 4]
    batch = random_batch(policy, 4)
    add_grounding_queries(batch, torch.tensor([0, 1, 0, 1]), table, torch.Generator().manual_seed(0))
    assert set(batch.get(GROUNDING_COLUMN).tolist()) <= {0, 2, 4}

    def config(cache, out):
        return load_train_config(None, [*TINY_MODEL, f"data.cache={cache}", *FAST, f"run.out={out}", "optim.steps=30",
                                        "stage.scene_weight=1", "stage.grounding_weight=1"],
                                 base={"stage": {"stage": 0}})[0]

    result = train(config(click_cache, tmp_path / "s0"))
    rows = [r.split(",") for r in (tmp_path / "s0/logs/stage0/scalars/loss_grounding.csv").read_text().splitlines()]
    assert len(rows) >= 5 and all(math.isfinite(float(v)) for _, v in rows)
    trained, _, _ = load_checkpoint(result["model"])
    assert trained.config.grounding_head and hasattr(trained, "grounding_head")
    assert "button" in trained.vocabulary.index
    with pytest.raises(ValueError, match="no task of the data names its objects.*PutBackBlock-v1"):
        train(config(tiny_run / "cache", tmp_path / "pb"))
    with pytest.raises(ValueError, match="stage 1 trains the memory tokenizer only"):
        load_train_config(None, ["stage.grounding_weight=1", f"stage.init={result['model']}"],
                          base={"stage": {"stage": 1}})


def test_the_instruction_diagnostic_tells_a_policy_that_reads_its_words_from_one_that_does_not(click_cache, tmp_path):
    from nativemem_rl.model.checkpoint import save_checkpoint
    from nativemem_rl.model.language import Vocabulary
    from nativemem_rl.tools.instruction_use import instruction_use

    dataset = EpisodeDataset(click_cache)
    if len(set(dataset.instructions)) < 2:  # two random orders drawn equal (1 in 6): nothing to swap
        with pytest.raises(ValueError, match="no task with more than one instruction"):
            instruction_use(str(tmp_path), str(click_cache))
        return
    policy = tiny_policy(vocabulary=Vocabulary.from_instructions(dataset.instructions),
                         state_dim=dataset.data.get(("observation", "state")).shape[-1],
                         action_dim=dataset.data.get("action").shape[-1], max_words=24, action_head="l1")
    # a policy taught to act on its words: on the cache's own rows, chunk +0.5 for one instruction, -0.5 else
    rows = dataset.data[::4]  # both episodes
    images = torch.stack([rows.get(("observation", v)) for v in policy.config.views], 1)
    state, ids = rows.get(("observation", "state")).float(), rows.get("instruction_id").reshape(-1)
    words = policy.vocabulary.encode_batch(dataset.instructions, 24)[ids]
    target = torch.where(ids == 0, 0.5, -0.5)[:, None, None].expand(-1, 4, policy.config.action_dim)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(200):
        optimizer.zero_grad()
        policy.objective(images, state, words, target).mean().backward()
        optimizer.step()
    save_checkpoint(tmp_path / "reads", policy)
    reads = instruction_use(str(tmp_path / "reads"), str(click_cache), task=TASK, rows=24)
    with torch.no_grad():
        policy.word_embed.weight.zero_()  # the words no longer reach the backbone: a policy blind to them
        policy.word_position.zero_()
    save_checkpoint(tmp_path / "blind", policy)
    blind = instruction_use(str(tmp_path / "blind"), str(click_cache), task=TASK, rows=24)
    assert reads["relative_change"] > 0.5 and blind["relative_change"] == 0.0
    assert blind["error_own"] == blind["error_other"] and reads["rows"] == blind["rows"] == 24
    with pytest.raises(ValueError, match="--task PickCube-v1.*has no episodes of it"):
        instruction_use(str(tmp_path / "blind"), str(click_cache), task="PickCube-v1")
