"""One pass over the GPU paths of the project, each step timed, its error captured, the next step run anyway.

    scripts/gpu_check.sh [OUT]          # = python scripts/gpu_check.py --out OUT (default runs/gpu_check)

Steps (each a subprocess with its own timeout; under 8 minutes in all on one H100):

1. ``env``: ``make_env(sim_backend="gpu", num_envs=64)`` (CUDA sim, ManiSkill's CUDA renderer), TorchRL's
   ``check_env_specs``, 50 random steps timed (env steps/s);
2. ``collect``: ``nativemem collect`` of 4 expert episodes (32 px, 60 steps) and ``nativemem dataset build``;
3. ``train_stage0/1/2``: 200 optimizer steps of each stage at the tiny preset's sizes with ``run.device=cuda``
   (and ``nativemem cache-tokens`` before stage 2);
4. ``eval``: ``nativemem eval`` of the stage 2 model, 10 episodes on 10 batched GPU envs;
5. ``latency``: ``benchmarks.bench_latency --quick --device cuda`` (the GPU column).

It writes ``OUT/gpu_check.json``: per step the command, ``ok``, seconds, return code, what it measured
(the JSON the command printed) and the tail of its output where it failed. Without a CUDA device it exits
with code 2 ("no CUDA device: ..."). ``NATIVEMEM_GPU_CHECK_DRY=1`` runs nothing on a device: every step's
command line is built at the smallest size and checked (the CLI parses it, the train configs load with its
overrides, the benchmark parses its flags), and the JSON records the commands with ``dry: true``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks/ is a package of the checkout
TASK = "PutBackBlock-v1"
DRY = os.environ.get("NATIVEMEM_GPU_CHECK_DRY") == "1"

ENV_STEP = """
import json, time, torch
from torchrl.envs.utils import check_env_specs
from nativemem_rl.envs.factory import make_env
n = {num_envs}
t0 = time.perf_counter()
env = make_env({task!r}, num_envs=n, sim_backend="gpu", image_size=64)
made = time.perf_counter() - t0
check_env_specs(env)
env.reset()
t0 = time.perf_counter()
rollout = env.rollout(50, break_when_any_done=False)
torch.cuda.synchronize()
steps = time.perf_counter() - t0
print(json.dumps({{"num_envs": n, "make_s": round(made, 2), "batch": list(rollout.batch_size),
                  "image": list(rollout["observation", "image"].shape), "device": str(rollout.device),
                  "env_steps_per_s": round(50 * n / steps, 1)}}))
"""


def steps(out: Path, python: str) -> list[dict]:
    """The steps: name, argv, timeout (s), and for train steps the config + overrides (checked in a dry run)."""
    from nativemem_rl.config_files import load_preset

    tiny = load_preset("tiny")
    tiny_model = [o for o in tiny["stages"][0] if o.startswith("model.")]
    n_steps, episodes, envs = (2, 1, 1) if DRY else (200, 4, 10)
    cli = [python, "-m", "nativemem_rl.cli"]
    demos, cache = out / "demos", out / "cache"
    common = [f"data.cache={cache}", "run.device=cuda", f"optim.steps={n_steps}", "run.checkpoint_every=100",
              "run.tensorboard=false", *[o for o in tiny["common"] if not o.startswith("run.checkpoint_every")]]
    train = []
    for stage in (0, 1, 2):
        overrides = [*common, f"run.out={out / f'stage{stage}'}",
                     *[o for o in tiny["stages"][stage] if not o.startswith("optim.steps")]]
        if stage:
            overrides.append(f"stage.init={out / f'stage{stage - 1}' / 'model'}")
        config = str(ROOT / "configs" / "train" / f"stage{stage}.yaml")
        train.append({"name": f"train_stage{stage}", "argv": [*cli, "train", "--config", config, "--no-progress",
                                                              *overrides],
                      "timeout": 120, "config": config, "overrides": overrides})
    return [
        {"name": "env", "argv": [python, "-c", ENV_STEP.format(num_envs=1 if DRY else 64, task=TASK)],
         "timeout": 120, "code": True},
        {"name": "collect", "argv": [*cli, "collect", "--task", TASK, "--episodes", str(episodes), "--out",
                                     str(demos), "--image-size", "32", "--expert-labels", "--workers", "1"],
         "timeout": 90},
        {"name": "dataset_build", "argv": [*cli, "dataset", "build", str(demos), "--out", str(cache), "--json"],
         "timeout": 60},
        train[0], train[1],
        {"name": "cache_tokens", "argv": [*cli, "cache-tokens", "--tokenizer", str(out / "stage1" / "model"),
                                          "--data", str(cache), "--no-progress"], "timeout": 60},
        train[2],
        {"name": "eval", "argv": [*cli, "eval", "--policy", str(out / "stage2" / "model"), "--task", TASK,
                                  "--episodes", str(envs), "--num-envs", str(envs), "--max-episode-steps", "60",
                                  "--out", str(out / "eval"), "--no-progress", "--no-heldout-check"],
         "timeout": 120},
        {"name": "latency", "argv": [python, "-m", "benchmarks.bench_latency", "--quick", "--device", "cuda",
                                     "--no-progress", "--json", str(out / "latency.json")], "timeout": 120},
    ]


def check_command(step: dict) -> None:
    """Dry run: the command line is one its program accepts (nothing runs)."""
    argv = step["argv"]
    if step.get("code"):
        compile(argv[2], step["name"], "exec")
    elif argv[2] == "nativemem_rl.cli":
        from nativemem_rl.cli import build_parser

        build_parser().parse_args(argv[3:])
        if "config" in step:
            from nativemem_rl.train.config import load_train_config

            load_train_config(step["config"], step["overrides"])
    else:
        from benchmarks.bench_latency import parser

        parser().parse_args(argv[3:])


def last_json(text: str):
    for line in reversed(text.strip().splitlines()):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/gpu_check")
    args = p.parse_args(argv)
    out = Path(args.out).resolve()
    if not DRY:
        import torch

        if not torch.cuda.is_available():
            print(f"no CUDA device: torch {torch.__version__} sees none (torch.cuda.is_available() is False); "
                  "run this on a CUDA machine, or NATIVEMEM_GPU_CHECK_DRY=1 to check the command lines",
                  file=sys.stderr)
            return 2
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "MS_LOG_LEVEL": "error"}
    report = {"dry": DRY, "out": str(out), "steps": []}
    began = time.perf_counter()
    for step in steps(out, sys.executable):
        record = {"name": step["name"], "command": shlex.join(step["argv"]) if not step.get("code") else
                  "python -c <env step: make_env(sim_backend='gpu') + check_env_specs + 50 steps>"}
        t0 = time.perf_counter()
        try:
            if DRY:
                check_command(step)
                record.update(ok=True)
            else:
                done = subprocess.run(step["argv"], cwd=ROOT, env=env, capture_output=True, text=True,
                                      timeout=step["timeout"])
                record.update(ok=done.returncode == 0, returncode=done.returncode, measured=last_json(done.stdout))
                if done.returncode:
                    record["output_tail"] = (done.stdout + done.stderr)[-3000:]
        except subprocess.TimeoutExpired as err:
            record.update(ok=False, error=f"timed out after {step['timeout']} s",
                          output_tail=((err.stdout or b"")[-1500:].decode(errors="replace")
                                       + (err.stderr or b"")[-1500:].decode(errors="replace")))
        except (Exception, SystemExit) as err:  # noqa: BLE001 - a step's failure is recorded, the next one runs
            record.update(ok=False, error=f"{type(err).__name__}: {err}")
        record["seconds"] = round(time.perf_counter() - t0, 2)
        report["steps"].append(record)
        print(f"{record['name']:14s} {'ok' if record['ok'] else 'FAILED'} {record['seconds']:7.1f} s", flush=True)
        (out / "gpu_check.json").write_text(json.dumps(report, indent=2))
    report.update(passed=all(s["ok"] for s in report["steps"]), seconds=round(time.perf_counter() - began, 1))
    (out / "gpu_check.json").write_text(json.dumps(report, indent=2))
    print(f"{'passed' if report['passed'] else 'FAILED'}: {out / 'gpu_check.json'}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
