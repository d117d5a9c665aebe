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
at ``ray_address`` or, by default, a local one started on loopback (no dashboard, a small object
store), shut down with the collector.

Worker ``w`` either plays free episodes (``seeds[w]``) or the episode indices ``schedules[w]``
(each reset with ``episode_seed(index, seed)``, as collection and the evaluator do, so a
distributed evaluation meets the same held-out episodes as a local one).
"""

from __future__ import annotations

import functools

import torch

from nativemem_rl.envs.factory import make_env, make_scheduled_env
from nativemem_rl.envs.maniskill_env import ManiSkillEnv

from .policies import make_policy

KINDS = ("distributed", "distributed-sync", "rpc", "ray")
# a local Ray cluster on loopback: nothing listens beyond this machine, no dashboard, a small object store
RAY_LOCAL_INIT = {"address": None, "_node_ip_address": "127.0.0.1", "include_dashboard": False,
                  "object_store_memory": 128 * 1024**2, "ignore_reinit_error": True, "log_to_driver": True,
                  "configure_logging": False}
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


def _worker_env(task: str, seed: int, schedule, kwargs: dict):
    """Built on the worker node: one torch thread per env process, as everywhere on CPU here."""
    torch.set_num_threads(1)
    if schedule is not None:
        return make_scheduled_env(task, [list(schedule)], seed=seed, **kwargs)
    return make_env(task, seed=seed, **kwargs)


def _worker_policy(policy, task: str, seed: int):
    return policy() if callable(policy) else make_policy(policy, task, None, seed=seed)


def make_distributed_collector(task: str, *, workers: int = 2, policy="expert", frames_per_batch: int = 64,
                               total_frames: int = -1, kind: str = "distributed", sync: bool = True,
                               launcher: str = "mp", backend: str = "gloo", tcp_port: int | None = None,
                               seed: int = 0, schedules: list[list[int]] | None = None, obs_mode: str = "rgb",
                               image_size: int = 64, ray_address: str | None = None, ray_init: dict | None = None,
                               **collector_kwargs):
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
        ray_address, ray_init: ``"ray"`` only: the cluster to join (default: start a local one with
            ``RAY_LOCAL_INIT``, ``num_cpus=workers``), and more ``ray.init`` kwargs.
        seed: worker ``w`` is seeded ``seed + w`` (free episodes) or plays ``schedules[w]`` with
            episode seeds of ``seed``.
    """
    checks = [("workers", workers, workers >= 1, ">= 1"), ("kind", kind, kind in KINDS, f"one of {list(KINDS)}"),
              ("launcher", launcher, launcher in LAUNCHERS, f"one of {list(LAUNCHERS)}"),
              ("frames_per_batch", frames_per_batch, frames_per_batch >= workers, f">= workers ({workers})"),
              ("schedules", schedules, schedules is None or len(schedules) == workers,
               f"one list of episode indices per worker ({workers})")]
    bad = [f"{name}={value!r} (must be {rule})" for name, value, ok, rule in checks if not ok]
    if bad:
        raise ValueError("distributed collector: " + "; ".join(bad))
    env_kwargs = dict(obs_mode=obs_mode, image_size=image_size)
    ManiSkillEnv.validate_args(task, **env_kwargs)
    make_envs = [functools.partial(_worker_env, task, seed if schedules else seed + w,
                                   schedules[w] if schedules else None, env_kwargs) for w in range(workers)]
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


def _ray_collector(make_envs, policy_factory, *, workers: int, frames_per_batch: int, total_frames: int, sync: bool,
                   ray_address: str | None, ray_init: dict | None, **collector_kwargs):
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ImportError(f"kind='ray' needs ray ({err}): pip install ray") from err
    from torchrl.collectors.distributed import RayCollector

    init = dict(RAY_LOCAL_INIT, num_cpus=workers) if ray_address is None else {"address": ray_address}
    init.update(ray_init or {})
    return RayCollector(make_envs, policy_factory=policy_factory, frames_per_batch=frames_per_batch,
                        total_frames=total_frames, sync=sync, ray_init_config=init,
                        remote_configs={"num_cpus": 1}, **collector_kwargs)


__all__ = ["make_distributed_collector", "KINDS", "LAUNCHERS", "RAY_LOCAL_INIT"]
