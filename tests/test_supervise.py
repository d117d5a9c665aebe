"""Supervised runs: an env worker SIGKILLed mid-run costs a restart, not the collection or the evaluation.

Real 2-worker ``ParallelEnv`` runs (state observations, 40-step episodes): a helper thread SIGKILLs one
worker once; the run finishes, every episode is there exactly once and equals an undisturbed run's
episode of the same index (seed and actions), and the restart is counted with signal 9.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.mcap_episodes import read_episode, read_metadata
from nativemem_rl.collectors.supervise import Restarts, RestartsExhausted
from nativemem_rl.envs import make_expert
from nativemem_rl.envs.factory import WorkerLost, exit_cause
from nativemem_rl.envs.maniskill_env import episode_seed
from nativemem_rl.eval.episodes import StepPolicy, run_episodes

TASK = "PutBackBlock-v1"
# fresh_scene: each episode in a new scene, so that it is bit-for-bit a function of its index alone (PhysX
# otherwise carries solver state from episode to episode within a process, and a restart changes what a
# process played before)
SHORT = {"max_episode_steps": 40, "fresh_scene": True}
EPISODES = 8


def _kill_one_worker(killed: list) -> None:
    """SIGKILL one live env worker of this process (a ``multiprocessing`` child); its pid goes to ``killed``."""
    workers = sorted((w for w in multiprocessing.active_children() if w.is_alive()), key=lambda w: w.pid)
    assert workers, "no env worker to kill"
    os.kill(workers[-1].pid, signal.SIGKILL)
    killed.append(workers[-1].pid)


def _kill_when(ready, killed: list, timeout: float = 240) -> threading.Thread:
    def watch():
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not ready():
            time.sleep(0.02)
        if ready():
            _kill_one_worker(killed)
    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def _episodes(out) -> dict:
    return {int(p.name[8:14]): read_episode(p) for p in sorted(out.glob("episode_*.mcap"))}


def test_exit_causes_in_words():
    assert exit_cause(-9) == "signal 9 (SIGKILL)" and exit_cause(1) == "exit code 1"
    assert exit_cause(None) == "exit not reaped"
    restarts = Restarts(1, "collect T into X", resume_hint="; rerun with --resume")
    lost = WorkerLost("Cannot proceed, worker 1 dead (signal 9 (SIGKILL))",
                      [{"worker": 1, "pid": 42, "exitcode": -9, "cause": "signal 9 (SIGKILL)"}])
    restarts.record(lost, left=3)
    assert restarts.summary()["restarts"] == 1 and restarts.events[0]["signal"] == 9
    with pytest.raises(RestartsExhausted, match=r"died 2 times, more than max_restarts=1 .*rerun with --resume"):
        restarts.record(lost, left=2)


@pytest.mark.timeout(900)
def test_a_worker_killed_mid_collection_is_restarted_and_the_set_equals_an_undisturbed_one(tmp_path):
    def config(out):
        return CollectConfig(task=TASK, episodes=EPISODES, out=str(out), workers=2, obs_mode="state",
                             task_kwargs=SHORT, progress=False)
    calm = collect(config(tmp_path / "calm"))
    assert calm.restarts == []
    out, killed = tmp_path / "killed", []
    killer = _kill_when(lambda: len(list(out.glob("episode_*.mcap"))) >= 1, killed)
    result = collect(config(out))
    killer.join()
    assert len(killed) == 1, "the worker was not killed during the run"
    assert len(result.restarts) == 1, result.restarts
    event = result.restarts[0]
    assert event["signal"] == 9 and event["exitcode"] == -9 and "SIGKILL" in event["error"], event
    assert 0 < event["episodes_left"] < EPISODES, event  # killed mid-run: episodes were replayed
    assert [w["pid"] for w in event["workers"]] == killed
    # every episode exactly once, each written once, no temp file left
    names = sorted(p.name for p in out.iterdir())
    assert [n for n in names if n.startswith("episode_")] == [f"episode_{i:06d}.mcap" for i in range(EPISODES)]
    assert not [n for n in names if n.endswith(".tmp")]
    assert sorted(result.written) == list(range(EPISODES)) and len(result.written) == EPISODES
    calm_eps, killed_eps = _episodes(tmp_path / "calm"), _episodes(out)
    for i in range(EPISODES):
        (a, meta_a), (b, meta_b) = calm_eps[i], killed_eps[i]
        assert meta_a["seed"] == meta_b["seed"] == episode_seed(i, 0)
        assert a.shape == b.shape, i
        assert torch.equal(a["action"], b["action"]), (i, (a["action"] - b["action"]).abs().max())
        assert torch.equal(a["observation", "state"], b["observation", "state"]), i
        assert meta_a["success"] == meta_b["success"], i


@pytest.mark.timeout(600)
def test_the_collect_cli_reports_restarts_and_stops_resumably_past_the_budget(tmp_path):
    out = tmp_path / "demos"
    cmd = [sys.executable, "-m", "nativemem_rl.cli", "collect", "--task", TASK, "--episodes", "6", "--out", str(out),
           "--obs-mode", "state", "--workers", "2", "--max-restarts", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not list(out.glob("episode_*.mcap")):
            time.sleep(0.05)
        workers = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        workers = [int(p) for p in workers if "spawn_main" in open(f"/proc/{p}/cmdline").read().replace("\0", " ")]
        assert workers, "no env worker found"
        os.kill(max(workers), signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, stderr[-2000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("nativemem collect: error: collect PutBackBlock-v1 into"), stderr[-2000:]
    assert "more than max_restarts=0" in last and "signal 9 (SIGKILL)" in last and "--resume" in last, last
    done = subprocess.run(cmd[:-2] + ["--resume"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["restarts"] == 0 and report["written"] + report["already_there"] == 6
    seeds = [read_metadata(p)["seed"] for p in sorted(out.glob("episode_*.mcap"))]
    assert seeds == [episode_seed(i, 0) for i in range(6)]


class _KillOnce(TensorDictModuleBase):
    """The expert, which on its ``at``-th query has a helper thread SIGKILL one env worker."""

    def __init__(self, expert, at: int, killed: list):
        super().__init__()
        self.expert, self.at, self.killed, self.calls = expert, at, killed, 0
        self.in_keys, self.out_keys = list(expert.in_keys), ["action"]

    def forward(self, tensordict):
        self.calls += 1
        if self.calls == self.at:
            thread = threading.Thread(target=_kill_one_worker, args=(self.killed,))
            thread.start()
            thread.join()
        return self.expert(tensordict)


@pytest.mark.timeout(900)
def test_a_worker_killed_mid_evaluation_is_restarted_and_the_records_equal_an_undisturbed_run(tmp_path):
    def run(policy, restarts):
        return run_episodes(TASK, StepPolicy(policy), episodes=6, num_envs=2, obs_mode="state", progress=False,
                            task_kwargs=SHORT, restarts=restarts)[0]
    calm_restarts, restarts, killed = [], [], []
    calm = run(make_expert(TASK), calm_restarts)
    records = run(_KillOnce(make_expert(TASK), at=25, killed=killed), restarts)  # during the first two episodes
    assert calm_restarts == [] and len(killed) == 1
    assert len(restarts) == 1 and restarts[0]["signal"] == 9 and [w["pid"] for w in restarts[0]["workers"]] == killed
    assert [r["episode_index"] for r in records] == list(range(6))
    assert records == calm
