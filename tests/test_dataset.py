"""Dataset info/build over real MCAP files, bad files, rebuild detection, replay buffers."""

import json
import shutil
import subprocess
import sys

import pytest
import torch
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import (EpisodeDataset, build_cache, dataset_info, history_indices, step_buffer,
                                             window_buffer)
from nativemem_rl.collectors.mcap_episodes import EpisodeFileError, read_episode

TASK = "ClickButtons-v1"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(task=TASK, episodes=3, out=str(out), workers=1, obs_mode="rgb", progress=False))
    return out


def rewrite(src, dst, *, drop_topic=None, wrong_schema_topic=None, drop_metadata=False):
    """Copy an episode file record by record, damaging one aspect of it."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        records = [(s, c, m) for s, c, m in reader.iter_messages()]
        metadata = [(m.name, m.metadata) for m in reader.iter_metadata()]
    with open(dst, "wb") as out:
        writer = Writer(out)
        writer.start()
        schemas, channels = {}, {}
        for schema, channel, message in records:
            if channel.topic == drop_topic:
                continue
            if channel.topic not in channels:
                if channel.topic == wrong_schema_topic:
                    schema_id = register_schema(writer, Log)
                else:
                    if schema.name not in schemas:
                        schemas[schema.name] = writer.register_schema(schema.name, schema.encoding, schema.data)
                    schema_id = schemas[schema.name]
                channels[channel.topic] = writer.register_channel(channel.topic, MessageEncoding.Protobuf, schema_id)
            writer.add_message(channels[channel.topic], message.log_time, message.data, message.publish_time)
        if not drop_metadata:
            for name, data in metadata:
                writer.add_metadata(name, data)
        writer.finish()


def bad_copies(demos, folder):
    good = sorted(demos.glob("episode_*.mcap"))[0]
    data = good.read_bytes()
    (folder / "episode_000100.mcap").write_bytes(data[: len(data) // 2])  # truncated
    flipped = bytearray(data)
    for i in range(len(data) // 3, len(data) // 3 + 64):
        flipped[i] ^= 0xFF
    (folder / "episode_000101.mcap").write_bytes(bytes(flipped))  # flipped bytes inside a chunk
    rewrite(good, folder / "episode_000102.mcap", drop_topic="/action")
    rewrite(good, folder / "episode_000103.mcap", wrong_schema_topic="/robot/state")
    rewrite(good, folder / "episode_000104.mcap", drop_metadata=True)


@pytest.mark.parametrize("name,problem", [
    ("episode_000100.mcap", "truncated"), ("episode_000101.mcap", "corrupt"),
    ("episode_000102.mcap", r"missing channel\(s\) \['/action'\]"),
    ("episode_000103.mcap", "channel /robot/state has schema 'foxglove.Log', expected 'google.protobuf.Struct'"),
    ("episode_000104.mcap", "episode metadata record missing")])
def test_bad_files_are_clear_errors_naming_the_file(demos, tmp_path, name, problem):
    bad_copies(demos, tmp_path)
    with pytest.raises(EpisodeFileError, match=problem) as err:
        read_episode(tmp_path / name)
    assert name in str(err.value)


def test_build_skip_bad_lists_and_skips_and_touches_nothing(demos, tmp_path):
    folder = tmp_path / "mixed"
    shutil.copytree(demos, folder)
    bad_copies(demos, folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    with pytest.raises(EpisodeFileError, match="episode_000100.mcap"):
        build_cache(folder, tmp_path / "cache")
    assert not (tmp_path / "cache").exists()
    result = build_cache(folder, tmp_path / "cache", skip_bad=True)
    assert result.episodes == 3 and len(result.skipped) == 5
    assert all(any(f"episode_00010{i}.mcap" in s for s in result.skipped) for i in range(5))
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    cli = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "dataset", "build", str(folder), "--out",
                          str(tmp_path / "cache2"), "--skip-bad"], capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0 and cli.stdout.count("skipped bad file") == 5, cli.stdout + cli.stderr


def test_info_reports_per_task_numbers(demos):
    info = dataset_info(demos)["tasks"][TASK]
    assert info["episodes"] == 3 and info["success_rate"] == 1.0
    assert info["frames"] == sum(2 * (read_episode(p)[0].shape[0] + 1) for p in sorted(demos.glob("*.mcap")))
    cli = subprocess.run([sys.executable, "-m", "nativemem_rl.cli", "dataset", "info", str(demos), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert json.loads(cli.stdout)["tasks"][TASK]["episodes"] == 3


def test_cache_matches_the_files_and_rebuild_detects_changes(demos, tmp_path):
    folder = tmp_path / "demos"
    shutil.copytree(demos, folder)
    cache = tmp_path / "cache"
    assert build_cache(folder, cache).rebuilt
    assert not build_cache(folder, cache).rebuilt  # up to date: checksums unchanged
    ds = EpisodeDataset(cache)
    for i, path in enumerate(sorted(folder.glob("*.mcap"))):
        td, _ = read_episode(path)
        row = ds.episode(i)
        assert torch.equal(row["observation", "image"], td["observation", "image"])
        assert torch.equal(row["action"], td["action"]) and row["step"].tolist() == list(range(td.shape[0]))
    # a changed file and an added file are detected
    (folder / "episode_000002.mcap").rename(folder / "episode_000007.mcap")
    shutil.copy(folder / "episode_000000.mcap", folder / "episode_000002.mcap")
    result = build_cache(folder, cache)
    assert result.rebuilt and result.changed == ["episode_000002.mcap"] and result.added == ["episode_000007.mcap"]


def test_step_buffer_history_and_window_buffer(demos, tmp_path):
    build_cache(demos, tmp_path / "cache")
    ds = EpisodeDataset(tmp_path / "cache")
    batch = step_buffer(ds, batch_size=16, every=5, capacity=4).sample()
    index, mask = batch["history", "index"], batch["history", "mask"]
    for row in range(16):
        step, start = int(batch["step"][row]), int(ds.starts[batch["episode"][row]])
        expected = [0] + [f for f in range(5, step + 1, 5)][-3:]
        assert index[row][mask[row]].tolist() == [start + f for f in expected]
    window = window_buffer(ds, num_slices=4, window=6).sample()
    assert window.shape == (4, 6)
    real = window["collector", "mask"]
    episodes = window["episode"]
    assert all(episodes[r][real[r]].unique().numel() == 1 for r in range(4))  # a slice stays in one episode
    assert torch.equal(window["history", "first_index"][:, 0], ds.starts[episodes[:, 0]])


def test_history_indices_by_hand():
    from tensordict import TensorDict
    rows = TensorDict({"step": torch.tensor([0, 7, 23]), "episode": torch.tensor([0, 0, 1])}, batch_size=[3])
    index, mask = history_indices(rows, torch.tensor([0, 100]), every=5, capacity=3)
    assert index.tolist() == [[0, -1, -1], [0, 5, -1], [100, 115, 120]]
    assert mask.tolist() == [[True, False, False], [True, True, False], [True, True, True]]
