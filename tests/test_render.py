"""collect --render-later stores states and no frames; a build and a plain resume refuse such a folder; dataset
render draws the frames in worker processes, resumes an interrupted render and refuses what it did not write. The
frames drawn later equal those of a collection that rendered live (the benchmark's smoke run)."""

import json

import pytest

from nativemem_rl.cli import main
from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache
from nativemem_rl.collectors.frames_later import FramesLaterError
from nativemem_rl.collectors.mcap_episodes import SIM_STATE_TOPIC, EpisodeFileError, read_episode, read_metadata
from nativemem_rl.collectors.render import render_dataset
from nativemem_rl.tools.bench import load_benchmark

TASK = "PutBackBlock-v1"


def test_render_later_collection_then_a_parallel_render_that_resumes(tmp_path):
    later, rendered = tmp_path / "later", tmp_path / "rendered"
    config = tmp_path / "collect.yaml"
    config.write_text(json.dumps({"task": TASK, "episodes": 2, "out": str(later), "image_size": 16,
                                  "task_kwargs": {"max_episode_steps": 6}, "progress": False}))
    assert main(["collect", "--config", str(config), "--render-later"]) == 0
    names = ["episode_000000.mcap", "episode_000001.mcap"]
    assert sorted(p.name for p in later.glob("episode_*.mcap")) == names
    meta = read_metadata(later / names[0])
    assert meta["views"] == [] and meta["render_later"] == ["base", "wrist"] and SIM_STATE_TOPIC in meta["topics"]
    assert meta["env_kwargs"]["obs_mode"] == "state" and meta["env_kwargs"]["image_size"] == 16
    for skip_bad in (False, True):  # not a training set yet, and no --skip-bad makes it one
        with pytest.raises(FramesLaterError, match=r"episode_000000.mcap: was collected with --render-later.*"
                                                   r"nativemem dataset render"):
            build_cache(later, tmp_path / "cache", skip_bad=skip_bad)
    assert not (tmp_path / "cache").exists()
    with pytest.raises(EpisodeFileError, match=r"episode_000000.mcap: was collected with .*render_later=True "
                                               r"\(this run: False\)"):  # one folder: frames now, or later
        collect(CollectConfig(task=TASK, episodes=3, out=str(later), image_size=16, resume=True, progress=False,
                              task_kwargs={"max_episode_steps": 6}))

    assert main(["dataset", "render", str(later), "--out", str(rendered), "--workers", "2"]) == 0
    assert sorted(p.name for p in rendered.glob("episode_*.mcap")) == names
    episode, meta = read_episode(rendered / names[1])
    assert episode["observation", "image"].shape == (6, 3, 16, 16)
    assert episode["next", "observation", "wrist_image"].shape[-1] == 16
    assert "render_later" not in meta and meta["env_kwargs"]["obs_mode"] == "rgb"
    assert episode["observation", "image"].float().std() > 0  # a picture, not a blank
    written = {name: (rendered / name).read_bytes() for name in names}

    # an interrupted render: one file missing, another's temporary file left behind
    (rendered / names[1]).unlink()
    (rendered / f".{names[1]}.tmp").write_bytes(b"partial")
    with pytest.raises(FileExistsError, match="pass --resume"):
        render_dataset(later, rendered)
    with pytest.raises(EpisodeFileError, match=r"episode_000000.mcap: .*image_size=16 \(this run: 24\)"):
        render_dataset(later, rendered, image_size=24, resume=True)
    result = render_dataset(later, rendered, resume=True)
    assert result.written == [names[1]] and result.skipped_existing == 1 and result.frames == 2 * 7
    assert not list(rendered.glob(".*.tmp"))
    for name in names:  # the same bytes, whichever process drew them and whenever
        assert (rendered / name).read_bytes() == written[name], name
    build_cache(rendered, tmp_path / "cache")
    assert EpisodeDataset(tmp_path / "cache").data["observation", "wrist_image"].shape[1:] == (3, 16, 16)


def test_frames_rendered_later_equal_the_live_ones():
    """The one smoke run of benchmarks/bench_render_later (its --quick size)."""
    script = load_benchmark("render_later")
    result = script.run(script.parse(["--quick", "--no-progress"]))
    assert result["frames_compared"] == 2 * (10 + 1)  # both views, frames 0..10 of the one episode
    assert result["max_abs_state_difference"] == 0  # the same episode, collected with and without cameras
    # drawn from the same states: equal but for an edge pixel now and then (link poses by forward kinematics)
    assert result["differing_pixel_share"] <= 0.01 and result["identical_frame_share"] >= 0.9
    assert all(rate > 0 for rate in result["steps_per_s"].values()) and result["frames_rendered"] == 2 * 11
