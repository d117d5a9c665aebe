"""ManiSkill's trajectory format: an exported episode is replayed by ManiSkill's own replay tool to the success it
stored (by its env states, and by its actions from its seed), ManiSkill's dataset class reads the file, and an
import of the file, or of the one ManiSkill's replay wrote, gives the stored episode back."""

import json
import shutil

import h5py
import pytest
import torch
from mani_skill.trajectory import replay_trajectory
from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset

from nativemem_rl.cli import main
from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.maniskill_import import import_maniskill
from nativemem_rl.collectors.maniskill_trajectory import export_maniskill
from nativemem_rl.collectors.mcap_episodes import SIM_STATE_KEY, EpisodeFileError, read_episode, write_episode

TASK = "ClickButtons-v1"
OUTCOMES = ["action", "stage", ("next", "stage"), ("next", "success"), ("next", "fail"), ("next", "done")]


def test_an_exported_episode_replays_in_maniskill_and_imports_back(tmp_path, capsys):
    src = tmp_path / "src"
    collect(CollectConfig(task=TASK, episodes=1, out=str(src), render_later=True, progress=False))
    stored, meta = read_episode(src / "episode_000000.mcap")
    assert bool(stored["next", "success"][-1]) and len(set(stored["next", "stage"].reshape(-1).tolist())) == 4
    assert main(["dataset", "export", "--format", "maniskill", str(src), str(tmp_path / "ms")]) == 0
    h5 = tmp_path / "ms" / TASK / "trajectory.h5"
    info = json.loads(h5.with_suffix(".json").read_text())
    assert info["env_info"]["env_id"] == f"nativemem_rl.envs:{TASK}"
    assert info["episodes"][0]["episode_seed"] == meta["seed"] and info["episodes"][0]["success"] is True
    data = ManiSkillTrajectoryDataset(str(h5))  # ManiSkill's own reader
    assert len(data) == stored.shape[0] and torch.equal(torch.as_tensor(data.actions), stored["action"])
    with h5py.File(h5) as f:
        assert list(f["traj_0/env_states/task"]) and f["traj_0/env_states/task/stage_reached"][-1, 0] == 3

    for flags in (["--use-env-states"], ["--save-traj"]):  # by states; by actions from the seed, saved again
        capsys.readouterr()
        replay_trajectory.main(replay_trajectory.parse_args(["--traj-path", str(h5), *flags]))
        assert "Replayed 1 episodes, 1/1=100.00% demos saved" in capsys.readouterr().out, flags
    replayed = h5.with_name("trajectory.state.pd_ee_delta_pos.physx_cpu.h5")  # written by ManiSkill's RecordEpisode

    for name, path in (("own", h5), ("maniskill", replayed)):
        assert main(["dataset", "import", "--format", "maniskill", str(path), str(tmp_path / name)]) == 0
        back, back_meta = read_episode(tmp_path / name / "episode_000000.mcap")
        for key in OUTCOMES:
            assert torch.equal(back[key], stored[key]), (name, key)
        assert back_meta["task"] == TASK and back_meta["seed"] == meta["seed"]
        assert back_meta["render_later"] == ["base", "wrist"] and back_meta["views"] == []  # frames: render them
        assert back_meta["instruction"] == meta["instruction"]
        # the env states as stored: ManiSkill's replay from the seed stepped to the very same states
        for key in (SIM_STATE_KEY, ("next", *SIM_STATE_KEY), ("label", "scene"), ("next", "reward")):
            assert torch.equal(back[key], stored[key]), (name, key)  # rewards: recorded, or the env's own
        torch.testing.assert_close(back["observation", "state"], stored["observation", "state"], atol=1e-6, rtol=0)


def test_camera_frames_go_to_maniskill_sensor_data_and_back(tmp_path):
    src = tmp_path / "src"
    collect(CollectConfig(task=TASK, episodes=1, out=str(src), image_size=16, progress=False,
                          task_kwargs={"max_episode_steps": 5}))
    export_maniskill(src, tmp_path / "ms")
    h5 = tmp_path / "ms" / TASK / "trajectory.h5"
    stored, _ = read_episode(src / "episode_000000.mcap")
    with h5py.File(h5) as f:
        base = torch.from_numpy(f["traj_0/obs/sensor_data/base_camera/rgb"][:])
        assert base.shape == (6, 16, 16, 3) and f["traj_0/obs/agent/qpos"].shape == (6, 9)
    assert torch.equal(base[:5].permute(0, 3, 1, 2), stored["observation", "image"])
    assert json.loads(h5.with_suffix(".json").read_text())["env_info"]["env_kwargs"]["obs_mode"] == "rgb"
    back, back_meta = read_episode(import_maniskill(h5, tmp_path / "back")[0])
    for key in [("observation", "image"), ("next", "observation", "wrist_image"), *OUTCOMES]:
        assert torch.equal(back[key], stored[key]), key
    assert "render_later" not in back_meta and back_meta["env_kwargs"]["image_size"] == 16

    # a trajectory whose states lack the task's progress cannot be imported: named, and nothing written
    broken = tmp_path / "broken" / "trajectory.h5"
    broken.parent.mkdir()
    shutil.copy(h5, broken)
    shutil.copy(h5.with_suffix(".json"), broken.with_suffix(".json"))
    with h5py.File(broken, "a") as f:
        del f["traj_0/env_states/task"]
    with pytest.raises(EpisodeFileError, match=r"broken/trajectory.h5: traj_0: env_states lacks task/"):
        import_maniskill(broken, tmp_path / "nothing")
    assert not (tmp_path / "nothing").exists()
    # and an episode file written before states were recorded cannot be exported
    old = tmp_path / "old"
    old.mkdir()
    write_episode(old / "episode_000000.mcap", stored.exclude("sim", ("next", "sim")), {"task": TASK})
    with pytest.raises(EpisodeFileError, match=r"old/episode_000000.mcap: holds no /sim/state"):
        export_maniskill(old, tmp_path / "ms_old")
