"""Scene pieces and bookkeeping shared by the memory tasks.

Every memory task is a ManiSkill3 ``BaseEnv`` with a Panda arm carrying a wrist
camera, controlled with ``pd_ee_delta_pos``. Besides ``success``/``fail`` the
task records its own progress (stage reached, presses made, original pad, ...)
in batched tensors, so a closed-loop expert can read it as privileged state and
label any state a learner visits.

That progress is part of the env state: ``get_state_dict()`` returns ManiSkill's
physics state (``"actors"``, ``"articulations"``) plus a ``"task"`` entry, one
float32 tensor ``[num_envs, d]`` per name of ``task_state_names()``: the control
step (``elapsed_steps``, which the waits' clocks count from), the shared progress
(``stage_reached``, ``failed``, ``last_event_step``, ``was_pressing``, and
``grasped`` where the task grasps anything) and the task's own ``TASK_STATE``
(its layout and recorded progress: whatever ``evaluate()``,
``privileged_state()`` and the expert read that the physics does not hold). ``set_state_dict()`` restores both, for all sub-envs or those in
``env_idx`` (rows of the given tensors, as ManiSkill's physics state takes them),
on the CPU and the GPU sim alike. The flat vector of ``get_state()`` is the
physics part followed by the task part (names in order, each flattened), and
``set_state()`` takes such a vector back (a physics-only vector restores the
physics alone). Restoring the state at step t and calling ``evaluate()`` gives
step t's outcome, so an episode's states replay it exactly.

``grasped`` holds ``agent.is_grasping`` of each of ``_graspables()`` as of the
last control step: it reads the contacts of the last physics step, which a
restored state does not bring back, so the task records the flags there and
its privileged state reads them.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

# Geometry shared by tasks and experts (metres, world frame; table top at z=0).
PAD_HALF = 0.035
PAD_HALF_HEIGHT = 0.002
BLOCK_HALF = 0.02
BUTTON_HALF = 0.025
BUTTON_HALF_HEIGHT = 0.01
# A press registers while the tool centre point is inside the button's footprint
# and no higher than this above the button top (fingers rest on the button).
PRESS_HEIGHT = 0.012
# Where the expert returns after every progress event, so the decision point
# looks the same whatever happened before (the crux of a memory task).
NEUTRAL_TCP = (-0.02, 0.0, 0.22)
# Steps the expert spends going back to NEUTRAL_TCP before a decision.
RETURN_STEPS = 20
# Where the expert watches a cue shown at the episode start (lights, a displayed
# object): higher than NEUTRAL_TCP, so the wrist camera sees the whole workspace.
WATCH_TCP = (0.0, 0.0, 0.34)
COLORS = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "green": (0.1, 0.7, 0.15, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
}
# Cues shown for a while (lights, a displayed object) are parked here when off:
# under the table top, out of sight of both cameras.
HIDDEN_Z = -0.5
IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)


# The table top: ManiSkill's wood texture, or one flat colour. At 64x64 the wood's stripes are as
# strong in a 16x16 patch as a 4-pixel block, which a from-scratch encoder learns to see only slowly.
TABLE_FINISHES = {"wood": None, "plain": (0.16, 0.13, 0.1, 1.0)}


class MemoryTaskEnv(BaseEnv):
    """Base class: robot, table, cameras, episode bookkeeping, press detection."""

    SUPPORTED_ROBOTS = ["panda_wristcam"]
    # Control steps the expert needs without waiting; the time limit is this
    # plus the inserted delays, with a 30% margin or more (see episode_steps).
    BASE_STEPS = 200
    DELAYS_PER_EPISODE = 1
    NUM_STAGES = 3  # the last stage is success
    #: the task's own per-env tensors (attribute names) in the "task" state; see the module docstring
    TASK_STATE: tuple[str, ...] = ()
    _PROGRESS_STATE = ("stage_reached", "failed", "last_event_step", "was_pressing")

    def __init__(self, *args, robot_uids="panda_wristcam", robot_init_qpos_noise=0.02,
                 delay_steps: int = 0, table: str = "plain", **kwargs):
        if delay_steps < 0:
            raise ValueError(f"delay_steps must be >= 0, got {delay_steps}")
        if table not in TABLE_FINISHES:
            raise ValueError(f"table must be one of {sorted(TABLE_FINISHES)}, got {table!r}")
        self.table_finish = table
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self.delay_steps = int(delay_steps)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def episode_steps(self) -> int:
        """Time limit in control steps, growing with the inserted delays."""
        return self.BASE_STEPS + self.DELAYS_PER_EPISODE * (self.delay_steps + RETURN_STEPS)

    # -- scene ---------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        # Looks down on the workspace from the far side so that at 64x64 the pads,
        # buttons and blocks are several pixels wide and the gripper is in view.
        pose = sapien_utils.look_at(eye=[0.35, 0.0, 0.45], target=[0.0, 0.0, 0.0])
        return [CameraConfig("base_camera", pose, 128, 128, 0.9, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.6, 0.6, 0.6], target=[0.0, 0.0, 0.05])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_table(self):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        colour = TABLE_FINISHES[self.table_finish]
        if colour is not None:  # untextured, as ManiSkill's PushT does it
            for part in self.table_scene.table._objs:
                body = part.find_component_by_type(sapien.render.RenderBodyComponent)
                for shape in body.render_shapes if body is not None else ():  # None: nothing rendered
                    for mesh in shape.parts:
                        mesh.material.set_base_color(list(colour))
                        for texture in ("base_color", "normal", "emission", "transmission", "metallic",
                                        "roughness"):
                            getattr(mesh.material, f"set_{texture}_texture")(None)

    def _build_pad(self, name: str, color=(0.55, 0.55, 0.55, 1.0)):
        return actors.build_box(self.scene, half_sizes=[PAD_HALF, PAD_HALF, PAD_HALF_HEIGHT],
                                color=list(color), name=name, body_type="kinematic",
                                add_collision=True,
                                initial_pose=sapien.Pose(p=[0, 0, PAD_HALF_HEIGHT]))

    def _build_button(self, name: str, color):
        # Visual only: a press is the fingertip reaching the button top (see
        # _tcp_over), and fingers snagging on a rigid box edge would jam the arm.
        return actors.build_box(self.scene, half_sizes=[BUTTON_HALF, BUTTON_HALF, BUTTON_HALF_HEIGHT],
                                color=list(color), name=name, body_type="kinematic", add_collision=False,
                                initial_pose=sapien.Pose(p=[0, 0, BUTTON_HALF_HEIGHT]))

    def _build_light(self, name: str, half_sizes, color, emission: float = 2.0):
        """A glowing, visual-only box, parked out of sight; show it with _move_actors."""
        builder = self.scene.create_actor_builder()
        builder.add_box_visual(half_size=list(half_sizes), material=sapien.render.RenderMaterial(
            base_color=list(color), emission=[*color[:3], emission]))
        builder.set_initial_pose(sapien.Pose(p=[0, 0, HIDDEN_Z]))
        return builder.build_kinematic(name=name)

    def _place(self, actor, p: torch.Tensor, q=IDENTITY_Q):
        """Set the pose of ``actor`` in the sub-envs being reset (p: [b, 3]; q: [4] or [b, 4])."""
        q = torch.as_tensor(q, dtype=p.dtype, device=p.device).expand(p.shape[0], 4)
        actor.set_pose(Pose.create_from_pq(p, q))

    def _sync_from_sim(self):
        """GPU sim: fetch this control step's poses before _after_control_step reads them."""
        if self.gpu_sim_enabled and self.scene._needs_fetch:
            self.scene._gpu_fetch_all()

    def _move_actors(self, moves):
        """From _after_control_step: set poses [B, 3] (and orientation [4] or [B, 4]) in every sub-env.

        ``moves`` is a list of ``(actor, p)`` or ``(actor, p, q)``. On the GPU sim
        ``set_pose`` writes only the sub-envs of the last reset mask and needs an
        explicit apply, so both are handled here (as ManiSkill's drawing tasks do).
        """
        gpu = self.gpu_sim_enabled
        if gpu:
            self._sync_from_sim()
            mask = self.scene._reset_mask.clone()
            self.scene._reset_mask[:] = True
        for actor, p, *q in moves:
            self._place(actor, p, *q)
        if gpu:
            self.scene._reset_mask = mask
            self.scene._gpu_apply_all()

    # -- the task part of the env state --------------------------------------
    def task_state_names(self) -> tuple[str, ...]:
        grasped = ("grasped",) if self._graspables() else ()
        return ("elapsed_steps", *self._PROGRESS_STATE, *grasped, *self.TASK_STATE)

    def _task_tensor(self, name: str) -> torch.Tensor:
        return self._elapsed_steps if name == "elapsed_steps" else getattr(self, name)

    def get_task_state(self) -> dict:
        """{name: float32 [num_envs, d]} of ``task_state_names()`` (empty before the first reset)."""
        if not hasattr(self, "stage_reached"):
            return {}
        n = self.num_envs
        return {name: self._task_tensor(name).reshape(n, -1).to(torch.float32).clone()
                for name in self.task_state_names()}

    def set_task_state(self, state: dict, env_idx: torch.Tensor | None = None) -> None:
        """Restore ``get_task_state()``'s tensors (rows: all sub-envs, or those in ``env_idx``)."""
        rows = slice(None) if env_idx is None else torch.as_tensor(env_idx, device=self.device).long()
        missing = [name for name in self.task_state_names() if name not in state]
        if missing:
            raise KeyError(f"{type(self).__name__}: task state lacks {missing}")
        for name in self.task_state_names():
            current = self._task_tensor(name)
            value = torch.as_tensor(state[name], device=self.device)
            value = value.reshape(-1, *current.shape[1:])
            if current.dtype == torch.bool:
                value = value > 0.5
            elif not current.dtype.is_floating_point:
                value = value.round()
            current[rows] = value.to(current.dtype)
        self._task_state_restored(torch.arange(self.num_envs) if env_idx is None else torch.as_tensor(env_idx))

    def _task_state_restored(self, env_idx: torch.Tensor) -> None:
        """Hook after ``set_task_state``: rebuild what derives from the restored tensors (e.g. instructions)."""

    def get_state_dict(self):
        state = super().get_state_dict()
        task = self.get_task_state()
        if task:
            state["task"] = task
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        super().set_state_dict(state, env_idx)
        if "task" in state:
            self.set_task_state(state["task"], env_idx)

    def task_state_width(self) -> int:
        return sum(v.shape[-1] for v in self.get_task_state().values())

    def set_state(self, state, env_idx: torch.Tensor = None):
        """A flat vector of ``get_state()`` (physics, then task); a physics-only vector sets the physics."""
        state = torch.as_tensor(state, device=self.device)
        if state.ndim == 1:
            state = state[None]
        super().set_state(state, env_idx)
        full = sum(v.shape[-1] for v in _leaves(self._init_raw_state))
        width = self.task_state_width()
        if width and state.shape[-1] == full:
            tail, task = state[:, full - width:], {}
            for name, value in self.get_task_state().items():
                task[name], tail = tail[:, :value.shape[-1]], tail[:, value.shape[-1]:]
            self.set_task_state(task, env_idx)

    # -- bookkeeping ---------------------------------------------------------
    def _init_progress(self, env_idx: torch.Tensor):
        """(Re)set the per-env progress tensors of the sub-envs in env_idx."""
        n = self.num_envs
        if not hasattr(self, "stage_reached"):
            self.stage_reached = torch.zeros(n, dtype=torch.long, device=self.device)
            self.failed = torch.zeros(n, dtype=torch.bool, device=self.device)
            self.last_event_step = torch.zeros(n, dtype=torch.long, device=self.device)
            self.was_pressing = torch.zeros(n, dtype=torch.bool, device=self.device)
            self.grasped = torch.zeros(n, len(self._graspables()), dtype=torch.bool, device=self.device)
            self.instructions = [""] * n
        self.stage_reached[env_idx] = 0
        self.failed[env_idx] = False
        self.last_event_step[env_idx] = 0
        self.was_pressing[env_idx] = False
        self.grasped[env_idx] = False  # the episode starts with the gripper open, away from everything

    def _graspables(self) -> list:
        """The actors whose grasp the task and its expert read (order of ``grasped``'s columns)."""
        return []

    def _refresh_grasped(self) -> torch.Tensor:
        """From ``_after_control_step``: [B, K] ``is_grasping`` of ``_graspables()``, recorded as ``grasped``."""
        objs = self._graspables()
        if objs:
            self.grasped = torch.stack([self.agent.is_grasping(o) for o in objs], -1)
        return self.grasped

    def _tcp_over(self, xy: torch.Tensor) -> torch.Tensor:
        """[B, N] bool: the TCP is inside each of N button footprints [B, N, 2], pressing."""
        tcp = self.agent.tcp_pose.p
        inside = ((tcp[:, None, :2] - xy).abs() <= BUTTON_HALF).all(-1)
        low = tcp[:, None, 2] <= 2 * BUTTON_HALF_HEIGHT + PRESS_HEIGHT
        return inside & low

    def _press_events(self, button_xy: torch.Tensor) -> torch.Tensor:
        """[B, N] bool: buttons whose press started at this control step (rising edge)."""
        over = self._tcp_over(button_xy)
        any_now = over.any(-1)
        started = over & ~self.was_pressing[:, None]
        self.was_pressing = any_now
        return started

    def _press_in_order(self, started: torch.Tensor, order: torch.Tensor) -> None:
        """Advance the stage on a press of the next button in ``order`` [B, N]; fail on any other press.

        ``started`` [B, N] are this step's press events (``_press_events``).
        """
        last = order.shape[1]
        any_press = started.any(-1) & ~self.failed & (self.stage_reached < last)
        expected = order.gather(1, self.stage_reached.clamp(max=last - 1)[:, None])[:, 0]
        correct = started.gather(1, expected[:, None])[:, 0] & (started.sum(-1) == 1)
        self.failed = self.failed | (any_press & ~correct)
        good = any_press & correct
        self.stage_reached = self.stage_reached + good.long()
        self._mark_event(good)

    def steps_since_event(self) -> torch.Tensor:
        return self.elapsed_steps.to(torch.long) - self.last_event_step

    def _mark_event(self, mask: torch.Tensor):
        self.last_event_step = torch.where(mask, self.elapsed_steps.to(torch.long), self.last_event_step)

    def _robot_privileged(self) -> dict:
        return {
            "tcp_pos": self.agent.tcp_pose.p.clone(),
            "gripper_width": self.agent.robot.get_qpos()[:, -2:].sum(-1, keepdim=True),
            "steps_since_event": self.steps_since_event()[:, None].clone(),
            "delay_steps": torch.full((self.num_envs, 1), self.delay_steps, device=self.device),
        }

    def privileged_state(self) -> dict:
        """Sim state and recorded progress the scripted expert reads (batched tensors)."""
        raise NotImplementedError

    def evaluate(self):
        """Pure read-out of the progress recorded by ``_after_control_step``."""
        return {
            "success": self.stage_reached == self.NUM_STAGES,
            "fail": self.failed.clone(),
            "stage": self.stage_reached.clone(),
        }

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp_pose.raw_pose)

    def compute_dense_reward(self, obs, action, info):
        return info["stage"].float() - 2.0 * info["fail"].float()

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / 3.0


def _leaves(state: dict) -> list[torch.Tensor]:
    """The tensors of a nested state dict, in the order ``flatten_state_dict`` lays them out."""
    out = []
    for value in state.values():
        if isinstance(value, dict):
            out += _leaves(value)
        else:
            out.append(value if value.ndim > 1 else value[:, None])
    return out


def resting_on(obj_pos: torch.Tensor, pad_xy: torch.Tensor, grasped: torch.Tensor) -> torch.Tensor:
    """[B, N] bool: an object [B,3] released and resting on each of N pads [B,N,2]."""
    on_xy = ((obj_pos[:, None, :2] - pad_xy).abs() <= PAD_HALF).all(-1)
    low = obj_pos[:, None, 2] <= 2 * PAD_HALF_HEIGHT + BLOCK_HALF + 0.01
    return on_xy & low & ~grasped[:, None]
