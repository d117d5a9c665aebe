"""Grounding co-training: the VLA learns to find the object a phrase names (``stage.grounding_weight``).

A pretrained VLA arrives knowing what "the red button" looks like; the base trained here does not, and on
ClickButtons it acts the same whatever order its instruction names (``nativemem diag instruction``). As a
pretrained VLA is co-trained on grounding data, each training row of a task that names its objects (an env
class's ``SCENE_REFERENTS``: phrase -> the first of the object's x, y columns in the task's scene labels)
also gets one phrase of its task, drawn at random, and the policy reads that object's xy off the backbone's
outputs at the phrase's words (``NativeMemPolicy.grounding_objective``): the words then have to find the
object in the views. Rows of other tasks get none (column -1).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from ..model.language import Vocabulary

GROUNDING_TOKENS = ("grounding", "tokens")  # [B, max_words] the phrase's word ids
GROUNDING_COLUMN = ("grounding", "column")  # [B] the object's first scene-label column, -1 = no phrase


def task_referents(task: str) -> dict[str, int]:
    """The phrases naming ``task``'s objects -> their first scene-label column (none for most tasks)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from ..envs import tasks as _tasks  # noqa: F401  (registers the memory tasks with ManiSkill)

    spec = REGISTERED_ENVS.get(task)
    return dict(getattr(spec.cls, "SCENE_REFERENTS", {})) if spec is not None else {}


def referent_table(manifest: dict, vocabulary: Vocabulary, max_words: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per episode of a cache's manifest, the phrases of its task: (word ids [E, R, max_words], first column
    [E, R], -1 where an episode's task has fewer than R phrases). Raises if no task of the cache has any."""
    tasks = sorted({f["task"] for f in manifest["files"]})
    referents = {t: task_referents(t) for t in tasks}
    if not any(referents.values()):
        raise ValueError(f"stage.grounding_weight > 0 but no task of the data names its objects ({', '.join(tasks)}; "
                         "an env class's SCENE_REFERENTS lists them)")
    most = max(len(r) for r in referents.values())
    tokens = torch.zeros(len(manifest["files"]), most, max_words, dtype=torch.long)
    columns = torch.full((len(manifest["files"]), most), -1, dtype=torch.long)
    for e, f in enumerate(manifest["files"]):
        phrases = referents[f["task"]]
        if phrases:
            tokens[e, :len(phrases)] = vocabulary.encode_batch(list(phrases), max_words)
            columns[e, :len(phrases)] = torch.tensor(list(phrases.values()))
    return tokens, columns


def add_grounding_queries(batch: TensorDictBase, episodes: torch.Tensor, table: tuple[torch.Tensor, torch.Tensor],
                          generator: torch.Generator | None = None) -> TensorDictBase:
    """Give each row of ``batch`` (of ``episodes`` [B]) one phrase of its task, drawn uniformly, in place."""
    tokens, columns = table
    count = (columns[episodes] >= 0).sum(1)
    pick = (torch.rand(len(episodes), generator=generator) * count.clamp_min(1)).long()
    batch.set(GROUNDING_TOKENS, tokens[episodes, pick])
    batch.set(GROUNDING_COLUMN, torch.where(count > 0, columns[episodes, pick], -1))
    return batch
