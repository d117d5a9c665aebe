"""Checks made before any simulator starts (the task id, its assets on disk, the view names) or steps (the
values of an action)."""

from __future__ import annotations

from . import tasks as _tasks  # registers the memory tasks with ManiSkill
from .tasks.standard import STANDARD_TASKS


def registered_tasks() -> list[str]:
    from mani_skill.utils.registration import REGISTERED_ENVS

    return sorted(REGISTERED_ENVS)


def registered_max_steps(task: str) -> int:
    from mani_skill.utils.registration import REGISTERED_ENVS

    return REGISTERED_ENVS[task].max_episode_steps or 500


def missing_assets(task: str) -> list[tuple[str, str]]:
    """(asset id, where ManiSkill looks for it) of each asset ``task`` declares and the disk lacks."""
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    missing = []
    for asset_id in REGISTERED_ENVS[task].asset_download_ids or []:
        ids = (assets.expand_data_group_into_individual_data_source_ids(asset_id)
               if asset_id in assets.DATA_GROUPS else [asset_id])
        for source_id in ids:
            if not assets.is_data_source_downloaded(source_id):
                source = assets.DATA_SOURCES[source_id]
                missing.append((source_id, str(source.output_dir / source.target_path)))
    return missing


def check_assets(task: str) -> None:
    """A clear error instead of ManiSkill's interactive download prompt (which would wait on stdin)."""
    missing = missing_assets(task)
    if missing:
        names = " ".join(sorted({a for a, _ in missing}))
        where = "; ".join(f"{a} (expected at {path})" for a, path in missing[:5])
        raise FileNotFoundError(f"task {task!r} needs ManiSkill asset(s) not on disk: {where}. Download them with "
                                f"`.venv/bin/python -m mani_skill.utils.download_asset {names} -y` "
                                "(MS_ASSET_DIR sets where they go)")


def _no_download_prompt(message):
    raise FileNotFoundError(f"{message.split(' Would you like')[0]} Download them with "
                            "`.venv/bin/python -m mani_skill.utils.download_asset <asset id> -y`")


def check_views(views) -> None:
    """A list of view names: a bare string (``views="base"``) would be read as its characters."""
    if isinstance(views, (str, bytes)):
        raise ValueError(f"views={views!r} is a string; give a list of views, e.g. views=[{views!r}]")


def check_task(task: str) -> None:
    known = registered_tasks()
    if task not in known:
        ours = list(_tasks.MEMORY_TASKS) + list(STANDARD_TASKS)
        others = [t for t in known if t not in ours]
        raise ValueError(f"unknown task id {task!r}. Memory and standard tasks: {ours}; "
                         f"other registered ManiSkill3 ids: {others}")


def task_takes_option(task: str, name: str) -> bool:
    """Whether ``task``'s env class takes the constructor option ``name`` (e.g. ClickButtons' ``orders_per_layout``),
    so a command can refuse an option before it starts a simulator or writes anything."""
    import inspect

    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = REGISTERED_ENVS.get(task)
    return spec is not None and name in inspect.signature(spec.cls.__init__).parameters


def nonfinite_action_error(task: str, action) -> ValueError | None:
    """The error of a step whose action (``[B, A]``) holds NaN or inf, naming the env indices and the values;
    None when every value is finite. The one check of a single env and of a ``ParallelEnv`` (made in the
    parent there, before any worker steps)."""
    import torch

    action = action.reshape(-1, action.shape[-1]) if action.ndim else action.reshape(1, 1)
    nonfinite = ~torch.isfinite(action).all(-1)
    if not nonfinite.any():
        return None
    return ValueError(f"{task}: the action of env(s) {nonfinite.nonzero().reshape(-1).tolist()} holds NaN or inf "
                      f"values: {action[nonfinite].tolist()} (make_env(..., nonfinite_action='clamp') replaces them "
                      "and flags the step)")
