"""Benchmark suites of third-party ManiSkill3 tasks, each run under its own protocol.

A suite turns ``make_env(task, suite=NAME)`` into the env kwargs its benchmark uses (controller,
reward mode, its own gym wrappers, reset seeds) and tells the evaluator its protocol (start seed,
episode count, metric). Only the suite's name travels to env worker processes; each resolves it.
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
    """The suite's evaluation protocol: ``start_seed``, ``episodes``, ``metric`` and the rest."""
    return _module(suite).protocol()


__all__ = ["SUITES", "suite_env_kwargs", "suite_protocol"]
