"""The stage-2 token cache: q̂ of every frame-view of a dataset, computed once by the frozen tokenizer.

Stored next to the dataset cache as ``CACHE/tokens_<hash[:16]>.safetensors``:
one tensor ``q_hat`` [rows, V, D] (row = storage index of the dataset, so
``batches.cached_memory`` looks memory frames up by their history indices),
with metadata naming the tokenizer's full ``weights_hash``, the views and the
dataset's row count and manifest digest. Stage 2 refuses a cache whose
tokenizer hash is not the one of the tokenizer it starts from.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors.torch import safe_open, save_file
from tqdm import tqdm

from .checkpoint import load_checkpoint, weights_hash
from .memory_tokenizer import MemoryTokenizer

FORMAT = "nativemem-token-cache"


class TokenCacheError(ValueError):
    pass


def cache_path(dataset_cache: str | Path, tokenizer_hash: str) -> Path:
    return Path(dataset_cache) / f"tokens_{tokenizer_hash[:16]}.safetensors"


def manifest_digest(dataset_cache: str | Path) -> str:
    return hashlib.sha256((Path(dataset_cache) / "manifest.json").read_bytes()).hexdigest()


def compute_tokens(tokenizer: MemoryTokenizer, dataset, views: tuple[str, ...], *, batch_size: int = 64,
                   progress: bool = False) -> torch.Tensor:
    """q̂ [rows, V, D] of every row of an ``EpisodeDataset`` (eval mode, no grad)."""
    tokenizer.eval()
    rows = len(dataset)
    out = torch.empty(rows, len(views), tokenizer.token_dim)
    with torch.no_grad():
        for start in tqdm(range(0, rows, batch_size), desc="q̂ cache", disable=not progress, unit="batch"):
            stop = min(start + batch_size, rows)
            frames = torch.stack([dataset.data.get(("observation", v))[start:stop] for v in views], 1)
            out[start:stop] = tokenizer(frames)
    return out


def write_token_cache(tokenizer_checkpoint: str | Path, dataset_cache: str | Path, *, batch_size: int = 64,
                      progress: bool = False, force: bool = False) -> dict:
    """Tokenize every frame-view of ``dataset_cache`` with the tokenizer of a stage-1 checkpoint.
    Skips the work when a valid cache for this tokenizer and dataset is already there."""
    from .collectors.dataset import EpisodeDataset

    policy, tokenizer, _ = load_checkpoint(tokenizer_checkpoint)
    if tokenizer is None:
        raise TokenCacheError(f"{tokenizer_checkpoint} holds no memory tokenizer (train stage 1 first)")
    digest = weights_hash(tokenizer)
    path = cache_path(dataset_cache, digest)
    dataset = EpisodeDataset(dataset_cache)
    views = policy.config.views
    if path.is_file() and not force:
        try:
            info = read_token_cache(path, dataset_cache, expect_hash=digest)[1]
            return {**info, "path": str(path), "computed": False}
        except TokenCacheError:
            pass  # stale (dataset rebuilt): recompute
    tokens = compute_tokens(tokenizer, dataset, views, batch_size=batch_size, progress=progress)
    meta = {"format": FORMAT, "tokenizer_hash": digest, "views": json.dumps(list(views)),
            "rows": str(tokens.shape[0]), "dataset_manifest": manifest_digest(dataset_cache),
            "tokenizer_checkpoint": str(Path(tokenizer_checkpoint).resolve())}
    tmp = path.with_name(f".{path.name}.tmp")
    save_file({"q_hat": tokens}, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return {"path": str(path), "tokenizer_hash": digest, "rows": tokens.shape[0], "views": list(views),
            "token_dim": tokens.shape[-1], "computed": True}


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
            "views": json.loads(meta.get("views", "[]")), "token_dim": tokens.shape[-1]}
    return tokens, info


__all__ = ["cache_path", "write_token_cache", "read_token_cache", "compute_tokens", "TokenCacheError"]
