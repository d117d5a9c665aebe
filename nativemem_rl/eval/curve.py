"""``nativemem curve``: time-to-success, held-out success against the CPU-hours of training behind each policy.

Each point is one ``eval.json`` (``nativemem eval`` of a checkpoint); its x is the CPU-hours of the whole chain
that trained the checkpoint: its own stage's CPU seconds (every run's training seconds times its threads and
ranks, summed over resumes), plus every stage its ``stage.init`` started from (a shipped model adds the
CPU-hours on its card, once: where the card is the ship of this same chain, from the row the chain joins it).
Only training counts: collections, DAgger rollouts and token caches are not in it.
Checkpoints record their CPU seconds; for one from before they did, the time is estimated from its run's
``result.json`` at the run's average rate (and the point is marked estimated). One curve per task, written as
PNG, JSON and Markdown.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..collectors.disk import write_text
from ..model.checkpoint import shipped_lineage


def run_result(folder: Path) -> dict | None:
    """The ``result.json`` of the run a checkpoint folder belongs to (``run/model``, ``run/checkpoints/step_N``
    or a copy of a step folder beside the run's result)."""
    for parent in (folder.parent, folder.parent.parent):
        if (parent / "result.json").is_file():
            return json.loads((parent / "result.json").read_text())
    return None


def cpu_hours(checkpoint: str | Path) -> tuple[float, bool]:
    """(CPU-hours of training behind ``checkpoint``, whether any part of it was estimated)."""
    walked, shipped, card, row = shipped_lineage(checkpoint)
    hours, estimated = 0.0, False
    for folder, meta in walked:
        extra = meta.get("extra", {})
        if extra.get("train_cpu_seconds") is not None:
            hours += extra["train_cpu_seconds"] / 3600
            continue
        run = run_result(folder)
        if extra.get("step") is None:
            raise ValueError(f"{folder}: the checkpoint records neither its training time nor its step")
        if not run or not run.get("steps_this_run"):
            where = "its run's result.json records no steps_this_run" if run else (
                f"no result.json of its run is beside it ({folder.parent} or {folder.parent.parent})")
            raise ValueError(f"{folder}: the checkpoint records no training time and {where}: its CPU-hours are "
                             "unknown")
        threads = extra.get("train_config", {}).get("run", {}).get("threads", 1) * (run.get("world_size") or 1)
        hours += extra["step"] * run["seconds"] / run["steps_this_run"] * threads / 3600
        estimated = True
    if shipped is not None:  # a shipped model: its card counts its whole chain, less the rows above where we join it
        later = card.get("chain", [])[:row]
        hours += float(card["cpu_hours"]) - sum(s["cpu_hours_last_run"] for s in later)
        estimated = estimated or any(s.get("resumed") for s in card.get("chain", []))
    return hours, estimated


REPORT_KEYS = ("task", "policy", "episodes", "success_rate", "ci_low", "ci_high")  # taken from an eval.json
POINT_KEYS = REPORT_KEYS + ("cpu_hours", "estimated", "eval")  # one point of a curve.json


def read_point(path: str | Path) -> dict:
    """One point from an ``eval.json`` (or the folder holding it)."""
    path = Path(path)
    path = path / "eval.json" if path.is_dir() else path
    try:
        report = json.loads(path.read_text())
        point = {k: report[k] for k in REPORT_KEYS}
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(f"{path}: not an eval.json of nativemem eval ({err!r})") from err
    try:
        hours, estimated = cpu_hours(point["policy"])
    except (OSError, ValueError) as err:  # a relative policy path is read from where nativemem eval ran
        raise ValueError(f"{path}: policy {point['policy']}: {err}") from err
    return {**point, "cpu_hours": round(hours, 3), "estimated": estimated, "eval": str(path)}


def read_curve(path: str | Path) -> list[dict] | None:
    """The points of an earlier ``curve.json`` (task -> points), None for anything else: a published curve goes
    on with new evaluations after the run folders behind its points are gone."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None  # a folder, or not JSON: read_point says what is wrong with it
    if not isinstance(data, dict) or not data or not all(isinstance(v, list) for v in data.values()):
        return None
    points = [point for task_points in data.values() for point in task_points]
    for point in points:
        if not isinstance(point, dict) or not all(k in point for k in POINT_KEYS):
            raise ValueError(f"{path}: not a curve.json of nativemem curve (a point without "
                             f"{', '.join(POINT_KEYS)}: {point!r})")
    return points


def curves(paths, drop=()) -> dict[str, list[dict]]:
    """Points per task, by CPU-hours: every point of each earlier ``curve.json`` and one per ``eval.json``
    (an eval.json given again is read anew, over its point in a curve), less the points whose ``eval`` is in
    ``drop`` (a measurement found stale; its run folder may be gone)."""
    earlier: dict[str, dict] = {}
    fresh: dict[str, dict] = {}
    for p in paths:
        points = read_curve(p)
        if points is None:
            point = read_point(p)
            fresh[point["eval"]] = point
        else:
            earlier.update((point["eval"], point) for point in points)
    points, dropped = {**earlier, **fresh}, set(map(str, drop))
    unknown = dropped - points.keys()
    if unknown:
        raise ValueError(f"--drop {', '.join(sorted(unknown))}: no such point (a point's \"eval\" path, as in "
                         "curve.json)")
    by_task: dict[str, list[dict]] = {}
    for point in (p for key, p in points.items() if key not in dropped):
        by_task.setdefault(point["task"], []).append(point)
    return {t: sorted(v, key=lambda p: p["cpu_hours"]) for t, v in sorted(by_task.items())}


def plot_curves(by_task: dict[str, list[dict]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for task, points in by_task.items():
        xs = [p["cpu_hours"] for p in points]
        ys = [p["success_rate"] for p in points]
        err = [[p["success_rate"] - p["ci_low"] for p in points], [p["ci_high"] - p["success_rate"] for p in points]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=task)
    ax.set_ylim(0, 1.05)
    ax.set_xlim(left=0)
    ax.set_xlabel("CPU-hours of training (the whole chain)")
    ax.set_ylabel("held-out success (95% CI)")
    ax.set_title("time to success", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def markdown(by_task: dict[str, list[dict]]) -> str:
    lines = ["| task | CPU-hours | success [95% CI] | episodes | policy |", "|---|---|---|---|---|"]
    for task, points in by_task.items():
        for p in points:
            lines.append(f"| {task} | {p['cpu_hours']:.2f}{' (est.)' if p['estimated'] else ''} | "
                         f"{p['success_rate']:.0%} [{p['ci_low']:.0%}, {p['ci_high']:.0%}] | {p['episodes']} | "
                         f"`{p['policy']}` |")
    return "\n".join(lines) + "\n"


def write_curves(paths, out: str | Path, drop=()) -> dict[str, list[dict]]:
    """``out/curve.json``, ``curve.md`` and ``curve.png`` from the given evaluations (less ``drop``)."""
    by_task = curves(paths, drop)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "curve.json", json.dumps(by_task, indent=2))
    write_text(out / "curve.md", markdown(by_task))
    plot_curves(by_task, out / "curve.png")
    return by_task


__all__ = ["cpu_hours", "read_point", "read_curve", "curves", "write_curves"]
