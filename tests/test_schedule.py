"""One memory schedule from training to every consumer: collection with a checkpoint, DAgger's rollouts, the
trainer's periodic evaluation, ``nativemem eval`` and the token cache all run a checkpoint with the
``MemorySchedule`` it was trained with (here a non-default one: capacity 6, update_every 3, no pinned first
frame); a conflicting flag names both values; old names are errors naming the new ones; old checkpoints load."""

import json

import pytest
import torch

from nativemem_rl.cli import main
from nativemem_rl.collectors.collect import CollectConfig
from nativemem_rl.collectors.mcap_episodes import read_metadata
from nativemem_rl.memory.schedule import MemorySchedule
from nativemem_rl.memory.tokens import MemoryTokens
from nativemem_rl.model.checkpoint import save_checkpoint
from nativemem_rl.model.config import NativeMemConfig
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
from nativemem_rl.model.policy import NativeMemPolicy
from nativemem_rl.train.config import StageConfig, TrainConfig, load_train_config

TASK = "PutBackBlock-v1"
STEPS = 6  # control steps per episode: every entry point only has to start its queue and update it
SCHEDULE = MemorySchedule(capacity=6, update_every=3, pin_first=False)
KEYS = (("observation", "image"), ("observation", "wrist_image"))
RAN = (6, 3, False, KEYS)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny stage-2 checkpoint whose train config has the non-default schedule."""
    torch.manual_seed(0)
    cfg = NativeMemConfig(image_size=32, patch_size=16, vision_width=32, vision_depth=1, vision_heads=2, width=32,
                          depth=1, heads=2, head_depth=1, chunk_size=4, flow_steps=2)
    policy = NativeMemPolicy(cfg, Vocabulary.from_instructions(["move the block to the centre pad"]))
    train = TrainConfig(model=cfg, memory=SCHEDULE, stage=StageConfig(stage=2, init="unused"))
    path = tmp_path_factory.mktemp("schedule") / "ckpt"
    save_checkpoint(path, policy, MemoryTokenizer.from_policy(policy), extra={"train_config": train.to_dict()})
    return path


@pytest.fixture
def queues(monkeypatch):
    """(capacity, update_every, pin_first, image keys) of every MemoryTokens an env resets."""
    seen, reset = [], MemoryTokens._reset

    def spy(self, tensordict, tensordict_reset):
        seen.append((self.capacity, self.update_every, self.pin_first, tuple(tuple(k) for k in self.in_keys)))
        return reset(self, tensordict, tensordict_reset)

    monkeypatch.setattr(MemoryTokens, "_reset", spy)
    return seen


def rollout_config(out, policy, **kw):
    return CollectConfig(task=TASK, episodes=1, out=str(out), policy=str(policy), image_size=32, progress=False,
                         task_kwargs={"max_episode_steps": STEPS}, **kw)


def test_collect_with_a_checkpoint_runs_its_schedule_and_records_it(checkpoint, tmp_path, queues):
    from nativemem_rl.eval.rollouts import collect

    collect(rollout_config(tmp_path / "a", checkpoint), capacity=6)  # a flag equal to the trained value is fine
    assert queues and set(queues) == {RAN}
    assert read_metadata(tmp_path / "a" / "episode_000000.mcap")["memory"] == SCHEDULE.resolved(
        ("image", "wrist_image")).to_dict()
    with pytest.raises(ValueError, match=r"capacity=8 but the checkpoint was trained with capacity=6"):
        collect(rollout_config(tmp_path / "b", checkpoint), capacity=8)
    assert not (tmp_path / "b").exists() or not any((tmp_path / "b").iterdir())


def test_dagger_rollouts_run_the_checkpoint_schedule(checkpoint, tmp_path, queues, monkeypatch):
    from nativemem_rl.eval import dagger, rollouts

    class Stop(Exception):
        pass

    def rollouts_then_stop(cfg, **flags):
        assert not flags  # DAgger gives no schedule: the checkpoint's is the one
        rollouts.collect(cfg, **flags)
        raise Stop

    monkeypatch.setattr(dagger, "collect", rollouts_then_stop)
    (tmp_path / "demos").mkdir()
    cfg = dagger.DaggerConfig(policy=str(checkpoint), task=TASK, out=str(tmp_path / "dagger"), iters=1,
                              episodes_per_iter=1, workers=1, max_episode_steps=STEPS, progress=False)
    with pytest.raises(Stop):
        dagger._chain(cfg, "dagger", "dagger", 0, tmp_path / "demos")
    assert queues and set(queues) == {RAN}


def test_periodic_evaluation_runs_the_train_config_schedule(checkpoint, queues):
    from nativemem_rl.eval.evaluation import periodic_evaluator
    from nativemem_rl.model.checkpoint import load_checkpoint

    cfg, _ = load_train_config(None, ["memory.capacity=6", "memory.update_every=3", "memory.pin_first=false"],
                               base={"stage": {"stage": 0}})
    policy, tokenizer, _ = load_checkpoint(checkpoint)
    scores = periodic_evaluator(TASK, cfg.memory, episodes=1, num_envs=1,
                                task_kwargs={"max_episode_steps": STEPS})(policy, tokenizer, 0)
    assert 0 <= scores["success_rate"] <= 1
    assert queues and set(queues) == {RAN}


def test_eval_cli_runs_the_checkpoint_schedule_and_refuses_a_conflicting_flag(checkpoint, tmp_path, queues,
                                                                             capfd):
    base = ["eval", "--policy", str(checkpoint), "--task", TASK, "--episodes", "1", "--num-envs", "1",
            "--no-heldout-check", "--no-progress", "--max-episode-steps", str(STEPS)]
    assert main([*base, "--update-every", "4", "--out", str(tmp_path / "x")]) == 2
    assert "update_every=4 but the checkpoint was trained with update_every=3" in capfd.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, "--memory-every", "3"])
    assert "--memory-every is now --update-every" in capfd.readouterr().err
    assert not queues
    assert main([*base, "--update-every", "3", "--out", str(tmp_path / "eval")]) == 0
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert report["memory_schedule"] == SCHEDULE.resolved(("image", "wrist_image")).to_dict()
    assert report["schedule_overridden"] is False and set(queues) == {RAN}
    assert "capacity 6, update every 3 steps, first frame not pinned" in (tmp_path / "eval" / "eval.md").read_text()


def test_token_cache_takes_the_checkpoint_schedule(checkpoint, tmp_path):
    from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache, history_indices
    from nativemem_rl.eval.rollouts import collect
    from nativemem_rl.train.token_cache import write_token_cache

    collect(rollout_config(tmp_path / "demos", checkpoint))
    build_cache(tmp_path / "demos", tmp_path / "cache")
    info = write_token_cache(checkpoint, tmp_path / "cache")
    assert info["memory_schedule"] == SCHEDULE.resolved(("image", "wrist_image")).to_dict()
    assert info["views"] == ["image", "wrist_image"]
    # the history a stage-2 sample of the last row reads with this schedule: the last 6 updates, no first frame
    s, dataset = MemorySchedule.from_checkpoint(checkpoint), EpisodeDataset(tmp_path / "cache")
    rows = dataset.data[len(dataset) - 1:]
    index, mask = history_indices(rows, dataset.starts, update_every=s.update_every, capacity=s.capacity,
                                  pin_first=s.pin_first)
    assert index[0][mask[0]].tolist() == [0, 3]  # step 5 of 6: updates at steps 0 and 3


def test_old_names_are_errors_naming_the_new_ones_and_old_checkpoints_load(tmp_path):
    with pytest.raises(KeyError, match=r"data\.memory_every is now memory\.update_every"):
        load_train_config(None, ["data.memory_every=3"], base={"stage": {"stage": 0}})
    (tmp_path / "old.yaml").write_text("task: PutBackBlock-v1\nepisodes: 1\nout: x\nmemory_capacity: 8\n")
    with pytest.raises(KeyError, match="memory_capacity"):
        CollectConfig.from_yaml(tmp_path / "old.yaml")
    old = {"model": {"views": ["image"]}, "extra": {"train_config": {
        "data": {"memory_every": 3, "capacity": 6, "pin_first": False, "batch_size": 8}}}}
    assert MemorySchedule.from_checkpoint(old) == MemorySchedule(6, 3, False, (("observation", "image"),))
    assert MemorySchedule.from_checkpoint(old, override=True, capacity=8).capacity == 8
    with pytest.raises(ValueError, match="pin_first=True but the checkpoint was trained with pin_first=False"):
        MemorySchedule.from_checkpoint(old, pin_first=True)
