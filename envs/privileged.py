"""Keeping privileged simulator state away from learners and training data."""

from __future__ import annotations

from tensordict import TensorDictBase

PRIVILEGED_KEY = "privileged"


def strip_privileged(tensordict: TensorDictBase) -> TensorDictBase:
    """A copy-free view of ``tensordict`` without ``("privileged", ...)`` at any level (incl. ``next``)."""
    out = tensordict.exclude(PRIVILEGED_KEY)
    if "next" in out.keys():
        out.set("next", out.get("next").exclude(PRIVILEGED_KEY))
    return out
