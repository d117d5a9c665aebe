"""The whole method on one task: collect -> dataset cache -> stage 0 -> stage 1 -> q̂ cache -> stage 2.

Each step is skipped when its output is already there and valid: episodes
(``collect(resume=True)`` completes a partial set), the dataset cache (rebuilt
only when an episode file changed), a stage's ``out/stageN/model`` checkpoint
marked complete, and the token cache tagged with the stage 1 tokenizer's hash.
An interrupted stage resumes from its newest checkpoint.

A finished stage counts as done only if it was trained with the settings of
this run: a rerun with other overrides (``model.width=64``) or another preset is
refused before anything runs, naming the first differing key with its old and
new value (``run.*`` apart from ``run.seed``, and the pipeline's own paths
``data.cache``/``stage.init`` are not compared, so a moved run folder is still
done). ``restart_from="stage1"`` (``--restart-from``) trains that stage and the
later ones anew: their old folders are renamed to ``stageN.replaced-K``, never
deleted (an evaluation report inside one stays there).

A conversion starts from shipped or earlier models instead of training them: ``base=`` (``--from``) is a
memory-free stage 0 checkpoint (the base VLA, ``nativemem base``), so the run collects, trains stage 1 from it
and then stage 2; ``tokenizer=`` (``--tokenizer``) is a stage 1 checkpoint, so only stage 2 is trained. The
demonstrations are rendered at the given model's image size.

Stage configs are ``configs/train/stage{0,1,2}.yaml`` with the preset's
``key=value`` overrides on top (then the variant's, then the caller's), so the YAML files stay the
single description of a stage. Presets are ``configs/presets/<name>.yaml`` (``tiny``: a smoke run of
every piece; ``cpu-small``: the CPU runs of the results; ``full``: sized for one GPU), ablation
variants ``configs/variants.yaml``; each file says what it is for. All are found through
``config_files`` (a checkout's ``configs/`` or the installed package data); a missing one is an error.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from ..config_files import config_file, load_preset, load_variants, preset_names
from ..model.checkpoint import read_meta
from ..train.config import load_train_config
from ..collectors.disk import write_text

CONTROL_HZ = 20


def stage_root(out: Path, variant: str) -> Path:
    return out if variant == "nativemem" else out / "variants" / variant


def stage_overrides(overrides, stage: int) -> list[str]:
    """The caller's ``key=value`` overrides that apply to ``stage``: every plain one, and ``N:key=value`` only
    where N is the stage (``0:optim.steps=18000`` trains stage 0 longer and leaves stage 1 at the preset's)."""
    chosen = []
    for item in overrides:
        head, sep, rest = item.partition(":")
        if sep and head.isdigit():
            if int(head) not in (0, 1, 2) or "=" not in rest:
                raise ValueError(f"override {item!r}: a stage override is N:key=value with N one of 0, 1, 2")
            if int(head) == stage:
                chosen.append(rest)
        else:
            chosen.append(item)
    return chosen


def stage_config(stage: int, preset: str, out: Path, overrides=(), variant: str = "nativemem"):
    p, variants = load_preset(preset), load_variants()
    if variant not in variants:
        raise ValueError(f"--variant must be one of {sorted(variants)}, got {variant!r}")
    path = config_file(f"train/stage{stage}.yaml")
    root = stage_root(out, variant) if stage else out
    base = [f"data.cache={out / 'cache'}", f"run.out={root / f'stage{stage}'}"]
    if stage:
        base.append(f"stage.init={(out if stage == 1 else root) / f'stage{stage - 1}' / 'model'}")
    cfg, raw = load_train_config(path, base + p["common"] + p["stages"][stage] + variants[variant].get(stage, [])
                                 + stage_overrides(overrides, stage), base={"stage": {"stage": stage}})
    horizon = variants[variant].get("horizon_s")
    if horizon and stage:
        frames = max(2, math.ceil(horizon * CONTROL_HZ / cfg.memory.update_every))
        cfg.memory.pin_first = False
        cfg.memory.capacity = frames                                 # stage 2 (and evaluation) slots
        cfg.data.window = min(cfg.data.window, frames - 1)           # stage 1: recent frames + current
    return cfg, raw


def collect_settings(preset: str, out: Path, overrides=(), episodes: int | None = None,
                     task: str | None = None) -> dict:
    """The preset's collection for ``task``, rendered at the stage 0 model's image size (``model.image_size=...``
    sets both); the number of demonstrations is ``episodes`` if given (``CollectConfig`` validates it), else the
    preset's for that task (``task_episodes``), else the preset's."""
    p = load_preset(preset)
    settings = {**p["collect"], "image_size": stage_config(0, preset, out, overrides)[0].model.image_size}
    if episodes is None:
        episodes = p.get("task_episodes", {}).get(task, settings["episodes"])
    return {**settings, "episodes": episodes}


RESTART = ("stage0", "stage1", "stage2")
NOT_COMPARED = {("data", "cache"), ("stage", "init")}  # the pipeline's own layout, not a setting


def _settings(config: dict) -> dict:
    """A stage's train config as the pipeline compares it: what decides the model, not where or how it ran."""
    out = {k: ({n: v for n, v in section.items() if (k, n) not in NOT_COMPARED} if isinstance(section, dict)
               else section) for k, section in config.items() if k != "run"}
    out["run"] = {"seed": config.get("run", {}).get("seed")}
    return out


def stage_difference(cfg, model: Path) -> str | None:
    """The first setting in which the finished stage at ``model`` differs from ``cfg``; None if none."""
    from ..train.resume import comparable_configs, first_difference

    saved = read_meta(model).get("extra", {}).get("train_config")
    if not saved:
        return "train_config (not recorded in its checkpoint)"
    now, saved = comparable_configs(cfg, saved)
    found = first_difference(_settings(now), _settings(saved))
    return f"{found[0]} (was {found[1]!r}, now {found[2]!r})" if found else None


def _set_aside(folder: Path) -> Path:
    """Rename a stage folder out of the way (``stageN.replaced-K``) so the stage starts anew; nothing is deleted.
    The folder's lock is taken first: a training still writing into it is refused, not moved under its feet."""
    from ..collectors.folder_lock import lock_folder

    k = 1
    while folder.with_name(f"{folder.name}.replaced-{k}").exists():
        k += 1
    target = folder.with_name(f"{folder.name}.replaced-{k}")
    with lock_folder(folder, "nativemem pipeline --restart-from"):
        folder.rename(target)
    print(f"[pipeline] {folder.name}: started anew; the previous one is kept in {target}")
    return target


def write_untrained_stage1(cfg) -> Path:
    """The "w/o stage 1" row: stage 0's VLA + a mean-pooling tokenizer over a copy of its encoder, untrained."""
    from ..model.checkpoint import load_checkpoint, save_checkpoint
    from ..model.memory_tokenizer import MemoryTokenizer
    from ..train.checkpointing import MODEL_DIR

    policy, _, _ = load_checkpoint(cfg.stage.init)
    tokenizer = MemoryTokenizer.from_policy(policy, pool="mean")
    policy.init_memory_projection()
    folder = Path(cfg.run.out) / MODEL_DIR
    save_checkpoint(folder, policy, tokenizer, extra={"train_config": cfg.to_dict(), "stage": 1, "step": 0,
                                                      "total_steps": 0, "complete": True, "untrained": True,
                                                      "train_seconds": 0.0, "train_cpu_seconds": 0.0})
    write_text(Path(cfg.run.out) / "result.json", json.dumps({"stage": 1, "steps": 0, "model": str(folder)}))
    return folder


def run_pipeline(task: str, preset: str, out: str | Path, *, progress: bool = True, overrides=(),
                 variant: str = "nativemem", episodes: int | None = None, restart_from: str | None = None,
                 base: str | None = None, tokenizer: str | None = None) -> dict:
    """-> a report dict (also written to ``<stages>/pipeline.json`` and ``.md``; variants: ``configs/variants.yaml``);
    ``restart_from``: ``"stage0"``, ``"stage1"`` or ``"stage2"``, train that stage and the later ones anew;
    ``base`` / ``tokenizer``: start from that stage 0 / stage 1 checkpoint instead of training it."""
    from ..collectors.collect import CollectConfig, collect
    from ..collectors.dataset import build_cache
    from ..train.checkpointing import completed_model
    from ..train.token_cache import write_token_cache
    from ..train.trainer import train

    if preset not in preset_names():
        raise ValueError(f"--preset must be one of {preset_names()}, got {preset!r}")
    variants = load_variants()
    if variant not in variants:
        raise ValueError(f"--variant must be one of {sorted(variants)}, got {variant!r}")
    if restart_from is not None and restart_from not in RESTART:
        raise ValueError(f"--restart-from must be one of {list(RESTART)}, got {restart_from!r}")
    out = Path(out)
    root = stage_root(out, variant)
    first_new = RESTART.index(restart_from) if restart_from else 3
    given = _given_stages(base, tokenizer)
    configs = {stage: stage_config(stage, preset, out, _stage_extra(task, stage) + _init_from(given, stage)
                                   + list(overrides), variant)
               for stage in (0, 1, 2) if stage not in given}
    for stage, (cfg, _) in configs.items():  # before anything runs: a finished stage must match this run
        done = completed_model(cfg.run.out)
        diff = stage_difference(cfg, done) if done is not None and stage < first_new else None
        if diff:
            raise ValueError(f"{cfg.run.out} was trained with other settings: {diff}; pass --restart-from "
                             f"stage{stage} to train stage{stage} and the later stages anew (the old ones are "
                             "kept, renamed), or use another --out")
    for stage in range(max(first_new, len(given)), 3):
        if Path(configs[stage][0].run.out).exists():
            _set_aside(Path(configs[stage][0].run.out))
    out.mkdir(parents=True, exist_ok=True)
    steps, began = [], time.perf_counter()

    def record(name, skipped, t0, **info):
        steps.append({"step": name, "skipped": skipped, "seconds": round(time.perf_counter() - t0, 2), **info})
        print(f"[pipeline] {name}: {'already done' if skipped else 'done'} in {steps[-1]['seconds']:.1f} s")

    t0 = time.perf_counter()
    c = collect_settings(preset, out, overrides, episodes, task)
    if given:  # the demonstrations are seen by the given model: its camera resolution
        c["image_size"] = int(read_meta(given[max(given)])["model"]["image_size"])
    result = collect(CollectConfig(task=task, out=str(out / "demos"), obs_mode="rgb", resume=True, progress=progress,
                                   **c))
    record("collect", not result.written, t0, episodes=c["episodes"], written=len(result.written),
           successes=result.successes, restarts=len(result.restarts))
    t0 = time.perf_counter()
    built = build_cache(out / "demos", out / "cache")
    record("dataset", not built.rebuilt, t0, rows=built.steps, read=built.read, reused=built.reused)

    for stage in (0, 1, 2):
        if stage in given:
            record(f"stage{stage} (given)", True, time.perf_counter(), model=given[stage])
            continue
        if stage == 2:
            t0 = time.perf_counter()
            cached = write_token_cache(given.get(1, root / "stage1" / "model"), out / "cache", progress=progress)
            record("cache-tokens", not cached["computed"], t0, path=cached["path"],
                   tokenizer_hash=cached["tokenizer_hash"], computed_rows=cached["computed_rows"],
                   reused_rows=cached["reused_rows"])
        t0 = time.perf_counter()
        cfg, raw = configs[stage]
        cfg.run.progress = progress
        done = completed_model(cfg.run.out)
        if stage == 1 and variants[variant].get("skip_stage1") and not done:
            write_untrained_stage1(cfg)
            record("stage1 (skipped: mean-pool tokenizer)", False, t0, steps=0)
            continue
        r = train(cfg, given_model=raw.get("model")) if not done else json.loads(
            (Path(cfg.run.out) / "result.json").read_text())
        record(f"stage{stage}", bool(done), t0, steps=r.get("steps"), steps_per_s=r.get("steps_per_s"),
               loss_first=r.get("loss_first"), loss_last=r.get("loss_last"), model=r.get("model"))

    report = {"task": task, "preset": preset, "variant": variant, "out": str(out),
              "seconds": round(time.perf_counter() - began, 1), "steps": steps, "model": str(root / "stage2" / "model")}
    write_text(root / "pipeline.json", json.dumps(report, indent=2))
    lines = [f"# pipeline {task} ({preset}, {variant})", "", "| step | skipped | seconds | steps/s | loss first -> last |",
             "|---|---|---|---|---|"]
    for s in steps:
        loss = (f"{s['loss_first']:.3f} -> {s['loss_last']:.3f}" if s.get("loss_last") is not None else "")
        lines.append(f"| {s['step']} | {s['skipped']} | {s['seconds']} | {s.get('steps_per_s') or ''} | {loss} |")
    lines.append(f"\ntotal {report['seconds']} s; final model {report['model']}")
    write_text(root / "pipeline.md", "\n".join(lines) + "\n")
    return report


def _given_stages(base: str | None, tokenizer: str | None) -> dict[int, str]:
    """{stage: checkpoint} of the stages a conversion starts from (checked to be of that stage)."""
    if base and tokenizer:
        raise ValueError("give --from (a stage 0 base) or --tokenizer (a stage 1 model), not both: a tokenizer "
                         "already holds the base it was trained on")
    if tokenizer:  # its own base, as recorded; a shipped tokenizer's record is cleared, its base is inside it
        init = read_meta(tokenizer).get("extra", {}).get("train_config", {}).get("stage", {}).get("init", "")
        given = {0: init or f"(the base inside {tokenizer})", 1: tokenizer}
    else:
        given = {0: base} if base else {}
    for stage, path in given.items():
        if stage == 0 and tokenizer:
            continue
        meta = read_meta(path)
        trained = meta.get("extra", {}).get("stage", meta.get("extra", {}).get("train_config", {})
                                            .get("stage", {}).get("stage"))
        if trained is not None and int(trained) != stage:
            raise ValueError(f"{path} is a stage {trained} checkpoint; {'--from' if stage == 0 else '--tokenizer'} "
                             f"takes a stage {stage} one")
    return given


def _init_from(given: dict[int, str], stage: int) -> list[str]:
    """The ``stage.init`` override of the first stage trained after the given ones."""
    return [f"stage.init={given[stage - 1]}"] if given.get(stage - 1) else []


def _stage_extra(task: str, stage: int) -> list[str]:
    if stage == 1 and task.split("-v")[0] == "GroceryCheckout":
        return ["data.exclude_tasks=[]"]  # a GroceryCheckout-only run has nothing else to learn from
    return []


__all__ = ["collect_settings", "run_pipeline", "stage_config", "stage_overrides", "stage_root"]
