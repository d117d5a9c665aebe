"""Closed-loop scripted experts reading privileged state."""

from .base import ScriptedExpert
from .click_buttons import ClickButtonsExpert
from .click_buttons_hard import ClickButtonsHardExpert
from .swap_blocks import SwapBlocksExpert
from .observe_and_pickup import ObserveAndPickupExpert
from .grocery_checkout import GroceryCheckoutExpert
from .put_back_block import PutBackBlockExpert
from .standard import PickCubeExpert, PushCubeExpert, StackCubeExpert

EXPERTS = {
    "PutBackBlock-v1": PutBackBlockExpert,
    "ClickButtons-v1": ClickButtonsExpert,
    "ClickButtonsHard-v1": ClickButtonsHardExpert,
    "SwapBlocks-v1": SwapBlocksExpert,
    "ObserveAndPickup-v1": ObserveAndPickupExpert,
    "GroceryCheckout-v1": GroceryCheckoutExpert,
    "PickCube-v1": PickCubeExpert,
    "PushCube-v1": PushCubeExpert,
    "StackCube-v1": StackCubeExpert,
}


def make_expert(task: str, *, memory_free: bool = False, seed: int = 0) -> ScriptedExpert:
    """The scripted expert of ``task`` as a TensorDict policy writing ``"action"``.

    ``memory_free=True``: the same expert denied the task's recorded progress
    (the proof that a task needs memory; see ``ScriptedExpert``).
    """
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for task {task!r}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[task](memory_free=memory_free, seed=seed)


__all__ = ["ScriptedExpert", "make_expert", "EXPERTS"]
