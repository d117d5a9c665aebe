"""Dataset info/build over real MCAP files, bad files, rebuild detection, incremental rebuilds, replay buffers."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.cli import main
from nativemem_rl.collectors.dataset import (CACHE_VERSION, MANIFEST, SCENE_KEY, STORAGE_DIR, EpisodeDataset,
                                             build_cache, dataset_info, history_indices, step_buffer, window_buffer)
from nativemem_rl.collectors.mcap_episodes import EpisodeFileError, read_episode, write_episode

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


def test_build_skip_bad_lists_and_skips_and_touches_nothing(demos, tmp_path, capsys):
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
    capsys.readouterr()
    assert main(["dataset", "build", str(folder), "--out", str(tmp_path / "cache2"), "--skip-bad"]) == 0
    out = capsys.readouterr().out
    assert out.count("skipped bad file") == 5 and "3 episodes (3 read, 0 reused)" in out, out


def snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("target", ["source", "parent", "foreign", "file"])
def test_build_refuses_an_out_it_would_damage_and_writes_nothing(demos, tmp_path, target, capsys):
    folder = tmp_path / "home" / "demos"
    shutil.copytree(demos, folder)
    (tmp_path / "home" / "notes.txt").write_text("keep me")
    foreign = tmp_path / "results"
    foreign.mkdir()
    (foreign / "table.json").write_text("{}")
    (tmp_path / "model.pt").write_bytes(b"weights")
    out, match = {"source": (folder, "is the episode folder"), "parent": (tmp_path / "home", "holds it"),
                  "foreign": (foreign, "not a dataset cache"), "file": (tmp_path / "model.pt", "is a file")}[target]
    before = snapshot(tmp_path)
    with pytest.raises(ValueError, match=match) as err:
        build_cache(folder, out)
    assert str(out) in str(err.value)
    assert snapshot(tmp_path) == before  # nothing deleted, nothing left behind (no scratch folder either)
    capsys.readouterr()
    assert main(["dataset", "build", str(folder), "--out", str(out)]) == 2  # the CLI's one line, no traceback
    err = capsys.readouterr().err
    assert "Traceback" not in err and match in err and len(err.strip().splitlines()) == 1, err
    assert snapshot(tmp_path) == before


def test_a_rebuild_keeps_its_token_caches_and_refuses_a_cache_with_foreign_files(demos, tmp_path):
    cache = tmp_path / "cache"
    build_cache(demos, cache)
    (cache / "tokens_abc.safetensors").write_bytes(b"q_hat")
    assert build_cache(demos, cache, force=True).rebuilt
    assert (cache / "tokens_abc.safetensors").read_bytes() == b"q_hat"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]  # no scratch or old build left
    (cache / "my_notes.md").write_text("mine")
    with pytest.raises(ValueError, match="my_notes.md"):
        build_cache(demos, cache, force=True)
    assert (cache / "my_notes.md").read_text() == "mine" and EpisodeDataset(cache).manifest["files"]


def test_a_failed_build_leaves_no_scratch_folder_and_the_old_cache(demos, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    build_cache(demos, cache)
    before = snapshot(cache)
    import nativemem_rl.collectors.dataset as dataset_module

    def disk_full(*args, **kwargs):  # a build that fails half-way, its scratch folder begun (a real full disk:
        raise OSError(28, "No space left on device")  # tests/test_disk_full.py, on a small tmpfs)
    monkeypatch.setattr(dataset_module, "reserve", disk_full)
    with pytest.raises(OSError, match=f"no space left on the device for {cache} \\(dataset build\\)"):
        build_cache(demos, cache, force=True)
    assert snapshot(cache) == before and sorted(p.name for p in tmp_path.iterdir()) == ["cache"]


def test_info_reports_per_task_numbers(demos, capsys):
    info = dataset_info(demos)["tasks"][TASK]
    assert info["episodes"] == 3 and info["success_rate"] == 1.0
    assert info["frames"] == sum(2 * (read_episode(p)[0].shape[0] + 1) for p in sorted(demos.glob("*.mcap")))
    capsys.readouterr()
    assert main(["dataset", "info", str(demos), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tasks"][TASK]["episodes"] == 3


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


def test_the_cache_holds_its_rows_once_and_is_read_in_place(demos, tmp_path):
    cache = tmp_path / "cache"
    build_cache(demos, cache)
    ds = EpisodeDataset(cache)
    files = sorted((cache / STORAGE_DIR).rglob("*.memmap"))
    leaves = ds.data.keys(include_nested=True, leaves_only=True)
    assert len(files) == len(list(leaves))  # one file per key: no second copy of the rows
    assert sum(f.stat().st_size for f in files) == sum(ds.data.get(k).numel() * ds.data.get(k).element_size()
                                                       for k in leaves)
    for key in leaves:  # every tensor maps its file inside the cache: a load copies nothing
        assert Path(ds.data.get(key).filename).parent.resolve().is_relative_to((cache / STORAGE_DIR).resolve())
    rows = step_buffer(ds, batch_size=16, update_every=1, capacity=4).sample()
    assert torch.equal(rows["action"], ds.data["action"][rows["index"]])
    # a storage that does not match its manifest is an error naming both
    manifest = json.loads((cache / MANIFEST).read_text())
    (cache / MANIFEST).write_text(json.dumps({**manifest, "total_steps": manifest["total_steps"] + 1}))
    with pytest.raises(ValueError, match=rf"{STORAGE_DIR}: {manifest['total_steps']} rows.*{MANIFEST}.*rebuild"):
        EpisodeDataset(cache)


def variant(src, dst, *, instruction=None, scene_width=None):
    """Write ``src``'s episode again (the real writer) with another instruction or scene-label width
    (columns repeated or cut; 0: no scene labels)."""
    td, meta = read_episode(src)
    if scene_width == 0:
        td = td.exclude(SCENE_KEY)
    elif scene_width:
        td.set(SCENE_KEY, td.get(SCENE_KEY).repeat(1, 2)[:, :scene_width])
    write_episode(dst, td, {**meta, "instruction": instruction or meta["instruction"]})


def assert_same_cache(cache, reference):
    """The manifest (byte for byte) and every row of every key (NaN padding included) are the reference's."""
    assert (cache / MANIFEST).read_text() == (reference / MANIFEST).read_text()
    data, expected = EpisodeDataset(cache).data, EpisodeDataset(reference).data
    assert set(data.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        torch.testing.assert_close(data.get(key), expected.get(key), rtol=0, atol=0, equal_nan=True, msg=str(key))


def test_an_incremental_rebuild_reads_only_the_added_files_and_equals_a_full_one(demos, tmp_path, capsys):
    first, middle, last = sorted(demos.glob("episode_*.mcap"))
    folder, cache = tmp_path / "demos", tmp_path / "cache"
    folder.mkdir()
    shutil.copy(first, folder / "episode_000000.mcap")
    shutil.copy(last, folder / "episode_000004.mcap")
    variant(first, folder / "episode_000005.mcap", scene_width=4)  # narrower: padded with NaN
    build_cache(folder, cache)
    shutil.copy(middle, folder / "episode_000001.mcap")  # sorts between kept episodes: their episode ids move
    # a new instruction sorted first moves every instruction id; wider labels widen everyone's padding
    variant(last, folder / "episode_000003.mcap", instruction="a new instruction", scene_width=8)
    result = build_cache(folder, cache)
    assert result.added == ["episode_000001.mcap", "episode_000003.mcap"] and (result.read, result.reused) == (2, 3)
    assert (build_cache(folder, tmp_path / "full", force=True).read, EpisodeDataset(cache).instructions[0]) == (
        5, "a new instruction")
    assert_same_cache(cache, tmp_path / "full")
    assert main(["dataset", "build", str(folder), "--out", str(cache), "--force", "--json"]) == 0
    forced = json.loads(capsys.readouterr().out)
    assert (forced["rebuilt"], forced["read"], forced["reused"]) == (True, 5, 0)
    assert_same_cache(cache, tmp_path / "full")


def test_a_changed_file_is_read_again(demos, tmp_path):
    folder, cache = tmp_path / "demos", tmp_path / "cache"
    shutil.copytree(demos, folder)
    build_cache(folder, cache)
    first = folder / "episode_000000.mcap"
    variant(first, folder / "episode_000001.mcap", instruction="a changed instruction")
    result = build_cache(folder, cache)
    assert result.changed == ["episode_000001.mcap"] and (result.read, result.reused) == (1, 2)
    build_cache(folder, tmp_path / "full")
    assert_same_cache(cache, tmp_path / "full")
    assert torch.equal(EpisodeDataset(cache).episode(1)["action"], read_episode(first)[0]["action"])
    (folder / "episode_000009.mcap").write_bytes(first.read_bytes()[:1000])  # a bad added file
    with pytest.raises(EpisodeFileError, match="episode_000009.mcap"):
        build_cache(folder, cache)
    assert_same_cache(cache, tmp_path / "full")  # the failed build left the previous cache as it was
    result = build_cache(folder, cache, skip_bad=True)
    assert len(result.skipped) == 1 and (result.read, result.reused) == (0, 3)


@pytest.mark.parametrize("width,read", [(8, 0), (0, 3)], ids=["the widest", "the only one without scene labels"])
def test_a_removed_file_is_dropped_and_the_others_are_as_if_it_had_never_been(demos, tmp_path, width, read):
    """The widest episode: the others lose the padding to its width. The only one without scene labels: the
    others' labels are in no stored row, so every file is read."""
    folder, cache = tmp_path / "demos", tmp_path / "cache"
    shutil.copytree(demos, folder)
    variant(folder / "episode_000000.mcap", folder / "episode_000003.mcap", scene_width=width)
    build_cache(folder, cache)
    (folder / "episode_000003.mcap").unlink()
    result = build_cache(folder, cache)
    assert result.removed == ["episode_000003.mcap"] and (result.read, result.reused) == (read, 3 - read)
    build_cache(folder, tmp_path / "full")
    assert_same_cache(cache, tmp_path / "full")


def manifest_without_reuse_fields(cache):
    manifest = json.loads((cache / MANIFEST).read_text())
    for entry in manifest["files"]:  # a manifest written before the entries recorded them
        for field in ("instruction", "keys", "scene_width"):
            del entry[field]
    (cache / MANIFEST).write_text(json.dumps(manifest, indent=2))


def another_version(cache):
    manifest = json.loads((cache / MANIFEST).read_text())
    (cache / MANIFEST).write_text(json.dumps({**manifest, "version": CACHE_VERSION + 1}))


@pytest.mark.parametrize("doubt", [manifest_without_reuse_fields, another_version,
                                   lambda cache: shutil.rmtree(cache / STORAGE_DIR)],
                         ids=["manifest without the reuse fields", "another version", "no storage"])
def test_a_previous_build_in_doubt_is_not_used(demos, tmp_path, doubt):
    folder, cache = tmp_path / "demos", tmp_path / "cache"
    shutil.copytree(demos, folder)
    build_cache(folder, cache)
    doubt(cache)
    shutil.copy(folder / "episode_000000.mcap", folder / "episode_000003.mcap")
    result = build_cache(folder, cache)
    assert result.added == ["episode_000003.mcap"] and (result.read, result.reused) == (4, 0)
    build_cache(folder, tmp_path / "full")
    assert_same_cache(cache, tmp_path / "full")


def test_a_cache_of_another_version_is_rebuilt_though_no_file_changed(demos, tmp_path):
    build_cache(demos, tmp_path / "cache")
    another_version(tmp_path / "cache")
    result = build_cache(demos, tmp_path / "cache")
    assert result.rebuilt and result.read == 3
    assert EpisodeDataset(tmp_path / "cache").manifest["version"] == CACHE_VERSION


def test_step_buffer_history_and_window_buffer(demos, tmp_path):
    build_cache(demos, tmp_path / "cache")
    ds = EpisodeDataset(tmp_path / "cache")
    batch = step_buffer(ds, batch_size=16, update_every=5, capacity=4).sample()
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
    index, mask = history_indices(rows, torch.tensor([0, 100]), update_every=5, capacity=3)
    assert index.tolist() == [[0, -1, -1], [0, 5, -1], [100, 115, 120]]
    assert mask.tolist() == [[True, False, False], [True, True, False], [True, True, True]]


def test_info_validates_every_file_and_names_an_empty_or_misnamed_folder(demos, tmp_path, capsys):
    folder = tmp_path / "mixed"
    shutil.copytree(demos, folder)
    bad_copies(demos, folder)
    with pytest.raises(EpisodeFileError, match="episode_000100.mcap.*truncated"):
        dataset_info(folder)
    report = dataset_info(folder, skip_bad=True)
    assert report["tasks"][TASK]["episodes"] == 3 and len(report["bad_files"]) == 5
    assert all(any(f"episode_00010{i}.mcap" in b for b in report["bad_files"]) for i in range(5))
    assert main(["dataset", "info", str(folder)]) == 2
    assert "episode_000100.mcap" in capsys.readouterr().err
    assert main(["dataset", "info", str(folder), "--skip-bad"]) == 0
    assert capsys.readouterr().out.count("skipped bad file") == 5
    empty = tmp_path / "empty"
    empty.mkdir()
    for argv in (["dataset", "info", str(empty)], ["dataset", "build", str(empty), "--out", str(tmp_path / "c")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{empty}: no episode files (episode_*.mcap)" in err and len(err.splitlines()) == 1, err
    shutil.copy(sorted(demos.glob("episode_*.mcap"))[0], empty / "demo_0.mcap")
    assert main(["dataset", "info", str(empty)]) == 2
    assert "demo_0.mcap is not named episode_*.mcap" in capsys.readouterr().err
    only_bad = tmp_path / "only_bad"
    only_bad.mkdir()
    shutil.copy(folder / "episode_000100.mcap", only_bad)
    assert main(["dataset", "info", str(only_bad), "--skip-bad"]) == 2
    assert "no readable episode files (1 bad, e.g." in capsys.readouterr().err
    assert main(["dataset", "info", str(folder / "episode_000000.mcap")]) == 2
    assert "is a file; give the folder" in capsys.readouterr().err
