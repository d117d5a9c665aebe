"""Supervised rollouts: a dead env worker (OOM killer, a simulator crash) costs a restart, not the run.

``collect`` and the evaluator's ``run_episodes`` play a fixed list of episode indices on scheduled envs
(episode ``i`` reset with ``episode_seed(i, seed)`` whichever worker plays it). When a ``ParallelEnv``
worker dies (``envs.factory.WorkerLost``), the other workers are ended, the episodes in flight are
dropped, and the env and collector are built anew for the indices not yet written / recorded, which are
replayed from their seeds. ``Restarts`` counts these (at most ``limit`` per run), logs each with the dead
worker's exit code (negative: the signal) and, past the limit, stops the run with ``RestartsExhausted``.

This module imports nothing heavy, so the command line can name ``RestartsExhausted`` up front.
"""

from __future__ import annotations

import sys
import time

DEFAULT_MAX_RESTARTS = 3


class RestartsExhausted(RuntimeError):
    """More dead env workers than the run's restart budget; ``restarts`` lists every one."""

    def __init__(self, message: str, restarts: list[dict]):
        super().__init__(message)
        self.restarts = restarts


class Restarts:
    """The restarts of one run: ``record`` each ``WorkerLost``; ``events`` is what the summary reports."""

    def __init__(self, limit: int, what: str, *, resume_hint: str = ""):
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 0:
            raise ValueError(f"max_restarts={limit!r} (must be an integer >= 0)")
        self.limit, self.what, self.resume_hint = limit, what, resume_hint
        self.events: list[dict] = []
        self._began = time.monotonic()

    def __len__(self) -> int:
        return len(self.events)

    def record(self, err: Exception, *, left: int) -> None:
        """A worker died (``err``: its ``WorkerLost``) with ``left`` episodes still to play: log it, or raise
        ``RestartsExhausted`` past the budget."""
        from tqdm import tqdm

        dead = [dict(d) for d in getattr(err, "dead", [])]
        codes = [d["exitcode"] for d in dead if d.get("exitcode") is not None]
        event = {"restart": len(self.events) + 1, "after_s": round(time.monotonic() - self._began, 2),
                 "episodes_left": left, "workers": dead, "exitcode": codes[0] if codes else None,
                 "signal": next((-c for c in codes if c < 0), None), "error": str(err)}
        self.events.append(event)
        if len(self.events) > self.limit:
            causes = "; ".join(e["error"] for e in self.events)
            raise RestartsExhausted(
                f"{self.what}: an env worker died {len(self.events)} times, more than max_restarts={self.limit} "
                f"({causes}){self.resume_hint}", self.events) from err
        then = (f"rebuilding the envs for the {left} episode(s) left, replayed from their seeds" if left
                else "no episode was left to play")
        tqdm.write(f"{self.what}: {err}; restart {len(self.events)}/{self.limit}: {then}", file=sys.stderr)

    def summary(self) -> dict:
        """What a run's JSON summary reports: how many restarts, and each one's cause."""
        return summary(self.events)


def summary(events: list[dict]) -> dict:
    """``{"restarts": N, "restart_events": [...]}``, the keys every run summary (collect, eval, DAgger) uses."""
    return {"restarts": len(events), "restart_events": list(events)}


def release_after_loss(env, collector) -> None:
    """After a ``WorkerLost``: end the remaining workers at once and let go of the collector, raising nothing."""
    from torchrl.envs import TransformedEnv

    from nativemem_rl.envs.factory import WorkerEnvs

    base = env.base_env if isinstance(env, TransformedEnv) else env  # (a ParallelEnv hands unknown names to
    if isinstance(base, WorkerEnvs):                                   # its workers: no getattr probing here)
        base.end_workers()
    try:
        collector.shutdown(raise_on_error=False)
    except Exception:  # noqa: BLE001 - the env is already released; nothing is left to keep
        pass


__all__ = ["DEFAULT_MAX_RESTARTS", "Restarts", "RestartsExhausted", "summary", "release_after_loss"]
