"""ObserveAndPickup-v1: an object is shown, then removed; put its twin on the table into the bin."""

from __future__ import annotations

import math

import sapien
import torch

from mani_skill.utils.registration import register_env

from .common import HIDDEN_Z, MemoryTaskEnv

# name, colour, visual half sizes (x, y, z; a cylinder is (radius, radius, half height)), shape
KINDS = (
    ("red cube", (0.85, 0.1, 0.1, 1.0), (0.02, 0.02, 0.02), "box"),
    ("green cylinder", (0.1, 0.7, 0.15, 1.0), (0.02, 0.02, 0.022), "cylinder"),
    ("blue bar", (0.1, 0.25, 0.9, 1.0), (0.015, 0.035, 0.018), "box"),
    ("yellow prism", (0.95, 0.8, 0.1, 1.0), (0.016, 0.016, 0.03), "box"),
)
UPRIGHT_Q = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # SAPIEN cylinders lie along x
SLOT_X = 0.07
SLOT_Y = {2: (-0.06, 0.06), 3: (-0.09, 0.0, 0.09), 4: (-0.105, -0.035, 0.035, 0.105)}
SLOT_JITTER = 0.008
BIN_XY = (-0.065, 0.0)
BIN_INNER = (0.045, 0.065)  # inner half sizes
BIN_WALL = (0.005, 0.01)  # half thickness, half height
BIN_FLOOR = 0.004  # floor thickness
STAND_XY = (0.145, 0.0)
STAND_HALF = (0.03, 0.03, 0.006)
DISPLAY_STEPS = 60  # 3 s at the 20 Hz control rate


def kind_half_height(kind: int) -> float:
    return KINDS[kind][2][2]


@register_env("ObserveAndPickup-v1", max_episode_steps=400)
class ObserveAndPickupEnv(MemoryTaskEnv):
    """
    **Task Description:**
    One of K object kinds (K=3 by default, up to 4: red cube, green cylinder,
    blue bar, yellow prism) stands on a white display stand for the first 3 s,
    then disappears. One object of each of the K kinds lies in a row on the
    table. The robot must pick the one matching the displayed object and put it
    into the bin.

    **Randomizations:**
    - the displayed kind is uniform over the K kinds
    - which kind lies in which slot of the row: a uniform permutation, each slot
      jittered by up to 0.8 cm
    - the robot's initial joint positions get small Gaussian noise

    **Success Conditions:**
    - the matching object rests, released, inside the bin
    - failed: any other object is grasped

    **Memory Decision Point:**
    The display's end counts as the first event: the expert watches the display
    from ``WATCH_TCP``, then waits at the neutral pose ``RETURN_STEPS +
    delay_steps``. By then the stand is empty and the row of K objects looks the
    same whichever kind was shown; only the first seconds tell which to pick.

    Stages: S1 the matching object grasped, S2 it rests in the bin (success).
    """

    NUM_STAGES = 2
    BASE_STEPS = 170 + DISPLAY_STEPS
    TASK_STATE = ("target_kind", "slot_of_kind", "bin_xy")
    DELAYS_PER_EPISODE = 1

    def __init__(self, *args, num_kinds: int = 3, **kwargs):
        if not 2 <= num_kinds <= len(KINDS):
            raise ValueError(f"num_kinds must be in 2..{len(KINDS)}, got {num_kinds}")
        self.num_kinds = num_kinds
        super().__init__(*args, **kwargs)

    def _build_kind(self, kind: int, name: str, shown: bool):
        """A candidate (dynamic) or the displayed copy (kinematic, visual only) of object kind ``kind``."""
        _, color, half, shape = KINDS[kind]
        builder = self.scene.create_actor_builder()
        material = sapien.render.RenderMaterial(base_color=list(color))
        if shape == "cylinder":
            builder.add_cylinder_visual(radius=half[0], half_length=half[2], material=material)
            if not shown:
                builder.add_cylinder_collision(radius=half[0], half_length=half[2])
        else:
            builder.add_box_visual(half_size=list(half), material=material)
            if not shown:
                builder.add_box_collision(half_size=list(half))
        builder.set_initial_pose(sapien.Pose(p=[0.0, 0.3 + 0.1 * kind, HIDDEN_Z if shown else 0.1]))
        return builder.build_kinematic(name=name) if shown else builder.build(name=name)

    def _load_scene(self, options: dict):
        self._load_table()
        k = self.num_kinds
        self.candidates = [self._build_kind(i, f"candidate_{i}", shown=False) for i in range(k)]
        self.shown = [self._build_kind(i, f"shown_{i}", shown=True) for i in range(k)]
        builder = self.scene.create_actor_builder()
        builder.add_box_visual(half_size=list(STAND_HALF), material=sapien.render.RenderMaterial(
            base_color=[0.95, 0.95, 0.95, 1.0]))
        builder.set_initial_pose(sapien.Pose(p=[*STAND_XY, STAND_HALF[2]]))
        self.stand = builder.build_kinematic(name="display_stand")
        self.bin = self._build_bin()

    def _build_bin(self):
        ix, iy = BIN_INNER
        t, h = BIN_WALL
        builder = self.scene.create_actor_builder()
        material = sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.35, 1.0])
        parts = [([ix + 2 * t, iy + 2 * t, BIN_FLOOR / 2], [0, 0, BIN_FLOOR / 2])]
        for sx in (-1, 1):
            parts.append(([t, iy + 2 * t, h], [sx * (ix + t), 0, h]))
        for sy in (-1, 1):
            parts.append(([ix, t, h], [0, sy * (iy + t), h]))
        for half, pos in parts:
            builder.add_box_visual(sapien.Pose(p=pos), half_size=half, material=material)
            builder.add_box_collision(sapien.Pose(p=pos), half_size=half)
        builder.set_initial_pose(sapien.Pose(p=[*BIN_XY, 0]))
        return builder.build_kinematic(name="bin")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b, k = len(env_idx), self.num_kinds
            self.table_scene.initialize(env_idx)
            if not hasattr(self, "target_kind"):
                self.target_kind = torch.zeros(self.num_envs, dtype=torch.long)
                self.slot_of_kind = torch.zeros(self.num_envs, k, dtype=torch.long)
                self.bin_xy = torch.tensor(BIN_XY).repeat(self.num_envs, 1)
            self._init_progress(env_idx)
            self.last_event_step[env_idx] = DISPLAY_STEPS  # the display's end is the first event
            self.target_kind[env_idx] = torch.randint(0, k, (b,))
            slots = torch.rand(b, k).argsort(-1)
            self.slot_of_kind[env_idx] = slots
            slot_xy = torch.tensor([[SLOT_X, y] for y in SLOT_Y[k]])
            for i, cand in enumerate(self.candidates):
                xy = slot_xy[slots[:, i]] + (torch.rand(b, 2) * 2 - 1) * SLOT_JITTER
                self._place(cand, torch.cat([xy, torch.full((b, 1), kind_half_height(i))], -1), self._kind_q(i))
            shown_z = 2 * STAND_HALF[2]
            for i, copy in enumerate(self.shown):
                z = torch.where(self.target_kind[env_idx] == i, shown_z + kind_half_height(i), HIDDEN_Z)
                xy = torch.tensor(STAND_XY).expand(b, 2)
                self._place(copy, torch.cat([xy, z[:, None]], -1), self._kind_q(i))
            for i in env_idx.tolist():
                self.instructions[i] = ("look at the object on the stand, then put the matching object "
                                        "from the table into the bin")

    @staticmethod
    def recalled_column(episode_scene: torch.Tensor) -> int:
        """The first scene-label column (x, y follow) of the object this episode's memory must name, from its
        scene labels ``[T, K]`` (``bin_xy``, then ``object_pos`` [kinds, 3]): in a successful episode the
        shown kind's twin is the object that ends in the bin (``train.recall``)."""
        last = episode_scene[-1].float()
        objects = last[2:].reshape(-1, 3)[:, :2]
        return 2 + 3 * int((objects - last[:2]).norm(dim=-1).argmin())

    def _graspables(self) -> list:
        return list(self.candidates)

    @staticmethod
    def _kind_q(kind: int):
        return UPRIGHT_Q if KINDS[kind][3] == "cylinder" else (1.0, 0.0, 0.0, 0.0)

    def _in_bin(self, pos: torch.Tensor, grasped: torch.Tensor, kind: int) -> torch.Tensor:
        inside = ((pos[:, :2] - self.bin_xy).abs() <= torch.tensor(BIN_INNER, device=self.device)).all(-1)
        low = pos[:, 2] <= BIN_FLOOR + kind_half_height(kind) + 0.01
        return inside & low & ~grasped

    def _after_control_step(self):
        self._sync_from_sim()
        if bool((self.elapsed_steps + 1 == DISPLAY_STEPS).any()):
            hide = self.elapsed_steps + 1 == DISPLAY_STEPS
            moves = []
            for i, copy in enumerate(self.shown):
                p = copy.pose.p.clone()
                p[:, 2] = torch.where(hide, HIDDEN_Z, p[:, 2])
                moves.append((copy, p, self._kind_q(i)))
            self._move_actors(moves)
        grasped = self._refresh_grasped()  # [B, K]
        rows = torch.arange(self.num_envs, device=self.device)
        right = grasped[rows, self.target_kind]
        wrong = (grasped & (torch.arange(self.num_kinds, device=self.device) != self.target_kind[:, None])).any(-1)
        open_ = ~self.failed & (self.stage_reached < 2)
        self.failed = self.failed | (wrong & open_)
        ok = open_ & ~wrong
        self.stage_reached = torch.where(ok & right & (self.stage_reached == 0), 1, self.stage_reached)
        placed = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        for i, cand in enumerate(self.candidates):
            placed |= (self.target_kind == i) & self._in_bin(cand.pose.p, grasped[:, i], i)
        self.stage_reached = torch.where(ok & placed & (self.stage_reached == 1), 2, self.stage_reached)

    def privileged_state(self) -> dict:
        return {
            **self._robot_privileged(),
            "object_pos": torch.stack([c.pose.p for c in self.candidates], 1).clone(),
            "object_grasped": self.grasped.clone(),
            "object_half_height": torch.tensor([kind_half_height(i) for i in range(self.num_kinds)],
                                               device=self.device).expand(self.num_envs, -1).clone(),
            "target_kind": self.target_kind[:, None].clone(),
            "bin_xy": self.bin_xy.clone(),
            "stage": self.stage_reached[:, None].clone(),
        }
