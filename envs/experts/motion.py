"""Batched, stateless motion primitives for pd_ee_delta_pos experts.

Every primitive maps the current privileged state to an action, so an expert
built from them is closed loop and can label any state (DAgger needs this).
Actions are [B, 4]: normalised end-effector displacement (x, y, z) and gripper
(+1 open, -1 closed).
"""

from __future__ import annotations

import torch

from ..tasks.common import BLOCK_HALF, BUTTON_HALF_HEIGHT, PAD_HALF_HEIGHT

STEP_LIMIT = 0.1  # metres per unit action in pd_ee_delta_pos
MAX_SPEED = 0.5  # largest normalised displacement the experts command
GAIN = 2.0  # proportional gain; >1 overcomes the PD controller's steady-state lag
HOVER_Z = 0.12  # travel height of the tool centre point
OPEN, CLOSED = 1.0, -1.0
# Lowest grasp height (tool centre) for objects standing on the table or a thin
# tray: lower, the fingertips touch the surface and push the hand aside.
LOW_GRASP_Z = 0.026


def move_to(tcp: torch.Tensor, target: torch.Tensor, gripper: torch.Tensor | float) -> torch.Tensor:
    """Straight-line step towards target [B,3]; first rises to HOVER_Z when far in xy and low."""
    far = (target[:, :2] - tcp[:, :2]).norm(dim=-1) > 0.03
    low = tcp[:, 2] < HOVER_Z - 0.03
    rise = torch.cat([tcp[:, :2], torch.full_like(tcp[:, 2:], HOVER_Z)], -1)
    goal = torch.where((far & low)[:, None], rise, target)
    delta = GAIN * (goal - tcp) / STEP_LIMIT
    norm = delta.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    delta = delta * (MAX_SPEED / norm).clamp(max=1.0)
    grip = torch.as_tensor(gripper, dtype=tcp.dtype, device=tcp.device).expand(tcp.shape[0]).reshape(-1, 1)
    return torch.cat([delta, grip], -1)


def with_z(xy: torch.Tensor, z: float | torch.Tensor) -> torch.Tensor:
    z = torch.as_tensor(z, dtype=xy.dtype, device=xy.device)
    return torch.cat([xy, z.expand(xy.shape[0]).reshape(-1, 1)], -1)


def pick_and_place(tcp, gripper_width, obj_pos, grasped, dest_xy, *, place_z=None, min_grasp_z=None) -> torch.Tensor:
    """One step of: grasp obj_pos from above, carry it, set it down on dest_xy, release.

    ``min_grasp_z``: lowest tool-centre height for the grasp (default: the object's
    centre), for low objects standing on the table, where the fingertips would
    otherwise touch the surface and push the hand aside.
    """
    if place_z is None:
        place_z = 2 * PAD_HALF_HEIGHT + BLOCK_HALF
    b = tcp.shape[0]
    grasp_z = obj_pos[:, 2] if min_grasp_z is None else obj_pos[:, 2].clamp(min=min_grasp_z)
    # Not holding: hover above the object, descend open, close when at grasp height.
    xy_err = (obj_pos[:, :2] - tcp[:, :2]).norm(dim=-1)
    aligned = xy_err < 0.008
    at_grasp = aligned & ((tcp[:, 2] - grasp_z).abs() < 0.008)
    approach = torch.where(aligned[:, None], with_z(obj_pos[:, :2], grasp_z),
                           with_z(obj_pos[:, :2], HOVER_Z))
    # Closed on nothing (a missed grasp): open again before retrying.
    missed = (gripper_width[:, 0] < 0.01) & ~at_grasp
    grip = torch.where(at_grasp, CLOSED, OPEN)
    act_reach = move_to(tcp, approach, grip)
    act_reach = torch.where(missed[:, None], move_to(tcp, with_z(tcp[:, :2], HOVER_Z), torch.full((b,), OPEN)), act_reach)
    # Holding: carry at hover height, descend over the destination, release when down.
    over_dest = (obj_pos[:, :2] - dest_xy).norm(dim=-1) < 0.008
    down = (obj_pos[:, 2] - place_z) < 0.006
    carry = torch.where(over_dest[:, None], with_z(dest_xy + tcp[:, :2] - obj_pos[:, :2], place_z + (tcp[:, 2] - obj_pos[:, 2])),
                        with_z(dest_xy + tcp[:, :2] - obj_pos[:, :2], HOVER_Z))
    act_carry = move_to(tcp, carry, torch.where(over_dest & down, OPEN, CLOSED))
    return torch.where(grasped.reshape(b, 1), act_carry, act_reach)


def press(tcp, button_xy, *, open_when_low: bool = False) -> torch.Tensor:
    """One step of pressing the button at button_xy with a closed gripper from above.

    ``open_when_low``: keep the fingers open while low and away from the button,
    so closing them does not grab an object just released next to it.
    """
    aligned = (button_xy - tcp[:, :2]).norm(dim=-1) < 0.006
    top = 2 * BUTTON_HALF_HEIGHT
    target = torch.where(aligned[:, None], with_z(button_xy, top), with_z(button_xy, HOVER_Z))
    grip = torch.full_like(tcp[:, 0], CLOSED)
    if open_when_low:
        grip = torch.where(aligned | (tcp[:, 2] > HOVER_Z - 0.05), CLOSED, OPEN)
    return move_to(tcp, target, grip)
