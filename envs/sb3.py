"""Stable-Baselines3 view of the tasks: a gymnasium env per simulator and SB3's own VecEnvs over it.

ManiSkill ships ``mani_skill.vector.wrappers.sb3.ManiSkillSB3VectorEnv``, but it wraps one
batched GPU simulator and hands SB3 ManiSkill's own ``"state"`` observation, which holds the
privileged object poses. On the CPU, ManiSkill simulates one env per process, so here a
single-env gymnasium env (``ManiSkillGymEnv``, the form SB3's ``check_env`` checks) wraps our
``ManiSkillEnv`` and SB3's ``SubprocVecEnv`` runs one per worker process. SB3's VecEnvs then
give the partial auto-reset SB3 expects: a finished sub-env is reset in place, its last
observation goes to ``infos[i]["terminal_observation"]`` and a time-limit end sets
``infos[i]["TimeLimit.truncated"]``.

Observations are what a learner may see: ``obs_mode="state"`` is ``("observation", "state")``
(qpos, TCP pose; never the ``("privileged", ...)`` keys the experts read), ``obs_mode="rgb"``
is the base camera as a channel-first uint8 ``Box(0, 255, (3, H, W))``, which SB3's
``CnnPolicy`` takes as it is.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from .maniskill_env import ACTION_DIM, VIEWS, ManiSkillEnv

REWARD_MODES = ("sparse", "dense")
SB3_OBS_MODES = ("state", "rgb")


def has_dense_reward(base_env) -> bool:
    """Whether a ManiSkill task implements ``compute_dense_reward`` (BaseEnv's raises NotImplementedError)."""
    from mani_skill.envs.sapien_env import BaseEnv

    return type(base_env).compute_dense_reward is not BaseEnv.compute_dense_reward


class ManiSkillGymEnv(gym.Env):
    """One task simulator as a plain gymnasium env (numpy in, numpy out, no batch dimension).

    Args:
        task: a registered ManiSkill3 id (ours or ManiSkill's own).
        obs_mode: ``"state"`` (learner-visible proprioception, float32 [S]) or ``"rgb"``
            (one camera, uint8 [3, H, W]).
        view: the camera of ``obs_mode="rgb"``, a key of ``VIEWS``.
        reward_mode: ``"sparse"`` is the env's reward (1 on success); ``"dense"`` is the task's own
            normalised dense reward (for the memory tasks (stage - 2 fail) / 3), available only where
            the task implements ``compute_dense_reward``.
        Other keyword arguments go to ``ManiSkillEnv`` (``image_size``, ``sim_backend``,
        ``max_episode_steps``, task options such as ``delay_steps``).

    ``info`` of every reset and step holds ``success``, ``fail``, ``stage`` and ``is_success`` (the key
    SB3's Monitor and EvalCallback read).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str, *, obs_mode: str = "state", view: str = "base", reward_mode: str = "sparse",
                 image_size: int = 64, **env_kwargs):
        if obs_mode not in SB3_OBS_MODES:
            raise ValueError(f"unknown obs_mode {obs_mode!r}; choose one of {SB3_OBS_MODES}")
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"unknown reward_mode {reward_mode!r}; choose one of {REWARD_MODES}")
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; available views: {list(VIEWS)}")
        self.task, self.obs_mode, self.reward_mode = task, obs_mode, reward_mode
        self._key = ("observation", "state") if obs_mode == "state" else VIEWS[view][1]
        self.env = ManiSkillEnv(task, num_envs=1, unbatched=True, obs_mode=obs_mode, image_size=image_size,
                                views=(view,), **env_kwargs)
        if reward_mode == "dense" and not has_dense_reward(self.env.base):
            self.env.close()
            raise ValueError(f"reward_mode='dense': task {task!r} implements no dense reward; use 'sparse'")
        self.max_episode_steps = self.env.max_episode_steps
        spec = self.env.observation_spec[self._key]
        if obs_mode == "state":
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=tuple(spec.shape), dtype=np.float32)
        else:
            self.observation_space = spaces.Box(0, 255, shape=tuple(spec.shape), dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    def _obs(self, td) -> np.ndarray:
        return td.get(self._key).cpu().numpy().astype(self.observation_space.dtype, copy=True)

    @staticmethod
    def _info(td) -> dict:
        success = bool(td.get("success"))
        return {"success": success, "is_success": success, "fail": bool(td.get("fail")),
                "stage": int(td.get("stage"))}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
        td = self.env.reset()
        return self._obs(td), self._info(td)

    def step(self, action):
        action = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(ACTION_DIM), device=self.env.device)
        action = action.clamp(-1.0, 1.0)
        out = self.env.step(TensorDict({"action": action}, batch_size=[], device=self.env.device)).get("next")
        if self.reward_mode == "dense":
            base = self.env.base
            reward = float(base.compute_normalized_dense_reward(obs=None, action=action[None], info=base.evaluate()))
        else:
            reward = float(out.get("reward"))
        return self._obs(out), reward, bool(out.get("terminated")), bool(out.get("truncated")), self._info(out)

    def close(self):
        if not self.env.is_closed:
            self.env.close()


def _worker_env(task: str, kwargs: dict) -> gym.Env:
    """Built inside an SB3 worker process: one torch thread there, as for every env worker here."""
    torch.set_num_threads(1)
    return ManiSkillGymEnv(task, **kwargs)


def make_sb3_vec_env(task: str, n_envs: int = 1, obs_mode: str = "state", *, seed: int | None = None,
                     vec_env: str = "auto", **env_kwargs):
    """An SB3 ``VecEnv`` of ``n_envs`` ``ManiSkillGymEnv`` s.

    ``vec_env``: ``"subproc"`` (SB3's ``SubprocVecEnv``, one process per simulator, spawned: call it
    under ``if __name__ == "__main__":`` in a script), ``"dummy"`` (``DummyVecEnv``, all in this
    process) or ``"auto"`` (dummy for one env, subproc for more). Each env is wrapped in SB3's
    ``Monitor`` (episode return, length and ``is_success`` for SB3's logs). ``seed`` seeds
    sub-env ``i`` with ``seed + i`` at the first reset. Other keyword arguments go to
    ``ManiSkillGymEnv``.
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    kinds = {"auto": SubprocVecEnv if n_envs > 1 else DummyVecEnv, "subproc": SubprocVecEnv, "dummy": DummyVecEnv}
    if vec_env not in kinds:
        raise ValueError(f"unknown vec_env {vec_env!r}; choose one of {list(kinds)}")
    if obs_mode not in SB3_OBS_MODES:
        raise ValueError(f"unknown obs_mode {obs_mode!r}; choose one of {SB3_OBS_MODES}")
    ManiSkillEnv.validate_args(task, obs_mode=obs_mode)
    cls = kinds[vec_env]
    kwargs = dict(env_kwargs, obs_mode=obs_mode)
    make = functools.partial(_worker_env, task, kwargs) if cls is SubprocVecEnv else \
        functools.partial(ManiSkillGymEnv, task, **kwargs)
    return make_vec_env(make, n_envs=n_envs, seed=seed, vec_env_cls=cls,
                        vec_env_kwargs={"start_method": "spawn"} if cls is SubprocVecEnv else None,
                        monitor_kwargs={"info_keywords": ("is_success",)})


__all__ = ["ManiSkillGymEnv", "make_sb3_vec_env", "has_dense_reward", "REWARD_MODES"]
