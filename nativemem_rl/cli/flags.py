"""Options shared by several verbs."""

from __future__ import annotations

import argparse


class _Renamed(argparse.Action):
    """A flag that was renamed: using it is an error that names the new one."""

    def __init__(self, option_strings, dest, new: str = "", **kwargs):
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is now {self.new}")


def add_schedule_flags(p, default) -> None:
    """--capacity / --update-every (checked against the checkpoint's memory schedule) and --override-schedule."""
    p.add_argument("--capacity", type=int, default=default,
                   help="memory slots of a memory checkpoint (default: as trained; another value needs "
                        "--override-schedule)")
    p.add_argument("--update-every", type=int, default=default,
                   help="control steps between memory updates (default: as trained; another value needs "
                        "--override-schedule)")
    p.add_argument("--override-schedule", action="store_true",
                   help="run the checkpoint with another --capacity / --update-every than it was trained with")
    p.add_argument("--memory-capacity", action=_Renamed, new="--capacity")
    p.add_argument("--memory-every", action=_Renamed, new="--update-every")


def add_max_episode_steps(p) -> None:
    p.add_argument("--max-episode-steps", type=int, default=0,
                   help="time limit in control steps (default 0: the task's own); shorter episodes for a quick run")
