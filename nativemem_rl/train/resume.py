"""Resuming a run: its newest step checkpoint must come from the same config (up to the step count and
the run section) and the same number of data-parallel ranks."""

from __future__ import annotations

from pathlib import Path

from ..memory.schedule import upgrade_train_config
from ..model.checkpoint import read_meta
from .checkpointing import load_trainer_state
from .config import TrainConfig
from .ddp import Ranks


def _comparable(config: dict) -> dict:
    out = {k: v for k, v in config.items() if k != "run"}
    # more steps, or more patience with non-finite steps, continue the same run
    out["optim"] = {k: v for k, v in out["optim"].items() if k not in ("steps", "max_nonfinite_steps")}
    return out


def first_difference(now: dict, saved: dict, prefix: str = "") -> tuple[str, object, object] | None:
    """(dotted key, saved value, value now) of the first setting in which two nested configs differ."""
    for key in sorted(set(now) | set(saved)):
        x, y = now.get(key), saved.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            found = first_difference(x, y, f"{prefix}{key}.")
            if found:
                return found
        elif x != y:
            return f"{prefix}{key}", y, x
    return None


def comparable_configs(cfg: TrainConfig, saved: dict) -> tuple[dict, dict]:
    """(this run's config, a checkpoint's saved config) as dicts that differ only where the settings do: the
    saved one upgraded and completed with today's defaults, and what training fills in itself (a stage's model
    from its ``stage.init``, ``model.scene_dim`` from the data) taken from the checkpoint."""
    saved, now = TrainConfig.from_dict(upgrade_train_config(saved)).to_dict(), cfg.to_dict()
    if cfg.stage.init:  # a stage started from a checkpoint takes that checkpoint's model
        now["model"] = saved.get("model", {})
    elif not now["model"].get("scene_dim") and cfg.stage.scene_weight:  # sized from the data
        now["model"]["scene_dim"] = saved.get("model", {}).get("scene_dim", 0)
    return now, saved


def resume_state(cfg: TrainConfig, resume_from: Path, ranks: Ranks) -> dict:
    """The trainer state of ``resume_from`` after checking it was written by this config and world size."""
    saved = read_meta(resume_from)["extra"].get("train_config", {})
    now, saved = comparable_configs(cfg, saved) if saved else (cfg.to_dict(), {})
    found = first_difference(_comparable(now), _comparable(saved)) if saved else None
    diff = f"{found[0]} ({found[1]!r} in the checkpoint, {found[2]!r} now)" if found else (
        None if saved else "train_config (missing)")
    if diff:
        raise ValueError(f"cannot resume {resume_from}: its config differs at {diff}; "
                         "use another run.out or run.resume=false")
    state = load_trainer_state(resume_from)
    if state["world_size"] != ranks.world:
        raise ValueError(f"cannot resume {resume_from}: it was written by {state['world_size']} data-parallel "
                         f"rank(s), this run has {ranks.world} (torchrun --nproc_per_node); use the same "
                         "number, another run.out or run.resume=false")
    return state


__all__ = ["resume_state"]
