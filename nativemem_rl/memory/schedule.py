"""``MemorySchedule``: how a NativeMEM policy's memory queue is filled, as one record.

=============  =========================================================================
field          meaning
=============  =========================================================================
capacity       memory slots L (slot 0 = first frame unless ``pin_first`` is off); >= 2
update_every   control steps between memory updates (the memory rate)
pin_first      slot 0 keeps the episode's first frame (False: the last L updates only)
image_keys     the camera keys tokenized, in token order; () = the model's views,
               ``("observation", view)`` each
=============  =========================================================================

A policy must run with the schedule it was trained with, so the schedule is the
``memory`` section of the train config (hence of every checkpoint's
``train_config``), and every consumer (collection with a checkpoint, DAgger, the
periodic and the standalone evaluation, the token cache) reads it through
``MemorySchedule.from_checkpoint``. A value given explicitly there (a flag) must
equal the checkpoint's, else it is an error naming both; ``override=True`` (the
``--override-schedule`` flag) runs the checkpoint deliberately with another
schedule, for experiments on the memory rate or size, and the outputs record the
schedule that ran.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

# Keys the schedule had before it was one record -> their names now. A train YAML or override that still uses
# one is an error naming the new key; a checkpoint written before is read through ``upgrade_train_config``.
RENAMED = {"data.memory_every": "memory.update_every", "data.capacity": "memory.capacity",
           "data.pin_first": "memory.pin_first"}


@dataclass
class MemorySchedule:
    capacity: int = 16
    update_every: int = 4
    pin_first: bool = True
    image_keys: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self):
        self.image_keys = tuple(tuple(k) if isinstance(k, (list, tuple)) else (k,) for k in self.image_keys)
        problems = [f"{name} must be an integer, got {getattr(self, name)!r}" for name in ("capacity", "update_every")
                    if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int)]
        if not problems:
            if self.capacity < 2:
                problems.append(f"capacity must be >= 2 (first frame + ring), got {self.capacity}")
            if self.update_every < 1:
                problems.append(f"update_every must be >= 1, got {self.update_every}")
        if not isinstance(self.pin_first, bool):
            problems.append(f"pin_first must be true or false, got {self.pin_first!r}")
        if problems:
            raise ValueError("; ".join(problems))

    def to_dict(self) -> dict:
        """JSON-ready (the image keys as lists)."""
        return {**dataclasses.asdict(self), "image_keys": [list(k) for k in self.image_keys]}

    def resolved(self, views) -> "MemorySchedule":
        """With concrete image keys for a model of ``views``; explicit keys that are not its views are an error."""
        wanted = tuple(("observation", v) for v in views)
        if self.image_keys and self.image_keys != wanted:
            raise ValueError(f"memory.image_keys {[list(k) for k in self.image_keys]} are not the model's views "
                             f"{[list(k) for k in wanted]}")
        return dataclasses.replace(self, image_keys=wanted)

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path | dict, *, override: bool = False,
                        **given) -> "MemorySchedule":
        """The schedule a checkpoint (folder, or its ``config.json`` contents) was trained with.

        ``given``: explicit values (``capacity=``, ``update_every=``, ``pin_first=``; None = not given).
        One that differs from the checkpoint's is a ``ValueError`` naming both values, unless ``override``.
        A checkpoint with no ``train_config`` (saved outside the trainer) has the defaults, which
        ``given`` may set freely. Checkpoints from before the ``memory`` section (``data.memory_every``,
        ``data.capacity``, ``data.pin_first``) read the same."""
        meta, source = _meta(checkpoint)
        train_config = meta.get("extra", {}).get("train_config")
        given = {k: v for k, v in given.items() if v is not None}
        unknown = sorted(set(given) - {"capacity", "update_every", "pin_first"})
        if unknown:
            raise TypeError(f"MemorySchedule.from_checkpoint: unknown schedule field(s) {unknown}")
        if not train_config:
            recorded = cls(**given)
        else:
            recorded = cls(**upgrade_train_config(train_config).get("memory", {}))
            clashes = {k: (v, getattr(recorded, k)) for k, v in given.items() if v != getattr(recorded, k)}
            if clashes and not override:
                found = ", ".join(f"{k}={v!r} but the checkpoint was trained with {k}={own!r}"
                                  for k, (v, own) in clashes.items())
                raise ValueError(f"memory schedule: {found} ({source}); leave the flag out, give the trained "
                                 "value, or pass --override-schedule to run it with another schedule on purpose")
            recorded = dataclasses.replace(recorded, **given)
        return recorded.resolved(meta.get("model", {}).get("views", ("image", "wrist_image")))


def upgrade_train_config(train_config: dict) -> dict:
    """A saved train config with the schedule under its old ``data.`` keys -> with a ``memory`` section."""
    data = dict(train_config.get("data") or {})
    old = {new.split(".")[1]: data.pop(key.split(".")[1]) for key, new in RENAMED.items()
           if key.split(".")[1] in data}
    if not old:
        return train_config
    return {**train_config, "data": data, "memory": {**old, **(train_config.get("memory") or {})}}


def renamed_key_error(section: str, keys) -> str | None:
    """'data.memory_every is now memory.update_every' for the old keys among ``keys`` of ``section``, or None."""
    found = [(f"{section}.{k}", RENAMED[f"{section}.{k}"]) for k in keys if f"{section}.{k}" in RENAMED]
    if not found:
        return None
    return "; ".join(f"{old} is now {new}" for old, new in found) + " (the memory schedule is the memory: section)"


def _meta(checkpoint) -> tuple[dict, str]:
    if isinstance(checkpoint, dict):
        return checkpoint, "the given checkpoint config"
    path = Path(checkpoint) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{checkpoint} is not a checkpoint (no config.json)")
    try:
        return json.loads(path.read_text()), str(checkpoint)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err


__all__ = ["MemorySchedule", "RENAMED", "upgrade_train_config", "renamed_key_error"]
