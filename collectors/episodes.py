"""Whole-episode rollouts and their summaries."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase


@dataclass
class EpisodeSummary:
    seed: int | None
    success: bool
    failed: bool
    stage: int
    length: int

    def as_dict(self) -> dict:
        return asdict(self)


def run_episode(env: EnvBase, policy, seed: int | None = None) -> TensorDictBase:
    """One episode of a single (batch_size [1] or []) env, stopped at done; time is the last dim."""
    if seed is not None:
        env.set_seed(seed)
    max_steps = getattr(env, "max_episode_steps", 10_000)
    with torch.no_grad():
        return env.rollout(max_steps, policy, break_when_any_done=True)


def summarize(rollout: TensorDictBase, seed: int | None = None) -> EpisodeSummary:
    last = rollout[..., -1].get("next")
    return EpisodeSummary(seed=seed, success=bool(last["success"].any()), failed=bool(last["fail"].any()),
                          stage=int(last["stage"].max()), length=int(rollout.shape[-1]))
