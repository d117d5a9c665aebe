"""NativeMEM: memory-augmented VLA policies on TorchRL, with ManiSkill3 memory tasks.

Sub-packages, imported in one direction (``cli`` -> ``tools`` -> ``baselines`` -> ``eval`` -> ``train`` ->
``memory`` and ``model``; any of them may use ``collectors`` -> ``envs``):

- ``model``: ``NativeMemConfig``, ``NativeMemPolicy``, ``MemoryTokenizer``, checkpoints
- ``memory``: ``MemorySchedule`` and the ``MemoryTokens`` env transform
- ``train``: the stage losses (``ActionLoss``, ``Stage1MemoryLoss``, ``Stage2FinetuneLoss``) and the trainer
- ``eval``: rollouts, evaluation, DAgger, experiments, the pipeline
- ``baselines``, ``tools``, ``cli``; ``collectors`` (demonstrations, dataset) and ``envs`` (the tasks)

The names below are loaded on first use, so ``import nativemem_rl`` imports no torch.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "NativeMemConfig": "nativemem_rl.model.config",
    "NativeMemPolicy": "nativemem_rl.model.policy",
    "MemoryTokenizer": "nativemem_rl.model.memory_tokenizer",
    "MemorySchedule": "nativemem_rl.memory.schedule",
    "MemoryTokens": "nativemem_rl.memory.tokens",
    "ActionLoss": "nativemem_rl.train.losses",  # stage 0
    "Stage1MemoryLoss": "nativemem_rl.train.losses",
    "Stage2FinetuneLoss": "nativemem_rl.train.losses",
    "make_env": "nativemem_rl.envs.factory",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'nativemem_rl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
