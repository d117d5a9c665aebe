"""Stable-Baselines3: check_env on the single-env form, SB3 VecEnv auto-reset semantics with 2 worker
processes, and the PPO baseline trained through the CLI and measured by the evaluator."""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from tensordict import TensorDict

from nativemem_rl.baselines.sb3_policy import SB3Policy
from nativemem_rl.cli import main
from nativemem_rl.envs import make_sb3_vec_env
from nativemem_rl.envs.maniskill_env import episode_seed
from nativemem_rl.envs.sb3 import ManiSkillGymEnv
from nativemem_rl.eval.episodes import HELDOUT_SEED
from tiny_models import one_thread  # noqa: F401  (module fixture)

TASK = "PutBackBlock-v1"
TCP_Z = 9 + 2  # state = qpos (9), TCP pose (x, y, z, quaternion)


@pytest.mark.parametrize("obs_mode", ["state", "rgb"])
def test_check_env_passes_on_the_single_env_form(obs_mode):
    env = ManiSkillGymEnv(TASK, obs_mode=obs_mode, image_size=64)
    try:
        check_env(env)  # raises on any violation of the gymnasium / SB3 API
        obs, info = env.reset(seed=5)
        if obs_mode == "state":
            # the learner-visible state (qpos 9 + TCP pose 7), not the privileged object poses
            assert env.observation_space.shape == (16,) and obs.dtype == np.float32
            assert np.array_equal(obs, env.reset(seed=5)[0])
        else:
            assert env.observation_space.shape == (3, 64, 64) and obs.dtype == np.uint8 and obs.max() > obs.min()
        assert info == {"success": False, "is_success": False, "fail": False, "stage": 0}
        _, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        assert set(info) >= {"success", "fail", "stage"} and isinstance(reward, float)
    finally:
        env.close()


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="'depth'"):
        make_sb3_vec_env(TASK, 1, "depth")
    with pytest.raises(ValueError, match="'threads'"):
        make_sb3_vec_env(TASK, 1, vec_env="threads")
    with pytest.raises(ValueError, match="NoSuchTask"):
        make_sb3_vec_env("NoSuchTask-v1", 1)
    with pytest.raises(ValueError, match="n_envs"):
        make_sb3_vec_env(TASK, 0)
    assert isinstance(make_sb3_vec_env(TASK, 1, max_episode_steps=3), DummyVecEnv)


@pytest.mark.timeout(300)
def test_vec_env_resets_finished_sub_envs_only_and_keeps_their_terminal_observation():
    venv = make_sb3_vec_env(TASK, 2, "state", seed=0, max_episode_steps=4)
    try:
        assert isinstance(venv, SubprocVecEnv) and venv.num_envs == 2
        first = venv.reset()
        up = np.tile(np.array([0.0, 0.0, 1.0, 1.0], np.float32), (2, 1))  # move the hand up: the state changes
        obs, _, dones, infos = venv.step(up)
        venv.env_method("reset", indices=[1])  # env 1 now runs one step behind env 0
        for _ in range(3):
            obs, rewards, dones, infos = venv.step(up)
        assert dones.tolist() == [True, False]  # env 0 hit its 4-step limit, env 1 is at step 3
        assert infos[0]["TimeLimit.truncated"] and "terminal_observation" in infos[0]
        assert "terminal_observation" not in infos[1] and not infos[1]["TimeLimit.truncated"]
        assert infos[0]["episode"]["l"] == 4 and {"success", "stage", "fail", "is_success"} <= set(infos[0])
        # obs[0] is already the first observation of the next episode (hand back down near the start
        # height); the last observation of the old one, 4 steps up, is in the info
        z = TCP_Z
        assert abs(obs[0][z] - first[0][z]) < 0.05 and infos[0]["terminal_observation"][z] - obs[0][z] > 0.08
        assert obs[1][z] - first[1][z] > 0.06  # env 1 was not reset: 3 steps up
        obs, _, dones, infos = venv.step(up)
        assert dones.tolist() == [False, True]
        assert infos[1]["terminal_observation"][z] - obs[1][z] > 0.08 and "terminal_observation" not in infos[0]
        assert infos[1]["episode"]["l"] == 4
    finally:
        venv.close()


STEPS, LIMIT = 512, 30  # two PPO rollouts of 2 envs x 128 steps; about 17 training episodes


@pytest.mark.timeout(400)
def test_ppo_baseline_trains_saves_and_is_evaluated_like_the_vlas(tmp_path):
    out = tmp_path / "sb3"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):  # 2 SubprocVecEnv workers to train; the evaluation in this process
        assert main(["sb3-baseline", "--task", TASK, "--algo", "ppo", "--steps", str(STEPS), "--out", str(out),
                     "--n-envs", "2", "--n-steps", "128", "--batch-size", "64", "--n-epochs", "2",
                     "--max-episode-steps", str(LIMIT), "--eval-episodes", "3", "--eval-envs", "1",
                     "--no-progress"]) == 0
    summary = json.loads(stdout.getvalue().strip().splitlines()[-1])
    train = summary["train"]
    assert train["steps"] >= STEPS and train["steps_per_s"] > 0
    assert train["train_episodes_recent"] >= STEPS // LIMIT - 2  # episodes ended and were reset during training
    report = json.loads((out / "eval.json").read_text())
    # the evaluator's format: held-out episodes 0..2 of its seed, CI, stage rates, one reason per failure
    assert report["episodes"] == 3 and report["seed"] == HELDOUT_SEED and report["kind"] == "sb3"
    assert [e["seed"] for e in report["episode_records"]] == [episode_seed(i, HELDOUT_SEED) for i in range(3)]
    assert 0.0 <= report["ci_low"] <= report["success_rate"] <= report["ci_high"] <= 1.0
    assert set(report["stage_success"]) == {"S1", "S2", "S3"}
    assert sum(report["failures"].values()) == sum(not e["success"] for e in report["episode_records"])
    assert all(e["length"] <= LIMIT for e in report["episode_records"])
    assert (out / "eval.md").is_file() and summary["eval"]["success_rate"] == report["success_rate"]
    # the saved model is the trained one (not the initial weights) and runs as a TensorDict policy
    model = PPO.load(out / "model.zip", device="cpu")
    fresh = PPO("MlpPolicy", make_sb3_vec_env(TASK, 1, max_episode_steps=3), seed=0, device="cpu")
    trained_w = torch.cat([p.flatten() for p in model.policy.parameters()])
    fresh_w = torch.cat([p.flatten() for p in fresh.policy.parameters()])
    fresh.get_env().close()
    assert trained_w.shape == fresh_w.shape and not torch.equal(trained_w, fresh_w)
    td = SB3Policy(model)(TensorDict({("observation", "state"): torch.randn(2, 16)}, batch_size=[2]))
    assert td["action"].shape == (2, 4) and td["action"].abs().max() <= 1.0
