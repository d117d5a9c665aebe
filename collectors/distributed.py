"""Collection and evaluation across processes or machines with TorchRL's distributed collectors.

No networking of our own: ``torchrl.collectors.distributed.DistributedCollector`` (a
``torch.distributed`` process group, gloo on CPU, plus a TCPStore for instructions) starts one
collector per worker node, each over our env factory and a policy built on that node, and
gathers their batches on rank 0. ``DistributedSyncCollector`` is the variant whose workers
collect without waiting for instructions; ``RPCCollector`` drives the workers by
``torch.distributed.rpc`` instead. Workers are started by TorchRL's launcher:
``"mp"`` (processes on this machine, rank 0 at ``localhost``), ``"submitit"`` (SLURM jobs on
other machines) or ``"submitit_delayed"``. docs/SCALING.md has the commands.
``kind="ray"`` is TorchRL's ``RayCollector`` instead: one Ray actor per worker, on the Ray cluster
at ``ray_address`` or, by default, a new local one on loopback (``RAY_LOCAL_INIT``, see
``_ray_on_loopback``), shut down with the collector.

Worker ``w`` either plays free episodes (``seeds[w]``) or the episode indices ``schedules[w]``
(each reset with ``episode_seed(index, seed)``, as collection and the evaluator do, so a
distributed evaluation meets the same held-out episodes as a local one). ``env_transform`` wraps each
worker's env there (the evaluator's memory queue, step counter and chunk execution: ``nativemem eval --ray``).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import warnings

import torch

from nativemem_rl.envs.factory import make_env, make_scheduled_env
from nativemem_rl.envs.maniskill_env import ManiSkillEnv

from .policies import make_policy

KINDS = ("distributed", "distributed-sync", "rpc", "ray")
# The local Ray cluster of kind="ray" when no ray_address is given (ray.init kwargs, num_cpus=workers added):
# - address "local": always a new cluster of this process. With None, ray.init joins whatever cluster RAY_ADDRESS
#   or /tmp/ray/ray_current_cluster names, or any running gcs_server: on a shared machine, someone else's.
# - worker_niceness 0: Ray starts its workers at nice 15, which on a busy machine starves the actors (first
#   batch 184 s instead of 38 s, docs/SCALING.md). The actors do all the collecting, as the mp-launched
#   workers of the other kinds do, so they run at the driver's priority.
# - no dashboard, a 128 MiB object store (batches are small), worker logs kept in Ray's session folder rather
#   than echoed with each actor's repr; errors in an actor still reach the driver as exceptions.
# Binding to loopback is _ray_on_loopback's part.
RAY_LOCAL_INIT = {"address": "local", "include_dashboard": False, "object_store_memory": 128 * 1024**2,
                  "log_to_driver": False, "configure_logging": False, "_system_config": {"worker_niceness": 0}}
# Ray's single-machine switch: with it off, 127.0.0.1 stays 127.0.0.1 (see _ray_on_loopback)
RAY_SINGLE_MACHINE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LAUNCHERS = ("mp", "submitit", "submitit_delayed")


def _sync_collector_class():
    from torchrl.collectors.distributed import DistributedSyncCollector

    class SyncCollector(DistributedSyncCollector):
        """``DistributedSyncCollector`` with one receive buffer per worker.

        In TorchRL 0.15.0 its ``_make_container`` builds the per-worker buffers as
        ``_data.expand(num_workers, ...).unbind(0)``: views of one storage, so every row of a
        yielded batch holds whichever worker's data arrived last (tests/test_distributed.py
        caught it). A clone gives each worker its own row; nothing else changes.
        """

        def _make_container(self):
            super()._make_container()
            self._tensordict_out = self._tensordict_out.clone()
            self._single_tds = self._tensordict_out.unbind(0)
            self._tensordict_out.lock_()

    return SyncCollector


def _worker_env(task: str, seed: int, schedule, kwargs: dict, transform=None):
    """Built on the worker node: one torch thread per env process, as everywhere on CPU here; ``transform``
    (a picklable ``env -> env``) wraps it there."""
    torch.set_num_threads(1)
    if schedule is not None:
        env = make_scheduled_env(task, [list(schedule)], seed=seed, **kwargs)
    else:
        env = make_env(task, seed=seed, **kwargs)
    return transform(env) if transform is not None else env


def _worker_policy(policy, task: str, seed: int):
    return policy() if callable(policy) else make_policy(policy, task, None, seed=seed)


def make_distributed_collector(task: str, *, workers: int = 2, policy="expert", frames_per_batch: int = 64,
                               total_frames: int = -1, kind: str = "distributed", sync: bool = True,
                               launcher: str = "mp", backend: str = "gloo", tcp_port: int | None = None,
                               seed: int = 0, schedules: list[list[int]] | None = None, obs_mode: str = "rgb",
                               image_size: int = 64, task_kwargs: dict | None = None, env_transform=None,
                               ray_address: str | None = None, ray_init: dict | None = None, **collector_kwargs):
    """A TorchRL distributed collector of ``workers`` worker nodes, one single-env collector on each.

    Args:
        policy: a scripted policy (``expert``, ``memory-free``, ``random``), built on each worker by
            ``collectors.policies.make_policy`` (a policy factory: scripted experts hold simulator-reading
            state that is not sent over the wire), or a picklable callable that builds the policy there
            (collectors load no checkpoints: e.g. a ``functools.partial`` of a loader in ``nativemem_rl``).
        frames_per_batch: frames of one yielded batch; with ``sync=True`` (or ``kind="distributed-sync"``)
            it is split evenly over the workers and the batch is ``[workers, 1, frames_per_batch // workers]``.
        kind: ``"distributed"`` (``DistributedCollector``: rank 0 tells each worker when to collect;
            ``sync=False`` hands out batches first-come first-served) or ``"distributed-sync"``
            (``DistributedSyncCollector``, with its per-worker buffers fixed, see ``_sync_collector_class``) or ``"rpc"`` (``RPCCollector``, torch.distributed.rpc over
            TensorPipe; batches ``[workers, frames_per_batch // workers]`` with ``sync=True``).
            ``"ray"`` (``RayCollector``: one Ray actor per worker; with ``sync=True`` the batch is
            ``[workers, frames_per_batch // workers]``).
        launcher, backend, tcp_port: TorchRL's; rank 0 listens on ``tcp_port`` (and the TCPStore on
            ``tcp_port + 1`` for ``"distributed"``). Not used by ``"ray"``.
        ray_address, ray_init: ``"ray"`` only: the cluster to join (``"HOST:PORT"``, or ``"auto"`` for the one
            ``ray start`` left on this machine; default: a new local one on loopback, ``RAY_LOCAL_INIT`` with
            ``num_cpus=workers``), and more ``ray.init`` kwargs (merged over those).
        seed: worker ``w`` is seeded ``seed + w`` (free episodes) or plays ``schedules[w]`` with
            episode seeds of ``seed``.
        task_kwargs: more options of every worker's env (``max_episode_steps``, a suite's ``reset_seed_base``).
        env_transform: a picklable callable ``env -> env`` run on each worker over the env it built (e.g. a
            ``TransformedEnv`` with transforms built there: they are not sent over the wire either).
        collector_kwargs: more arguments of the TorchRL collector class (``RayCollector``: ``trajs_per_batch``,
            ``exploration_type``, its own ``collector_kwargs`` for the collector on each worker, ...).
    """
    checks = [("workers", workers, workers >= 1, ">= 1"), ("kind", kind, kind in KINDS, f"one of {list(KINDS)}"),
              ("launcher", launcher, launcher in LAUNCHERS, f"one of {list(LAUNCHERS)}"),
              ("frames_per_batch", frames_per_batch, frames_per_batch >= workers, f">= workers ({workers})"),
              ("schedules", schedules, schedules is None or len(schedules) == workers,
               f"one list of episode indices per worker ({workers})")]
    bad = [f"{name}={value!r} (must be {rule})" for name, value, ok, rule in checks if not ok]
    if bad:
        raise ValueError("distributed collector: " + "; ".join(bad))
    env_kwargs = dict(obs_mode=obs_mode, image_size=image_size, **(task_kwargs or {}))
    ManiSkillEnv.validate_args(task, **env_kwargs)
    make_envs = [functools.partial(_worker_env, task, seed if schedules else seed + w,
                                   schedules[w] if schedules else None, env_kwargs, env_transform)
                 for w in range(workers)]
    policy_factory = functools.partial(_worker_policy, policy, task, seed)
    if kind == "ray":
        return _ray_collector(make_envs, policy_factory, workers=workers, frames_per_batch=frames_per_batch,
                              total_frames=total_frames, sync=sync, ray_address=ray_address, ray_init=ray_init,
                              **collector_kwargs)
    from torchrl.collectors.distributed import DistributedCollector, RPCCollector

    common = dict(policy_factory=policy_factory, frames_per_batch=frames_per_batch, total_frames=total_frames,
                  launcher=launcher, backend=backend, tcp_port=tcp_port, **collector_kwargs)
    if kind == "distributed":
        return DistributedCollector(make_envs, sync=sync, **common)
    if kind == "rpc":
        return RPCCollector(make_envs, sync=sync, **common)
    return _sync_collector_class()(make_envs, **common)


@contextlib.contextmanager
def _ray_on_loopback():
    """While a local cluster starts: Ray keeps 127.0.0.1 as the node address, so it binds loopback only.

    Ray (2.61, ``ray._private.services.resolve_ip_for_localhost``) replaces 127.0.0.1 by this machine's
    routable address, in ``ray.init(_node_ip_address="127.0.0.1")`` and ``ray start --node-ip-address
    127.0.0.1`` alike, and its GCS, raylet and workers then listen on every interface (measured: ``*:PORT``).
    It keeps loopback only in its single-machine mode, ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which it reads
    once, when ``ray`` is imported, and ``import torchrl`` imports ``ray``. So the flag read then
    (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``) is turned off for the start and put back after; the
    variable is set too, for the processes the start spawns. A driver joining a cluster elsewhere
    (``ray_address``) never goes through this.
    """
    from ray._private import ray_constants

    flag, env = getattr(ray_constants, "ENABLE_RAY_CLUSTER", True), os.environ.get(RAY_SINGLE_MACHINE_ENV)
    ray_constants.ENABLE_RAY_CLUSTER = False
    os.environ[RAY_SINGLE_MACHINE_ENV] = "0"
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = flag
        if env is None:
            os.environ.pop(RAY_SINGLE_MACHINE_ENV, None)
        else:
            os.environ[RAY_SINGLE_MACHINE_ENV] = env


def _ray_collector(make_envs, policy_factory, *, workers: int, frames_per_batch: int, total_frames: int, sync: bool,
                   ray_address: str | None, ray_init: dict | None, **collector_kwargs):
    try:
        import ray
    except ImportError as err:
        raise ImportError(f"kind='ray' needs ray ({err}): pip install ray") from err
    from torchrl.collectors.distributed import RayCollector

    if total_frames < 0:  # "no end", as for the other kinds: TorchRL 0.15's RayCollector yields nothing for -1
        total_frames = sys.maxsize
    local = ray_address is None and not ray.is_initialized()
    init = dict(RAY_LOCAL_INIT, num_cpus=workers) if ray_address is None else {"address": ray_address}
    init.update(ray_init or {})
    with _ray_on_loopback() if local else contextlib.nullcontext():
        collector = RayCollector(make_envs, policy_factory=policy_factory, frames_per_batch=frames_per_batch,
                                 total_frames=total_frames, sync=sync, ray_init_config=init,
                                 remote_configs={"num_cpus": 1}, **collector_kwargs)
    if local and ray.util.get_node_ip_address() != "127.0.0.1":
        warnings.warn(f"the local Ray cluster listens on {ray.util.get_node_ip_address()}, not only on loopback: "
                      f"this Ray ignores {RAY_SINGLE_MACHINE_ENV}=0 (see collectors/distributed.py, _ray_on_loopback)")
    return collector


__all__ = ["make_distributed_collector", "KINDS", "LAUNCHERS", "RAY_LOCAL_INIT", "RAY_SINGLE_MACHINE_ENV"]
