"""ManiSkill trajectory files (``.h5`` + ``.json``, ``maniskill_trajectory``) into a folder of episode files.

``import_maniskill(src, out)`` reads such a pair (ours, or one ManiSkill wrote for one of these tasks, e.g.
``replay_trajectory --save-traj``): every frame's ``env_states`` is set in an env of the task and the env's own
observation of that state is read (proprioception, scene labels, stage, success, the instruction), so an
imported episode is what a collection would have stored; actions, the terminated / truncated flags, the rewards
(the env's, of the task's reward mode, where the file has none) and the env states the episode file keeps come
from the file. Camera frames come from
``obs/sensor_data/<camera>/rgb`` where the file has them; an episode without them is written as a
``--render-later`` episode (``frames_later``), for ``nativemem dataset render``. A file whose states lack a part
of the env's state (a memory task's progress, ``env_states/task``, say) is refused naming the file and the
trajectory: its stages could not be known. Files are named by each episode's own index (ours) or its
``episode_id``, written into a scratch folder renamed to ``out`` once all are complete.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from nativemem_rl.envs import VIEWS, ManiSkillEnv
from nativemem_rl.envs.maniskill_env import CONTROL_MODE
from . import frames_later
from .collect import CONTROL_FREQ, stored_episode
from .maniskill_trajectory import CAMERAS, DERIVED_META, state_layout
from .mcap_episodes import EpisodeFileError, read_metadata, write_episode
from .replay import replay_env

# gym.make arguments of ManiSkill's own, not a task's option
MANISKILL_KWARGS = ("num_envs", "obs_mode", "control_mode", "reward_mode", "sim_backend", "render_backend",
                    "sensor_configs", "render_mode", "shader_dir", "human_render_camera_configs",
                    "viewer_camera_configs", "parallel_in_single_scene", "robot_uids", "enable_shadow")


def trajectory_files(src: str | Path) -> list[Path]:
    """``src`` itself (an ``.h5``) or every ``.h5`` under the folder ``src`` with its ``.json`` beside it."""
    src = Path(src)
    files = [src] if src.is_file() else sorted(p for p in src.rglob("*.h5") if p.with_suffix(".json").is_file())
    if not files:
        raise FileNotFoundError(f"{src}: no ManiSkill trajectory (an .h5 file with its .json beside it)")
    for path in files:
        if not path.with_suffix(".json").is_file():
            raise FileNotFoundError(f"{path}: its metadata {path.with_suffix('.json').name} is missing")
    return files


def import_maniskill(src: str | Path, out: str | Path, *, image_format: str = "png") -> list[Path]:
    """Write the episodes of the ManiSkill trajectory file(s) ``src`` as episode files into ``out`` (a new or
    empty folder), ``episode_NNNNNN.mcap`` by each episode's own index (ours) or its ``episode_id``."""
    out = Path(out)
    files = trajectory_files(src)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty folder; give a new one")
    tmp = out.with_name(f".{out.name}.importing")
    shutil.rmtree(tmp, ignore_errors=True)
    written: dict[str, str] = {}
    try:
        tmp.mkdir(parents=True)
        for path in files:
            _import_file(path, tmp, written, image_format)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / name for name in sorted(written)]


def _import_file(path: Path, folder: Path, written: dict, image_format: str) -> None:
    import h5py

    try:
        info = json.loads(path.with_suffix(".json").read_text())
        env_id = info["env_info"]["env_id"].rpartition(":")[2]  # "module:id" or the plain id
        kwargs, entries = info["env_info"].get("env_kwargs", {}), list(info["episodes"])
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as err:
        raise EpisodeFileError(path.with_suffix(".json"), f"is no ManiSkill trajectory metadata ({type(err).__name__}: "
                                                          f"{err}; it needs env_info.env_id and episodes)") from err
    envs: dict = {}
    try:
        try:
            h5 = h5py.File(path, "r")
        except OSError as err:
            raise EpisodeFileError(path, f"cannot be read as HDF5 ({err})") from err
        with h5:
            for entry in entries:
                where = f"{path}: traj_{entry['episode_id']}"
                if f"traj_{entry['episode_id']}" not in h5:
                    raise EpisodeFileError(where, "is listed in the .json but not in the .h5")
                meta = _episode_meta(env_id, kwargs, entry)
                key = json.dumps(meta["env_kwargs"], sort_keys=True)
                if key not in envs:
                    env = replay_env(meta, record_sim_state=True)
                    envs[key] = (env, state_layout(env))
                episode, meta = _import_episode(where, h5[f"traj_{entry['episode_id']}"], *envs[key], meta)
                name = f"episode_{int(meta.get('episode_index', entry['episode_id'])):06d}.mcap"
                if name in written:
                    raise EpisodeFileError(where, f"would be {name}, which {written[name]} is already")
                write_episode(folder / name, episode, meta, image_format=image_format)
                written[name] = where
    finally:
        for env, _ in envs.values():
            env.close()


def _episode_meta(env_id: str, kwargs: dict, entry: dict) -> dict:
    """The episode file's metadata: ours as exported, or made from ManiSkill's episode entry."""
    if "nativemem" in entry:
        return {k: v for k, v in entry["nativemem"].items() if k not in DERIVED_META}
    size = kwargs.get("sensor_configs", {}).get("width", 64)
    task_kwargs = {k: v for k, v in kwargs.items() if k not in MANISKILL_KWARGS}
    control = entry.get("control_mode")
    if control and control != CONTROL_MODE:
        task_kwargs["control_mode"] = control
    return {"task": env_id, "episode_index": int(entry["episode_id"]), "seed": entry.get("episode_seed"),
            "env_kwargs": {"obs_mode": "state", "image_size": size, **task_kwargs}, "controller": control,
            "control_freq": CONTROL_FREQ}


def _states(where: str, group, env: ManiSkillEnv, layout) -> torch.Tensor:
    """[T+1, D] flat env states of a trajectory's ``env_states``, in the env's own layout."""
    columns = []
    for leaf, width in layout:
        node = group
        for key in leaf:
            if key not in node:
                what = ("the task's progress, which a memory task's stages need" if leaf[0] == "task"
                        else "a part of the env's state")
                raise EpisodeFileError(where, f"env_states lacks {'/'.join(leaf)}: {what} (an env of "
                                              f"{env.task} has it)")
            node = node[key]
        value = np.asarray(node[:], dtype=np.float32)
        columns.append(torch.from_numpy(value.reshape(value.shape[0], -1)))
        if columns[-1].shape[-1] != width:
            raise EpisodeFileError(where, f"env_states/{'/'.join(leaf)} has {columns[-1].shape[-1]} numbers per "
                                          f"frame, an env of {env.task} {width}")
    return torch.cat(columns, -1)


def _import_episode(where: str, group, env: ManiSkillEnv, layout, meta: dict):
    for name in ("actions", "env_states", "terminated", "truncated"):
        if name not in group:
            raise EpisodeFileError(where, f"has no {name!r}")
    states = _states(where, group["env_states"], env, layout)
    actions = torch.from_numpy(np.asarray(group["actions"][:], dtype=np.float32))
    length = actions.shape[0]
    if states.shape[0] != length + 1 or actions.shape[-1] != env.action_dim:
        raise EpisodeFileError(where, f"{states.shape[0]} env states and {list(actions.shape)} actions; an "
                                      f"episode of {env.task} needs T+1 states and [T, {env.action_dim}] actions")
    frames, rewards = [], []
    for t, state in enumerate(states):  # the env's own observation (and reward) of every stored state
        env.base.set_state(state.reshape(1, -1).to(env.base.device))
        info = env.base.get_info()
        frames.append(env._observation(None, info).exclude("language_instruction"))
        if t:
            rewards.append(env.base.get_reward(None, actions[t - 1:t].to(env.base.device), info).reshape(1).float())
    instruction = env._instructions(info)[0]
    frames = torch.cat(frames)
    trajectory = frames[:-1].clone()
    trajectory.set("action", actions)
    nxt = frames[1:].clone()
    steps = {name: torch.from_numpy(np.asarray(group[name][:])).reshape(length, 1).bool()
             for name in ("terminated", "truncated")}
    nxt.update({**steps, "done": steps["terminated"] | steps["truncated"],
                "reward": (torch.from_numpy(np.asarray(group["rewards"][:], dtype=np.float32)).reshape(length, 1)
                           if "rewards" in group else torch.cat(rewards).cpu().reshape(length, 1))})
    zeros = torch.zeros(length, 1, dtype=torch.bool)
    trajectory.update({"done": zeros, "terminated": zeros.clone(), "truncated": zeros.clone()})
    trajectory.set("next", nxt)
    for root, rows in (((), states[:-1]), (("next",), states[1:])):  # the states as stored, not read back
        trajectory.set((*root, "privileged", "sim_state"), rows.to(trajectory.device))
    episode = stored_episode(trajectory)
    if "nativemem" in group and "expert_action" in group["nativemem"]:
        episode.set(("expert", "action"), torch.from_numpy(np.asarray(group["nativemem/expert_action"][:])))
    views = _read_frames(where, group, episode, length)
    meta = {**meta, "instruction": instruction, "success": bool(episode.get(("next", "success"))[-1]),
            "imported_from": where}
    meta.pop(frames_later.RENDER_LATER, None)
    if views:
        size = int(episode.get(VIEWS[views[0]][1]).shape[-1])
        meta["env_kwargs"] = {**meta.get("env_kwargs", {}), "obs_mode": "rgb", "image_size": size}
    else:  # the frames are drawn from the states later, like a --render-later collection's
        meta.update(frames_later.marker(VIEWS))
        meta["env_kwargs"] = {**meta.get("env_kwargs", {}), "obs_mode": "state"}
    return episode, meta


def _read_frames(where: str, group, episode: TensorDict, length: int) -> list[str]:
    """Set the camera frames the trajectory holds (``obs/sensor_data/<camera>/rgb``); -> their views."""
    views = []
    for view, camera in CAMERAS.items():
        name = f"obs/sensor_data/{camera}/rgb"
        if name in group:
            if group[name].ndim != 4 or group[name].shape[0] != length + 1 or group[name].shape[-1] != 3:
                raise EpisodeFileError(where, f"{name} has shape {list(group[name].shape)}, not "
                                              f"[{length + 1}, H, W, 3]")
            frames = torch.from_numpy(np.asarray(group[name][:], dtype=np.uint8)).permute(0, 3, 1, 2).contiguous()
            key = VIEWS[view][1]
            episode.set(key, frames[:length])
            episode.set(("next", *key), frames[1:length + 1])
            views.append(view)
    return views


def import_cmd(args) -> int:
    """``nativemem dataset import --format maniskill TRAJ.h5|FOLDER OUT``."""
    out = args.dest or args.out
    if not out:
        raise SystemExit("dataset import needs the new episode folder: nativemem dataset import --format maniskill "
                         "TRAJ.h5 OUT")
    written = import_maniskill(args.dir, out)
    later = sum(bool(read_metadata(p).get(frames_later.RENDER_LATER)) for p in written)
    hint = f"; {later} without camera frames: render them with nativemem dataset render {out} --out NEW"
    print(f"imported {len(written)} episode(s) into {out}" + (hint if later else ""))
    return 0


__all__ = ["import_maniskill", "trajectory_files"]
