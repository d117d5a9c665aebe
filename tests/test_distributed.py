"""TorchRL distributed collectors over our env factory and the scripted expert: 2 worker processes on
loopback (gloo; TensorPipe for RPC), every frame accounted to the worker that played it, clean shutdown."""

import socket

import pytest
import torch

from nativemem_rl.collectors.distributed import make_distributed_collector
from nativemem_rl.envs import make_env
from nativemem_rl.envs.factory import make_scheduled_env

TASK = "PutBackBlock-v1"


def free_port() -> int:
    """A port with a free neighbour (the TCPStore of DistributedCollector listens on port + 1)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 1))
            return port
        except OSError:
            continue
    raise RuntimeError("no free pair of loopback ports")


def first_block_pos(env) -> torch.Tensor:
    td = env.reset()
    env.close()
    return td["privileged", "block_pos"].reshape(-1)


def collect_all(collector) -> list:
    try:
        return [batch.clone() for batch in collector]
    finally:
        collector.shutdown()


def assert_shut_down(collector):
    assert not torch.distributed.is_initialized()
    for job in getattr(collector, "jobs", []):
        job.join(timeout=30)
        assert not job.is_alive()


@pytest.mark.timeout(240)
def test_distributed_collector_two_workers_play_their_scheduled_episodes():
    schedules = [[0, 2], [1, 3]]
    collector = make_distributed_collector(TASK, workers=2, frames_per_batch=40, total_frames=120, sync=True,
                                           tcp_port=free_port(), seed=7, schedules=schedules, obs_mode="state")
    batches = collect_all(collector)
    assert_shut_down(collector)
    assert len(batches) == 3
    for batch in batches:
        assert batch.shape == (2, 1, 20)  # [worker, env, time]
        assert batch["observation", "state"].shape == (2, 1, 20, 16) and batch["action"].shape == (2, 1, 20, 4)
        assert torch.isfinite(batch["action"]).all() and batch["action"].abs().max() <= 1.0
    first = batches[0]
    for w, schedule in enumerate(schedules):
        played = set(torch.cat([b["episode_index"][w].reshape(-1) for b in batches]).tolist())
        assert played == {schedule[0]}, (w, played)  # 60 steps: still in the first episode of its schedule
        # the worker ran the episode the schedule names: same start scene as a local env of that schedule
        local = first_block_pos(make_scheduled_env(TASK, [schedule], seed=7, obs_mode="state"))
        assert torch.allclose(first["privileged", "block_pos"][w, 0, 0], local, atol=1e-5)
    # the expert moved the hand in both workers (not a replayed or idle env)
    tcp = torch.cat([b["privileged", "tcp_pos"] for b in batches], dim=2)
    assert ((tcp[:, 0, -1] - tcp[:, 0, 0]).norm(dim=-1) > 0.02).all()


@pytest.mark.timeout(240)
@pytest.mark.parametrize("kind", ["distributed-sync", "rpc"])
def test_other_distributed_collectors_gather_both_workers(kind):
    collector = make_distributed_collector(TASK, workers=2, frames_per_batch=40, total_frames=80, kind=kind,
                                           tcp_port=free_port(), seed=3, obs_mode="state")
    batches = collect_all(collector)
    assert_shut_down(collector)
    assert len(batches) == 2
    first = batches[0]
    assert first.batch_size[0] == 2 and first.numel() == 40
    blocks = first["privileged", "block_pos"].reshape(2, -1, 3)[:, 0]
    # worker w is seeded seed + w: each worker's start scene is in exactly one row (RPC stacks rows in
    # the order the workers answer, not by rank)
    for w in range(2):
        local = first_block_pos(make_env(TASK, obs_mode="state", seed=3 + w))
        assert sum(torch.allclose(row, local, atol=1e-5) for row in blocks) == 1, (w, blocks, local)

def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="'gpu-cluster'"):
        make_distributed_collector(TASK, kind="gpu-cluster")
    with pytest.raises(ValueError, match="schedules"):
        make_distributed_collector(TASK, workers=2, schedules=[[0]])
    with pytest.raises(ValueError, match="NoSuchTask"):
        make_distributed_collector("NoSuchTask-v1")
