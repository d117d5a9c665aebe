"""One writer per folder: an ``fcntl.flock`` on ``FOLDER/.nativemem.lock``.

``lock_folder(folder, what)`` takes an exclusive, non-blocking lock on a lock file
in ``folder`` (created with the folder where needed) and writes this process's
pid and ``what`` into it; a second collection, dataset build or training run into
the same folder then refuses at once with ``FolderInUseError`` naming the pid
that holds it. The kernel drops a flock when its holder dies (kill -9 included),
so a lock file left by a dead process is simply taken over. The lock file stays
in the folder (removing it would let two processes lock two different files).

Within one process a folder that is already held is held again (a count), so a
nested call (e.g. a pipeline step calling another) does not refuse itself.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_FILE = ".nativemem.lock"

_held: dict[str, list] = {}  # resolved folder -> [fd, count]


class FolderInUseError(RuntimeError):
    """Another process writes into this folder."""


class FolderLock:
    def __init__(self, folder: Path):
        self.folder = folder
        self._key: str | None = str(folder.resolve())

    def release(self) -> None:
        key, self._key = self._key, None
        if key is None or key not in _held:
            return
        entry = _held[key]
        entry[1] -= 1
        if entry[1] == 0:
            del _held[key]
            os.close(entry[0])  # closing the file drops the flock

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):
        self.release()


def make_folder(folder: str | Path) -> Path:
    """``mkdir -p``; a folder the OS refuses (no permission, read-only, a file in the way) is one clear
    ``ValueError`` naming it and the reason."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create the folder {folder}: {err.strerror or err}"
                         + (f" ({err.filename})" if err.filename and str(err.filename) != str(folder) else "")) from err
    return folder


def lock_folder(folder: str | Path, what: str) -> FolderLock:
    """Hold ``folder`` for this process until ``release()`` (or the end of a ``with`` block, or the object's
    collection, or the process's end); raises ``FolderInUseError`` naming the holder's pid if another process
    holds it."""
    folder = make_folder(folder)
    key = str(folder.resolve())
    if key in _held:
        _held[key][1] += 1
        return FolderLock(folder)
    path = folder / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as err:
        raise ValueError(f"cannot write into the folder {folder}: {err.strerror or err}") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 256, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise FolderInUseError(f"{folder} is in use by {holder} (lock {path}); wait for it to end or use another "
                               "folder") from None
    except BaseException:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"process {os.getpid()} ({what})\n".encode(), 0)
    _held[key] = [fd, 1]
    return FolderLock(folder)
