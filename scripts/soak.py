"""Soak test of supervised collection: dead env workers, a killed parent and a full disk in one collection.

    .venv/bin/python scripts/soak.py [--episodes 200] [--worker-kills 5] [--parent-kills 1] [--enospc 1] [--out DIR]
    .venv/bin/python scripts/soak.py --short     # 6 episodes of 40 steps, 1 worker kill

Runs ``nativemem collect`` twice: once undisturbed into ``DIR/reference`` (``--reference-workers``, default 2
env workers), and once with 2 env workers into ``DIR/soaked`` while this script, at random points of the
run (episode files on disk):

- SIGKILLs a random env worker ``--worker-kills`` times: the run rebuilds its envs and replays the
  episodes in flight from their seeds (each kill waits for the last one's restart to be logged);
- SIGKILLs the collect process and its workers ``--parent-kills`` times, then reruns it with ``--resume``;
- fills the disk ``--enospc`` times: ``DIR/soaked`` is a tmpfs mounted for the run (root only) and is
  remounted at the size it holds, so the next episode write fails with the kernel's ENOSPC; the run
  stops, the script checks that no partial or temporary file is left, gives the space back and reruns
  it with ``--resume``. Without root (no mount) the full disk is skipped and the report says why.

Then it checks that exactly the N expected episode files exist, each byte-identical to the reference's
episode of the same index (the envs run with ``fresh_scene``, so an episode is a function of its index
alone; images, with ``--obs-mode rgb``, may differ by ``--image-atol``), that no episode was written
twice, that no temporary file is left, that every restart was caused by signal 9 of a killed worker and
is counted in the collect summary JSON of its run, and that ``dataset build`` accepts every file. It
prints and writes ``DIR/soak.json``: kills survived, restarts, episodes lost and duplicates (both must be
0), wall times against the undisturbed run. Exit 0 when every check passes.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
EPISODE = re.compile(r"^episode_(\d{6})\.mcap$")
RESTART_LINE = re.compile(r"; restart (\d+)/(\d+): ")
LOCK_FILE = ".nativemem.lock"
NO_SPACE = ("no space left", "enospc", "errno 28")  # how a full disk is reported, in lower case
BATCH_STEPS = 64  # steps per worker in one batch of collect's Collector: the episodes a kill can land after


def episode_files(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("episode_*.mcap") if EPISODE.match(p.name))


def collect_cmd(config: Path, out: Path, max_restarts: int, *, resume: bool) -> list[str]:
    return [sys.executable, "-m", "nativemem_rl.cli", "collect", "--config", str(config), "--out", str(out),
            "--max-restarts", str(max_restarts), *(["--resume"] if resume else [])]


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


class SmallDisk:
    """A tmpfs at ``path`` (root only) that can be shrunk to what it holds: the next write gets ENOSPC."""

    def __init__(self, path: Path, size: int):
        self.path, self.size, self.mounted = path, size, False
        path.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                              capture_output=True, text=True)
        self.why_not = None if done.returncode == 0 else (done.stderr.strip() or f"mount exit {done.returncode}")
        self.mounted = done.returncode == 0

    def used(self) -> int:
        st = os.statvfs(self.path)
        return (st.f_blocks - st.f_bfree) * st.f_frsize

    def _remount(self, size: int) -> bool:
        return subprocess.run(["mount", "-o", f"remount,size={size}", str(self.path)],
                              capture_output=True).returncode == 0

    def fill(self) -> int:
        """Shrink to the space in use (retried: a file being written grows meanwhile); -> the new size."""
        for _ in range(50):
            size = self.used()
            if self._remount(size):
                return size
            time.sleep(0.01)
        raise SystemExit(f"soak: could not shrink the tmpfs at {self.path} to its use ({self.used()} bytes)")

    def free(self) -> None:
        if not self._remount(self.size):
            raise SystemExit(f"soak: could not grow the tmpfs at {self.path} back to {self.size} bytes")

    def unmount(self) -> None:
        if self.mounted:
            subprocess.run(["umount", str(self.path)], capture_output=True)
            self.mounted = False


def plan_events(args, rng: random.Random) -> list[tuple[int, str]]:
    """(episode files on disk, what happens then), in order. A worker kill leaves more episodes to play than
    the collector's batch in progress can end (episodes at their time limit), so that it lands in a running
    collection: a worker that dies after the last step anyone needs costs nothing and is not noticed (the
    check "restarts != worker kills" then fails the soak). The other events need one more episode to write."""
    kinds = ["worker"] * args.worker_kills + ["parent"] * args.parent_kills + ["enospc"] * args.enospc
    rng.shuffle(kinds)
    per_batch = 2 * (BATCH_STEPS // args.max_episode_steps + 1)  # episodes 2 workers can end in one batch
    bounds = {"worker": args.episodes - per_batch - 1, "parent": args.episodes - 1, "enospc": args.episodes - 1}
    points: list[tuple[int, str]] = []
    for kind in kinds:
        free = sorted(set(range(1, bounds[kind] + 1)) - {p for p, _ in points})
        if not free:
            raise SystemExit(f"soak: no room for a {kind} event among {args.episodes} episodes of "
                             f"{args.max_episode_steps} steps; collect more episodes")
        points.append((rng.choice(free), kind))
    return sorted(points)


def run_soaked(config: Path, out: Path, args, plan: list, disk: SmallDisk | None, rng: random.Random, log) -> dict:
    """The disturbed collection, run (and rerun with --resume) until the set is complete."""
    stats = {"worker_kills": 0, "parent_kills": 0, "enospc": 0, "runs": [], "killed_pids": [], "restarts": [],
             "enospc_checks": []}
    seen: dict[str, set[int]] = {}  # episode file name -> the inodes it has had (a rewrite is a new inode)

    def scan():
        for path in episode_files(out):
            try:
                seen.setdefault(path.name, set()).add(path.stat().st_ino)
            except FileNotFoundError:
                pass

    plan = list(plan)
    resume, began = False, time.monotonic()
    max_restarts = args.worker_kills + 1
    while True:
        number = len(stats["runs"]) + 1
        stderr_path = out.parent / f"soaked_run{number}.stderr"
        run = {"run": number, "resume": resume, "ended_by": None, "restarts_logged": 0}
        with open(stderr_path, "w") as err:
            proc = subprocess.Popen(collect_cmd(config, out, max_restarts, resume=resume), stdout=subprocess.PIPE,
                                    stderr=err, text=True, start_new_session=True)
            awaited, waited_since = 0, 0.0
            try:
                while proc.poll() is None:
                    scan()
                    done = len(seen)
                    if awaited:  # the next event only once the last worker kill's restart is logged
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
                            run["ended_by"] = "SIGKILL"
                            log(f"SIGKILL parent {proc.pid} at {done} episode files")
                            break
                        if kind == "enospc":
                            size = disk.fill()
                            plan.pop(0)
                            run["ended_by"] = "ENOSPC"
                            log(f"disk full at {done} episode files (tmpfs shrunk to {size} bytes)")
                            try:
                                proc.wait(timeout=900)
                            except subprocess.TimeoutExpired:
                                raise SystemExit(f"soak: run {number} went on for 15 minutes on a full disk") from None
                            break
                        workers = env_workers(proc.pid)
                        if len(workers) >= 2:  # a ParallelEnv running or starting (not one being rebuilt)
                            victim = rng.choice(workers)
                            try:
                                os.kill(victim, signal.SIGKILL)
                            except ProcessLookupError:
                                continue
                            stats["killed_pids"].append(victim)
                            awaited = sum(1 for line in stderr_path.read_text().splitlines()
                                          if RESTART_LINE.search(line)) + 1
                            waited_since = time.monotonic()
                            plan.pop(0)
                            stats["worker_kills"] += 1
                            log(f"SIGKILL worker {victim} at {done} episode files")
                    time.sleep(0.02)
                stdout = proc.stdout.read() if proc.stdout else ""
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
        scan()
        lines = stderr_path.read_text().splitlines()
        restarts = [line for line in lines if RESTART_LINE.search(line)]
        run["restarts_logged"] = len(restarts)
        for line in restarts:
            sig, pid = re.search(r"dead \(signal (\d+)", line), re.search(r"\(pid (\d+)\) dead", line)
            stats["restarts"].append({"run": number, "signal": int(sig.group(1)) if sig else None,
                                      "pid": int(pid.group(1)) if pid else None})
        run["exit"] = proc.returncode
        stats["runs"].append(run)
        if run["ended_by"] == "SIGKILL":
            resume = True
            continue
        if run["ended_by"] == "ENOSPC":
            said = [line for line in lines if any(s in line.lower() for s in NO_SPACE)]
            check = {"run": number, "exit": proc.returncode, "reported": bool(said),
                     "message": said[-1] if said else None,
                     "left": sorted(p.name for p in out.iterdir() if p.name != LOCK_FILE and not EPISODE.match(p.name))}
            from nativemem_rl.collectors.mcap_episodes import read_metadata

            for path in episode_files(out):  # every file under a final name is complete
                try:
                    read_metadata(path)
                except Exception as err:  # noqa: BLE001 - reported as a failed check
                    check.setdefault("unreadable", []).append(f"{path.name}: {err}")
            stats["enospc_checks"].append(check)
            stats["enospc"] += 1
            if proc.returncode == 0 or not check["reported"]:
                raise SystemExit(f"soak: run {number} did not stop on the full disk (exit {proc.returncode}):\n"
                                 + "\n".join(lines[-20:]))
            disk.free()
            resume = True
            continue
        if proc.returncode != 0:
            raise SystemExit(f"soak: collect run {number} failed (exit {proc.returncode}):\n" + "\n".join(lines[-20:]))
        report = json.loads(stdout.strip().splitlines()[-1])
        run["summary"] = report
        run["ended_by"] = "done"
        break
    stats["seconds"] = round(time.monotonic() - began, 1)
    stats["events_unmade"] = plan
    stats["writes"] = sum(len(inodes) for inodes in seen.values())
    return stats


def compare(reference: Path, soaked: Path, n: int, image_atol: int) -> dict:
    """Each soaked episode against the reference's of the same index: file bytes, else decoded content."""
    import torch

    from nativemem_rl.collectors.mcap_episodes import read_episode

    names = [f"episode_{i:06d}.mcap" for i in range(n)]
    have = {p.name for p in soaked.iterdir()}
    lost = [name for name in names if name not in have]
    identical, mismatched, image_diff = 0, [], 0
    for name in names:
        if name in lost:
            continue
        if (reference / name).read_bytes() == (soaked / name).read_bytes():
            identical += 1
            continue
        (a, ma), (b, mb) = read_episode(reference / name), read_episode(soaked / name)
        why = [f"metadata {key}" for key in sorted(set(ma) | set(mb)) if ma.get(key) != mb.get(key)]
        if a.shape != b.shape:
            why.append(f"length {a.shape[0]} vs {b.shape[0]}")
        else:
            for key in a.keys(include_nested=True, leaves_only=True):
                x, y = a[key], b[key]
                if "image" in str(key):
                    diff = int((x.int() - y.int()).abs().max()) if x.numel() else 0
                    image_diff = max(image_diff, diff)
                    if diff > image_atol:
                        why.append(f"{key} (max pixel diff {diff})")
                elif not torch.equal(x, y):
                    why.append(f"{key}" + (f" (max diff {(x.float() - y.float()).abs().max():.2e})"
                                           if x.shape == y.shape and x.is_floating_point() else ""))
        if why:
            mismatched.append(f"{name}: {', '.join(why)}")
    temp = sorted(p for p in have if p.endswith(".tmp"))
    unexpected = sorted(p for p in have if p not in names and p != LOCK_FILE and p not in temp)
    return {"episodes_lost": len(lost), "lost": lost, "byte_identical": identical, "mismatched": mismatched,
            "max_image_diff": image_diff, "temp_files": temp, "unexpected_files": unexpected}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--worker-kills", type=int, default=5)
    parser.add_argument("--parent-kills", type=int, default=1)
    parser.add_argument("--enospc", type=int, default=1, help="full disks (root: a tmpfs for the soaked folder)")
    parser.add_argument("--max-episode-steps", type=int, default=40)
    parser.add_argument("--obs-mode", choices=["state", "rgb"], default="state")
    parser.add_argument("--image-size", type=int, default=16)
    parser.add_argument("--image-atol", type=int, default=0, help="images: largest pixel difference accepted")
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--seed", type=int, default=0, help="the killer's random seed")
    parser.add_argument("--out", default="runs/soak")
    parser.add_argument("--reference-workers", type=int, default=2,
                        help="env workers of the undisturbed run (its episodes do not depend on it)")
    parser.add_argument("--short", action="store_true",
                        help="6 episodes of 40 steps, 1 worker kill, no parent kill or full disk, a 1-worker "
                             "reference (tests/test_soak.py runs it)")
    args = parser.parse_args(argv)
    if args.short:
        args.episodes, args.worker_kills, args.parent_kills, args.enospc = 6, 1, 0, 0
        args.max_episode_steps, args.reference_workers = 40, 1
    out = Path(args.out).resolve()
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
    rng = random.Random(args.seed)
    plan = plan_events(args, rng)
    log(f"undisturbed reference: {args.episodes} episodes")
    t0 = time.monotonic()
    done = subprocess.run(collect_cmd(config, reference, 0, resume=False)
                          + ["--workers", str(args.reference_workers)], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"soak: the reference collection failed:\n{done.stderr[-3000:]}")
    reference_s = round(time.monotonic() - t0, 1)
    disk = None
    if args.enospc:
        size = 2 * sum(p.stat().st_size for p in episode_files(reference)) + (8 << 20)
        disk = SmallDisk(soaked, size)
        if not disk.mounted:
            log(f"no full disk: a tmpfs could not be mounted at {soaked} ({disk.why_not})")
            plan = [event for event in plan if event[1] != "enospc"]
    log(f"reference done in {reference_s} s; soaked run, events at episode files: {plan}")
    try:
        stats = run_soaked(config, soaked, args, plan, disk if disk and disk.mounted else None, rng, log)
        log(f"soaked run done in {stats['seconds']} s; comparing")
        checks = compare(reference, soaked, args.episodes, args.image_atol)
        cache = out / "cache"
        build = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "dataset", "build", str(soaked), "--out",
                                str(cache)], capture_output=True, text=True)
        built = (len(json.loads((cache / "manifest.json").read_text())["files"])
                 if build.returncode == 0 else None)
        if disk is not None and disk.mounted:  # the files outlive the tmpfs, for a look after a failed check
            shutil.copytree(soaked, out / "soaked.files")
    finally:
        if disk is not None:
            disk.unmount()
    final = stats["runs"][-1]["summary"]
    restarts = stats["restarts"]
    summarized = [e for r in stats["runs"] if "summary" in r for e in r["summary"]["restart_events"]]
    report = {
        "episodes": args.episodes, "task": args.task, "obs_mode": args.obs_mode,
        "max_episode_steps": args.max_episode_steps, "workers": 2, "reference_workers": args.reference_workers,
        "kills_survived": {"worker": stats["worker_kills"], "parent": stats["parent_kills"]},
        "enospc_survived": stats["enospc"],
        "enospc": "tmpfs remounted at its use" if disk and disk.why_not is None
                  else (f"not injected: {disk.why_not}" if disk else "not asked"),
        "planned": {"worker": args.worker_kills, "parent": args.parent_kills,
                    "enospc": args.enospc if not disk or disk.why_not is None else 0},
        "restarts": len(restarts), "restart_signals": [r["signal"] for r in restarts],
        "restarts_in_summaries": len(summarized),
        "runs": [{k: v for k, v in r.items() if k != "summary"} for r in stats["runs"]],
        "episodes_lost": checks["episodes_lost"], "duplicates": stats["writes"] - (args.episodes
                                                                                     - checks["episodes_lost"]),
        "episode_writes": stats["writes"], "byte_identical": checks["byte_identical"],
        "mismatched": checks["mismatched"], "unexpected_files": checks["unexpected_files"],
        "temp_files": checks["temp_files"], "max_image_diff": checks["max_image_diff"],
        "enospc_checks": stats["enospc_checks"],
        "dataset_build": "ok" if build.returncode == 0 else build.stderr.strip()[-500:], "dataset_episodes": built,
        "wall_s": {"undisturbed": reference_s, "soaked": stats["seconds"],
                   "ratio": round(stats["seconds"] / max(reference_s, 1e-9), 2)},
    }
    planned = report["planned"]
    final_runs = [r for r in stats["runs"] if "summary" in r]
    failures = [what for what, bad in [
        ("episodes lost", report["episodes_lost"]), ("duplicates", report["duplicates"]),
        ("mismatched episodes", report["mismatched"]), ("unexpected files", report["unexpected_files"]),
        ("temp files left", report["temp_files"]), ("dataset build refused", build.returncode != 0),
        ("dataset build did not take every episode", built != args.episodes),
        ("events not all made", stats["events_unmade"]),
        ("worker kills not all made", stats["worker_kills"] != planned["worker"]),
        ("parent kills not all made", stats["parent_kills"] != planned["parent"]),
        ("full disks not all made", stats["enospc"] != planned["enospc"]),
        ("restarts != worker kills", len(restarts) != stats["worker_kills"]),
        ("a restart not by signal 9", any(r["signal"] != 9 for r in restarts)),
        ("a restart naming a worker that was not killed",
         any(r["pid"] not in stats["killed_pids"] for r in restarts)),
        ("a run's summary JSON miscounts its restarts",
         any(r["summary"]["restarts"] != r["restarts_logged"] for r in final_runs)),
        ("a summary's restart not signal 9 of a killed worker",
         any(e["signal"] != 9 or not e["workers"] or any(w["pid"] not in stats["killed_pids"] for w in e["workers"])
             for e in summarized)),
        ("the final run does not account for every episode",
         final["written"] + final["already_there"] != args.episodes),
        ("a full disk left a partial or temporary file",
         any(c.get("left") or c.get("unreadable") for c in stats["enospc_checks"])),
    ] if bad]
    report["passed"], report["failures"] = not failures, failures
    (out / "soak.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report))
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
