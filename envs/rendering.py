"""Choosing ManiSkill's simulation and render backends on any machine."""

from __future__ import annotations

import os

import torch

LITE_MESHES_ENV = "NATIVEMEM_LITE_MESHES"
LUT_FREE_SHADER_ENV = "NATIVEMEM_LUT_FREE_SHADER"
SOFTWARE_RENDER_BACKENDS = ("cpu", "sapien_cpu")

RENDERER_HINT = (
    "install Mesa's Vulkan software renderer, lavapipe >= 24.3 (Debian: apt-get install "
    "mesa-vulkan-drivers libvulkan1; on Debian 12 from bookworm-backports, which "
    "scripts/bootstrap.sh does). obs_mode='state' needs it too: SAPIEN 3.0's URDF loader "
    "creates render materials for the robot even when nothing is rendered"
)


class NoRenderDeviceError(RuntimeError):
    pass


def resolve_sim_backend(sim_backend: str) -> str:
    if sim_backend == "auto":
        return "physx_cuda" if torch.cuda.is_available() else "physx_cpu"
    return sim_backend


def resolve_render_backend(render_backend: str, obs_mode: str) -> str:
    """Render backend string for ManiSkill; 'auto' = its GPU renderer with CUDA, else lavapipe.

    ManiSkill 3.0.1 parses the render string with ``split(":")``, so a SAPIEN alias
    such as ``pci:0000:00:00.0`` cannot pass through it. We hand it SAPIEN's
    ``"cpu"`` device instead: ManiSkill turns it into ``sapien.Device("cpu")``, and
    SAPIEN renders on that device through the CPU-type Vulkan driver (lavapipe).
    This is the one place that choice is made.
    """
    check_vulkan_device()  # SAPIEN needs a Vulkan device to even load a robot
    if obs_mode == "state":
        return "none"
    if render_backend == "auto":
        render_backend = "sapien_cuda" if torch.cuda.is_available() else "cpu"
    return render_backend


def use_lite_meshes(render_device) -> bool:
    """Whether robots load decimated visual meshes (``lite_meshes``, which asks this): on the software
    renderer only, where rasterising ~560k triangles per camera is most of a step.
    Same physics either way. ``NATIVEMEM_LITE_MESHES=0`` turns them off.
    This is the one place that choice is made.
    """
    if os.environ.get(LITE_MESHES_ENV, "1") == "0":
        return False
    return render_device is not None and render_device.is_cpu()


def use_lut_free_shader(render_backend: str) -> bool:
    """Whether cameras use ``camera_shader``'s minimal pack without the BRDF look-up table:
    on the software renderer only, where SAPIEN spends seconds rendering that table in
    every process. Same pixels while no environment map is set. ``NATIVEMEM_LUT_FREE_SHADER=0``
    turns it off. This is the one place that choice is made.
    """
    if os.environ.get(LUT_FREE_SHADER_ENV, "1") == "0":
        return False
    return render_backend in SOFTWARE_RENDER_BACKENDS


def check_vulkan_device() -> None:
    import sapien

    try:
        sapien.render.get_device_summary()
    except RuntimeError as err:
        raise NoRenderDeviceError(f"SAPIEN found no Vulkan rendering device ({err}): {RENDERER_HINT}") from err
