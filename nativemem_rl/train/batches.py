"""Sampled dataset rows -> the inputs the stage 0/1/2 losses read.

Works on the flat rows of an ``EpisodeDataset`` (``dataset.data``: one row per
control step with ``"episode"``, ``"step"``, images, state, action) and on rows
sampled by its ``step_buffer``, the replay buffer training samples (which adds the storage ``"index"``
and the ``("history", "index" | "mask")`` of each row's memory frames). Only tensors
are touched here, so the model side never imports the storage side.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY

from ..model.language import Vocabulary


TARGET_KEYS = {"action": "action", "expert": ("expert", "action")}


def action_chunks(data: TensorDictBase, index: torch.Tensor, lengths: torch.Tensor, horizon: int,
                  target: str = "action"):
    """Chunks a_t..a_{t+H-1} (``target``: executed actions or expert labels) of the rows at storage
    ``index``; past the episode end the last action repeats and ``is_pad`` is True. -> ([B, H, A], [B, H])."""
    step = data.get("step")[index]
    length = lengths[data.get("episode")[index]]
    ahead = torch.arange(horizon)
    is_pad = step[:, None] + ahead[None] >= length[:, None]
    last = index + (length - 1 - step)
    rows = torch.minimum(index[:, None] + ahead[None], last[:, None])
    actions = data.get(TARGET_KEYS[target])
    return actions[rows.reshape(-1)].reshape(*rows.shape, -1).float(), is_pad


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's augmentation: each [..., 3, H, W] image moved by up to ``pad`` pixels in x and y (edges replicated)."""
    if pad <= 0:
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    h, w = flat.shape[-2:]
    padded = torch.nn.functional.pad(flat.float(), (pad, pad, pad, pad), mode="replicate").to(flat.dtype)
    dy, dx = torch.randint(0, 2 * pad + 1, (2, flat.shape[0]), generator=generator)
    shifted = torch.stack([padded[i, :, y:y + h, x:x + w] for i, (y, x) in enumerate(zip(dy.tolist(), dx.tolist()))])
    return shifted.reshape(images.shape)


def augment(batch: TensorDictBase, views, *, shift: int = 0, state_dropout: float = 0.0,
            generator: torch.Generator | None = None) -> TensorDictBase:
    """Training-time augmentation of a loss batch, in place: ``random_shift`` of every current view and
    the proprioceptive state zeroed in a ``state_dropout`` fraction of the samples."""
    for view in views if shift else ():
        batch.set(view, random_shift(batch.get(view), shift, generator))
    if state_dropout:
        state = batch.get(("observation", "state"))
        keep = torch.rand(state.shape[0], generator=generator) >= state_dropout
        batch.set(("observation", "state"), state * keep[:, None])
    return batch


def with_current_frame(history_index: torch.Tensor, history_mask: torch.Tensor, index: torch.Tensor):
    """Stage 1 memory = first frame + recent window + the current frame: append the current row
    as one more slot unless it is the most recent history frame already."""
    last = torch.where(history_mask, history_index, torch.full_like(history_index, -1)).max(1).values
    extra_mask = last != index
    return (torch.cat([history_index, index[:, None]], 1),
            torch.cat([history_mask, extra_mask[:, None]], 1))


def history_frames(data: TensorDictBase, history_index: torch.Tensor, history_mask: torch.Tensor,
                   views=(("observation", "image"), ("observation", "wrist_image"))) -> torch.Tensor:
    """[B, K] storage indices -> uint8 frames [B, K, V, 3, H, W] (zeros in empty slots)."""
    flat = history_index.clamp_min(0).reshape(-1)
    frames = torch.stack([data.get(v)[flat] for v in views], 1)
    frames = frames.reshape(*history_index.shape, *frames.shape[1:])
    return frames * history_mask[..., None, None, None, None].to(frames.dtype)


def history_steps(data: TensorDictBase, history_index: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
    step = data.get("step")[history_index.clamp_min(0).reshape(-1)].reshape(history_index.shape)
    return torch.where(history_mask, step, torch.zeros_like(step))


def cached_memory(token_cache: torch.Tensor, history_index: torch.Tensor, history_mask: torch.Tensor):
    """Per-row q̂ cache [N, V, D] -> memory tokens [B, K, V, D] (zeros in empty slots)."""
    tokens = token_cache[history_index.clamp_min(0).reshape(-1)].reshape(*history_index.shape, *token_cache.shape[1:])
    return tokens * history_mask[..., None, None].to(tokens.dtype)


def loss_batch(data: TensorDictBase, rows: TensorDictBase, *, lengths: torch.Tensor, vocabulary: Vocabulary,
               instructions: list[str], horizon: int, max_words: int, memory: str = "none",
               token_cache: torch.Tensor | None = None,
               views=(("observation", "image"), ("observation", "wrist_image")), target: str = "action") -> TensorDict:
    """Rows sampled by ``step_buffer`` -> a TensorDict for ``ActionLoss`` (``memory="none"``),
    ``Stage1MemoryLoss`` (``"frames"``: history + current frame as images) or
    ``Stage2FinetuneLoss`` (``"cached"``: q̂ looked up in ``token_cache``)."""
    index = rows.get("index")
    chunk, is_pad = action_chunks(data, index, lengths, horizon, target)
    words = vocabulary.encode_batch(instructions, max_words)[rows.get("instruction_id")]
    out = TensorDict({"observation": {"state": rows.get(("observation", "state")).float()},
                      ("language", "tokens"): words, ACTION_CHUNK_KEY: chunk, ACTION_IS_PAD_KEY: is_pad},
                     batch_size=rows.batch_size)
    for view in views:
        out.set(view, rows.get(view))
    if ("label", "scene") in rows.keys(include_nested=True):  # where things are: the scene read-out's target
        out.set(("label", "scene"), rows.get(("label", "scene")))
    if ("next", "stage") in data.keys(include_nested=True):  # the stage reached before this step: progress target
        before = data.get(("next", "stage"))[(index - 1).clamp_min(0)].reshape(-1)
        out.set(("label", "stage"), torch.where(rows.get("step").reshape(-1) > 0, before, 0))
    if memory == "none":
        return out
    h_index, h_mask = rows.get(("history", "index")), rows.get(("history", "mask"))
    if memory == "frames":
        h_index, h_mask = with_current_frame(h_index, h_mask, index)
        out.set(("history", "images"), history_frames(data, h_index, h_mask, views))
        out.set(("history", "mask"), h_mask)
        out.set(("history", "step"), history_steps(data, h_index, h_mask))
    elif memory == "cached":
        if token_cache is None:
            raise ValueError("memory='cached' needs a token_cache [rows, V, D]")
        out.set(("memory", "tokens"), cached_memory(token_cache, h_index, h_mask))
        out.set(("memory", "mask"), h_mask)
        out.set(("memory", "step"), history_steps(data, h_index, h_mask))
    else:
        raise ValueError(f"memory must be 'none', 'frames' or 'cached', got {memory!r}")
    return out
