"""MIKASA-Robo-VLA (``pip install --no-deps mikasa-robo-suite==1.0.0``) under its own benchmark protocol.

``make_env(task, suite="mikasa-vla")`` builds the task the way ``mikasa_robo_suite.vla.benchmarking``
does: its controller (``CONTROL_MODE``, pd_ee_delta_pose: a 7-d action), its reward mode
(``REWARD_MODE``), the wrappers of ``apply_mikasa_vla_wrappers`` that act on the episode, and reset
seeds ``START_SEED + i`` for episode ``i``. The instruction is the task's own ``LANGUAGE_INSTRUCTION``.

Of MIKASA's wrapper stack, ``StateOnlyTensorToDictWrapper`` and the task's curriculum wrapper
(``CurriculumPhaseNoopActionWrapper``: zero actions during the cue and empty phases) are applied as
they are. The outer ones (``FlattenRGBDObservationWrapper``, ``ConvertJointsToEEFXyzRpyGripperWrapper``)
only reformat observations, which ``ManiSkillEnv`` writes in the TorchRL VLA schema itself (camera
frames rendered on the steps that need them, so the simulator runs with ``obs_mode="state"``), and
the render overlays are for videos; none of them changes actions, rewards or episode ends.

The benchmark's metric is ``success_once`` (a success at any step): the episode terminates at its
first success, so it is our evaluator's success at the last step. Each benchmark episode runs on its
own env (``num_envs=1``), as each of our evaluation workers does.
"""

from __future__ import annotations

import functools

SUITE = "mikasa-vla"
REQUIREMENT = "mikasa-robo-suite==1.0.0"
INSTALL = f"pip install --no-deps {REQUIREMENT} colorama"


@functools.lru_cache(maxsize=None)
def _load():
    """-> (benchmarking module, apply_wrappers module); registers the VLA tasks with ManiSkill."""
    try:
        import mikasa_robo_suite.vla.memory_envs  # noqa: F401  registers the *-VLA-v0 ids
        from mikasa_robo_suite.vla import benchmarking
        from mikasa_robo_suite.vla.utils import apply_wrappers
    except ImportError as err:
        raise ImportError(f"suite {SUITE!r} needs the MIKASA-Robo package ({err}); install it with "
                          f"`.venv/bin/python -m {INSTALL}` (scripts/bootstrap.sh does)") from err
    return benchmarking, apply_wrappers


def available() -> bool:
    try:
        _load()
    except ImportError:
        return False
    return True


def task_ids() -> list[str]:
    return sorted(_load()[1].MIKASA_VLA_ENV_IDS)


def check_task(task: str) -> None:
    ids = task_ids()
    if task not in ids:
        raise ValueError(f"{task!r} is not a task of suite {SUITE!r}; its tasks: {ids}")


def protocol() -> dict:
    """The benchmark's settings, read from ``mikasa_robo_suite.vla.benchmarking``."""
    bench, _ = _load()
    return {"suite": SUITE, "start_seed": bench.START_SEED, "episodes": bench.NUM_EPISODES_PER_TASK,
            "control_mode": bench.CONTROL_MODE, "reward_mode": bench.REWARD_MODE, "obs_mode": bench.OBS_MODE,
            "num_envs_per_episode": 1, "metric": "success_once", "wrapper_chain": bench.WRAPPER_CHAIN,
            "splits": list(bench.SUPPORTED_SPLITS)}


def protocol_wrappers(env):
    """The episode-changing part of ``apply_mikasa_vla_wrappers`` (see the module doc), on a gym env of
    a MIKASA-Robo-VLA task right after ``gym.make``."""
    from mani_skill.utils import gym_utils

    _, aw = _load()
    env_id = aw._resolve_env_id(env)
    config = aw.VLA_WRAPPER_CONFIGS[env_id]
    max_episode_steps = gym_utils.find_max_episode_steps_value(env)
    aw._warn_if_control_mode_differs(env, env_id, config)
    env = aw.StateOnlyTensorToDictWrapper(env)
    if config.curriculum_wrapper is not None:
        env = config.curriculum_wrapper(env)
    env.max_episode_steps = max_episode_steps
    return env


def env_kwargs(task: str) -> dict:
    check_task(task)
    p = protocol()
    return {"control_mode": p["control_mode"], "reward_mode": p["reward_mode"], "wrappers": (protocol_wrappers,),
            "reset_seed_base": p["start_seed"]}


__all__ = ["SUITE", "INSTALL", "available", "task_ids", "check_task", "protocol", "protocol_wrappers", "env_kwargs"]
