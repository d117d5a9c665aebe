"""Soak test of supervised collection: SIGKILL env workers and the parent during a long collection.

    .venv/bin/python scripts/soak.py [--episodes 200] [--worker-kills 5] [--parent-kills 1] [--out DIR]
    .venv/bin/python scripts/soak.py --short     # 12 episodes of 20 steps, 2 worker kills + 1 parent kill

Runs ``nativemem collect`` (2 workers) twice into ``DIR``: once undisturbed (``reference/``) and once
(``soaked/``) while a killer SIGKILLs a random env worker ``--worker-kills`` times (the run restarts the
envs itself) and the whole collect process ``--parent-kills`` times (then this script reruns it with
``--resume``), at random points of the run. Then it checks that exactly the N expected episode files
exist, each equal to the reference's episode of the same index (same seed, bit-identical actions and
states: the envs run with ``fresh_scene``), that no temp file is left, and that ``dataset build`` accepts
them all. It prints and writes ``DIR/soak.json``: kills survived, restarts, episodes lost and duplicates
(both must be 0), wall times. Exit 0 when every check passes.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
EPISODE = re.compile(r"^episode_(\d{6})\.mcap$")
RESTART_LINE = re.compile(r"; restart (\d+)/(\d+):")


def episode_files(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("episode_*.mcap") if EPISODE.match(p.name))


def collect_cmd(config: Path, out: Path, args, *, resume: bool) -> list[str]:
    cmd = [sys.executable, "-m", "nativemem_rl.cli", "collect", "--config", str(config), "--out", str(out),
           "--max-restarts", str(args.worker_kills + 1)]
    return cmd + (["--resume"] if resume else [])


def env_workers(pid: int) -> list[int]:
    """The ParallelEnv worker processes (spawned multiprocessing children) of the collect process ``pid``."""
    found = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    workers = []
    for child in found:
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        except FileNotFoundError:
            continue
        if b"spawn_main" in cmdline:
            workers.append(int(child))
    return workers


def run_soaked(config: Path, out: Path, args, rng: random.Random, log) -> dict:
    """The disturbed collection: worker kills and parent kills at random episode counts."""
    n = args.episodes
    # kill points leave a few episodes to play, so that every worker kill lands in a running collection
    points = sorted(rng.sample(range(1, max(2, n - 4)), min(max(1, n - 5), args.worker_kills + args.parent_kills)))
    kinds = ["worker"] * args.worker_kills + ["parent"] * args.parent_kills
    rng.shuffle(kinds)
    plan = list(zip(points, kinds))
    log(f"kill plan (at episode files on disk): {plan}")
    stats = {"worker_kills": 0, "parent_kills": 0, "runs": 0, "writes": 0, "restarts": 0, "restart_signals": [],
             "run_reports": []}
    killed_pids: set[int] = set()
    resume = False
    began = time.monotonic()
    while True:
        stats["runs"] += 1
        stderr_path = out.parent / f"soaked_run{stats['runs']}.stderr"
        with open(stderr_path, "w") as err:
            proc = subprocess.Popen(collect_cmd(config, out, args, resume=resume), stdout=subprocess.PIPE,
                                    stderr=err, text=True, start_new_session=True)
            before = len(episode_files(out))
            parent_killed, awaited, waited_since, kills_this_run = False, 0, 0.0, 0
            try:
                while proc.poll() is None:
                    done = len(episode_files(out))
                    if awaited:  # the next kill only once the last worker kill's restart is logged
                        logged = sum(1 for line in stderr_path.read_text().splitlines() if RESTART_LINE.search(line))
                        if logged >= awaited or time.monotonic() - waited_since > 300:
                            awaited = 0
                    if plan and not awaited and done >= plan[0][0]:
                        kind = plan[0][1]
                        if kind == "parent":
                            os.killpg(proc.pid, signal.SIGKILL)  # the collect process and its workers
                            proc.wait()
                            plan.pop(0)
                            stats["parent_kills"] += 1
                            parent_killed = True
                            log(f"SIGKILL parent {proc.pid} at {done} episode files")
                            break
                        workers = [w for w in env_workers(proc.pid) if w not in killed_pids]
                        if len(workers) >= 2:  # a running ParallelEnv (not one being rebuilt)
                            victim = rng.choice(workers)
                            try:
                                os.kill(victim, signal.SIGKILL)
                            except ProcessLookupError:
                                continue
                            killed_pids.add(victim)
                            kills_this_run += 1
                            awaited, waited_since = kills_this_run, time.monotonic()
                            plan.pop(0)
                            stats["worker_kills"] += 1
                            log(f"SIGKILL worker {victim} at {done} episode files")
                    time.sleep(0.02)
                stdout = proc.stdout.read() if proc.stdout else ""
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
        lines = stderr_path.read_text().splitlines()
        restarts = [line for line in lines if RESTART_LINE.search(line)]
        stats["restarts"] += len(restarts)
        stats["restart_signals"] += [int(m.group(1)) for line in restarts
                                     for m in [re.search(r"signal (\d+)", line)] if m]
        if parent_killed:
            stats["writes"] += len(episode_files(out)) - before
            resume = True
            continue
        if proc.returncode != 0:
            raise SystemExit(f"soak: collect run {stats['runs']} failed (exit {proc.returncode}):\n"
                             + "\n".join(lines[-20:]))
        report = json.loads(stdout.strip().splitlines()[-1])
        stats["run_reports"].append(report)
        stats["writes"] += report["written"]
        if report["restarts"] != len(restarts):
            raise SystemExit(f"soak: run {stats['runs']} reports {report['restarts']} restarts, logged {len(restarts)}")
        if not plan:
            break
        # the run finished before every kill was made (a kill point past what was left): no more to test
        log(f"run finished with kills left unmade: {plan}")
        break
    stats["seconds"] = round(time.monotonic() - began, 1)
    stats["kills_unmade"] = len(plan)
    return stats


def compare(reference: Path, soaked: Path, n: int, image_atol: int) -> dict:
    import torch

    from nativemem_rl.collectors.mcap_episodes import read_episode

    names = [f"episode_{i:06d}.mcap" for i in range(n)]
    have = {p.name for p in episode_files(soaked)}
    lost = [name for name in names if name not in have]
    extra = sorted(have - set(names))
    mismatched, image_diff = [], 0
    for name in names:
        if name in lost:
            continue
        (a, ma), (b, mb) = read_episode(reference / name), read_episode(soaked / name)
        why = []
        if ma["seed"] != mb["seed"] or ma["episode_index"] != mb["episode_index"]:
            why.append("seed")
        if a.shape != b.shape:
            why.append(f"length {a.shape[0]} vs {b.shape[0]}")
        else:
            if not torch.equal(a["action"], b["action"]):
                why.append(f"actions (max diff {(a['action'] - b['action']).abs().max():.2e})")
            if not torch.equal(a["observation", "state"], b["observation", "state"]):
                why.append("states")
            for key in [k for k in a["observation"].keys() if "image" in k]:
                diff = int((a["observation", key].int() - b["observation", key].int()).abs().max())
                image_diff = max(image_diff, diff)
                if diff > image_atol:
                    why.append(f"{key} (max diff {diff})")
        if why:
            mismatched.append(f"{name}: {', '.join(why)}")
    temp = sorted(p.name for p in soaked.iterdir() if p.name.endswith(".tmp"))
    return {"episodes_expected": n, "episodes_lost": len(lost), "lost": lost, "unexpected_files": extra,
            "mismatched": mismatched, "max_image_diff": image_diff, "temp_files": temp}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--worker-kills", type=int, default=5)
    parser.add_argument("--parent-kills", type=int, default=1)
    parser.add_argument("--max-episode-steps", type=int, default=40)
    parser.add_argument("--obs-mode", choices=["state", "rgb"], default="state")
    parser.add_argument("--image-size", type=int, default=16)
    parser.add_argument("--image-atol", type=int, default=0, help="images: largest pixel difference accepted")
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--seed", type=int, default=0, help="the killer's random seed")
    parser.add_argument("--out", default="runs/soak")
    parser.add_argument("--short", action="store_true",
                        help="12 episodes of 20 steps, 2 worker kills + 1 parent kill (a test runs it)")
    args = parser.parse_args(argv)
    if args.short:
        args.episodes, args.worker_kills, args.parent_kills, args.max_episode_steps = 12, 2, 1, 20
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"soak: {out} is not empty; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    began = time.monotonic()

    def log(message: str) -> None:
        print(f"[soak {time.monotonic() - began:7.1f} s] {message}", flush=True)

    config = out / "collect.yaml"
    config.write_text(json.dumps({  # JSON is YAML
        "task": args.task, "episodes": args.episodes, "workers": 2, "obs_mode": args.obs_mode,
        "image_size": args.image_size, "progress": False,
        "task_kwargs": {"max_episode_steps": args.max_episode_steps, "fresh_scene": True}}))
    reference, soaked = out / "reference", out / "soaked"
    log(f"undisturbed reference: {args.episodes} episodes")
    t0 = time.monotonic()
    done = subprocess.run(collect_cmd(config, reference, args, resume=False), capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"soak: the reference collection failed:\n{done.stderr[-3000:]}")
    reference_s = round(time.monotonic() - t0, 1)
    log(f"reference done in {reference_s} s; soaked run: {args.worker_kills} worker kill(s), "
        f"{args.parent_kills} parent kill(s)")
    stats = run_soaked(config, soaked, args, random.Random(args.seed), log)
    log(f"soaked run done in {stats['seconds']} s; comparing")
    checks = compare(reference, soaked, args.episodes, args.image_atol)
    build = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "dataset", "build", str(soaked), "--out",
                            str(out / "cache")], capture_output=True, text=True)
    duplicates = stats["writes"] - args.episodes
    report = {
        "episodes": args.episodes, "task": args.task, "obs_mode": args.obs_mode,
        "max_episode_steps": args.max_episode_steps, "workers": 2,
        "kills_survived": {"worker": stats["worker_kills"], "parent": stats["parent_kills"]},
        "kills_planned": {"worker": args.worker_kills, "parent": args.parent_kills},
        "restarts": stats["restarts"], "restart_signals": stats["restart_signals"], "runs": stats["runs"],
        "episodes_lost": checks["episodes_lost"], "duplicates": duplicates, "episode_writes": stats["writes"],
        "mismatched": checks["mismatched"], "unexpected_files": checks["unexpected_files"],
        "temp_files": checks["temp_files"], "max_image_diff": checks["max_image_diff"],
        "dataset_build": "ok" if build.returncode == 0 else build.stderr.strip()[-500:],
        "wall_s": {"undisturbed": reference_s, "soaked": stats["seconds"],
                   "ratio": round(stats["seconds"] / max(reference_s, 1e-9), 2)},
    }
    failures = [what for what, bad in [
        ("episodes lost", report["episodes_lost"]), ("duplicates", duplicates),
        ("mismatched episodes", report["mismatched"]), ("unexpected files", report["unexpected_files"]),
        ("temp files left", report["temp_files"]), ("dataset build refused", build.returncode != 0),
        ("worker kills not all made", stats["worker_kills"] != args.worker_kills),
        ("parent kills not all made", stats["parent_kills"] != args.parent_kills),
        ("restarts != worker kills", stats["restarts"] != stats["worker_kills"]),
        ("a restart not by signal 9", any(s != 9 for s in stats["restart_signals"]))] if bad]
    report["passed"], report["failures"] = not failures, failures
    (out / "soak.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report))
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
