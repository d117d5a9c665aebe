"""``nativemem experiment``: train and evaluate every row of a results table (paper Tables 1 and 4).

For each task the plain pipeline runs once (``out/<task>``: demos, cache, stage 0/1/2); each ablation
row is a pipeline variant (``configs/variants.yaml``) sharing its demos, cache and stage 0. Every row is
then evaluated on the same held-out episodes (``evaluation.evaluate``, skipped when its ``eval.json`` is
already there for the same episodes and seed), and the table is written as JSON, Markdown and a PNG: one row per
method, one column per task, the average last, plus the paired NativeMEM - memory-free difference.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

from .episodes import HELDOUT_SEED
from .evaluation import EvalConfig, evaluate, time_limit
from .pipeline import run_pipeline, stage_root
from .report import compare
from ..collectors.disk import write_text

# row key -> (label, pipeline variant or scripted policy name, model stage)
ROWS = {
    "memory-free-vla": ("memory-free VLA (stage 0, no memory)", "nativemem", 0),
    "nativemem": ("NativeMEM", "nativemem", 2),
    "no-stage1": ("w/o stage 1 (mean-pooled encoder features)", "no-stage1", 2),
    "unfrozen-vla": ("unfrozen VLA during stage 1", "unfrozen-vla", 2),
    "sparse-0.5hz": ("sparse memory update (0.5 Hz)", "sparse-0.5hz", 2),
    "short-2s": ("short horizon: last 2 s only", "short-2s", 2),
    "short-4s": ("short horizon: last 4 s only", "short-4s", 2),
    "short-6s": ("short horizon: last 6 s only", "short-6s", 2),
    "expert": ("scripted expert (privileged state)", "expert", None),
    "memory-free-expert": ("memory-free scripted expert", "memory-free", None),
}
SUITES = {
    "table1": ["memory-free-vla", "nativemem"],
    "table4": ["nativemem", "no-stage1", "unfrozen-vla", "sparse-0.5hz", "short-2s", "short-4s", "short-6s",
               "memory-free-vla"],
}


def row_policy(out: Path, key: str, task: str = "", models: Path | None = None) -> str:
    """The policy of a row: a scripted one's name, the run's stage model under ``out``, or with ``models`` the
    shipped one: ``base`` for the memory-free VLA (one base for every task), ``<row>-<task>`` for the others,
    the task lowercased without its version (``nativemem-putbackblock``)."""
    _, variant, stage = ROWS[key]
    if stage is None:
        return variant
    if models is not None:
        name = "base" if key == "memory-free-vla" else f"{key}-{task.lower().rsplit('-v', 1)[0]}"
        return str(models / name)
    return str((out if stage == 0 else stage_root(out, variant)) / f"stage{stage}" / "model")


def _cached_eval(path: Path, episodes: int, seed: int, policy: str, task_kwargs: dict) -> dict | None:
    """The report in ``path`` if it is of the same episodes, seed, policy and task options (the time limit),
    sampled the way ``evaluate`` samples by default (a report from before the ``sampling`` key sampled chunks
    at random, one from before ``task_kwargs`` ran the task's own options)."""
    if not path.is_file():
        return None
    report = json.loads(path.read_text())
    same = (report.get("episodes") == episodes and report.get("seed") == seed
            and report.get("sampling", "random") == EvalConfig.sampling
            and report.get("task_kwargs", {}) == task_kwargs
            and Path(report.get("policy", "")).resolve() == Path(policy).resolve())
    return report if same else None


def run_experiment(suite: str, tasks: list[str], preset: str, out: str | Path, *, episodes: int = 50,
                   num_envs: int = 2, seed: int = HELDOUT_SEED, scripted: bool = False, train: bool = True,
                   results: str | Path | None = None, progress: bool = True, max_episode_steps: int = 0,
                   models: str | Path | None = None) -> dict:
    """Every row of ``suite`` on every task: trained by the pipeline (unless ``train=False``) or, with
    ``models``, the shipped models of that folder (``row_policy``), nothing trained; -> the table dict."""
    if suite not in SUITES:
        raise ValueError(f"--suite must be one of {sorted(SUITES)}, got {suite!r}")
    keys = SUITES[suite] + (["expert", "memory-free-expert"] if scripted else [])
    out = Path(out)
    task_kwargs = time_limit(max_episode_steps)
    limit = f" --max-episode-steps {max_episode_steps}" if max_episode_steps else ""
    cells: dict[str, dict[str, dict]] = {k: {} for k in keys}
    for task in tasks:
        task_out = out / task
        for key in keys:
            _, variant, stage = ROWS[key]
            policy = row_policy(task_out, key, task, Path(models) if models else None)
            if stage is not None and train and not models:
                run_pipeline(task, preset, task_out, progress=progress, variant=variant)
            if stage is not None and not Path(policy).is_dir():
                hint = "not shipped" if models else "run without --no-train"
                print(f"[experiment] {task} {key}: no model at {policy} ({hint})")
                continue
            eval_dir = task_out / "evals" / key
            report = _cached_eval(eval_dir / "eval.json", episodes, seed, policy, task_kwargs) or evaluate(
                EvalConfig(task=task, policy=policy, episodes=episodes, num_envs=num_envs, seed=seed,
                           out=str(eval_dir), progress=progress, task_kwargs=task_kwargs))
            report["command"] = (f"nativemem eval --policy {policy} --task {task} --episodes {episodes} "
                                 f"--num-envs {num_envs} --seed {seed}{limit}")
            report["contact_sheet"] = str(eval_dir / "episodes.png")
            cells[key][task] = report
            print(f"[experiment] {task} {key}: success {report['success_rate']:.2f} "
                  f"[{report['ci_low']:.2f}, {report['ci_high']:.2f}]")
    table = {"suite": suite, "preset": None if models else preset, "models": str(models) if models else None,
             "tasks": tasks, "episodes": episodes, "seed": seed, "max_episode_steps": max_episode_steps,
             "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}",
             "command": "nativemem " + " ".join(sys.argv[1:]) if sys.argv and "experiment" in sys.argv else None,
             "rows": [], "paired": {}}
    for key in keys:
        row = {"key": key, "label": ROWS[key][0], "cells": {}}
        for task, r in cells[key].items():
            row["cells"][task] = {k: r[k] for k in ("success_rate", "ci_low", "ci_high", "stage_success", "failures",
                                                    "mean_length", "latency_ms_median", "command", "contact_sheet")}
        rates = [c["success_rate"] for c in row["cells"].values()]
        row["average"] = sum(rates) / len(rates) if rates and len(rates) == len(tasks) else None
        table["rows"].append(row)
    for task in tasks:
        if task in cells.get("nativemem", {}) and task in cells.get("memory-free-vla", {}):
            table["paired"][task] = compare(cells["nativemem"][task], cells["memory-free-vla"][task])
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / f"results_{suite}.json", json.dumps(table, indent=2))
    text = markdown(table)
    write_text(out / f"results_{suite}.md", text)
    plot_table(table, out / f"results_{suite}.png")
    if results:
        write_marked_section(Path(results), f"nativemem experiment {suite}", text)
    return table


def write_marked_section(path: Path, name: str, text: str) -> None:
    """Put ``text`` between ``<!-- name -->`` markers in ``path``, leaving everything else in the file as it was.

    The section replaces the same-named one already there, or is appended (the file is created if missing),
    so a hand-written results file can hold the generated table without being overwritten."""
    begin, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    section = f"{begin}\n{text.rstrip()}\n{end}\n"
    old = path.read_text() if path.exists() else ""
    if old.count(begin) != old.count(end) or old.count(begin) > 1:
        raise ValueError(f"{path}: expected at most one {begin} ... {end} pair, found {old.count(begin)} "
                         f"begin and {old.count(end)} end markers; fix the file by hand")
    if begin in old:
        head, rest = old.split(begin, 1)
        if end not in rest:
            raise ValueError(f"{path}: {end} comes before {begin}; fix the file by hand")
        new = head + section + rest.split(end, 1)[1].removeprefix("\n")
    else:
        new = old + ("\n" if old and not old.endswith("\n") else "") + ("\n" if old else "") + section
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, new)


def markdown(table: dict) -> str:
    tasks = table["tasks"]
    source = f"the models of {table['models']}" if table.get("models") else f"{table['preset']} preset"
    lines = [f"## {table['suite']}: {source}, {table['episodes']} held-out episodes per cell "
             f"(seed {table['seed']}"
             + (f", time limit {table['max_episode_steps']} control steps" if table.get("max_episode_steps") else "")
             + ")", "", f"Machine: {table['machine']}.", ""]
    if table.get("command"):
        lines += [f"Command: `{table['command']}`", ""]
    lines += ["| method | " + " | ".join(tasks) + " | average |", "|---|" + "---|" * (len(tasks) + 1)]
    for row in table["rows"]:
        cells, missing = [], "not shipped" if table.get("models") else "not run"
        for task in tasks:
            c = row["cells"].get(task)
            cells.append(f"{c['success_rate']:.0%} [{c['ci_low']:.0%}, {c['ci_high']:.0%}]" if c else missing)
        average = f"{row['average']:.0%}" if row["average"] is not None else "-"
        lines.append(f"| {row['label']} | " + " | ".join(cells) + f" | {average} |")
    lines += ["", "Cells: success rate [95% Wilson interval]."]
    for task, p in table["paired"].items():
        lines.append(f"- {task}: NativeMEM - memory-free VLA = {p['estimate']:+.0%} (paired bootstrap 95% CI "
                     f"{p['ci_low']:+.0%} to {p['ci_high']:+.0%}; probability of improvement "
                     f"{p['probability_of_improvement']:.2f})")
    lines += ["", "Stage success and failure reasons per cell:", ""]
    for row in table["rows"]:
        for task, c in row["cells"].items():
            stages = " ".join(f"{k} {v:.0%}" for k, v in c["stage_success"].items())
            lines.append(f"- {row['label']}, {task}: {stages}; failures {c['failures'] or 'none'}; "
                         f"mean length {c['mean_length']:.0f}; `{c['command']}`; contact sheet "
                         f"{c['contact_sheet']}")
    return "\n".join(lines) + "\n"


def plot_table(table: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, rows = table["tasks"], table["rows"]
    width = 0.8 / max(1, len(rows))
    fig, ax = plt.subplots(figsize=(2.2 * len(tasks) + 3, 3.2))
    for i, row in enumerate(rows):
        xs, ys, lo, hi = [], [], [], []
        for t, task in enumerate(tasks):
            c = row["cells"].get(task)
            if c:
                xs.append(t + (i - (len(rows) - 1) / 2) * width)
                ys.append(c["success_rate"])
                lo.append(c["success_rate"] - c["ci_low"])
                hi.append(c["ci_high"] - c["success_rate"])
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=row["label"])
    ax.set_xticks(range(len(tasks)), tasks, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("held-out success (95% CI)")
    source = table.get("models") or table["preset"]
    ax.set_title(f"{table['suite']} ({source}, {table['episodes']} episodes per cell)", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["ROWS", "SUITES", "row_policy", "run_experiment"]
