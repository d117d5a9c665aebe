"""Keeping privileged simulator state away from learners and training data.

One part of it may reach training data, as a label and never as an input: the **scene labels**,
where the things in the scene are (every privileged field named ``*_pos`` or ``*_xy`` except the
robot's own ``tcp_pos``, which the proprioceptive state already holds). A camera sees them in the
current frame; the recorded progress (``stage``, ``original_pad``, ``order``, ...) is memory and is
never a label. Collection writes them as ``("label", "scene")``; a policy built with
``model.scene_dim`` learns to read them off its views (``stage.scene_weight``), as a pretrained VLA
is co-trained on object localisation. (With ``model.scene_token`` the action reads the policy's own
estimate from its views, never the label.)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

PRIVILEGED_KEY = "privileged"
SCENE_LABEL_KEY = ("label", "scene")
_NOT_SCENE = ("tcp_pos",)


def strip_privileged(tensordict: TensorDictBase) -> TensorDictBase:
    """A copy-free view of ``tensordict`` without ``("privileged", ...)`` at any level (incl. ``next``)."""
    out = tensordict.exclude(PRIVILEGED_KEY)
    if "next" in out.keys():
        out.set("next", out.get("next").exclude(PRIVILEGED_KEY))
    return out


def scene_label_names(privileged: TensorDictBase) -> list[str]:
    """The privileged fields that make up the scene labels, in the order they are concatenated."""
    return sorted(k for k in privileged.keys() if isinstance(k, str) and k.endswith(("_pos", "_xy"))
                  and k not in _NOT_SCENE)


def scene_labels(privileged: TensorDictBase) -> torch.Tensor:
    """``privileged`` [*B] -> float [*B, K]: the scene-label fields, each flattened, concatenated by name."""
    batch = privileged.batch_dims
    parts = [privileged.get(k).float().flatten(batch) for k in scene_label_names(privileged)]
    if not parts:
        return torch.zeros(*privileged.batch_size, 0)
    return torch.cat(parts, -1)


def scene_label_slice(privileged: TensorDictBase, name: str) -> slice:
    """Where field ``name`` sits in ``scene_labels(privileged)`` (e.g. a read-out's block position)."""
    start = 0
    for key in scene_label_names(privileged):
        width = privileged.get(key)[(0,) * privileged.batch_dims].numel()
        if key == name:
            return slice(start, start + width)
        start += width
    raise KeyError(f"{name!r} is not a scene label; the scene labels are {scene_label_names(privileged)}")
