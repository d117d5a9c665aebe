"""MIKASA-Robo-VLA (``pip install --no-deps mikasa-robo-suite==1.0.0``) under its own benchmark protocol.

``make_env(task, suite="mikasa-vla")`` builds the task the way ``mikasa_robo_suite.vla.benchmarking``
does: its controller (``CONTROL_MODE``, pd_ee_delta_pose: a 7-d action), its reward mode
(``REWARD_MODE``) and the wrappers of ``apply_mikasa_vla_wrappers`` that act on the episode. The
instruction is the task's own ``LANGUAGE_INSTRUCTION``. An evaluation plays the benchmark's episodes:
episode ``i`` reset with seed ``START_SEED + i`` (``protocol()["start_seed"]``, passed by the evaluator as
``reset_seed_base``), the seed its records name; a collection plays its own seeds, as MIKASA's dataset
collectors do (theirs start at 0), never the evaluation ones.

The benchmark's splits (``SUPPORTED_SPLITS``: short, medium, long, all) are the rows of its task manifest
``mikasa_robo_vla_envs.csv`` selected by ``benchmarking.select_benchmark_tasks``. The 1.0.0 wheel does not
ship that manifest (``benchmarking.default_task_csv_path()`` points outside the package), so this folder
holds a copy of its columns (``MANIFEST``), read with MIKASA's own loader; a source install's manifest, where
present, is read instead.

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
from pathlib import Path

SUITE = "mikasa-vla"
REQUIREMENT = "mikasa-robo-suite==1.0.0"
INSTALL = f"pip install --no-deps {REQUIREMENT} colorama"
# mikasa-robo-suite's benchmark manifest (MIT License, Copyright (c) 2026 CognitiveAISystems): the columns
# id, Name, Max Length, Memory Type, Horizon Split and Data Source of its mikasa_robo_vla_envs.csv
MANIFEST = Path(__file__).with_name("mikasa_robo_vla_envs.csv")
# the lamp mesh some task families build (mikasa_robo_suite/vla/utils/shapes.py, build_color_switch_lamp); the
# 1.0.0 wheel lacks it, so those tasks build without rendering (obs_mode="state") but not with cameras
LAMP_MESH = ("vla", "utils", "objects", "low_poly_light_bulb.glb")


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


def manifest_path() -> Path:
    """The benchmark manifest read: the package's own where a source install has it, else ``MANIFEST``."""
    own = _load()[0].default_task_csv_path()
    return own if own.is_file() else MANIFEST


def benchmark_tasks(split: str | None = None, tasks: list[str] | None = None) -> list:
    """MIKASA's ``BenchmarkTask`` rows of a split (``short``, ``medium``, ``long``, ``all``) or of task ids, through
    ``benchmarking.select_benchmark_tasks``; an unknown split or task is a ValueError naming it."""
    bench, _ = _load()
    if tasks is not None:
        for task in tasks:
            check_task(task)
    try:
        return bench.select_benchmark_tasks(split=split, env_ids=tasks, csv_path=manifest_path())
    except ValueError as err:
        raise ValueError(f"suite {SUITE!r}: {err}") from err


def split_tasks(split: str) -> list[str]:
    """The task ids of one of the benchmark's splits, in manifest order."""
    return [t.env_id for t in benchmark_tasks(split=split)]


def expert_error(task: str) -> str:
    """Why ``nativemem collect --policy expert`` has no expert for ``task``: which collector MIKASA made its
    demonstrations with (the manifest's Data Source) and why that collector cannot act here."""
    (row,) = benchmark_tasks(tasks=[task])
    policy_only = ("; policy-only collection works: --policy random or a checkpoint folder (nativemem collect "
                   f"--suite {SUITE} --task {task} --policy random ...)")
    if row.data_source == "MP":
        from mikasa_robo_suite.vla.dataset_collectors import get_mikasa_robo_datasets_motion_planning as mp

        script = Path(mp.planner_script_for_env(task)).name
        return (f"{task}: MIKASA's demonstrations of this task come from its motion-planning oracle "
                f"(mikasa_robo_suite/vla/utils/motion_planning/{script}, run by dataset_collectors/"
                "get_mikasa_robo_datasets_motion_planning.py), which cannot run with this project's stack: it wraps "
                "the env in baselines.ppo.ppo_memtasks.FlattenRGBDObservationWrapper, whose reading of .device "
                "through a gym wrapper fails under gymnasium 1.x (AttributeError; MIKASA pins gymnasium 0.29.1), "
                "and ManiSkill's planner (mplib 0.1.1, pinned by mani_skill 3.0.1) crashes with SIGSEGV building "
                "the Panda model beside numpy 2 (mplib 0.2.1 needs numpy<2)" + policy_only)
    return (f"{task}: MIKASA's demonstrations of this task come from PPO checkpoints "
            "(dataset_collectors/get_mikasa_robo_datasets.py, with checkpoints that get_dataset_collectors_ckpt.py "
            "downloads; none ship with the package), whose agent reads MIKASA's own flattened observation, not "
            "this project's env; nativemem collect does not run them" + policy_only)


def check_assets(task: str, rendering: bool) -> None:
    """With cameras, a task whose files the installed package lacks is a FileNotFoundError naming the file."""
    if not rendering:
        return
    import inspect
    import sys

    import mikasa_robo_suite
    from mani_skill.utils.registration import REGISTERED_ENVS

    mesh = Path(mikasa_robo_suite.__file__).parent.joinpath(*LAMP_MESH)
    modules = {c.__module__ for c in REGISTERED_ENVS[task].cls.__mro__ if c.__module__.startswith("mikasa_robo_suite")}
    if not mesh.is_file() and any("build_color_switch_lamp(" in inspect.getsource(sys.modules[m]) for m in modules):
        raise FileNotFoundError(f"task {task!r} with cameras needs {mesh}, which mikasa-robo-suite "
                                f"{_version()} does not ship (a source install of the package has it); "
                                "obs_mode='state' runs the task without it")


def _version() -> str:
    from importlib.metadata import version

    return version("mikasa-robo-suite")


def benchmark_result(task: str, records: list[dict], *, start_seed: int, obs_mode: str, chunk_size: int,
                     model: dict) -> dict:
    """One task's result in the layout of ``benchmarking.evaluate_task`` (its ``<env_id>.json``) from our
    episode records: ``successes`` (success_once: the episode ends at its first success), ``returns``, lengths
    and the reset seeds the episodes played."""
    import numpy as np

    bench, _ = _load()
    (row,) = benchmark_tasks(tasks=[task])
    successes = [bool(r["success"]) for r in records]
    returns = [float(r["return"]) for r in records]
    return {"env_id": task, "split": row.split.title(), "memory_type": row.memory_type, "start_seed": start_seed,
            "n_episodes": len(records), "successes": successes, "returns": returns,
            "sr": float(np.mean(successes)), "mean_return": float(np.mean(returns)), "benchmark_commit": None,
            "control_mode": bench.CONTROL_MODE, "obs_mode": obs_mode, "wrapper_chain": bench.WRAPPER_CHAIN,
            "action_chunk_size": chunk_size, "model": model,
            "episode_lengths": [int(r["length"]) for r in records], "episode_seeds": [int(r["seed"]) for r in records]}


def write_benchmark(out, results: list[dict]) -> dict:
    """``<out>/<env_id>.json`` per task and ``<out>/summary.json`` (split SR, SR per memory type), written by
    ``benchmarking.write_benchmark_results``; -> the summary."""
    bench, _ = _load()
    summary = bench.summarize_task_results(results)
    bench.write_benchmark_results(out, results, summary)
    return summary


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
    return {"control_mode": p["control_mode"], "reward_mode": p["reward_mode"], "wrappers": (protocol_wrappers,)}


__all__ = ["SUITE", "INSTALL", "MANIFEST", "available", "task_ids", "check_task", "protocol", "manifest_path",
           "benchmark_tasks", "split_tasks", "expert_error", "check_assets", "benchmark_result", "write_benchmark",
           "protocol_wrappers", "env_kwargs"]
