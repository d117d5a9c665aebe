"""Checkpoint policies for the collectors: loaded here, with the memory queue they were trained with.

``collectors`` load no models (imports run ``nativemem_rl`` -> ``collectors`` -> ``envs``), so a collection
with a checkpoint policy goes through ``collect`` below: it loads the checkpoint, reads its
``MemorySchedule`` (``MemorySchedule.from_checkpoint``: an explicit ``capacity`` / ``update_every`` /
``pin_first`` that differs from the trained one is an error unless ``override_schedule``) and hands the
collector the policy, its ``MemoryTokens`` and the schedule to record in every episode.
"""

from __future__ import annotations

from ..collectors.collect import CollectConfig, CollectResult
from ..collectors.collect import collect as collect_episodes
from ..collectors.policies import FirstActionOfChunk, is_checkpoint
from ..memory.schedule import MemorySchedule
from ..memory.tokens import MemoryTokens
from ..model.checkpoint import load_checkpoint, weights_sha256


def load_learned(path: str):
    """(policy executing first chunk actions, its memory tokenizer or None, checkpoint meta)."""
    policy, tokenizer, meta = load_checkpoint(path)
    policy.eval()
    return FirstActionOfChunk(policy), tokenizer, meta


def checkpoint_memory(path: str, tokenizer, *, override_schedule: bool = False,
                      **given) -> tuple[MemoryTokens | None, MemorySchedule | None]:
    """The ``MemoryTokens`` a checkpoint runs with (None for a memory-free one) and its schedule.
    ``given``: explicit ``capacity`` / ``update_every`` / ``pin_first`` (None = as trained)."""
    if tokenizer is None:
        flags = sorted(k for k, v in given.items() if v is not None)
        if flags:
            raise ValueError(f"{path} holds no memory tokenizer, so {flags} do not apply to it")
        return None, None
    schedule = MemorySchedule.from_checkpoint(path, override=override_schedule, **given)
    return MemoryTokens.from_schedule(tokenizer.eval(), schedule), schedule


def collect(cfg: CollectConfig, *, capacity: int | None = None, update_every: int | None = None,
            pin_first: bool | None = None, override_schedule: bool = False) -> CollectResult:
    """``collectors.collect.collect`` for any policy; a checkpoint runs with its trained memory schedule."""
    if not is_checkpoint(cfg.policy):
        flags = sorted(k for k, v in dict(capacity=capacity, update_every=update_every, pin_first=pin_first).items()
                       if v is not None)
        if flags:
            raise ValueError(f"policy {cfg.policy!r} has no memory, so {flags} do not apply to it")
        return collect_episodes(cfg)
    learned, tokenizer, meta = load_learned(cfg.policy)
    memory, schedule = checkpoint_memory(cfg.policy, tokenizer, override_schedule=override_schedule,
                                         capacity=capacity, update_every=update_every, pin_first=pin_first)
    # the weights, not only their folder: a resume with other weights at the same path (a re-shipped model) is refused
    behaviour = {"policy_weights": weights_sha256(meta),
                 **({"memory": schedule.to_dict()} if schedule is not None else {})}
    return collect_episodes(cfg, learned=learned, env_transform=memory, behaviour=behaviour)


__all__ = ["collect", "load_learned", "checkpoint_memory"]
