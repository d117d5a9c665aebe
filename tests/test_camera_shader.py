"""The minimal camera shader without SAPIEN's BRDF look-up table: same frames, built once, safe fallbacks."""

import os
import shutil
from pathlib import Path

import pytest
import torch

from nativemem_rl.envs import MEMORY_TASKS, STANDARD_TASKS, ManiSkillEnv, camera_shader
from nativemem_rl.envs.camera_shader import (PACK_NAME, STOCK_PACK, camera_sensor_configs, lut_free_pack,
                                             lut_free_shader_config, uses_lut_free_pack)
from nativemem_rl.envs.rendering import LUT_FREE_SHADER_ENV, use_lut_free_shader

FRAME_KEYS = (("observation", "image"), ("observation", "wrist_image"))


def _frames(env: ManiSkillEnv, steps: int = 8) -> list[torch.Tensor]:
    """Both cameras' frames at reset and after ``steps`` random actions drawn from a fixed generator."""
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    frames = [td[k].clone() for k in FRAME_KEYS]
    for _ in range(steps):
        td["action"] = torch.rand(env.action_spec.shape, generator=gen) * 2 - 1
        td = env.step(td)["next"]
        frames += [td[k].clone() for k in FRAME_KEYS]
    return frames


@pytest.fixture(scope="module")
def render_device_kept_up():
    """One small stock-shader env open for the module's tests.

    The stock shader computes SAPIEN's BRDF look-up table each time the render device comes up (about 7 s of CPU
    here), and the device goes down with the last env of a process: without an env that outlives each test,
    every task below would pay for the table again. A process that makes its envs one after another, as
    collection does, pays it once; so does this module."""
    previous = os.environ.get(LUT_FREE_SHADER_ENV)
    os.environ[LUT_FREE_SHADER_ENV] = "0"
    try:
        env = ManiSkillEnv("PutBackBlock-v1", image_size=16)
    finally:
        if previous is None:
            del os.environ[LUT_FREE_SHADER_ENV]
        else:
            os.environ[LUT_FREE_SHADER_ENV] = previous
    env.reset()  # renders once: the table is computed here
    yield env
    env.close()


@pytest.mark.parametrize("task", [*MEMORY_TASKS, *STANDARD_TASKS])
def test_the_lut_free_shader_renders_the_frames_of_sapiens_stock_shader(task, monkeypatch, render_device_kept_up):
    lut_free = ManiSkillEnv(task, image_size=64, seed=5)
    monkeypatch.setenv(LUT_FREE_SHADER_ENV, "0")
    stock = ManiSkillEnv(task, image_size=64, seed=5)
    try:
        packs = {env.base._sensors["base_camera"].config.shader_pack for env in (lut_free, stock)}
        assert packs == {str(lut_free_pack()), STOCK_PACK}  # two different shaders are compared
        for a, b in zip(_frames(lut_free), _frames(stock), strict=True):
            assert a.dtype == torch.uint8 and a.float().std() > 0  # a real picture, not a blank one
            assert torch.equal(a, b)
    finally:
        lut_free.close()
        stock.close()


def _mtimes(root: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_the_pack_is_sapiens_minimal_pack_less_the_table_built_once(tmp_path, monkeypatch):
    source = camera_shader.sapien_shader_root()
    pack = lut_free_pack(root=tmp_path)
    assert pack.name == PACK_NAME and pack.is_relative_to(tmp_path)
    for name in camera_shader.REWRITES:
        assert "samplerBRDFLUT" in (source / STOCK_PACK / name).read_text()
        assert "samplerBRDFLUT" not in (pack / name).read_text()
    untouched = {p.name for p in (source / STOCK_PACK).iterdir()} - set(camera_shader.REWRITES)
    assert untouched and all((pack / n).read_bytes() == (source / STOCK_PACK / n).read_bytes() for n in untouched)
    assert {p.name for p in (pack.parent / "common").iterdir()} == {p.name for p in (source / "common").iterdir()}

    files = _mtimes(tmp_path)
    monkeypatch.setattr(camera_shader, "_rewrite", lambda *_: pytest.fail("a cached pack was rewritten again"))
    assert lut_free_pack(root=tmp_path) == pack
    assert _mtimes(tmp_path) == files
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_a_sapien_shader_without_the_expected_line_keeps_the_stock_pack_with_a_warning(tmp_path):
    source = tmp_path / "vulkan_shader"
    for folder in (STOCK_PACK, "common"):
        shutil.copytree(camera_shader.sapien_shader_root() / folder, source / folder)
    changed = source / STOCK_PACK / "gbuffer.frag"
    changed.write_text(changed.read_text().replace("samplerBRDFLUT, vec2(roughness", "samplerLUT, vec2(roughness"))

    with pytest.warns(UserWarning, match=f"{changed}.*expected the line"):
        config = lut_free_shader_config(source=source, root=tmp_path / "cache")
    assert config.shader_pack == STOCK_PACK
    assert not uses_lut_free_pack({"shader_config": config})  # so an environment map is not refused then
    assert not list((tmp_path / "cache").glob(f"*/{PACK_NAME}"))  # nothing half-rewritten is cached


def test_only_the_software_renderer_uses_it_and_the_variable_turns_it_off(monkeypatch):
    assert use_lut_free_shader("cpu") and use_lut_free_shader("sapien_cpu")
    assert not use_lut_free_shader("sapien_cuda") and not use_lut_free_shader("none")
    assert uses_lut_free_pack(camera_sensor_configs(16, "cpu"))
    assert camera_sensor_configs(16, "sapien_cuda") == {"width": 16, "height": 16}  # ManiSkill's own shader
    monkeypatch.setenv(LUT_FREE_SHADER_ENV, "0")
    assert not use_lut_free_shader("cpu")


def test_a_task_that_sets_an_environment_map_is_refused_with_the_way_out(tmp_path, monkeypatch):
    """The one case where the table would change pixels; no task here sets an environment map,
    so one is patched into PutBackBlock's lighting (a real cubemap from six image files)."""
    import numpy as np
    import sapien
    from PIL import Image

    from nativemem_rl.envs.tasks.put_back_block import PutBackBlockEnv

    faces = []
    for face in ("px", "nx", "py", "ny", "pz", "nz"):
        faces.append(str(tmp_path / f"{face}.png"))
        Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(faces[-1])
    load_lighting = PutBackBlockEnv._load_lighting

    def lighting_with_environment_map(self, options):
        load_lighting(self, options)
        for sub_scene in self.scene.sub_scenes:
            sub_scene.render_system.cubemap = sapien.render.RenderCubemap(*faces)

    monkeypatch.setattr(PutBackBlockEnv, "_load_lighting", lighting_with_environment_map)
    with pytest.raises(RuntimeError, match=f"PutBackBlock-v1.*environment map.*{LUT_FREE_SHADER_ENV}=0"):
        ManiSkillEnv("PutBackBlock-v1", image_size=16)
    monkeypatch.setenv(LUT_FREE_SHADER_ENV, "0")
    ManiSkillEnv("PutBackBlock-v1", image_size=16).close()  # the stock shader takes it
