"""TorchRL's RayCollector over our env factory on a new local Ray cluster bound to loopback, two workers playing
held-out evaluation episodes: each worker plays the episode indices its schedule names, with the evaluator's
reset seeds, frame for frame what a local collector over a local env of that schedule collects; the cluster
listens on 127.0.0.1 only and is gone when the collector shuts down."""

import os

import pytest
import torch

ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[dev]' brings it)")

from torchrl.collectors import Collector  # noqa: E402

from nativemem_rl.collectors.distributed import _worker_policy, make_distributed_collector  # noqa: E402
from nativemem_rl.envs.factory import make_scheduled_env  # noqa: E402
from nativemem_rl.eval.episodes import HELDOUT_SEED  # noqa: E402

TASK = "PutBackBlock-v1"
SIZE = 16  # tiny camera images: the frames are compared, not looked at
FRAMES = 10  # per worker and batch
IMAGE, WRIST = ("observation", "image"), ("observation", "wrist_image")


@pytest.mark.timeout(420)
def test_ray_collector_two_workers_play_the_evaluation_episodes_of_a_local_run():
    schedules = [[0, 2], [1, 3]]
    collector = make_distributed_collector(TASK, workers=2, kind="ray", frames_per_batch=2 * FRAMES,
                                           total_frames=4 * FRAMES, seed=HELDOUT_SEED, schedules=schedules,
                                           obs_mode="rgb", image_size=SIZE)
    try:
        # a new cluster of this process, on loopback only (Ray's default would take the routable address)
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
        nodes = ray.nodes()
        assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"] and nodes[0]["Resources"]["CPU"] == 2
        # its workers run at the driver's priority, not Ray's nice 15 (starved beside other work)
        assert ray.get(ray.remote(num_cpus=0)(lambda: os.nice(0)).remote()) == os.nice(0)
        batches = [batch.clone() for batch in collector]
    finally:
        collector.shutdown()
    assert not ray.is_initialized()  # TorchRL's runtime lease shut the cluster down with the collector
    assert len(batches) == 2 and all(b.shape == (2, 1, FRAMES) for b in batches)  # [worker, env, time]
    data = torch.cat(batches, dim=-1)[:, 0]  # [worker, time]
    assert data[IMAGE].shape[-3:] == (3, SIZE, SIZE)
    for w, schedule in enumerate(schedules):
        assert data["episode_index"][w].unique().tolist() == [schedule[0]]
        # the same episode, reset with the same seed, stepped by the same policy: a local collector's frames
        env = make_scheduled_env(TASK, [schedule], seed=HELDOUT_SEED, obs_mode="rgb", image_size=SIZE)
        local = Collector(env, policy_factory=lambda: _worker_policy("expert", TASK, HELDOUT_SEED),
                          frames_per_batch=2 * FRAMES, total_frames=2 * FRAMES)
        try:
            expected = next(iter(local)).reshape(-1)  # [time]
        finally:
            local.shutdown()
        assert torch.equal(data[IMAGE][w, 0], expected[IMAGE][0])  # the first frames, pixel for pixel
        assert torch.equal(data[WRIST][w, 0], expected[WRIST][0])
        for key in [("observation", "state"), ("privileged", "block_pos"), "action", ("next", "reward")]:
            torch.testing.assert_close(data[key][w], expected[key], atol=1e-5, rtol=0, msg=f"{key}, worker {w}")
        assert torch.equal(data[IMAGE][w, -1], expected[IMAGE][-1])
    assert not torch.equal(data[IMAGE][0, 0], data[IMAGE][1, 0])  # two different episodes
