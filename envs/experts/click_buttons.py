"""Expert for ClickButtons-v1."""

from __future__ import annotations

import torch

from ..tasks.common import NEUTRAL_TCP
from .base import ScriptedExpert
from .motion import CLOSED, move_to, press


class ClickButtonsExpert(ScriptedExpert):
    fields = ("tcp_pos", "gripper_width", "steps_since_event", "delay_steps", "button_xy", "order", "stage")

    def act(self, p: dict) -> torch.Tensor:
        tcp, stage = p["tcp_pos"], p["stage"][:, 0]
        rows = torch.arange(tcp.shape[0], device=tcp.device)
        if self.memory_free:
            target = self.guess(p, 3)
        else:
            target = p["order"][rows, stage.clamp(max=2)]
        neutral = torch.tensor(NEUTRAL_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp)
        wait = move_to(tcp, neutral, CLOSED)
        push = press(tcp, p["button_xy"][rows, target])
        action = torch.where(self.waiting(p)[:, None], wait, push)
        return torch.where((stage >= 3)[:, None], move_to(tcp, tcp, CLOSED), action)
