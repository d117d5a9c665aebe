"""Decimated visual meshes for the software renderer: cache, triangle count, physics, images."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from nativemem_rl.envs import lite_meshes, make_env, make_expert
from nativemem_rl.envs.lite_meshes import PandaWristCamLite, decimated_mesh, lite_urdf, visual_triangles
from nativemem_rl.envs.rendering import LITE_MESHES_ENV

SRC = Path(PandaWristCamLite.source_urdf_path)
LINK1 = SRC.parent / "franka_description/meshes/visual/link1.glb"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh mesh cache for this module; the envs below build theirs in it too."""
    root = tmp_path_factory.mktemp("mesh_cache")
    before = os.environ.get(lite_meshes.CACHE_ENV)
    os.environ[lite_meshes.CACHE_ENV] = str(root)
    yield root
    if before is None:
        os.environ.pop(lite_meshes.CACHE_ENV)
    else:
        os.environ[lite_meshes.CACHE_ENV] = before


def _snapshot(root: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_cache_is_built_once_and_reused(cache, monkeypatch):
    first = lite_urdf(SRC)
    assert first.is_relative_to(cache) and first.with_suffix(".srdf").is_file()
    files = _snapshot(cache)

    def no_rebuild(*_, **__):
        raise AssertionError("a cached mesh was decimated again")

    monkeypatch.setattr(lite_meshes, "_decimate", no_rebuild)
    assert lite_urdf(SRC) == first
    assert _snapshot(cache) == files


def test_changed_ratio_gives_another_cache_entry(cache):
    coarse, fine = decimated_mesh(LINK1, 0.1), decimated_mesh(LINK1, 0.3)
    assert coarse != fine and coarse.is_file() and fine.is_file()
    assert decimated_mesh(LINK1, 0.1) == coarse
    assert _faces(coarse) < _faces(fine) < _faces(LINK1)


def _faces(path: Path) -> int:
    import trimesh

    return len(trimesh.load(path, force="mesh").faces)


def test_lite_robot_has_far_fewer_visual_triangles(cache):
    original, lite = visual_triangles(SRC), visual_triangles(lite_urdf(SRC))
    assert original > 500_000
    assert lite < original / 10


def _env(lite: bool):
    os.environ[LITE_MESHES_ENV] = "1" if lite else "0"
    try:
        env = make_env("PutBackBlock-v1", obs_mode="rgb", image_size=64, seed=3, render_backend="cpu")
    finally:
        os.environ.pop(LITE_MESHES_ENV)
    assert env.base.agent.lite_meshes is lite
    return env


@pytest.fixture(scope="module")
def envs(cache):
    pair = {"original": _env(False), "lite": _env(True)}
    yield pair
    for env in pair.values():
        env.close()


def _collision_shapes(env) -> list:
    shapes = []
    for link in env.base.agent.robot.links:
        for shape in link._objs[0].collision_shapes:
            pose = shape.local_pose
            geometry = [getattr(shape, "half_size", None), getattr(shape, "scale", None)]
            if hasattr(shape, "vertices"):
                geometry.append(np.asarray(shape.vertices))
            shapes.append((link.name, type(shape).__name__, np.r_[pose.p, pose.q], geometry))
    return shapes


def test_collision_shapes_are_identical(envs):
    original, lite = (_collision_shapes(envs[k]) for k in ("original", "lite"))
    assert len(original) == len(lite) > 10
    for a, b in zip(original, lite):
        assert a[:2] == b[:2]
        np.testing.assert_array_equal(a[2], b[2])
        for x, y in zip(a[3], b[3]):
            np.testing.assert_array_equal(x, y)


def test_same_states_and_nonblank_images_of_the_same_shape(envs):
    tds = {k: env.reset() for k, env in envs.items()}
    experts = {k: make_expert("PutBackBlock-v1", seed=3) for k in envs}
    for _ in range(8):
        tds = {k: step_mdp(envs[k].step(experts[k](tds[k]))) for k in envs}
        torch.testing.assert_close(tds["lite"]["observation", "state"], tds["original"]["observation", "state"],
                                   rtol=0, atol=0)
        for key in tds["lite"]["privileged"].keys():
            assert torch.equal(tds["lite"]["privileged", key], tds["original"]["privileged", key]), key
    for key in [("observation", "image"), ("observation", "wrist_image")]:
        lite, original = tds["lite"][key], tds["original"][key]
        assert lite.shape == original.shape == (1, 3, 64, 64) and lite.dtype == torch.uint8
        assert lite.float().std() > 5, f"{key} looks blank"
        # same scene, only the robot's outline and shading may differ a little
        assert (lite.float() - original.float()).abs().mean() < 3


def test_only_the_software_renderer_gets_lite_meshes(monkeypatch):
    import sapien

    from nativemem_rl.envs.rendering import use_lite_meshes

    class CudaDevice:  # stands in for sapien.Device("cuda"), which needs a GPU
        def is_cpu(self):
            return False

    assert use_lite_meshes(sapien.Device("cpu"))
    assert not use_lite_meshes(CudaDevice())
    assert not use_lite_meshes(None)  # render_backend="none" (obs_mode="state")
    monkeypatch.setenv(LITE_MESHES_ENV, "0")
    assert not use_lite_meshes(sapien.Device("cpu"))
