"""ClickButtonsHard, SwapBlocks, ObserveAndPickup and GroceryCheckout on real envs with real rendering."""

import pytest
import torch
from torchrl.envs.utils import step_mdp

from nativemem_rl.envs import MEMORY_TASKS, VIEWS, make_env, make_expert
from nativemem_rl.envs.tasks import STAGE1_EXCLUDED
from nativemem_rl.envs.tasks.common import HIDDEN_Z, NEUTRAL_TCP, RETURN_STEPS
from test_envs import assert_vla_specs

NEW_TASKS = ("ClickButtonsHard-v1", "SwapBlocks-v1", "ObserveAndPickup-v1", "GroceryCheckout-v1")
IMAGE_KEYS = [VIEWS[v][1] for v in ("base", "wrist")]


def render_views(env) -> dict:
    """Render the sim as it stands now: {view: uint8 [H, W, 3]}."""
    scene = env.base.scene
    scene.update_render(update_sensors=True, update_human_render_cameras=False)
    out = {}
    for view, (uid, _) in VIEWS.items():
        scene.sensors[uid].capture()
        out[view] = scene.sensors[uid].get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"][0]
    return out


def cue_visible(env, cue_actors) -> dict:
    """{view: bool}: parking the cue actors under the table changes what that camera sees."""
    shown = render_views(env)
    poses = [actor.pose.raw_pose.clone() for actor in cue_actors]
    for actor in cue_actors:
        parked = actor.pose.raw_pose.clone()
        parked[:, 2] = HIDDEN_Z
        actor.set_pose(parked)
    hidden = render_views(env)
    for actor, pose in zip(cue_actors, poses):
        actor.set_pose(pose)
    return {view: not torch.equal(shown[view], hidden[view]) for view in shown}


def test_new_tasks_are_memory_tasks_and_grocery_is_held_out():
    assert set(NEW_TASKS) <= set(MEMORY_TASKS) and len(MEMORY_TASKS) == 6
    assert STAGE1_EXCLUDED == ("GroceryCheckout-v1",)


def _cue_actors(task, base):
    return {"ClickButtonsHard-v1": lambda: base.lights, "ObserveAndPickup-v1": lambda: base.shown,
            "GroceryCheckout-v1": lambda: [base.lamp_light]}.get(task, lambda: [])()


# Steps of a seed-7 expert episode at which the cue must (True) or must not (False) be
# visible: ClickButtonsHard's three lights and after the show; the displayed object and
# after its removal; GroceryCheckout's lamp at the first scan and 15 steps later.
CUE_CHECKS = {"ClickButtonsHard-v1": {12: True, 35: True, 60: True, 80: False},
              "ObserveAndPickup-v1": {20: True, 65: False}}
# Seed-7 episodes run this long (past the end of each task's cue).
RGB_STEPS = {"ClickButtonsHard-v1": 81, "SwapBlocks-v1": 12, "ObserveAndPickup-v1": 66, "GroceryCheckout-v1": 80}


def _expected_cue(task, t, first_scan):
    if task == "GroceryCheckout-v1":
        return None if first_scan is None else {first_scan: True, first_scan + 15: False}.get(t)
    return CUE_CHECKS.get(task, {}).get(t)


@pytest.mark.parametrize("task", NEW_TASKS)
def test_renders_both_views_shows_cues_and_repeats_episodes(task):
    env = make_env(task, obs_mode="rgb", image_size=64)
    expert = make_expert(task)
    cues = _cue_actors(task, env.base)
    env.set_seed(7)
    td = env.reset()
    frames, checked, first_scan = [], [], None
    for t in range(RGB_STEPS[task]):
        if first_scan is None and td["stage"].item() == 1 and task == "GroceryCheckout-v1":
            first_scan = t
        expect = _expected_cue(task, t, first_scan)
        if expect is not None:
            seen = cue_visible(env, cues)
            assert all(v == expect for v in seen.values()), f"{task} t={t}: cue visible {seen}, expected {expect}"
            checked.append(expect)
        td = expert(td)
        frames.append(td.clone())
        td = step_mdp(env.step(td))
    if cues:
        assert sorted(set(checked)) == [False, True], f"{task}: cue checks run {checked}"
    # images: uint8, not blank, the two cameras see different things
    for key in IMAGE_KEYS:
        img = td.get(key)
        assert img.shape == (1, 3, 64, 64) and img.dtype == torch.uint8
        assert img.float().std() > 5, f"{key} looks blank"
    assert not torch.equal(td[IMAGE_KEYS[0]], td[IMAGE_KEYS[1]])
    assert td["observation", "state"].shape == (1, 16)
    assert isinstance(td["language_instruction"][0], str) and len(td["language_instruction"][0]) > 10
    # the same seed gives the same episode: images, state, privileged state, actions
    env.set_seed(7)
    again = env.rollout(12, expert)
    first = torch.stack(frames[:12], 1)
    for key in IMAGE_KEYS + [("observation", "state"), "action"]:
        assert torch.equal(first[key], again[key]), key
    for key in again["privileged"].keys():
        assert torch.equal(first["privileged", key], again["privileged", key]), key
    assert first["language_instruction"] == again["language_instruction"]
    # another seed, another episode
    env.set_seed(8)
    other = env.reset()
    assert any(not torch.equal(other["privileged", k], frames[0]["privileged", k])
               for k in other["privileged"].keys() if k not in ("delay_steps", "steps_since_event"))
    env.close()


@pytest.mark.parametrize("task,obs_mode", [("ClickButtonsHard-v1", "rgb"), ("GroceryCheckout-v1", "state")])
def test_check_env_specs(task, obs_mode):
    env = make_env(task, obs_mode=obs_mode, seed=1)
    assert_vla_specs(env, obs_mode)
    env.close()


# Decision points of an expert episode: before the first button / move / item and after
# each one but the last (SwapBlocks: after the last too, where it decides to stop).
DECISIONS = {"ClickButtonsHard-v1": 3, "SwapBlocks-v1": 4, "ObserveAndPickup-v1": 1, "GroceryCheckout-v1": 3}


@pytest.mark.parametrize("task", NEW_TASKS)
def test_expert_solves_fixed_seeds_from_the_same_decision_pose(task):
    """On a seed besides test_envs.test_expert_solves_fixed_seeds' 0, 1, 2: every decision point of the episode
    (one to four of them) is the same neutral pose with the same gripper opening."""
    env = make_env(task, obs_mode="state")
    expert = make_expert(task)
    neutral = torch.tensor(NEUTRAL_TCP)
    for seed in (3,):
        env.set_seed(seed)
        rollout = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)[0]
        last = rollout[-1]["next"]
        assert last["success"].all(), f"{task} seed {seed}: stage {last['stage'].item()}, fail {last['fail'].item()}"
        assert rollout.shape[-1] < 0.77 * env.max_episode_steps, "time limit leaves the expert < 30% margin"
        # Every decision point: the robot waits at the same neutral pose with the gripper the same.
        priv = rollout["privileged"]
        decision = priv["steps_since_event"][:, 0] == RETURN_STEPS + priv["delay_steps"][:, 0]
        assert decision.sum() == DECISIONS[task], f"{task} seed {seed}: {decision.sum()} decision points"
        assert (priv["tcp_pos"][decision] - neutral).norm(dim=-1).max() < 0.01
        widths = priv["gripper_width"][decision]
        assert widths.max() - widths.min() < 0.005
    env.close()


# How the task judges a wrong guess: before the time limit (a wrong button, a second scan, another object),
# or, SwapBlocks, when the robot holds still at home or at the time limit in any placement but the swapped one.
JUDGED_AT_TIME_LIMIT = {"SwapBlocks-v1"}


@pytest.mark.parametrize("task", NEW_TASKS)
def test_memory_free_expert_fails_where_memory_matters(task):
    """On the seeds the expert solves in ``test_envs.test_expert_solves_fixed_seeds`` (0, 1, 2) the memory-free expert
    fails at least once, and every failure is the task's judgement of a guess: flagged ``fail`` after the expert
    passed a decision point (where it guesses), never a success and a failure at once, and (but for SwapBlocks,
    which judges at the time limit too) before the time limit. An episode that runs out of time unjudged, or
    fails before its first guess, fails the test."""
    env = make_env(task, obs_mode="state")
    expert = make_expert(task, memory_free=True, seed=0)
    outcomes = []
    for seed in (0, 1, 2):
        env.set_seed(seed)
        rollout = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)[0]
        last, priv = rollout[-1]["next"], rollout["privileged"]
        decisions = (priv["steps_since_event"][:, 0] == RETURN_STEPS + priv["delay_steps"][:, 0]).nonzero()
        outcomes.append({"seed": seed, "success": bool(last["success"]), "fail": bool(last["fail"]),
                         "stage": int(last["stage"]), "length": rollout.shape[0],
                         "first_guess": int(decisions[0]) if len(decisions) else None})
    assert any(o["fail"] for o in outcomes), outcomes
    for o in outcomes:
        assert o["success"] != o["fail"], o  # judged, one way
        if o["fail"]:
            assert o["first_guess"] is not None and o["first_guess"] < o["length"] - 1, o
            assert o["length"] < env.max_episode_steps or task in JUDGED_AT_TIME_LIMIT, o
    env.close()


def test_delay_steps_stretch_the_horizon_and_the_expert_still_solves():
    for task in NEW_TASKS:
        env = make_env(task, obs_mode="state", delay_steps=1000)
        assert env.max_episode_steps >= 1200, task
        env.close()
    # SwapBlocks judges "held still at home" against the waits (its settle time grows with them), so run it through.
    delay = 60
    env = make_env("SwapBlocks-v1", obs_mode="state", delay_steps=delay)
    env.set_seed(5)
    rollout = env.rollout(env.max_episode_steps, make_expert("SwapBlocks-v1"), break_when_any_done=True)
    assert rollout[..., -1]["next", "success"].all()
    assert rollout.shape[-1] > 4 * delay  # the four waits really happened
    env.close()
