"""ManiSkill3 memory tasks, scripted experts and the TorchRL env factory."""

from .experts import make_expert
from .factory import make_env
from .maniskill_env import VIEWS, ManiSkillEnv, registered_tasks
from .privileged import SCENE_LABEL_KEY, scene_labels, strip_privileged
from .rendering import NoRenderDeviceError
from .sb3 import make_sb3_vec_env
from .tasks import MEMORY_TASKS, STANDARD_TASKS

__all__ = ["make_env", "make_expert", "strip_privileged", "scene_labels", "SCENE_LABEL_KEY", "ManiSkillEnv", "VIEWS", "MEMORY_TASKS",
           "STANDARD_TASKS", "registered_tasks", "NoRenderDeviceError", "make_sb3_vec_env"]
