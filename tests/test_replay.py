"""Task progress is part of the env state: a restored state (or a replayed episode) has one moment's
physics and that same moment's progress."""

import pytest
import torch
from torchrl.envs.utils import step_mdp

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.mcap_episodes import (SIM_STATE_KEY, SIM_STATE_TOPIC, EpisodeFileError, read_episode,
                                                   write_episode)
from nativemem_rl.collectors.render import render_dataset
from nativemem_rl.collectors.replay import replay_episode, stored_outcomes
from nativemem_rl.envs import MEMORY_TASKS, make_env, make_expert, strip_privileged


def _moment(env, expert, td):
    """What must come back with a restored state: the outcome, the privileged state, the expert's action."""
    base = env.base
    info = {k: v.clone() for k, v in base.evaluate().items()}
    priv = {k: v.clone() for k, v in base.privileged_state().items()}
    probe = td.select("privileged").clone()
    for k, v in priv.items():
        probe.set(("privileged", k), v.reshape(probe.get(("privileged", k)).shape))
    action = expert(probe)["action"].clone()
    return info, priv, action, list(base.instructions)


def _assert_same(saved, now, what):
    (info0, priv0, act0, text0), (info1, priv1, act1, text1) = saved, now
    for k in info0:
        assert torch.equal(info0[k], info1[k]), f"{what}: evaluate()[{k!r}] {info0[k]} != {info1[k]}"
    for k in priv0:
        assert torch.allclose(priv0[k].float(), priv1[k].float(), atol=1e-5), f"{what}: privileged {k}"
    assert torch.allclose(act0, act1, atol=1e-5), f"{what}: expert action {act0} != {act1}"
    assert text0 == text1, what


@pytest.mark.parametrize("task", MEMORY_TASKS)
def test_restored_state_brings_back_the_progress_of_its_moment(task):
    env = make_env(task, obs_mode="state", seed=0)
    expert = make_expert(task)
    base = env.base
    td = env.reset()
    saved = {}  # stage -> (state dict, flat state, moment)
    for step in range(env.max_episode_steps):
        stage = int(td["stage"].reshape(-1)[0])
        if stage not in saved and (stage > 0 or step == 5):
            saved[stage] = (base.get_state_dict(), base.get_state().clone(), _moment(env, expert, td))
        td = env.step(expert(td))
        if bool(td["next", "done"].any()):
            break
        td = step_mdp(td)
    last = int(td["next", "stage"].reshape(-1)[0])
    assert bool(td["next", "success"].all()), f"{task}: the expert did not finish (stage {last})"
    assert set(range(base.NUM_STAGES)) <= set(saved), f"{task}: stages saved {sorted(saved)}"
    names = base.task_state_names()
    assert {"elapsed_steps", "stage_reached", *type(base).TASK_STATE} <= set(names)
    for stage, (state, flat, moment) in sorted(saved.items(), reverse=True):
        assert set(state["task"]) == set(names)
        assert flat.shape[-1] == base.get_state().shape[-1]
        base.set_state_dict(state)
        _assert_same(moment, _moment(env, expert, td), f"{task} stage {stage} (state dict)")
        base.set_state_dict(saved[max(saved)][0])  # away again, then back through the flat vector
        base.set_state(flat)
        _assert_same(moment, _moment(env, expert, td), f"{task} stage {stage} (flat state)")
        base.set_state_dict(saved[max(saved)][0])  # and for the sub-envs named (the rows given)
        base.set_state_dict(state, env_idx=torch.tensor([0]))
        _assert_same(moment, _moment(env, expert, td), f"{task} stage {stage} (env_idx)")
    env.close()


@pytest.mark.parametrize("task", MEMORY_TASKS)
def test_a_stored_episode_replays_its_stages_and_success_step_by_step(task, tmp_path):
    collect(CollectConfig(task=task, episodes=1, out=str(tmp_path), obs_mode="state", progress=False))
    path = tmp_path / "episode_000000.mcap"
    episode, meta = read_episode(path)
    states = episode.get(SIM_STATE_KEY)
    assert states.dtype == torch.float32 and meta["sim_state_dim"] == states.shape[-1]
    assert SIM_STATE_TOPIC in meta["topics"]
    stored = stored_outcomes(episode)
    assert bool(stored["success"][-1]) and len(set(stored["stage"].tolist())) > 2, f"{task}: {stored}"
    replayed = replay_episode(path)
    for key in stored:
        bad = (stored[key] != replayed[key]).nonzero().reshape(-1).tolist()
        assert not bad, f"{task}: replayed {key} differs from the stored one at frames {bad[:10]}"


def _short_episode(task, steps, image_size=64):
    env = make_env(task, obs_mode="rgb", image_size=image_size, seed=3, record_sim_state=True)
    rollout = env.rollout(steps, make_expert(task))[0]
    env.close()
    episode = strip_privileged(rollout.exclude("episode_index"))
    for root in ((), ("next",)):
        episode.set((*root, *SIM_STATE_KEY), rollout.get((*root, "privileged", "sim_state")))
    meta = {"task": task, "env_kwargs": {"obs_mode": "rgb", "image_size": image_size}, "control_freq": 20,
            "instruction": rollout["language_instruction"][0]}
    return rollout, episode, meta


def test_files_without_states_stay_readable_and_are_refused_by_replay_and_render(tmp_path):
    _, episode, meta = _short_episode("ClickButtons-v1", 3)
    (tmp_path / "old").mkdir()
    old = write_episode(tmp_path / "old" / "episode_000000.mcap",
                        episode.exclude(SIM_STATE_KEY[0], ("next", SIM_STATE_KEY[0])), meta)
    td, read_meta = read_episode(old)
    assert SIM_STATE_KEY not in td.keys(include_nested=True) and "sim_state_dim" not in read_meta
    assert torch.equal(td["observation", "image"], episode["observation", "image"])
    for call in (lambda: replay_episode(old), lambda: render_dataset(old.parent, tmp_path / "new", image_size=32)):
        with pytest.raises(EpisodeFileError, match="episode_000000.mcap.*no /sim/state"):
            call()
    assert not (tmp_path / "new").exists()


def test_rerendering_at_the_same_size_gives_the_stored_frames_and_copies_the_rest(tmp_path):
    rollout, episode, meta = _short_episode("PutBackBlock-v1", 6)
    (tmp_path / "src").mkdir()
    write_episode(tmp_path / "src" / "episode_000000.mcap", episode, meta)
    render_dataset(tmp_path / "src", tmp_path / "same", image_size=64)
    same = tmp_path / "same" / "episode_000000.mcap"
    from nativemem_rl.cli import main

    assert main(["dataset", "render", str(tmp_path / "src"), "--out", str(tmp_path / "small"), "--image-size", "32",
                 "--views", "wrist"]) == 0
    small = tmp_path / "small" / "episode_000000.mcap"
    original, _ = read_episode(tmp_path / "src" / "episode_000000.mcap")
    again, again_meta = read_episode(same)
    for key in [("observation", "image"), ("observation", "wrist_image")]:
        for root in ((), ("next",)):
            diff = (again[(*root, *key)].float() - original[(*root, *key)].float()).abs()
            assert diff.max() <= 2, f"{key}: re-rendered frames differ by up to {diff.max()}"
    for key in [("observation", "state"), "action", SIM_STATE_KEY, ("next", "stage"), ("next", "success")]:
        assert torch.equal(again[key], original[key]), key
    assert again_meta["rendered_from"] == "episode_000000.mcap" and again_meta["instruction"] == meta["instruction"]
    shrunk, small_meta = read_episode(small)
    assert shrunk["observation", "wrist_image"].shape[-2:] == (32, 32) and small_meta["env_kwargs"]["image_size"] == 32
    assert ("observation", "image") not in shrunk.keys(True) and small_meta["views"] == ["/camera/wrist"]
    assert torch.equal(shrunk[SIM_STATE_KEY], original[SIM_STATE_KEY])
