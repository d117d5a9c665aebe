"""Vectorized evaluation on held-out episodes: success with a 95% CI, cumulative stage success, failures, latency.

Episodes are the indices ``0..episodes-1`` of an evaluation seed (default
``HELDOUT_SEED``); episode ``i`` is reset with ``episode_seed(i, seed)`` whichever
worker plays it, so two policies evaluated with the same seed meet the same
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
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector, bootstrap_estimate, paired_comparison
from torchrl.envs import Compose, ExplorationType, MultiAction, StepCounter, TransformedEnv
from tqdm import tqdm

from .collectors.dataset import MANIFEST
from .collectors.policies import SAMPLING, SCRIPTED, is_checkpoint, make_policy
from .envs.factory import make_scheduled_env
from .envs.maniskill_env import episode_seed
from .memory import MemoryTokens
from .schedule import MemorySchedule

HELDOUT_SEED = 1000  # collection seed of evaluation episodes; training collections use small seeds
CHUNK_KEY = "action_chunk"  # the actions MultiAction executes, [*B, query_every, A]
NONFINITE_KEY = ("eval", "nonfinite_action")


def num_stages(task: str) -> int:
    from mani_skill.utils.registration import REGISTERED_ENVS

    if task not in REGISTERED_ENVS:
        raise ValueError(f"unknown task {task!r}")
    return int(getattr(REGISTERED_ENVS[task].cls, "NUM_STAGES", 1))


# -- policies as the evaluator runs them ---------------------------------------------------------------
class _TimedPolicy(TensorDictModuleBase):
    """Times every query; a non-finite action is replaced by 0 (hold still) and flagged for that env only."""

    query_every = 1  # control steps per query (one collector frame)

    def __init__(self, policy, out_key):
        super().__init__()
        self.policy, self.out_key = policy, out_key
        self.in_keys = list(getattr(policy, "in_keys", []))
        self.out_keys = [out_key, NONFINITE_KEY]
        self.latencies: list[float] = []

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.policy(tensordict).get("action")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t0 = time.perf_counter()
        action = self.act(tensordict)
        self.latencies.append(time.perf_counter() - t0)
        batch = tensordict.batch_dims
        finite = torch.isfinite(action).flatten(batch).all(-1)
        action = torch.where(finite.reshape(*finite.shape, *[1] * (action.ndim - batch)), action,
                             torch.zeros_like(action))
        tensordict.set(self.out_key, action)
        tensordict.set(NONFINITE_KEY, (~finite).reshape(*finite.shape, 1))
        return tensordict


class StepPolicy(_TimedPolicy):
    """A per-step policy (writes ``"action"``), queried every control step."""

    def __init__(self, policy):
        super().__init__(policy, "action")


class ChunkPolicy(_TimedPolicy):
    """A chunk VLA queried every ``query_every`` steps; the first ``query_every`` actions are executed."""

    def __init__(self, policy, query_every: int):
        chunk = policy.config.chunk_size
        if not 1 <= query_every <= chunk:
            raise ValueError(f"query_every must be in 1..{chunk} (the chunk size), got {query_every}")
        super().__init__(policy, CHUNK_KEY)
        self.query_every = query_every

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        chunk = self.policy(tensordict).get(("vla_action", "chunk"))
        return chunk[..., : self.query_every, :].clamp(-1.0, 1.0)


class UniformRandom(TensorDictModuleBase):
    """Uniform actions in [-1, 1] for whatever batch the env has (the chance-level reference)."""

    in_keys, out_keys = [], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("action", torch.rand(*tensordict.batch_size, 4) * 2 - 1)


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
    check_heldout: bool = True
    progress: bool = True
    task_kwargs: dict = field(default_factory=dict)

    def __post_init__(self):
        checks = [("episodes", self.episodes >= 1, ">= 1"), ("num_envs", self.num_envs >= 1, ">= 1"),
                  ("query_every", self.query_every >= 0, ">= 0"), ("seed", self.seed >= 0, ">= 0"),
                  ("capacity", self.capacity == 0 or self.capacity >= 2, "0 or >= 2"),
                  ("update_every", self.update_every >= 0, ">= 0"),
                  ("sampling", self.sampling in SAMPLING, f"one of {list(SAMPLING)}"),
                  ("policy", self.policy in SCRIPTED or is_checkpoint(self.policy),
                   f"one of {list(SCRIPTED)} or a checkpoint folder")]
        bad = [f"{name}={getattr(self, name)!r} (must be {rule})" for name, ok, rule in checks if not ok]
        if bad:
            raise ValueError("eval config: " + "; ".join(bad))
        episode_seed(self.episodes - 1, self.seed)  # every reset seed must fit ManiSkill's seeding
        num_stages(self.task)


# -- held-out check -------------------------------------------------------------------------------------
def training_seeds(checkpoint: str | Path) -> tuple[set[int], list[str]]:
    """Episode seeds of every dataset the checkpoint chain was trained on -> (seeds, manifests read).

    Follows ``stage.init`` back to the first checkpoint; raises if a training cache cannot be found."""
    from .checkpoint import lineage

    seeds, manifests = set(), []
    for folder, meta in lineage(checkpoint):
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
    return seeds, manifests


# -- the evaluation -------------------------------------------------------------------------------------
STILL_MM_PER_STEP = 1.0  # tool-centre motion counted as still; the experts move it ~5-25 mm per control step
STUCK_STEPS = 20         # control steps (1 s at 20 Hz) of commanded motion without moving that make "stuck"
MOVING_COMMAND = 0.1     # |a_xyz| above this commands motion (the experts command 0.5 when far from a goal)


def stuck_runs(tcp: torch.Tensor, command: torch.Tensor, steps_per_frame: int = 1) -> list[tuple[int, int]]:
    """(first control step, control steps) of every stretch in which the arm was stuck.

    tcp [T+1, 3]: tool-centre positions (m) before and after each of T frames; command [T, 3]: the xyz
    command of each frame (a frame = ``steps_per_frame`` control steps). Stuck: the tool centre moves
    less than ``STILL_MM_PER_STEP`` per step while commanded to move, for at least ``STUCK_STEPS`` steps
    (the arm pushes against its reach, the table or an object instead of going anywhere)."""
    moved_mm = (tcp[1:] - tcp[:-1]).norm(dim=-1) * 1000 / steps_per_frame
    still = (moved_mm < STILL_MM_PER_STEP) & (command.norm(dim=-1) > MOVING_COMMAND)
    values, counts = torch.unique_consecutive(still, return_counts=True)
    starts = counts.cumsum(0) - counts
    return [(int(s) * steps_per_frame, int(n) * steps_per_frame) for v, s, n in zip(values, starts, counts)
            if v and n * steps_per_frame >= STUCK_STEPS]


def stuck_since(runs: list[tuple[int, int]], steps: int) -> int | None:
    """The first step of the stuck run (``stuck_runs``) that lasts to the end of a ``steps``-step episode, or None."""
    return runs[-1][0] if runs and sum(runs[-1]) == steps else None


def _stuck(trajectory: TensorDictBase, steps_per_frame: int) -> tuple[int | None, int]:
    """-> (``stuck_since``, control steps stuck in all) of one episode."""
    tcp = trajectory.get(("privileged", "tcp_pos"))
    tcp = torch.cat([tcp, trajectory.get(("next", "privileged", "tcp_pos"))[-1:]]).double()
    chunk = trajectory.get(CHUNK_KEY, None)  # [T, k, A] executed per frame; per-step policies: "action" [T, A]
    command = (chunk[..., :3].mean(-2) if chunk is not None else trajectory.get("action")[..., :3]).double()
    runs = stuck_runs(tcp, command, steps_per_frame)
    return stuck_since(runs, len(command) * steps_per_frame), sum(n for _, n in runs)


def _episode_record(trajectory: TensorDictBase, seed: int, steps_per_frame: int) -> dict:
    nxt = trajectory.get("next")
    stuck, stuck_steps = _stuck(trajectory, steps_per_frame)
    stage = int(nxt.get("stage")[-1])
    nonfinite = trajectory.get(NONFINITE_KEY, None)
    invalid = nxt.get(("privileged", "invalid"), None)
    reason = detail = None
    if nonfinite is not None and bool(nonfinite.any()):  # a policy that emitted NaN/inf fails, whatever followed
        reason = "non-finite action"
    elif invalid is not None and bool(invalid.any()):
        from .envs.maniskill_env import invalid_reason

        # the reason is a category, so the failure table counts blow-ups together; the numbers go in the detail
        reason = f"simulation blow-up at S{stage}"
        detail = invalid_reason(float(nxt.get(("privileged", "object_speed"))[-1]),
                                float(nxt.get(("privileged", "object_distance"))[-1]))
    elif bool(nxt.get("success")[-1]):
        pass
    elif bool(nxt.get("fail")[-1]):
        reason = f"task failure at S{stage}"
    else:
        reason = f"time limit at S{stage}" + (", arm stuck" if stuck is not None else "")
    index = int(trajectory.get("episode_index")[0])
    return {"episode_index": index, "seed": episode_seed(index, seed), "success": reason is None, "stage": stage,
            "length": int(nxt.get("step_count")[-1]), "failure": reason, "failure_detail": detail, "stuck_since": stuck,
            "stuck_steps": stuck_steps}


def run_episodes(task: str, policy, *, episodes: int, num_envs: int = 2, seed: int = HELDOUT_SEED,
                 image_size: int = 64, obs_mode: str = "rgb", memory: MemoryTokens | None = None,
                 progress: bool = True, keep: int = 0, task_kwargs=None,
                 sampling: str = "deterministic"):
    """Roll ``policy`` (a ``StepPolicy`` or ``ChunkPolicy``) over episodes ``0..episodes-1`` of ``seed``.

    -> (records sorted by episode index, the first ``keep`` trajectories, env steps/s)."""
    workers = max(1, min(num_envs, episodes))
    schedules = [list(range(episodes))[w::workers] for w in range(workers)]
    env = make_scheduled_env(task, schedules, seed=seed, obs_mode=obs_mode, image_size=image_size,
                             **(task_kwargs or {}))
    transforms = ([memory] if memory is not None else []) + [StepCounter()]
    if isinstance(policy, ChunkPolicy):  # transforms before MultiAction run at every control step
        transforms.append(MultiAction(action_key="action", chunk_key=CHUNK_KEY, stack_rewards=False))
    env = TransformedEnv(env, Compose(*transforms))
    collector = Collector(env, policy, frames_per_batch=16 * workers, total_frames=-1, trajs_per_batch=1,
                          traj_format="cat", auto_register_policy_transforms=False,
                          exploration_type=SAMPLING[sampling])
    records, kept, wanted, steps = {}, {}, set(range(episodes)), 0
    bar = tqdm(total=episodes, desc=f"eval {task}", unit="ep", disable=not progress)
    began = time.perf_counter()
    try:
        with torch.no_grad():
            for trajectory in collector:
                index = int(trajectory.get("episode_index")[0])
                if index not in wanted:
                    continue
                record = _episode_record(trajectory, seed, policy.query_every)
                records[index] = record
                steps += record["length"]
                if index < keep:
                    kept[index] = trajectory.exclude("memory").clone()
                wanted.discard(index)
                bar.update(1)
                bar.set_postfix(success=f"{sum(r['success'] for r in records.values()) / len(records):.2f}")
                if not wanted:
                    break
    finally:
        bar.close()
        collector.shutdown()
        if not env.is_closed:
            env.close()
    seconds = time.perf_counter() - began
    return [records[i] for i in sorted(records)], [kept[i] for i in sorted(kept)], steps / max(seconds, 1e-9)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (stays informative at 0/n and n/n, unlike the bootstrap)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre, half = p + z * z / (2 * n), z * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    return max(0.0, (centre - half) / (1 + z * z / n)), min(1.0, (centre + half) / (1 + z * z / n))


def summarize(records: list[dict], stages: int, latencies: list[float], *, generator_seed: int = 0) -> dict:
    """Success with its 95% Wilson interval (and TorchRL's percentile bootstrap), stages, failures, latency."""
    success = torch.tensor([float(r["success"]) for r in records])
    boot = bootstrap_estimate(success, statistic="mean", confidence=0.95, num_resamples=2000,
                              generator=torch.Generator().manual_seed(generator_seed))
    low, high = wilson_interval(int(success.sum()), len(records))
    stage = torch.tensor([r["stage"] for r in records])
    failures: dict[str, int] = {}
    for r in records:
        if r["failure"]:
            failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    lat = torch.tensor(latencies or [float("nan")]) * 1000
    stuck_share = sum(r["stuck_steps"] for r in records) / max(1, sum(r["length"] for r in records))
    return {"episodes": len(records), "success_rate": float(boot["estimate"]), "ci_low": low, "ci_high": high,
            "bootstrap_ci": [float(boot["ci_low"]), float(boot["ci_high"])],
            "stage_success": {f"S{i}": float((stage >= i).float().mean()) for i in range(1, stages + 1)},
            "mean_length": float(torch.tensor([float(r["length"]) for r in records]).mean()),
            "failures": dict(sorted(failures.items())), "stuck_share_of_steps": stuck_share, "queries": len(latencies),
            "latency_ms_median": float(lat.median()), "latency_ms_p95": float(lat.quantile(0.95))}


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
    from .checkpoint import load_checkpoint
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
    reset_seeds = {episode_seed(i, cfg.seed) for i in range(cfg.episodes)}
    heldout = {"checked": False}
    if is_checkpoint(cfg.policy) and cfg.check_heldout:
        seeds, manifests = training_seeds(cfg.policy)
        overlap = sorted(reset_seeds & seeds)
        if overlap:
            raise ValueError(f"evaluation seed {cfg.seed} reuses {len(overlap)} training episode seed(s) "
                             f"(e.g. {overlap[:3]}) of {manifests}: choose another --seed")
        heldout = {"checked": True, "training_episodes": len(seeds), "manifests": manifests, "overlap": 0}
    policy, memory, image_size, how = build_policy(cfg)
    records, kept, steps_per_s = run_episodes(
        cfg.task, policy, episodes=cfg.episodes, num_envs=cfg.num_envs, seed=cfg.seed, image_size=image_size,
        memory=memory, progress=cfg.progress, keep=cfg.sheet_episodes,
        task_kwargs=cfg.task_kwargs, sampling=cfg.sampling)
    report = {"task": cfg.task, "policy": cfg.policy, "seed": cfg.seed, "num_envs": cfg.num_envs, **how,
              "sampling": cfg.sampling, "task_kwargs": cfg.task_kwargs,
              "heldout": heldout, "env_steps_per_s": round(steps_per_s, 2),
              **summarize(records, num_stages(cfg.task), policy.latencies), "episode_records": records}
    if cfg.out:
        write_report(report, kept, Path(cfg.out))
    return report


# -- outputs --------------------------------------------------------------------------------------------
def markdown(report: dict) -> str:
    r = report
    stages = " / ".join(f"{k} {v:.0%}" for k, v in r["stage_success"].items())
    lines = [f"# eval {r['task']}: {r['policy']}", "",
             f"- success **{r['success_rate']:.1%}** (95% Wilson CI {r['ci_low']:.1%} - {r['ci_high']:.1%}) over "
             f"{r['episodes']} held-out episodes (seed {r['seed']}, episodes 0-{r['episodes'] - 1})",
             f"- cumulative stage success: {stages}", f"- mean episode length {r['mean_length']:.1f} control steps"
             + (f" (task options {r['task_kwargs']})" if r.get("task_kwargs") else ""),
             f"- failures: {r['failures'] or 'none'}",
             f"- arm stuck (still >= {STUCK_STEPS} steps while commanded to move): "
             f"{r['stuck_share_of_steps']:.0%} of all steps",
             f"- policy query latency (all {r['num_envs']} envs in one forward): median "
             f"{r['latency_ms_median']:.1f} ms, p95 {r['latency_ms_p95']:.1f} ms over {r['queries']} queries; "
             f"query every {r['query_every']} control steps ({r.get('sampling', 'random')} chunks); "
             f"env steps/s {r['env_steps_per_s']}",
             f"- memory: {_memory_line(r)}",
             f"- held out: {'checked against %d training episodes' % r['heldout']['training_episodes'] if r['heldout']['checked'] else 'not checked'}",
             "", "| episode | seed | success | stage | length | failure |", "|---|---|---|---|---|---|"]
    lines += [f"| {e['episode_index']} | {e['seed']} | {e['success']} | S{e['stage']} | {e['length']} | "
              f"{e['failure'] or ''}{': ' + e['failure_detail'] if e.get('failure_detail') else ''} |"
              for e in r["episode_records"]]
    return "\n".join(lines) + "\n"


def _memory_line(report: dict) -> str:
    if not report.get("memory"):
        return "none"
    s = report["memory_schedule"]
    return (f"capacity {s['capacity']}, update every {s['update_every']} steps, "
            f"first frame {'pinned' if s['pin_first'] else 'not pinned'}"
            + (" (overriding the trained schedule)" if report.get("schedule_overridden") else ""))


def plot_report(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["stage_success"])
    fig, ax = plt.subplots(figsize=(1.2 * len(names) + 2, 3))
    ax.bar(names, [report["stage_success"][n] for n in names], color="tab:blue")
    ax.errorbar([names[-1]], [report["success_rate"]], yerr=[[report["success_rate"] - report["ci_low"]],
                                                              [report["ci_high"] - report["success_rate"]]],
                fmt="none", ecolor="black", capsize=4, label="success 95% CI")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("cumulative stage success")
    ax.set_title(f"{report['task']} ({report['episodes']} held-out episodes)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(report: dict, kept: list[TensorDictBase], out: Path) -> None:
    from .visualize import contact_sheet

    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(report, indent=2))
    (out / "eval.md").write_text(markdown(report))
    plot_report(report, out / "eval.png")
    if kept:
        contact_sheet([(f"ep {int(t['episode_index'][0])}", t) for t in kept], out / "episodes.png")


def compare(first: dict, second: dict) -> dict:
    """Paired success difference of two reports over the same held-out episodes (``first - second``)."""
    a = {e["episode_index"]: float(e["success"]) for e in first["episode_records"]}
    b = {e["episode_index"]: float(e["success"]) for e in second["episode_records"]}
    if first["seed"] != second["seed"] or set(a) != set(b):
        raise ValueError("compare: the two evaluations must use the same seed and episodes")
    keys = sorted(a)
    result = paired_comparison(torch.tensor([a[k] for k in keys]), torch.tensor([b[k] for k in keys]),
                               num_resamples=2000, generator=torch.Generator().manual_seed(0))
    return {k: float(v) for k, v in result.items()}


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
                                     task_kwargs=task_kwargs)
        s = summarize(records, num_stages(task), chunked.latencies)
        return {"success_rate": s["success_rate"], "mean_length": s["mean_length"],
                **{f"stage_{k}": v for k, v in s["stage_success"].items()}}

    return run


__all__ = ["EvalConfig", "evaluate", "run_episodes", "summarize", "compare", "training_seeds", "ChunkPolicy",
           "StepPolicy", "periodic_evaluator", "HELDOUT_SEED"]
