"""Re-render an episode folder from its stored env states: worker processes, resume, one writer per folder.

``render_dataset(src, out, image_size=..., views=..., workers=N, resume=...)`` writes every ``episode_*.mcap`` of
``src`` again into ``out`` (same file names) with camera frames rendered from its ``/sim/state`` channel
(``replay.render_episode``), everything else copied. It follows ``collect``'s conventions:

- one writer per folder (``folder_lock``): a second render (or collection, build) into ``out`` refuses;
- a file appears under its final name only once complete (``write_episode``: a temporary name, renamed), and
  the temporary files of an interrupted run are removed;
- a folder that already holds rendered episodes needs ``resume=True``, which renders only the missing ones;
  every file already there must have been rendered from the same source episode (its task and seed) at the same
  size and views, else the run is refused naming that file, and nothing already written is touched;
- ``episode_NNNNNN.invalid.json`` markers (an index collection played but did not store) are copied, so the new
  folder accounts for every index as the source does.

With ``workers > 1`` the episodes are shared out over ``spawn`` worker processes, each rendering with one env per
task and options (call it under ``if __name__ == "__main__":`` from a script). The frames of an episode do not
depend on the worker that renders it.

Every source file is checked for states, and for a view to render, before anything is written: a file written
before episodes recorded their states is refused with an ``EpisodeFileError`` naming it.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from nativemem_rl.envs import VIEWS
from .collect import EPISODE_FILE, INVALID_FILE
from .folder_lock import lock_folder
from .mcap_episodes import CAMERA_TOPICS, SIM_STATE_TOPIC, EpisodeFileError, read_metadata
from .replay import recorded_views, render_episode, replay_env

DEFAULT_IMAGE_SIZE = 64


@dataclass
class RenderResult:
    written: list[str]
    skipped_existing: int
    frames: int = 0           # frames rendered now (each view counted once per frame)
    seconds: float = 0.0
    invalid_copied: list[str] = field(default_factory=list)

    @property
    def frames_per_second(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


@dataclass(frozen=True)
class _Job:
    """One episode to render: its source and target paths and what to render."""
    src: str
    out: str
    image_size: int
    views: tuple[str, ...]


def _plan(path: Path, image_size: int | None, views) -> _Job:
    meta = read_metadata(path)  # the metadata lists the channels written: no frame is decoded for these checks
    if SIM_STATE_TOPIC not in meta.get("topics", []):
        raise EpisodeFileError(path, "holds no /sim/state channel (written before episodes recorded the env "
                                     "state), so it cannot be re-rendered")
    size = image_size or meta.get("env_kwargs", {}).get("image_size") or DEFAULT_IMAGE_SIZE
    chosen = tuple(views) if views else tuple(recorded_views(meta) or meta.get("render_later") or ())
    if not chosen:
        raise EpisodeFileError(path, f"holds no camera view and records none to render: pass the views "
                                     f"(--views, from {list(VIEWS)})")
    unknown = [v for v in chosen if v not in VIEWS]
    if unknown:
        raise ValueError(f"render: unknown view(s) {unknown}; available views: {list(VIEWS)}")
    return _Job(str(path), "", int(size), chosen)


def _check_rendered(path: Path, job: _Job, source_meta: dict) -> None:
    """An episode already in ``out`` must be this job's result: same source episode, size and views."""
    meta = read_metadata(path)
    wanted = {"rendered_from": Path(job.src).name, "task": source_meta.get("task"), "seed": source_meta.get("seed"),
              "image_size": job.image_size, "views": [CAMERA_TOPICS[VIEWS[v][1]] for v in VIEWS if v in job.views]}
    found = {"rendered_from": meta.get("rendered_from"), "task": meta.get("task"), "seed": meta.get("seed"),
             "image_size": meta.get("env_kwargs", {}).get("image_size"), "views": meta.get("views")}
    differs = [f"{k}={found[k]!r} (this run: {wanted[k]!r})" for k in wanted if found[k] != wanted[k]]
    if differs:
        raise EpisodeFileError(path, f"was not rendered by this run's settings: {', '.join(differs)}; use another "
                                     "--out, or the same source and settings")


def render_dataset(src: str | Path, out: str | Path, *, image_size: int | None = None, views=None,
                   workers: int = 1, resume: bool = False, progress: bool = False) -> RenderResult:
    """Render every episode of ``src`` into ``out`` from its stored states; ``image_size`` and ``views`` default
    to each episode's own (a ``--render-later`` collection's: the size and views it was collected for)."""
    src, out = Path(src), Path(out)
    if workers < 1:
        raise ValueError(f"render: workers={workers} (must be >= 1)")
    if not src.is_dir():
        raise FileNotFoundError(f"render: the source folder {src} does not exist")
    files = sorted(p for p in src.glob("episode_*.mcap") if EPISODE_FILE.match(p.name))
    if not files:
        raise FileNotFoundError(f"{src} holds no episode_*.mcap file")
    if out.resolve() == src.resolve():
        raise ValueError(f"render: --out {out} is the source folder; choose a new one")
    jobs = {p.name: _plan(p, image_size, views) for p in files}  # every file checked before anything is written
    with lock_folder(out, f"nativemem dataset render {src}"):  # one writer per folder: a second one refuses
        for tmp in out.glob(".episode_*.tmp"):  # what an interrupted run was writing
            tmp.unlink()
        there = sorted(p for p in out.glob("episode_*.mcap") if EPISODE_FILE.match(p.name))
        foreign = [p for p in there if p.name not in jobs]
        if foreign:
            raise EpisodeFileError(foreign[0], f"is no episode of the source folder {src}: use another --out")
        if there and not resume:
            raise FileExistsError(f"{out} already holds {len(there)} rendered episode(s); pass --resume to complete "
                                  "the set or choose another --out")
        for path in there:
            _check_rendered(path, jobs[path.name], read_metadata(src / path.name))
        result = RenderResult(written=[], skipped_existing=len(there))
        result.invalid_copied = _copy_invalid_markers(src, out)
        todo = [_Job(job.src, str(out / name), job.image_size, job.views)
                for name, job in jobs.items() if not (out / name).exists()]
        start = time.perf_counter()
        bar = tqdm(total=len(files), initial=len(files) - len(todo), desc=f"render {src.name}", unit="ep",
                   disable=not progress)
        try:
            for name, frames in _run(todo, workers):
                result.written.append(name)
                result.frames += frames
                bar.update(1)
        finally:
            bar.close()
        result.seconds = time.perf_counter() - start
        return result


def _copy_invalid_markers(src: Path, out: Path) -> list[str]:
    copied = []
    for marker in sorted(src.glob("episode_*.invalid.json")):
        target = out / marker.name
        if INVALID_FILE.match(marker.name) and not target.exists():
            tmp = target.with_name(f".{target.name}.tmp")
            shutil.copyfile(marker, tmp)
            os.replace(tmp, target)
            copied.append(marker.name)
    return copied


def _run(todo: list[_Job], workers: int):
    """(file name, frames rendered) of each job as it completes: in this process, or in worker processes."""
    if workers == 1 or len(todo) <= 1:
        for job in todo:
            yield _render_job(job)
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=context)
    try:
        futures = [pool.submit(_render_job, job) for job in todo]
        for future in as_completed(futures):
            yield future.result()
    except BaseException:  # Ctrl-C or a failed episode: the others' files are complete; end the workers now
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


_ENVS: dict = {}  # per process: (task, options, size, views) -> the env that renders them


def _render_job(job: _Job) -> tuple[str, int]:
    meta = read_metadata(job.src)
    options = dict(sorted(meta.get("env_kwargs", {}).items()))
    key = (meta["task"], repr(options), job.image_size, job.views)
    if key not in _ENVS:
        for env in _ENVS.values():  # one env per process at a time: a folder is almost always one task
            env.close()
        _ENVS.clear()
        _ENVS[key] = replay_env(meta, obs_mode="rgb", image_size=job.image_size, views=job.views)
    render_episode(job.src, job.out, image_size=job.image_size, views=job.views, env=_ENVS[key])
    return Path(job.out).name, (meta["length"] + 1) * len(job.views)


__all__ = ["RenderResult", "render_dataset"]
