"""Supervised runs: an env worker that dies mid-run costs a restart, not the collection or the evaluation.

The cause of a restart is the exit of the worker that died first (stand-in processes below, since the
order in which TorchRL ends the survivors cannot be timed on purpose); the real runs SIGKILL one worker
of a 2-worker ``ParallelEnv`` once: the run finishes, every episode is there exactly once and equals an
undisturbed run's, and the restart is reported with signal 9 and the dead worker's pid. Past the budget
the CLI stops with one line and the folder resumes. Collection with worker and parent kills and a full
disk together: ``tests/test_soak.py``.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import signal

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from nativemem_rl.cli import main
from nativemem_rl.collectors.folder_lock import LOCK_FILE
from nativemem_rl.collectors.mcap_episodes import read_metadata
from nativemem_rl.collectors.supervise import Restarts, RestartsExhausted
from nativemem_rl.envs import make_expert
from nativemem_rl.envs.factory import WorkerEnvs, WorkerLost, _worker, exit_cause
from nativemem_rl.envs.maniskill_env import ManiSkillEnv, episode_seed
from nativemem_rl.eval.episodes import StepPolicy, run_episodes
from nativemem_rl.eval.evaluation import EvalConfig, evaluate

TASK = "PutBackBlock-v1"
# fresh_scene: each episode in a new scene, so that it is bit-for-bit a function of its index alone (PhysX
# otherwise carries solver state from episode to episode within a process, and a restart changes what a
# process played before); short episodes
SHORT = {"max_episode_steps": 20, "fresh_scene": True}


def _kill_one_worker() -> int:
    """SIGKILL the env worker (a ``multiprocessing`` child of this process) with the highest pid; -> its pid."""
    workers = sorted((w for w in multiprocessing.active_children() if w.is_alive()), key=lambda w: w.pid)
    assert len(workers) >= 2, f"expected two live env workers, found {workers}"
    os.kill(workers[-1].pid, signal.SIGKILL)
    return workers[-1].pid


def test_exit_causes_in_words_and_the_restart_budget():
    assert exit_cause(-9) == "signal 9 (SIGKILL)" and exit_cause(1) == "exit code 1"
    assert exit_cause(None) == "exit not reaped"
    restarts = Restarts(1, "collect T into X", resume_hint="; rerun with --resume")
    lost = WorkerLost("Cannot proceed, worker 1 (pid 42) dead (signal 9 (SIGKILL))",
                      [{"worker": 1, "pid": 42, "exitcode": -9, "cause": "signal 9 (SIGKILL)"}])
    restarts.record(lost, left=3)
    assert restarts.summary()["restarts"] == 1
    assert {k: restarts.events[0][k] for k in ("signal", "exitcode", "episodes_left")} == \
        {"signal": 9, "exitcode": -9, "episodes_left": 3}
    with pytest.raises(RestartsExhausted, match=r"died 2 times, more than max_restarts=1 .*rerun with --resume"):
        restarts.record(lost, left=2)


class _Popen:
    """A worker's process handle as ``multiprocessing`` keeps it: ``poll()`` -> exit code or None."""

    def __init__(self, code):
        self.code = code

    def poll(self):
        return self.code


class _Closed:
    """A worker ``Process`` that TorchRL has closed: its exit code can no longer be read from it."""

    def __init__(self, pid, popen):
        self.pid, self._popen = pid, popen

    def is_alive(self):
        raise ValueError("process object is closed")

    @property
    def exitcode(self):
        raise ValueError("process object is closed")


def test_the_cause_is_the_first_dead_worker_not_the_survivor_torchrl_ended():
    """Worker 1 is SIGKILLed; TorchRL then closes worker 0 (which exits 0) and both Process objects."""
    popens = [_Popen(None), _Popen(None)]
    envs = WorkerEnvs.__new__(WorkerEnvs)
    envs.__dict__["_workers"] = [_Closed(100, popens[0]), _Closed(101, popens[1])]
    envs._keep_processes()  # what _start_workers keeps of a started env
    popens[1].code = -9  # the kill, seen while worker 0 still runs: TorchRL shuts the env down, whose first
    assert envs._note_dead()  # act (WorkerEnvs._shutdown_workers) reads the exits
    popens[0].code = 0  # TorchRL's shutdown ends the survivor politely
    lost = envs._reported(RuntimeError("Cannot proceed, worker 0 dead."))  # TorchRL may name either
    assert lost.dead == [{"worker": 1, "pid": 101, "exitcode": -9, "cause": "signal 9 (SIGKILL)"}]
    assert str(lost) == "Cannot proceed, worker 1 (pid 101) dead (signal 9 (SIGKILL); reported by TorchRL)"
    # seen only once both are gone: the SIGTERM one is TorchRL's, the other is the cause
    late = WorkerEnvs.__new__(WorkerEnvs)
    late.__dict__["_workers"] = [_Closed(100, _Popen(-signal.SIGTERM)), _Closed(101, _Popen(-9))]
    late._keep_processes()
    assert [d["worker"] for d in late._lost_worker(EOFError()).dead] == [1]


def _env_or_exit_in_worker(code: int):
    """An env in this process (TorchRL builds one per worker in the parent to read its specs); in a worker,
    an exit with ``code`` before any env exists."""
    if multiprocessing.parent_process() is not None:
        os._exit(code)
    return ManiSkillEnv(TASK, obs_mode="state", unbatched=True)


@pytest.mark.timeout(300)
def test_a_worker_that_dies_while_the_envs_start_is_a_worker_lost_naming_it():
    """Worker 1 exits (code 3) before its env exists, while worker 0 is still starting."""
    env = WorkerEnvs(2, [functools.partial(_worker, TASK, {"obs_mode": "state"}),
                         functools.partial(_env_or_exit_in_worker, 3)], mp_start_method="spawn")
    with pytest.raises(WorkerLost, match=r"^Cannot proceed, worker 1 \(pid \d+\) dead \(exit code 3; while the envs "
                                         r"started: ") as lost:
        env.reset()
    assert [(d["worker"], d["exitcode"]) for d in lost.value.dead] == [(1, 3)]
    survivor = env.worker_processes()[0]
    survivor.join(timeout=30)  # ended at once (ParallelEnv's own clean-up would first wait on it)
    assert survivor.exitcode is not None


def test_fresh_scene_makes_an_episode_a_function_of_its_index_alone():
    def play(schedule):
        env = ManiSkillEnv(TASK, obs_mode="state", seed=0, episode_schedule=schedule, **SHORT)
        try:
            episodes = {i: env.rollout(20, policy=make_expert(TASK), break_when_any_done=True) for i in schedule}
            # the blow-up check watches the rebuilt scene's actors, not the first scene's
            current = {id(a) for a in env.base.scene.actors.values()}
            assert env._blow_up.actors() and all(id(a) in current for a in env._blow_up.actors())
            return episodes
        finally:
            env.close()

    first, later = play([0])[0], play([1, 0])[0]  # episode 0 first in its process, and after another
    assert torch.equal(first["action"], later["action"])
    assert torch.equal(first["next", "observation", "state"], later["next", "observation", "state"])
    with pytest.raises(ValueError, match="fresh_scene=True needs num_envs=1, got num_envs=2"):
        ManiSkillEnv(TASK, num_envs=2, obs_mode="state", fresh_scene=True)


class _KillAt(TensorDictModuleBase):
    """A policy that, on its ``at``-th query (one query per control step of every env), SIGKILLs one env worker."""

    def __init__(self, policy, at: int, killed: list):
        super().__init__()
        self.policy, self.at, self.killed, self.calls = policy, at, killed, 0
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict):
        self.calls += 1
        if self.calls == self.at and not self.killed:
            self.killed.append(_kill_one_worker())
        return self.policy(tensordict)


@pytest.mark.timeout(900)
def test_past_the_budget_collect_stops_with_one_line_and_the_folder_resumes(tmp_path, capfd, monkeypatch):
    from nativemem_rl.collectors import collect as collect_module

    out, killed, make_policy = tmp_path / "demos", [], collect_module.make_policy
    # 4 episodes of 40 steps on 2 workers: the collector's first batch (64 steps per worker) stores episodes
    # 0 and 1; the kill comes 6 steps into the second, with episodes 2 and 3 under way
    monkeypatch.setattr(collect_module, "make_policy", lambda *a, **k: _KillAt(make_policy(*a, **k), 70, killed))
    (tmp_path / "c.yaml").write_text(json.dumps({"task_kwargs": {**SHORT, "max_episode_steps": 40},
                                                 "progress": False}))
    args = ["collect", "--task", TASK, "--episodes", "4", "--out", str(out), "--obs-mode", "state", "--workers", "2",
            "--config", str(tmp_path / "c.yaml")]
    assert main(args + ["--max-restarts", "0"]) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"nativemem collect: error: collect {TASK} into {out}: an env worker died 1 times, "
                              "more than max_restarts=0"), err[-3:]
    assert f"(pid {killed[0]}) dead (signal 9 (SIGKILL)" in err[-1] and "with --resume" in err[-1], err[-1]
    kept = sorted(p.name for p in out.iterdir() if p.name != LOCK_FILE)
    assert kept == ["episode_000000.mcap", "episode_000001.mcap"]  # complete files only, no temp file
    assert main(args + ["--resume"]) == 0
    report = json.loads(capfd.readouterr().out.strip().splitlines()[-1])
    assert report["restarts"] == 0 and report["restart_events"] == []
    assert report["written"] == 2 and report["already_there"] == 2
    seeds = [read_metadata(p)["seed"] for p in sorted(out.glob("episode_*.mcap"))]
    assert seeds == [episode_seed(i, 0) for i in range(4)]


@pytest.mark.timeout(900)
def test_a_worker_killed_mid_evaluation_is_restarted_and_eval_json_counts_it(tmp_path, monkeypatch):
    from nativemem_rl.eval import evaluation

    calm = run_episodes(TASK, StepPolicy(make_expert(TASK)), episodes=4, num_envs=1, obs_mode="state",
                        progress=False, task_kwargs=SHORT)[0]  # one in-process env: no worker to lose
    killed, make_policy = [], evaluation.make_policy
    # 4 episodes of 20 steps on 2 workers: the kill comes 5 steps into episodes 2 and 3 (the collector's
    # batches are 16 steps per worker: episodes 0 and 1 are recorded by then)
    monkeypatch.setattr(evaluation, "make_policy", lambda *a, **k: _KillAt(make_policy(*a, **k), 37, killed))
    out = tmp_path / "eval"
    report = evaluate(EvalConfig(task=TASK, policy="expert", episodes=4, num_envs=2, task_kwargs=SHORT,
                                 out=str(out), progress=False, sheet_episodes=0))
    saved = json.loads((out / "eval.json").read_text())
    assert saved["restarts"] == report["restarts"] == 1 and len(killed) == 1
    event = saved["restart_events"][0]
    assert (event["signal"], event["exitcode"]) == (9, -9) and [w["pid"] for w in event["workers"]] == killed
    assert event["episodes_left"] == 2
    assert [r["episode_index"] for r in saved["episode_records"]] == [0, 1, 2, 3]
    assert saved["episode_records"] == calm  # the replayed episodes are the undisturbed ones
    assert "- env worker restarts: 1 " in (out / "eval.md").read_text()
