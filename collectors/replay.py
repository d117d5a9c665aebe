"""Replay and re-render stored episodes from the env state of every frame (the ``/sim/state`` channel).

An episode file written with states (``collectors/mcap_episodes.py``) holds ``env.get_state()`` of each
frame 0..T: the physics and, for a memory task, its progress (``envs/tasks/common.py``). Setting that
state in an env made with the episode's task and options brings back the moment exactly:

- ``replay_episode(path)`` sets each stored state and calls ``evaluate()``: the stage, success and fail
  of every frame, to compare with the ones the file recorded (``stored_outcomes``);
- ``render_episode(path, out_path, image_size=...)`` writes the episode again with camera frames rendered
  from its states (at another size, other views), everything else copied; ``render.render_dataset`` does a
  whole folder, in worker processes and resumably.

A file without states (written before they were recorded) cannot be replayed: both refuse it with an
``EpisodeFileError`` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase

from nativemem_rl.envs import VIEWS, ManiSkillEnv
from .mcap_episodes import CAMERA_TOPICS, SIM_STATE_KEY, EpisodeFileError, read_episode, write_episode

OUTCOMES = ("stage", "success", "fail")
# env_kwargs an episode records that are the wrapper's, not the task's
WRAPPER_KWARGS = ("obs_mode", "image_size")


def episode_states(path: str | Path, episode: TensorDictBase) -> torch.Tensor:
    """[T+1, D] the env state of every frame of ``episode`` (read from ``path``)."""
    if SIM_STATE_KEY not in episode.keys(include_nested=True):
        raise EpisodeFileError(path, "holds no /sim/state channel (written before episodes recorded the env "
                                     "state), so it cannot be replayed or re-rendered")
    return torch.cat([episode.get(SIM_STATE_KEY), episode.get(("next", *SIM_STATE_KEY))[-1:]])


def stored_outcomes(episode: TensorDictBase) -> dict[str, torch.Tensor]:
    """{stage, success, fail}: [T+1] of frames 0..T as the episode recorded them."""
    return {k: torch.cat([episode.get(k)[:1].reshape(-1), episode.get(("next", k)).reshape(-1)]) for k in OUTCOMES}


def replay_env(meta: dict, *, obs_mode: str = "state", image_size: int | None = None,
               views=None, record_sim_state: bool = False) -> ManiSkillEnv:
    """A single env of the episode's task and options (``meta`` is its metadata)."""
    env_kwargs = dict(meta.get("env_kwargs", {}))
    size = image_size or env_kwargs.get("image_size", 64)
    task_kwargs = {k: v for k, v in env_kwargs.items() if k not in WRAPPER_KWARGS}
    extra = {} if views is None else {"views": tuple(views)}
    return ManiSkillEnv(meta["task"], obs_mode=obs_mode, image_size=size, record_sim_state=record_sim_state,
                        **extra, **task_kwargs)


def _set_state(path, env: ManiSkillEnv, state: torch.Tensor) -> None:
    width = env.base.get_state().shape[-1]
    if state.shape[-1] != width:
        raise EpisodeFileError(path, f"its states hold {state.shape[-1]} numbers, an env of its task and options "
                                     f"{width}: it was recorded with another version of the task")
    env.base.set_state(state.reshape(1, -1).to(env.base.device))


def replay_episode(path: str | Path, env: ManiSkillEnv | None = None) -> dict[str, torch.Tensor]:
    """{stage, success, fail}: [T+1] ``evaluate()`` at each stored state of the episode in ``path``."""
    episode, meta = read_episode(path)
    states = episode_states(path, episode)
    own = env is None
    env = replay_env(meta) if own else env
    try:
        rows = []
        for state in states:
            _set_state(path, env, state)
            info = env.base.evaluate()
            rows.append([info[k].reshape(-1)[0].long().cpu() for k in OUTCOMES])
    finally:
        if own:
            env.close()
    values = torch.tensor([[int(v) for v in row] for row in rows])
    return {"stage": values[:, 0], "success": values[:, 1].bool(), "fail": values[:, 2].bool()}


def recorded_views(meta: dict) -> list[str]:
    """The view names (``VIEWS``) whose frames an episode's file holds."""
    keys = [key for key, topic in CAMERA_TOPICS.items() if topic in meta.get("views", [])]
    return [name for name, (_, key) in VIEWS.items() if key in keys]


def render_episode(path: str | Path, out_path: str | Path, *, image_size: int, views=None,
                   env: ManiSkillEnv | None = None) -> Path:
    """Write the episode in ``path`` to ``out_path`` with camera frames of ``views`` (default: those it holds)
    rendered anew from its states; ``env`` (made by ``replay_env`` with these views and size) is reused."""
    episode, meta = read_episode(path)
    states = episode_states(path, episode)
    views = list(views or recorded_views(meta))
    if not views:
        raise EpisodeFileError(path, "holds no camera view to render")
    own = env is None
    env = replay_env(meta, obs_mode="rgb", image_size=image_size, views=views) if own else env
    try:
        frames: dict = {}
        for state in states:
            _set_state(path, env, state)
            for key, frame in env._render_views().items():
                frames.setdefault(key, []).append(frame[0].cpu())
    finally:
        if own:
            env.close()
    episode = episode.exclude(*[key for key in CAMERA_TOPICS if key not in frames],
                              *[("next", *key) for key in CAMERA_TOPICS if key not in frames])
    for key, stack in frames.items():
        stack = torch.stack(stack)
        episode.set(key, stack[:-1])
        episode.set(("next", *key), stack[1:])
    env_kwargs = {**meta.get("env_kwargs", {}), "obs_mode": "rgb", "image_size": int(image_size)}
    new_meta = {k: v for k, v in meta.items() if k not in ("format_version", "length", "views", "topics",
                                                           "image_format", "sim_state_dim", "render_later")}
    new_meta.update(env_kwargs=env_kwargs, rendered_from=str(Path(path).name))
    return write_episode(out_path, episode.exclude("language_instruction"), new_meta,
                         image_format=meta.get("image_format", "png"))
