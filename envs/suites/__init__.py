"""Benchmark suites of third-party ManiSkill3 tasks, each run under its own protocol.

A suite turns ``make_env(task, suite=NAME)`` into the env kwargs its benchmark uses (controller,
reward mode, its own gym wrappers) and tells the evaluator its protocol (evaluation reset seeds,
episode count, metric, splits). Only the suite's name travels to env worker processes; each resolves it.
"""

from __future__ import annotations

SUITES = ("mikasa-vla",)


def _module(suite: str):
    if suite == "mikasa-vla":
        from . import mikasa

        return mikasa
    raise ValueError(f"unknown suite {suite!r}; choose one of {list(SUITES)}")


def suite_env_kwargs(suite: str, task: str) -> dict:
    """ManiSkillEnv kwargs of ``task`` under ``suite`` (registers the suite's tasks; checks the id)."""
    return _module(suite).env_kwargs(task)


def suite_protocol(suite: str) -> dict:
    """The suite's evaluation protocol: ``start_seed``, ``episodes``, ``metric``, ``splits`` and the rest."""
    return _module(suite).protocol()


def evaluation_kwargs(task_kwargs: dict | None) -> dict:
    """Env kwargs of an evaluation: under a suite (``task_kwargs["suite"]``) episode ``i`` is reset with the
    benchmark's seed ``start_seed + i`` (``reset_seed_base``) unless one is given; otherwise unchanged."""
    task_kwargs = dict(task_kwargs or {})
    if task_kwargs.get("suite") is not None and task_kwargs.get("reset_seed_base") is None:
        task_kwargs["reset_seed_base"] = suite_protocol(task_kwargs["suite"])["start_seed"]
    return task_kwargs


def suite_split(suite: str, split: str) -> list[str]:
    """The task ids of one of the suite's splits (e.g. mikasa-vla: short, medium, long, all)."""
    return _module(suite).split_tasks(split)


def suite_check_assets(suite: str, task: str, *, rendering: bool) -> None:
    """A FileNotFoundError naming a file the task needs (with cameras, if ``rendering``) that is not installed."""
    _module(suite).check_assets(task, rendering)


def suite_expert_error(suite: str, task: str) -> str:
    """Why the suite's task has no expert here, and what collects it instead."""
    return _module(suite).expert_error(task)


def suite_module(suite: str):
    """The suite's adapter module (``benchmark_result``, ``write_benchmark``, ...)."""
    return _module(suite)


__all__ = ["SUITES", "suite_env_kwargs", "suite_protocol", "evaluation_kwargs", "suite_split", "suite_check_assets",
           "suite_expert_error", "suite_module"]
