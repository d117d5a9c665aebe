"""The base VLA: one memory-free stage 0 on a mix of tasks, the project's stand-in for a pretrained VLA.

NativeMEM converts a pretrained single-frame VLA; none can be downloaded here, so ``run_base`` makes one:
it collects every task's expert demonstrations (``out/demos/<task>``, resumable), links them into one
folder (``out/mix/episode_<task>_NNNNNN.mcap``, hard links: no copy), builds the dataset cache of the mix
(``out/cache``) and trains stage 0 on it (``out/stage0``, resumable, refused if a finished one was trained
with other settings). With ``stages=(0, 1)`` it also trains the memory tokenizer (stage 1) on the same mix,
once for all tasks, without the tasks its stage 1 keys exclude (``base-cpu``: the five memory tasks other than
GroceryCheckout). A task is then
converted with ``nativemem pipeline --task T --from out/stage0/model`` (or ``--tokenizer out/stage1/model``).

A long base is trained in pieces, each continuing the last (``0:stage.init=MODEL``). A piece may add a DAgger
round (``dagger_episodes``): before training, the model it continues is rolled out on every task, mixed with
the expert (the expert acts with probability ``beta``), and the expert labels every visited state
(``out/rollouts/dagger_<seed>/<task>``, resumable); those episodes join the mix beside the demonstrations, so
the piece also learns to recover from the states its own policy reaches. Each round has its own collection
seed (``dagger_round_seed``: a rerun resumes the round its model's weights began, a new model takes the next
seed); a later piece keeps the earlier rounds by linking their folders into its ``out/rollouts``.
``out/base.json`` records the data a finished piece trained on (episodes per task, the round's settings): a
rerun that would add episodes to its cache is refused, as a rerun with other training settings is.

The preset (``configs/presets/<name>.yaml``) gives the tasks (``tasks``), the collection (``collect``,
``task_episodes``) and the stage overrides, as for the pipeline.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..config_files import load_preset, preset_names
from .episodes import HELDOUT_SEED
from .pipeline import collect_settings, stage_config, stage_difference
from ..collectors.disk import write_text

BASE_DAGGER_SEED = 3000  # the first round's collection seed (demonstrations: 0, evaluation: 1000, dagger: 2000)


def link_mix(demos: Path, tasks: list[str], mix: Path, rollouts: Path | None = None) -> int:
    """Hard-link every task's episode files into ``mix`` under names that keep the task (and the DAgger round
    of ``rollouts/<round>/<task>``); -> files linked."""
    from ..collectors.dataset import episode_files

    mix.mkdir(parents=True, exist_ok=True)
    folders = [(demos / task, task.split('-v')[0]) for task in tasks]
    rounds = sorted(p for p in rollouts.glob("dagger_*") if p.is_dir()) if rollouts is not None else []
    folders += [(r / task, f"{task.split('-v')[0]}_{r.name}") for r in rounds for task in tasks if (r / task).is_dir()]
    linked = 0
    for folder, name in folders:
        for path in episode_files(folder):
            target = mix / f"episode_{name}_{path.name.removeprefix('episode_')}"
            if target.exists() and os.path.samefile(target, path):
                continue
            if target.exists():
                raise FileExistsError(f"{target} exists and is not {path}; remove it or use another --out")
            os.link(path, target)
            linked += 1
    return linked


def dagger_round_seed(rollouts: Path, weights: str, seed: int | None = None) -> int:
    """The collection seed of a piece's DAgger round (``rollouts/dagger_<seed>``): ``seed`` if given, else the
    round already begun by the same weights (a rerun resumes it), else the one after the last round."""
    from ..collectors.mcap_episodes import read_metadata

    rounds = {}
    for folder in rollouts.glob("dagger_*"):
        if folder.name.removeprefix("dagger_").isdigit():
            first = next(iter(sorted(folder.glob("*/episode_*.mcap"))), None)
            weights_of = read_metadata(first).get("policy_weights") if first else None
            rounds[int(folder.name.removeprefix("dagger_"))] = weights_of
    if seed is None:
        same = [s for s, w in sorted(rounds.items()) if w == weights]
        seed = same[0] if same else max([*rounds, BASE_DAGGER_SEED - 1]) + 1
    elif rounds.get(seed) not in (None, weights):
        raise ValueError(f"{rollouts / f'dagger_{seed}'} holds rollouts of other weights ({rounds[seed][:12]}...): "
                         "give another --dagger-seed, or none (the next free one)")
    return seed


def run_base(preset: str, out: str | Path, *, tasks: list[str] | None = None, episodes: int | None = None,
             overrides=(), stages=(0,), dagger_episodes: int = 0, beta: float = 0.5,
             dagger_seed: int | None = None, progress: bool = True) -> dict:
    """Collect, (roll out a DAgger round,) mix, build and train the base (and with ``stages=(0, 1)`` the
    tokenizer); -> a report dict, also written to ``out/base.json``."""
    from ..collectors.collect import CollectConfig, collect
    from ..model.checkpoint import read_meta, weights_sha256
    from .rollouts import collect as collect_with_policy
    from ..collectors.dataset import build_cache
    from ..train.checkpointing import completed_model
    from ..train.trainer import train

    if preset not in preset_names():
        raise ValueError(f"--preset must be one of {preset_names()}, got {preset!r}")
    tasks = list(tasks or load_preset(preset).get("tasks") or [])
    if not tasks:
        raise ValueError(f"preset {preset!r} names no tasks: give --tasks")
    if any(s not in (0, 1) for s in stages) or 0 not in stages:
        raise ValueError(f"stages must be (0,) or (0, 1), got {tuple(stages)}")
    out = Path(out)
    configs = {stage: stage_config(stage, preset, out, list(overrides)) for stage in stages}
    for stage, (cfg, _) in configs.items():  # before anything runs: a finished stage must match this run
        done = completed_model(cfg.run.out)
        diff = stage_difference(cfg, done) if done is not None else None
        if diff:
            raise ValueError(f"{cfg.run.out} was trained with other settings: {diff}; use another --out")
    policy = configs[0][0].stage.init
    if dagger_episodes < 0 or not 0.0 <= beta <= 1.0:
        raise ValueError(f"dagger episodes must be >= 0 and beta in [0, 1], got {dagger_episodes} and {beta}")
    if dagger_episodes:
        if not policy:
            raise ValueError("a DAgger round rolls out the model this piece continues: give 0:stage.init=MODEL")
        meta = read_meta(policy)  # a clear error for a folder that is no checkpoint, before any collection
        stage, memory = meta.get("extra", {}).get("stage"), bool(meta.get("has_tokenizer"))
        if (stage, memory) != (0, False):
            raise ValueError(f"0:stage.init={policy}: a DAgger round of the base rolls out a memory-free stage 0 "
                             f"model, got stage {stage} (memory tokenizer: {memory})")
        if configs[0][0].data.target != "expert":
            raise ValueError(f"a DAgger round trains on the expert's labels: data.target must be expert, got "
                             f"{configs[0][0].data.target!r}")
        dagger_seed = dagger_round_seed(out / "rollouts", weights_sha256(meta), dagger_seed)
        rollout = collect_settings(preset, out, overrides, episodes)  # the demonstrations' workers and seed
        demo_seed = rollout.get("seed", 0)
        if dagger_seed in (demo_seed, HELDOUT_SEED):
            raise ValueError(f"--dagger-seed {dagger_seed} is the seed of the "
                             f"{'demonstrations' if dagger_seed == demo_seed else 'held-out evaluation'}: give another")
    collection = {task: collect_settings(preset, out, overrides, episodes, task) for task in tasks}
    data = {"episodes": {task: c["episodes"] for task, c in collection.items()},
            **({"dagger": {"episodes": dagger_episodes, "beta": beta, "seed": dagger_seed}} if dagger_episodes else {})}
    finished = out / "base.json"
    if completed_model(configs[0][0].run.out) and finished.exists():  # adding episodes would change its cache
        before = json.loads(finished.read_text()).get("data")
        if before is not None and before != data:
            changed = "; ".join(f"{k}: {before.get(k)} then, {data.get(k)} now" for k in sorted({*before, *data})
                                if before.get(k) != data.get(k))
            raise ValueError(f"{out} holds a finished base trained on other data ({changed}); use another --out")
    steps, began = [], time.perf_counter()

    def record(name, t0, **info):
        steps.append({"step": name, "seconds": round(time.perf_counter() - t0, 2), **info})
        print(f"[base] {name}: {steps[-1]['seconds']:.1f} s")

    for task in tasks:
        t0 = time.perf_counter()
        c = collection[task]
        result = collect(CollectConfig(task=task, out=str(out / "demos" / task), obs_mode="rgb", resume=True,
                                       progress=progress, **c))
        record(f"collect {task}", t0, episodes=c["episodes"], written=len(result.written),
               successes=result.successes, restarts=len(result.restarts))
    for task in tasks if dagger_episodes else []:
        t0 = time.perf_counter()
        result = collect_with_policy(CollectConfig(
            task=task, episodes=dagger_episodes, out=str(out / "rollouts" / f"dagger_{dagger_seed}" / task),
            workers=rollout["workers"], policy=policy, beta=beta, expert_labels=True, seed=dagger_seed,
            image_size=meta["model"]["image_size"], resume=True, progress=progress))
        record(f"dagger {task}", t0, episodes=dagger_episodes, written=len(result.written),
               successes=result.successes, restarts=len(result.restarts), policy=policy, beta=beta)
    t0 = time.perf_counter()
    linked = link_mix(out / "demos", tasks, out / "mix", out / "rollouts")
    built = build_cache(out / "mix", out / "cache")
    record("dataset", t0, linked=linked, rows=built.steps, episodes=built.episodes, read=built.read)
    for stage, (cfg, raw) in configs.items():
        t0 = time.perf_counter()
        cfg.run.progress = progress
        done = completed_model(cfg.run.out)
        r = train(cfg, given_model=raw.get("model")) if not done else json.loads(
            (Path(cfg.run.out) / "result.json").read_text())
        record(f"stage{stage}", t0, steps=r.get("steps"), steps_per_s=r.get("steps_per_s"),
               loss_first=r.get("loss_first"), loss_last=r.get("loss_last"), model=r.get("model"))
    report = {"preset": preset, "tasks": tasks, "out": str(out), "data": data, "seconds": round(time.perf_counter() - began, 1),
              "steps": steps, "base": str(out / "stage0" / "model"),
              **({"tokenizer": str(out / "stage1" / "model")} if 1 in stages else {})}
    write_text(out / "base.json", json.dumps(report, indent=2))
    return report


__all__ = ["link_mix", "run_base"]
