"""LeRobotDataset v3.0 out of and into MCAP episode folders, without the ``lerobot`` package.

``lerobot`` 0.4.4 cannot be imported next to this project's torch (it pins torch < 2.11 and imports
``torchvision`` and ``datasets`` at import time), and TorchRL's ``LeRobotExperienceReplay`` reads only hub
snapshots through ``datasets``; so the layout is written and read here with pyarrow and PyAV, following
``lerobot/datasets/utils.py`` and ``lerobot_dataset.py`` of lerobot 0.4.4 (``CODEBASE_VERSION = "v3.0"``)::

    meta/info.json                          codebase_version, fps, features, data_path, video_path, totals
    meta/stats.json                         per feature: min, max, mean, std, count, q01..q99 (images per
                                            channel in [0, 1], shape [3, 1, 1])
    meta/tasks.parquet                      task_index, the task string as the (pandas) index
    meta/episodes/chunk-000/file-000.parquet  episode_index, tasks, length, data/*, videos/<key>/*,
                                            dataset_from_index / dataset_to_index, stats/<key>/<stat>
    data/chunk-000/file-000.parquet         one row per frame: the features + timestamp, frame_index,
                                            episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4     every episode's frames back to back, frame i at i / fps

A row is frame ``t`` of an episode with the action taken there and that step's outcome (``next.reward``,
``next.done``, ``next.success``, ...): T rows for a T-step episode, so the last observation after the last
step (which the training cache never reads) is not stored; ``read_lerobot_episode`` repeats the last frame
for it. Features: ``observation.images.base`` / ``observation.images.wrist`` (videos), ``observation.state``,
``action``, ``expert.action`` and ``label.scene`` where the episodes have them, the step outcomes. Each
episode's MCAP metadata is kept in the episode table's ``nativemem/meta`` column (JSON), so a dataset
exported here builds the same training cache as its MCAP folder (images within the video codec's error).

A LeRobot dataset from elsewhere is read with the common names: the first two video (or image) features are
the base and wrist views, ``observation.state`` and ``action`` are required, the step outcomes default to
"not done, no success" except ``next.done`` on the last frame; the task string is the instruction.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict

from .frames_later import check_has_frames
from .mcap_episodes import read_episode
from .video import read_video, write_video

CODEBASE_VERSION = "v3.0"
INFO_PATH, STATS_PATH, TASKS_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
DEFAULT_FEATURES = {name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
META_COLUMN = "nativemem/meta"

VIDEO_KEYS = {("observation", "image"): "observation.images.base",
              ("observation", "wrist_image"): "observation.images.wrist"}
VECTOR_KEYS = {("observation", "state"): "observation.state", "action": "action",
               ("expert", "action"): "expert.action", ("label", "scene"): "label.scene"}
STEP_KEYS = {("next", "reward"): ("next.reward", "float32"), ("next", "done"): ("next.done", "bool"),
             ("next", "terminated"): ("next.terminated", "bool"), ("next", "truncated"): ("next.truncated", "bool"),
             ("next", "success"): ("next.success", "bool"), ("next", "fail"): ("next.fail", "bool"),
             ("next", "stage"): ("next.stage", "int64")}
ROOT_STEP_FIELDS = ("stage", "success", "fail", "done", "terminated", "truncated")  # root[t] = next[t-1]


def is_lerobot_dataset(path: str | Path) -> bool:
    return (Path(path) / INFO_PATH).is_file()


# -- writing -----------------------------------------------------------------------------------------------
def _stats(values: np.ndarray, image: bool = False) -> dict:
    """LeRobot's per-feature statistics (``compute_stats.get_feature_stats``): images per channel in [0, 1]."""
    if image:  # [N, 3, H, W] uint8
        flat = values.transpose(1, 0, 2, 3).reshape(values.shape[1], -1).T.astype(np.float64) / 255.0
        shape = (-1, 1, 1)
    else:
        flat = values.reshape(len(values), -1).astype(np.float64)
        shape = (-1,)
    out = {"min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0)}
    out.update({f"q{int(q * 100):02d}": np.quantile(flat, q, axis=0) for q in QUANTILES})
    out = {k: v.reshape(shape).tolist() for k, v in out.items()}
    out["count"] = [int(len(values))]
    return out


def _column(values: np.ndarray):
    import pyarrow as pa

    if values.ndim == 1:
        return pa.array(values)
    flat = pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _tasks_table(tasks: list[str]):
    """``meta/tasks.parquet`` as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``."""
    import pyarrow as pa

    pandas_meta = {"index_columns": ["__index_level_0__"],
                   "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                       "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def export_lerobot(src: str | Path, out: str | Path, *, fps: float | None = None, crf: int = 10,
                   pix_fmt: str = "yuv444p", robot_type: str = "panda") -> dict:
    """Write the MCAP episode folder ``src`` as a LeRobotDataset v3.0 at ``out`` (a new or empty folder).

    Videos are H.264 (``crf`` 10, 4:4:4 chroma by default: the 64-pixel frames keep their colours; pass
    ``pix_fmt="yuv420p"`` for players that need 4:2:0), key frames every 2 frames as LeRobot encodes them.
    -> the ``info.json`` written."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    src, out = Path(src), Path(out)
    files = sorted(src.glob("episode_*.mcap"))
    if not files:
        raise FileNotFoundError(f"{src}: no episode_*.mcap files to export")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty folder; give a new one")
    episodes = [read_episode(p) for p in files]
    for path, (_, meta) in zip(files, episodes):
        check_has_frames(path, meta)  # a --render-later episode: no frames to export yet
    fps = fps or float(episodes[0][1].get("control_freq", 20))
    common = lambda keys: [k for k in keys if all(k in td.keys(include_nested=True) for td, _ in episodes)]  # noqa: E731
    video_keys, vector_keys, step_keys = common(VIDEO_KEYS), common(VECTOR_KEYS), common(STEP_KEYS)
    scene_width = max((td.get(("label", "scene")).shape[-1] for td, _ in episodes), default=0) \
        if ("label", "scene") in vector_keys else 0
    tasks = list(dict.fromkeys(meta.get("instruction", "") or meta["task"] for _, meta in episodes))
    tmp = out.with_name(f".{out.name}.exporting")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    columns: dict[str, list] = {}
    episode_rows, frames_by_key, start = [], {VIDEO_KEYS[k]: [] for k in video_keys}, 0

    def vector(td, key):
        v = td.get(key).float()
        if key == ("label", "scene") and v.shape[-1] < scene_width:  # tasks label different numbers of things
            v = torch.nn.functional.pad(v, (0, scene_width - v.shape[-1]), value=float("nan"))
        return v.numpy()

    for episode_index, (td, meta) in enumerate(episodes):
        length, task = td.shape[0], meta.get("instruction", "") or meta["task"]
        values = {"timestamp": (np.arange(length) / fps).astype(np.float32),
                  "frame_index": np.arange(length, dtype=np.int64),
                  "episode_index": np.full(length, episode_index, np.int64),
                  "index": np.arange(start, start + length, dtype=np.int64),
                  "task_index": np.full(length, tasks.index(task), np.int64)}
        values.update({VECTOR_KEYS[k]: vector(td, k) for k in vector_keys})
        values.update({STEP_KEYS[k][0]: td.get(k).reshape(length).numpy().astype(STEP_KEYS[k][1])
                       for k in step_keys})
        for name, v in values.items():
            columns.setdefault(name, []).append(v)
        row = {"episode_index": episode_index, "tasks": [task], "length": length,
               "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": start, "dataset_to_index": start + length}
        for key in video_keys:
            name, frames = VIDEO_KEYS[key], td.get(key)
            offset = sum(len(f) for f in frames_by_key[name])
            row.update({f"videos/{name}/chunk_index": 0, f"videos/{name}/file_index": 0,
                        f"videos/{name}/from_timestamp": offset / fps,
                        f"videos/{name}/to_timestamp": (offset + length) / fps})
            frames_by_key[name].append(frames)
            row.update({f"stats/{name}/{s}": v for s, v in _stats(frames.numpy(), image=True).items()})
        for name in [VECTOR_KEYS[k] for k in vector_keys] + [STEP_KEYS[k][0] for k in step_keys]:
            row.update({f"stats/{name}/{s}": v for s, v in _stats(values[name]).items()})
        scene = td.get(("label", "scene")).shape[-1] if ("label", "scene") in vector_keys else None
        row[META_COLUMN] = json.dumps({**meta, "scene_width": scene})
        episode_rows.append(row)
        start += length

    features = {}
    for key in video_keys:
        _, c, h, w = episodes[0][0].get(key).shape
        features[VIDEO_KEYS[key]] = {"dtype": "video", "shape": [int(h), int(w), int(c)],
                                     "names": ["height", "width", "channels"]}
    for key in vector_keys:
        width = columns[VECTOR_KEYS[key]][0].shape[-1]
        features[VECTOR_KEYS[key]] = {"dtype": "float32", "shape": [int(width)], "names": None}
    for key in step_keys:
        features[STEP_KEYS[key][0]] = {"dtype": STEP_KEYS[key][1], "shape": [1], "names": None}
    features.update(DEFAULT_FEATURES)

    data = {name: np.concatenate(parts) for name, parts in columns.items()}
    (tmp / DATA_PATH.format(chunk_index=0, file_index=0)).parent.mkdir(parents=True)
    pq.write_table(pa.table({name: _column(v) for name, v in data.items()}),
                   tmp / DATA_PATH.format(chunk_index=0, file_index=0))
    episodes_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), episodes_path)
    pq.write_table(_tasks_table(tasks), tmp / TASKS_PATH)
    stats = {}
    for name, parts in frames_by_key.items():
        frames = torch.cat(parts)
        path = write_video(tmp / VIDEO_PATH.format(video_key=name, chunk_index=0, file_index=0), frames, fps,
                           crf=crf, pix_fmt=pix_fmt, gop=2)
        stats[name] = _stats(frames.numpy(), image=True)
        features[name]["info"] = _video_info(path, fps)
    for name in features:
        if name not in stats and features[name]["dtype"] != "video":
            stats[name] = _stats(data[name])
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": start, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps if fps != int(fps) else int(fps),
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video_keys else None, "features": features}
    (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
    (tmp / STATS_PATH).write_text(json.dumps(stats, indent=4))
    if out.exists():
        out.rmdir()
    tmp.rename(out)
    return info


def _video_info(path: Path, fps: float) -> dict:
    """``features[key]["info"]`` as LeRobot's ``video_utils.get_video_info`` records it."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {"video.height": stream.height, "video.width": stream.width,
                "video.codec": stream.codec_context.codec.canonical_name if hasattr(stream, "codec_context")
                else stream.codec.canonical_name,
                "video.pix_fmt": stream.pix_fmt, "video.is_depth_map": False, "video.fps": int(round(fps)),
                "video.channels": 3, "has_audio": False}


def export_cmd(args) -> int:
    """``nativemem dataset export --format lerobot DATA OUT``."""
    out = args.dest or args.out
    if not out:
        raise SystemExit("dataset export needs the new dataset folder: nativemem dataset export --format lerobot DATA OUT")
    info = export_lerobot(args.dir, out)
    print(f"LeRobotDataset {info['codebase_version']} {out}: {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames, {info['total_tasks']} task(s), features {sorted(info['features'])}")
    return 0


# -- reading -----------------------------------------------------------------------------------------------
class LeRobotSource:
    """A LeRobotDataset v3 folder, read episode by episode as ``read_episode`` reads MCAP files."""

    def __init__(self, root: str | Path):
        import pyarrow.parquet as pq

        self.root = Path(root)
        self.info = json.loads((self.root / INFO_PATH).read_text())
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise ValueError(f"{self.root}: LeRobot dataset {version or 'of unknown version'}; this reader "
                             f"reads {CODEBASE_VERSION} (convert it with lerobot's v30 conversion script)")
        self.fps = float(self.info["fps"])
        features = self.info["features"]
        views = [k for k, f in features.items() if f.get("dtype") == "video"]
        names = list(VIDEO_KEYS.values())
        self.views = [k for k in names if k in views] or views[:2]
        rows = []
        for path in sorted((self.root / "meta" / "episodes").rglob("*.parquet")):
            rows.extend(pq.read_table(path).to_pylist())
        self.episodes = sorted(rows, key=lambda r: int(r["episode_index"]))
        self.tasks = {}
        if (self.root / TASKS_PATH).is_file():
            for row in pq.read_table(self.root / TASKS_PATH).to_pylist():
                self.tasks[int(row["task_index"])] = row.get("task", row.get("__index_level_0__"))
        self._data: dict[Path, dict] = {}
        self._videos: dict[Path, torch.Tensor] = {}
        missing = [k for k in ("observation.state", "action") if k not in features]
        if missing:
            raise ValueError(f"{self.root}: LeRobot dataset lacks the features {missing}")

    def __len__(self) -> int:
        return len(self.episodes)

    def name(self, i: int) -> str:
        return f"lerobot_episode_{int(self.episodes[i]['episode_index']):06d}"

    def files(self) -> list[Path]:
        """Every file the episodes are read from (a change in any of them changes every episode's digest)."""
        return sorted(p for p in self.root.rglob("*") if p.is_file() and not p.name.startswith("."))

    def _table(self, path: Path) -> dict:
        import pyarrow.parquet as pq

        if path not in self._data:
            self._data[path] = {name: pq.read_table(path, columns=[name]).column(0).combine_chunks()
                                for name in pq.read_schema(path).names}
        return self._data[path]

    def _video(self, path: Path) -> torch.Tensor:
        if path not in self._videos:
            self._videos = {path: read_video(path)}  # one decoded file at a time
        return self._videos[path]

    def read(self, i: int) -> tuple[TensorDict, dict]:
        """Episode ``i`` as the [T] TensorDict ``read_episode`` returns, plus its metadata."""
        row = self.episodes[i]
        start, stop = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        path = self.root / self.info["data_path"].format(chunk_index=int(row["data/chunk_index"]),
                                                         file_index=int(row["data/file_index"]))
        table = self._table(path)
        index = table["index"].to_numpy()
        first = int(np.searchsorted(index, start))
        rows = slice(first, first + (stop - start))
        length = stop - start

        def column(name, dtype=None):
            import pyarrow as pa

            values = table[name].slice(rows.start, length)
            if pa.types.is_fixed_size_list(values.type) or pa.types.is_list(values.type):
                arr = values.flatten().to_numpy(zero_copy_only=False).reshape(length, -1)
            else:
                arr = values.to_numpy(zero_copy_only=False).reshape(length, 1)
            return torch.from_numpy(np.array(arr, dtype=dtype) if dtype else np.array(arr))

        meta = json.loads(row[META_COLUMN]) if row.get(META_COLUMN) else {}
        task = self.tasks.get(int(column("task_index")[0, 0]), (row.get("tasks") or [""])[0])
        meta = {"task": self.info.get("robot_type") or "lerobot", "episode_index": int(row["episode_index"]),
                "seed": None, "instruction": task, **meta, "length": length}
        td, nxt = TensorDict({}, batch_size=[length]), TensorDict({}, batch_size=[length])
        for key, name in zip(VIDEO_KEYS, self.views):
            video = self.root / self.info["video_path"].format(
                video_key=name, chunk_index=int(row[f"videos/{name}/chunk_index"]),
                file_index=int(row[f"videos/{name}/file_index"]))
            offset = int(round(float(row[f"videos/{name}/from_timestamp"]) * self.fps))
            h, w = self.info["features"][name]["shape"][:2]
            frames = self._video(video)[offset:offset + length, :, :h, :w]
            if frames.shape[0] != length:
                raise ValueError(f"{video}: {frames.shape[0]} frames for episode {row['episode_index']} "
                                 f"(frames {offset}..{offset + length - 1}), expected {length}")
            td.set(key, frames)
            nxt.set(key, torch.cat([frames[1:], frames[-1:]]))  # no frame after the last step is stored
        for key, name in VECTOR_KEYS.items():
            if name in table:
                values = column(name, np.float32)
                if key == ("label", "scene") and meta.get("scene_width") is not None:
                    values = values[:, :meta["scene_width"]]
                td.set(key, values)
        state = td.get(("observation", "state"))
        nxt.set(("observation", "state"), torch.cat([state[1:], state[-1:]]))
        last = torch.zeros(length, 1, dtype=torch.bool)
        last[-1] = True
        defaults = {"next.reward": torch.zeros(length, 1), "next.done": last, "next.terminated": last.clone(),
                    "next.truncated": torch.zeros_like(last), "next.success": torch.zeros_like(last),
                    "next.fail": torch.zeros_like(last), "next.stage": torch.zeros(length, 1, dtype=torch.int64)}
        for (_, field), (name, dtype) in STEP_KEYS.items():
            values = column(name, dtype) if name in table else defaults[name]
            nxt.set(field, values.to(getattr(torch, dtype)))
            if field in ROOT_STEP_FIELDS:  # the state after reset: stage 0, nothing done
                td.set(field, torch.cat([torch.zeros_like(values[:1]), values[:-1]]).to(getattr(torch, dtype)))
        td.set("next", nxt)
        td.set("language_instruction", NonTensorStack.from_list([meta["instruction"]] * length))
        meta.setdefault("success", bool(nxt.get("success")[-1]))
        meta.setdefault("views", [])
        return td, meta


__all__ = ["export_lerobot", "export_cmd", "LeRobotSource", "is_lerobot_dataset", "CODEBASE_VERSION"]
