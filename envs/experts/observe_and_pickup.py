"""Expert for ObserveAndPickup-v1."""

from __future__ import annotations

import torch

from ..tasks.common import NEUTRAL_TCP, WATCH_TCP
from ..tasks.observe_and_pickup import BIN_FLOOR
from .base import ScriptedExpert
from .motion import LOW_GRASP_Z, OPEN, move_to, pick_and_place

# The object is released this far above its resting height in the bin.
RELEASE_CLEARANCE = 0.008


class ObserveAndPickupExpert(ScriptedExpert):
    """Watches the display, waits at the neutral pose, then puts the shown kind into the bin.

    The memory-free variant guesses the shown kind (uniform over the K kinds) at
    the decision point.
    """

    fields = ("tcp_pos", "gripper_width", "steps_since_event", "delay_steps", "object_pos", "object_grasped",
              "object_half_height", "target_kind", "bin_xy", "stage")

    def act(self, p: dict) -> torch.Tensor:
        tcp, width, stage = p["tcp_pos"], p["gripper_width"], p["stage"][:, 0]
        rows = torch.arange(tcp.shape[0], device=tcp.device)
        num_kinds = p["object_pos"].shape[1]
        kind = self.guess(p, num_kinds) if self.memory_free else p["target_kind"][:, 0]
        place_z = BIN_FLOOR + p["object_half_height"][rows, kind] + RELEASE_CLEARANCE
        fetch = pick_and_place(tcp, width, p["object_pos"][rows, kind], p["object_grasped"][rows, kind],
                               p["bin_xy"], place_z=place_z, min_grasp_z=LOW_GRASP_Z)
        neutral = torch.tensor(NEUTRAL_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp)
        watch = torch.tensor(WATCH_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp)
        action = torch.where(self.waiting(p)[:, None], move_to(tcp, neutral, OPEN), fetch)
        action = torch.where((p["steps_since_event"][:, 0] < 0)[:, None], move_to(tcp, watch, OPEN), action)
        return torch.where((stage >= 2)[:, None], move_to(tcp, tcp, OPEN), action)
