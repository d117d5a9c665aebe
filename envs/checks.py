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


def task_options(task: str) -> set[str]:
    """The constructor options ``task``'s env class takes over its class chain: a class's ``**kwargs`` passes
    on to its parent's, so ``delay_steps`` (every memory task's) counts as PutBackBlock-v1's as much as its own
    ``num_pads`` does."""
    import inspect

    from mani_skill.utils.registration import REGISTERED_ENVS

    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    options = set()
    for cls in REGISTERED_ENVS[task].cls.__mro__:
        if "__init__" not in cls.__dict__:
            continue
        params = list(inspect.signature(cls.__dict__["__init__"]).parameters.values())[1:]  # less self
        options |= {p.name for p in params if p.kind in named}
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
            break
    return options


def check_task_options(task: str, names, *, given_as: str = "option") -> None:
    """A clear error for task options (``task_kwargs``, ``--delay-steps``, ``--orders-per-layout``) the task's env
    class does not take, before a simulator starts or anything is written; it lists the options the task adds
    to ManiSkill's own."""
    from mani_skill.envs.sapien_env import BaseEnv

    check_task(task)
    options = task_options(task)
    unknown = sorted(set(names) - options)
    if unknown:
        import inspect

        maniskill = set(inspect.signature(BaseEnv.__init__).parameters)
        raise ValueError(f"task {task!r} takes no {given_as}(s) {unknown}; its own options: "
                         f"{sorted(options - maniskill) or 'none'} (and ManiSkill's BaseEnv options)")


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
