"""Third-party ManiSkill3 tasks under their own protocol, and the MIKASA-Robo-VLA suite adapter.

ManiSkill's own PushCube-v1 with another controller, reward mode and a wrapper that parks the cube far
away (no blow-up: it starts there), then a real blow-up named by the actor; MIKASA tasks of several
families under the suite's controller, wrappers, instruction and seeds (skipped without the package);
a task whose assets are missing is an error naming them, never a prompt on stdin.
"""

from __future__ import annotations

import builtins
import json

import gymnasium as gym
import pytest
import torch

from nativemem_rl.envs import make_env
from nativemem_rl.envs.maniskill_env import WORKSPACE_RADIUS, invalid_reason, object_name
from nativemem_rl.envs.suites import mikasa

HAS_MIKASA = mikasa.available()
needs_mikasa = pytest.mark.skipif(not HAS_MIKASA, reason=f"mikasa-robo-suite is not installed ({mikasa.INSTALL})")
FAR = torch.tensor([[40.0, 0.0, 0.02]])


class ParkCubeFar(gym.Wrapper):
    """After every reset the cube (``obj``) sits 40 m from the env origin, at rest (a task's parking spot)."""

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        base = self.env.unwrapped
        base.obj.set_pose(base.obj.pose.__class__.create_from_pq(FAR))
        base.obj.set_linear_velocity(torch.zeros(1, 3))
        return base.get_obs(), {}


def test_maniskill_task_with_its_own_controller_reward_and_a_parking_wrapper():
    env = make_env("PushCube-v1", obs_mode="state", control_mode="pd_joint_delta_pos", reward_mode="dense",
                   wrappers=(ParkCubeFar,))
    try:
        space = env.base.single_action_space
        assert env.action_spec.shape == (1, space.shape[0]) == (1, 8)  # 7 joints + gripper, not the 4-d constant
        assert env.base.control_mode == "pd_joint_delta_pos" and env.base.reward_mode == "dense"
        td = env.reset()
        assert td["language_instruction"].tolist() == ["push the cube onto the red and white target"]  # our table
        assert float(env.base.obj.pose.p.norm()) > WORKSPACE_RADIUS  # far from the env origin on purpose
        rollout = env.rollout(30, break_when_any_done=False)
        assert not rollout["next", "privileged", "invalid"].any()
        assert not rollout["next", "terminated"].any()
        rewards = rollout["next", "reward"]
        assert rewards.shape == (1, 30, 1) and torch.isfinite(rewards).all()
        # a real blow-up still ends the episode, named by the actor
        env.base.obj.set_linear_velocity(torch.tensor([[0.0, 0.0, 100.0]]))
        out = env.rand_step(rollout[:, -1]["next"].clone())
        assert out["next", "privileged", "invalid"].all() and out["next", "terminated"].all()
        name = object_name(out["next", "privileged", "blow_up_object"])
        reason = invalid_reason(float(out["next", "privileged", "object_speed"]),
                                float(out["next", "privileged", "object_distance"]),
                                name=out["next", "privileged", "blow_up_object"])
        assert float(out["next", "privileged", "object_distance"]) > WORKSPACE_RADIUS
        assert name == env.base.obj.name and reason.startswith(f"simulation blow-up: object {name!r} "), reason
        assert "moving at 99." in reason, reason
    finally:
        env.close()


def test_missing_assets_are_an_error_naming_them_never_a_prompt(monkeypatch):
    from mani_skill.utils import assets

    monkeypatch.setattr(assets, "is_data_source_downloaded", lambda source_id: False)
    monkeypatch.setattr(builtins, "input", lambda *a: pytest.fail("ManiSkill prompted on stdin"))
    with pytest.raises(FileNotFoundError, match=r"PickSingleYCB-v1.*ycb.*mani_skill\.utils\.download_asset"):
        make_env("PickSingleYCB-v1", obs_mode="state")


# -- MIKASA-Robo-VLA ----------------------------------------------------------------------------------
# one task of each of several families, each with a horizon of at least 50 steps
MIKASA_TASKS = ["RememberColor3-Long-VLA-v0", "InterceptSlow-VLA-v0", "SeqOfColors3-VLA-v0", "TakeItBack-VLA-v0",
                "BunchOfColors3-VLA-v0"]
STEPS = 50


@needs_mikasa
@pytest.mark.timeout(300)
@pytest.mark.parametrize("task", MIKASA_TASKS)
def test_mikasa_task_runs_under_the_suite_protocol(task):
    from mani_skill.utils.registration import REGISTERED_ENVS

    protocol = mikasa.protocol()
    env = make_env(task, obs_mode="state", suite="mikasa-vla")
    try:
        base = env.base
        assert base.control_mode == protocol["control_mode"] == "pd_ee_delta_pose"
        assert base.reward_mode == protocol["reward_mode"] == "normalized_dense"
        space = base.single_action_space
        assert env.action_spec.shape == (1, *space.shape) == (1, 7)
        assert torch.equal(env.action_spec.space.low.reshape(-1), torch.as_tensor(space.low))
        assert env.max_episode_steps == REGISTERED_ENVS[task].max_episode_steps >= STEPS
        wrappers = repr(env._gym_env)
        assert "StateOnlyTensorToDictWrapper" in wrappers
        if mikasa._load()[1].VLA_WRAPPER_CONFIGS[task].curriculum_wrapper is not None:
            assert "CurriculumPhaseNoopActionWrapper" in wrappers
        td = env.reset()
        assert td["language_instruction"].tolist() == [type(base).LANGUAGE_INSTRUCTION]
        torch.manual_seed(0)
        rollout = env.rollout(STEPS, break_when_any_done=False)
        assert rollout.shape == (1, STEPS)
        assert not rollout["next", "privileged", "invalid"].any(), invalid_reason(
            float(rollout["next", "privileged", "object_speed"].max()),
            float(rollout["next", "privileged", "object_distance"].max()))
        assert not rollout["next", "done"].any()  # no spurious termination in the first 50 steps
        assert torch.isfinite(rollout["next", "reward"]).all()
    finally:
        env.close()


@needs_mikasa
def test_mikasa_parks_objects_far_away_and_that_is_no_blow_up():
    """RememberColor hides its cubes 1000 m up between phases: far from the origin, never an invalid step."""
    env = make_env("RememberColor3-Long-VLA-v0", obs_mode="state", suite="mikasa-vla")
    try:
        rollout = env.rollout(20, break_when_any_done=False)
        heights = max(float(c.pose.p[:, 2].max()) for c in env.base.cubes.values())
        assert heights > 100  # parked, as the task means to
        assert not rollout["next", "privileged", "invalid"].any()
    finally:
        env.close()


@needs_mikasa
def test_mikasa_episodes_are_reset_with_the_benchmark_seeds():
    from nativemem_rl.envs.factory import make_scheduled_env

    start = mikasa.protocol()["start_seed"]
    assert start == 4242424242
    env = make_scheduled_env("InterceptSlow-VLA-v0", [[0, 1]], suite="mikasa-vla", obs_mode="state")
    seen = []
    original = env._gym_env.reset
    env._gym_env.reset = lambda seed=None, options=None: (seen.append(seed), original(seed=seed, options=options))[1]
    try:
        env.reset()
        env.reset()
    finally:
        env.close()
    assert seen == [start, start + 1]


@needs_mikasa
def test_mikasa_assets_missing_name_the_asset(monkeypatch):
    from mani_skill.utils import assets

    monkeypatch.setattr(assets, "is_data_source_downloaded", lambda source_id: False)
    monkeypatch.setattr(builtins, "input", lambda *a: pytest.fail("ManiSkill prompted on stdin"))
    with pytest.raises(FileNotFoundError, match=r"ShellGameTouch-VLA-v0.*ycb.*download_asset"):
        make_env("ShellGameTouch-VLA-v0", obs_mode="state", suite="mikasa-vla")


@needs_mikasa
def test_unknown_suite_task_lists_the_suite_tasks():
    with pytest.raises(ValueError, match=r"'PutBackBlock-v1' is not a task of suite 'mikasa-vla'.*RememberColor3"):
        make_env("PutBackBlock-v1", obs_mode="state", suite="mikasa-vla")


@needs_mikasa
@pytest.mark.timeout(300)
def test_nativemem_eval_suite_scores_with_the_suite_protocol(tmp_path):
    from nativemem_rl.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--suite", "mikasa-vla", "--task", "InterceptSlow-VLA-v0", "--policy", "random",
                 "--episodes", "2", "--num-envs", "1", "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "eval.json").read_text())
    assert report["task_kwargs"] == {"suite": "mikasa-vla"} and len(report["episode_records"]) == 2
    assert all(r["length"] == 60 or r["success"] for r in report["episode_records"])  # the task's own horizon
