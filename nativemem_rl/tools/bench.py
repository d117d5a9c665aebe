"""What the efficiency benchmarks share, and running them for ``nativemem bench`` (``cli.tools``).

The benchmarks are modules of the top-level ``benchmarks`` folder of a checkout
(``python -m benchmarks.bench_latency``, ``bench_tokenizer``, ``bench_train``, ...),
each runnable on its own and printing its own table; this module holds what they
share (machine description, timers, peak-memory probes, the default model) and
imports them by module name or runs them in worker processes; ``bench_report``
renders one report of tables and figures. Every number in the report is measured in that one run, and every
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

from ..collectors.disk import write_text

CHECKOUT = Path(__file__).resolve().parents[2]  # the repository root, which holds benchmarks/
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
        write_text(Path(json_path), json.dumps(result, indent=2))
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

    from ..baselines.dense_history import DenseHistoryPolicy
    from ..model.config import NativeMemConfig
    from ..model.language import Vocabulary
    from ..model.memory_tokenizer import MemoryTokenizer
    from ..model.policy import NativeMemPolicy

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


__all__ = ["CHECKOUT", "BENCHMARKS", "machine", "describe", "report", "timed", "summary_ms", "PeakMemory",
           "default_models", "load_benchmark", "module_command", "worker"]
