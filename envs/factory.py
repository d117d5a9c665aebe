"""``make_env``: one call for a single env, a CPU ParallelEnv, or a batched GPU env."""

from __future__ import annotations

import functools
import multiprocessing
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


class WorkerEnvs(FiniteActions):
    """``ParallelEnv`` whose lost worker is always a ``RuntimeError`` naming it.

    TorchRL reports a dead worker as "worker N dead" when it notices the exit first, but as a bare
    ``EOFError`` / ``BrokenPipeError`` when the pipe breaks first (a race on the kill's timing).
    The kernel closes a killed worker's pipe a moment before its exit can be reaped, so the dead
    worker is looked for for up to ``_REAP_WAIT_S`` seconds.
    """

    _PIPE_ERRORS = (EOFError, BrokenPipeError, ConnectionResetError)
    _REAP_WAIT_S = 5.0

    def _dead_workers(self) -> list[int]:
        workers = getattr(self, "_workers", [])
        deadline = time.monotonic() + self._REAP_WAIT_S
        while True:
            dead = [i for i, w in enumerate(workers) if not w.is_alive()]
            if dead or time.monotonic() > deadline:
                return dead
            time.sleep(0.05)

    def _lost_worker(self, err: Exception) -> RuntimeError:
        dead = self._dead_workers()
        return RuntimeError(f"Cannot proceed, worker {', '.join(map(str, dead)) or '?'} dead "
                            f"({type(err).__name__} on its pipe)")

    def _step(self, *args, **kwargs):
        try:
            return super()._step(*args, **kwargs)
        except self._PIPE_ERRORS as err:
            raise self._lost_worker(err) from err

    def _reset(self, *args, **kwargs):
        try:
            return super()._reset(*args, **kwargs)
        except self._PIPE_ERRORS as err:
            raise self._lost_worker(err) from err

    def step_and_maybe_reset(self, *args, **kwargs):
        try:
            return super().step_and_maybe_reset(*args, **kwargs)
        except self._PIPE_ERRORS as err:
            raise self._lost_worker(err) from err

    def _shutdown_workers(self, *args, **kwargs):
        try:
            return super()._shutdown_workers(*args, **kwargs)
        except self._PIPE_ERRORS as err:
            raise self._lost_worker(err) from err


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
