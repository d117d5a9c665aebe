"""SwapBlocks-v1: swap two blocks between their pads through a third, free pad."""

from __future__ import annotations

import sapien
import torch

from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env

from .common import (BLOCK_HALF, COLORS, NEUTRAL_TCP, PAD_HALF_HEIGHT, RETURN_STEPS, MemoryTaskEnv,
                     resting_on)

BLOCK_NAMES = ("red", "blue")
PAD_X = 0.04
PAD_Y = (-0.095, 0.0, 0.095)
PAD_JITTER = 0.01
# "Home": the tool centre point within this distance of NEUTRAL_TCP, moving less
# than STILL_SPEED per control step.
HOME_RADIUS = 0.03
STILL_SPEED = 0.002
# Holding still at home this much longer than the expert's wait at a decision
# point ends the episode (see settle_steps).
SETTLE_MARGIN = 20


def config_distance(pads: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """[B] long: moves (through the free pad) between start [B,2] and pads [B,2] (pad of each block).

    The six placements of two blocks on three pads form a cycle in which each
    move carries one block to the free pad; the swapped placement lies opposite
    the start, three moves away either way.
    """
    i, j = start[:, 0], start[:, 1]
    k = 3 - i - j
    a, b = pads[:, 0], pads[:, 1]
    zero = (a == i) & (b == j)
    one = ((a == k) & (b == j)) | ((a == i) & (b == k))
    three = (a == j) & (b == i)
    return torch.where(zero, 0, torch.where(one, 1, torch.where(three, 3, 2)))


@register_env("SwapBlocks-v1", max_episode_steps=400)
class SwapBlocksEnv(MemoryTaskEnv):
    """
    **Task Description:**
    A red and a blue block lie on two of three grey pads in a row; the third pad
    is free. The robot swaps the blocks' pads using the free pad (three moves:
    one block to the free pad, the other to the pad just vacated, the first to
    the pad the second came from), then returns to its home pose above the table
    and holds still.

    **Randomizations:**
    - which two pads hold the blocks and which block is on which: uniform over
      the six placements
    - the pads are shifted by up to 1 cm in x and y each
    - the robot's initial joint positions get small Gaussian noise

    **Success Conditions:**
    - judged once the robot has held still at home (nothing grasped, both blocks
      resting on pads) for ``settle_steps`` control steps, or at the time limit
    - success: each block rests on the pad the other one started on
    - failed: judged in any other placement (e.g. not yet swapped, or swapped twice)

    **Memory Decision Point:**
    Before the first move and after each move the expert returns to the same
    home pose and waits ``RETURN_STEPS + delay_steps`` (shorter than
    ``settle_steps``). Every placement reached on the way, the swapped one
    included, looks exactly like a possible start: only the first frames (which
    block started where) tell whether to move a block, which one, or to stop.

    Stages: S1 first move done, S2 second move done, S3 swapped and settled (success).
    """

    BASE_STEPS = 250
    TASK_STATE = ("pad_xy", "start_pad", "resting_pads", "still_steps", "prev_tcp")
    # four waits at decision points, and the hold-still judgement, which lasts longer than one
    DELAYS_PER_EPISODE = 5

    def __init__(self, *args, settle_steps: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        default = RETURN_STEPS + self.delay_steps + SETTLE_MARGIN
        self.settle_steps = default if settle_steps is None else int(settle_steps)
        if self.settle_steps <= RETURN_STEPS + self.delay_steps:
            raise ValueError(f"settle_steps must exceed RETURN_STEPS + delay_steps = {RETURN_STEPS + self.delay_steps} "
                             f"(the expert's wait at a decision point), got {self.settle_steps}")

    def _load_scene(self, options: dict):
        self._load_table()
        self.pads = [self._build_pad(f"pad_{i}") for i in range(3)]
        self.blocks = [actors.build_cube(self.scene, half_size=BLOCK_HALF, color=list(COLORS[c]),
                                         name=f"block_{c}", initial_pose=sapien.Pose(p=[0, 0.3 * (n + 1), 0.1]))
                       for n, c in enumerate(BLOCK_NAMES)]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            if not hasattr(self, "pad_xy"):
                self.pad_xy = torch.zeros(self.num_envs, 3, 2)
                self.start_pad = torch.zeros(self.num_envs, 2, dtype=torch.long)
                self.resting_pads = torch.zeros(self.num_envs, 2, dtype=torch.long)
                self.still_steps = torch.zeros(self.num_envs, dtype=torch.long)
                self.prev_tcp = torch.zeros(self.num_envs, 3)
            self._init_progress(env_idx)
            base = torch.tensor([[PAD_X, y] for y in PAD_Y])
            self.pad_xy[env_idx] = base + (torch.rand(b, 3, 2) * 2 - 1) * PAD_JITTER
            start = torch.rand(b, 3).argsort(-1)[:, :2]
            self.start_pad[env_idx] = start
            self.resting_pads[env_idx] = start
            self.still_steps[env_idx] = 0
            self.prev_tcp[env_idx] = self.agent.tcp_pose.p[env_idx]
            for i, pad in enumerate(self.pads):
                self._place(pad, torch.cat([self.pad_xy[env_idx, i], torch.full((b, 1), PAD_HALF_HEIGHT)], -1))
            rows = torch.arange(b)
            for n, block in enumerate(self.blocks):
                xy = self.pad_xy[env_idx][rows, start[:, n]]
                self._place(block, torch.cat([xy, torch.full((b, 1), 2 * PAD_HALF_HEIGHT + BLOCK_HALF)], -1))
            for i in env_idx.tolist():
                self.instructions[i] = ("swap the red and the blue block's pads using the free pad, "
                                        "then return home and hold still")

    def _graspables(self) -> list:
        return list(self.blocks)

    def _block_pads(self):
        """([B, 2] long pad under each block or -1, [B, 2] bool grasped as of the last control step)."""
        grasped = self.grasped.clone()
        pads = []
        for n, blk in enumerate(self.blocks):
            on = resting_on(blk.pose.p, self.pad_xy, grasped[:, n])  # [B, 3]
            pads.append(torch.where(on.any(-1), on.float().argmax(-1), -1))
        return torch.stack(pads, -1), grasped

    def _after_control_step(self):
        self._sync_from_sim()
        self._refresh_grasped()
        pads, grasped = self._block_pads()
        settled_blocks = (pads >= 0).all(-1) & (pads[:, 0] != pads[:, 1]) & ~grasped.any(-1)
        # A move is done when both blocks rest on pads in a new placement.
        moved = settled_blocks & (pads != self.resting_pads).any(-1)
        self.resting_pads = torch.where(settled_blocks[:, None], pads, self.resting_pads)
        distance = config_distance(self.resting_pads, self.start_pad)
        judged_before = self.failed | (self.stage_reached == 3)
        self.stage_reached = torch.where(judged_before, self.stage_reached,
                                         torch.maximum(self.stage_reached, distance.clamp(max=2)))
        self._mark_event(moved & ~judged_before)
        # Holding still at home: the judgement.
        tcp = self.agent.tcp_pose.p
        home = (tcp - torch.tensor(NEUTRAL_TCP, device=self.device)).norm(dim=-1) < HOME_RADIUS
        still = (tcp - self.prev_tcp).norm(dim=-1) < STILL_SPEED
        self.prev_tcp = tcp.clone()
        self.still_steps = torch.where(home & still & settled_blocks, self.still_steps + 1, 0)
        time_up = self.elapsed_steps.to(torch.long) + 1 >= self.episode_steps
        judge = ((self.still_steps >= self.settle_steps) | time_up) & ~judged_before
        swapped = settled_blocks & (distance == 3)
        self.stage_reached = torch.where(judge & swapped, 3, self.stage_reached)
        self.failed = self.failed | (judge & ~swapped)

    def privileged_state(self) -> dict:
        pads, grasped = self._block_pads()
        return {
            **self._robot_privileged(),
            "block_pos": torch.stack([blk.pose.p for blk in self.blocks], 1).clone(),
            "block_grasped": grasped,
            "block_pad": pads,
            "pad_xy": self.pad_xy.clone(),
            "start_pad": self.start_pad.clone(),
            "stage": self.stage_reached[:, None].clone(),
        }
