"""The TorchRL env factory on real ManiSkill3 envs with real (lavapipe) rendering."""

import subprocess
import sys

import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from nativemem_rl.envs import MEMORY_TASKS, STANDARD_TASKS, make_env, make_expert, strip_privileged

ALL_TASKS = list(MEMORY_TASKS) + list(STANDARD_TASKS)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_task_resets_steps_and_renders_both_views(task):
    env = make_env(task, obs_mode="rgb", image_size=64, seed=0)
    td = env.reset()
    assert td.batch_size == torch.Size([1])
    for _ in range(3):
        td = step_mdp(env.step(env.rand_action(td)))
    for key in [("observation", "image"), ("observation", "wrist_image")]:
        img = td.get(key)
        assert img.shape == (1, 3, 64, 64) and img.dtype == torch.uint8
        assert img.float().std() > 5, f"{key} looks blank"
    assert td["observation", "state"].shape == (1, 16)
    assert isinstance(td["language_instruction"][0], str) and len(td["language_instruction"][0]) > 10
    assert td["success"].dtype == torch.bool and td["stage"].dtype == torch.int64
    # the two cameras see different things
    assert not torch.equal(td["observation", "image"], td["observation", "wrist_image"])
    env.close()


LEARNER_KEYS = {("observation", "state"), "language_instruction", "success", "fail", "stage", "episode_index"}
IMAGE_KEYS = {("observation", "image"), ("observation", "wrist_image")}


def assert_vla_specs(env, obs_mode: str, image_size: int = 64):
    """The specs state the VLA schema, and a real rollout matches them.

    ``check_env_specs`` rolls the env out and raises on any tensor that its spec does not describe (key, shape,
    dtype); on top of it: which keys a learner sees (the images only in rgb mode), their shapes, dtypes and
    bounds, the action box and the three done flags."""
    check_env_specs(env)
    observation = env.observation_spec
    visible = {k for k in observation.keys(True, True) if not (isinstance(k, tuple) and k[0] == "privileged")}
    assert visible == LEARNER_KEYS | (IMAGE_KEYS if obs_mode == "rgb" else set()), visible
    state = observation["observation", "state"]
    assert state.shape == (1, 16) and state.dtype == torch.float32
    for key in IMAGE_KEYS & visible:
        spec = observation[key]
        assert spec.shape == (1, 3, image_size, image_size) and spec.dtype == torch.uint8, key
        assert spec.space.low.min() == 0 and spec.space.high.max() == 255, key
    assert observation["success"].dtype == torch.bool and observation["stage"].dtype == torch.int64
    action = env.action_spec
    assert action.shape == (1, 4) and action.dtype == torch.float32
    assert (action.space.low == -1).all() and (action.space.high == 1).all()
    done = env.full_done_spec
    assert set(done.keys()) == {"done", "terminated", "truncated"}
    assert all(done[k].dtype == torch.bool and done[k].shape == (1, 1) for k in done.keys())


@pytest.mark.parametrize("task,obs_mode", [("PutBackBlock-v1", "rgb"), ("ClickButtons-v1", "state")])
def test_check_env_specs(task, obs_mode):
    env = make_env(task, obs_mode=obs_mode, seed=1)
    assert_vla_specs(env, obs_mode)
    env.close()


@pytest.mark.parametrize("task", ALL_TASKS)
def test_expert_solves_fixed_seeds(task):
    env = make_env(task, obs_mode="state")
    expert = make_expert(task)
    for seed in (0, 1, 2):
        env.set_seed(seed)
        rollout = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
        last = rollout[..., -1]["next"]
        assert last["success"].all(), f"{task} seed {seed}: stage {last['stage'].item()}, fail {last['fail'].item()}"
        assert rollout.shape[-1] < 0.77 * env.max_episode_steps, "time limit leaves the expert < 30% margin"
    env.close()


@pytest.mark.parametrize("task", MEMORY_TASKS)
def test_same_seed_same_episode(task):
    env = make_env(task, obs_mode="rgb")
    expert = make_expert(task)
    runs = []
    for _ in range(2):
        env.set_seed(7)
        runs.append(env.rollout(12, expert))
    env.set_seed(8)
    other = env.rollout(12, expert)
    a, b = runs
    for key in [("observation", "image"), ("observation", "wrist_image"), ("observation", "state"), "action"]:
        assert torch.equal(a[key], b[key]), key
    assert a["language_instruction"] == b["language_instruction"]
    assert not torch.equal(a["privileged"].get(list(a["privileged"].keys())[0]), other["privileged"].get(
        list(a["privileged"].keys())[0])) or not torch.equal(a["observation", "image"], other["observation", "image"])
    env.close()


def test_parallel_env_partial_reset():
    env = make_env("ClickButtons-v1", num_envs=2, obs_mode="rgb", seed=3)
    assert env.batch_size == torch.Size([2])
    check_env_specs(env)
    expert = make_expert("ClickButtons-v1")
    td = env.reset()
    for _ in range(4):
        td = step_mdp(env.step(expert(td)))
    assert td["privileged", "steps_since_event"].view(-1).tolist() == [4, 4]
    images_before = td["observation", "image"].clone()
    td["_reset"] = torch.tensor([[False], [True]])
    out = env.reset(td)
    assert out["privileged", "steps_since_event"].view(-1).tolist() == [4, 0]
    assert torch.equal(out["observation", "image"][0], images_before[0])
    assert out["observation", "image"].shape == (2, 3, 64, 64)
    env.close()


def test_strip_privileged_removes_sim_state_everywhere():
    env = make_env("PutBackBlock-v1", obs_mode="state", seed=0)
    rollout = env.rollout(3, make_expert("PutBackBlock-v1"))
    assert "privileged" in rollout.keys() and "privileged" in rollout["next"].keys()
    clean = strip_privileged(rollout)
    assert "privileged" not in clean.keys() and "privileged" not in clean["next"].keys()
    assert ("observation", "state") in clean.keys(include_nested=True)
    env.close()


def test_delay_steps_reach_minute_level_and_expert_still_solves():
    env = make_env("PutBackBlock-v1", obs_mode="state", delay_steps=1000)
    assert env.max_episode_steps >= 1200
    env.set_seed(4)
    rollout = env.rollout(env.max_episode_steps, make_expert("PutBackBlock-v1"), break_when_any_done=True)
    assert rollout[..., -1]["next", "success"].all()
    assert rollout.shape[-1] > 1000  # the wait really happened
    env.close()


def test_memory_free_expert_fails_where_memory_matters():
    """On the seeds the expert solves (``test_expert_solves_fixed_seeds``) the memory-free expert does everything
    up to the decision point, then guesses the pad: it succeeds or puts the block on a wrong pad, which the task
    judges a failure before its time limit; a time limit or any other way to fail does not pass."""
    env = make_env("PutBackBlock-v1", obs_mode="state")
    expert = make_expert("PutBackBlock-v1", memory_free=True, seed=0)
    outcomes = []
    for seed in (0, 1, 2):
        env.set_seed(seed)
        rollout = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)[0]
        last = rollout[-1]["next"]
        outcomes.append((bool(last["success"]), bool(last["fail"]), int(last["stage"]), rollout.shape[0]))
    assert all(s != f for s, f, _, _ in outcomes), outcomes  # each episode judged: a success or a failure
    assert any(f for _, f, _, _ in outcomes) and any(s for s, _, _, _ in outcomes), outcomes  # a guess either way
    assert all(stage >= 2 for _, _, stage, _ in outcomes), outcomes  # it did everything up to the decision point
    assert all(length < env.max_episode_steps for *_, length in outcomes), outcomes  # released, not timed out
    env.close()


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="unknown task id 'NoSuchTask-v0'.*PutBackBlock-v1"):
        make_env("NoSuchTask-v0")
    with pytest.raises(ValueError, match=r"unknown view\(s\) \['top'\]; available views: \['base', 'wrist'\]"):
        make_env("PutBackBlock-v1", views=("base", "top"))
    with pytest.raises(ValueError, match="unknown obs_mode 'depth'"):
        make_env("PutBackBlock-v1", obs_mode="depth")
    with pytest.raises(ValueError, match="no camera for view.*wrist.*base_camera"):
        make_env("PickCube-v1", robot_uids="panda")
    with pytest.raises(ValueError, match="no scripted expert for task 'PushT-v1'"):
        make_expert("PushT-v1")


def test_any_registered_maniskill_env_works():
    env = make_env("PullCube-v1", robot_uids="panda_wristcam", obs_mode="rgb", seed=0)
    td = env.rollout(2)
    assert td["observation", "wrist_image"].shape == (1, 2, 3, 64, 64)
    env.close()


def test_no_vulkan_device_is_a_clear_error():
    # SAPIEN 3.0 cannot load a robot without a Vulkan device, even with obs_mode="state"
    # (measured), so both modes must fail with the same clear message.
    code = (
        "from nativemem_rl.envs import make_env, NoRenderDeviceError\n"
        "for mode in ('rgb', 'state'):\n"
        "    try:\n"
        "        make_env('PutBackBlock-v1', obs_mode=mode)\n"
        "    except NoRenderDeviceError as e:\n"
        "        print('ERR', mode, e)\n"
    )
    env = {"VK_ICD_FILENAMES": "/nonexistent/icd.json", "PATH": "/usr/bin:/bin", "MS_LOG_LEVEL": "error"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    lines = [line for line in out.stdout.splitlines() if line.startswith("ERR")]
    assert len(lines) == 2 and all("mesa-vulkan-drivers" in line for line in lines), out.stdout + out.stderr


def test_table_finish_is_wood_or_plain_and_only_the_table_changes():
    frames = {}
    for table in ("plain", "wood"):
        env = make_env("PutBackBlock-v1", obs_mode="rgb", image_size=64, seed=0, table=table)
        frames[table] = env.reset()["observation", "image"][0].float()
        env.close()
    # the same scene (same seed), a different table top: the plain one is far more uniform
    assert not torch.equal(frames["plain"], frames["wood"])
    bottom = (slice(None), slice(56, 64), slice(0, 16))  # a corner of bare table in the base view
    assert frames["plain"][bottom].std() < 0.5 * frames["wood"][bottom].std()
    with pytest.raises(ValueError, match="table must be one of.*'marble'"):
        make_env("PutBackBlock-v1", table="marble")


def test_pick_cube_goal_the_instruction_names_is_in_the_camera_views():
    """ManiSkill hides PickCube's green goal from its cameras (its RL observations carry the goal as state);
    ours show it, as the instruction ("move it to the green target") asks: moving the goal changes the base view
    where green pixels appear, and nothing else in the frame."""
    from mani_skill.utils.structs import Pose

    env = make_env("PickCube-v1", obs_mode="rgb", image_size=64, seed=3)
    try:
        env.reset()
        frames = []
        for y in (-0.1, 0.1):  # on the table, in front of the robot, left then right
            env.base.goal_site.set_pose(Pose.create_from_pq(torch.tensor([[0.0, y, 0.05]])))
            frames.append(env._render_views()[("observation", "image")][0].float())
    finally:
        env.close()
    changed = (frames[0] - frames[1]).abs().sum(0) > 0
    assert changed.any()
    greenish = [(f[1] > f[0] + 40) & (f[1] > f[2] + 40) for f in frames]
    assert all(g.sum() >= 2 for g in greenish) and not torch.equal(greenish[0], greenish[1])
    assert not (changed & ~(greenish[0] | greenish[1])).sum() > 6  # the goal's own pixels and its edges only


def test_click_buttons_can_share_a_layout_between_consecutive_seeds_under_different_orders(tmp_path, capsys):
    """orders_per_layout=3: seeds 3j..3j+2 place the buttons alike and name orders with three different first
    buttons, so a layout never gives the order away; the default keeps one layout per seed."""
    import gymnasium as gym

    import nativemem_rl.envs.tasks  # noqa: F401  (registers the tasks)

    shared = gym.make("ClickButtons-v1", obs_mode="state", orders_per_layout=3)
    plain = gym.make("ClickButtons-v1", obs_mode="state")
    layouts, firsts, plain_layouts = [], [], []
    for seed in range(6):
        shared.reset(seed=seed)
        plain.reset(seed=seed)
        layouts.append(shared.unwrapped.button_xy[0].clone())
        firsts.append(int(shared.unwrapped.order[0, 0]))
        assert shared.unwrapped.instructions[0].startswith(
            f"press the {('red', 'green', 'blue')[firsts[-1]]}, then")
        plain_layouts.append(plain.unwrapped.button_xy[0].clone())
    shared.close(), plain.close()
    for group in (slice(0, 3), slice(3, 6)):
        assert all(torch.equal(xy, layouts[group][0]) for xy in layouts[group])
        assert sorted(firsts[group]) == [0, 1, 2]
    assert not torch.equal(layouts[0], layouts[3])
    assert len({tuple(xy.flatten().tolist()) for xy in plain_layouts}) == 6
    with pytest.raises(ValueError, match="orders_per_layout"):
        gym.make("ClickButtons-v1", obs_mode="state", orders_per_layout=4)
    from nativemem_rl.cli import main as cli_main

    assert cli_main(["collect", "--task", "PutBackBlock-v1", "--episodes", "1", "--orders-per-layout", "3",
                     "--out", str(tmp_path / "demos")]) == 2
    assert "'PutBackBlock-v1' takes no task_kwargs key(s) ['orders_per_layout']" in capsys.readouterr().err
    assert not (tmp_path / "demos").exists()  # refused before anything was written


def test_task_options_are_checked_over_the_env_class_chain_before_a_simulator_starts(tmp_path):
    """A task takes its own options and those of the classes it passes ``**kwargs`` up to (``delay_steps`` is
    every memory task's); a misspelt one is refused by the env, the collection config and its YAML file alike,
    naming the key and the task's options."""
    from nativemem_rl.collectors.collect import CollectConfig
    from nativemem_rl.envs.checks import check_task_options, task_options

    assert {"num_pads", "delay_steps", "table", "num_envs"} <= task_options("PutBackBlock-v1")
    assert "orders_per_layout" in task_options("ClickButtons-v1") and "delay_steps" in task_options("ClickButtons-v1")
    check_task_options("SwapBlocks-v1", ["settle_steps", "delay_steps"])
    with pytest.raises(ValueError, match=r"takes no option\(s\) \['delay_step'\]; its own options: .*'delay_steps'"):
        make_env("PutBackBlock-v1", obs_mode="state", delay_step=10)
    with pytest.raises(ValueError, match=r"collect config: task 'PickCube-v1' takes no task_kwargs key\(s\) \['num_pads'\]"):
        CollectConfig(task="PickCube-v1", episodes=1, out=str(tmp_path / "a"), task_kwargs={"num_pads": 3})
    config = tmp_path / "collect.yaml"
    config.write_text("task: ObserveAndPickup-v1\nepisodes: 1\nout: x\ntask_kwargs: {num_kind: 2, delay_steps: 4}\n")
    with pytest.raises(ValueError, match=r"\['num_kind'\]"):
        CollectConfig.from_yaml(config)
    kept = CollectConfig(task="PutBackBlock-v1", episodes=1, out=str(tmp_path / "b"),
                         task_kwargs={"delay_steps": 4, "max_episode_steps": 50})
    assert kept.task_kwargs["delay_steps"] == 4
