"""TorchRL's RayCollector over our env factory on a new local Ray cluster bound to loopback, two workers playing
held-out evaluation episodes: each worker plays the episode indices its schedule names, with the evaluator's
reset seeds, frame for frame what a local collector over a local env of that schedule collects; the cluster
listens on 127.0.0.1 only and is gone when the collector shuts down. ``nativemem eval --ray 2`` on that
collector records the same episodes as a local evaluation, and refuses what it cannot run."""

import importlib.util
import json
import os

import pytest
import torch

ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[dev]' brings it)")

from torchrl.collectors import Collector  # noqa: E402

from tensordict import TensorDict  # noqa: E402

from nativemem_rl.cli import main  # noqa: E402
from nativemem_rl.collectors.distributed import _worker_policy, make_distributed_collector  # noqa: E402
from nativemem_rl.envs.factory import make_scheduled_env  # noqa: E402
from nativemem_rl.eval import evaluation  # noqa: E402
from nativemem_rl.eval.episodes import HELDOUT_SEED, whole_episodes  # noqa: E402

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


# the episodes of the evaluation test end after this many control steps (the expert needs ~100 to finish one)
EVAL_LIMIT = 60
RECORD_KEYS = ("episode_index", "seed", "success", "stage", "length", "return", "failure", "stuck_steps")


def _tiny_images(build_policy):
    """``build_policy`` with the scripted policy's 64-pixel views made 16-pixel ones (the driver sizes the envs)."""

    def build(cfg):
        policy, memory, _, how = build_policy(cfg)
        return policy, memory, SIZE, how

    return build


@pytest.mark.timeout(420)
def test_eval_on_two_ray_actors_records_the_episodes_of_a_local_run(tmp_path, monkeypatch):
    monkeypatch.setattr(evaluation, "build_policy", _tiny_images(evaluation.build_policy))
    common = ["eval", "--policy", "expert", "--task", TASK, "--episodes", "4", "--no-progress",
              "--max-episode-steps", str(EVAL_LIMIT)]
    assert main([*common, "--ray", "2", "--out", str(tmp_path / "ray")]) == 0
    assert not ray.is_initialized()  # the local cluster was shut down with the collector
    assert main([*common, "--num-envs", "2", "--out", str(tmp_path / "local")]) == 0
    remote, local = (json.loads((tmp_path / name / "eval.json").read_text()) for name in ("ray", "local"))
    backend = remote.pop("backend")
    assert backend["kind"] == "ray" and backend["workers"] == 2 and backend["address"] == "local"
    assert backend["cluster"].startswith("127.0.0.1:")  # a new cluster of this process, on loopback only
    assert "backend" not in local and remote["num_envs"] == local["num_envs"] == 2
    assert [e["episode_index"] for e in remote["episode_records"]] == [0, 1, 2, 3]
    assert ([{k: e[k] for k in RECORD_KEYS} for e in remote["episode_records"]]
            == [{k: e[k] for k in RECORD_KEYS} for e in local["episode_records"]])
    for key in ("success_rate", "stage_success", "mean_length", "failures", "task_kwargs", "kind", "query_every"):
        assert remote[key] == local[key], key
    assert remote["queries"] == sum(e["length"] for e in remote["episode_records"])  # one per step, on the actors
    assert "played by 2 Ray actors (one env each) on a new local cluster" in (tmp_path / "ray" / "eval.md").read_text()


def test_eval_ray_bad_input_is_one_clear_error(monkeypatch, capsys):
    common = ["eval", "--policy", "expert", "--task", TASK, "--episodes", "2", "--no-progress"]
    with pytest.raises(SystemExit, match=r"--ray 0: give the number of Ray actors"):
        main([*common, "--ray", "0"])
    with pytest.raises(SystemExit, match=r"--ray 2 with --num-envs 3"):
        main([*common, "--ray", "2", "--num-envs", "3"])
    with pytest.raises(SystemExit, match=r"--ray-address needs --ray"):
        main([*common, "--ray-address", "127.0.0.1:6379"])
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a))
    assert main([*common, "--ray", "2"]) == 2
    assert "ray_workers=2 needs ray, which is not installed: pip install 'ray>=2.40'" in capsys.readouterr().err
    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # where a local run would simulate on the GPU
    with pytest.raises(ValueError, match=r"plays CPU envs .* would simulate on physx_cuda"):
        evaluation.EvalConfig(task=TASK, policy="expert", episodes=2, ray_workers=2)
    assert not ray.is_initialized()


def test_whole_episodes_cuts_a_batch_at_its_done_flags():
    done = torch.tensor([0, 0, 1, 0, 1], dtype=torch.bool)[:, None]
    batch = TensorDict({"episode_index": torch.tensor([4, 4, 4, 6, 6]), ("next", "done"): done}, [5])
    assert [e["episode_index"].tolist() for e in whole_episodes(batch)] == [[4, 4, 4], [6, 6]]
    with pytest.raises(RuntimeError, match="ends inside an episode"):
        whole_episodes(batch[:4])
    batch["episode_index"][1] = 5
    with pytest.raises(RuntimeError, match=r"holds episode indices \[4, 5\]"):
        whole_episodes(batch)
