"""Writes a full disk cannot half-do: one helper for every writer of the project.

Every file a writer produces (an MCAP episode, a dataset build, the q̂ token cache, a checkpoint, an eval
report) is written under a temporary name beside its final one and renamed into place once complete
and synced, so a final name only ever holds a complete file, and the previous version stays until
the new one is whole:

- ``atomic_file(path, need=N)``: a file (yields the temporary path to write);
- ``atomic_files(paths, need=N)``: several files that belong together (an eval report): all are
  written first, then renamed, so a failure leaves every previous file;
- ``atomic_folder(path, need=N)``: a folder (a checkpoint), swapped in whole;
- ``write_bytes`` / ``write_text``: the data known up front.

``need`` (bytes, where the writer can tell) is checked against the free space before anything is
written (``check_space``); a write that still fails for want of space (the size was an estimate,
another process filled the disk meanwhile) is recognised however the library reports it: an
``OSError`` with ``ENOSPC``/``EDQUOT`` anywhere in the exception chain (``torch.save`` wraps it in a
``RuntimeError``), or the OS message in the text (safetensors). Both become ``DiskFullError``, an
``OSError`` whose message is one line naming the final file, the space it needed and the space free;
the temporary file is removed first. ``reserve(path)`` allocates a file's blocks (``posix_fallocate``):
memory-mapped writes into a sparse file on a full disk end the process with SIGBUS, so a file
written through a map is reserved first and the shortage is an ``ENOSPC`` instead.
"""

from __future__ import annotations

import errno
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from .folder_lock import LOCK_FILE

DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_DISK_FULL_TEXT = ("no space left on device", "os error 28", "disk quota exceeded", "os error 122")


class DiskFullError(OSError):
    """Not enough space for a file: ``path`` (the final name), ``need`` and ``free`` in bytes (``need``
    None where the writer could not tell: then ``written``, the bytes it got to write)."""

    def __init__(self, path, need: int | None, free: int, *, written: int | None = None, what: str = "",
                 up_front: bool = False):
        self.path, self.need, self.free, self.written, self.what = Path(path), need, free, written, what
        self.up_front = up_front
        if need is not None:
            needed = f"needs {_size(need)}"
        else:
            needed = f"needs more than the {_size(written or 0)} written before the disk filled"
        when = "checked before writing" if up_front else "the write ran out of space"
        message = (f"no space left on the device for {path}{f' ({what})' if what else ''}: it {needed}, "
                   f"{_size(free)} free ({when}); nothing was written under that name"
                   f"{' and the previous version is kept' if _has_content(Path(path)) else ''}")
        super().__init__(errno.ENOSPC, message, str(path))

    def __str__(self) -> str:  # the message alone: OSError would add "[Errno 28]" and the path again
        return self.strerror

    def __reduce__(self):  # picklable (a worker or a subprocess may hand it on)
        return (_rebuild, (self.path, self.need, self.free, self.written, self.what, self.up_front, self.strerror))


def _rebuild(path, need, free, written, what, up_front, message):
    err = DiskFullError.__new__(DiskFullError)
    OSError.__init__(err, errno.ENOSPC, message, str(path))
    err.path, err.need, err.free, err.written, err.what = Path(path), need, free, written, what
    err.up_front = up_front
    return err


def _has_content(path: Path) -> bool:
    """A file, or a folder holding more than a writer's lock: a previous version a failed write leaves."""
    if path.is_dir():
        return any(p.name != LOCK_FILE for p in path.iterdir())
    return path.exists()


def _size(n: int) -> str:
    return f"{n:,} bytes ({n / 1e6:.2f} MB)" if n >= 1e4 else f"{n:,} bytes"


def free_space(path: str | Path) -> int:
    """Bytes this process may still write on the filesystem of ``path`` (or of its nearest existing folder)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    stat = os.statvfs(path)
    blocks = stat.f_bfree if os.geteuid() == 0 else stat.f_bavail  # root may use the reserved blocks
    return blocks * stat.f_frsize


def check_space(path: str | Path, need: int, *, what: str = "") -> None:
    """Refuse, before writing, a file of ``need`` bytes at ``path`` that its filesystem has no room for."""
    free = free_space(path)
    if need > free:
        raise DiskFullError(path, need, free, what=what, up_front=True)


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` (or an exception it was raised from or during) is a full disk or an exceeded quota."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, DiskFullError) or (isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS):
            return True
        if any(text in str(err).lower() for text in _DISK_FULL_TEXT):
            return True
        err = err.__cause__ or err.__context__
    return False


def _bytes_in(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return 0


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _failed(err: BaseException, final: Path, tmps: list[Path], need: int | None, what: str) -> OSError | None:
    """Remove the partial ``tmps``; a full disk becomes a ``DiskFullError`` naming ``final`` (None: re-raise)."""
    written = sum(_bytes_in(tmp) for tmp in tmps)
    for tmp in tmps:
        _remove(tmp)
    if not is_disk_full(err) or (isinstance(err, DiskFullError) and err.path == final):
        return None
    # a writer inside (e.g. a checkpoint's own files in a temporary folder) names the final file, not its own
    inner = err if isinstance(err, DiskFullError) else None
    return DiskFullError(final, need if need is not None else getattr(inner, "need", None), free_space(final.parent),
                         written=written, what=what or getattr(inner, "what", ""),
                         up_front=getattr(inner, "up_front", False))


def sync_file(path: Path) -> None:
    """Flush a file's data to the device (a filesystem may report the shortage only here)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def tmp_name(path: str | Path, suffix: str = "") -> Path:
    """The temporary name beside ``path``: hidden, so no reader globbing final names sees it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{suffix}")


@contextmanager
def atomic_file(path: str | Path, *, need: int | None = None, what: str = "", suffix: str = ""):
    """Yield a temporary path beside ``path`` to write; once the block ends, sync it and rename it to ``path``.
    ``need``: the bytes it will take, checked before anything is written; ``suffix``: kept at the end of the
    temporary name (a writer that picks the format by extension)."""
    with atomic_files([path], need=need, what=what, suffix=suffix) as (tmp,):
        yield tmp


@contextmanager
def atomic_files(paths, *, need: int | None = None, what: str = "", suffix: str | None = ""):
    """``atomic_file`` for files that belong together: every one is written, then all are renamed, so a
    failure (a full disk included) leaves each previous file as it was and no temporary file. ``suffix=None``:
    each temporary name ends in its file's own extension (writers that pick the format by it)."""
    paths = [Path(p) for p in paths]
    for folder in {p.parent for p in paths}:
        folder.mkdir(parents=True, exist_ok=True)
    if need is not None:
        check_space(paths[0], need, what=what)
    tmps = [tmp_name(p, p.suffix if suffix is None else suffix) for p in paths]
    try:
        yield tmps
        for tmp in tmps:
            sync_file(tmp)
    except BaseException as err:
        failed = _failed(err, paths[0], tmps, need, what)
        if failed is None:
            raise
        raise failed from err
    for tmp, path in zip(tmps, paths):
        os.replace(tmp, path)


@contextmanager
def atomic_folder(path: str | Path, *, need: int | None = None, what: str = ""):
    """Yield a temporary folder beside ``path`` to fill; once the block ends, it replaces ``path`` whole (the
    previous folder is removed only after the new one is in place). On any failure the temporary folder is
    removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if need is not None:
        check_space(path, need, what=what)
    tmp = tmp_name(path)
    _remove(tmp)  # a leftover of a killed run
    try:
        tmp.mkdir()
        yield tmp
        for file in tmp.rglob("*"):
            if file.is_file():
                sync_file(file)
    except BaseException as err:
        failed = _failed(err, path, [tmp], need, what)
        if failed is None:
            raise
        raise failed from err
    old = path.with_name(f".{path.name}.old")
    _remove(old)
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    _remove(old)


def write_bytes(path: str | Path, data: bytes, *, what: str = "") -> Path:
    """``data`` into ``path`` atomically, its size checked against the free space first."""
    with atomic_file(path, need=len(data), what=what) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str, *, what: str = "") -> Path:
    return write_bytes(path, text.encode(), what=what)


def reserve(path: str | Path) -> None:
    """Allocate the blocks of the file at ``path`` up to its size (a sparse file written through a memory map
    on a full disk would end the process with SIGBUS); a filesystem without ``fallocate`` is left as it is."""
    fd = os.open(path, os.O_RDWR)
    try:
        size = os.fstat(fd).st_size
        if size:
            os.posix_fallocate(fd, 0, size)
    except OSError as err:
        if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise
    finally:
        os.close(fd)


__all__ = ["DiskFullError", "free_space", "check_space", "is_disk_full", "atomic_file", "atomic_files",
           "atomic_folder", "write_bytes", "write_text", "reserve", "tmp_name", "sync_file"]
