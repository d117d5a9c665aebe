"""The report of one ``nativemem bench`` run: BENCHMARKS.md tables and the PNG figures."""

from __future__ import annotations

import subprocess
from pathlib import Path

from .bench import BENCHMARKS, describe


def lscpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return ""
    keep = ("Architecture", "CPU(s)", "Model name", "Thread(s) per core", "Core(s) per socket", "Socket(s)",
            "L1d cache", "L2 cache", "L3 cache", "Hypervisor vendor", "Flags")
    lines = [line for line in out.splitlines() if line.split(":")[0].strip() in keep]
    return "\n".join(line if not line.startswith("Flags") else line[:60] + " ..." for line in lines)


# -- figures -----------------------------------------------------------------------------------------------
def _caption(results: dict) -> str:
    return f"{describe(results['machine'])}\n`{results['command']}`"


def plot(results: dict, folder: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pngs = {}
    lat = results.get("latency")
    if lat:
        fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))
        for key, label, style, colour in (("native", "NativeMEM (1 token / frame-view)", "o-", "C0"),
                                          ("native_queue", f"NativeMEM, queue of {lat['capacity']} slots", "x--",
                                           "C2"),
                                          ("dense", "dense history (16 tokens / frame-view)", "s-", "C3")):
            rows = [r for r in lat["rows"] if "median_ms" in r.get(key, {})]
            if not rows:
                continue
            t = [max(r["T"], 1) for r in rows]
            med = [r[key]["median_ms"] for r in rows]
            p95 = [r[key]["p95_ms"] for r in rows]
            ax_t.plot(t, med, style, label=label, color=colour)
            if key != "native_queue":
                ax_t.fill_between(t, med, p95, alpha=0.15, color=colour)
            mem = [(max(r["T"], 1), r[key]["peak_mb"]) for r in rows if "peak_mb" in r[key]]
            if mem and key != "native_queue":
                ax_m.plot(*zip(*mem), style, label=label, color=colour)
        skipped = [r["T"] for r in lat["rows"] if "skipped" in r["dense"]]
        for ax, ylabel in ((ax_t, "action-chunk latency, ms (median; band to p95)"),
                           (ax_m, "peak resident memory, MB (whole process)")):
            ax.set_xscale("log")
            ax.set_xlabel("history length T, frames x 2 views (T=0 drawn at 1)")
            ax.set_ylabel(ylabel)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        ax_t.set_yscale("log")
        ax_m.set_ylim(bottom=0)
        ax_t.axhline(100, color="grey", ls=":", lw=1)
        ax_t.text(1, 110, "100 ms", color="grey", fontsize=8)
        if skipped:
            ax_t.text(0.98, 0.02, f"dense skipped at T = {', '.join(map(str, skipped))} (time limit)",
                      transform=ax_t.transAxes, ha="right", fontsize=7)
        fig.suptitle("Inference latency and memory vs history length (cf. paper Fig. 5a)\n" + _caption(results),
                     fontsize=8)
        fig.tight_layout()
        pngs["latency"] = folder / "latency_memory.png"
        fig.savefig(pngs["latency"], dpi=110)
        plt.close(fig)
    tr = results.get("train")
    if tr:
        fig, (ax2, ax1) = plt.subplots(1, 2, figsize=(11, 4.0))
        caps = [r["capacity"] for r in tr["stage2"]]
        ax2.plot(caps, [r["cached"]["steps_per_s"] for r in tr["stage2"]], "o-", label="cached q̂")
        ax2.plot(caps, [r["reencoded"]["steps_per_s"] for r in tr["stage2"]], "s-", label="re-encoded every step")
        ax2.set_xlabel("stage 2 memory slots per sample (x 2 views)")
        ax2.set_title("stage 2", fontsize=9)
        ax1.plot([r["window"] for r in tr["stage1"]], [r["steps_per_s"] for r in tr["stage1"]], "o-")
        ax1.set_xlabel("stage 1 history window (frames besides first and current)")
        ax1.set_title("stage 1", fontsize=9)
        for ax in (ax1, ax2):
            ax.set_xscale("log", base=2)
            ax.set_ylabel(f"optimizer steps/s (batch {tr['batch']})")
            ax.grid(True, which="both", alpha=0.3)
        ax2.legend(fontsize=8)
        fig.suptitle("Training throughput\n" + _caption(results), fontsize=8)
        fig.tight_layout()
        pngs["train"] = folder / "train_throughput.png"
        fig.savefig(pngs["train"], dpi=110)
        plt.close(fig)
    return pngs


# -- the Markdown report --------------------------------------------------------------------------------------
def _ms(entry: dict, key: str = "median_ms") -> str:
    return f"{entry[key]:.1f}" if key in entry else "-"


def _targets(rows: list[dict]) -> list[str]:
    return [f"| {t['name']} | {t['value']} | {t['target']} | {'met' if t['met'] else '**missed**'} |" for t in rows]


def markdown(results: dict, pngs: dict) -> str:
    m = results["machine"]
    lines = ["# Benchmarks", "",
             "Measured by `" + results["command"] + "` on " + results["started"] + f" ({results['seconds']} s).",
             "Machine: " + describe(m) + f"; device {m['device']}.", "",
             "```", results.get("lscpu", ""), "```", ""]
    targets = [t for name in BENCHMARKS if name in results for t in results[name].get("targets", [])]
    if targets:
        lines += ["## Targets", "", "| target | measured | wanted | |", "|---|---|---|---|", *_targets(targets), ""]
    lat = results.get("latency")
    if lat:
        by_t = {r["T"]: r for r in lat["rows"]}
        lines += ["## Latency and memory vs history length (`benchmarks.bench_latency`)", "",
                  f"![latency and memory vs T]({pngs.get('latency', '')})", "",
                  f"Queue: {lat['capacity']} slots. Peak memory: {lat.get('memory_method') or 'not measured'}.", "",
                  "| T | NativeMEM tokens | NativeMEM median / p95 ms | queue median ms | dense tokens | "
                  "dense median / p95 ms | dense / NativeMEM | NativeMEM peak (extra) MB | dense peak (extra) MB |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in lat["rows"]:
            n, d, q = r["native"], r["dense"], r.get("native_queue", {})
            dense = f"{d['median_ms']:.1f} / {d['p95_ms']:.1f}" if "median_ms" in d else d["skipped"]
            ratio = f"{d['median_ms'] / n['median_ms']:.1f}" if "median_ms" in d else "-"
            nm = f"{n['peak_mb']:.0f} ({n['extra_mb']:.1f})" if "peak_mb" in n else "-"
            dm = f"{d['peak_mb']:.0f} ({d['extra_mb']:.1f})" if "peak_mb" in d else "-"
            lines.append(f"| {r['T']} | {r['native_tokens']} | {n['median_ms']:.1f} / {n['p95_ms']:.1f} | "
                         f"{_ms(q)} | {r['dense_tokens']} | {dense} | {ratio} | {nm} | {dm} |")
        lines.append("")
        diag = [t for t in (0, 200) if t in by_t and "native_backbone" in by_t[t]]
        if diag:
            lines += ["| T | backbone tokens | ViT + backbone ms | action head ms (chunk - backbone) | chunk ms | "
                      "chunk without K/V reuse ms |", "|---|---|---|---|---|---|"]
            for t in diag:
                r = by_t[t]
                chunk, bb = r["native"]["median_ms"], r["native_backbone"]["median_ms"]
                lines.append(f"| {t} | {r['native_tokens']} | {bb:.1f} | {chunk - bb:.1f} | {chunk:.1f} | "
                             f"{r['native_no_kv_reuse']['median_ms']:.1f} |")
            lines.append("")
    tok = results.get("tokenizer")
    if tok:
        c = tok["costs"]
        lines += ["## Memory tokenizer cost (`benchmarks.bench_tokenizer`)", "",
                  "| work (batch 1, both views) | median ms | p95 ms |", "|---|---|---|"]
        for key, entry in c.items():
            lines.append(f"| {key} | {entry['median_ms']:.2f} | {entry['p95_ms']:.2f} |")
        lines += ["", f"update / vision encoder: {tok['update_over_vision']:.2f}x", ""]
        side = tok.get("side_by_side")
        if side:
            p, t = side["policy"], side["tokenizer"]
            lines += ["| process | alone calls/s | side by side calls/s |", "|---|---|---|",
                      f"| policy (chunk, {tok['history_frames']} frames) | {p['alone']['per_s']} | "
                      f"{p['together']['per_s']} |",
                      f"| memory tokenizer (update) | {t['alone']['per_s']} | {t['together']['per_s']} |", ""]
    tr = results.get("train")
    if tr:
        lines += ["## Training throughput (`benchmarks.bench_train`)", "",
                  f"![training throughput]({pngs.get('train', '')})", "",
                  f"Batch {tr['batch']}, {tr['steps']} timed steps per variant.", "",
                  "| stage 2 memory slots | memory tokens | frame-views re-encoded per step | cached steps/s | "
                  "re-encoded steps/s | cached / re-encoded |", "|---|---|---|---|---|---|"]
        for r in tr["stage2"]:
            lines.append(f"| {r['capacity']} | {r['memory_tokens']} | {r['frame_views_encoded_per_step']} | "
                         f"{r['cached']['steps_per_s']:.3f} | {r['reencoded']['steps_per_s']:.3f} | "
                         f"{r['speedup']:.2f} |")
        lines += ["", "| stage 1 window | frames per sample | frame-views tokenized per step | steps/s |",
                  "|---|---|---|---|"]
        for r in tr["stage1"]:
            lines.append(f"| {r['window']} | {r['frames']} | {r['frame_views_tokenized_per_step']} | "
                         f"{r['steps_per_s']:.3f} |")
        lines.append("")
    lines += ["JSON of this run: `bench/benchmarks.json`.", ""]
    return "\n".join(lines)


__all__ = ["plot", "markdown", "lscpu"]
