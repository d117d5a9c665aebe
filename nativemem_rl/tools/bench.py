"""``nativemem bench``: run the efficiency benchmarks and write their tables (Markdown, JSON, PNG).

The benchmarks are modules of the top-level ``benchmarks`` folder of a checkout
(``python -m benchmarks.bench_latency``, ``bench_tokenizer``, ``bench_train``, ...),
each runnable on its own and printing its own table; this module holds what they
share (machine description, timers, peak-memory probes, the default model) and the
verb that imports them by module name, runs them and renders one report of
tables. Every number in the report is measured in that one run, and every
comparison is a ratio of variants measured interleaved, because a shared
machine's load moves absolute times around.

Peak memory on CPU is the process's resident-set high-water mark (Linux
``VmHWM``), reset before each measurement through ``/proc/self/clear_refs``
after ``malloc_trim``, in a fresh worker process per model; on CUDA it is
``torch.cuda.max_memory_allocated``.
"""

from __future__ import annotations

import ctypes
import importlib
import json
import math
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

CHECKOUT = Path(__file__).resolve().parents[1]  # the repository root, which holds benchmarks/
BENCHMARKS = ("latency", "tokenizer", "train")
INSTRUCTION = "press the red button then the blue one"


# -- machine -----------------------------------------------------------------------------------------------
def machine(device: str = "cpu") -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        found = re.search(r"Model name:\s*(.+)", out)
        cpu = found.group(1).strip() if found else cpu
    except (OSError, subprocess.SubprocessError):
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "python": platform.python_version(), "platform": platform.platform(), "device": device,
            "load_average_1min": round(os.getloadavg()[0], 2)}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def describe(m: dict) -> str:
    where = m.get("gpu") or f"{m['cpu']}, {m['cores']} cores"
    return f"{where}; torch {m['torch']}, {m['threads']} thread(s); load average {m['load_average_1min']}"


def report(result: dict, script: str, argv, print_table, json_path: str | None) -> int:
    """A bench script's ending: record its command line, print its table, write its JSON if asked."""
    result["command"] = f"python -m benchmarks.{Path(script).stem} " + " ".join(sys.argv[1:] if argv is None else argv)
    print_table(result)
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=2))
    return 0


def link_files(files, folder: Path, names=None) -> None:
    """Hard-link ``files`` into ``folder`` (under ``names``, default their own), copying across file systems:
    a bench script's scratch copy of a dataset that never touches the original."""
    folder.mkdir(parents=True, exist_ok=True)
    for path, name in zip(files, names or [p.name for p in files]):
        try:
            os.link(path, folder / name)
        except OSError:  # another file system
            shutil.copy2(path, folder / name)


# -- timing -----------------------------------------------------------------------------------------------
def sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def timed(fn, device: str = "cpu") -> float:
    """Seconds of one call (synchronised on CUDA)."""
    sync(device)
    start = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - start


def summary_ms(seconds: list[float]) -> dict:
    ms = sorted(s * 1e3 for s in seconds)
    p95 = ms[min(len(ms) - 1, math.ceil(0.95 * len(ms)) - 1)]
    return {"median_ms": round(statistics.median(ms), 3), "p95_ms": round(p95, 3), "n": len(ms)}


# -- peak memory ------------------------------------------------------------------------------------------
def _proc_kb(field: str) -> int | None:
    try:
        found = re.search(rf"{field}:\s+(\d+) kB", Path("/proc/self/status").read_text())
    except OSError:
        return None
    return int(found.group(1)) if found else None


class PeakMemory:
    """Peak memory of one block of work: ``with PeakMemory(device) as p: ...`` then ``p.peak_mb``
    (process high-water mark during the block) and ``p.extra_mb`` (above what was resident before it)."""

    def __init__(self, device: str = "cpu"):
        self.device = device
        self.method = "cuda max_memory_allocated" if device.startswith("cuda") else "VmHWM reset by clear_refs"

    def __enter__(self):
        if self.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.before = torch.cuda.memory_allocated()
            return self
        try:
            ctypes.CDLL("libc.so.6").malloc_trim(0)  # hand freed heap back, so the baseline is what is in use
        except (OSError, AttributeError):
            pass
        try:
            Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
            self.resettable = True
        except OSError:
            self.resettable = False
            self.method = "VmHWM (not resettable here: a process-lifetime peak)"
        self.before = (_proc_kb("VmRSS") or 0) * 1024
        return self

    def __exit__(self, *exc):
        if self.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize()
            peak = torch.cuda.max_memory_allocated()
        else:
            peak = (_proc_kb("VmHWM") or 0) * 1024
        self.peak_mb = round(peak / 2**20, 1)
        self.extra_mb = round(max(0, peak - self.before) / 2**20, 1)
        return False


# -- the model under test ---------------------------------------------------------------------------------
def default_models(device: str = "cpu", seed: int = 0):
    """(NativeMemPolicy, DenseHistoryPolicy sharing its parameters, MemoryTokenizer) at ``NativeMemConfig()``."""
    import torch

    from .config import NativeMemConfig
    from .dense_history import DenseHistoryPolicy
    from .language import Vocabulary
    from .memory_tokenizer import MemoryTokenizer
    from .policy import NativeMemPolicy

    torch.manual_seed(seed)
    cfg = NativeMemConfig()
    vocab = Vocabulary.from_instructions([INSTRUCTION])
    native = NativeMemPolicy(cfg, vocab)
    dense = DenseHistoryPolicy(cfg, vocab)
    for name, param in native.named_parameters():  # the very same tensors: same numbers, same cache footprint
        owner, _, leaf = name.rpartition(".")
        dense.get_submodule(owner)._parameters[leaf] = param
    tokenizer = MemoryTokenizer.from_policy(native)
    return native.to(device).eval(), dense.to(device).eval(), tokenizer.to(device).eval()


def load_benchmark(name: str):
    """Import the module ``benchmarks.bench_<name>``. The benchmarks are not part of the installed package:
    when ``benchmarks`` is not importable (``nativemem`` started outside the checkout's root), the checkout
    this package was loaded from is put on ``sys.path`` first."""
    module = f"benchmarks.bench_{name}"
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        if error.name not in ("benchmarks", module) or not (CHECKOUT / "benchmarks" / "__init__.py").is_file():
            raise
    sys.path.insert(0, str(CHECKOUT))
    for name in [m for m in sys.modules if m == "benchmarks" or m.startswith("benchmarks.")]:
        del sys.modules[name]  # another installed package of that name answered first
    return importlib.import_module(module)


def module_command(script: Path) -> list[str]:
    """``python -m benchmarks.<stem>``: a benchmark's worker process, run from the checkout's root."""
    return [sys.executable, "-m", f"benchmarks.{Path(script).stem}"]


def worker(script: Path, args: list[str], timeout: float) -> dict:
    """Run ``python -m benchmarks.<script stem> --worker ...`` in a fresh process; its last stdout line is JSON."""
    proc = subprocess.run([*module_command(script), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=CHECKOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if proc.returncode:
        raise RuntimeError(f"{script.name} {' '.join(args)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# -- the `nativemem bench` verb ------------------------------------------------------------------------------
def bench_cmd(args) -> int:
    """Latency/memory vs history length, tokenizer cost, training throughput -> BENCHMARKS.md, JSON, PNG."""
    from tqdm import tqdm

    out = Path(args.out)
    figures = out / "bench"
    figures.mkdir(parents=True, exist_ok=True)
    command = "nativemem bench" + (" --quick" if args.quick else "") + f" --out {args.out}" + (
        f" --device {args.device}" if args.device != "cpu" else "") + (
        f" --threads {args.threads}" if args.threads != 1 else "")
    only = [b for b in (args.only.split(",") if args.only else BENCHMARKS)]
    unknown = sorted(set(only) - set(BENCHMARKS))
    if unknown:
        raise ValueError(f"--only: unknown benchmark(s) {unknown}; choose from {list(BENCHMARKS)}")
    import torch

    torch.set_num_threads(args.threads)
    started = time.time()
    results = {"command": command, "quick": args.quick, "machine": machine(args.device),
               "lscpu": _lscpu(), "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(started))}
    bar = tqdm(only, desc="bench", unit="benchmark", disable=not args.progress)
    for name in bar:
        bar.set_postfix(running=name)
        script = load_benchmark(name)
        script_args = script.parser().parse_args(
            (["--quick"] if args.quick else []) + ["--device", args.device, "--threads", str(args.threads)]
            + ([] if args.progress else ["--no-progress"]))
        results[name] = script.run(script_args)
        results[name]["command"] = command
        json_path = figures / "benchmarks.json"
        json_path.write_text(json.dumps(results, indent=2))  # what is done so far survives a later failure
    results["seconds"] = round(time.time() - started, 1)
    json_path.write_text(json.dumps(results, indent=2))
    pngs = plot(results, figures)
    md = out / "BENCHMARKS.md"
    md.write_text(markdown(results, {k: v.relative_to(out).as_posix() for k, v in pngs.items()}))
    print(f"wrote {md}, {json_path} and {', '.join(str(p) for p in pngs.values())} in {results['seconds']} s")
    for name in only:
        for t in results[name].get("targets", []):
            print(f"target {t['name']}: {t['value']} (want {t['target']}) -> {'met' if t['met'] else 'MISSED'}")
    return 0


def add_bench_verb(sub) -> None:
    p = sub.add_parser("bench", help=bench_cmd.__doc__, description=bench_cmd.__doc__)
    p.add_argument("--quick", action="store_true", help="few history lengths and repetitions (about a minute)")
    p.add_argument("--out", default="runs/bench", help="BENCHMARKS.md here, JSON and PNGs in OUT/bench/")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the machine is shared)")
    p.add_argument("--only", help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.set_defaults(func=bench_cmd)


def _lscpu() -> str:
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
