"""Episode videos (collect / eval --video N) and LeRobotDataset v3 export and import.

One short collection (2 PutBackBlock-v1 episodes of 12 steps at 32 px, expert labels) is shared by the module.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from nativemem_rl.cli import main
from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache
from nativemem_rl.collectors.lerobot import LeRobotSource
from nativemem_rl.collectors.mcap_episodes import read_episode
from nativemem_rl.collectors.video import episode_frames, read_video, video_codec, write_video

TASK, STEPS, SIZE = "PutBackBlock-v1", 12, 32


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("media")
    config = root / "collect.yaml"
    config.write_text(f"task: {TASK}\nepisodes: 2\nout: {root / 'demos'}\nimage_size: {SIZE}\nexpert_labels: true\n"
                      f"task_kwargs: {{max_episode_steps: {STEPS}}}\nprogress: false\n")
    assert main(["collect", "--config", str(config), "--video", "1"]) == 0
    return root / "demos"


def test_the_wheel_has_an_h264_or_mpeg4_encoder():
    assert video_codec() in ("libx264", "mpeg4")


def test_collect_video_flag_writes_the_first_n_episodes_readable_back(demos):
    videos = sorted((demos / "videos").glob("*.mp4"))
    assert [v.name.split("_S")[0] for v in videos] == ["episode_000000"]  # --video 1 of 2 episodes
    episode, _ = read_episode(demos / "episode_000000.mcap")
    frames = read_video(videos[0])
    assert frames.shape == (STEPS + 1, 3, SIZE, 2 * SIZE)  # steps + 1 frames, base | wrist side by side
    stage = int(episode["next", "stage"][-1])
    assert videos[0].name == f"episode_000000_S{stage}_unfinished.mp4"  # the time limit ended it
    err = (frames.float() - episode_frames(episode).float()).abs()
    assert err.mean() < 6, err.mean()  # H.264 4:2:0 at crf 18 on 32-pixel frames


def test_odd_sizes_are_padded_to_even_for_420_video(tmp_path):
    frames = torch.randint(0, 255, (3, 3, 15, 21), dtype=torch.uint8)
    assert read_video(write_video(tmp_path / "odd.mp4", frames, 20)).shape == (3, 3, 16, 22)
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "bad.mp4", frames.float(), 20)


def test_eval_video_flag_writes_n_files_and_the_report_links_them(tmp_path, capfd):
    out = tmp_path / "eval"
    assert main(["eval", "--policy", "expert", "--task", TASK, "--episodes", "3", "--num-envs", "1",
                 "--max-episode-steps", str(STEPS), "--video", "2", "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "eval.json").read_text())
    assert len(report["videos"]) == 2 and all((out / v).is_file() for v in report["videos"])
    for name, record in zip(report["videos"], report["episode_records"]):
        assert name.startswith(f"videos/episode_{record['episode_index']:06d}_S{record['stage']}_")
        assert read_video(out / name).shape == (record["length"] + 1, 3, 64, 128)  # expert: one frame per step
    md = (out / "eval.md").read_text()
    assert all(f"]({v})" in md for v in report["videos"])


def test_lerobot_export_has_the_v3_layout(demos, tmp_path, capfd):
    out = tmp_path / "lerobot"
    assert main(["dataset", "export", "--format", "lerobot", str(demos), str(out)]) == 0
    # the layout and names of lerobot 0.4.4 (lerobot/datasets/utils.py, lerobot_dataset.py)
    for path in ["meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                 "data/chunk-000/file-000.parquet", "videos/observation.images.base/chunk-000/file-000.mp4",
                 "videos/observation.images.wrist/chunk-000/file-000.mp4"]:
        assert (out / path).is_file(), path
    info = json.loads((out / "meta/info.json").read_text())
    assert {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
            "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
            "features"} <= set(info)
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["total_frames"] == 2 * STEPS
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    features = info["features"]
    assert features["observation.images.base"]["dtype"] == "video"
    assert features["observation.images.base"]["shape"] == [SIZE, SIZE, 3]
    assert features["observation.images.base"]["names"] == ["height", "width", "channels"]
    assert {"observation.state", "action", "expert.action", "next.reward", "next.done", "next.success", "timestamp",
            "frame_index", "episode_index", "index", "task_index"} <= set(features)
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert set(data.column_names) == {k for k, f in features.items() if f["dtype"] != "video"}
    assert data.column("index").to_pylist() == list(range(2 * STEPS))
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == [0, 1] and episodes[1]["dataset_from_index"] == STEPS
    assert episodes[1]["videos/observation.images.base/from_timestamp"] == pytest.approx(STEPS / info["fps"])
    assert {"data/chunk_index", "data/file_index", "dataset_to_index", "tasks", "length",
            "stats/action/mean"} <= set(episodes[0])
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pylist()
    instruction = read_episode(demos / "episode_000000.mcap")[1]["instruction"]
    assert tasks[0] == {"task_index": 0, "__index_level_0__": instruction}  # pandas' index column
    stats = json.loads((out / "meta/stats.json").read_text())
    assert {"min", "max", "mean", "std", "count", "q01", "q50", "q99"} <= set(stats["action"])
    assert torch.tensor(stats["observation.images.base"]["mean"]).shape == (3, 1, 1)
    assert len(read_video(out / "videos/observation.images.base/chunk-000/file-000.mp4")) == 2 * STEPS
    with pytest.raises(FileExistsError):
        from nativemem_rl.collectors.lerobot import export_lerobot

        export_lerobot(demos, out)


def test_mcap_to_lerobot_to_cache_equals_mcap_to_cache(demos, tmp_path):
    lerobot = tmp_path / "lerobot"
    assert main(["dataset", "export", "--format", "lerobot", str(demos), str(lerobot)]) == 0
    assert main(["dataset", "build", str(demos), "--out", str(tmp_path / "direct")]) == 0
    assert main(["dataset", "build", str(lerobot), "--out", str(tmp_path / "via")]) == 0
    direct, via = EpisodeDataset(tmp_path / "direct"), EpisodeDataset(tmp_path / "via")
    assert via.instructions == direct.instructions
    same = ("task", "episode_index", "seed", "length", "start", "success", "instruction", "keys", "scene_width")
    assert [{k: e[k] for k in same} for e in via.manifest["files"]] == \
           [{k: e[k] for k in same} for e in direct.manifest["files"]]
    keys = sorted(direct.data.keys(True, True), key=str)
    assert sorted(via.data.keys(True, True), key=str) == keys
    for key in keys:
        a, b = direct.data.get(key).contiguous(), via.data.get(key).contiguous()
        assert a.dtype == b.dtype and a.shape == b.shape, key
        if key[-1] in ("image", "wrist_image"):
            err = (a.float() - b.float()).abs()
            assert err.mean() < 2.0 and err.max() <= 64, (key, err.mean(), err.max())  # H.264 4:4:4 crf 10
        else:
            assert torch.equal(a.nan_to_num(-7), b.nan_to_num(-7)), key  # scene labels may hold NaN padding
    # an unchanged LeRobot dataset is up to date; the episode reader gives read_episode's keys
    assert not build_cache(lerobot, tmp_path / "via").rebuilt
    td, meta = LeRobotSource(lerobot).read(0)
    ref, _ = read_episode(demos / "episode_000000.mcap")
    # the export does not carry the simulator states (/sim/state): a LeRobot copy is for learning, not replay
    sim = {("sim", "state"), ("next", "sim", "state")}
    assert set(td.keys(True, True)) == set(ref.keys(True, True)) - sim and meta["task"] == TASK


def test_a_foreign_lerobot_dataset_needs_state_and_action(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10, "features": {}}))
    with pytest.raises(ValueError, match="v3.0"):
        LeRobotSource(tmp_path)
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10, "features": {}}))
    with pytest.raises(ValueError, match="observation.state"):
        LeRobotSource(tmp_path)
