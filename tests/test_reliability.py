"""Hostile input and faults (docs/RELIABILITY.md): configs, non-finite actions, simulation blow-ups,
a ParallelEnv worker killed mid-rollout, kill -9 during training, crafted trainer state."""

from __future__ import annotations

import contextlib
import csv
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nativemem_rl.collectors.folder_lock import LOCK_FILE  # a writer's lock: stays, by design
from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import build_cache
from nativemem_rl.collectors.mcap_episodes import EpisodeFileError, read_episode, write_episode
from nativemem_rl.collectors.policies import make_policy
from nativemem_rl.envs import make_env, make_expert
from nativemem_rl.envs.factory import WorkerEnvs
from nativemem_rl.envs.maniskill_env import ManiSkillEnv
from nativemem_rl.eval.episodes import StepPolicy, num_stages, run_episodes
from nativemem_rl.eval.report import markdown, summarize
from nativemem_rl.model.config import NativeMemConfig, from_dict
from nativemem_rl.train.checkpointing import latest_checkpoint
from nativemem_rl.train.config import load_train_config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs" / "train"
TASK = "PutBackBlock-v1"
CONFIG_ERRORS = (KeyError, TypeError, ValueError)


@contextlib.contextmanager
def closing(env):
    """Close the env even when an assertion fails: a ParallelEnv left open hangs pytest at exit."""
    try:
        yield env
    finally:
        try:
            if not env.is_closed:
                env.close()
        except RuntimeError:
            pass  # a dead worker is reported again on close


def message(err: BaseException) -> str:
    return err.args[0] if isinstance(err, KeyError) and err.args else str(err)


# -- configs: random keys and values ------------------------------------------------------------------
VALUES = st.one_of(st.integers(-3, 200), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                   st.text(max_size=6), st.none(), st.lists(st.integers(0, 3), max_size=3),
                   st.sampled_from([["image"], ["wrist_image", "image"], ["image", "image"], "flow", "l1"]))
MODEL_KEYS = st.one_of(st.sampled_from(sorted(NativeMemConfig.__dataclass_fields__)),
                       st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12))


@settings(max_examples=400, derandomize=True, database=None, deadline=None)
@given(values=st.dictionaries(MODEL_KEYS, VALUES, min_size=1, max_size=3))
def test_model_config_accepts_or_names_the_key(values):
    """Any mapping builds a NativeMemConfig or raises KeyError/TypeError/ValueError naming one of its keys
    (an unknown key also lists the known ones); no ZeroDivisionError or other surprise."""
    try:
        config = from_dict(NativeMemConfig, values)
    except CONFIG_ERRORS as err:
        text = message(err)
        assert any(key in text for key in values), text
        if isinstance(err, KeyError):
            assert "known keys are" in text and "patch_size" in text
        return
    assert config.image_size % config.patch_size == 0 and config.width % config.heads == 0


TRAIN_KEYS = st.sampled_from(["optim.lr", "optim.steps", "optim.weight_decay", "optim.min_lr_ratio",
                              "optim.warmup_steps", "optim.clip_norm", "data.batch_size", "data.window",
                              "memory.capacity", "data.capacity", "data.exclude_tasks", "stage.stage", "run.threads", "run.seed",
                              "run.resume", "model.patch_size", "model.heads", "model.mlp_ratio", "model.views",
                              "optim.momentum", "trainer.steps", "optim", "a.b.c"])
RAW = st.one_of(st.integers(-2, 70).map(str), st.sampled_from([".nan", ".inf", "-.inf", "1e-4", "0.0", "-1.5",
                                                              "true", "fast", "[1, 2]", "[image]", "{a: 1}", ""]))


@settings(max_examples=300, derandomize=True, database=None, deadline=None)
@given(overrides=st.lists(st.tuples(TRAIN_KEYS, RAW), min_size=1, max_size=3))
def test_train_overrides_accept_or_name_the_key(overrides):
    """``key=value`` overrides of the stage-0 YAML: a config, or an error naming the key (dotted, or the
    field) — never an unexplained exception."""
    texts = [f"{key}={raw}" for key, raw in overrides]
    try:
        cfg, _ = load_train_config(CONFIGS / "stage0.yaml", texts)
    except CONFIG_ERRORS as err:
        text = message(err)
        assert text.startswith(str(CONFIGS / "stage0.yaml")) or "override" in text, text
        assert any(part in text for key, _ in overrides for part in key.split(".")), text
        return
    assert cfg.optim.lr > 0 and cfg.data.batch_size >= 1 and 0 <= cfg.optim.min_lr_ratio <= 1


COLLECT_BASE = {"task": TASK, "episodes": 2, "out": "unused"}
COLLECT_KEYS = st.sampled_from(["task", "episodes", "workers", "seed", "image_size", "jpeg_quality", "obs_mode",
                                "image_format", "policy", "memory_every", "resume", "task_kwargs", "epsiodes"])
COLLECT_VALUES = st.one_of(VALUES, st.sampled_from(["PutBackBlok-v1", "ClickButtons-v1", "rgb", "state", "png",
                                                    "jpeg", "expert", "random", "ppo", {}]))


@settings(max_examples=200, derandomize=True, database=None, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(key=COLLECT_KEYS, value=COLLECT_VALUES)
def test_collect_config_accepts_or_names_the_key_and_allowed_values(key, value):
    try:
        cfg = from_dict(CollectConfig, {**COLLECT_BASE, key: value})
    except CONFIG_ERRORS as err:
        text = message(err)
        assert key in text, text
        if key == "task" and isinstance(value, str):
            assert f"unknown task id {value!r}" in text and "PutBackBlock-v1" in text and "PickCube-v1" in text
        if key == "epsiodes":
            assert "'episodes'" in text
        return
    assert cfg.episodes >= 1 and cfg.seed >= 0 and cfg.obs_mode in ("rgb", "state") and isinstance(cfg.task_kwargs,
                                                                                                      dict)


def test_unknown_task_id_lists_the_task_ids():
    with pytest.raises(ValueError, match=r"collect config: task: unknown task id 'PutBackBlok-v1'.*PutBackBlock-v1"):
        CollectConfig(task="PutBackBlok-v1", episodes=1, out="unused")
    with pytest.raises(TypeError, match=r"episodes='3' \(must be an integer\)"):
        CollectConfig(task=TASK, episodes="3", out="unused")
    with pytest.raises(ValueError, match=r"unknown nonfinite_action 'zero'.*\('raise', 'clamp'\)"):
        make_env(TASK, nonfinite_action="zero")


# -- checkpoints: crafted trainer state ---------------------------------------------------------------
class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_trainer_state_pickle_is_refused_and_never_run(tmp_path):
    """trainer_state.pt is the one torch.load of a checkpoint: weights_only=True refuses code.
    (model.safetensors: tests/test_model.py::test_a_crafted_pickle_is_refused_and_never_run.)"""
    from nativemem_rl.train.checkpointing import STATE_FILE, load_trainer_state

    marker = tmp_path / "pwned"
    torch.save({"version": 1, "step": 3, "optimizer": _Exploit(str(marker))}, tmp_path / STATE_FILE)
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        load_trainer_state(tmp_path)
    assert not marker.exists()
    torch.save({"version": 99, "step": 3}, tmp_path / STATE_FILE)
    with pytest.raises(ValueError, match="trainer state version 99"):
        load_trainer_state(tmp_path)


# -- non-finite actions -------------------------------------------------------------------------------
def test_nonfinite_action_raises_naming_the_env_or_is_clamped_and_flagged_under_the_flag():
    env = make_env(TASK, obs_mode="state", seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[0.0, float("nan"), 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"action of env\(s\) \[0\] holds NaN or inf.*nonfinite_action='clamp'"):
        env.step(td)
    env.close()
    env = make_env(TASK, obs_mode="state", seed=0, nonfinite_action="clamp")
    td = env.reset()
    assert not td["nonfinite_action"].any()
    td["action"] = torch.tensor([[float("nan"), float("inf"), -float("inf"), 0.5]])
    out = env.step(td)["next"]
    assert out["nonfinite_action"].tolist() == [[True]] and not out["privileged", "invalid"].any()
    assert not out["done"].any()
    # the same step as the action with NaN -> 0, +inf -> +1 and -inf -> -1 (the action bounds)
    env.set_seed(0)
    td = env.reset()
    td["action"] = torch.tensor([[0.0, 1.0, -1.0, 0.5]])
    same = env.step(td)["next"]
    assert not same["nonfinite_action"].any()
    assert torch.allclose(out["observation", "state"], same["observation", "state"], atol=1e-5)
    assert not torch.allclose(out["observation", "state"], td["observation", "state"], atol=1e-3)  # it moved
    env.close()


@pytest.mark.timeout(300)
def test_nonfinite_action_in_a_parallel_env_is_handled_as_in_one_env():
    """clamp: each worker's env replaces the values and flags only its own step. raise (the default): the
    single env's ValueError naming the env index, before any worker steps; both workers live on, the other
    env goes on stepping (as if the refused step had never been asked for) and the env closes cleanly."""
    with closing(make_env(TASK, num_envs=2, obs_mode="state", seed=0, nonfinite_action="clamp")) as env:
        td = env.reset()
        td["action"] = torch.zeros(2, 4)
        td["action"][1, 0] = float("nan")
        td = env.step_and_maybe_reset(td)[0]  # the collectors' path
        out = td["next"]
        assert out["nonfinite_action"].reshape(-1).tolist() == [False, True]
        assert not out["privileged", "invalid"].any() and (out["privileged", "object_speed"] < 1).all()
    single = make_env(TASK, obs_mode="state", seed=0)
    td = single.reset()
    td["action"] = torch.tensor([[float("nan"), 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError) as one:
        single.step(td)
    single.close()
    nan = torch.zeros(2, 4)
    nan[1, 0] = float("nan")
    env = make_env(TASK, num_envs=2, obs_mode="state", seed=0)
    with closing(env):
        td = env.reset()
        for step in (env.step, lambda t: env.step_and_maybe_reset(t)[0]):  # the rollouts' and the collectors' path
            with pytest.raises(ValueError) as batched:
                step(td.clone().set("action", nan))
            assert str(batched.value) == str(one.value).replace("env(s) [0]", "env(s) [1]")
        assert all(w.is_alive() for w in env._workers)
        moved = env.step(td.clone().set("action", torch.full((2, 4), 0.5)))["next", "observation", "state"]
        env.set_seed(0)  # the same episodes again, without the refused steps
        again = env.step(env.reset().set("action", torch.full((2, 4), 0.5)))["next", "observation", "state"]
        assert torch.equal(moved, again) and not torch.allclose(moved, td["observation", "state"], atol=1e-3)
        workers = list(env._workers)
        env.close()  # raises nothing: no worker died
    assert [w.exitcode for w in workers] == [0, 0]


@pytest.mark.timeout(400)
def test_evaluation_counts_a_nan_env_as_failed_and_the_other_env_continues():
    from nativemem_rl.eval import episodes as evaluation
    expert = make_expert(TASK)

    class NanForEnv1(torch.nn.Module):
        in_keys, out_keys = [], ["action"]

        def forward(self, td):
            td = expert(td)
            action = td["action"].clone()
            action[1] = float("nan")  # env index 1 only
            return td.set("action", action)

    records, _, _ = evaluation.run_episodes(TASK, evaluation.StepPolicy(NanForEnv1()), episodes=2, num_envs=2,
                                            seed=0, obs_mode="state", progress=False)
    by_index = {r["episode_index"]: r for r in records}
    assert by_index[0]["success"] and by_index[0]["failure"] is None  # the other env went on to succeed
    assert not by_index[1]["success"] and by_index[1]["failure"] == "non-finite action"


# -- simulation blow-up -------------------------------------------------------------------------------
def test_blow_up_is_detected_marked_invalid_and_never_stored(tmp_path, monkeypatch):
    """A test-only hook throws the task's object at 100 m/s in episode 1 (real physics does the rest)."""
    original = ManiSkillEnv._step
    hits = []

    def step(self, tensordict):
        if self._episode_index == 1 and int(self.base.elapsed_steps.max()) == 5:
            actor = next(a for a in self.base.scene.actors.values() if a.px_body_type == "dynamic")
            actor.set_linear_velocity(torch.tensor([[0.0, 0.0, 100.0]]))
            hits.append(actor.name)
        return original(self, tensordict)

    monkeypatch.setattr(ManiSkillEnv, "_step", step)
    out = tmp_path / "demos"
    result = collect(CollectConfig(task=TASK, episodes=3, out=str(out), obs_mode="state", workers=1,
                                   progress=False))
    assert hits == ["block"]
    assert sorted(result.written) == [0, 2] and list(result.invalid) == [1]
    print(result.invalid[1])
    assert result.invalid[1].startswith("simulation blow-up: object 'block' 4.9") and "moving at 99." in result.invalid[1]
    assert sorted(p.name for p in out.iterdir() if p.name != LOCK_FILE) == ["episode_000000.mcap", "episode_000001.invalid.json",
                                                     "episode_000002.mcap"]
    for i in (0, 2):
        td, _ = read_episode(out / f"episode_{i:06d}.mcap")
        assert bool(td["next", "success"][-1])
    # resume: the set is complete (index 1 accounted for by its marker), nothing replayed
    monkeypatch.setattr(ManiSkillEnv, "_step", original)
    again = collect(CollectConfig(task=TASK, episodes=3, out=str(out), obs_mode="state", resume=True,
                                  progress=False))
    assert again.written == [] and again.skipped_existing == 2 and again.env_steps == 0
    assert build_cache(out, tmp_path / "cache").episodes == 2
    # the marker counts as done only for the behaviour that made it, as an episode file does
    alone = tmp_path / "marker_only"
    alone.mkdir()
    shutil.copy(out / "episode_000001.invalid.json", alone)
    with pytest.raises(EpisodeFileError, match=r"episode_000001\.invalid\.json.*noise_std=0\.0 \(this run: 0\.1\)"):
        collect(CollectConfig(task=TASK, episodes=3, out=str(alone), obs_mode="state", resume=True,
                              noise_std=0.1, expert_labels=True, progress=False))
    assert sorted(p.name for p in alone.iterdir() if p.name != LOCK_FILE) == ["episode_000001.invalid.json"]


def test_blow_ups_at_different_speeds_count_as_one_failure_reason_in_an_evaluation(monkeypatch):
    """The same test-only hook, in episodes 0 and 1 at two speeds: the measured numbers go in the detail."""
    original = ManiSkillEnv._step
    speeds = {0: 100.0, 1: 60.0}

    def step(self, tensordict):
        if self._episode_index in speeds and int(self.base.elapsed_steps.max()) == 5:
            actor = next(a for a in self.base.scene.actors.values() if a.px_body_type == "dynamic")
            actor.set_linear_velocity(torch.tensor([[0.0, 0.0, speeds[self._episode_index]]]))
        return original(self, tensordict)

    monkeypatch.setattr(ManiSkillEnv, "_step", step)
    policy = StepPolicy(make_policy("expert", TASK, None, seed=0))
    records, _, _ = run_episodes(TASK, policy, episodes=3, num_envs=1, obs_mode="state", progress=False)
    report = summarize(records, num_stages(TASK), [])
    assert report["failures"] == {"simulation blow-up at S0": 2}
    details = [r["failure_detail"] for r in records[:2]]
    assert details[0] != details[1] and all(d.startswith("simulation blow-up: object 'block'") for d in details)
    assert records[2]["success"] and records[2]["failure_detail"] is None
    table = markdown({**report, "task": TASK, "policy": "expert", "seed": 0, "num_envs": 1, "query_every": 1,
                      "env_steps_per_s": 0, "heldout": {"checked": False}, "episode_records": records})
    assert details[0] in table and details[1] in table


# -- a ParallelEnv worker dies ------------------------------------------------------------------------
@pytest.mark.timeout(300)
def test_a_worker_killed_mid_rollout_is_a_clear_error_not_a_hang():
    with closing(make_env(TASK, num_envs=2, obs_mode="state", seed=0)) as env:
        _kill_a_worker_mid_rollout(env)


def test_a_pipe_that_breaks_before_the_exit_is_reaped_still_names_the_worker():
    """The kernel closes a killed worker's pipe a moment before its exit can be reaped; on a busy
    machine TorchRL's EOFError can come inside that window. The workers are stand-ins here, because a
    real kill cannot be timed into that window on purpose: worker 1 reads as alive for 0.3 s more."""
    reaped_at = time.monotonic() + 0.3

    class Worker:
        def __init__(self, dies: bool):
            self.dies = dies

        def is_alive(self):
            return not (self.dies and time.monotonic() >= reaped_at)

    envs = WorkerEnvs.__new__(WorkerEnvs)
    envs.__dict__["_workers"] = [Worker(False), Worker(True)]
    err = envs._lost_worker(EOFError())
    assert str(err) == "Cannot proceed, worker 1 dead (EOFError on its pipe)"
    assert time.monotonic() >= reaped_at


def _kill_a_worker_mid_rollout(env):
    expert = make_expert(TASK)
    td = env.reset()
    victim_pid, survivor_pid = env._workers[1].pid, env._workers[0].pid
    for _ in range(5):  # the rollout is under way
        td = env.step_and_maybe_reset(expert(td))[1]
    killer = threading.Timer(0.5, os.kill, (victim_pid, signal.SIGKILL))
    killer.start()
    began, steps = time.monotonic(), 0
    with pytest.raises(RuntimeError, match=r"worker 1") as err:
        while time.monotonic() - began < 120:
            td = env.step_and_maybe_reset(expert(td))[1]
            steps += 1
    killer.join()
    assert time.monotonic() - began < 60, (steps, err.value)
    print(f"worker killed after {steps} steps: {type(err.value).__name__}: {err.value} "
          f"({time.monotonic() - began:.1f} s after the rollout began)")
    try:
        env.close()
    except RuntimeError:
        pass  # "At least one process failed: worker 1 (exit code -9)"
    # no orphan: the surviving worker is shut down too (TorchRL joins and closes both processes)
    gone = time.monotonic() + 30
    while Path(f"/proc/{survivor_pid}").exists() and time.monotonic() < gone:
        time.sleep(0.1)
    assert not Path(f"/proc/{survivor_pid}").exists() and not Path(f"/proc/{victim_pid}").exists()


# -- kill -9 during training --------------------------------------------------------------------------
def synthetic_cache(root: Path) -> Path:
    """Three episodes in the shape of real 32x32 ones (written by write_episode, built by build_cache)."""
    from tiny_models import synthetic_steps

    gen = torch.Generator().manual_seed(0)
    for i in range(3):
        td = synthetic_steps(30, gen)
        write_episode(root / "demos" / f"episode_{i:06d}.mcap", td,
                      {"task": TASK, "instruction": "put the block back", "control_freq": 20, "episode_index": i})
    build_cache(root / "demos", root / "cache")
    return root / "cache"


def losses(out: Path) -> list[tuple[int, str]]:
    with open(out / "logs" / "stage0" / "scalars" / "loss_action.csv") as f:
        return [(int(float(row[0])), row[1]) for row in csv.reader(f) if row]


@pytest.mark.timeout(600)
def test_kill_minus_9_during_training_then_resume_reproduces_the_losses(tmp_path):
    (tmp_path / "demos").mkdir()
    cache = synthetic_cache(tmp_path)
    from tiny_models import TINY_MODEL

    def command(out):
        return [sys.executable, "-m", "nativemem_rl.cli", "train", "--config", str(CONFIGS / "stage0.yaml"),
                *TINY_MODEL, f"data.cache={cache}", "data.batch_size=8", "optim.steps=120", "optim.warmup_steps=10",
                "run.checkpoint_every=40", "run.log_every=1", "run.threads=1", "run.progress=false",
                "run.tensorboard=false", f"run.out={out}"]

    whole = subprocess.run(command(tmp_path / "whole"), capture_output=True, text=True, timeout=300)
    assert whole.returncode == 0, whole.stderr[-2000:]
    reference = losses(tmp_path / "whole")
    assert [s for s, _ in reference] == list(range(1, 121))

    killed = tmp_path / "killed"
    proc = subprocess.Popen(command(killed), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 240
    # killed after the first checkpoint (step 40), 80 steps before the end (a tiny step takes ~15 ms of CPU here)
    while time.time() < deadline and not (killed / "checkpoints" / "step_0000040" / "trainer_state.pt").is_file():
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)  # only the group this test started
    proc.wait()
    last = latest_checkpoint(killed)
    assert last is not None and last.name != "step_0000120" and not (killed / "model").exists(), last
    logged_before = len(losses(killed))
    resumed = subprocess.run(command(killed), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f'"resumed_from": "{last}"' in resumed.stdout
    assert losses(killed) == reference, (logged_before, last)  # every step, bit-identical to 6 digits
