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
