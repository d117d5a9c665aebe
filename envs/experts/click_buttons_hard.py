"""Expert for ClickButtonsHard-v1."""

from __future__ import annotations

import torch

from ..tasks.common import WATCH_TCP
from .click_buttons import ClickButtonsExpert
from .motion import CLOSED, move_to


class ClickButtonsHardExpert(ClickButtonsExpert):
    """ClickButtons' expert reading the lighting order where that one reads the instructed order.

    During the light show (``steps_since_event < 0``: the task counts the show's
    end as the first event) it watches from ``WATCH_TCP``; then it waits at the
    neutral pose like after every press, and presses ``order[stage]``.
    """

    def act(self, p: dict) -> torch.Tensor:
        tcp = p["tcp_pos"]
        watch = move_to(tcp, torch.tensor(WATCH_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp), CLOSED)
        showing = p["steps_since_event"][:, 0] < 0
        return torch.where(showing[:, None], watch, super().act(p))
