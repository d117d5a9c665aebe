"""ClickButtons-v1: press three coloured buttons in the order the instruction names."""

from __future__ import annotations

from itertools import permutations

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
ORDERS = list(permutations(range(3)))  # the six press orders, lexicographic
MAX_ORDERS_PER_LAYOUT = 3               # offsets 0, 2, 4 into ORDERS: three orders with three different first presses


def _shared_layouts(env, env_idx: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cells [b, 3] and jitter [b, 3, 2] drawn from reset seed // k, and orders [b, 3] that differ inside a group.

    Reset seeds run consecutively over a collection's episodes, so episodes k*j .. k*j + k - 1 share a layout
    and get k press orders with different first buttons: a policy that memorises layouts cannot tell them
    apart, only the instruction does. (ManiSkill keeps each sub-env's reset seed in ``_episode_seed``.)"""
    cells, jitter, orders = [], [], []
    for seed in env._episode_seed[env_idx.cpu().numpy()].tolist():
        g = torch.Generator().manual_seed(int(seed) // k)
        cells.append(torch.rand(9, generator=g).argsort()[:3])
        jitter.append((torch.rand(3, 2, generator=g) * 2 - 1) * CELL_JITTER)
        first = int(torch.randint(len(ORDERS), (1,), generator=g))
        orders.append(torch.tensor(ORDERS[(first + (int(seed) % k) * (len(ORDERS) // k)) % len(ORDERS)]))
    return torch.stack(cells), torch.stack(jitter), torch.stack(orders)


def place_buttons(env: MemoryTaskEnv, env_idx: torch.Tensor) -> None:
    """Buttons in three distinct grid cells (jittered) and a random press order, for the sub-envs in env_idx.

    Shared by ClickButtons and ClickButtonsHard; writes ``env.button_xy`` and ``env.order``. With
    ``env.orders_per_layout`` k > 1, k consecutive reset seeds share one layout under k different orders
    (``_shared_layouts``), for training data in which the layout does not give the order away.
    """
    if not hasattr(env, "button_xy"):  # per-env buffers, allocated on the first reset
        env.button_xy = torch.zeros(env.num_envs, 3, 2)
        env.order = torch.zeros(env.num_envs, 3, dtype=torch.long)
    b = len(env_idx)
    grid = torch.tensor([[x, y] for x in GRID_X for y in GRID_Y])
    k = getattr(env, "orders_per_layout", 1)
    if k > 1:
        cells, jitter, order = _shared_layouts(env, env_idx, k)
    else:
        cells = torch.rand(b, 9).argsort(-1)[:, :3]
        jitter = (torch.rand(b, 3, 2) * 2 - 1) * CELL_JITTER
        order = torch.rand(b, 3).argsort(-1)
    xy = grid[cells] + jitter
    env.button_xy[env_idx] = xy
    env.order[env_idx] = order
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

    def __init__(self, *args, orders_per_layout: int = 1, **kwargs):
        """``orders_per_layout`` (1..3): consecutive reset seeds sharing one button layout (``place_buttons``)."""
        if not 1 <= orders_per_layout <= MAX_ORDERS_PER_LAYOUT:
            raise ValueError(f"orders_per_layout must be in 1..{MAX_ORDERS_PER_LAYOUT}, got {orders_per_layout}")
        self.orders_per_layout = int(orders_per_layout)
        super().__init__(*args, **kwargs)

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
