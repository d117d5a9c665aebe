"""Vectorized evaluation on held-out episodes: success with a 95% CI, cumulative stage success, failures, latency.

Episodes are the indices ``0..episodes-1`` of an evaluation seed (default
``HELDOUT_SEED``); episode ``i`` is reset with ``episode_seed(i, seed)`` whichever
worker plays it (under a benchmark suite, with the suite's own seed ``start_seed + i``;
every record names the seed its episode played), so two policies evaluated with the same seed meet the same
scenes episode by episode (``torchrl.collectors.paired_comparison`` then
compares them). Before running, the reset seeds are checked against every
episode seed of the checkpoint's training data (the dataset manifests of each
stage, following ``stage.init``); an overlap is an error.

A NativeMEM checkpoint runs as in the paper's real-time inference:
``MemoryTokens`` updates the memory queue at its own rate inside the env (every
control step it is due), the policy is queried every ``query_every`` control
steps for a chunk, and TorchRL's ``MultiAction`` executes that many actions of
the chunk step by step. Scripted and other per-step policies are queried every
step. The latency of every policy query (one batched forward for all envs) is
recorded. Chunks are sampled deterministically by default (flow matching integrates from
zero noise), as TorchRL evaluates with ``ExplorationType.DETERMINISTIC``; ``sampling="random"``
starts from Gaussian noise, as a collector's default ``ExplorationType.RANDOM`` does.

Rollouts come from a TorchRL ``Collector`` with ``trajs_per_batch=1`` over a
``ParallelEnv`` (one batched ManiSkill env on a GPU), as collection does. We do
not run them through ``torchrl.collectors.Evaluator``: its episode sampling
("first_done" / "per_env") cannot guarantee one fixed set of episode indices
when workers reset from a schedule; its statistics (``bootstrap_estimate``,
``paired_comparison``) are used as they are.

With ``ray_workers`` the same episodes are played by that many Ray actors instead (TorchRL's
``RayCollector``, one env per actor, ``episodes.run_ray_episodes``), on a new local Ray cluster bound to
loopback or the one at ``ray_address``; the policy (a checkpoint with its memory schedule, or a scripted
one) is built on each actor from this config. The report is a local run's plus ``backend``. The actors
simulate on the CPU, so this is refused where a local run would simulate on a GPU.
"""

from __future__ import annotations

import copy
import functools
import importlib.util
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..collectors.dataset import MANIFEST
from ..collectors.policies import SAMPLING, SCRIPTED, is_checkpoint, make_policy
from ..collectors.supervise import DEFAULT_MAX_RESTARTS
from ..collectors.supervise import summary as restart_summary
from ..collectors.video import write_episode_videos
from ..envs.rendering import resolve_sim_backend
from ..envs.seeding import reset_seed
from ..envs.suites import evaluation_kwargs, suite_module
from ..memory.schedule import MemorySchedule
from ..memory.tokens import MemoryTokens
from .episodes import HELDOUT_SEED, ChunkPolicy, StepPolicy, UniformRandom, num_stages, run_episodes, run_ray_episodes
from .report import summarize, write_report


# -- configuration -------------------------------------------------------------------------------------
@dataclass
class EvalConfig:
    task: str
    policy: str                         # a checkpoint folder, or expert | memory-free | random
    episodes: int = 50
    num_envs: int = 2
    seed: int = HELDOUT_SEED
    query_every: int = 0                # control steps per policy query (0: half the chunk)
    capacity: int = 0                   # memory slots; 0: as trained (another value needs override_schedule)
    update_every: int = 0               # memory rate; 0: as trained (another value needs override_schedule)
    override_schedule: bool = False     # run a memory checkpoint with another capacity / rate on purpose
    use_memory: bool = True             # False: run a memory checkpoint without its memory (ablation)
    sampling: str = "deterministic"     # how chunks are sampled: deterministic | random (see SAMPLING)
    out: str = ""
    sheet_episodes: int = 2             # episodes drawn in the contact sheet
    video: int = 0                      # mp4 of episodes 0..video-1 in <out>/videos (one frame per query)
    check_heldout: bool = True
    progress: bool = True
    task_kwargs: dict = field(default_factory=dict)
    max_restarts: int = DEFAULT_MAX_RESTARTS  # dead env workers survived (envs rebuilt, episodes replayed)
    ray_workers: int = 0                # > 0: play the episodes on that many Ray actors (num_envs becomes it)
    ray_address: str | None = None      # with ray_workers: the cluster to join; None: a new local one on loopback

    def __post_init__(self):
        checks = [("episodes", self.episodes >= 1, ">= 1"), ("num_envs", self.num_envs >= 1, ">= 1"),
                  ("query_every", self.query_every >= 0, ">= 0"), ("seed", self.seed >= 0, ">= 0"),
                  ("capacity", self.capacity == 0 or self.capacity >= 2, "0 or >= 2"),
                  ("update_every", self.update_every >= 0, ">= 0"), ("video", self.video >= 0, ">= 0"),
                  ("max_restarts", self.max_restarts >= 0, ">= 0"), ("ray_workers", self.ray_workers >= 0, ">= 0"),
                  ("ray_address", self.ray_address is None or self.ray_workers > 0, "None without ray_workers"),
                  ("sampling", self.sampling in SAMPLING, f"one of {list(SAMPLING)}"),
                  ("policy", self.policy in SCRIPTED or is_checkpoint(self.policy),
                   f"one of {list(SCRIPTED)} or a checkpoint folder")]
        bad = [f"{name}={getattr(self, name)!r} (must be {rule})" for name, ok, rule in checks if not ok]
        if bad:
            raise ValueError("eval config: " + "; ".join(bad))
        self.task_kwargs = evaluation_kwargs(self.task_kwargs)  # a suite's own reset seeds (registers its tasks)
        self.reset_seed(self.episodes - 1)  # every reset seed must fit ManiSkill's seeding
        num_stages(self.task)
        if self.ray_workers:
            self._check_ray()
            self.num_envs = self.ray_workers

    def _check_ray(self) -> None:
        """Ray evaluations need ray here, and CPU simulation: Ray gives the actors no GPU (one CPU each), so
        where a local run would simulate on the GPU the actors would play other physics."""
        if importlib.util.find_spec("ray") is None:
            raise ValueError(f"eval config: ray_workers={self.ray_workers} needs ray, which is not installed: "
                             "pip install 'ray>=2.40' (or pip install -e '.[dev]')")
        backend = resolve_sim_backend(self.task_kwargs.get("sim_backend", "auto"))
        if backend != "physx_cpu":
            raise ValueError(f"eval config: ray_workers={self.ray_workers} plays CPU envs (one physx_cpu env per "
                             f"Ray actor, which gets no GPU), but here the envs would simulate on {backend}: "
                             "evaluate without Ray (--num-envs) on this machine")

    def reset_seed(self, index: int) -> int:
        """The seed episode ``index`` is reset with (the env computes the same)."""
        return reset_seed(index, self.seed, self.task_kwargs.get("reset_seed_base"))


# -- held-out check -------------------------------------------------------------------------------------
def training_seeds(checkpoint: str | Path) -> tuple[set[int], list[str]]:
    """Episode seeds of every dataset the checkpoint chain was trained on -> (seeds, manifests read).

    Follows ``stage.init`` back to the first checkpoint or shipped model (whose ``training_seeds.json`` holds its
    whole chain's); raises if a training cache cannot be found."""
    from ..model.checkpoint import SEEDS_FILE, shipped_lineage

    seeds, manifests = set(), []
    walked, shipped, _, _ = shipped_lineage(checkpoint)
    for folder, meta in walked:
        train_config = meta.get("extra", {}).get("train_config")
        if not train_config:
            raise FileNotFoundError(f"{folder}: no train_config recorded, so its training seeds are unknown")
        manifest = Path(train_config["data"]["cache"]) / MANIFEST
        if not manifest.is_file():
            raise FileNotFoundError(f"{folder} was trained on {manifest.parent}, which is not there: cannot check "
                                    "that the evaluation episodes are held out (pass --no-heldout-check to skip)")
        if str(manifest) not in manifests:
            manifests.append(str(manifest))
            seeds.update(int(f["seed"]) for f in json.loads(manifest.read_text())["files"])
    if shipped is not None:
        manifests.append(str(shipped / SEEDS_FILE))
        seeds.update(s for values in json.loads((shipped / SEEDS_FILE).read_text())["seeds"].values() for s in values)
    return seeds, manifests


# -- the evaluation -------------------------------------------------------------------------------------
def time_limit(max_episode_steps: int) -> dict:
    """A time limit in control steps -> the env's task options (``task_kwargs``); 0: the task's own limit."""
    if max_episode_steps < 0:
        raise ValueError(f"max_episode_steps={max_episode_steps} (must be >= 0; 0: the task's own time limit)")
    return {"max_episode_steps": max_episode_steps} if max_episode_steps else {}


def default_query_every(chunk_size: int) -> int:
    """The evaluator's cadence when none is given: a query every half chunk."""
    return max(1, chunk_size // 2)


def build_policy(cfg: EvalConfig):
    """-> (evaluator policy, MemoryTokens or None, image size, description of how it runs)."""
    if not is_checkpoint(cfg.policy):
        scripted = UniformRandom() if cfg.policy == "random" else make_policy(cfg.policy, cfg.task, None, seed=cfg.seed)
        return StepPolicy(scripted), None, 64, {"kind": "scripted", "query_every": 1}
    from ..model.checkpoint import load_checkpoint
    from .rollouts import checkpoint_memory

    policy, tokenizer, meta = load_checkpoint(cfg.policy)
    policy.eval()
    query_every = cfg.query_every or default_query_every(policy.config.chunk_size)
    memory, how = None, {"kind": "checkpoint", "query_every": query_every, "memory": False,
                         "stage": meta.get("extra", {}).get("train_config", {}).get("stage", {}).get("stage")}
    if tokenizer is not None and cfg.use_memory:
        memory, schedule = checkpoint_memory(cfg.policy, tokenizer, override_schedule=cfg.override_schedule,
                                             capacity=cfg.capacity or None, update_every=cfg.update_every or None)
        how.update(memory=True, memory_schedule=schedule.to_dict(), schedule_overridden=cfg.override_schedule)
    return ChunkPolicy(policy, query_every), memory, policy.config.image_size, how


def evaluate(cfg: EvalConfig) -> dict:
    """Run the evaluation; writes ``eval.json``, ``eval.md``, ``eval.png`` and ``episodes.png`` under ``cfg.out``."""
    reset_seeds = {cfg.reset_seed(i) for i in range(cfg.episodes)}
    heldout = {"checked": False}
    if is_checkpoint(cfg.policy) and cfg.check_heldout:
        seeds, manifests = training_seeds(cfg.policy)
        overlap = sorted(reset_seeds & seeds)
        if overlap:
            raise ValueError(f"evaluation seed {cfg.seed} reuses {len(overlap)} training episode seed(s) "
                             f"(e.g. {overlap[:3]}) of {manifests}: choose another --seed")
        heldout = {"checked": True, "training_episodes": len(seeds), "manifests": manifests, "overlap": 0}
    policy, memory, image_size, how = build_policy(cfg)
    restarts: list[dict] = []
    backend = {}
    if cfg.ray_workers:  # the same episodes, the policy built again on each actor from this config
        records, kept, steps_per_s, run = run_ray_episodes(
            cfg.task, functools.partial(_build_on_actor, cfg), episodes=cfg.episodes, workers=cfg.ray_workers,
            address=cfg.ray_address, seed=cfg.seed, image_size=image_size, query_every=policy.query_every,
            progress=cfg.progress, keep=max(cfg.sheet_episodes, cfg.video), task_kwargs=cfg.task_kwargs,
            sampling=cfg.sampling)
        policy.latencies.extend(run["latencies"])
        backend = {"backend": {"kind": "ray", "workers": cfg.ray_workers,
                               "address": cfg.ray_address or "local", "cluster": run["address"]}}
    else:
        records, kept, steps_per_s = run_episodes(
            cfg.task, policy, episodes=cfg.episodes, num_envs=cfg.num_envs, seed=cfg.seed, image_size=image_size,
            memory=memory, progress=cfg.progress, keep=max(cfg.sheet_episodes, cfg.video),
            task_kwargs=cfg.task_kwargs, sampling=cfg.sampling, max_restarts=cfg.max_restarts, restarts=restarts)
    report = {"task": cfg.task, "policy": cfg.policy, "seed": cfg.seed, "num_envs": cfg.num_envs, **how, **backend,
              "sampling": cfg.sampling, "task_kwargs": cfg.task_kwargs,
              "heldout": heldout, "env_steps_per_s": round(steps_per_s, 2),
              **restart_summary(restarts),
              **summarize(records, num_stages(cfg.task), policy.latencies), "episode_records": records}
    suite = cfg.task_kwargs.get("suite")
    if suite is not None:  # the task's result as the suite's own benchmark writes it
        report["benchmark"] = suite_module(suite).benchmark_result(
            cfg.task, records, start_seed=cfg.task_kwargs["reset_seed_base"], obs_mode="rgb",
            chunk_size=policy.query_every, model={"policy": cfg.policy, **how})
    if cfg.out:
        report["videos"] = write_episode_videos(kept[:cfg.video], cfg.out, fps=20 / policy.query_every)
        write_report(report, kept[:cfg.sheet_episodes], Path(cfg.out))
    return report


def _build_on_actor(cfg: EvalConfig):
    """On a Ray actor: the evaluator policy and its memory transform, as ``build_policy`` makes them here."""
    policy, memory, _, _ = build_policy(cfg)
    return policy, memory


def periodic_evaluator(task: str, schedule: MemorySchedule, *, episodes: int = 10, num_envs: int = 2,
                       seed: int = HELDOUT_SEED, query_every: int = 0, task_kwargs: dict | None = None):
    """The trainer's ``evaluate(policy, tokenizer, step)`` hook, running this evaluator on the live model.

    ``schedule``: the run's train config ``memory`` section, the schedule its checkpoints record."""

    def run(policy, tokenizer, step: int) -> dict:
        if next(policy.parameters()).device.type != "cpu":  # envs hand over CPU tensors: evaluate a CPU copy
            policy = copy.deepcopy(policy).cpu()
            tokenizer = copy.deepcopy(tokenizer).cpu() if tokenizer is not None else None
        memory = (MemoryTokens.from_schedule(tokenizer, schedule.resolved(policy.config.views))
                  if tokenizer is not None else None)
        chunked = ChunkPolicy(policy, query_every or default_query_every(policy.config.chunk_size))
        records, _, _ = run_episodes(task, chunked, episodes=episodes, num_envs=num_envs, seed=seed,
                                     image_size=policy.config.image_size, memory=memory, progress=False,
                                     task_kwargs=evaluation_kwargs(task_kwargs))
        s = summarize(records, num_stages(task), chunked.latencies)
        return {"success_rate": s["success_rate"], "mean_length": s["mean_length"],
                **{f"stage_{k}": v for k, v in s["stage_success"].items()}}

    return run


__all__ = ["EvalConfig", "evaluate", "training_seeds", "build_policy", "time_limit", "default_query_every",
           "periodic_evaluator"]
