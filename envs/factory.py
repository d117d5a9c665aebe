"""``make_env``: one call for a single env, a CPU ParallelEnv, or a batched GPU env."""

from __future__ import annotations

import functools
import multiprocessing
import re
import signal
import time

from torchrl.envs import EnvBase, ParallelEnv

from .checks import nonfinite_action_error
from .maniskill_env import ManiSkillEnv, check_views
from .rendering import resolve_sim_backend


class FiniteActions(ParallelEnv):
    """A non-finite action is handled as in one env: with ``nonfinite_action="raise"`` (the default) a step
    whose action holds NaN or inf raises the single env's ``ValueError`` naming the env index, before any
    worker steps, so every worker lives on (the step may be retried, the env closed). The check is made here,
    in the parent, because a worker whose env raises dies: TorchRL's worker loop hands no error back.
    ``"clamp"`` is left to each worker's env (which replaces the values and flags the step)."""

    def _check_action(self, tensordict) -> None:
        make = self.create_env_fn[0] if self.create_env_fn else None
        if not (isinstance(make, functools.partial) and make.func is _worker):
            return  # not a ManiSkill worker: its env checks its own actions
        task, kwargs = make.args
        if kwargs.get("nonfinite_action", "raise") == "raise" and "action" in tensordict.keys():
            error = nonfinite_action_error(task, tensordict.get("action"))
            if error is not None:
                raise error

    def _step(self, tensordict):
        self._check_action(tensordict)
        return super()._step(tensordict)

    def step_and_maybe_reset(self, tensordict):
        self._check_action(tensordict)
        return super().step_and_maybe_reset(tensordict)


def exit_cause(exitcode: int | None) -> str:
    """A worker's ``multiprocessing`` exit code in words: negative = the signal that ended it."""
    if exitcode is None:
        return "exit not reaped"
    if exitcode < 0:
        try:
            return f"signal {-exitcode} ({signal.Signals(-exitcode).name})"
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit code {exitcode}"


class WorkerLost(RuntimeError):
    """An env worker process died. ``dead``: one dict per dead worker, ``{"worker", "pid", "exitcode",
    "cause"}`` (``exitcode`` as ``multiprocessing`` reports it: negative = the signal that ended it)."""

    def __init__(self, message: str, dead: list[dict]):
        super().__init__(message)
        self.dead = dead


# how TorchRL itself names a dead worker: when it notices the exit, when its start check finds it, when a
# worker's pipe closes before its metadata came
_WORKER_DEAD = (re.compile(r"Cannot proceed, worker (\d+) dead"), re.compile(r"process failed: worker (\d+)"),
                re.compile(r"ParallelEnv worker (\d+) exited"))


def _process_state(process, popen=None) -> tuple[bool, int | None]:
    """(alive, exit code) of a worker process. ``popen``: the process's own handle, kept because TorchRL
    closes the ``Process`` objects of a failed env (whose exit code then reads as unknown)."""
    if popen is not None:
        code = popen.poll()
        return code is None, code
    try:
        alive = bool(process.is_alive())
    except ValueError:  # "process object is closed"
        alive = False
    try:
        code = getattr(process, "exitcode", None)
    except ValueError:
        code = None
    return alive, code


class WorkerEnvs(FiniteActions):
    """``ParallelEnv`` whose lost worker is always a ``WorkerLost`` (a ``RuntimeError``) naming it.

    TorchRL reports a dead worker as "worker N dead" when it notices the exit first, as "At least one
    process failed: worker N" (or a ``ValueError`` closing the others) when its start check does, as
    "worker N exited before sending metadata" while the env starts, and as a bare ``EOFError`` /
    ``BrokenPipeError`` when the pipe breaks first (a race on the kill's timing). The kernel closes a
    killed worker's pipe a moment before its exit can be reaped, so the dead worker is looked for for up
    to ``_REAP_WAIT_S`` seconds.

    The cause is the exit of the worker that died first: the workers' exits are read (and kept) the
    first time a dead one is seen, before TorchRL or this class ends the others (TorchRL closes a
    survivor politely, terminates it, or kills one that does not stop); a worker ended by SIGTERM is
    counted only where no other died. Its exit code (negative: the signal) is in the message and in
    ``WorkerLost.dead``.
    """

    _PIPE_ERRORS = (EOFError, BrokenPipeError, ConnectionResetError)
    _REAP_WAIT_S = 10.0

    def _start_workers(self) -> None:
        self.__dict__.update(_deaths=None, _start_cleaned=False)
        try:
            super()._start_workers()
        except Exception as err:  # noqa: BLE001 - only a dead worker becomes WorkerLost; the rest is re-raised
            if not self.__dict__["_start_cleaned"]:  # (else the clean-up below has read the exits)
                self._keep_processes()
                if isinstance(err, self._PIPE_ERRORS):
                    self._wait_for_dead()
            if not self._first_dead():
                raise
            self._end_processes()
            raise self._lost(f"while the envs started: {type(err).__name__}: {err}") from err
        self._keep_processes()

    def _cleanup_failed_worker_startup(self) -> None:
        # TorchRL's clean-up of a failed start forgets the workers and closes the live ones politely: read the
        # exits first, and where a worker died, end the others at once (TorchRL would wait on each in turn)
        self.__dict__["_start_cleaned"] = True
        self._keep_processes()
        if self._wait_for_dead():
            self._end_processes()
        super()._cleanup_failed_worker_startup()

    def _keep_processes(self) -> None:
        workers = list(self.__dict__.get("_workers") or [])
        if workers:
            self.__dict__["_processes"] = workers
            self.__dict__["_popens"] = [getattr(w, "_popen", None) for w in workers]

    def worker_processes(self) -> list:
        """This env's worker processes (also after a shutdown), in worker order."""
        return self.__dict__.get("_processes") or list(self.__dict__.get("_workers", []))

    def _states(self) -> list[tuple[bool, int | None]]:
        workers = self.worker_processes()
        popens = self.__dict__.get("_popens") or [None] * len(workers)
        return [_process_state(w, p) for w, p in zip(workers, popens)]

    def _first_dead(self) -> dict:
        """{worker: exit code} of the workers found dead the first time any was (empty while none was)."""
        return self.__dict__.get("_deaths") or {}

    def _note_dead(self) -> bool:
        """Read the dead workers' exits the first time one is dead (before anyone ends the others)."""
        if not self._first_dead():
            self.__dict__["_deaths"] = {i: code for i, (alive, code) in enumerate(self._states()) if not alive}
        return bool(self._first_dead())

    def _wait_for_dead(self) -> bool:
        deadline = time.monotonic() + self._REAP_WAIT_S
        while not self._note_dead() and time.monotonic() < deadline:
            time.sleep(0.05)
        return bool(self._first_dead())

    def _dead_workers(self) -> list[int]:
        self._wait_for_dead()
        return self._culprits()

    def _culprits(self) -> list[int]:
        dead = self._first_dead()
        first = [i for i, code in dead.items() if code is not None and code != -signal.SIGTERM]
        return sorted(first or dead)

    def _dead_info(self, dead: list[int]) -> list[dict]:
        workers, codes = self.worker_processes(), self._first_dead()
        info = []
        for i in dead:
            process = workers[i] if i < len(workers) else None
            code = codes.get(i)
            info.append({"worker": i, "pid": getattr(process, "pid", None), "exitcode": code,
                         "cause": exit_cause(code)})
        return info

    def _lost(self, how: str, dead: list[int] | None = None) -> WorkerLost:
        dead = self._culprits() if dead is None else dead
        info = self._dead_info(dead)
        codes = "; ".join(d["cause"] for d in info if d["exitcode"] is not None)
        named = ", ".join(f"{d['worker']} (pid {d['pid']})" if d["pid"] is not None else str(d["worker"])
                          for d in info)
        return WorkerLost(f"Cannot proceed, worker {named or '?'} dead ({f'{codes}; ' if codes else ''}{how})", info)

    def _lost_worker(self, err: Exception) -> WorkerLost:
        return self._lost(f"{type(err).__name__} on its pipe", self._dead_workers())

    def _reported(self, err: Exception) -> WorkerLost | None:
        """TorchRL's own report of a dead worker (or an error a dead worker caused) as a ``WorkerLost``;
        None for an error with every worker alive."""
        for pattern in _WORKER_DEAD:
            match = pattern.search(str(err))
            if match:
                self._wait_for_dead()
                return self._lost("reported by TorchRL", self._culprits() or [int(match.group(1))])
        return self._lost(f"{type(err).__name__}: {err}") if self._note_dead() else None

    def _guarded(self, method, *args, **kwargs):
        try:
            return method(*args, **kwargs)
        except WorkerLost:
            raise
        except self._PIPE_ERRORS as err:
            lost, cause = self._lost_worker(err), err
        except (RuntimeError, ValueError) as err:
            lost, cause = self._reported(err), err
            if lost is None:
                raise
        # the env cannot go on without the dead worker: end the others now, so none is left running or
        # unreaped (TorchRL's own check terminates them, but gives up joining one that takes > 0.1 s)
        self._end_processes()
        raise lost from cause

    def _end_processes(self) -> None:
        live = [w for w, (alive, _) in zip(self.worker_processes(), self._states()) if alive]
        for process in live:
            process.terminate()
        for process in live:
            process.join(timeout=5)
            if process.is_alive():
                process.kill()
                process.join(timeout=2)

    def _step(self, *args, **kwargs):
        return self._guarded(super()._step, *args, **kwargs)

    def _reset(self, *args, **kwargs):
        return self._guarded(super()._reset, *args, **kwargs)

    def step_and_maybe_reset(self, *args, **kwargs):
        return self._guarded(super().step_and_maybe_reset, *args, **kwargs)

    def _shutdown_workers(self, *args, **kwargs):
        self._note_dead()  # TorchRL shuts down on seeing a dead worker: read the exits before it ends the others
        return self._guarded(super()._shutdown_workers, *args, **kwargs)

    def end_workers(self) -> None:
        """After a lost worker: end the others at once and release the env, raising nothing (a polite
        close would first wait on the dead one)."""
        self._end_processes()
        if not self.is_closed:
            try:
                self.close()
            except Exception:  # noqa: BLE001 - the workers are gone; what is left is TorchRL's bookkeeping
                self.is_closed = True


def _worker(task: str, kwargs: dict) -> ManiSkillEnv:
    if multiprocessing.parent_process() is not None:
        # A Ctrl-C reaches the whole process group: the parent alone handles it and closes its workers (a worker
        # interrupted on its own would die mid-step, print its traceback and make the parent wait on it).
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return ManiSkillEnv(task, num_envs=1, unbatched=True, **kwargs)


def make_env(task: str, *, num_envs: int = 1, obs_mode: str = "rgb", image_size: int = 64,
             views=("base", "wrist"), sim_backend: str = "auto", render_backend: str = "auto",
             seed: int | None = None, **task_kwargs) -> EnvBase:
    """A TorchRL env with ``batch_size=[num_envs]`` and the TensorDict keys of the TorchRL VLA schema.

    On ``physx_cpu`` ManiSkill simulates one env per process, so ``num_envs > 1``
    is a ``ParallelEnv`` of single-env workers; on the GPU it is one batched
    ManiSkill env. Extra keyword arguments go to the task (e.g. ``delay_steps``).
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    check_views(views)  # before tuple(): a bare string would become its characters
    kwargs = dict(obs_mode=obs_mode, image_size=image_size, views=tuple(views), sim_backend=sim_backend,
                  render_backend=render_backend, **task_kwargs)
    if num_envs == 1 or resolve_sim_backend(sim_backend) != "physx_cpu":
        env = ManiSkillEnv(task, num_envs=num_envs, **kwargs)
    else:
        ManiSkillEnv.validate_args(task, **kwargs)
        env = WorkerEnvs(num_envs, functools.partial(_worker, task, kwargs), mp_start_method="spawn")
    if seed is not None:
        env.set_seed(seed)
    return env


def make_scheduled_env(task: str, schedules: list[list[int]], *, seed: int = 0, **kwargs) -> EnvBase:
    """One single-env worker per schedule; worker w plays the episode indices ``schedules[w]``.

    Episode ``i`` is reset with ``episode_seed(i, seed)`` whichever worker plays it.
    """
    ManiSkillEnv.validate_args(task, **kwargs)
    if len(schedules) == 1:
        return ManiSkillEnv(task, num_envs=1, seed=seed, episode_schedule=schedules[0], **kwargs)
    worker_kwargs = [dict(kwargs, seed=seed, episode_schedule=list(s)) for s in schedules]
    return WorkerEnvs(len(schedules), [functools.partial(_worker, task, kw) for kw in worker_kwargs],
                       mp_start_method="spawn")
