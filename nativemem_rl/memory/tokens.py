"""``MemoryTokens``: the rolling memory-token state of a NativeMEM policy, as a TorchRL transform.

Every ``update_every`` control steps the (frozen) memory tokenizer turns the
current frame of each view into one token; the tokens of an episode live in a
preallocated queue in the TensorDict (never in the transform), so the state
survives ParallelEnv, collectors, replay buffers and partial resets:

=======================  ==============  =============================================
key                      shape           meaning
=======================  ==============  =============================================
("memory", "tokens")     [B, L, V, D]    q̂ of each stored frame-view
("memory", "mask")       [B, L]          which slots hold a frame
("memory", "step")       [B, L]          control step at which each slot was written
("memory", "clock")      [B, 1]          control steps since the episode's reset
=======================  ==============  =============================================

Slot 0 pins the first frame of the episode; slots 1..L-1 are a ring buffer
(slot ``1 + (u - 1) % (L - 1)`` for the ``u``-th update), so the memory rate is
independent of the control and policy rates. With ``pin_first=False`` all L
slots are the ring (slot ``u % L``, the first frame being update 0): a memory
of the last L updates only, the short-horizon ablation.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import Transform

from .schedule import MemorySchedule

TOKENS, MASK, STEP, CLOCK = ("memory", "tokens"), ("memory", "mask"), ("memory", "step"), ("memory", "clock")
DEFAULT_IMAGE_KEYS = (("observation", "image"), ("observation", "wrist_image"))


class MemoryTokens(Transform):
    """Keep a first-frame-pinned ring buffer of memory tokens for every sub-env.

    Args:
        tokenizer: any ``nn.Module`` mapping ``[N, 3, H, W]`` images to ``[N, D]``;
            run in eval mode under ``no_grad``, all envs x views in one forward.
        capacity: slots L (slot 0 = first frame, L-1 ring slots); at least 2.
        update_every: a memory update every this many control steps.
        image_keys: the views, in token order.
    """

    def __init__(self, tokenizer: nn.Module, capacity: int, update_every: int = 1,
                 image_keys=DEFAULT_IMAGE_KEYS, pin_first: bool = True):
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2 (first frame + ring), got {capacity}")
        if update_every < 1:
            raise ValueError(f"update_every must be >= 1, got {update_every}")
        image_keys = [tuple(k) if isinstance(k, (list, tuple)) else k for k in image_keys]
        super().__init__(in_keys=image_keys, out_keys=[TOKENS, MASK, STEP, CLOCK])
        self.tokenizer = tokenizer
        self.capacity, self.update_every, self.pin_first = int(capacity), int(update_every), bool(pin_first)
        self._token_dim: int | None = None

    @classmethod
    def from_schedule(cls, tokenizer: nn.Module, schedule: MemorySchedule) -> "MemoryTokens":
        """The queue a policy trained with ``schedule`` reads (see ``MemorySchedule.from_checkpoint``)."""
        return cls(tokenizer, capacity=schedule.capacity, update_every=schedule.update_every,
                   image_keys=schedule.image_keys or DEFAULT_IMAGE_KEYS, pin_first=schedule.pin_first)

    @property
    def schedule(self) -> MemorySchedule:
        """The schedule this queue runs."""
        return MemorySchedule(self.capacity, self.update_every, self.pin_first, tuple(self.in_keys))

    # -- tokenizer ---------------------------------------------------------------
    @torch.no_grad()
    def encode(self, tensordict: TensorDictBase) -> torch.Tensor:
        """[*B, V, D] tokens of the current frame of every view (batch dims flattened inside)."""
        images = torch.stack([tensordict.get(k) for k in self.in_keys], -4)  # [*B, V, 3, H, W]
        batch = images.shape[:-4]
        flat = images.reshape(-1, *images.shape[-3:])
        training = self.tokenizer.training
        self.tokenizer.eval()
        try:
            tokens = self.tokenizer(flat)
        finally:
            self.tokenizer.train(training)
        return tokens.reshape(*batch, len(self.in_keys), tokens.shape[-1]).float()

    def token_dim(self, image_shape) -> int:
        if self._token_dim is None:
            probe = torch.zeros(1, *image_shape, dtype=torch.uint8)
            training = self.tokenizer.training
            self.tokenizer.eval()
            with torch.no_grad():
                self._token_dim = int(self.tokenizer(probe).shape[-1])
            self.tokenizer.train(training)
        return self._token_dim

    # -- state ---------------------------------------------------------------------
    def _fresh(self, tensordict: TensorDictBase) -> dict:
        first = self.encode(tensordict)  # [*B, V, D]
        batch = first.shape[:-2]
        tokens = first.new_zeros(*batch, self.capacity, *first.shape[-2:])
        tokens[..., 0, :, :] = first
        mask = torch.zeros(*batch, self.capacity, dtype=torch.bool, device=first.device)
        mask[..., 0] = True
        step = torch.zeros(*batch, self.capacity, dtype=torch.long, device=first.device)
        clock = torch.zeros(*batch, 1, dtype=torch.long, device=first.device)
        return {TOKENS: tokens, MASK: mask, STEP: step, CLOCK: clock}

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = self._fresh(tensordict_reset)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        previous = tensordict.get(TOKENS, None) if tensordict is not None else None
        if reset is None or previous is None:
            tensordict_reset.update(fresh)
            return tensordict_reset
        reset = reset.reshape(*tensordict_reset.batch_size).bool()
        for key, value in fresh.items():
            old = tensordict.get(key).to(value.device)
            keep = reset.reshape(*reset.shape, *([1] * (value.ndim - reset.ndim)))
            tensordict_reset.set(key, torch.where(keep, value, old))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        tokens, mask, step = tensordict.get(TOKENS), tensordict.get(MASK), tensordict.get(STEP)
        clock = tensordict.get(CLOCK) + 1
        due = (clock[..., 0] % self.update_every) == 0  # [*B]
        if due.any():  # copy the queue only when it changes; between updates the step shares it
            tokens, mask, step = tokens.clone(), mask.clone(), step.clone()
            new = self.encode(next_tensordict[due]) if due.shape else self.encode(next_tensordict)
            update = clock[..., 0] // self.update_every  # u-th update
            slot = 1 + (update - 1) % (self.capacity - 1) if self.pin_first else update % self.capacity
            rows = due.nonzero(as_tuple=True)
            slots = slot[rows]
            tokens[(*rows, slots)] = new.reshape(-1, *new.shape[-2:]) if rows else new
            mask[(*rows, slots)] = True
            step[(*rows, slots)] = clock[..., 0][rows]
        next_tensordict.update({TOKENS: tokens, MASK: mask, STEP: step, CLOCK: clock})
        return next_tensordict

    # -- specs ---------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        image_spec = observation_spec[self.in_keys[0]]
        batch = observation_spec.shape
        dim = self.token_dim(image_spec.shape[-3:])
        device = image_spec.device
        observation_spec[TOKENS] = Unbounded(shape=(*batch, self.capacity, len(self.in_keys), dim), device=device)
        observation_spec[MASK] = Binary(n=self.capacity, shape=(*batch, self.capacity), dtype=torch.bool,
                                        device=device)
        observation_spec[STEP] = Unbounded(shape=(*batch, self.capacity), dtype=torch.long, device=device)
        observation_spec[CLOCK] = Unbounded(shape=(*batch, 1), dtype=torch.long, device=device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("MemoryTokens keeps an episode state: use it inside a TransformedEnv")
