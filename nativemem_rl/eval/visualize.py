"""Contact sheets: both camera views of an episode at a few timesteps."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

VIEW_KEYS = {"base": ("observation", "image"), "wrist": ("observation", "wrist_image")}


def key_frames(rollout: TensorDictBase, count: int) -> list[int]:
    """First frame, every stage change, last frame; padded evenly up to ``count``."""
    stages = rollout.get(("next", "stage")).reshape(-1)
    length = stages.shape[0]
    picks = {0, length - 1}
    picks.update((torch.nonzero(stages[1:] != stages[:-1]).reshape(-1) + 1).tolist())
    for t in torch.linspace(0, length - 1, count).round().long().tolist():
        if len(picks) >= count:
            break
        picks.add(t)
    return sorted(picks)[:count] if len(picks) > count else sorted(picks)


def contact_sheet(episodes: list[tuple[str, TensorDictBase]], path: str | Path, frames: int = 6) -> Path:
    """One block of rows per episode (a row per view), one column per key timestep."""
    views = [v for v, k in VIEW_KEYS.items() if k in episodes[0][1].keys(include_nested=True)]
    rows = len(episodes) * len(views)
    fig, axes = plt.subplots(rows, frames, figsize=(1.9 * frames, 2.0 * rows), squeeze=False)
    for e, (title, rollout) in enumerate(episodes):
        rollout = rollout.reshape(-1)
        times = key_frames(rollout, frames)
        for v, view in enumerate(views):
            row = axes[e * len(views) + v]
            images = rollout.get(VIEW_KEYS[view])
            for c, ax in enumerate(row):
                ax.axis("off")
                if c >= len(times):
                    continue
                t = times[c]
                ax.imshow(images[t].permute(1, 2, 0).cpu().numpy())
                stage = int(rollout.get(("next", "stage"))[t])
                ax.set_title(f"{title} {view}\nt={t} stage S{stage}", fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
