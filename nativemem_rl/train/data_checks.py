"""Checks of a dataset cache against the model a stage trains, and its scene labels."""

from __future__ import annotations

import torch

from ..model.config import NativeMemConfig


def check_data_fits_model(dataset, model: NativeMemConfig, target: str = "action") -> None:
    data = dataset.data
    if target == "expert" and ("expert", "action") not in data.keys(include_nested=True):
        raise ValueError(f"data.target=expert but {dataset.path} has no expert labels: collect with "
                         "--expert-labels (every episode of the folder needs them)")
    for view in model.views:
        key = ("observation", view)
        if key not in data.keys(include_nested=True):
            raise ValueError(f"model.views: dataset {dataset.path} has no {view!r} images")
        side = data.get(key).shape[-1]
        if side != model.image_size:
            raise ValueError(f"model.image_size is {model.image_size} but {dataset.path} has {side}x{side} images")
    state = data.get(("observation", "state")).shape[-1]
    if state != model.state_dim:
        raise ValueError(f"model.state_dim is {model.state_dim} but {dataset.path} has state size {state}")
    action = data.get("action").shape[-1]
    if action != model.action_dim:
        raise ValueError(f"model.action_dim is {model.action_dim} but {dataset.path} has action size {action}")


def scene_labels_of(dataset, scene_weight: float) -> torch.Tensor | None:
    """The cache's ("label", "scene") rows [N, K] when the stage trains the scene read-out, else None."""
    if not scene_weight:
        return None
    key = ("label", "scene")
    if key not in dataset.data.keys(include_nested=True):
        raise ValueError(f"stage.scene_weight={scene_weight} but {dataset.path} has no scene labels {key!r}: its "
                         "episodes were collected before collection recorded them (or not by every episode); "
                         "collect them again")
    return dataset.data.get(key)[:].float()


def scene_statistics(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-label mean and std over the rows, NaN (a task without that label) skipped."""
    mean = labels.nanmean(0)
    return mean, (labels - mean).square().nanmean(0).sqrt()


__all__ = ["check_data_fits_model", "scene_labels_of", "scene_statistics"]
