"""The ``nativemem`` command line: ``python -m nativemem_rl.cli VERB ...`` or the ``nativemem`` script.

One module per group of verbs: ``data`` (quickstart, collect, dataset, tasks), ``train`` (train,
cache-tokens, pipeline, base), ``eval`` (eval, dagger, experiment, curve), ``tools`` (bench, diag, ship);
``sb3-baseline`` comes from ``nativemem_rl.baselines.sb3_baseline``. Each verb imports its implementation when it runs.
"""

from __future__ import annotations

import argparse
import sys

from nativemem_rl.baselines.sb3_baseline import add_sb3_verb
from nativemem_rl.collectors.disk import DiskFullError, is_disk_full
from nativemem_rl.collectors.folder_lock import FolderInUseError
from nativemem_rl.collectors.supervise import RestartsExhausted
from nativemem_rl.cli.data import add_data_verbs
from nativemem_rl.cli.eval import add_eval_verbs
from nativemem_rl.cli.tools import add_bench_verb, add_diag_verb, add_ship_verb
from nativemem_rl.cli.train import add_training_verbs


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nativemem", description="NativeMEM on TorchRL and ManiSkill3")
    sub = parser.add_subparsers(dest="command", required=True)
    add_data_verbs(sub)
    add_training_verbs(sub)
    add_eval_verbs(sub)
    add_sb3_verb(sub)
    add_bench_verb(sub)
    add_diag_verb(sub)
    add_ship_verb(sub)
    return parser


USER_ERRORS = (ValueError, KeyError, TypeError, FileExistsError, FileNotFoundError, NotADirectoryError,
               FolderInUseError)
# what a verb that ran out of disk space keeps, and how to go on once there is space
DISK_FULL_HINTS = {"collect": "the complete episode files are kept: free space, then rerun with --resume",
                   "train": "the last complete checkpoint is kept: free space, then rerun the same command to resume",
                   "pipeline": "every finished step is kept: free space, then rerun the same command"}


def disk_full_message(err: BaseException) -> str:
    """One line for a full disk: the ``DiskFullError`` of a project writer, or the OS error of another one."""
    while not isinstance(err, (DiskFullError, OSError)) and (err.__cause__ or err.__context__):
        err = err.__cause__ or err.__context__
    if isinstance(err, DiskFullError) or not isinstance(err, OSError):
        return str(err)
    return f"no space left on the device{f' for {err.filename}' if err.filename else ''} ({err.strerror or err})"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as err:  # bad input: one clear line, no traceback
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"nativemem {args.command}: error: {message}", file=sys.stderr)
        return 2
    except RestartsExhausted as err:  # env workers kept dying: one clear line, no traceback (a collection resumes)
        print(f"nativemem {args.command}: error: {err}", file=sys.stderr)
        return 1
    except Exception as err:  # noqa: BLE001 - a full disk: one line saying which file and what is kept
        if not is_disk_full(err):
            raise
        hint = DISK_FULL_HINTS.get(args.command)
        print(f"nativemem {args.command}: error: {disk_full_message(err)}{f'; {hint}' if hint else ''}",
              file=sys.stderr)
        return 1


__all__ = ["build_parser", "main", "USER_ERRORS", "disk_full_message"]
