"""Reset seeds: episode ``i`` of a collection started with ``seed`` is reset with one seed, wherever it runs."""

from __future__ import annotations

SEED_STRIDE = 1_000_003
MAX_RESET_SEED = 2**32 - 1  # numpy's RandomState, which ManiSkill seeds with it, takes no more


def episode_seed(index: int, seed: int = 0) -> int:
    """The reset seed of episode ``index`` of a collection started with ``seed``."""
    value = seed * SEED_STRIDE + index
    if not 0 <= index <= MAX_RESET_SEED:
        raise ValueError(f"episode {index}: episode indices run 0..2**32-1 (each gets its own reset seed); "
                         f"collect at most {MAX_RESET_SEED + 1} episodes")
    if not 0 <= seed <= (MAX_RESET_SEED - index) // SEED_STRIDE:
        raise ValueError(f"seed {seed}, episode {index}: reset seed {value} is outside 0..2**32-1; "
                         f"use a collection seed <= {(MAX_RESET_SEED - index) // SEED_STRIDE}")
    return value


def reset_seed(index: int, seed: int = 0, reset_seed_base: int | None = None) -> int:
    """The seed episode ``index`` is reset with: ``episode_seed(index, seed)``, or ``reset_seed_base + index`` where
    a benchmark fixes its own (a suite's evaluation seeds). The env resets with it and every record names it."""
    if reset_seed_base is None:
        return episode_seed(index, seed)
    value = int(reset_seed_base) + index
    if not 0 <= value <= MAX_RESET_SEED:
        raise ValueError(f"episode {index}: reset seed {reset_seed_base} + {index} is outside 0..2**32-1")
    return value
