"""Collect demonstrations (or policy rollouts) into one MCAP file per episode.

Episode ``i`` always gets the reset seed ``episode_seed(i, seed)``, whichever
worker plays it, so an interrupted collection resumed with ``resume=True``
completes the set with no duplicate and no gap. A task of a benchmark suite (``task_kwargs["suite"]``,
``nativemem collect --suite``) runs under the suite's controller, reward and wrappers with these collection
seeds, never the suite's evaluation seeds.

An episode the env marks invalid (``("privileged", "invalid")``: a simulation
blow-up) is never stored as a demonstration: index ``i`` gets
``episode_NNNNNN.invalid.json`` (the reason) instead of an MCAP file. Every index is then accounted for by exactly one of the two, so
resume neither replays it (its seed would blow up again) nor leaves a gap.

Collectors load no models: a checkpoint policy comes in as ``collect(cfg, learned=..., env_transform=...,
behaviour=...)``, built by ``nativemem_rl.eval.rollouts.collect`` with the memory queue the checkpoint was
trained with (``behaviour`` records that schedule in every episode, and a resume compares it).
"""

from __future__ import annotations

import json
import multiprocessing
import re
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm import tqdm
from torchrl.collectors import Collector
from torchrl.envs import Transform, TransformedEnv

from nativemem_rl.envs import SCENE_LABEL_KEY, VIEWS, scene_labels, strip_privileged
from nativemem_rl.envs.factory import WorkerLost, make_scheduled_env
from nativemem_rl.envs.maniskill_env import CONTROL_MODE, ENV_KEYWORDS, check_task, check_task_options, invalid_reason
from nativemem_rl.envs.seeding import reset_seed
from . import frames_later
from .disk import write_text
from .fields import from_dict
from .folder_lock import lock_folder
from .mcap_episodes import SIM_STATE_KEY, EpisodeFileError, read_metadata, write_episode
from .policies import SAMPLING, SCRIPTED, is_checkpoint, make_policy
from .supervise import DEFAULT_MAX_RESTARTS, Restarts, release_after_loss
from .video import write_episode_video

EPISODE_FILE = re.compile(r"^episode_(\d{6})\.mcap$")
INVALID_FILE = re.compile(r"^episode_(\d{6})\.invalid\.json$")
CONTROL_FREQ = 20  # ManiSkill's default control frequency for these tasks
VIDEO_DIR = "videos"  # --video N: mp4 files of the first N episodes, beside the episode files


def episode_path(out: Path, index: int) -> Path:
    return out / f"episode_{index:06d}.mcap"


def invalid_path(out: Path, index: int) -> Path:
    return out / f"episode_{index:06d}.invalid.json"


SCHEDULE_KEYS = ("memory_capacity", "memory_every")  # former fields; see CollectConfig.from_yaml


@dataclass
class CollectConfig:
    task: str
    episodes: int
    out: str
    workers: int = 1
    policy: str = "expert"
    expert_labels: bool = False
    resume: bool = False
    seed: int = 0
    obs_mode: str = "rgb"
    image_size: int = 64
    image_format: str = "png"
    jpeg_quality: int = 90
    task_kwargs: dict = field(default_factory=dict)
    progress: bool = True
    noise_std: float = 0.0      # expert policy: Gaussian noise on its motion (DART); pair with expert_labels
    beta: float = 0.0           # checkpoint policy: probability that the expert acts instead (DAgger)
    sampling: str = "random"    # checkpoint policy: chunks from Gaussian noise (random) or zero noise (deterministic)
    video: int = 0              # also write <out>/videos/episode_NNNNNN_S<stage>_<outcome>.mp4 of episodes 0..video-1
    max_restarts: int = DEFAULT_MAX_RESTARTS  # dead env workers survived per run (envs rebuilt, episodes replayed)
    render_later: bool = False  # no cameras now: states and all but the frames, rendered later (dataset render)
    # (a checkpoint's memory queue is not set here: it runs with the schedule it was trained with)

    def __post_init__(self):
        integers = ("episodes", "workers", "seed", "image_size", "jpeg_quality", "video", "max_restarts")
        bad = [f"{name}={getattr(self, name)!r} (must be an integer)" for name in integers
               if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int)]
        if bad:
            raise TypeError("collect config: " + "; ".join(bad))
        if not isinstance(self.task_kwargs, dict):
            raise TypeError(f"collect config: task_kwargs={self.task_kwargs!r} (must be a mapping of task options)")
        suite = self.task_kwargs.get("suite")
        try:
            if suite is not None:
                from nativemem_rl.envs.suites import suite_env_kwargs

                suite_env_kwargs(suite, self.task)  # registers the suite's tasks and checks the id
            check_task(self.task)
        except ValueError as err:
            raise ValueError(f"collect config: task: {err}") from err
        try:
            check_task_options(self.task, set(self.task_kwargs) - ENV_KEYWORDS, given_as="task_kwargs key")
        except ValueError as err:
            raise ValueError(f"collect config: {err}") from err
        if suite is not None and (self.policy in ("expert", "memory-free") or self.expert_labels or self.beta > 0):
            from nativemem_rl.envs.suites import suite_expert_error

            raise ValueError(f"collect config: no expert for suite {suite!r}: {suite_expert_error(suite, self.task)}")
        checks = [("episodes", self.episodes >= 1, ">= 1"), ("workers", self.workers >= 1, ">= 1"),
                  ("seed", self.seed >= 0, ">= 0"),
                  ("policy", self.policy in SCRIPTED or is_checkpoint(self.policy),
                   f"one of {list(SCRIPTED)} or a checkpoint folder"),
                  ("noise_std", self.noise_std >= 0, ">= 0"), ("beta", 0 <= self.beta <= 1, "in [0, 1]"),
                  ("sampling", self.sampling in SAMPLING, f"one of {list(SAMPLING)}"),
                  ("obs_mode", self.obs_mode in ("rgb", "state"), "'rgb' or 'state'"),
                  ("image_format", self.image_format in ("png", "jpeg"), "'png' or 'jpeg'"),
                  ("jpeg_quality", 1 <= self.jpeg_quality <= 100, "in 1..100"),
                  ("image_size", self.image_size >= 8, ">= 8"),
                  ("max_restarts", self.max_restarts >= 0, ">= 0"),
                  ("video", self.video >= 0 and (self.video == 0 or (self.obs_mode == "rgb" and not self.render_later)),
                   ">= 0, and 0 with obs_mode 'state' or render_later (no camera)"),
                  ("render_later", not (self.render_later and self.obs_mode == "state"),
                   "False with obs_mode 'state', which asks for no frames at all")]
        bad = [f"{name}={getattr(self, name)!r} (must be {rule})" for name, ok, rule in checks if not ok]
        if bad:
            raise ValueError("collect config: " + "; ".join(bad))
        try:
            self.reset_seed(self.episodes - 1)  # every reset seed must fit ManiSkill's seeding
        except ValueError as err:
            raise ValueError(f"collect config: {err}") from err

    def reset_seed(self, index: int) -> int:
        """The seed episode ``index`` is reset with (the env computes the same), which its file records."""
        return reset_seed(index, self.seed, self.task_kwargs.get("reset_seed_base"))

    def controller(self) -> str:
        """The control mode the episodes are played with: given, the suite's, or ours."""
        suite = self.task_kwargs.get("suite")
        if self.task_kwargs.get("control_mode"):
            return self.task_kwargs["control_mode"]
        if suite is not None:
            from nativemem_rl.envs.suites import suite_env_kwargs

            return suite_env_kwargs(suite, self.task)["control_mode"]
        return CONTROL_MODE

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> "CollectConfig":
        """YAML keys map 1:1 onto the fields; unknown keys or wrong types name the key."""
        from .yaml_errors import read_yaml_file

        values = read_yaml_file(path, "collect config") or {}
        if not isinstance(values, dict):
            raise ValueError(f"{path}: expected a mapping of CollectConfig fields")
        old = sorted(set(values) & set(SCHEDULE_KEYS))
        if old:
            raise KeyError(f"{path}: {old} are no collection settings any more: a checkpoint runs with the memory "
                           "schedule it was trained with (nativemem collect --capacity / --update-every check it)")
        if isinstance(values.get("task_kwargs"), dict) and "task_kwargs" in overrides:  # flags add task options
            overrides = {**overrides, "task_kwargs": {**values["task_kwargs"], **overrides["task_kwargs"]}}
        try:
            return from_dict(cls, {**values, **overrides})
        except (KeyError, TypeError, ValueError) as err:
            message = err.args[0] if isinstance(err, KeyError) and err.args else err
            raise type(err)(f"{path}: {message}") from err


@dataclass
class CollectResult:
    written: list[int]
    skipped_existing: int
    successes: int
    env_steps: int
    seconds: float
    invalid: dict[int, str] = field(default_factory=dict)  # episode index -> why it was not stored
    restarts: list[dict] = field(default_factory=list)  # one per dead env worker survived (see supervise.Restarts)

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / max(self.seconds, 1e-9)


def completed_indices(out: Path, cfg: CollectConfig, behaviour: dict | None = None) -> set[int]:
    """Episodes already on disk; stray temporary files of an interrupted run are removed. Each must have been
    collected with the same behaviour (``_behaviour`` plus the caller's ``behaviour``, e.g. the memory schedule)."""
    done, behaviour, env_kwargs = set(), {**_behaviour(cfg), **(behaviour or {})}, _env_kwargs(cfg)
    for tmp in [*out.glob(".episode_*.mcap.tmp"), *out.glob(".episode_*.invalid.json.tmp")]:
        tmp.unlink()
    for path in sorted([*out.glob("episode_*.mcap"), *out.glob("episode_*.invalid.json")]):
        match = EPISODE_FILE.match(path.name) or INVALID_FILE.match(path.name)
        if not match:
            continue
        if path.suffix == ".json":
            try:
                meta = json.loads(path.read_text())
            except json.JSONDecodeError as err:
                raise EpisodeFileError(path, f"not valid JSON ({err})") from err
        else:
            meta = read_metadata(path)
        if meta.get("task") != cfg.task or meta.get("collection_seed") != cfg.seed:
            raise EpisodeFileError(path, f"belongs to task {meta.get('task')!r} seed {meta.get('collection_seed')}, "
                                         f"not task {cfg.task!r} seed {cfg.seed}: use another --out")
        differs = {key: (meta[key], wanted) for key, wanted in behaviour.items()
                   if key in meta and not _same_setting(meta[key], wanted)}
        if "env_kwargs" in meta and meta["env_kwargs"] != env_kwargs:  # e.g. another time limit
            differs["env_kwargs"] = (meta["env_kwargs"], env_kwargs)
        later = bool(meta.get(frames_later.RENDER_LATER))
        if path.suffix == ".mcap" and later != cfg.render_later:  # frames now, or later: one of the two per folder
            differs["render_later"] = (later, cfg.render_later)
        if differs:  # a resumed set must come from one behaviour policy (e.g. one DAgger beta)
            found = ", ".join(f"{key}={was!r} (this run: {now!r})" for key, (was, now) in differs.items())
            raise EpisodeFileError(path, f"was collected with {found}: use another --out, or the same settings")
        done.add(int(match.group(1)))
    return done


def _behaviour(cfg: CollectConfig) -> dict:
    """What decides the recorded actions and labels; every episode of one folder must share it."""
    return {"policy": cfg.policy, "expert_labels": cfg.expert_labels, "noise_std": cfg.noise_std, "beta": cfg.beta,
            **({"sampling": cfg.sampling} if is_checkpoint(cfg.policy) else {})}


def _env_obs_mode(cfg: CollectConfig) -> str:
    """What the env renders: nothing for a ``render_later`` collection (its frames come from the states later)."""
    return "state" if cfg.render_later else cfg.obs_mode


def _frames_later(cfg: CollectConfig) -> dict:
    """A ``render_later`` episode's record of the views to render (``dataset render`` reads it, a build refuses it)."""
    return frames_later.marker(VIEWS) if cfg.render_later else {}


def _env_kwargs(cfg: CollectConfig) -> dict:
    """The env's settings as an episode file records them (a JSON round trip, so a resume compares like with like)."""
    return json.loads(json.dumps({"obs_mode": _env_obs_mode(cfg), "image_size": cfg.image_size, **cfg.task_kwargs}))


def _same_setting(recorded, wanted) -> bool:
    """Equal values; checkpoint folders compare as resolved paths (relative or absolute alike)."""
    if isinstance(wanted, str) and isinstance(recorded, str) and is_checkpoint(wanted):
        return Path(recorded).resolve() == Path(wanted).resolve()
    return recorded == wanted


def collect(cfg: CollectConfig, *, learned=None, env_transform: Transform | None = None,
            behaviour: dict | None = None) -> CollectResult:
    """Collect ``cfg.episodes`` episodes into ``cfg.out``.

    A checkpoint policy (``cfg.policy`` a folder) is loaded by the caller: ``learned`` is the module that acts
    (see ``policies.FirstActionOfChunk``), ``env_transform`` what it needs in the env (its memory queue), and
    ``behaviour`` (JSON) what else decides its actions, recorded in every episode and checked on resume."""
    if is_checkpoint(cfg.policy) and learned is None:
        raise ValueError(f"collect: policy {cfg.policy!r} is a checkpoint; collect it with nativemem_rl.eval.rollouts.collect "
                         "(or hand in learned= and env_transform=)")
    run = _Run(learned, env_transform, dict(behaviour or {}))
    out = Path(cfg.out)
    with lock_folder(out, f"nativemem collect {cfg.task}"):  # one writer per folder: a second one refuses
        return _collect_into(cfg, run, out)


def _collect_into(cfg: CollectConfig, run: "_Run", out: Path) -> CollectResult:
    existing = completed_indices(out, cfg, run.behaviour)
    if existing and not cfg.resume:
        raise FileExistsError(f"{out} already holds {len(existing)} episode(s); pass --resume to complete the set "
                              "or choose another --out")
    todo = [i for i in range(cfg.episodes) if i not in existing]
    invalid_before = {i for i in existing if invalid_path(out, i).is_file()}
    result = CollectResult(written=[], skipped_existing=len((existing - invalid_before) & set(range(cfg.episodes))),
                           successes=0, env_steps=0, seconds=0.0)
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), desc=f"collect {cfg.task}", unit="ep",
               disable=not cfg.progress)
    start = time.perf_counter()
    restarts = Restarts(cfg.max_restarts, f"collect {cfg.task} into {out}",
                        resume_hint=f"; the complete episode files in {out} are kept: the same collection with "
                                    "--resume plays only the missing ones")
    result.restarts = restarts.events
    passes = 0
    try:
        while todo and passes < 3:  # a pass can only miss an episode if a worker reset was spent elsewhere
            try:
                _collect_pass(cfg, run, out, todo, result, bar, start)
                passes += 1
            except WorkerLost as err:  # a dead worker: rebuild for the episodes left, replayed from their seeds
                done = set(result.written) | set(result.invalid)
                restarts.record(err, left=sum(1 for i in todo if i not in done))
            todo = [i for i in todo if i not in set(result.written) and i not in result.invalid]
    finally:
        bar.close()
    result.seconds = time.perf_counter() - start
    if todo:
        raise RuntimeError(f"collection into {out} left episodes {todo} unwritten")
    return result


@dataclass
class _Run:
    """What the caller of ``collect`` handed in besides the config."""
    learned: object
    env_transform: Transform | None
    behaviour: dict


def _collect_pass(cfg: CollectConfig, run: _Run, out: Path, todo: list[int], result: CollectResult, bar,
                  start: float):
    workers = max(1, min(cfg.workers, len(todo)))
    schedules = [todo[w::workers] for w in range(workers)]
    env = make_scheduled_env(cfg.task, schedules, seed=cfg.seed, obs_mode=_env_obs_mode(cfg), image_size=cfg.image_size,
                             record_sim_state=True,
                             **cfg.task_kwargs)
    policy = make_policy(cfg.policy, cfg.task, env.action_spec, seed=cfg.seed, expert_labels=cfg.expert_labels,
                         noise_std=cfg.noise_std, beta=cfg.beta, learned=run.learned)
    if run.env_transform is not None:  # e.g. the memory queue the policy reads, updated at its own rate
        env = TransformedEnv(env, run.env_transform.clone())
    collector = Collector(env, policy, frames_per_batch=64 * workers, total_frames=-1, trajs_per_batch=1,
                          traj_format="cat", auto_register_policy_transforms=False,
                          exploration_type=SAMPLING[cfg.sampling])
    wanted, unscheduled, interrupted, lost = set(todo), 0, False, False

    def on_ctrl_c(signum, frame):  # the workers ignore SIGINT: end them before anything waits on them
        _terminate_workers(env)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, on_ctrl_c) if threading.current_thread() is threading.main_thread() \
        else None
    try:
        for trajectory in collector:
            result.env_steps += trajectory.shape[0]
            index = int(trajectory["episode_index"][0])
            if index not in wanted:
                unscheduled += 1
                if unscheduled > 2 * workers + len(todo):
                    break
                continue
            if bool(trajectory["next", "privileged", "invalid"].any()):
                _record_invalid(cfg, out, index, trajectory, result, run.behaviour)
                wanted.discard(index)
                bar.update(1)
                if not wanted:
                    break
                continue
            episode = stored_episode(trajectory)
            success = bool(episode["next", "success"][-1])
            write_episode(episode_path(out, index), episode, {
                "task": cfg.task, "episode_index": index, "seed": cfg.reset_seed(index),
                "collection_seed": cfg.seed, **_behaviour(cfg), **run.behaviour,  # what a resume checks again
                "env_kwargs": _env_kwargs(cfg),
                "controller": cfg.controller(), "control_freq": CONTROL_FREQ,
                "instruction": episode["language_instruction"][0], "success": success, **_frames_later(cfg),
            }, image_format=cfg.image_format, jpeg_quality=cfg.jpeg_quality)
            if index < cfg.video:
                write_episode_video(out / VIDEO_DIR, index, episode, fps=CONTROL_FREQ)
            wanted.discard(index)
            result.written.append(index)
            result.successes += success
            bar.update(1)
            bar.set_postfix(success=f"{result.successes / len(result.written):.2f}",
                            steps_per_s=f"{result.env_steps / (time.perf_counter() - start):.1f}")
            if not wanted:
                break
    except KeyboardInterrupt:  # Ctrl-C: the written episodes are complete files; the workers hold nothing to keep
        interrupted = True
        _terminate_workers(env)
        raise
    except WorkerLost:  # the episodes in flight are dropped: the caller replays them in fresh envs
        lost = True
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        if lost:
            release_after_loss(env, collector)
        elif not interrupted:  # after a Ctrl-C the process ends: a polite close of the ended workers only waits
            collector.shutdown()
            if not env.is_closed:
                env.close()


def stored_episode(trajectory: TensorDictBase) -> TensorDictBase:
    """What an episode file keeps of a [T] trajectory of the env (``record_sim_state=True``): no privileged
    state but its scene labels and the env state of every frame."""
    episode = strip_privileged(trajectory.exclude("collector", "episode_index", "memory", "vla_action"))
    labels = scene_labels(trajectory.get("privileged"))
    if labels.shape[-1]:  # where things are at each step: a training label, never a policy input
        episode.set(SCENE_LABEL_KEY, labels)
    for root in ((), ("next",)):  # the env state of every frame, so the episode can be replayed
        episode.set((*root, *SIM_STATE_KEY), trajectory.get((*root, "privileged", "sim_state")))
    return episode


def _terminate_workers(env) -> None:
    """End the env worker processes at once (closing them politely mid-step takes ~10 s): this process's
    multiprocessing children, which during a collection are the ParallelEnv workers."""
    workers = [w for w in multiprocessing.active_children() if w.is_alive()]
    for worker in workers:
        worker.terminate()
    for worker in workers:
        worker.join(timeout=5)


def _record_invalid(cfg: CollectConfig, out: Path, index: int, trajectory, result: CollectResult,
                    behaviour: dict) -> None:
    """An invalid episode (simulation blow-up): no MCAP file, a marker with the reason instead."""
    step = int(trajectory["next", "privileged", "invalid"].reshape(-1).nonzero()[0])
    nxt = trajectory["next", "privileged"][step]
    reason = invalid_reason(float(nxt["object_speed"]), float(nxt["object_distance"]), name=nxt.get("blow_up_object", None))
    marker = {"task": cfg.task, "episode_index": index, "seed": cfg.reset_seed(index),
              "collection_seed": cfg.seed, **_behaviour(cfg), **behaviour, "step": step, "reason": reason}
    path = invalid_path(out, index)
    write_text(path, json.dumps(marker, indent=2), what="invalid-episode marker")
    result.invalid[index] = reason
    tqdm.write(f"collect {cfg.task}: episode {index} is invalid and not stored ({reason}); see {path}")
