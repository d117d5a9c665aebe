"""Episodes whose camera frames come later: ``nativemem collect --render-later``.

Such a collection runs its envs without cameras (``obs_mode="state"``) and stores everything else, the env
state of every frame (``/sim/state``) included; each file's metadata records the views to render
(``"render_later": ["base", "wrist"]``) and ``env_kwargs.image_size`` their size. ``nativemem dataset render``
(``render.render_dataset``) writes the episodes again with those frames (and without the marker). Until then
the folder is not a training set: ``dataset build`` (and the LeRobot export) refuses it with ``FramesLaterError``
naming the file, which ``--skip-bad`` does not skip (the file is sound; it is the step before rendering).
"""

from __future__ import annotations

from pathlib import Path

from .mcap_episodes import EpisodeFileError

RENDER_LATER = "render_later"  # the metadata key: the views a render is to draw


class FramesLaterError(EpisodeFileError):
    """An episode of a ``--render-later`` collection whose frames are not rendered yet."""


def marker(views) -> dict:
    """The metadata entry of a render-later episode."""
    return {RENDER_LATER: list(views)}


def check_has_frames(path: str | Path, meta: dict) -> None:
    """Refuse a render-later episode that holds no camera frames yet, saying how to render them."""
    if meta.get(RENDER_LATER) and not meta.get("views"):
        folder = Path(path).parent
        raise FramesLaterError(path, f"was collected with --render-later: it holds the env states but no camera "
                                     f"frames yet; render them first (nativemem dataset render {folder} --out "
                                     "NEW_FOLDER) and use NEW_FOLDER")
