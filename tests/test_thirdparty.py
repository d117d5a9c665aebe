"""Third-party ManiSkill3 tasks under their own protocol, and the MIKASA-Robo-VLA suite adapter.

ManiSkill's own PushCube-v1 with another controller, reward mode and a wrapper that parks the cube far
away (no blow-up: it starts there), then a real blow-up named by the actor; MIKASA tasks of several
families under the suite's controller, wrappers and instruction; evaluation on the benchmark's seeds (the
seeds each record names are those the env played) and its splits, written in its own result format; collection
on the collection's seeds with a policy (no expert: the error names MIKASA's collector and why); skipped without
the package. A task whose assets are missing is an error naming them, never a prompt on stdin.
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
                "BunchOfColors3-VLA-v0", "TimedTransferEasy-VLA-v0"]  # the last: a lamp family, without cameras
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
        own = getattr(type(base), "LANGUAGE_INSTRUCTION", None) or base._lang_instruction  # TimedTransfer: per task
        assert td["language_instruction"].tolist() == [own]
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
def test_mikasa_evaluation_plays_the_benchmark_seeds_and_collection_its_own():
    from nativemem_rl.envs.factory import make_scheduled_env
    from nativemem_rl.envs.suites import evaluation_kwargs

    start = mikasa.protocol()["start_seed"]
    assert start == 4242424242
    played = {}
    for role, kwargs in [("evaluation", evaluation_kwargs({"suite": "mikasa-vla"})), ("collection", {"suite": "mikasa-vla"})]:
        env = make_scheduled_env("InterceptSlow-VLA-v0", [[0, 1]], obs_mode="state", **kwargs)
        seen = played[role] = []
        original = env._gym_env.reset
        env._gym_env.reset = lambda seed=None, options=None: (seen.append(seed), original(seed=seed, options=options))[1]
        try:
            env.reset()
            env.reset()
        finally:
            env.close()
    assert played == {"evaluation": [start, start + 1], "collection": [0, 1]}  # episode_seed(i, 0) = i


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


# two 25-step tasks of the short split stand in for the split's 38 (the split lists are checked above)
SPLIT = ["FindImposterColor3-VLA-v0", "RememberColor3-VLA-v0"]


@needs_mikasa
def test_mikasa_splits_are_the_benchmark_manifest_selected_by_mikasa():
    from mani_skill.utils.registration import REGISTERED_ENVS

    bench = mikasa._load()[0]
    rows = mikasa.benchmark_tasks(split="all")
    assert all(isinstance(r, bench.BenchmarkTask) for r in rows)  # MIKASA's own loader and selection
    splits = {name: mikasa.split_tasks(name) for name in ("short", "medium", "long")}
    assert {k: len(v) for k, v in splits.items()} == {"short": 38, "medium": 30, "long": 22}
    assert sorted(sum(splits.values(), [])) == sorted(mikasa.split_tasks("all")) == mikasa.task_ids()  # 90, disjoint
    assert {"InterceptSlow-VLA-v0", *SPLIT} <= set(splits["short"])
    assert {"RememberColor3-Long-VLA-v0", "BunchOfColors3-VLA-v0"} <= set(splits["medium"])
    assert {"BatteriesCheckerHard-6-VLA-v0", "GatherAndRecall9-VLA-v0"} <= set(splits["long"])
    assert mikasa.protocol()["splits"] == ["short", "medium", "long", "all"]
    # the copy agrees with the installed tasks: every horizon but one, whose manifest row says 25
    differ = {r.env_id: (r.max_episode_steps, REGISTERED_ENVS[r.env_id].max_episode_steps) for r in rows
              if r.max_episode_steps != REGISTERED_ENVS[r.env_id].max_episode_steps}
    assert differ == {"FindImposterShapeAndColor5x3-VLA-v0": (25, 40)}
    with pytest.raises(ValueError, match=r"mikasa-vla.*Unknown split='tiny'"):
        mikasa.split_tasks("tiny")


@needs_mikasa
@pytest.mark.timeout(300)
def test_nativemem_eval_suite_split_scores_with_the_benchmark_seeds(tmp_path, monkeypatch):
    from nativemem_rl.cli import main
    from nativemem_rl.envs import maniskill_env, seeding

    played = []

    def spy(*args):  # the seed each env reset computes and hands to the gym env (num_envs=1: in this process)
        played.append(seeding.reset_seed(*args))
        return played[-1]

    monkeypatch.setattr(maniskill_env, "reset_seed", spy)
    monkeypatch.setattr(mikasa, "split_tasks", lambda split: SPLIT if split == "short" else pytest.fail(split))
    out = tmp_path / "eval"
    assert main(["eval", "--suite", "mikasa-vla", "--split", "short", "--policy", "random", "--episodes", "2",
                 "--num-envs", "1", "--out", str(out), "--no-progress"]) == 0
    start = mikasa.protocol()["start_seed"]
    assert played == [start, start + 1] * len(SPLIT)  # what the envs were reset with, task after task
    for task in SPLIT:
        report = json.loads((out / task / "eval.json").read_text())
        assert report["task_kwargs"] == {"suite": "mikasa-vla", "reset_seed_base": start}
        records = report["episode_records"]
        assert [r["seed"] for r in records] == [start, start + 1]  # the seeds played, not episode_seed(i, 1000)
        assert all(r["length"] == 25 or r["success"] for r in records)  # the task's own horizon
        result = json.loads((out / f"{task}.json").read_text())  # MIKASA's per-task result file
        assert result["episode_seeds"] == [start, start + 1] and result["start_seed"] == start
        assert result["split"] == "Short" and result["n_episodes"] == 2
        assert result["returns"] == [r["return"] for r in records] and all(isinstance(x, float) for x in result["returns"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["split"] == "Short" and summary["tasks"] == SPLIT
    assert set(summary["sr_per_memory_type"]) == {"Negative", "Object"}


@needs_mikasa
def test_eval_split_needs_a_suite_and_checks_every_task_first(tmp_path):
    from nativemem_rl.cli import main

    with pytest.raises(SystemExit, match="--split needs --suite"):
        main(["eval", "--split", "short", "--policy", "random", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="not both"):
        main(["eval", "--suite", "mikasa-vla", "--split", "short", "--task", SPLIT[0], "--policy", "random"])
    # every task is checked before the first episode: the wheel's missing lamp mesh stops the split at once
    with pytest.raises(SystemExit, match=r"of the 38 tasks of mikasa-vla split 'short' cannot run here:(.|\n)*"
                                         r"TimedTransferEasy-VLA-v0: .*low_poly_light_bulb\.glb"):
        main(["eval", "--suite", "mikasa-vla", "--split", "short", "--policy", "random", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


@needs_mikasa
@pytest.mark.timeout(300)
def test_nativemem_collect_suite_with_a_policy_writes_mcap_on_collection_seeds(tmp_path):
    from nativemem_rl.cli import main
    from nativemem_rl.collectors.dataset import build_cache
    from nativemem_rl.collectors.mcap_episodes import read_metadata

    out = tmp_path / "demos"
    assert main(["collect", "--suite", "mikasa-vla", "--task", "RememberColor3-VLA-v0", "--policy", "random",
                 "--episodes", "2", "--seed", "3", "--image-size", "16", "--out", str(out)]) == 0
    metas = [read_metadata(out / f"episode_{i:06d}.mcap") for i in range(2)]
    assert [m["seed"] for m in metas] == [3 * 1_000_003, 3 * 1_000_003 + 1]  # episode_seed(i, 3): no benchmark seed
    assert all(m["controller"] == "pd_ee_delta_pose" and m["env_kwargs"]["suite"] == "mikasa-vla" for m in metas)
    assert metas[0]["instruction"] == "Observe the cube's color, wait, then touch the cube of the same color."
    result = build_cache(out, tmp_path / "cache")
    assert result.episodes == 2 and result.steps == 50


@needs_mikasa
@pytest.mark.parametrize("task, collector", [
    ("RememberColor3-Long-VLA-v0", r"motion-planning oracle \(mikasa_robo_suite/vla/utils/motion_planning/"
                                   r"motion_planning_remember_long\.py.*gymnasium 1\.x.*SIGSEGV"),
    ("InterceptSlow-VLA-v0", r"PPO checkpoints \(dataset_collectors/get_mikasa_robo_datasets\.py")],
    ids=["motion-planning", "ppo"])
def test_mikasa_expert_collection_names_mikasas_collector_and_why_it_cannot_act(tmp_path, task, collector):
    from nativemem_rl.collectors.collect import CollectConfig

    with pytest.raises(ValueError, match=rf"no expert for suite 'mikasa-vla': {task}: .*{collector}.*"
                                         r"policy-only collection works: --policy random"):
        CollectConfig(task=task, episodes=1, out=str(tmp_path), task_kwargs={"suite": "mikasa-vla"})


@needs_mikasa
def test_mikasa_lamp_task_with_cameras_names_the_mesh_the_wheel_lacks():
    with pytest.raises(FileNotFoundError, match=r"'TimedTransferEasy-VLA-v0' with cameras needs .*"
                                                r"mikasa_robo_suite/vla/utils/objects/low_poly_light_bulb\.glb.*"
                                                r"obs_mode='state' runs the task without it"):
        make_env("TimedTransferEasy-VLA-v0", suite="mikasa-vla", image_size=16)
