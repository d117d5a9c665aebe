"""Memory tasks (ManiSkill3 ``register_env``) and the standard pretraining tasks."""

from .common import MemoryTaskEnv
from .put_back_block import PutBackBlockEnv
from .click_buttons import ClickButtonsEnv
from .standard import STANDARD_TASKS, standard_task_kwargs

MEMORY_TASKS = ("PutBackBlock-v1", "ClickButtons-v1")

__all__ = ["MemoryTaskEnv", "PutBackBlockEnv", "ClickButtonsEnv", "MEMORY_TASKS",
           "STANDARD_TASKS", "standard_task_kwargs"]
