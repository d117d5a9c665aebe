"""Expert for SwapBlocks-v1."""

from __future__ import annotations

import torch

from ..tasks.common import NEUTRAL_TCP
from ..tasks.swap_blocks import config_distance
from .base import ScriptedExpert
from .motion import OPEN, move_to, pick_and_place


def implied_start(pads: torch.Tensor, moves_done: torch.Tensor) -> torch.Tensor:
    """[B, 2]: the start placement if ``moves_done`` [B] moves of the expert's plan led to ``pads`` [B, 2].

    The plan moves the red block (0) first: red to the free pad, blue to the pad
    red left, red to the pad blue left. Undoing it from placement (a, b), free f:
    0 moves -> (a, b); 1 -> (f, b); 2 -> (b, f); 3 -> (b, a).
    """
    a, b = pads[:, 0], pads[:, 1]
    f = 3 - a - b
    first = torch.stack([a, f, b, b], -1).gather(1, moves_done[:, None])[:, 0]
    second = torch.stack([b, b, f, a], -1).gather(1, moves_done[:, None])[:, 0]
    return torch.stack([first, second], -1)


class SwapBlocksExpert(ScriptedExpert):
    """Moves the block whose target pad is free (the red one when neither's is) onto the free pad.

    Where each block started is the memory: the target of each block is the
    other one's start pad. The memory-free variant guesses, at each decision
    point, how many of the three moves are done (uniform over 0..3) and infers
    the start placement from that guess and the current placement.
    """

    fields = ("tcp_pos", "gripper_width", "steps_since_event", "delay_steps", "block_pos", "block_grasped",
              "block_pad", "pad_xy", "start_pad", "stage")

    def __init__(self, memory_free: bool = False, seed: int = 0, action_key="action"):
        super().__init__(memory_free=memory_free, seed=seed, action_key=action_key)
        self._start_guess: torch.Tensor | None = None

    def _start(self, p: dict) -> torch.Tensor:
        if not self.memory_free:
            return p["start_pad"]
        # The guessed start is fixed at the decision point, from the placement seen there.
        implied = implied_start(p["block_pad"].clamp(min=0), self.guess(p, 4))
        if self._start_guess is None or self._start_guess.shape != implied.shape:
            self._start_guess = implied
        self._start_guess = torch.where(self.at_decision(p)[:, None], implied, self._start_guess.to(implied.device))
        return self._start_guess

    def act(self, p: dict) -> torch.Tensor:
        tcp, width = p["tcp_pos"], p["gripper_width"]
        rows = torch.arange(tcp.shape[0], device=tcp.device)
        pads, grasped, blocks = p["block_pad"], p["block_grasped"], p["block_pos"]
        start = self._start(p)
        target = start.flip(-1)  # each block goes to the other's start pad
        originally_free = 3 - start.sum(-1)

        # Which block to handle: one in hand, else one off the pads, else the one
        # whose target pad is free now (red when neither's is).
        on_pads = (pads >= 0).all(-1) & (pads[:, 0] != pads[:, 1])
        free = 3 - pads.clamp(min=0).sum(-1)
        blue_next = (target[:, 1] == free) & (target[:, 0] != free)
        mover = torch.where(on_pads, blue_next.long(), (pads[:, 0] >= 0).long())
        mover = torch.where(grasped[:, 0], 0, torch.where(grasped[:, 1], 1, mover))
        other = 1 - mover
        # Its destination: its target pad unless the other block sits there, else the originally free pad.
        other_pad = pads[rows, other]
        dest = torch.where(target[rows, mover] == other_pad, originally_free, target[rows, mover])

        move = pick_and_place(tcp, width, blocks[rows, mover], grasped[rows, mover], p["pad_xy"][rows, dest])
        neutral = torch.tensor(NEUTRAL_TCP, dtype=tcp.dtype, device=tcp.device).expand_as(tcp)
        home = move_to(tcp, neutral, OPEN)
        swapped = on_pads & (config_distance(pads, start) == 3)
        rest = (self.waiting(p) & on_pads) | swapped
        return torch.where(rest[:, None], home, move)
