"""Dataclasses from plain dicts (YAML, JSON): unknown keys and wrong types are errors that name the key.

Shared by every config of the project (``CollectConfig`` here, the model and train configs in
``nativemem_rl.model.config``), so it sits in the lowest layer that has configs.
"""

from __future__ import annotations

import dataclasses
import math
import typing


def _check(name: str, hint, value):
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{name}: expected a list, got {type(value).__name__} {value!r}")
        item = typing.get_args(hint)[0]
        for i, v in enumerate(value):
            _check(f"{name}[{i}]", item, v)
        return tuple(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{name}: expected a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        return float(value)
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__} {value!r}")
    if hint in (str, bool) and not isinstance(value, hint):
        raise TypeError(f"{name}: expected {hint.__name__}, got {type(value).__name__} {value!r}")
    return value


def from_dict(cls, values: dict):
    """Build dataclass ``cls`` from a plain dict: unknown keys and wrong types name the key."""
    if not isinstance(values, dict):
        raise TypeError(f"{cls.__name__}: expected a mapping, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise KeyError(f"{cls.__name__}: unknown key(s) {unknown}; known keys are {sorted(known)}")
    return cls(**{k: _check(k, hints[k], v) for k, v in values.items()})


__all__ = ["from_dict"]
