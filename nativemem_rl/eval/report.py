"""The evaluation report: success with its 95% interval (Wilson, and TorchRL's bootstrap), stage success,
failures and latency (``summarize``), paired comparison of two reports, and ``eval.json`` / ``eval.md`` /
``eval.png`` / ``episodes.png``."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.collectors import bootstrap_estimate, paired_comparison

from ..collectors.disk import atomic_files
from ..collectors.video import video_links
from .episodes import STUCK_STEPS

FIGURE_BYTES = 100_000  # about what one report figure (a PNG) takes: part of the space checked before writing


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (stays informative at 0/n and n/n, unlike the bootstrap)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre, half = p + z * z / (2 * n), z * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    # it holds p: at n/n the rounding would put the upper end just below 1 (and the report's error bar below 0)
    return max(0.0, min(p, (centre - half) / (1 + z * z / n))), min(1.0, max(p, (centre + half) / (1 + z * z / n)))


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
             *([_backend_line(r["backend"])] if r.get("backend") else []),
             f"- policy query latency ({_latency_scope(r)}): median "
             f"{r['latency_ms_median']:.1f} ms, p95 {r['latency_ms_p95']:.1f} ms over {r['queries']} queries; "
             f"query every {r['query_every']} control steps ({r.get('sampling', 'random')} chunks); "
             f"env steps/s {r['env_steps_per_s']}",
             f"- memory: {_memory_line(r)}",
             f"- held out: {'checked against %d training episodes' % r['heldout']['training_episodes'] if r['heldout']['checked'] else 'not checked'}",
             *([f"- env worker restarts: {r['restarts']} (the episodes in flight replayed from their seeds): "
                + "; ".join(e["error"] for e in r["restart_events"])] if r.get("restarts") else []),
             *([video_links(r["videos"])] if r.get("videos") else []),
             "", "| episode | seed | success | stage | length | failure |", "|---|---|---|---|---|---|"]
    lines += [f"| {e['episode_index']} | {e['seed']} | {e['success']} | S{e['stage']} | {e['length']} | "
              f"{e['failure'] or ''}{': ' + e['failure_detail'] if e.get('failure_detail') else ''} |"
              for e in r["episode_records"]]
    return "\n".join(lines) + "\n"


def _backend_line(backend: dict) -> str:
    where = "a new local cluster" if backend["address"] == "local" else f"the cluster at {backend['address']}"
    return f"- played by {backend['workers']} Ray actors (one env each) on {where} (GCS {backend['cluster']})"


def _latency_scope(report: dict) -> str:
    if report.get("backend", {}).get("kind") == "ray":
        return "one env per forward, timed on each Ray actor"
    return f"all {report['num_envs']} envs in one forward"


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
    """``eval.json``, ``eval.md``, ``eval.png`` and (with ``kept`` episodes) ``episodes.png`` in ``out``, all or
    none: each is written under a temporary name and all are renamed once every one is complete, so a full disk
    leaves the previous report whole (``disk.atomic_files``); the text files' size is checked first."""
    from .visualize import contact_sheet

    names = ["eval.json", "eval.md", "eval.png", *(["episodes.png"] if kept else [])]
    text = [json.dumps(report, indent=2).encode(), markdown(report).encode()]
    with atomic_files([out / name for name in names], need=sum(map(len, text)) + FIGURE_BYTES * (len(names) - 2),
                      what="eval report", suffix=None) as tmps:
        for tmp, data in zip(tmps, text):
            tmp.write_bytes(data)
        plot_report(report, tmps[2])
        if kept:
            contact_sheet([(f"ep {int(t['episode_index'][0])}", t) for t in kept], tmps[3])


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


__all__ = ["wilson_interval", "summarize", "markdown", "plot_report", "write_report", "compare"]
