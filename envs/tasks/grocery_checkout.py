"""GroceryCheckout-v1: scan each of three items exactly once and put it back in the tray."""

from __future__ import annotations

import math

import sapien
import torch

from mani_skill.utils.registration import register_env

from .common import HIDDEN_Z, MemoryTaskEnv

# name, colour, half sizes (x, y, z; a cylinder is (radius, radius, half height)), shape
ITEMS = (
    ("red can", (0.8, 0.12, 0.1, 1.0), (0.02, 0.02, 0.025), "cylinder"),
    ("yellow box", (0.95, 0.8, 0.15, 1.0), (0.016, 0.03, 0.03), "box"),
    ("green soap", (0.2, 0.65, 0.3, 1.0), (0.02, 0.02, 0.015), "box"),
)
UPRIGHT_Q = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # SAPIEN cylinders lie along x
TRAY_XY = (0.07, 0.0)
TRAY_HALF = (0.045, 0.135, 0.003)
SLOT_Y = (-0.09, 0.0, 0.09)
SLOT_JITTER = 0.006
TRAY_JITTER = 0.01
SCANNER_XY = (-0.045, 0.0)
SCANNER_HALF = 0.035  # half size of the scan window; an item whose centre is above it is scanned...
SCAN_HEIGHT = 0.09  # ...while the centre is no higher than this
LAMP_XY = (-0.045, 0.085)
LAMP_HALF = (0.012, 0.012, 0.02)
LAMP_STEPS = 10  # the lamp glows this long after each scan (0.5 s)


def item_half_height(i: int) -> float:
    return ITEMS[i][2][2]


@register_env("GroceryCheckout-v1", max_episode_steps=500)
class GroceryCheckoutEnv(MemoryTaskEnv):
    """
    **Task Description:**
    Three distinct grocery items (a red can, a yellow box, a green soap bar) stand
    in a row in a tray. The robot must scan each item exactly once, by holding it
    over the scanner's window (a lamp beside the scanner glows for 0.5 s at each
    scan), and put it back in its place in the tray. Scanned and unscanned items
    look alike.

    **Randomizations:**
    - which item stands in which of the three places: a uniform permutation
    - the tray is shifted by up to 1 cm, each place by up to 0.6 cm more
    - the robot's initial joint positions get small Gaussian noise

    **Success Conditions:**
    - all three items were scanned and all rest, released, in the tray
    - failed: an item is scanned a second time, or the time limit comes first

    **Memory Decision Point:**
    Before the first item and after each item is back in the tray, the expert
    returns to the neutral pose and waits ``RETURN_STEPS + delay_steps``. The
    tray then looks the same whether zero, one or two items are scanned (each
    item stands where it stood at the start); only the history tells which items
    still need a scan.

    Stages: S1..S3 = items scanned so far (S3 and all back in the tray = success).
    """

    BASE_STEPS = 300
    TASK_STATE = ("slot_xy", "tray_xy", "scanner_xy", "scanned", "in_zone", "all_home", "trip_scanned",
                  "last_scan_step", "lamp_lit")
    DELAYS_PER_EPISODE = 3

    def _build_item(self, i: int):
        _, color, half, shape = ITEMS[i]
        builder = self.scene.create_actor_builder()
        material = sapien.render.RenderMaterial(base_color=list(color))
        if shape == "cylinder":
            builder.add_cylinder_visual(radius=half[0], half_length=half[2], material=material)
            builder.add_cylinder_collision(radius=half[0], half_length=half[2])
        else:
            builder.add_box_visual(half_size=list(half), material=material)
            builder.add_box_collision(half_size=list(half))
        builder.set_initial_pose(sapien.Pose(p=[0.0, 0.3 + 0.1 * i, 0.1]))
        return builder.build(name=f"item_{i}")

    def _load_scene(self, options: dict):
        self._load_table()
        self.items = [self._build_item(i) for i in range(len(ITEMS))]
        # The tray: a thin board (collision) with visual-only rims.
        builder = self.scene.create_actor_builder()
        board = sapien.render.RenderMaterial(base_color=[0.2, 0.3, 0.55, 1.0])
        rim = sapien.render.RenderMaterial(base_color=[0.15, 0.2, 0.4, 1.0])
        hx, hy, hz = TRAY_HALF
        builder.add_box_visual(half_size=[hx, hy, hz], material=board)
        builder.add_box_collision(half_size=[hx, hy, hz])
        for sx in (-1, 1):
            builder.add_box_visual(sapien.Pose(p=[sx * hx, 0, 2 * hz]), half_size=[0.003, hy, 2 * hz], material=rim)
        for sy in (-1, 1):
            builder.add_box_visual(sapien.Pose(p=[0, sy * hy, 2 * hz]), half_size=[hx, 0.003, 2 * hz], material=rim)
        builder.set_initial_pose(sapien.Pose(p=[*TRAY_XY, hz]))
        self.tray = builder.build_kinematic(name="tray")
        # The scanner: visual only, so an item lowered over it never snags.
        builder = self.scene.create_actor_builder()
        builder.add_box_visual(half_size=[SCANNER_HALF + 0.012, SCANNER_HALF + 0.012, 0.003],
                               material=sapien.render.RenderMaterial(base_color=[0.12, 0.12, 0.12, 1.0]))
        builder.add_box_visual(sapien.Pose(p=[0, 0, 0.001]), half_size=[SCANNER_HALF, SCANNER_HALF, 0.003],
                               material=sapien.render.RenderMaterial(base_color=[0.25, 0.35, 0.45, 1.0]))
        builder.add_box_visual(sapien.Pose(p=[LAMP_XY[0] - SCANNER_XY[0], LAMP_XY[1] - SCANNER_XY[1], LAMP_HALF[2]]),
                               half_size=list(LAMP_HALF),
                               material=sapien.render.RenderMaterial(base_color=[0.15, 0.15, 0.15, 1.0]))
        builder.set_initial_pose(sapien.Pose(p=[*SCANNER_XY, 0.003]))
        self.scanner = builder.build_kinematic(name="scanner")
        glow = [h + 0.003 for h in LAMP_HALF]
        self.lamp_light = self._build_light("lamp_light", glow, (0.3, 1.0, 0.3, 1.0), emission=3.0)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b, n = len(env_idx), len(ITEMS)
            self.table_scene.initialize(env_idx)
            if not hasattr(self, "slot_xy"):
                self.slot_xy = torch.zeros(self.num_envs, n, 2)
                self.tray_xy = torch.zeros(self.num_envs, 2)
                self.scanner_xy = torch.tensor(SCANNER_XY).repeat(self.num_envs, 1)
                self.scanned = torch.zeros(self.num_envs, n, dtype=torch.bool)
                self.in_zone = torch.zeros(self.num_envs, n, dtype=torch.bool)
                self.all_home = torch.ones(self.num_envs, dtype=torch.bool)
                self.trip_scanned = torch.zeros(self.num_envs, dtype=torch.bool)
                self.last_scan_step = torch.zeros(self.num_envs, dtype=torch.long)
                self.lamp_lit = torch.zeros(self.num_envs, dtype=torch.bool)
            self._init_progress(env_idx)
            self.scanned[env_idx] = False
            self.in_zone[env_idx] = False
            self.all_home[env_idx] = True
            self.trip_scanned[env_idx] = False
            self.last_scan_step[env_idx] = -10 * LAMP_STEPS
            self.lamp_lit[env_idx] = False
            tray = torch.tensor(TRAY_XY) + (torch.rand(b, 2) * 2 - 1) * TRAY_JITTER
            self.tray_xy[env_idx] = tray
            self._place(self.tray, torch.cat([tray, torch.full((b, 1), TRAY_HALF[2])], -1))
            places = torch.rand(b, n).argsort(-1)  # place of each item
            base = torch.stack([torch.zeros(n), torch.tensor(SLOT_Y)], -1)
            xy = tray[:, None] + base[places] + (torch.rand(b, n, 2) * 2 - 1) * SLOT_JITTER
            self.slot_xy[env_idx] = xy
            for i, item in enumerate(self.items):
                z = torch.full((b, 1), 2 * TRAY_HALF[2] + item_half_height(i))
                self._place(item, torch.cat([xy[:, i], z], -1), self._item_q(i))
            self._place(self.lamp_light, self._lamp_xyz(torch.zeros(b, dtype=torch.bool)))
            for i in env_idx.tolist():
                self.instructions[i] = ("scan each item in the tray exactly once over the scanner "
                                        "and put it back in its place")

    @staticmethod
    def _item_q(i: int):
        return UPRIGHT_Q if ITEMS[i][3] == "cylinder" else (1.0, 0.0, 0.0, 0.0)

    def _lamp_xyz(self, lit: torch.Tensor) -> torch.Tensor:
        xy = torch.tensor(LAMP_XY, device=self.device).expand(lit.shape[0], 2)
        z = torch.where(lit, 0.006 + LAMP_HALF[2], HIDDEN_Z)
        return torch.cat([xy, z[:, None]], -1)

    def _item_state(self):
        """([B, N, 3] positions, [B, N] grasped as of the last control step, [B, N] resting in the tray)."""
        pos = torch.stack([it.pose.p for it in self.items], 1)
        grasped = self.grasped.clone()
        half = torch.tensor([item_half_height(i) for i in range(len(ITEMS))], device=self.device)
        inside = ((pos[..., :2] - self.tray_xy[:, None]).abs()
                  <= torch.tensor(TRAY_HALF[:2], device=self.device)).all(-1)
        low = pos[..., 2] <= 2 * TRAY_HALF[2] + half + 0.01
        return pos, grasped, inside & low & ~grasped

    def _graspables(self) -> list:
        return list(self.items)

    def _after_control_step(self):
        self._sync_from_sim()
        self._refresh_grasped()
        pos, grasped, home = self._item_state()
        step = self.elapsed_steps.to(torch.long)
        zone = (((pos[..., :2] - self.scanner_xy[:, None]).abs() <= SCANNER_HALF).all(-1)
                & (pos[..., 2] <= SCAN_HEIGHT))
        scans = zone & ~self.in_zone
        self.in_zone = zone
        open_ = ~self.failed & (self.stage_reached < 3)
        duplicate = (scans & self.scanned).any(-1) & open_
        self.failed = self.failed | duplicate
        new = scans & ~self.scanned & open_[:, None]
        self.scanned = self.scanned | new
        self.stage_reached = torch.where(self.failed, self.stage_reached, self.scanned.sum(-1))
        self.last_scan_step = torch.where(scans.any(-1), step, self.last_scan_step)
        self.trip_scanned = self.trip_scanned | scans.any(-1)
        # An item is back: all items rest in the tray again (the event the expert waits after).
        all_home = home.all(-1)
        back = all_home & ~self.all_home
        self.all_home = all_home
        self._mark_event(back)
        self.trip_scanned = self.trip_scanned & ~all_home
        time_up = step + 1 >= self.episode_steps
        self.failed = self.failed | (time_up & ~(all_home & (self.stage_reached == 3)))
        lit = step + 1 - self.last_scan_step < LAMP_STEPS
        if bool((lit != self.lamp_lit).any()):
            self._move_actors([(self.lamp_light, self._lamp_xyz(lit))])
        self.lamp_lit = lit

    def evaluate(self):
        home = self.all_home
        return {
            "success": (self.stage_reached == 3) & home & ~self.failed,
            "fail": self.failed.clone(),
            "stage": self.stage_reached.clone(),
        }

    def privileged_state(self) -> dict:
        pos, grasped, home = self._item_state()
        return {
            **self._robot_privileged(),
            "item_pos": pos.clone(),
            "item_grasped": grasped,
            "item_home": home,
            "item_half_height": torch.tensor([item_half_height(i) for i in range(len(ITEMS))],
                                             device=self.device).expand(self.num_envs, -1).clone(),
            "slot_xy": self.slot_xy.clone(),
            "tray_top": torch.full((self.num_envs, 1), 2 * TRAY_HALF[2], device=self.device),
            "scanner_xy": self.scanner_xy.clone(),
            "scanned": self.scanned.clone(),
            "trip_scanned": self.trip_scanned[:, None].clone(),
            "stage": self.stage_reached[:, None].clone(),
        }
