"""Recall co-training: the memory learns to name, in the current view, what it holds (``stage.recall_weight``).

On ObserveAndPickup the tokenizer's memory tokens hold the shown object's kind, yet a stage 2 policy can pick
the matching object at chance: only the few rows where the robot turns to an object ask it to bind the
remembered kind to one of the objects it sees. With this read-out every row of a task whose env class says
what its memory must name (``recalled_column(episode_scene)``: the first of that object's x, y columns in the
task's scene labels) also asks the backbone's outputs at the memory tokens for that object's current xy
(``NativeMemPolicy.recall_objective``), so the binding is trained on every step after the cue. Rows of other
tasks, and of unsuccessful episodes (whose outcome does not say which object was meant), get none (column -1).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

RECALL_COLUMN = ("recall", "column")  # [B] the recalled object's first scene-label column, -1 = none


def recall_rule(task: str):
    """``task``'s env class's ``recalled_column`` (scene labels of an episode [T, K] -> column), or None."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from ..envs import tasks as _tasks  # noqa: F401  (registers the memory tasks with ManiSkill)

    spec = REGISTERED_ENVS.get(task)
    return getattr(spec.cls, "recalled_column", None) if spec is not None else None


def recall_table(dataset) -> torch.Tensor:
    """Per episode of a dataset cache (manifest order), the recalled object's first scene-label column [E];
    -1 where its task names none or the episode failed. Raises if no episode has one."""
    files = dataset.manifest["files"]
    rules = {t: recall_rule(t) for t in {f["task"] for f in files}}
    if not any(rules.values()):
        raise ValueError(f"stage.recall_weight > 0 but no task of {dataset.path} says what its memory must name "
                         f"({', '.join(sorted(rules))}; an env class's recalled_column does)")
    labels = dataset.data.get(("label", "scene"))
    columns = torch.full((len(files),), -1, dtype=torch.long)
    for e, f in enumerate(files):
        rule = rules[f["task"]]
        if rule is not None and f.get("success"):
            columns[e] = rule(torch.as_tensor(labels[f["start"]:f["start"] + f["length"]]))
    if not bool((columns >= 0).any()):
        raise ValueError(f"stage.recall_weight > 0 but {dataset.path} has no successful episode of "
                         f"{', '.join(t for t, r in sorted(rules.items()) if r)}: nothing says which object was meant")
    return columns


def add_recall_columns(batch: TensorDictBase, episodes: torch.Tensor, table: torch.Tensor) -> TensorDictBase:
    """Give each row of ``batch`` (of ``episodes`` [B]) its episode's recalled column, in place."""
    batch.set(RECALL_COLUMN, table[episodes])
    return batch
