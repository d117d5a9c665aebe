"""ClickButtons-v1: press three coloured buttons in the order the instruction names."""

from __future__ import annotations

import torch

from mani_skill.utils.registration import register_env

from .common import BUTTON_HALF_HEIGHT, COLORS, MemoryTaskEnv

BUTTON_NAMES = ("red", "green", "blue")
# Buttons sit in three distinct cells of this grid, jittered inside each cell.
GRID_X = (-0.04, 0.03, 0.10)
GRID_Y = (-0.11, 0.0, 0.11)
CELL_JITTER = 0.01
# Each button named as the instructions name it -> the first of its x, y columns in the task's scene labels
# (``button_xy``, the only scene-label field, by colour): the grounding read-out's phrases and targets.
BUTTON_REFERENTS = {f"{name} button": 2 * i for i, name in enumerate(BUTTON_NAMES)}


def place_buttons(env: MemoryTaskEnv, env_idx: torch.Tensor) -> None:
    """Buttons in three distinct grid cells (jittered) and a random press order, for the sub-envs in env_idx.

    Shared by ClickButtons and ClickButtonsHard; writes ``env.button_xy`` and ``env.order``.
    """
    if not hasattr(env, "button_xy"):  # per-env buffers, allocated on the first reset
        env.button_xy = torch.zeros(env.num_envs, 3, 2)
        env.order = torch.zeros(env.num_envs, 3, dtype=torch.long)
    b = len(env_idx)
    cells = torch.rand(b, 9).argsort(-1)[:, :3]
    grid = torch.tensor([[x, y] for x in GRID_X for y in GRID_Y])
    xy = grid[cells] + (torch.rand(b, 3, 2) * 2 - 1) * CELL_JITTER
    env.button_xy[env_idx] = xy
    env.order[env_idx] = torch.rand(b, 3).argsort(-1)
    for i, button in enumerate(env.buttons):
        env._place(button, torch.cat([xy[:, i], torch.full((b, 1), BUTTON_HALF_HEIGHT)], -1))


@register_env("ClickButtons-v1", max_episode_steps=400)
class ClickButtonsEnv(MemoryTaskEnv):
    """
    **Task Description:**
    Three buttons (red, green, blue) lie on the table. The instruction names an
    order, e.g. "press the red, then the blue, then the green button". A press is
    momentary: nothing in the scene shows which buttons are done.

    **Randomizations:**
    - the buttons occupy three distinct cells of a 3x3 grid, with 1 cm jitter
    - the order is a uniform random permutation of the three colours
    - the robot's initial joint positions get small Gaussian noise

    **Success Conditions:**
    - the three buttons were pressed in the instructed order
    - failed: a press of a button that is not the next one (wrong or repeated)

    **Memory Decision Point:**
    Before the first press and after each press the expert returns to the same
    neutral pose (and waits ``delay_steps``). Scene and robot then look the same
    whether zero, one or two buttons are done; only the history tells which
    button is next.

    Stages: S1..S3 = correct presses so far (S3 = success).
    """

    BASE_STEPS = 240
    TASK_STATE = ("button_xy", "order")
    SCENE_REFERENTS = BUTTON_REFERENTS
    DELAYS_PER_EPISODE = 3

    def _load_scene(self, options: dict):
        self._load_table()
        self.buttons = [self._build_button(f"button_{c}", COLORS[c]) for c in BUTTON_NAMES]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            self._init_progress(env_idx)
            place_buttons(self, env_idx)
            self._task_state_restored(env_idx)

    def _task_state_restored(self, env_idx: torch.Tensor) -> None:
        """The instruction names the order (also after ``set_state_dict`` restored another episode's)."""
        for i in env_idx.tolist():
            names = [BUTTON_NAMES[j] for j in self.order[i].tolist()]
            self.instructions[i] = f"press the {names[0]}, then the {names[1]}, then the {names[2]} button"

    def _after_control_step(self):
        self._sync_from_sim()
        self._press_in_order(self._press_events(self.button_xy), self.order)

    def privileged_state(self) -> dict:
        return {
            **self._robot_privileged(),
            "button_xy": self.button_xy.clone(),
            "order": self.order.clone(),
            "stage": self.stage_reached[:, None].clone(),
        }
