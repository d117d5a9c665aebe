"""Expert for PutBackBlock-v1."""

from __future__ import annotations

import torch

from ..tasks.common import NEUTRAL_TCP, resting_on
from .base import ScriptedExpert
from .motion import OPEN, move_to, pick_and_place, press


class PutBackBlockExpert(ScriptedExpert):
    fields = ("tcp_pos", "gripper_width", "steps_since_event", "delay_steps", "block_pos",
              "block_grasped", "pad_xy", "centre_xy", "button_xy", "original_pad", "stage")

    def act(self, p: dict) -> torch.Tensor:
        tcp, width, block = p["tcp_pos"], p["gripper_width"], p["block_pos"]
        grasped, stage = p["block_grasped"][:, 0], p["stage"][:, 0]
        pad_xy = p["pad_xy"]
        original = self.guess(p, pad_xy.shape[1]) if self.memory_free else p["original_pad"][:, 0]
        home = pad_xy[torch.arange(pad_xy.shape[0], device=pad_xy.device), original]
        on_centre = resting_on(block, p["centre_xy"][:, None], grasped)[:, 0]
        neutral = torch.tensor(NEUTRAL_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp)

        to_centre = pick_and_place(tcp, width, block, grasped, p["centre_xy"])
        push = press(tcp, p["button_xy"], open_when_low=True)
        wait = move_to(tcp, neutral, OPEN)
        put_back = pick_and_place(tcp, width, block, grasped, home)
        hold = move_to(tcp, tcp, OPEN)

        action = torch.where((on_centre & (stage == 1))[:, None], push, to_centre)
        after_press = torch.where(self.waiting(p)[:, None], wait, put_back)
        action = torch.where((stage == 2)[:, None], after_press, action)
        return torch.where((stage >= 3)[:, None], hold, action)
