"""MP4 videos of episodes, encoded with PyAV (the FFmpeg that ships in the ``av`` wheel).

``episode_frames(episode)`` takes a [T] episode TensorDict (as collected, evaluated or read back by
``read_episode``) and returns its T+1 frames, the camera views side by side (base | wrist), uint8
[T+1, 3, H, V*W]. ``write_video(path, frames, fps)`` encodes uint8 [T, 3, H, W] frames as H.264 (libx264)
or, where the wheel has no libx264, MPEG-4 part 2; ``read_video`` decodes a file back (for checks and for
LeRobot datasets). ``write_episode_video`` names the file after the episode's index, last stage and outcome,
e.g. ``episode_000003_S2_success.mp4`` (``fail``: a task failure, ``unfinished``: the time limit), so a folder listing reads as a summary.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from .disk import atomic_file

VIEW_KEYS = (("observation", "image"), ("observation", "wrist_image"))
CODECS = ("libx264", "mpeg4")  # first one the wheel has wins


def video_codec() -> str:
    """The H.264 encoder of the ``av`` wheel, or its MPEG-4 part 2 one where it has none."""
    import av

    for name in CODECS:
        if name in av.codecs_available:
            return name
    raise RuntimeError(f"PyAV {av.__version__} has none of the encoders {CODECS}")


def _even(frames: torch.Tensor) -> torch.Tensor:
    """4:2:0 video needs even sizes: pad the last row / column by repeating it."""
    h, w = frames.shape[-2:]
    pad = (0, w % 2, 0, h % 2)
    if any(pad):
        frames = torch.nn.functional.pad(frames.float(), pad, mode="replicate").to(torch.uint8)
    return frames


def write_video(path: str | Path, frames: torch.Tensor, fps: float = 20, *, crf: int = 18,
                pix_fmt: str = "yuv420p", gop: int | None = None, codec: str | None = None) -> Path:
    """Encode uint8 frames [T, 3, H, W] into ``path`` (one video frame per input frame, frame t at t / fps).

    ``crf``: libx264 quality (0 lossless .. 51; 18 is visually lossless); ``gop``: frames between key frames
    (small for random access, as LeRobot datasets use); odd sizes are padded by one row / column."""
    import av

    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[1] != 3 or frames.shape[0] < 1:
        raise ValueError(f"write_video: expected uint8 [T>=1, 3, H, W] frames, got {frames.dtype} "
                         f"{list(frames.shape)}")
    if pix_fmt == "yuv420p":
        frames = _even(frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    codec = codec or video_codec()
    rate = Fraction(fps).limit_denominator(1000)
    with atomic_file(path, what="video", suffix=".mp4") as tmp:  # the container format goes by the extension
        with av.open(str(tmp), "w") as container:
            stream = container.add_stream(codec, rate=rate)
            stream.height, stream.width = int(frames.shape[2]), int(frames.shape[3])
            stream.pix_fmt = pix_fmt
            options = {"crf": str(crf)} if codec == "libx264" else {}
            if gop is not None:
                options["g"] = str(gop)
            if codec == "mpeg4":
                stream.bit_rate = 4_000_000
            stream.options = options
            stream.time_base = 1 / rate
            for t, chw in enumerate(frames.permute(0, 2, 3, 1).contiguous().numpy()):
                frame = av.VideoFrame.from_ndarray(chw, format="rgb24")
                frame.pts = t
                container.mux(stream.encode(frame))
            container.mux(stream.encode())
    return path


def read_video(path: str | Path) -> torch.Tensor:
    """Every frame of an mp4 as uint8 [T, 3, H, W]."""
    import av

    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    if not frames:
        raise ValueError(f"{path}: no video frames")
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()


def episode_frames(episode: TensorDictBase) -> torch.Tensor:
    """The T+1 frames of a [T] episode (observations 0..T-1 and the last next observation), the camera views
    side by side in the order base | wrist: uint8 [T+1, 3, H, V*W]."""
    keys = episode.keys(include_nested=True)
    views = [torch.cat([episode.get(k), episode.get(("next", *k))[-1:]]) if ("next", *k) in keys
             else episode.get(k) for k in VIEW_KEYS if k in keys]
    if not views:
        raise ValueError("episode_frames: the episode has no camera view (collected with obs_mode='state'?)")
    return torch.cat([v.cpu() for v in views], dim=-1)


def episode_video_name(index: int, stage: int | None = None, outcome: str | None = None) -> str:
    """``episode_000003_S2_success.mp4``: index, last stage, outcome (success | fail | unfinished)."""
    parts = [f"episode_{index:06d}"] + ([f"S{stage}"] if stage is not None else []) + ([outcome] if outcome else [])
    return "_".join(parts) + ".mp4"


def write_episode_video(folder: str | Path, index: int, episode: TensorDictBase, *, fps: float = 20) -> Path:
    """``folder/episode_NNNNNN_S<last stage>_<success|fail|unfinished>.mp4`` of a [T] episode (any leading batch dims
    of size 1 are dropped); frame count T+1, both views side by side."""
    while episode.ndim > 1:
        episode = episode[0]
    nxt = episode.get("next")
    stage = int(nxt.get("stage")[-1]) if "stage" in nxt.keys() else None
    flag = lambda name: name in nxt.keys() and bool(nxt.get(name)[-1])  # noqa: E731
    outcome = "success" if flag("success") else "fail" if flag("fail") else "unfinished"
    return write_video(Path(folder) / episode_video_name(index, stage, outcome), episode_frames(episode), fps)


def write_episode_videos(trajectories: list[TensorDictBase], out: str | Path, *, fps: float = 20,
                         folder: str = "videos") -> list[str]:
    """One mp4 per trajectory (its index read from ``episode_index``) in ``out/folder``; -> the paths relative
    to ``out``, for a report to link."""
    names = []
    for trajectory in trajectories:
        index = int(trajectory.get("episode_index").reshape(-1)[0])
        names.append(write_episode_video(Path(out) / folder, index, trajectory, fps=fps).relative_to(out).as_posix())
    return names


def video_links(names: list[str]) -> str:
    """A Markdown line linking the videos of a report (empty without any)."""
    return ("- videos: " + ", ".join(f"[{Path(n).stem}]({n})" for n in names)) if names else ""


__all__ = ["write_episode_videos", "video_links", "write_video", "read_video", "episode_frames", "write_episode_video", "episode_video_name",
           "video_codec"]
