"""Model checkpoints: weights in safetensors, config and vocabulary in JSON; nothing is ever unpickled.

A checkpoint is a folder::

    model.safetensors   "policy.<name>" and (optionally) "tokenizer.<name>" tensors
    config.json         {"format", "version", "model": NativeMemConfig, "has_tokenizer", "extra"}
    vocabulary.json     the instruction word list (index = id)

Loading checks the format and version, then every tensor's presence and shape
against the model the config builds; a mismatch names the tensor.

``config.json`` (written last) records the SHA-256 of ``model.safetensors`` and
``vocabulary.json`` under ``"sha256"``; loading checks both before reading them, so
a damaged or altered file is an error naming it (safetensors itself checks only the
header, not the tensor bytes). A checkpoint written before checksums were recorded
(no ``"sha256"``) still loads, with a warning that it cannot be verified.

Each file is written under a temporary name and renamed once complete (``collectors.disk``), the weights'
size checked against the free space first: a full disk is a ``DiskFullError`` naming the file, and leaves
the previous file. (A training run writes the whole folder under a temporary name: ``train.checkpointing``.)
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
import warnings
from pathlib import Path
from typing import NamedTuple

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from ..collectors.disk import atomic_file, check_space
from .config import NativeMemConfig
from .language import Vocabulary
from .memory_tokenizer import MemoryTokenizer
from .policy import NativeMemPolicy

FORMAT, VERSION = "nativemem-checkpoint", 1
WEIGHTS, CONFIG, VOCABULARY = "model.safetensors", "config.json", "vocabulary.json"
CHECKED = (WEIGHTS, VOCABULARY)  # the files whose SHA-256 config.json records
# beside a shipped model (``nativemem ship``): the training seeds of its whole chain, and its card (CPU-hours)
SEEDS_FILE, CARD_JSON = "training_seeds.json", "card.json"


class CheckpointError(ValueError):
    pass


@functools.cache
def source_commit() -> str:
    """The git commit of the code this process runs (``unknown`` outside a checkout), with ``-dirty`` when the
    checkout has uncommitted changes: a checkpoint records it, so a model card names the code that trained it."""
    where = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=where).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True, cwd=where).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def _tensors(prefix: str, module: nn.Module) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}


def weights_hash(module: nn.Module) -> str:
    """SHA-256 over names, shapes and bytes of a module's weights (tags caches made with it)."""
    digest = hashlib.sha256()
    for name, value in sorted(module.state_dict().items()):
        value = value.detach().cpu().contiguous()
        digest.update(f"{name}:{list(value.shape)}:{value.dtype}".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _write(path: Path, write, need: int | None = None) -> None:
    with atomic_file(path, need=need, what="checkpoint") as tmp:  # a full disk leaves the previous file
        write(tmp)


def checkpoint_bytes(policy: NativeMemPolicy, tokenizer: MemoryTokenizer | None = None) -> int:
    """About what ``save_checkpoint`` writes: the weights plus a margin for the header and the JSON files."""
    modules = [policy] + ([tokenizer] if tokenizer is not None else [])
    return sum(v.nbytes for m in modules for v in m.state_dict().values()) + 1_000_000


def save_checkpoint(folder: str | Path, policy: NativeMemPolicy, tokenizer: MemoryTokenizer | None = None, *,
                    extra: dict | None = None) -> Path:
    """Write policy (+ tokenizer) weights, the model config and the vocabulary; ``extra`` is any JSON."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = _tensors("policy", policy)
    if tokenizer is not None:
        tensors.update(_tensors("tokenizer", tokenizer))
    meta = {"format": FORMAT, "version": VERSION, "model": policy.config.to_dict(),
            "has_tokenizer": tokenizer is not None, "extra": extra or {}}
    if tokenizer is not None:
        meta["tokenizer_pool"] = tokenizer.pool
    check_space(folder, checkpoint_bytes(policy, tokenizer), what="checkpoint")  # before any file is written
    _write(folder / WEIGHTS, lambda p: save_file(tensors, str(p), metadata={"format": FORMAT,
                                                                            "version": str(VERSION)}),
           need=sum(t.nbytes for t in tensors.values()))
    _write(folder / VOCABULARY, lambda p: policy.vocabulary.save(p))
    meta["sha256"] = {name: file_sha256(folder / name) for name in CHECKED}
    _write(folder / CONFIG, lambda p: p.write_text(json.dumps(meta, indent=2)))  # last: it vouches for the others
    return folder


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def verify_files(folder: str | Path, meta: dict, names=None) -> None:
    """Check the files of a checkpoint against the SHA-256 its config.json records; a mismatch names the file.
    A checkpoint without recorded checksums (written by an older version) is loaded with a warning."""
    folder = Path(folder)
    sums = meta.get("sha256")
    if sums is None:
        warnings.warn(f"{folder / CONFIG} records no checksums (an older checkpoint): its files are not verified",
                      stacklevel=3)
        return
    for name in names or CHECKED:
        path = folder / name
        if name not in sums:
            raise CheckpointError(f"{folder / CONFIG} records no checksum of {name}")
        if not path.is_file():
            raise CheckpointError(f"{path} is missing")
        if file_sha256(path) != sums[name]:
            raise CheckpointError(f"{path} is damaged or was altered: its SHA-256 differs from the one recorded "
                                  f"in {folder / CONFIG} when it was saved")


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """safetensors only: a pickle or any other file is refused, never executed."""
    path = Path(path)
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{path} is not a readable safetensors file ({err}); "
                              "checkpoints are never unpickled") from err


def load_weights(module: nn.Module, tensors: dict[str, torch.Tensor], prefix: str, *, source: str = "") -> None:
    """Copy ``prefix.<name>`` tensors into ``module``; missing, unexpected or misshapen tensors are named."""
    own = module.state_dict()
    given = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    where = f" in {source}" if source else ""
    missing = sorted(set(own) - set(given))
    if missing:
        raise CheckpointError(f"tensor {prefix}.{missing[0]} missing{where} ({len(missing)} missing in all)")
    unexpected = sorted(set(given) - set(own))
    if unexpected:
        raise CheckpointError(f"unexpected tensor {prefix}.{unexpected[0]}{where} ({len(unexpected)} in all)")
    for name, value in own.items():
        if given[name].shape != value.shape:
            raise CheckpointError(f"tensor {prefix}.{name}{where} has shape {list(given[name].shape)}, "
                                  f"the model expects {list(value.shape)}")
    module.load_state_dict(given, strict=True)


def read_meta(folder: str | Path) -> dict:
    path = Path(folder) / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{folder} is not a checkpoint (no {CONFIG})")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from err
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {meta.get('version')!r}, this code reads {VERSION}")
    return meta


def weights_sha256(meta: dict) -> str | None:
    """The SHA-256 a checkpoint's ``config.json`` (``meta``) records for its weights (None: an older one records
    none): which weights a rollout came from, and the start (``stage.init``) a run records as
    ``extra.init_sha256``, so a walk down the chain can tell a start replaced after the run trained from it."""
    return meta.get("sha256", {}).get(WEIGHTS)


def lineage(folder: str | Path) -> list[tuple[Path, dict]]:
    """``folder`` and every checkpoint its training started from (``stage.init``), nearest first, with its meta."""
    chain, seen, current = [], set(), Path(folder)
    while current is not None and str(current) not in seen:
        seen.add(str(current))
        meta = read_meta(current)
        chain.append((current, meta))
        init = meta.get("extra", {}).get("train_config", {}).get("stage", {}).get("init") or ""
        current = Path(init) if init else None
    return chain


class ShippedLineage(NamedTuple):
    """A checkpoint's chain down to its first shipped model (a folder with a card, from ``nativemem ship``)."""
    walked: list[tuple[Path, dict]]  # the checkpoints above the shipped model, nearest first, with their meta
    shipped: Path | None             # the shipped model's folder; None: the chain has none
    card: dict                       # its card ({} without one)
    row: int                         # the row of ``card["chain"]`` the walk joins at: the card counts from there


def shipped_lineage(folder: str | Path) -> ShippedLineage:
    """``folder``'s chain down to its first shipped model, which covers everything below it.

    The row is 0 unless the card's chain lists a checkpoint already walked: a chain that started from
    ``models/X`` whose folder was later replaced by the ship of that same chain (DAgger from the stage 2 model,
    shipped back under its name). The walk then stops before that checkpoint, and the card's rows above it (later
    checkpoints than this chain's) are not this chain's.

    A start replaced in any other way (its weights differ from those the checkpoint above recorded when it trained
    from it, and it is no ship of this chain) is a ``CheckpointError``: its CPU-hours and training seeds would be
    another model's."""
    walked: list[tuple[Path, dict]] = []
    recorded = None  # the start's weights checksum that the checkpoint above recorded when it trained from it
    for current, meta in lineage(folder):
        if (current / CARD_JSON).is_file():
            card = json.loads((current / CARD_JSON).read_text())
            rows = {Path(s["checkpoint"]).resolve(): i for i, s in enumerate(card.get("chain", []))}
            for j, (checkpoint, _) in enumerate(walked):
                if checkpoint.resolve() in rows:
                    return ShippedLineage(walked[:j], current, card, rows[checkpoint.resolve()])
            _same_start(walked, current, meta, recorded)
            return ShippedLineage(walked, current, card, 0)
        _same_start(walked, current, meta, recorded)
        walked.append((current, meta))
        recorded = meta.get("extra", {}).get("init_sha256")
    return ShippedLineage(walked, None, {}, 0)


def _same_start(walked: list[tuple[Path, dict]], start: Path, meta: dict, recorded: str | None) -> None:
    now = weights_sha256(meta)
    if recorded is not None and now != recorded:
        raise CheckpointError(f"{start} was replaced after {walked[-1][0]} trained from it (its weights' sha256 was "
                              f"{recorded[:12]}, is {str(now)[:12]}): the chain below it is another model's; "
                              f"restore {start} or walk from a checkpoint trained on the new one")


def load_checkpoint(folder: str | Path) -> tuple[NativeMemPolicy, MemoryTokenizer | None, dict]:
    """-> (policy, tokenizer or None, the config.json contents)."""
    folder = Path(folder)
    meta = read_meta(folder)
    try:
        config = NativeMemConfig.from_dict(meta["model"])
        vocabulary = Vocabulary.load(folder / VOCABULARY)
    except (KeyError, TypeError, ValueError, OSError) as err:
        raise CheckpointError(f"{folder}: {err}") from err
    tensors = read_tensors(folder / WEIGHTS)  # refuses anything but safetensors before the checksum is looked at
    verify_files(folder, meta)
    policy = NativeMemPolicy(config, vocabulary)
    load_weights(policy, tensors, "policy", source=str(folder / WEIGHTS))
    tokenizer = None
    if meta.get("has_tokenizer"):
        tokenizer = MemoryTokenizer.from_policy(policy, meta.get("tokenizer_pool", "query"))
        load_weights(tokenizer, tensors, "tokenizer", source=str(folder / WEIGHTS))
    return policy, tokenizer, meta
