"""ClickButtonsHard-v1: three identical buttons light up in turn; press them in that order."""

from __future__ import annotations

import torch

from mani_skill.utils.registration import register_env

from .click_buttons import BUTTON_REFERENTS, place_buttons
from .common import BUTTON_HALF, BUTTON_HALF_HEIGHT, HIDDEN_Z, MemoryTaskEnv

BUTTON_COLOR = (0.55, 0.45, 0.12, 1.0)  # dull amber, the same for all three
LIGHT_COLOR = (1.0, 0.9, 0.3, 1.0)
# Each light is a glowing box slightly larger than its button, moved over it while lit.
LIGHT_MARGIN = 0.004
LIGHT_STEPS = 20  # 1 s at the 20 Hz control rate
GAP_STEPS = 5  # dark between two lights, so a sequence reads as three flashes
CUE_STEPS = 3 * (LIGHT_STEPS + GAP_STEPS)


@register_env("ClickButtonsHard-v1", max_episode_steps=400)
class ClickButtonsHardEnv(MemoryTaskEnv):
    """
    **Task Description:**
    Three identical amber buttons lie on the table. At the start of the episode
    they light up one at a time (1 s each, a short dark gap between) in a random
    order, then all stay dark. The robot must press them in the order they lit
    up. A press is momentary: nothing in the scene shows which buttons are done.

    **Randomizations:**
    - the buttons occupy three distinct cells of a 3x3 grid, with 1 cm jitter
    - the lighting order is a uniform random permutation of the three buttons
    - the robot's initial joint positions get small Gaussian noise

    **Success Conditions:**
    - the three buttons were pressed in the order they lit up
    - failed: a press of a button that is not the next one (wrong or repeated)

    **Memory Decision Point:**
    The end of the light show counts as the first event: the expert waits at the
    neutral pose until ``RETURN_STEPS + delay_steps`` after it, and after each
    press it returns there and waits as long again. Then the three dark,
    identical buttons and the robot look the same whatever the order was and
    however many presses are done; only the first seconds (which button lit when)
    and the presses since tell which button is next.

    Stages: S1..S3 = correct presses so far (S3 = success).
    """

    BASE_STEPS = 240 + CUE_STEPS
    TASK_STATE = ("button_xy", "order")  # the light show follows from order and elapsed_steps
    SCENE_REFERENTS = BUTTON_REFERENTS
    DELAYS_PER_EPISODE = 3

    def _load_scene(self, options: dict):
        self._load_table()
        self.buttons = [self._build_button(f"button_{i}", BUTTON_COLOR) for i in range(3)]
        half = [BUTTON_HALF + LIGHT_MARGIN, BUTTON_HALF + LIGHT_MARGIN, BUTTON_HALF_HEIGHT + LIGHT_MARGIN]
        self.lights = [self._build_light(f"light_{i}", half, LIGHT_COLOR) for i in range(3)]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            self._init_progress(env_idx)
            # The end of the light show is the first event (see steps_since_event).
            self.last_event_step[env_idx] = CUE_STEPS
            place_buttons(self, env_idx)
            lit = self._lit_button(torch.zeros(b, dtype=torch.long), env_idx)
            for i, light in enumerate(self.lights):
                self._place(light, self._light_xyz(i, lit == i, env_idx))
            for i in env_idx.tolist():
                self.instructions[i] = ("watch the buttons light up, then press them in the order "
                                        "they lit up")

    def _lit_button(self, t: torch.Tensor, env_idx=slice(None)) -> torch.Tensor:
        """[b] long: the button lit at control step t, or -1 when all are dark."""
        slot = t // (LIGHT_STEPS + GAP_STEPS)
        on = (t % (LIGHT_STEPS + GAP_STEPS) < LIGHT_STEPS) & (slot < 3)
        button = self.order[env_idx].gather(1, slot.clamp(max=2)[:, None])[:, 0]
        return torch.where(on, button, -1)

    def _light_xyz(self, i: int, lit: torch.Tensor, env_idx=slice(None)) -> torch.Tensor:
        """[b, 3]: light i over its button while lit, parked under the table otherwise."""
        xy = self.button_xy[env_idx, i]
        z = torch.where(lit, BUTTON_HALF_HEIGHT, HIDDEN_Z)
        return torch.cat([xy, z[:, None].to(xy.dtype)], -1)

    def _after_control_step(self):
        self._sync_from_sim()
        # Lights for the observation after this step (elapsed_steps counts up after this hook).
        t = self.elapsed_steps.to(torch.long) + 1
        if bool((t <= CUE_STEPS).any()):
            lit = self._lit_button(t)
            self._move_actors([(light, self._light_xyz(i, lit == i)) for i, light in enumerate(self.lights)])
        self._press_in_order(self._press_events(self.button_xy), self.order)

    def privileged_state(self) -> dict:
        return {
            **self._robot_privileged(),
            "button_xy": self.button_xy.clone(),
            "order": self.order.clone(),
            "stage": self.stage_reached[:, None].clone(),
        }
