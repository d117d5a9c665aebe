"""The stage-2 token cache: q̂ of every frame-view of a dataset, computed once by the frozen tokenizer.

Stored next to the dataset cache as ``CACHE/tokens_<hash[:16]>.safetensors``:
one tensor ``q_hat`` [rows, V, D] (row = storage index of the dataset, so
``batches.cached_memory`` looks memory frames up by their history indices),
with metadata naming the tokenizer's full ``weights_hash``, the views (the image keys of the
checkpoint's ``MemorySchedule``, which the metadata records whole) and the dataset's row count and
manifest digest. Stage 2 refuses a cache whose
tokenizer hash is not the one of the tokenizer it starts from.

The metadata also holds the cache's episode layout (``episodes``: name, sha256,
start row and length of every episode file of the manifest it was made from).
A rebuild of the dataset keeps the file (``build_cache``) but makes it stale;
the next ``write_token_cache`` copies the rows of every episode whose file is
unchanged and tokenizes only the others. Batches never straddle two episodes,
so an episode's q̂ does not depend on which others are computed beside it and
an update equals a full recompute bit for bit.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors.torch import safe_open, save_file
from tqdm import tqdm

from ..collectors.disk import atomic_file, check_space
from ..memory.schedule import MemorySchedule
from ..model.checkpoint import load_checkpoint, weights_hash
from ..model.memory_tokenizer import MemoryTokenizer

FORMAT = "nativemem-token-cache"
LAYOUT_FIELDS = ("name", "sha256", "start", "length")


class TokenCacheError(ValueError):
    pass


def cache_path(dataset_cache: str | Path, tokenizer_hash: str) -> Path:
    return Path(dataset_cache) / f"tokens_{tokenizer_hash[:16]}.safetensors"


def manifest_digest(dataset_cache: str | Path) -> str:
    return hashlib.sha256((Path(dataset_cache) / "manifest.json").read_bytes()).hexdigest()


def episode_layout(manifest: dict) -> list[dict]:
    """Name, sha256, start row and length of every episode of a dataset manifest."""
    return [{k: f[k] for k in LAYOUT_FIELDS} for f in manifest["files"]]


def _same_file(episode: dict) -> tuple:
    return episode["name"], episode["sha256"], episode["length"]


def compute_tokens(tokenizer: MemoryTokenizer, dataset, views: tuple[str, ...], *, episodes: list[dict] | None = None,
                   out: torch.Tensor | None = None, batch_size: int = 64, progress: bool = False) -> torch.Tensor:
    """q̂ [rows, V, D] of the rows of ``episodes`` (layout entries; default all) of an ``EpisodeDataset``,
    written into ``out`` (eval mode, no grad). Each batch lies inside one episode."""
    tokenizer.eval()
    if episodes is None:
        episodes = episode_layout(dataset.manifest)
    if out is None:
        out = torch.empty(len(dataset), len(views), tokenizer.token_dim)
    batches = [(start, min(start + batch_size, e["start"] + e["length"]))
               for e in episodes for start in range(e["start"], e["start"] + e["length"], batch_size)]
    with torch.no_grad():
        for start, stop in tqdm(batches, desc="q̂ cache", disable=not progress, unit="batch"):
            frames = torch.stack([dataset.data.get(("observation", v))[start:stop] for v in views], 1)
            out[start:stop] = tokenizer(frames)
    return out


def stale_rows(path: Path, tokenizer_hash: str, views: tuple[str, ...]) -> tuple[torch.Tensor, dict[tuple, int]]:
    """(q̂, start row of each episode by (name, sha256, length)) of an outdated cache of this tokenizer;
    nothing where it holds nothing to reuse (unreadable, another tokenizer or views, no episode layout)."""
    nothing = torch.empty(0), {}
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if (meta.get("format") != FORMAT or meta.get("tokenizer_hash") != tokenizer_hash
                    or meta.get("views") != json.dumps(list(views)) or "episodes" not in meta):
                return nothing
            tokens = f.get_tensor("q_hat")
    except Exception:  # safetensors raises its own error types; an unreadable file is recomputed
        return nothing
    try:
        layout = json.loads(meta["episodes"])
        if any(int(e["start"]) + int(e["length"]) > tokens.shape[0] for e in layout):
            raise ValueError(f"an episode ends after the cache's {tokens.shape[0]} rows")
        return tokens, {_same_file(e): int(e["start"]) for e in layout}
    except (ValueError, TypeError, KeyError) as err:
        raise TokenCacheError(f"{path}: metadata 'episodes' is not an episode layout ({err!r}); delete the file "
                              "or rerun cache-tokens with --force") from err


def write_token_cache(tokenizer_checkpoint: str | Path, dataset_cache: str | Path, *, batch_size: int = 64,
                      progress: bool = False, force: bool = False) -> dict:
    """Tokenize every frame-view of ``dataset_cache`` with the tokenizer of a stage-1 checkpoint.
    Skips the work when a valid cache for this tokenizer and dataset is already there; updates a stale one
    (the dataset was rebuilt) by tokenizing only its new and changed episodes. ``force``: all rows anew."""
    from ..collectors.dataset import EpisodeDataset

    _, tokenizer, _ = load_checkpoint(tokenizer_checkpoint)
    if tokenizer is None:
        raise TokenCacheError(f"{tokenizer_checkpoint} holds no memory tokenizer (train stage 1 first)")
    digest = weights_hash(tokenizer)
    path = cache_path(dataset_cache, digest)
    dataset = EpisodeDataset(dataset_cache)
    schedule = MemorySchedule.from_checkpoint(tokenizer_checkpoint)
    views = tuple(key[-1] for key in schedule.image_keys)  # ("observation", view) each
    old, old_starts = torch.empty(0), {}
    if path.is_file() and not force:
        try:
            info = read_token_cache(path, dataset_cache, expect_hash=digest)[1]
            return {**info, "path": str(path), "computed": False, "reused_rows": info["rows"], "computed_rows": 0}
        except TokenCacheError:
            old, old_starts = stale_rows(path, digest, views)
    layout = episode_layout(dataset.manifest)
    tokens = torch.empty(len(dataset), len(views), tokenizer.token_dim)
    # its size is known before any row is computed: q̂ plus the metadata (the layout and a few hashes), written
    # beside the stale file (kept until the new one is whole)
    need = tokens.nbytes + len(json.dumps(layout)) + 16384
    check_space(path, need, what="q̂ token cache")
    todo = []
    for episode in layout:
        start, length = old_starts.get(_same_file(episode)), episode["length"]
        if start is None:
            todo.append(episode)
        else:
            tokens[episode["start"]:episode["start"] + length] = old[start:start + length]
    del old
    compute_tokens(tokenizer, dataset, views, episodes=todo, out=tokens, batch_size=batch_size, progress=progress)
    meta = {"format": FORMAT, "tokenizer_hash": digest, "views": json.dumps(list(views)),
            "rows": str(tokens.shape[0]), "dataset_manifest": manifest_digest(dataset_cache),
            "episodes": json.dumps(layout), "tokenizer_checkpoint": str(Path(tokenizer_checkpoint).resolve()),
            "memory_schedule": json.dumps(schedule.to_dict())}
    with atomic_file(path, need=need, what="q̂ token cache") as tmp:
        save_file({"q_hat": tokens}, str(tmp), metadata=meta)
    computed = sum(e["length"] for e in todo)
    return {"path": str(path), "tokenizer_hash": digest, "rows": tokens.shape[0], "views": list(views),
            "token_dim": tokens.shape[-1], "memory_schedule": schedule.to_dict(), "computed": True, "reused_rows": tokens.shape[0] - computed,
            "computed_rows": computed}


def read_token_cache(path: str | Path, dataset_cache: str | Path, *, expect_hash: str) -> tuple[torch.Tensor, dict]:
    """-> (q̂ [rows, V, D], info); a cache from another tokenizer or dataset is refused, naming both."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"token cache {path} does not exist; run `nativemem cache-tokens --tokenizer "
                                f"STAGE1_CKPT --data {dataset_cache}`")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tokens = f.get_tensor("q_hat")
    except Exception as err:  # safetensors raises its own error types
        raise TokenCacheError(f"{path} is not a readable token cache ({err})") from err
    if meta.get("format") != FORMAT:
        raise TokenCacheError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("tokenizer_hash") != expect_hash:
        raise TokenCacheError(f"{path} was made by tokenizer {meta.get('tokenizer_hash')}, but this run's "
                              f"tokenizer is {expect_hash}; rerun cache-tokens with this tokenizer")
    if meta.get("dataset_manifest") != manifest_digest(dataset_cache):
        raise TokenCacheError(f"{path} was made from another build of {dataset_cache}; rerun cache-tokens")
    info = {"tokenizer_hash": meta["tokenizer_hash"], "rows": tokens.shape[0],
            "views": json.loads(meta.get("views", "[]")), "token_dim": tokens.shape[-1],
            "memory_schedule": json.loads(meta.get("memory_schedule", "null"))}
    return tokens, info


__all__ = ["cache_path", "write_token_cache", "read_token_cache", "compute_tokens", "episode_layout", "stale_rows",
           "TokenCacheError"]
