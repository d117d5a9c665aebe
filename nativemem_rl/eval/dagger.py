"""DAgger-style online fine-tuning of a stage 2 NativeMEM checkpoint (or of a memory-free stage 0 one).

Iteration i:

1. roll out the current policy mixed with the expert (``BetaMixture``: the expert acts with
   probability beta_i) on fresh episodes of collection seed ``seed + i``; the closed-loop
   expert labels every visited state (``("expert", "action")``);
2. add the episodes to the dataset: ``out/data`` holds hard links to the original episode
   files and to every iteration's rollouts (no copy, nothing rewritten), rebuilt into
   ``out/cache`` and, for stage 2, its q̂ token cache (the tokenizer stays frozen, so cached q̂ stay valid);
   both read or tokenize only the new episodes and take the others' rows from the previous build;
3. continue training from the current checkpoint on the aggregated data (``data.target=expert``): stage 2
   for a NativeMEM checkpoint, stage 0 for a memory-free one (the Table 1 baseline trained the same way);
4. evaluate on the held-out episodes.

With ``bc_baseline=True`` a second chain continues the same stage from the same start on the same
number of new expert labels collected by the noisy expert instead of the policy (behaviour
cloning with as many labels), so the plot compares the two at equal label counts.
``bc_only=True`` runs that chain alone (for instance in its own folder, beside a DAgger run).
Finished iterations are skipped when the command is run again: collections resume, trained models and
evaluation reports of the same policy, seed, episode count, sampling and query cadence are reused.
A chain may start from a model of another chain: its aggregated data are the new chain's demonstrations,
and the new rollouts are numbered after every iteration already in them.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..collectors.collect import CollectConfig
from ..collectors.dataset import build_cache, episode_files
from ..collectors.policies import SAMPLING
from ..collectors.supervise import summary as restart_summary
from ..memory.schedule import upgrade_train_config
from ..model.checkpoint import read_meta
from ..train.config import TrainConfig
from ..train.token_cache import write_token_cache
from .episodes import HELDOUT_SEED
from .evaluation import EvalConfig, default_query_every, evaluate, time_limit
from .rollouts import collect
from ..collectors.disk import write_text

DAGGER_SEED = 2000  # iteration i collects with seed DAGGER_SEED + i (BC baseline: + 500; continued chains go on counting)


def parse_beta(schedule: str, iters: int) -> list[float]:
    """"0.5,0.25,0" -> one beta per iteration (the last value repeats); "exp:0.5" -> 0.5, 0.25, ..."""
    try:
        if schedule.startswith("exp:"):
            base = float(schedule[4:])
            betas = [base ** (i + 1) for i in range(iters)]
        else:
            values = [float(v) for v in schedule.split(",") if v.strip()]
            betas = [values[min(i, len(values) - 1)] for i in range(iters)]
    except (ValueError, IndexError):
        raise ValueError(f"--beta {schedule!r}: expected comma-separated numbers or exp:BASE") from None
    if any(not 0 <= b <= 1 for b in betas):
        raise ValueError(f"--beta {schedule!r}: every beta must be in [0, 1], got {betas}")
    return betas


@dataclass
class DaggerConfig:
    policy: str                  # stage 2 checkpoint to start from, or a memory-free stage 0 one
    task: str
    out: str
    iters: int = 3
    episodes_per_iter: int = 16
    beta: str = "0.5,0.25,0"
    steps_per_iter: int = 500    # stage 2 optimizer steps per iteration
    eval_episodes: int = 50
    eval_seed: int = HELDOUT_SEED
    eval_sampling: str = "deterministic"  # chunk sampling of the evaluations (EvalConfig.sampling)
    eval_query_every: int = 0    # control steps per query in the evaluations (0: the evaluator's default)
    rollout_sampling: str = "random"  # chunk sampling of the policy rollouts (CollectConfig.sampling)
    workers: int = 2
    bc_baseline: bool = False
    bc_only: bool = False        # only the behaviour-cloning chain (e.g. beside a DAgger run in another folder)
    noise_std: float = 0.3       # BC baseline's noisy expert
    max_episode_steps: int = 0   # time limit of the rollouts and evaluations (0: the task's own)
    progress: bool = True
    overrides: list = field(default_factory=list)

    def __post_init__(self):
        bad = [f"{k}={getattr(self, k)!r} (must be >= 1)" for k in ("iters", "episodes_per_iter", "steps_per_iter",
                                                                     "eval_episodes", "workers") if getattr(self, k) < 1]
        bad += [f"{k}={getattr(self, k)!r} (must be >= 0)" for k in ("eval_query_every", "max_episode_steps")
                if getattr(self, k) < 0]
        bad += ([f"rollout_sampling={self.rollout_sampling!r} (must be one of {list(SAMPLING)})"]
                if self.rollout_sampling not in SAMPLING else [])
        if bad:
            raise ValueError("dagger config: " + "; ".join(bad))
        meta = read_meta(self.policy)
        stage = meta.get("extra", {}).get("train_config", {}).get("stage", {}).get("stage")
        if (stage, bool(meta.get("has_tokenizer"))) not in ((2, True), (0, False)):
            raise ValueError(f"dagger --policy {self.policy}: expected a stage 2 checkpoint with a memory tokenizer "
                             f"or a memory-free stage 0 one (got stage {stage}, tokenizer "
                             f"{bool(meta.get('has_tokenizer'))})")
        self.betas = parse_beta(self.beta, self.iters)
        self.task_kwargs = time_limit(self.max_episode_steps)


def _link_episodes(src: Path, data: Path, prefix: int) -> None:
    """Hard-link every episode file of ``src`` into ``data`` as episode_<prefix><index>.mcap."""
    data.mkdir(parents=True, exist_ok=True)
    for path in episode_files(src):
        target = data / f"episode_{prefix * 100_000 + int(path.stem.split('_')[1]):06d}.mcap"
        if not target.exists():
            try:
                os.link(path, target)
            except OSError:  # another file system: copy (the source stays untouched either way)
                shutil.copy2(path, target)


def _link_prefix(name: str) -> int:
    """episode_<prefix><index>.mcap (``_link_episodes``) -> prefix: 0 for the demonstrations, then one per iteration."""
    return int(Path(name).stem.split("_")[1]) // 100_000


def _continue_config(start: str, cache: Path, out: Path, steps: int, overrides) -> TrainConfig:
    """``start``'s own stage (2, or 0 for a memory-free policy) continued from it on ``cache`` for ``steps``."""
    from ..train.config import load_train_config

    saved = upgrade_train_config(read_meta(start)["extra"]["train_config"])  # keeps its memory schedule
    base = {k: v for k, v in saved.items() if k != "model"}
    base["stage"] = {**saved["stage"], "init": str(start), "token_cache": ""}
    base["data"] = {**saved["data"], "cache": str(cache), "target": "expert"}
    base["optim"] = {**saved["optim"], "steps": steps, "warmup_steps": min(saved["optim"]["warmup_steps"], steps // 10)}
    base["run"] = {**saved["run"], "out": str(out), "progress": False}
    return load_train_config(None, list(overrides), base=base)


def _evaluate_once(cfg: DaggerConfig, policy: str, out: Path) -> tuple[dict, bool]:
    """(``out/eval.json`` when it scored the same policy on the same held-out episodes, else a new
    evaluation; whether it was reused)."""
    eval_cfg = EvalConfig(task=cfg.task, policy=policy, episodes=cfg.eval_episodes, num_envs=cfg.workers,
                          seed=cfg.eval_seed, query_every=cfg.eval_query_every, sampling=cfg.eval_sampling,
                          out=str(out), progress=cfg.progress, task_kwargs=cfg.task_kwargs)
    report_path = out / "eval.json"
    if report_path.exists():
        report = json.loads(report_path.read_text())
        report.setdefault("sampling", "random")  # reports written before the option sampled from noise
        report.setdefault("task_kwargs", {})  # and ran the task's own time limit
        wanted = {k: getattr(eval_cfg, k) for k in ("task", "policy", "seed", "episodes", "sampling", "task_kwargs")}
        wanted["query_every"] = cfg.eval_query_every or default_query_every(read_meta(policy)["model"]["chunk_size"])
        if all(report.get(k) == v for k, v in wanted.items()):
            print(f"[dagger] reusing {report_path}")
            return report, True
    return evaluate(eval_cfg), False


def _chain(cfg: DaggerConfig, name: str, label: str, seed_offset: int, demos: Path) -> list[dict]:
    from ..train.checkpointing import completed_model
    from ..train.trainer import train

    root = Path(cfg.out) / name
    data, cache = root / "data", root / "cache"
    _link_episodes(demos, data, 0)
    # iteration i's rollouts are linked as prefix first + i: after any iterations the demonstrations already hold
    first = 1 + max((_link_prefix(path.name) for path in episode_files(demos)), default=0)
    start = read_meta(cfg.policy)
    current, history = cfg.policy, []
    image_size = start["model"]["image_size"]
    for i, beta in enumerate(cfg.betas):
        it, clock = root / f"iter_{i:02d}", _Stopwatch()
        seed = DAGGER_SEED + seed_offset + first - 1 + i  # a continued chain does not replay earlier seeds
        if label == "dagger":
            collect_cfg = CollectConfig(task=cfg.task, episodes=cfg.episodes_per_iter, out=str(it / "rollouts"),
                                        workers=cfg.workers, policy=current, beta=beta, expert_labels=True,
                                        sampling=cfg.rollout_sampling,
                                        seed=seed, image_size=image_size, resume=True, progress=cfg.progress,
                                        task_kwargs=cfg.task_kwargs)  # runs with current's memory schedule
        else:
            collect_cfg = CollectConfig(task=cfg.task, episodes=cfg.episodes_per_iter, out=str(it / "rollouts"),
                                        workers=cfg.workers, policy="expert", noise_std=cfg.noise_std,
                                        expert_labels=True, seed=seed, image_size=image_size, resume=True,
                                        progress=cfg.progress, task_kwargs=cfg.task_kwargs)
        collected = collect(collect_cfg)
        clock.lap("rollouts")
        _link_episodes(it / "rollouts", data, first + i)
        built = build_cache(data, cache)
        clock.lap("dataset")
        q_hat_rows = None
        if start.get("has_tokenizer"):  # stage 2 reads cached q̂; a memory-free stage 0 has none
            cached = write_token_cache(current, cache, progress=cfg.progress)
            q_hat_rows = {"computed": cached["computed_rows"], "reused": cached["reused_rows"]}
            clock.lap("q_hat")
        train_cfg, _ = _continue_config(current, cache, it / "train", cfg.steps_per_iter, cfg.overrides)
        if not completed_model(train_cfg.run.out):
            train(train_cfg)
        clock.lap("train")
        current = str(it / "train" / "model")
        report, reused = _evaluate_once(cfg, current, it / "eval")
        clock.lap("eval")
        manifest = json.loads((cache / "manifest.json").read_text())
        # counted per iteration: on a rerun the cache already holds the later iterations' episodes too
        so_far = [f for f in manifest["files"] if _link_prefix(f["name"]) <= first + i]
        rollouts = [f for f in so_far if _link_prefix(f["name"]) == first + i]
        history.append({"chain": label, "iteration": i, "beta": beta, "model": current,
                        "rollouts": len(rollouts),
                        "rollout_successes": sum(bool(f.get("success")) for f in rollouts), "episodes": len(so_far),
                        "expert_labels": sum(f["length"] for f in so_far), **_scores(report),
                        "dataset_episodes": {"read": built.read, "reused": built.reused}, "q_hat_rows": q_hat_rows,
                        "seconds_this_run": clock.seconds,
                        # dead env workers survived this run: in the rollouts, and in the evaluation if it ran now
                        "restarts_this_run": {"rollouts": collected.restarts,
                                              "eval": [] if reused else report.get("restart_events", [])}})
        q_hat = f", q̂ {q_hat_rows['computed']} rows computed, {q_hat_rows['reused']} reused" if q_hat_rows else ""
        print(f"[dagger] {label} iteration {i}: beta {beta}, {history[-1]['expert_labels']} labels, "
              f"success {report['success_rate']:.2f} [{report['ci_low']:.2f}, {report['ci_high']:.2f}]; "
              f"episodes {built.read} read, {built.reused} reused{q_hat}; "
              + ", ".join(f"{phase} {s:.0f} s" for phase, s in clock.seconds.items()))
    return history


def _minutes(row: dict) -> str:
    """The iteration's wall time in this run (a reused iteration: the checks only); blank for the start row."""
    return f"{sum(row['seconds_this_run'].values()) / 60:.1f}" if "seconds_this_run" in row else ""


class _Stopwatch:
    """Seconds per phase of an iteration, in the order the phases ran (the work this run did: a phase that
    reused a finished result counts only the check)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.seconds[phase] = round(now - self._last, 1)
        self._last = now


def _scores(report: dict) -> dict:
    return {k: report[k] for k in ("success_rate", "ci_low", "ci_high", "stage_success")}


def run_dagger(cfg: DaggerConfig) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = read_meta(cfg.policy)["extra"]["train_config"]
    demos = Path(json.loads((Path(saved["data"]["cache"]) / "manifest.json").read_text())["source"])
    named = [p.name for p in episode_files(demos) if not p.stem.removeprefix("episode_").isdigit()]
    if named:  # e.g. the mix of the base (episode_<task>_<index>.mcap): many tasks, not one task's chain
        raise ValueError(f"{cfg.policy} was trained on {demos}, which holds {named[0]} (not episode_<index>.mcap): "
                         "nativemem dagger continues a one-task dataset; the base takes its DAgger rounds from "
                         "nativemem base --dagger-episodes")
    start, start_reused = _evaluate_once(cfg, cfg.policy, out / "eval_start")
    start_labels = json.loads((Path(saved["data"]["cache"]) / "manifest.json").read_text())["total_steps"]
    first = {"iteration": -1, "beta": None, "model": cfg.policy, "expert_labels": start_labels, **_scores(start)}
    rows = [] if cfg.bc_only else [{"chain": "dagger", **first}] + _chain(cfg, "dagger", "dagger", 0, demos)
    if cfg.bc_baseline or cfg.bc_only:
        rows += [{"chain": "bc", **first}] + _chain(cfg, "bc", "bc", 500, demos)
    events = ([] if start_reused else start.get("restart_events", [])) + [
        e for r in rows for part in r.get("restarts_this_run", {}).values() for e in part]
    report = {"task": cfg.task, "start": cfg.policy, "betas": cfg.betas, "eval_sampling": cfg.eval_sampling,
              "eval_query_every": start["query_every"], "rollout_sampling": cfg.rollout_sampling,
              "max_episode_steps": cfg.max_episode_steps, "rows": rows,
              **restart_summary(events)}  # every dead env worker this run survived, rollouts and evaluations
    write_text(out / "dagger.json", json.dumps(report, indent=2))
    plot_dagger(rows, out / "dagger.png", cfg.task)
    lines = [f"# DAgger {cfg.task} from {cfg.policy}", "",
             f"{cfg.eval_episodes} held-out episodes per evaluation (seed {cfg.eval_seed}, {cfg.eval_sampling} chunks, "
             f"a query every {start['query_every']} control steps); rollouts with {cfg.rollout_sampling} chunks"
             + (f"; time limit {cfg.max_episode_steps} control steps" if cfg.max_episode_steps else ""),
             "", "| chain | iteration | beta | expert labels | success (95% CI) | cumulative stage success | minutes this run |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['chain']} | {r['iteration']} | {r['beta']} | {r['expert_labels']} | {r['success_rate']:.0%} "
              f"({r['ci_low']:.0%}-{r['ci_high']:.0%}) | "
              + " / ".join(f"{k} {v:.0%}" for k, v in r["stage_success"].items()) + f" | {_minutes(r)} |" for r in rows]
    write_text(out / "dagger.md", "\n".join(lines) + "\n")
    return report


def plot_dagger(rows: list[dict], path: Path, task: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for chain in dict.fromkeys(r["chain"] for r in rows):
        rs = [r for r in rows if r["chain"] == chain]
        err = [[r["success_rate"] - r["ci_low"] for r in rs], [r["ci_high"] - r["success_rate"] for r in rs]]
        axes[0].errorbar([r["iteration"] + 1 for r in rs], [r["success_rate"] for r in rs], yerr=err, marker="o",
                         capsize=3, label=chain)
        axes[1].errorbar([r["expert_labels"] for r in rs], [r["success_rate"] for r in rs], yerr=err, marker="o",
                         capsize=3, label=chain)
        first_stage = [r["stage_success"]["S1"] for r in rs]  # a signal while full success is still 0
        axes[0].plot([r["iteration"] + 1 for r in rs], first_stage, ls="--", marker=".", label=f"{chain} S1")
        axes[1].plot([r["expert_labels"] for r in rs], first_stage, ls="--", marker=".", label=f"{chain} S1")
    axes[0].set_xlabel("iteration (0 = start)")
    axes[1].set_xlabel("expert labels in the dataset")
    for ax in axes:
        ax.set_ylabel("held-out success")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7)
    fig.suptitle(f"DAgger on {task}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["DaggerConfig", "run_dagger", "parse_beta"]
