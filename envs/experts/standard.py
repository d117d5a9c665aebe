"""Experts for ManiSkill's standard tabletop tasks (pretraining mixes)."""

from __future__ import annotations

import torch

from .base import ScriptedExpert
from .motion import CLOSED, HOVER_Z, move_to, pick_and_place, with_z

CUBE_HALF = 0.02


class PickCubeExpert(ScriptedExpert):
    fields = ("tcp_pos", "gripper_width", "cube_pos", "cube_grasped", "goal_site_pos")

    def act(self, p: dict) -> torch.Tensor:
        tcp, cube, grasped = p["tcp_pos"], p["cube_pos"], p["cube_grasped"][:, 0]
        reach = pick_and_place(tcp, p["gripper_width"], cube, torch.zeros_like(grasped), cube[:, :2])
        carry = move_to(tcp, p["goal_site_pos"] + (tcp - cube), CLOSED)
        return torch.where(grasped[:, None], carry, reach)


class PushCubeExpert(ScriptedExpert):
    fields = ("tcp_pos", "gripper_width", "obj_pos", "goal_region_pos")

    def act(self, p: dict) -> torch.Tensor:
        tcp, obj, goal = p["tcp_pos"], p["obj_pos"], p["goal_region_pos"]
        behind = obj[:, :2] - torch.tensor([CUBE_HALF + 0.025, 0.0], device=tcp.device)
        low = tcp[:, 2] < 0.04
        lined_up = (tcp[:, 1] - obj[:, 1]).abs() < 0.01
        in_place = low & lined_up & (tcp[:, 0] < obj[:, 0] - CUBE_HALF) & (tcp[:, 0] > behind[:, 0] - 0.015)
        approach = torch.where(((tcp[:, :2] - behind).norm(dim=-1) < 0.012)[:, None],
                               with_z(behind, 0.015), with_z(behind, HOVER_Z))
        # Push the cube's centre towards the goal in short strides, so that holding the
        # fingers low is not drowned out by the long horizontal error.
        aim = goal[:, :2] - torch.tensor([CUBE_HALF + 0.01, 0.0], device=tcp.device)
        stride = (aim - tcp[:, :2]).clamp(-0.02, 0.02)
        stride[:, 1] = obj[:, 1] - tcp[:, 1]
        push_to = with_z(tcp[:, :2] + stride, 0.015)
        return torch.where(in_place[:, None], move_to(tcp, push_to, CLOSED), move_to(tcp, approach, CLOSED))


class StackCubeExpert(ScriptedExpert):
    fields = ("tcp_pos", "gripper_width", "cubeA_pos", "cubeA_grasped", "cubeB_pos")

    def act(self, p: dict) -> torch.Tensor:
        a, b = p["cubeA_pos"], p["cubeB_pos"]
        return pick_and_place(p["tcp_pos"], p["gripper_width"], a, p["cubeA_grasped"][:, 0], b[:, :2],
                              place_z=b[:, 2] + 2 * CUBE_HALF)
