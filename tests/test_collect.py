"""Collection on TorchRL's Collector into real MCAP files, resume after kill -9, expert labels."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.struct_pb2 import Struct
from mcap.reader import make_reader

from nativemem_rl.collectors.folder_lock import LOCK_FILE  # a writer's lock: stays, by design
from nativemem_rl.collectors.collect import CollectConfig
from nativemem_rl.collectors.mcap_episodes import EpisodeFileError, read_episode, read_metadata, write_episode
from nativemem_rl.envs import make_env, make_expert, strip_privileged
from nativemem_rl.envs.maniskill_env import episode_seed
from nativemem_rl.eval.rollouts import collect  # scripted policies as collectors.collect; checkpoints with their schedule

TASK = "PutBackBlock-v1"


def test_mcap_round_trip_equals_the_collected_tensordict(tmp_path):
    env = make_env(TASK, obs_mode="rgb", seed=0)
    rollout = strip_privileged(env.rollout(20, make_expert(TASK))[0])
    env.close()
    path = write_episode(tmp_path / "episode_000000.mcap", rollout, {"task": TASK, "instruction":
                         rollout["language_instruction"][0], "control_freq": 20})
    back, meta = read_episode(path)
    assert meta["task"] == TASK and meta["length"] == 20 and meta["packages"]["mani_skill"].startswith("3.0")
    keys = [k for k in rollout.keys(include_nested=True, leaves_only=True)
            if "language_instruction" not in k and "episode_index" not in k]
    assert len(keys) >= 20
    for key in keys:
        assert key in back.keys(include_nested=True), key
        assert torch.equal(back.get(key), rollout.get(key)), key
    assert back["language_instruction"][0] == rollout["language_instruction"][0]


def test_channels_decode_with_the_foxglove_protobuf_classes(tmp_path):
    env = make_env(TASK, obs_mode="rgb", seed=1)
    rollout = strip_privileged(env.rollout(3, make_expert(TASK))[0])
    env.close()
    path = write_episode(tmp_path / "e.mcap", rollout, {"task": TASK, "control_freq": 20}, image_format="jpeg")
    topics = {}
    with open(path, "rb") as f:  # the plain mcap reader, no project code
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            topics.setdefault(channel.topic, (schema.name, []))[1].append((message.log_time, message.data))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert topics["/camera/base"][0] == "foxglove.CompressedImage"
    image = CompressedImage.FromString(topics["/camera/wrist"][1][0][1])
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"
    state = Struct.FromString(topics["/robot/state"][1][1][1])
    assert len(state["state"]) == 16
    # log time = simulation time at 20 Hz
    assert [t for t, _ in topics["/camera/base"][1]] == [0, 50_000_000, 100_000_000, 150_000_000]
    assert json.loads(meta["episode"]["controller"]) == "pd_ee_delta_pos" if "controller" in meta["episode"] else True


def test_collector_writes_whole_episodes_with_index_derived_seeds(tmp_path):
    out = tmp_path / "demos"
    result = collect(CollectConfig(task=TASK, episodes=3, out=str(out), workers=2, obs_mode="rgb", progress=False))
    assert sorted(result.written) == [0, 1, 2] and result.successes == 3
    for i in range(3):
        td, meta = read_episode(out / f"episode_{i:06d}.mcap")
        assert meta["seed"] == episode_seed(i, 0) and meta["episode_index"] == i
        assert bool(td["next", "done"][-1]) and not td["next", "done"][:-1].any()  # exactly one whole episode
        assert td["observation", "image"].shape[1:] == (3, 64, 64)
        assert bool(td["next", "success"][-1])
    # the same index gives the same episode whichever worker played it
    single = tmp_path / "single"
    collect(CollectConfig(task=TASK, episodes=2, out=str(single), workers=1, obs_mode="rgb", progress=False))
    a, _ = read_episode(out / "episode_000001.mcap")
    b, _ = read_episode(single / "episode_000001.mcap")
    # Same scene and start; afterwards PhysX's solver state left by a previous episode in the
    # same process perturbs the trajectory at the 1e-5 level (measured), not the outcome.
    assert torch.equal(a["observation", "image"][0], b["observation", "image"][0])
    assert torch.equal(a["observation", "state"][0], b["observation", "state"][0])
    assert a.shape == b.shape and torch.allclose(a["action"], b["action"], atol=1e-3)


def test_existing_folder_needs_resume(tmp_path):
    collect(CollectConfig(task=TASK, episodes=1, out=str(tmp_path), obs_mode="state", progress=False))
    with pytest.raises(FileExistsError, match="pass --resume"):
        collect(CollectConfig(task=TASK, episodes=2, out=str(tmp_path), obs_mode="state", progress=False))
    with pytest.raises(ValueError, match="belongs to task 'PutBackBlock-v1'"):
        collect(CollectConfig(task="ClickButtons-v1", episodes=2, out=str(tmp_path), obs_mode="state",
                              resume=True, progress=False))
    # a resumed set comes from one behaviour policy: another noise level (or DAgger beta) is refused
    first = (tmp_path / "episode_000000.mcap").read_bytes()
    with pytest.raises(ValueError, match=r"episode_000000.mcap.*noise_std=0.0 \(this run: 0.1\)"):
        collect(CollectConfig(task=TASK, episodes=2, out=str(tmp_path), obs_mode="state", noise_std=0.1,
                              expert_labels=True, resume=True, progress=False))
    # and from one env setting: another time limit is refused too
    with pytest.raises(ValueError, match=r"episode_000000.mcap.*env_kwargs=.*'max_episode_steps': 30"):
        collect(CollectConfig(task=TASK, episodes=2, out=str(tmp_path), obs_mode="state", resume=True,
                              task_kwargs={"max_episode_steps": 30}, progress=False))
    assert (tmp_path / "episode_000000.mcap").read_bytes() == first  # nothing already written is lost
    again = collect(CollectConfig(task=TASK, episodes=2, out=str(tmp_path), obs_mode="state", resume=True,
                                  progress=False))
    assert again.written == [1] and again.skipped_existing == 1


def test_kill_minus_9_then_resume_completes_the_set_without_duplicates_or_gaps(tmp_path):
    out, config = tmp_path / "demos", tmp_path / "collect.yaml"
    # 30-step episodes (the expert's take about 105): what is tested is the set of files, not whole demonstrations
    config.write_text("task_kwargs: {max_episode_steps: 30}\n")
    cmd = [sys.executable, "-m", "nativemem_rl.cli", "collect", "--config", str(config), "--task", TASK,
           "--episodes", "8", "--out", str(out), "--obs-mode", "state", "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and len(list(out.glob("episode_*.mcap"))) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # mid-episode: the next episode is being played
    proc.wait()
    before = {p.name: p.read_bytes() for p in out.glob("episode_*.mcap")}
    assert 3 <= len(before) < 8
    for name in before:
        read_episode(out / name)  # every completed file is intact
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    files = sorted(out.glob("episode_*.mcap"))
    assert [p.name for p in files] == [f"episode_{i:06d}.mcap" for i in range(8)]
    assert not list(out.glob(".*.tmp"))
    for name, data in before.items():
        assert (out / name).read_bytes() == data  # resume did not touch what was written
    seeds = [read_metadata(p)["seed"] for p in files]
    assert len(set(seeds)) == 8


def test_expert_labels_at_the_states_a_random_policy_visits(tmp_path):
    collect(CollectConfig(task=TASK, episodes=1, out=str(tmp_path), policy="random", expert_labels=True,
                          obs_mode="state", progress=False))
    td, meta = read_episode(tmp_path / "episode_000000.mcap")
    labels, actions = td["expert", "action"], td["action"]
    assert labels.shape == actions.shape and not torch.allclose(labels, actions)
    # replay the stored actions from the same seed: the expert labels those very states
    env = make_env(TASK, obs_mode="state")
    env.set_seed(meta["seed"])
    state = env.reset()
    expert = make_expert(TASK)
    for t in range(20):
        assert torch.allclose(expert(state.clone())["action"][0], labels[t], atol=1e-5), t
        state["action"] = actions[t][None]
        state = env.step(state)["next"]
    env.close()


def _untrained_checkpoint(path):
    """A small NativeMEM policy and tokenizer, untrained (seeded), saved as a checkpoint folder."""
    from nativemem_rl.model.checkpoint import save_checkpoint
    from nativemem_rl.model.config import NativeMemConfig
    from nativemem_rl.model.language import Vocabulary
    from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
    from nativemem_rl.model.policy import NativeMemPolicy

    torch.manual_seed(0)
    cfg = NativeMemConfig(image_size=64, patch_size=16, vision_width=32, vision_depth=1, vision_heads=2, width=32,
                          depth=1, heads=2, head_depth=1, chunk_size=4, flow_steps=2)
    policy = NativeMemPolicy(cfg, Vocabulary.from_instructions(["move the block to the centre pad"]))
    save_checkpoint(path, policy, MemoryTokenizer.from_policy(policy))
    return path


def test_checkpoint_policy_with_memory_collects_with_expert_labels(tmp_path):
    _untrained_checkpoint(tmp_path / "ckpt")
    out = tmp_path / "rollouts"
    result = collect(CollectConfig(task=TASK, episodes=1, out=str(out), policy=str(tmp_path / "ckpt"),
                                   expert_labels=True, task_kwargs={"max_episode_steps": 20}, progress=False))
    td, meta = read_episode(out / "episode_000000.mcap")
    assert result.written == [0] and meta["policy"] == str(tmp_path / "ckpt")
    assert ("expert", "action") in td.keys(include_nested=True)
    assert td["action"].abs().max() <= 1.0 and not torch.allclose(td["action"], td["expert", "action"])


def test_checkpoint_rollouts_sample_chunks_as_configured_and_a_resume_keeps_the_setting(tmp_path):
    ckpt = str(_untrained_checkpoint(tmp_path / "ckpt"))

    def actions(name, sampling):  # 12 steps: three chunks of 4
        collect(CollectConfig(task=TASK, episodes=1, out=str(tmp_path / name), policy=ckpt, sampling=sampling,
                              task_kwargs={"max_episode_steps": 12},
                              progress=False))
        td, meta = read_episode(tmp_path / name / "episode_000000.mcap")
        assert meta["sampling"] == sampling and meta["length"] == 12
        return td["action"]

    # zero-noise chunks: the same episode seed gives the same actions; Gaussian-noise chunks do not
    deterministic = actions("deterministic", "deterministic")
    assert torch.equal(deterministic, actions("deterministic_again", "deterministic"))
    assert not torch.allclose(deterministic, actions("random", "random"))
    with pytest.raises(EpisodeFileError, match=r"episode_000000\.mcap.*sampling='deterministic' \(this run: 'random'\)"):
        collect(CollectConfig(task=TASK, episodes=2, out=str(tmp_path / "deterministic"), policy=ckpt,
                              sampling="random", resume=True, progress=False))
    assert sorted(p.name for p in (tmp_path / "deterministic").iterdir() if p.name != LOCK_FILE) == ["episode_000000.mcap"]
    with pytest.raises(ValueError, match="sampling='noisy'"):
        CollectConfig(task=TASK, episodes=1, out=str(tmp_path / "bad"), policy=ckpt, sampling="noisy")
