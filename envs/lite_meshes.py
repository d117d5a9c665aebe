"""Decimated visual meshes for the software renderer, and the Panda that wears them.

Mesa's lavapipe rasterises on the CPU, so its cost grows with triangle count:
the Panda's visual meshes hold about 135k triangles on the arm and 425k on the
wrist camera's RealSense housing (``d415.stl``), which makes each 64x64 camera
cost tens of milliseconds. ``lite_urdf`` writes, once, a copy of a robot URDF
whose *visual* meshes are simplified with quadric decimation
(fast-simplification) and whose *collision* geometry and SRDF are the original
files, so physics is unchanged; the result is cached on disk, keyed by the
source files' checksums and the decimation ratio.

``PandaWristCamLite`` takes the place of ManiSkill's ``panda_wristcam`` and
loads that copy when ``rendering.use_lite_meshes`` says so (the software
renderer), the original URDF otherwise (ManiSkill's CUDA renderer, no renderer).
Importing this module registers it; ``maniskill_env`` does, before any env loads a robot.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from mani_skill.agents.registration import REGISTERED_AGENTS, AgentSpec
from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

from .rendering import use_lite_meshes  # the one place that decides

CACHE_ENV = "NATIVEMEM_MESH_CACHE"
# Fraction of each visual mesh's triangles kept (1.0 = no decimation).
DECIMATION_RATIO = 0.15
# Meshes this small are copied as they are (link6's coloured stickers have 16 triangles).
MIN_FACES = 500
# And none keeps more than this: the RealSense housing is a rounded box of 425k triangles.
MAX_FACES = 3000
# Vertices closer than 10**-WELD_DIGITS m are merged before decimating (1 mm: under a pixel
# at 64x64, and at 512x512 too).
WELD_DIGITS = 3
# Normals are smooth across edges flatter than this and split at sharper ones.
CREASE_DEGREES = 30
# Bump when the decimation procedure changes, so old cache entries are not reused.
_CACHE_VERSION = 2


def cache_root() -> Path:
    """Where decimated assets live: ``$NATIVEMEM_MESH_CACHE`` or ``~/.cache/nativemem_rl/lite_meshes``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "nativemem_rl" / "lite_meshes"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    # Several ParallelEnv workers may build the same entry at once: each writes
    # its own temporary file and renames it, so a reader never sees half a file.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _ratio_tag(ratio: float) -> str:
    """The decimation settings in a cache key."""
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"decimation ratio must be in (0, 1], got {ratio}")
    return f"r{ratio:.4g}-f{MIN_FACES}-{MAX_FACES}-w{WELD_DIGITS}-c{CREASE_DEGREES}-v{_CACHE_VERSION}"


def _decimate(mesh, ratio: float):
    """A trimesh with about ``ratio`` of ``mesh``'s triangles, normals split at creases."""
    import fast_simplification
    import trimesh

    if len(mesh.faces) <= MIN_FACES:
        return mesh
    # Weld by position on a 1 mm grid, so seams of split normals and the loose
    # parts CAD exports are made of (the RealSense housing has over a thousand)
    # do not act as borders that keep the simplifier from reaching its target.
    welded = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    welded.merge_vertices(digits_vertex=WELD_DIGITS)
    welded.update_faces(welded.nondegenerate_faces())
    target = min(MAX_FACES, max(MIN_FACES, int(round(ratio * len(welded.faces)))))
    points, faces = fast_simplification.simplify(
        np.asarray(welded.vertices, dtype=np.float32), np.asarray(welded.faces),
        target_reduction=1.0 - target / len(welded.faces))
    out = trimesh.Trimesh(points, faces, process=True)
    # CAD shells: smooth within a surface, sharp at edges, like the originals.
    shaded = trimesh.graph.smooth_shade(out, angle=np.radians(CREASE_DEGREES))
    shaded.metadata.clear()  # bookkeeping of the split, not needed in the file
    return shaded


def decimated_mesh(src: str | os.PathLike, ratio: float = DECIMATION_RATIO, root: Path | None = None) -> Path:
    """Path of the cached decimated copy of visual mesh ``src`` (built on first use; ``src`` if already small).

    glTF files keep their scene graph (node transforms) and PBR materials; STL
    files stay STL, so a material given in the URDF still applies.
    """
    import trimesh

    src = Path(src)
    root = Path(root) if root is not None else cache_root()
    out = root / "meshes" / f"{src.stem}-{_sha256(src)[:16]}-{_ratio_tag(ratio)}{src.suffix}"
    if out.is_file():
        return out
    loaded = trimesh.load(src, force=None)
    geoms = loaded.geometry.values() if isinstance(loaded, trimesh.Scene) else [loaded]
    if all(len(g.faces) <= MIN_FACES for g in geoms):
        return src  # nothing to gain (the fingers)
    if isinstance(loaded, trimesh.Scene):
        for name, geom in list(loaded.geometry.items()):
            material = getattr(geom.visual, "material", None)
            if getattr(material, "baseColorTexture", None) is not None:
                continue  # decimation would lose the UV map; the Panda has no textures
            lite = _decimate(geom, ratio)
            if lite is not geom and material is not None:
                lite.visual = trimesh.visual.TextureVisuals(material=material)
            loaded.geometry[name] = lite
        # Without explicit normals the loader would invent its own shading.
        data = trimesh.exchange.gltf.export_glb(loaded, include_normals=True)
    else:
        data = _decimate(loaded, ratio).export(file_type=src.suffix.lstrip(".").lower())
    _atomic_write(out, data)
    return out


_MESH = re.compile(r'(<(visual|collision)\b[^>]*>.*?</\2>)', re.S)
_FILENAME = re.compile(r'filename="([^"]+)"')


def lite_urdf(src: str | os.PathLike, ratio: float = DECIMATION_RATIO, root: Path | None = None) -> Path:
    """Path of a cached copy of URDF ``src`` with decimated visual meshes.

    Every mesh path in the copy is absolute: visual meshes point into the
    cache, collision meshes (and their precomputed ``.convex.stl``) at the
    original files. The SRDF (disabled collision pairs) is copied beside it
    under the same stem, where ManiSkill's loader looks for it. The cache key
    covers the URDF, SRDF and visual mesh checksums and the ratio.
    """
    src = Path(src).resolve()
    root = Path(root) if root is not None else cache_root()
    text = src.read_text()
    srdf = src.with_suffix(".srdf")
    visual_files = sorted({m for block, kind in _MESH.findall(text) if kind == "visual"
                           for m in _FILENAME.findall(block)})
    key = hashlib.sha256()
    for part in [src, *([srdf] if srdf.is_file() else []), *(src.parent / f for f in visual_files)]:
        key.update(_sha256(part).encode())
    key.update(_ratio_tag(ratio).encode())
    out = root / "robots" / f"{src.stem}-{key.hexdigest()[:16]}" / f"{src.stem}_lite.urdf"
    if out.is_file():
        return out

    def rewrite(match: re.Match) -> str:
        block, kind = match.group(1), match.group(2)

        def path(m: re.Match) -> str:
            original = src.parent / m.group(1)
            new = decimated_mesh(original, ratio, root) if kind == "visual" else original
            return f'filename="{new}"'

        return _FILENAME.sub(path, block)

    lite_text = _MESH.sub(rewrite, text)
    if srdf.is_file():
        _atomic_write(out.with_suffix(".srdf"), srdf.read_bytes())
    _atomic_write(out, lite_text.encode())
    return out


def visual_triangles(urdf: str | os.PathLike) -> int:
    """Triangles in all visual meshes a URDF references (for tests and benchmarks)."""
    import trimesh

    urdf = Path(urdf)
    text = urdf.read_text()
    total = 0
    for block, kind in _MESH.findall(text):
        if kind != "visual":
            continue
        for name in _FILENAME.findall(block):
            loaded = trimesh.load(urdf.parent / name, force="mesh")
            total += len(loaded.faces)
    return total


class PandaWristCamLite(PandaWristCam):
    """ManiSkill's ``panda_wristcam``, wearing decimated visual meshes where the renderer asks for them.

    It keeps the uid ``panda_wristcam``: ManiSkill compares that string in many
    places (``TableSceneBuilder`` sets the rest pose by it, tasks pick their
    configs by it), so a robot under a new uid would start elsewhere. Links,
    joints, collision shapes, controllers and cameras are ManiSkill's own.
    """

    source_urdf_path = PandaWristCam.urdf_path
    decimation_ratio = DECIMATION_RATIO

    def _load_articulation(self, initial_pose=None):
        self.lite_meshes = use_lite_meshes(self.scene.backend.render_device)
        self.urdf_path = str(lite_urdf(self.source_urdf_path, self.decimation_ratio)) if self.lite_meshes \
            else self.source_urdf_path
        super()._load_articulation(initial_pose)


# In the registry in place of ManiSkill's own class (register_agent(override=True)
# would do the same but warn in every process that imports this package).
REGISTERED_AGENTS[PandaWristCamLite.uid] = AgentSpec(
    agent_cls=PandaWristCamLite, asset_download_ids=REGISTERED_AGENTS[PandaWristCam.uid].asset_download_ids)
