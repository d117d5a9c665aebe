"""Memory tasks (ManiSkill3 ``register_env``) and the standard pretraining tasks."""

from .common import MemoryTaskEnv
from .put_back_block import PutBackBlockEnv
from .click_buttons import ClickButtonsEnv
from .click_buttons_hard import ClickButtonsHardEnv
from .swap_blocks import SwapBlocksEnv
from .observe_and_pickup import ObserveAndPickupEnv
from .grocery_checkout import GroceryCheckoutEnv
from .standard import STANDARD_TASKS, standard_task_kwargs

MEMORY_TASKS = ("PutBackBlock-v1", "ClickButtons-v1", "ClickButtonsHard-v1", "SwapBlocks-v1",
                "ObserveAndPickup-v1", "GroceryCheckout-v1")
# Held out of stage-1 training mixes by default (the unseen task of the paper).
STAGE1_EXCLUDED = ("GroceryCheckout-v1",)

__all__ = ["MemoryTaskEnv", "PutBackBlockEnv", "ClickButtonsEnv", "ClickButtonsHardEnv", "SwapBlocksEnv",
           "ObserveAndPickupEnv", "GroceryCheckoutEnv", "MEMORY_TASKS", "STAGE1_EXCLUDED", "STANDARD_TASKS",
           "standard_task_kwargs"]
