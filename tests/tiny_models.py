"""Tiny NativeMEM models and synthetic batches shared by test_model.py and test_losses.py."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from nativemem_rl.config_files import load_preset
from nativemem_rl.model.config import NativeMemConfig
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.policy import NativeMemPolicy

# the model.* overrides of the tiny preset (configs/presets/tiny.yaml): the tests' trained tiny model
TINY_MODEL = [o for o in load_preset("tiny")["stages"][0] if o.startswith("model.")]
INSTRUCTIONS = ["press red then blue", "press blue then red", "put the block back"]
TINY = dict(image_size=32, patch_size=16, vision_width=32, vision_depth=1, vision_heads=2, width=32, depth=2,
            heads=2, head_depth=1, chunk_size=4, state_dim=3, max_words=6, mlp_ratio=2.0)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models run fastest single-threaded, the more so on a shared, loaded 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_config(**overrides) -> NativeMemConfig:
    return NativeMemConfig(**{**TINY, **overrides})


def tiny_policy(seed: int = 0, vocabulary: Vocabulary | None = None, **overrides) -> NativeMemPolicy:
    torch.manual_seed(seed)
    return NativeMemPolicy(tiny_config(**overrides), vocabulary or Vocabulary.from_instructions(INSTRUCTIONS))


def random_batch(policy: NativeMemPolicy, n: int, frames: int = 1, seed: int = 0) -> TensorDict:
    """n samples: current views, state, instruction ids, expert chunk, and ``frames`` history frames
    (the last one is the current frame) with their steps."""
    cfg, gen = policy.config, torch.Generator().manual_seed(seed)
    size = cfg.image_size
    images = torch.randint(0, 256, (n, frames, len(cfg.views), 3, size, size), dtype=torch.uint8, generator=gen)
    texts = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(n)]
    td = TensorDict({
        "observation": {"state": torch.randn(n, cfg.state_dim, generator=gen)},
        ("language", "tokens"): policy.tokenize(texts),
        ("vla_action", "chunk"): torch.rand(n, cfg.chunk_size, cfg.action_dim, generator=gen) * 2 - 1,
        ("history", "images"): images,
        ("history", "mask"): torch.ones(n, frames, dtype=torch.bool),
        ("history", "step"): torch.arange(frames).expand(n, frames) * 5,
    }, batch_size=[n])
    for v, name in enumerate(cfg.views):
        td.set(("observation", name), images[:, -1, v])
    return td


def evaluate(loss, td, repeats: int = 16) -> float:
    """The loss on ``repeats`` copies of the batch under a fixed seed (flow matching draws t and noise)."""
    state = torch.random.get_rng_state()
    torch.manual_seed(1234)
    try:
        with torch.no_grad():
            return loss(torch.cat([td] * repeats))["loss_action"].item()
    finally:
        torch.random.set_rng_state(state)


def fit(loss, td, steps: int, lr: float = 3e-3, repeats: int = 2):
    """AdamW on ``loss.trainable_parameters()``; returns (loss before, loss after), both by ``evaluate``."""
    before = evaluate(loss, td)
    optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=lr)
    batch = torch.cat([td] * repeats)
    for _ in range(steps):
        value = loss(batch)["loss_action"]
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
    return before, evaluate(loss, td)


def synthetic_steps(n: int, gen: torch.Generator) -> TensorDict:
    """An episode of ``n`` steps in the shape of a real 32x32 one, as ``write_episode`` takes it (random frames:
    PNG does not shrink them), drawn from ``gen``; it succeeds at its last step."""
    images = torch.randint(0, 256, (n + 1, 3, 32, 32), dtype=torch.uint8, generator=gen)
    state = torch.randn(n + 1, 16, generator=gen)
    flags = torch.zeros(n, 1, dtype=torch.bool)
    last = flags.clone()
    last[-1] = True
    stage = torch.zeros(n, 1, dtype=torch.long)
    return TensorDict({"observation": {"image": images[:-1], "wrist_image": images[:-1].flip(-1), "state": state[:-1]},
                       "action": torch.rand(n, 4, generator=gen) * 2 - 1, "stage": stage, "success": flags,
                       "fail": flags, "done": flags, "terminated": flags, "truncated": flags,
                       "next": {"observation": {"image": images[1:], "wrist_image": images[1:].flip(-1),
                                                "state": state[1:]},
                                "reward": torch.zeros(n, 1), "stage": stage, "success": last, "fail": flags,
                                "done": last, "terminated": last, "truncated": flags}}, [n])


def mount_tmpfs(where: Path, size: int, *, remount: bool = False) -> None:
    """A real filesystem of ``size`` bytes at ``where`` (a tmpfs; ``remount``: resize the one there), for the
    full-disk tests; the test is skipped where none can be mounted (root or CAP_SYS_ADMIN is needed)."""
    options = f"{'remount,' if remount else ''}size={size},mode=0755"
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"no small filesystem can be mounted here ({done.stderr.strip()}); these tests need a tmpfs "
                    "mount (root or CAP_SYS_ADMIN)")


def folder_bytes(folder: Path) -> int:
    """The bytes of every file under ``folder``."""
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
