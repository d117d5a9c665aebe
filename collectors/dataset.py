"""MCAP episode folders -> a TensorDict memmap cache -> replay buffers over episodes.

``build_cache(src, out)`` reads every ``episode_*.mcap`` of ``src`` and writes one
flat, time-major TensorDict as memory-mapped files in ``out`` (one per key, read in
place by ``EpisodeDataset``: a load copies nothing) with the episode id and step of
every row, plus ``manifest.json`` (per-file SHA-256, episode boundaries, instructions).
Rebuilding compares checksums, so a changed, added or removed file is detected; a
build that fails leaves the previous cache and every source file untouched; a build
that succeeds keeps the old build's token caches (stale by manifest digest, updated
by ``write_token_cache``). ``out`` must be a new or empty folder or a previous cache:
the source folder, a folder above it, a file or a folder holding anything a cache does
not is refused before anything is read or written, so a build never deletes what it
did not create.

A rebuild reads only the added and changed files: the rows of every episode whose
file (name, SHA-256) is unchanged are taken from the previous build. Its manifest
entry records what a full read would learn from the file beyond the rows
(instruction, the step keys it holds, its own scene-label width), so episode ids,
instruction ids, the common key set and the scene-label padding come out as a
full rebuild's; a previous build in any doubt (another version, an unreadable
storage, entries without these fields) is not used, and ``force=True`` reads
every file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import statistics
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from .disk import DiskFullError, check_space, free_space, is_disk_full, reserve, sync_file
from .folder_lock import LOCK_FILE, lock_folder
from .frames_later import FramesLaterError, check_has_frames
from .mcap_episodes import EpisodeFileError, check_episode, read_episode

MANIFEST = "manifest.json"
STORAGE_DIR = "storage"
CACHE_VERSION = 2  # 2: the rows memory-mapped once (1: a replay buffer's dump, loaded by copying it)
# Token caches (nativemem_rl.train.token_cache) survive a rebuild: stale then, they are updated episode by episode.
TOKEN_CACHES = "tokens_*.safetensors"
SCENE_KEY = ("label", "scene")
BLOCK = 4096  # a filesystem block: each file of a build takes whole ones
# What a learner reads per step; next-step images are the next row's images.
STEP_KEYS = [("observation", "image"), ("observation", "wrist_image"), ("observation", "state"), "action",
             ("expert", "action"), SCENE_KEY, ("next", "reward"), ("next", "done"), ("next", "terminated"),
             ("next", "truncated"), ("next", "success"), ("next", "fail"), ("next", "stage")]
# What a manifest entry must hold for a rebuild to take the episode's rows instead of reading its file.
REUSE_FIELDS = {"instruction", "keys", "scene_width"}


def episode_files(src: str | Path) -> list[Path]:
    src = Path(src)
    if src.is_file():
        raise NotADirectoryError(f"dataset folder {src} is a file; give the folder of episode_*.mcap files")
    if not src.is_dir():
        raise FileNotFoundError(f"dataset folder {src} does not exist")
    return sorted(src.glob("episode_*.mcap"))


def no_episodes(src: Path, skipped: list[str] = ()) -> ValueError:
    """The error of a folder with no readable episode file: says whether it holds none, names .mcap files of
    another name (only ``episode_*.mcap`` are read), or counts the bad ones."""
    others = sorted(p.name for p in src.glob("*.mcap") if not p.name.startswith("episode_"))
    named = (f"; {', '.join(others[:5])}{', ...' if len(others) > 5 else ''} "
             f"{'is' if len(others) == 1 else 'are'} not named episode_*.mcap and not read") if others else ""
    if skipped:
        return ValueError(f"{src}: no readable episode files ({len(skipped)} bad, e.g. {skipped[0]}){named}")
    return ValueError(f"{src}: no episode files (episode_*.mcap) in this folder{named}")


def sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def dataset_info(src: str | Path, *, skip_bad: bool = False) -> dict:
    """Episodes, success rate, lengths, frames and size, per task. Every file is validated as a build reads it
    (all records CRC-checked, channels and message counts; images not decoded): a bad file is an error naming it,
    or with ``skip_bad`` listed in ``bad_files`` and left out of the numbers. A folder without a readable
    ``episode_*.mcap`` is an error naming it (and any ``.mcap`` file of another name)."""
    tasks: dict[str, list] = {}
    bad = []
    src = Path(src)
    files = episode_files(src)
    if not files:
        raise no_episodes(src)
    for path in files:
        try:
            meta = check_episode(path)
        except EpisodeFileError as err:
            if not skip_bad:
                raise
            bad.append(str(err))
            continue
        tasks.setdefault(meta["task"], []).append((meta, path.stat().st_size))
    if not tasks:
        raise no_episodes(src, bad)
    report = {"folder": str(src), "tasks": {}, "bad_files": bad}
    for task, items in sorted(tasks.items()):
        lengths = [m["length"] for m, _ in items]
        report["tasks"][task] = {
            "episodes": len(items),
            "success_rate": sum(bool(m.get("success")) for m, _ in items) / len(items),
            "length_mean": statistics.mean(lengths), "length_min": min(lengths), "length_max": max(lengths),
            "steps": sum(lengths),
            "frames": sum((m["length"] + 1) * len(m.get("views", [])) for m, _ in items),
            "bytes": sum(size for _, size in items),
        }
    return report


def format_info(report: dict) -> str:
    lines = [f"dataset {report['folder']}",
             "| task | episodes | success | length mean [min, max] | steps | frames | size |",
             "|---|---|---|---|---|---|---|"]
    for task, r in report["tasks"].items():
        lines.append(f"| {task} | {r['episodes']} | {r['success_rate']:.2f} | {r['length_mean']:.1f} "
                     f"[{r['length_min']}, {r['length_max']}] | {r['steps']} | {r['frames']} | "
                     f"{r['bytes'] / 1e6:.2f} MB |")
    for bad in report["bad_files"]:
        lines.append(f"skipped bad file: {bad}")
    return "\n".join(lines)


@dataclass
class BuildResult:
    rebuilt: bool
    episodes: int
    steps: int
    added: list[str]
    changed: list[str]
    removed: list[str]
    skipped: list[str]
    read: int  # episodes read from their MCAP files
    reused: int  # episodes whose rows were taken from the previous build


def _key_name(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else ".".join(key)


def _cache_contents(out: Path) -> set[str]:
    """What a build may replace in ``out``: its manifest, its storage folder and the token caches."""
    return {MANIFEST, STORAGE_DIR, LOCK_FILE} | {p.name for p in out.glob(TOKEN_CACHES)}


def check_cache_folder(src: Path, out: Path) -> None:
    """Refuse an ``out`` that a build would damage: the source itself or a folder above it, an existing file, a
    folder that is neither empty nor a dataset cache (a foreign file in it is named)."""
    src_r, out_r = src.resolve(), out.resolve()
    if out_r == src_r or out_r in src_r.parents:
        raise ValueError(f"--out {out} is the episode folder {src} or holds it; the cache needs a folder of its own "
                         f"(e.g. {src.parent / (src.name + '_cache')})")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a cache folder")
    if not out.is_dir() or not any(p.name != LOCK_FILE for p in out.iterdir()):
        return
    if not (out / MANIFEST).is_file():
        raise ValueError(f"--out {out} is a folder with other files and not a dataset cache (no {MANIFEST}); "
                         "give a new or empty folder")
    foreign = sorted(p.name for p in out.iterdir() if p.name not in _cache_contents(out))
    if foreign:
        raise ValueError(f"--out {out} holds files a dataset cache does not ({', '.join(foreign[:5])}"
                         f"{', ...' if len(foreign) > 5 else ''}); a rebuild would delete them, so it is refused")


def _read_episode_file(path: Path) -> tuple[TensorDict, dict]:
    """``read_episode`` plus what the manifest records to reuse the episode: the STEP_KEYS it holds and its
    own scene-label width (a build pads to the widest episode)."""
    td, meta = read_episode(path)
    check_has_frames(path, meta)  # a --render-later episode before its frames are rendered
    return _with_reuse_fields(td, meta)


def episode_sources(src: Path) -> list[tuple[str, str, object]]:
    """(name, SHA-256, read) of every episode of ``src``: an MCAP episode folder, or a LeRobotDataset v3 folder
    (``meta/info.json``; every episode's digest covers all its files, so any change reads them all again)."""
    from .lerobot import LeRobotSource, is_lerobot_dataset

    if not is_lerobot_dataset(src):
        return [(p.name, sha256(p), lambda p=p: _read_episode_file(p)) for p in episode_files(src)]
    source = LeRobotSource(src)
    digest = hashlib.sha256("".join(sha256(p) for p in source.files()).encode()).hexdigest()
    return [(source.name(i), hashlib.sha256(f"{digest}:{i}".encode()).hexdigest(),
             lambda i=i: _with_reuse_fields(*source.read(i))) for i in range(len(source))]


def _with_reuse_fields(td: TensorDict, meta: dict) -> tuple[TensorDict, dict]:
    keys = td.keys(include_nested=True, leaves_only=True)
    scene_width = td.get(SCENE_KEY).shape[-1] if SCENE_KEY in keys else None
    return td, {**meta, "keys": [_key_name(k) for k in STEP_KEYS if k in keys], "scene_width": scene_width}


def _previous_rows(out: Path, old: dict | None, sums: dict[str, str]) -> tuple[TensorDictBase | None, dict]:
    """The rows of the previous build at ``out`` and, by file name, the manifest entries of its episodes whose
    file is unchanged; nothing where anything about that build is in doubt (then every file is read)."""
    if not old or old.get("version") != CACHE_VERSION:
        return None, {}
    entries = {e["name"]: e for e in old["files"] if sums.get(e["name"]) == e["sha256"]}
    if not entries or any(not REUSE_FIELDS <= e.keys() for e in entries.values()):
        return None, {}
    try:
        data = EpisodeDataset(out).data
    except Exception:  # noqa: BLE001 - a missing or unreadable storage is rebuilt from the files
        return None, {}
    # The build stored only the keys all its episodes held: where a removed or changed episode was the only
    # one without a key, the unchanged ones hold a key the next build keeps but the storage lacks.
    stored = {_key_name(k) for k in data.keys(include_nested=True, leaves_only=True)}
    if (not set.intersection(*(set(e["keys"]) for e in entries.values())) <= stored
            or any(e["start"] + e["length"] > data.shape[0] for e in entries.values())):
        return None, {}
    return data, entries


def _stored_rows(data: TensorDictBase, entry: dict) -> TensorDictBase:
    """An episode's rows in the previous build, its scene labels cut to its own width (without that build's
    padding). Indexing and ``exclude`` make new TensorDicts: nothing is written into the old storage."""
    rows = data[entry["start"]:entry["start"] + entry["length"]]
    if SCENE_KEY not in rows.keys(include_nested=True):
        return rows
    return rows.exclude(SCENE_KEY).set(SCENE_KEY, rows.get(SCENE_KEY)[..., :entry["scene_width"]])


def _episode_rows(td: TensorDictBase, episode: int, instruction_id: int) -> TensorDict:
    length = td.shape[0]
    rows = TensorDict({}, batch_size=[length])
    keys = td.keys(include_nested=True, leaves_only=True)
    for key in STEP_KEYS:
        if key in keys:
            rows.set(key, td.get(key))
    rows.set("episode", torch.full((length,), episode, dtype=torch.long))
    rows.set("step", torch.arange(length))
    rows.set("instruction_id", torch.full((length,), instruction_id, dtype=torch.long))
    return rows


def _pad_scene_labels(rows: list[TensorDict]) -> list[TensorDict]:
    """Tasks label different numbers of things: pad every episode's scene labels to the widest with NaN
    (the scene loss skips NaN entries)."""
    key = ("label", "scene")
    widths = {r.get(key).shape[-1] for r in rows if key in r.keys(include_nested=True)}
    if len(widths) < 2:
        return rows
    width = max(widths)
    for r in rows:
        r.set(key, torch.nn.functional.pad(r.get(key), (0, width - r.get(key).shape[-1]), value=float("nan")))
    return rows


def _entry(name: str, digest: str, meta: dict, start: int, length: int) -> dict:
    """An episode's manifest entry; ``meta`` is its file's metadata or its entry in the previous manifest."""
    return {"name": name, "sha256": digest, "task": meta["task"], "episode_index": meta.get("episode_index"),
            "seed": meta.get("seed"), "length": length, "start": start, "success": bool(meta.get("success")),
            "instruction": meta.get("instruction", ""), "keys": meta["keys"], "scene_width": meta["scene_width"]}


def build_cache(src: str | Path, out: str | Path, *, skip_bad: bool = False, force: bool = False) -> BuildResult:
    """Build or update the cache of ``src`` (MCAP episodes or a LeRobotDataset) at ``out``; ``force``: read every
    file, even when up to date."""
    src, out = Path(src), Path(out)
    episode_files(src)  # a missing folder, or a file given as the folder, is named first
    check_cache_folder(src, out)
    created = not out.exists()
    try:
        with lock_folder(out, "nativemem dataset build"):  # one writer per folder: a second build refuses
            check_cache_folder(src, out)  # again: another build may have written it meanwhile
            return _build_locked(src, out, skip_bad=skip_bad, force=force)
    except BaseException:
        if created and out.is_dir() and [p.name for p in out.iterdir()] == [LOCK_FILE]:
            (out / LOCK_FILE).unlink(missing_ok=True)  # a failed first build leaves no folder behind
            out.rmdir()
        raise


def _build_locked(src: Path, out: Path, *, skip_bad: bool, force: bool) -> BuildResult:
    sources = episode_sources(src)
    if not sources:
        raise no_episodes(src)
    sums = {name: digest for name, digest, _ in sources}
    old = json.loads((out / MANIFEST).read_text()) if (out / MANIFEST).is_file() else None
    old_sums = {f["name"]: f["sha256"] for f in old["files"]} if old else {}
    added = sorted(set(sums) - set(old_sums))
    removed = sorted(set(old_sums) - set(sums))
    changed = sorted(n for n in sums if n in old_sums and sums[n] != old_sums[n])
    old_skipped = set(old.get("skipped", [])) if old else set()
    if (old and not force and old.get("version") == CACHE_VERSION and not (added or removed or changed)
            and (skip_bad or not old_skipped)):
        return BuildResult(False, len(old["files"]), old["total_steps"], [], [], [], sorted(old_skipped),
                           read=0, reused=len(old["files"]))

    previous, reusable = (None, {}) if force else _previous_rows(out, old, sums)
    episodes, skipped = [], []
    for name, _, read in sources:  # read and validate every new or changed file before writing anything
        entry = reusable.get(name)
        if entry is not None:
            episodes.append((name, _stored_rows(previous, entry), entry))
            continue
        try:
            td, meta = read()
        except EpisodeFileError as err:
            if not skip_bad or isinstance(err, FramesLaterError):
                raise
            skipped.append(f"{err}")
            continue
        episodes.append((name, td, meta))
    if not episodes:
        raise no_episodes(src, skipped)
    common = [k for k in STEP_KEYS if all(_key_name(k) in meta["keys"] for _, _, meta in episodes)]
    instructions = sorted({meta.get("instruction", "") for _, _, meta in episodes})
    rows, entries, start = [], [], 0
    for episode, (name, td, meta) in enumerate(episodes):
        td = td.select(*common)
        rows.append(_episode_rows(td, episode, instructions.index(meta.get("instruction", ""))))
        entries.append(_entry(name, sums[name], meta, start, td.shape[0]))
        start += td.shape[0]
    rows = _pad_scene_labels(rows)
    manifest = {"version": CACHE_VERSION, "source": str(src.resolve()), "files": entries,
                "instructions": instructions, "total_steps": start, "skipped": skipped}
    manifest_text = json.dumps(manifest, indent=2)
    # The new build is written beside ``out`` (a scratch folder of this build's own name) and swapped in: only
    # the old build's own manifest and storage are removed, and only once the new one is complete. So the free
    # space must hold the whole new build beside the old one: checked before anything is written.
    need = _build_bytes(rows[0][:1].expand(start)) + _blocks(len(manifest_text))
    check_space(out, need, what="dataset build")
    tmp = out.with_name(f".{out.name}.building")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir(parents=True)
        # tensordict's cat into the new files (out=): each key is copied once, straight to disk, with no
        # concatenated copy of all episodes in memory, and the new build holds no view of the previous one.
        data = rows[0][:1].expand(start).memmap_like(tmp / STORAGE_DIR)
        for file in (tmp / STORAGE_DIR).rglob("*.memmap"):  # the files are sparse: a write through the map
            reserve(file)  # onto a full disk would end the process with SIGBUS, an allocation fails cleanly
        torch.cat(rows, 0, out=data)
        (tmp / MANIFEST).write_text(manifest_text)
        for file in tmp.rglob("*"):
            if file.is_file():
                sync_file(file)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if is_disk_full(err) and not isinstance(err, DiskFullError):
            raise DiskFullError(out, need, free_space(out.parent), what="dataset build") from err
        raise
    _swap_in(tmp, out)
    return BuildResult(True, len(entries), int(data.shape[0]), added, changed, removed, skipped,
                       read=len(entries) - len(reusable), reused=len(reusable))


def _blocks(size: int) -> int:
    return -(-size // BLOCK) * BLOCK


def _build_bytes(template: TensorDictBase) -> int:
    """The space a build's storage of these rows takes: a file of whole blocks per key, and a ``meta.json``
    (about a block) per nested TensorDict."""
    keys = template.keys(include_nested=True, leaves_only=True)
    folders = {key[:-1] for key in keys if isinstance(key, tuple)} | {()}
    return sum(_blocks(template.get(key).nbytes) for key in keys) + BLOCK * len(folders)


def _swap_in(new: Path, out: Path) -> None:
    """Replace the cache at ``out`` by the complete build ``new``; the token caches move over to it."""
    if not out.exists():
        new.rename(out)
        return
    for kept in out.glob(TOKEN_CACHES):
        os.replace(kept, new / kept.name)
    old = out.with_name(f".{out.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    old.mkdir()
    for name in (MANIFEST, STORAGE_DIR):
        if (out / name).exists():
            os.replace(out / name, old / name)
    for item in new.iterdir():
        os.replace(item, out / item.name)
    new.rmdir()
    shutil.rmtree(old)


class EpisodeDataset:
    """A built cache: memmap rows, episode boundaries and instructions."""

    def __init__(self, cache: str | Path):
        self.path = Path(cache)
        manifest_path = self.path / MANIFEST
        if not manifest_path.is_file():
            raise FileNotFoundError(f"{self.path} is not a dataset cache (no {MANIFEST}); "
                                    "build one with `nativemem dataset build`")
        self.manifest = json.loads(manifest_path.read_text())
        if self.manifest.get("version") != CACHE_VERSION:
            raise ValueError(f"{manifest_path}: cache version {self.manifest.get('version')} != {CACHE_VERSION}; rebuild")
        # memory-mapped in place: a load copies nothing, and the pages are read as they are sampled
        self.data: TensorDictBase = TensorDict.load_memmap(self.path / STORAGE_DIR)
        if self.data.shape[0] != self.manifest["total_steps"]:
            raise ValueError(f"{self.path / STORAGE_DIR}: {self.data.shape[0]} rows, but {manifest_path} says "
                             f"{self.manifest['total_steps']}; rebuild")
        self.storage = TensorStorage(self.data)
        self.starts = torch.tensor([f["start"] for f in self.manifest["files"]])
        self.lengths = torch.tensor([f["length"] for f in self.manifest["files"]])
        self.instructions = self.manifest["instructions"]

    def __len__(self) -> int:
        return int(self.lengths.sum())

    def episode(self, i: int) -> TensorDictBase:
        start, length = int(self.starts[i]), int(self.lengths[i])
        return self.data[start:start + length]


def history_indices(rows: TensorDictBase, starts: torch.Tensor, *, update_every: int, capacity: int,
                    pin_first: bool = True):
    """Storage indices of the memory frames of each sampled row, as stage 2 reads them.

    The first frame of the episode plus every ``update_every``-th frame after it with
    step <= t, keeping the most recent ``capacity`` (first frame always kept unless
    ``pin_first=False``: then only the most recent ``capacity``, a short horizon).
    Returns ``[B, capacity]`` indices (``-1`` where empty) and a ``[B, capacity]`` mask.
    """
    step, episode = rows.get("step"), rows.get("episode")
    start = starts[episode]
    count = step // update_every + 1  # frames 0, update_every, 2*update_every, ... <= step
    slot = torch.arange(capacity)
    if not pin_first:
        recent = (count - capacity).clamp_min(0)[:, None] + slot[None]
        mask = recent < count[:, None]
        return torch.where(mask, start[:, None] + recent * update_every, torch.full_like(recent, -1)), mask
    # slot 0: first frame; slots 1..: the most recent (capacity - 1) update frames, oldest first
    recent = (count - (capacity - 1)).clamp_min(1)[:, None] + slot[None, :-1]
    frames = torch.cat([torch.zeros_like(step)[:, None], recent * update_every], 1)
    mask = torch.cat([torch.ones_like(step, dtype=torch.bool)[:, None], recent < count[:, None]], 1)
    index = torch.where(mask, start[:, None] + frames, torch.full_like(frames, -1))
    return index, mask


def drawn_episodes(manifest: dict, exclude_tasks=()) -> list[int]:
    """Indices of a cache's episodes a run draws from: every one but those of ``exclude_tasks``."""
    return [i for i, f in enumerate(manifest["files"]) if not task_matches(f["task"], exclude_tasks)]


def trained_on(manifest: dict, exclude_tasks=()) -> dict:
    """What a run with ``exclude_tasks`` trains on (tasks, episodes, rows), recorded in its checkpoints: a cache
    that grows later (DAgger adds each iteration's rollouts to one) does not change what they saw."""
    files = [manifest["files"][i] for i in drawn_episodes(manifest, exclude_tasks)]
    return {"tasks": sorted({f["task"] for f in files}), "episodes": len(files),
            "rows": sum(int(f["length"]) for f in files)}


def task_matches(task: str, names) -> bool:
    """``task`` is one of ``names`` (a name without its ``-vN`` version matches every version)."""
    return any(task == n or task.split("-v")[0] == n.split("-v")[0] for n in names)


class HistorySampler(Sampler):
    """The sampler of ``step_buffer``: single steps of an ``EpisodeDataset``'s storage, each with the
    storage indices of its memory history (``history_indices``: the episode's first frame and the most
    recent frames at the memory rate ``update_every``, ``capacity`` slots; stage 1 samples its window
    as ``capacity = window + 1``).

    ``sample(storage, batch_size)`` returns the current rows' storage indices and, as info,
    ``("history", "index" | "mask")``; ``TensorDictReplayBuffer.sample()`` sets both, and ``"index"``,
    in the batch. Only ``rows`` (the allowed storage rows: ``data.exclude_tasks`` leaves tasks out)
    are drawn, from ``generator`` (seeded with ``seed``; ``shard`` gives data-parallel ranks their
    own rows and seed).

    ``prioritized`` is the fraction of each batch drawn in proportion to each row's most recent loss
    (``update_priority``; prioritized replay without importance weights: the point is to see more of the
    rows the policy gets wrong, e.g. the few steps where only the image tells the action); the rest is
    uniform. Rows never sampled are drawn first (priority 1e3 until their first loss), so every row is
    visited. TorchRL's ``PrioritizedSampler`` does not fit: its sum tree covers the whole storage and
    refuses rows of priority 0 (the excluded tasks, the other ranks' shards), draws the whole batch by
    priority and is not a plain tensor, while the state here (``state_dict``: the generator state and
    one priority per storage row) goes into a checkpoint read with ``torch.load(weights_only=True)``,
    so a resumed run draws the same rows bit for bit."""

    def __init__(self, starts: torch.Tensor, lengths: torch.Tensor, *, update_every: int, capacity: int,
                 pin_first: bool = True, rows: torch.Tensor | None = None, seed: int = 0,
                 prioritized: float = 0.0, batch_size: int | None = None):
        self.starts, self.lengths = starts, lengths
        self.update_every, self.capacity, self.pin_first = update_every, capacity, pin_first
        total = int(lengths.sum())
        episode = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
        self._rows_info = TensorDict({"episode": episode, "step": torch.arange(total) - starts[episode]},
                                     batch_size=[total])
        self.rows = torch.arange(total) if rows is None else rows
        if not len(self.rows):
            raise ValueError("no rows to sample")
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.fraction = prioritized
        self.prioritized = round(prioritized * batch_size) if batch_size else 0  # rows per batch by loss
        self.batch_size = batch_size
        self.priority = torch.zeros(total)  # per storage row: 0 = never drawn (excluded task, other shard)
        self.priority[self.rows] = 1e3      # unseen rows come first

    # the replay buffer's set_rng(generator) / generator= argument sets the generator drawn from
    @property
    def _rng(self) -> torch.Generator:
        return self.generator

    @_rng.setter
    def _rng(self, generator: torch.Generator | None) -> None:
        if generator is not None:
            self.generator = generator

    def _by_loss(self, batch_size: int) -> int:
        return self.prioritized if batch_size == self.batch_size else round(self.fraction * batch_size)

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        k = self._by_loss(batch_size)
        pick = torch.randint(len(self.rows), (batch_size - k,), generator=self.generator)
        index = self.rows[pick]
        if k:
            by_loss = torch.multinomial(self.priority, k, replacement=True, generator=self.generator)
            index = torch.cat([by_loss, index])
        h_index, h_mask = history_indices(self._rows_info[index], self.starts, update_every=self.update_every,
                                          capacity=self.capacity, pin_first=self.pin_first)
        return index, {("history", "index"): h_index, ("history", "mask"): h_mask}

    def _sampleable_count(self, storage, batch_size: int) -> int:
        return len(self.rows)

    def shard(self, rank: int, world: int) -> None:
        """Data-parallel rank ``rank`` of ``world``: draw only every ``world``-th allowed row (from the
        ``rank``-th) with its own generator (seed + rank), so the ranks see different rows."""
        rows = self.rows[rank::world]
        if not len(rows):
            raise ValueError(f"{len(self.rows)} rows cannot be shared by {world} ranks")
        self.priority[self.rows] = 0.0
        self.rows = rows
        self.priority[rows] = 1e3
        self.generator.manual_seed(self.seed + rank)

    def update_priority(self, index: torch.Tensor, priority: torch.Tensor, *, storage=None) -> None:
        """Rows at storage ``index`` had per-sample loss ``priority`` (rows never sampled keep 1e3)."""
        self.priority[torch.as_tensor(index)] = torch.as_tensor(priority).detach().float().cpu().clamp(1e-3, 1e2)

    def state_dict(self) -> dict:
        return {"rng": self.generator.get_state(), "priority": self.priority.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["rng"])
        saved = state.get("priority")
        if saved is not None and saved.shape == self.priority.shape:  # else: an older per-row layout
            self.priority = saved.clone()

    def _empty(self) -> None:  # the cache is read-only: nothing is ever written to this storage
        pass

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "sampler_state.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / "sampler_state.pt", weights_only=True))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(rows={len(self.rows)}, update_every={self.update_every}, "
                f"capacity={self.capacity}, pin_first={self.pin_first}, prioritized={self.prioritized})")


def step_buffer(dataset: EpisodeDataset, *, batch_size: int, schedule=None, update_every: int | None = None,
                capacity: int | None = None, pin_first: bool | None = None, window: int | None = None,
                exclude_tasks=(), prioritized: float = 0.0, seed: int = 0,
                generator: torch.Generator | None = None) -> TensorDictReplayBuffer:
    """(a) single steps, each with the indices of its history at the memory update rate: the replay
    buffer training samples (``HistorySampler`` over ``dataset.storage``).

    The rate and size are those of ``schedule`` (anything with ``update_every``, ``capacity`` and
    ``pin_first``, e.g. the ``MemorySchedule`` of a train config's ``memory`` section); ``update_every``,
    ``capacity`` and ``pin_first`` given here take precedence; ``window`` (stage 1: the recent frames
    besides the first) means ``capacity = window + 1``. ``exclude_tasks`` are never sampled;
    ``prioritized`` is the fraction of each batch drawn by loss (``buffer.update_priority(index, loss)``);
    ``seed`` seeds the sampler's generator, or ``generator`` is the one drawn from.
    ``buffer.sampler.state_dict()`` / ``load_state_dict`` resume the draws exactly."""
    def pick(given, name, default):
        return given if given is not None else getattr(schedule, name, default)

    update_every, pin_first = pick(update_every, "update_every", None), pick(pin_first, "pin_first", True)
    capacity = window + 1 if window is not None else pick(capacity, "capacity", None)
    if update_every is None or capacity is None:
        raise TypeError("step_buffer needs the memory rate and size: schedule=, or update_every= and capacity=")
    keep = drawn_episodes(dataset.manifest, exclude_tasks)
    if not keep:
        raise ValueError(f"data.exclude_tasks {list(exclude_tasks)} leaves no episode in {dataset.path}")
    rows = torch.cat([torch.arange(int(dataset.starts[i]), int(dataset.starts[i] + dataset.lengths[i]))
                      for i in keep])
    sampler = HistorySampler(dataset.starts, dataset.lengths, update_every=update_every, capacity=capacity,
                             pin_first=pin_first, rows=rows, seed=seed, prioritized=prioritized,
                             batch_size=batch_size)
    return TensorDictReplayBuffer(storage=dataset.storage, sampler=sampler, batch_size=batch_size,
                                  generator=generator)


def window_buffer(dataset: EpisodeDataset, *, num_slices: int, window: int) -> TensorDictReplayBuffer:
    """(b) stage-1 samples: slices of ``window`` steps inside one episode, ending at the current step.

    Returns ``[num_slices, window]`` (``("collector", "mask")`` marks real steps: a
    slice may start before its episode, so early steps are sampled as current
    steps too); ``("history", "first_index")`` is the storage index of the
    episode's first frame.
    """
    sampler = SliceSampler(slice_len=window, traj_key="episode", strict_length=False, span=(True, False),
                           output_layout="batch_time", cache_values=True)
    starts = dataset.starts

    def add_first(td):
        td.set(("history", "first_index"), starts[td.get("episode")])
        return td

    return TensorDictReplayBuffer(storage=dataset.storage, sampler=sampler, batch_size=num_slices * window,
                                  transform=add_first)
