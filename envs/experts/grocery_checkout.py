"""Expert for GroceryCheckout-v1."""

from __future__ import annotations

import torch

from ..tasks.common import NEUTRAL_TCP
from .base import ScriptedExpert
from .motion import CLOSED, LOW_GRASP_Z, OPEN, move_to, pick_and_place

# Height of the item's centre while it is held over the scanner (scans register below SCAN_HEIGHT).
SCAN_Z = 0.06


class GroceryCheckoutExpert(ScriptedExpert):
    """Takes the first unscanned item, holds it over the scanner, puts it back in its place.

    Which items are scanned is the memory. The memory-free variant guesses, at
    each decision point, which item to take (uniform over the three) and treats
    it as unscanned: it carries it to the scanner and brings it back once a scan
    happened on this trip.
    """

    fields = ("tcp_pos", "gripper_width", "steps_since_event", "delay_steps", "item_pos", "item_grasped",
              "item_home", "item_half_height", "slot_xy", "tray_top", "scanner_xy", "scanned", "trip_scanned",
              "stage")

    def act(self, p: dict) -> torch.Tensor:
        tcp, width = p["tcp_pos"], p["gripper_width"]
        rows = torch.arange(tcp.shape[0], device=tcp.device)
        grasped, home, scanned = p["item_grasped"], p["item_home"], p["scanned"]
        if self.memory_free:
            chosen = self.guess(p, scanned.shape[1])
        else:
            chosen = (~scanned).float().argmax(-1)  # the first unscanned item
        # An item in hand, else one out of the tray, else the chosen one.
        away = ~home
        item = torch.where(away.any(-1), away.float().argmax(-1), chosen)
        item = torch.where(grasped.any(-1), grasped.float().argmax(-1), item)
        held = grasped[rows, item]
        pos = p["item_pos"][rows, item]
        done_with_it = p["trip_scanned"][:, 0] if self.memory_free else scanned[rows, item]

        place_z = p["tray_top"][:, 0] + p["item_half_height"][rows, item]
        put_back = pick_and_place(tcp, width, pos, held, p["slot_xy"][rows, item], place_z=place_z,
                                  min_grasp_z=LOW_GRASP_Z)
        # Over the scanner, keeping the grasp (pick_and_place would let go there).
        offset = tcp - pos
        over = torch.cat([p["scanner_xy"] + offset[:, :2], SCAN_Z + offset[:, 2:]], -1)
        to_scanner = move_to(tcp, over, CLOSED)
        action = torch.where((held & ~done_with_it)[:, None], to_scanner, put_back)

        neutral = torch.tensor(NEUTRAL_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp)
        rest = self.waiting(p) & home.all(-1)
        all_done = (p["stage"][:, 0] >= 3) & home.all(-1)
        return torch.where((rest | all_done)[:, None], move_to(tcp, neutral, OPEN), action)
