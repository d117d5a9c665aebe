"""MCAP episode folders as ManiSkill's trajectory format (``.h5`` + ``.json``): the export, and the layout.

The layout is the one ManiSkill's ``RecordEpisode`` wrapper writes (``mani_skill/utils/wrappers/record.py``) and
``mani_skill/trajectory/replay_trajectory.py``, ``dataset.py`` and ``convert_to_lerobot.py`` read. Export writes
one pair per task, ``OUT/<task>/trajectory.h5`` and ``trajectory.json`` (a file holds the episodes of one env)::

    trajectory.json   env_info: env_id, env_kwargs (those gym.make takes), max_episode_steps; commit_info;
                      source_type / source_desc; episodes: episode_id, episode_seed, control_mode,
                      elapsed_steps, reset_kwargs {seed, options}, success, fail, and ``nativemem`` (the
                      episode file's own metadata)
    trajectory.h5     traj_<episode_id>/ actions [T, A] float32; terminated, truncated, success, fail [T] bool;
                      rewards [T] float32; env_states/ actors/<name> [T+1, 13], articulations/<name>
                      [T+1, 13 + 2 dof], task/<name> [T+1, d] (a memory task's progress: what
                      ``get_state_dict()`` returns, ``envs/tasks/common.py``); obs: the state observation
                      [T+1, D] of obs_mode "state", or with frames the dict of obs_mode "rgb" (agent/qpos,
                      agent/qvel, extra/..., sensor_data/<camera>/rgb [T+1, H, W, 3] uint8); and
                      nativemem/expert_action [T, A] where the episode has expert labels

``env_id`` is written as ``nativemem_rl.envs:<task>``, gymnasium's ``module:id`` form: ``gym.make`` imports this
package first, which registers the tasks, so ManiSkill's tools run on the files as they are, e.g.
``python -m mani_skill.trajectory.replay_trajectory --traj-path OUT/<task>/trajectory.h5 --use-env-states``.
The episodes are reset with their own seeds, so a replay of the actions alone starts where the episode did.

``maniskill_import`` reads such files (ours, or ones ManiSkill's tools wrote) back into episode files.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch

from nativemem_rl.envs import VIEWS, ManiSkillEnv
from nativemem_rl.envs.rendering import resolve_render_backend
from .dataset import episode_files
from .folder_lock import make_folder
from .mcap_episodes import EpisodeFileError, read_episode, read_metadata
from .replay import episode_states, recorded_views, replay_env

TRAJECTORY = "trajectory"  # OUT/<task>/trajectory.h5 and .json, as ManiSkill's demonstrations are laid out
ENV_MODULE = "nativemem_rl.envs"  # imported by gym.make("nativemem_rl.envs:<task>"), which registers the tasks
CAMERAS = {view: sensor for view, (sensor, _) in VIEWS.items()}
# what an episode file's metadata holds that the file itself works out (write_episode)
DERIVED_META = ("format_version", "length", "views", "topics", "image_format", "sim_state_dim", "packages")


def _leaf_paths(state: dict, prefix=()) -> list[tuple[str, ...]]:
    """The leaves of a state dict in the order ``flatten_state_dict`` (``get_state()``) lays them out."""
    out = []
    for key, value in state.items():
        out += _leaf_paths(value, (*prefix, key)) if isinstance(value, dict) else [(*prefix, key)]
    return out


def state_layout(env: ManiSkillEnv) -> list[tuple[tuple[str, ...], int]]:
    """(path, width) of every leaf of the env's state dict (the env is reset first)."""
    env.reset()
    state = env.base.get_state_dict()
    return [(path, int(_at(state, path).reshape(1, -1).shape[-1])) for path in _leaf_paths(state)]


def _plain(value):
    """JSON of what ``env.spec.kwargs`` holds; a value that is no JSON (a shader config object) is left out."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if _plain(v) is not _OMIT}
    try:
        json.dumps(value)
    except TypeError:
        return _OMIT
    return value


_OMIT = object()


def env_info(env: ManiSkillEnv, *, frames: bool) -> dict:
    """``env_info`` as ``RecordEpisode`` writes it (``parse_env_info`` of the gym env), with the observation mode
    of what the file holds and the render backend a replay with cameras needs."""
    from mani_skill.utils.wrappers.record import parse_env_info

    info = parse_env_info(env._gym_env)
    kwargs = _plain(info["env_kwargs"])
    kwargs["obs_mode"] = "rgb" if frames else "state"
    if kwargs.get("render_backend") == "none":  # what a state-mode env was given; a replay may want cameras
        kwargs["render_backend"] = resolve_render_backend("auto", "rgb")
    return {"env_id": f"{ENV_MODULE}:{env.task}", "env_kwargs": kwargs, "max_episode_steps": env.max_episode_steps}


# -- export --------------------------------------------------------------------------------------------------
def export_maniskill(src: str | Path, out: str | Path) -> list[Path]:
    """Write the MCAP episode folder ``src`` as ManiSkill trajectory files in ``out`` (a new or empty folder):
    ``out/<task>/trajectory.h5`` + ``.json`` per task. -> the ``.h5`` files written."""
    src, out = Path(src), Path(out)
    files = episode_files(src)
    if not files:
        raise FileNotFoundError(f"{src}: no episode_*.mcap files to export")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty folder; give a new one")
    by_task: dict[str, list] = {}
    for path in files:  # every file checked for states before anything is written
        meta = read_metadata(path)
        if "sim_state_dim" not in meta:
            raise EpisodeFileError(path, "holds no /sim/state channel (written before episodes recorded the env "
                                         "state): a ManiSkill trajectory needs the env state of every frame")
        by_task.setdefault(meta["task"], []).append((path, meta))
    tmp = out.with_name(f".{out.name}.exporting")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        written = [_export_task(items, tmp / task) for task, items in by_task.items()]
        make_folder(out.parent)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / p.relative_to(tmp) for p in written]


def _same_env(items: list) -> None:
    """One ManiSkill file, one env: the episodes of a task must share their options (and views, size)."""
    first_path, first = items[0]
    for path, meta in items[1:]:
        for key in ("env_kwargs", "views"):
            if meta.get(key) != first.get(key):
                raise EpisodeFileError(path, f"has {key}={meta.get(key)!r}, {first_path.name} {first.get(key)!r}: "
                                             "a ManiSkill trajectory file holds the episodes of one env; export "
                                             "them from separate folders")


def _export_task(items: list, folder: Path) -> Path:
    import h5py
    from mani_skill import get_commit_info
    from mani_skill.utils.io_utils import dump_json

    _same_env(items)
    meta0 = items[0][1]
    views = recorded_views(meta0)
    env = replay_env(meta0)
    try:
        layout = state_layout(env)
        folder.mkdir(parents=True)
        h5_path = folder / f"{TRAJECTORY}.h5"
        episodes = []
        with h5py.File(h5_path, "w") as h5:
            for i, (path, meta) in enumerate(items):
                episodes.append(_export_episode(h5.create_group(f"traj_{i}", track_order=True), i, path, env,
                                                layout, views))
        policies = sorted({str(m.get("policy", "")) for _, m in items})
        dump_json(folder / f"{TRAJECTORY}.json", {
            "env_info": env_info(env, frames=bool(views)), "commit_info": get_commit_info(), "episodes": episodes,
            "source_type": ",".join(policies),
            "source_desc": f"nativemem_rl episode files ({len(items)}) exported by nativemem dataset export"},
            indent=2)
    finally:
        env.close()
    return h5_path


def _export_episode(group, episode_id: int, path: Path, env: ManiSkillEnv, layout, views) -> dict:
    episode, meta = read_episode(path)
    states = episode_states(path, episode)
    width = sum(w for _, w in layout)
    if states.shape[-1] != width:
        raise EpisodeFileError(path, f"its states hold {states.shape[-1]} numbers, an env of its task and options "
                                     f"{width}: it was recorded with another version of the task")
    nxt = episode.get("next")
    group.create_dataset("actions", data=episode.get("action").numpy().astype(np.float32))
    for name in ("terminated", "truncated", "success", "fail"):
        group.create_dataset(name, data=nxt.get(name).reshape(-1).numpy().astype(bool))
    group.create_dataset("rewards", data=nxt.get("reward").reshape(-1).numpy().astype(np.float32))
    start, states_group = 0, group.create_group("env_states", track_order=True)
    for leaf, w in layout:
        _dataset(states_group, leaf, states[:, start:start + w].numpy())
        start += w
    _write_obs(group, env, states, episode, views)
    if ("expert", "action") in episode.keys(include_nested=True):
        _dataset(group, ("nativemem", "expert_action"), episode.get(("expert", "action")).numpy())
    return {"episode_id": episode_id, "episode_seed": meta.get("seed"), "control_mode": env.base.control_mode,
            "elapsed_steps": int(episode.shape[0]), "reset_kwargs": {"options": {}, "seed": meta.get("seed")},
            "success": bool(nxt.get("success")[-1]), "fail": bool(nxt.get("fail")[-1]),
            "nativemem": {k: v for k, v in meta.items() if k not in DERIVED_META}}


def _write_obs(group, env: ManiSkillEnv, states: torch.Tensor, episode, views) -> None:
    """``obs`` as ManiSkill's obs_mode "state" (no frames) or "rgb" (frames) gives it, at every stored state."""
    base, rows = env.base, []
    for state in states:
        base.set_state(state.reshape(1, -1).to(base.device))
        info = base.get_info()
        rows.append(base._get_obs_state_dict(info) if views else base.get_obs(info))
    if not views:
        group.create_dataset("obs", data=torch.cat(rows).float().cpu().numpy())
        return
    obs = group.create_group("obs", track_order=True)
    for leaf in _leaf_paths(rows[0]):  # agent/qpos, agent/qvel, extra/...
        _dataset(obs, leaf, torch.cat([_at(r, leaf) for r in rows]).cpu().numpy())
    for view in views:  # as RecordEpisode stores frames: [T+1, H, W, 3] uint8, gzip 5
        key = VIEWS[view][1]
        frames = torch.cat([episode.get(key), episode.get(("next", *key))[-1:]]).permute(0, 2, 3, 1)
        _dataset(obs, ("sensor_data", CAMERAS[view], "rgb"), frames.contiguous().numpy(), compression="gzip",
                 compression_opts=5)


def _at(tree: dict, leaf: tuple[str, ...]):
    for key in leaf:
        tree = tree[key]
    return tree


def _dataset(group, leaf: tuple[str, ...], data, **options) -> None:
    """``group[leaf]`` = data, with the groups on the way created in order (as RecordEpisode's ``track_order``)."""
    for key in leaf[:-1]:
        group = group[key] if key in group else group.create_group(key, track_order=True)
    group.create_dataset(leaf[-1], data=data, **options)


def export_cmd(args) -> int:
    """``nativemem dataset export --format maniskill DATA OUT``."""
    out = args.dest or args.out
    if not out:
        raise SystemExit("dataset export needs the new folder: nativemem dataset export --format maniskill DATA OUT")
    for path in export_maniskill(args.dir, out):
        print(f"ManiSkill trajectory {path} (+ {path.with_suffix('.json').name})")
    return 0


__all__ = ["export_maniskill", "env_info", "state_layout", "TRAJECTORY", "ENV_MODULE", "CAMERAS", "DERIVED_META"]
