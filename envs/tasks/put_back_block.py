"""PutBackBlock-v1: move a block to the centre, press a button, put it back."""

from __future__ import annotations

import math

import sapien
import torch

from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from .common import BLOCK_HALF, BUTTON_HALF_HEIGHT, COLORS, PAD_HALF_HEIGHT, MemoryTaskEnv, resting_on

CENTRE_XY = (0.03, 0.0)
BUTTON_XY = (-0.06, 0.0)
ARC_RADIUS = 0.11
LAYOUT_JITTER = 0.015


@register_env("PutBackBlock-v1", max_episode_steps=300)
class PutBackBlockEnv(MemoryTaskEnv):
    """
    **Task Description:**
    A red block starts on one of K grey pads (K=3 by default, up to 5) laid on an
    arc around a yellow centre pad. The robot moves the block to the centre pad,
    presses the blue button next to it (a momentary press: nothing in the scene
    changes), then puts the block back on the pad it started on.

    **Randomizations:**
    - the pad the block starts on is uniform over the K pads
    - the whole layout (pads, centre pad, button) is shifted by up to 1.5 cm in x and y
    - the robot's initial joint positions get small Gaussian noise

    **Success Conditions:**
    - the block rests, released, on its original pad after the button was pressed
      while the block was on the centre pad
    - failed: the block is released on any other grey pad, or on a grey pad
      before the press, once it has been on the centre pad

    **Memory Decision Point:**
    After the press the expert returns to the same neutral pose (and waits
    ``delay_steps``): the block lies on the centre pad and every grey pad is empty
    and identical, whatever pad the block came from. Only the first frames tell
    which pad to put it back on. Progress is needed before that too: holding the block above
    its pad, the expert carries it off before the press and sets it down after it, from the same
    state (and the reverse over the centre pad; docs/RESULTS.md, "Without vision").

    Stages: S1 block on the centre pad, S2 button pressed with the block there,
    S3 block back on its original pad (success).
    """

    BASE_STEPS = 260
    TASK_STATE = ("pad_xy", "centre_xy", "button_xy", "original_pad")
    DELAYS_PER_EPISODE = 1

    def __init__(self, *args, num_pads: int = 3, **kwargs):
        if not 2 <= num_pads <= 5:
            raise ValueError(f"num_pads must be in 2..5, got {num_pads}")
        self.num_pads = num_pads
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        self._load_table()
        self.pads = [self._build_pad(f"pad_{i}") for i in range(self.num_pads)]
        self.centre_pad = self._build_pad("centre_pad", color=(0.95, 0.8, 0.1, 1.0))
        self.button = self._build_button("button", COLORS["blue"])
        self.block = actors.build_cube(self.scene, half_size=BLOCK_HALF, color=list(COLORS["red"]),
                                       name="block", initial_pose=sapien.Pose(p=[0, 0, 0.1]))

    def _pad_offsets(self) -> torch.Tensor:
        angles = torch.linspace(-80.0, 80.0, self.num_pads) * math.pi / 180.0
        return torch.stack([torch.cos(angles), torch.sin(angles)], -1) * ARC_RADIUS

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            if not hasattr(self, "pad_xy"):
                self.pad_xy = torch.zeros(self.num_envs, self.num_pads, 2)
                self.centre_xy = torch.zeros(self.num_envs, 2)
                self.button_xy = torch.zeros(self.num_envs, 2)
                self.original_pad = torch.zeros(self.num_envs, dtype=torch.long)
            self._init_progress(env_idx)
            shift = (torch.rand(b, 2) * 2 - 1) * LAYOUT_JITTER
            centre = torch.tensor(CENTRE_XY) + shift
            self.centre_xy[env_idx] = centre
            self.button_xy[env_idx] = torch.tensor(BUTTON_XY) + shift
            self.pad_xy[env_idx] = centre[:, None] + self._pad_offsets()[None]
            self.original_pad[env_idx] = torch.randint(0, self.num_pads, (b,))

            def place(actor, xy, z):
                p = torch.cat([xy, torch.full((b, 1), z)], -1)
                actor.set_pose(Pose.create_from_pq(p, torch.tensor([1.0, 0, 0, 0]).expand(b, 4)))

            for i, pad in enumerate(self.pads):
                place(pad, self.pad_xy[env_idx, i], PAD_HALF_HEIGHT)
            place(self.centre_pad, centre, PAD_HALF_HEIGHT)
            place(self.button, self.button_xy[env_idx], BUTTON_HALF_HEIGHT)
            start = self.pad_xy[env_idx, self.original_pad[env_idx]]
            place(self.block, start, 2 * PAD_HALF_HEIGHT + BLOCK_HALF)
            for i in env_idx.tolist():
                self.instructions[i] = ("move the block to the centre pad, press the button, "
                                        "then put the block back on the pad it came from")

    def _graspables(self) -> list:
        return [self.block]

    def _after_control_step(self):
        self._sync_from_sim()
        grasped = self._refresh_grasped()[:, 0]
        block = self.block.pose.p
        on_centre = resting_on(block, self.centre_xy[:, None], grasped)[:, 0]
        on_pad = resting_on(block, self.pad_xy, grasped)  # [B, K]
        stage = self.stage_reached
        reach_centre = on_centre & (stage == 0)
        pressed = self._press_events(self.button_xy[:, None])[:, 0] & on_centre & (stage == 1)
        put_back = on_pad.any(-1) & (stage >= 1) & ~self.failed
        correct = on_pad.gather(1, self.original_pad[:, None])[:, 0] & (stage == 2)
        self.stage_reached = torch.where(reach_centre, 1, stage)
        self.stage_reached = torch.where(pressed, 2, self.stage_reached)
        self.stage_reached = torch.where(put_back & correct, 3, self.stage_reached)
        self.failed = self.failed | (put_back & ~correct)
        self._mark_event(pressed)

    def privileged_state(self) -> dict:
        return {
            **self._robot_privileged(),
            "block_pos": self.block.pose.p.clone(),
            "block_grasped": self.grasped.clone(),
            "pad_xy": self.pad_xy.clone(),
            "centre_xy": self.centre_xy.clone(),
            "button_xy": self.button_xy.clone(),
            "original_pad": self.original_pad[:, None].clone(),
            "stage": self.stage_reached[:, None].clone(),
        }
