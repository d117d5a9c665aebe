"""A trained Stable-Baselines3 model as a TorchRL policy (TensorDict in, ``"action"`` out)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


class SB3Policy(TensorDictModuleBase):
    """A trained SB3 model as a TorchRL policy: ``in_key`` (numpy, any batch) -> deterministic ``"action"``."""

    def __init__(self, model, in_key=("observation", "state")):
        super().__init__()
        self.model = model
        self.in_keys, self.out_keys = [in_key], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        action, _ = self.model.predict(obs.cpu().numpy(), deterministic=True)
        return tensordict.set("action", torch.as_tensor(action, dtype=torch.float32, device=obs.device)
                              .reshape(*obs.shape[:-1], -1).clamp(-1.0, 1.0))


__all__ = ["SB3Policy"]
