"""Scripted experts as TensorDict policies reading ("privileged", ...) keys."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..tasks.common import RETURN_STEPS


class ScriptedExpert(TensorDictModuleBase):
    """Closed-loop expert: each action is computed from the current privileged state.

    The task records its own progress (stage, original pad, presses), so the expert
    keeps no episode state and can label any state a learner reaches; after
    ``env.set_state_dict`` (which restores that progress too) its next action is
    the one of the restored moment.

    ``memory_free=True`` gives the same expert denied the recorded progress that the
    current scene does not show: at each decision point it draws a uniform guess
    (kept until the next decision point), which is what a policy acting on the
    current state alone can do at best. That guess is the expert's, not the env's:
    a restored state keeps the current guess until the next decision point.
    """

    #: privileged fields this expert reads
    fields: tuple[str, ...] = ()

    def __init__(self, memory_free: bool = False, seed: int = 0, action_key="action"):
        super().__init__()
        self.memory_free = memory_free
        self.in_keys = [("privileged", f) for f in self.fields]
        self.out_keys = [action_key]
        self._generator = torch.Generator().manual_seed(seed)
        self._guess: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        priv = tensordict.get("privileged")
        batch = tensordict.batch_size
        flat = {f: priv.get(f).reshape(-1, *priv.get(f).shape[len(batch):]) for f in self.fields}
        action = self.act(flat).clamp(-1.0, 1.0)
        tensordict.set(self.out_keys[0], action.reshape(*batch, -1))
        return tensordict

    def act(self, p: dict) -> torch.Tensor:
        raise NotImplementedError

    # -- memory-free guesses ---------------------------------------------------
    def at_decision(self, p: dict) -> torch.Tensor:
        """[B] bool: this step ends the wait at the neutral pose (the decision point)."""
        return p["steps_since_event"][:, 0] == RETURN_STEPS + p["delay_steps"][:, 0]

    def waiting(self, p: dict) -> torch.Tensor:
        return p["steps_since_event"][:, 0] < RETURN_STEPS + p["delay_steps"][:, 0]

    def guess(self, p: dict, num_options: int) -> torch.Tensor:
        """[B] long: a uniform guess re-drawn at every decision point."""
        n = p["tcp_pos"].shape[0]
        fresh = torch.randint(0, num_options, (n,), generator=self._generator)
        if self._guess is None or self._guess.shape[0] != n:
            self._guess = fresh
        self._guess = torch.where(self.at_decision(p).cpu(), fresh, self._guess)
        return self._guess.to(p["tcp_pos"].device)
