"""ManiSkill's "minimal" camera shader without its BRDF look-up table, for the software renderer.

SAPIEN's minimal shader pack samples a BRDF look-up table for the specular part
of image-based lighting, and SAPIEN renders that table the first time a process
takes a picture. On lavapipe this costs about 5 s of CPU per process (every
``ParallelEnv`` and collector worker pays it), while a picture afterwards takes
milliseconds. The table multiplies the environment map's colour, and our scenes
set no environment map (checked in ``ManiSkillEnv`` and by
``tests/test_camera_shader.py``, which compares frames bit for bit), so that
term is zero either way and the table changes no pixel.

``lut_free_shader_config`` copies the installed SAPIEN's own minimal pack, once,
into a cache and rewrites the table's lines there; the copy is keyed by the
source files' checksums, so another SAPIEN version gets its own copy. Where the
lines are not found (a SAPIEN whose shader changed), it warns and keeps the
stock pack: the first picture is then slow again, not wrong.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import sapien
from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS, ShaderConfig

from .lite_meshes import cache_root as mesh_cache_root
from .rendering import use_lut_free_shader

STOCK_PACK = "minimal"
PACK_NAME = "minimal_no_brdf_lut"
# file -> (line in SAPIEN's minimal pack, its replacement)
REWRITES = {
    "gbuffer.frag": [
        ("layout(set = 3, binding = 8) uniform sampler2D samplerBRDFLUT;\n", ""),
        ("  vec2 envBRDF = texture(samplerBRDFLUT, vec2(roughness, dotNV)).xy;\n",
         "  vec2 envBRDF = vec2(0.0);  // no environment map: the specular IBL term is zero\n"),
    ],
    "composite0.frag": [
        ("layout(set = 2, binding = 8) uniform sampler2D samplerBRDFLUT;\n", ""),
    ],
}
# What ManiSkill's set_shader_pack sets for the stock minimal pack and not for a pack given by path.
PICTURE_FORMATS = {"Color": "r8g8b8a8unorm", "ColorRaw": "r8g8b8a8unorm",
                   "PositionSegmentation": "r16g16b16a16sint"}


def sapien_shader_root() -> Path:
    """SAPIEN's shader folder: one folder per pack, and ``common`` that the packs include."""
    return Path(sapien.__file__).parent / "vulkan_shader"


def _pack_key(source: Path) -> str:
    digest = hashlib.sha256()
    for folder in (source / STOCK_PACK, source / "common"):
        for path in sorted(folder.iterdir()):
            digest.update(path.name.encode() + path.read_bytes())
    digest.update(repr(REWRITES).encode())
    return digest.hexdigest()[:16]


def _rewrite(text: str, rewrites, path: Path) -> str:
    for old, new in rewrites:
        if text.count(old) != 1:
            raise LookupError(f"{path}: expected the line {old.strip()!r} once, found it {text.count(old)} times")
        text = text.replace(old, new)
    return text


def lut_free_pack(source: Path | None = None, root: Path | None = None) -> Path:
    """Folder of the rewritten pack, built on first use beside a copy of SAPIEN's ``common``, under
    ``camera_shaders`` next to the decimated-mesh cache (``lite_meshes.cache_root``) unless ``root`` is given.

    Raises ``LookupError`` naming the shader file when SAPIEN's pack is not the one the
    rewrite was written for.
    """
    source = Path(source) if source is not None else sapien_shader_root()
    root = Path(root) if root is not None else mesh_cache_root().parent / "camera_shaders"
    entry = root / _pack_key(source)
    pack = entry / PACK_NAME
    if pack.is_dir():
        return pack
    root.mkdir(parents=True, exist_ok=True)
    # Several env workers may build it at once: each builds its own folder and renames it.
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{entry.name}."))
    try:
        shutil.copytree(source / "common", tmp / "common")
        shutil.copytree(source / STOCK_PACK, tmp / PACK_NAME)
        for name, rewrites in REWRITES.items():
            path = tmp / PACK_NAME / name
            path.write_text(_rewrite(path.read_text(), rewrites, source / STOCK_PACK / name))
        tmp.chmod(0o755)
        os.replace(tmp, entry)
    except OSError:
        if not pack.is_dir():  # not another worker's finished copy
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return pack


def lut_free_shader_config(source: Path | None = None, root: Path | None = None) -> ShaderConfig:
    """ManiSkill's minimal ``ShaderConfig`` on the LUT-free pack; the stock one, with a warning,
    where SAPIEN's pack cannot be rewritten. Sets the pack's picture formats, as ManiSkill does
    for the stock pack."""
    stock = PREBUILT_SHADER_CONFIGS[STOCK_PACK]
    try:
        pack = lut_free_pack(source, root)
    except LookupError as err:
        warnings.warn(f"keeping SAPIEN's stock {STOCK_PACK!r} camera shader (its first picture takes "
                      f"seconds on the software renderer): {err}", stacklevel=2)
        return stock
    for name, fmt in PICTURE_FORMATS.items():
        sapien.render.set_picture_format(name, fmt)
    return ShaderConfig(shader_pack=str(pack), texture_names=stock.texture_names,
                        texture_transforms=stock.texture_transforms)


def camera_sensor_configs(image_size: int, render_backend: str) -> dict:
    """ManiSkill ``sensor_configs`` of the task cameras: square ``image_size`` pictures and, on the software
    renderer (``rendering.use_lut_free_shader``), the shader without the BRDF table."""
    configs = dict(width=image_size, height=image_size)
    if use_lut_free_shader(render_backend):
        configs["shader_config"] = lut_free_shader_config()
    return configs


def uses_lut_free_pack(sensor_configs: dict) -> bool:
    """Whether ``camera_sensor_configs`` gave the rewritten pack (not the stock one it falls back to)."""
    config = sensor_configs.get("shader_config")
    return config is not None and Path(config.shader_pack).name == PACK_NAME
