"""Simulation blow-up: the limits, and the words for an invalid step (which object, how far, how fast)."""

from __future__ import annotations

import torch

# Simulation blow-up limits. Nothing in these tasks moves faster than ~1 m/s; an object falling
# from the table top to the floor (0.9 m) lands at ~4.2 m/s. Every object stays within ~1 m of the
# env origin or of where some object of the task started (parked cues sit 0.5 m under the table top;
# other suites park objects 1000 m up and bring them back), so distances are measured from the
# nearest of the env origin and the start positions of the episode's dynamic actors.
MAX_OBJECT_SPEED = 10.0  # m/s
WORKSPACE_RADIUS = 2.0  # m
OBJECT_NAME_BYTES = 48  # ("privileged", "blow_up_object"): the actor's name, UTF-8, zero-padded



def object_name(value) -> str | None:
    """The actor name of ``("privileged", "blow_up_object")`` (a uint8 tensor, or already a str)."""
    if value is None or isinstance(value, str):
        return value or None
    raw = bytes(torch.as_tensor(value).reshape(-1).to(torch.uint8).tolist()).rstrip(b"\0")
    return raw.decode("utf-8", "replace") or None


def _name_bytes(name: str) -> list[int]:
    raw = name.encode("utf-8")[:OBJECT_NAME_BYTES]
    return list(raw) + [0] * (OBJECT_NAME_BYTES - len(raw))


def invalid_reason(speed: float, distance: float, *, name=None, max_object_speed: float = MAX_OBJECT_SPEED,
                   workspace_radius: float = WORKSPACE_RADIUS) -> str:
    """Words for an invalid step, from its ``("privileged", "object_speed" | "object_distance" |
    "blow_up_object")`` (``name``: the actor nearest to or past the limits, as str or its bytes)."""
    name = object_name(name)
    what = f"object {name!r}" if name else "an object"
    if speed == float("inf") or distance == float("inf"):
        return f"simulation blow-up: non-finite simulation state ({what})"
    return (f"simulation blow-up: {what} {distance:.2f} m from where the task placed its objects, "
            f"moving at {speed:.1f} m/s (limits {workspace_radius} m, {max_object_speed} m/s)")


class BlowUpCheck:
    """Is the simulation state still trustworthy? Each dynamic actor's speed and its distance from the nearest
    of the env origin and the start positions of the episode's dynamic actors (recorded at every reset), so a
    task that parks objects far away on purpose is never flagged; a real blow-up is, naming the actor."""

    def __init__(self, base, *, max_object_speed: float, workspace_radius: float, device):
        self.base, self.device = base, device
        self.max_object_speed, self.workspace_radius = max_object_speed, workspace_radius
        self._dynamic, self._names, self._start = None, None, None

    def forget(self) -> None:
        """The scene was rebuilt (ManiSkill's ``reconfigure``): its actors are new objects, looked up again."""
        self._dynamic, self._names, self._start = None, None, None

    def actors(self) -> list:
        if self._dynamic is None:
            self._dynamic = [a for a in self.base.scene.actors.values() if a.px_body_type == "dynamic"]
            self._names = torch.tensor([_name_bytes(a.name) for a in self._dynamic] or [_name_bytes("")],
                                       dtype=torch.uint8, device=self.device)
        return self._dynamic

    def positions(self) -> torch.Tensor:
        """[N, K, 3] positions of the K dynamic actors (relative to each env's origin)."""
        actors = self.actors()
        if not actors:
            return torch.zeros(self.base.num_envs, 0, 3, device=self.device)
        return torch.stack([a.pose.p for a in actors], 1).float()

    def record_start(self, env_idx=None) -> None:
        """Remember the reset positions of the dynamic actors (of the envs ``env_idx`` only, if given)."""
        pos = self.positions().nan_to_num(0.0, posinf=0.0, neginf=0.0)
        if self._start is None or env_idx is None:
            self._start = pos.clone()
        else:
            self._start[env_idx] = pos[env_idx]

    def __call__(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> [N] invalid, [N] largest object speed (m/s) and distance (m) over the dynamic actors, inf where
        not finite, and [N, OBJECT_NAME_BYTES] the name of the actor nearest to or past the limits."""
        actors = self.actors()
        n, k = self.base.num_envs, len(actors)
        joints = torch.isfinite(self.base.agent.robot.get_qpos()).all(-1)
        if k == 0:
            speed = torch.where(joints, torch.zeros(n, device=self.device), torch.inf)
            distance = torch.zeros(n, device=self.device)
            return speed > self.max_object_speed, speed, distance, self._names.expand(n, -1).clone()
        pos = self.positions()
        if self._start is None:
            self.record_start()
        refs = torch.cat([self._start, torch.zeros(n, 1, 3, device=self.device)], 1)  # [N, K+1, 3]
        dist = (pos[:, :, None] - refs[:, None]).norm(dim=-1).min(-1).values  # [N, K]
        dist = torch.where(torch.isfinite(pos).all(-1), dist, torch.inf).nan_to_num(torch.inf)
        vel = torch.stack([a.get_linear_velocity() for a in actors], 1).float().norm(dim=-1).nan_to_num(torch.inf)
        vel = torch.where(joints[:, None], vel, torch.inf)
        worst = torch.maximum(vel / self.max_object_speed, dist / self.workspace_radius).argmax(-1)
        speed, distance = vel.max(-1).values, dist.max(-1).values
        invalid = (speed > self.max_object_speed) | (distance > self.workspace_radius)
        return invalid, speed, distance, self._names[worst]
