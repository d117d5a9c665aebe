"""TorchRL ``EnvBase`` over a (batched) ManiSkill3 environment.

TorchRL's GymWrapper rejects a ManiSkill env as it is (its action space is
batched while its spec is not), so this is a direct wrapper in the manner of
``torchrl/envs/libs/isaac_lab.py``: one batched simulator, ``batch_size=[num_envs]``,
partial resets through ManiSkill's ``env_idx`` option. It writes the keys of the
TorchRL VLA schema plus ``("privileged", ...)`` for the experts.
"""

from __future__ import annotations

import inspect

import gymnasium as gym
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from . import lite_meshes as _lite_meshes  # noqa: F401  registers the Panda that wears decimated meshes
from . import tasks as _tasks  # registers the memory tasks with ManiSkill
from .camera_shader import camera_sensor_configs, uses_lut_free_pack
from .rendering import LUT_FREE_SHADER_ENV, resolve_render_backend, resolve_sim_backend
from .blowup import MAX_OBJECT_SPEED, OBJECT_NAME_BYTES, WORKSPACE_RADIUS, BlowUpCheck, invalid_reason, object_name
from .checks import (_no_download_prompt, check_assets, check_task, check_task_options, check_views,
                     missing_assets, nonfinite_action_error, registered_max_steps, registered_tasks)
from .seeding import MAX_RESET_SEED, SEED_STRIDE, episode_seed, reset_seed
from .tasks.standard import INSTRUCTIONS, SHOWN_OBJECTS, STANDARD_TASKS, standard_task_kwargs

# Our view names -> ManiSkill sensor uid, and the TensorDict key each is written to.
VIEWS = {
    "base": ("base_camera", ("observation", "image")),
    "wrist": ("hand_camera", ("observation", "wrist_image")),
}
OBS_MODES = ("rgb", "state")
ACTION_DIM = 4  # our tasks' pd_ee_delta_pos: dx, dy, dz, gripper (other controllers: the env's action space)
CONTROL_MODE = "pd_ee_delta_pos"
REWARD_MODE = "sparse"
STANDARD_PRIVILEGED_ACTORS = ("cube", "obj", "cubeA", "cubeB", "goal_site", "goal_region")
NONFINITE_ACTIONS = ("raise", "clamp")


class ManiSkillEnv(EnvBase):
    """A ManiSkill3 task as a TorchRL env.

    Args:
        task: a registered ManiSkill3 env id (ours or ManiSkill's own).
        num_envs: sub-environments simulated together (GPU sim; 1 on ``physx_cpu``).
        obs_mode: ``"rgb"`` (camera images + state) or ``"state"`` (no rendering).
        image_size: square camera resolution.
        views: camera views, from ``VIEWS``.
        unbatched: drop the leading batch dimension of a single env (used for
            the workers of a ``ParallelEnv``).
        max_episode_steps: time limit; defaults to the task's own.
        episode_schedule: episode indices this env plays, one per reset, each reset
            with seed ``episode_seed(index, seed)``; after the last one the env
            plays unscheduled episodes with ``episode_index == -1``. This makes an
            episode's content a function of its index alone, whichever worker
            plays it (collection with ``--resume`` relies on it). Up to PhysX's solver
            state, which one process carries from episode to episode: the same
            episode played first in a process and after others differs (PutBackBlock-v1,
            40 steps: actions by 1.6e-5), and on some tasks by what was played before
            (SwapBlocks-v1: in every episode of a reversed schedule).
        fresh_scene: rebuild the scene at every reset (ManiSkill's ``reconfigure``),
            so that an episode is bit-for-bit a function of its index alone,
            whatever the process played before (a collection restarted after a dead
            worker, or resumed, then equals an undisturbed one exactly, file bytes
            included); slower resets. Needs ``num_envs=1`` (a rebuilt scene resets
            every sub-env).
        frame_every: render the cameras only every this many control steps (and
            at reset); in between the images hold the last rendered frame. Match
            it to the memory update rate when nothing else reads the frames.
        nonfinite_action: what a step does with an action holding NaN or inf:
            ``"raise"`` (default) a ValueError naming the env indices; ``"clamp"``
            replaces NaN by 0 and +-inf by the action bounds, steps, and sets
            ``"nonfinite_action"`` (bool [B,1], a key present only in this mode)
            for the envs whose action was replaced.
        record_sim_state: also write ``("privileged", "sim_state")``, the whole env state
            (``get_state()``, a memory task's progress included) of every step, so a collected
            episode can be replayed; off by default, since only collection stores it.
        max_object_speed, workspace_radius: simulation blow-up limits. A dynamic
            actor faster than ``max_object_speed`` (m/s), farther than
            ``workspace_radius`` (m) from the env origin, or with a non-finite pose
            or velocity (or non-finite robot joints) makes the step invalid:
            ``("privileged", "invalid")`` (bool [B,1]) and terminates the episode.
            ``("privileged", "object_speed" | "object_distance")`` hold the largest
            speed and distance of any dynamic actor (inf where not finite);
            ``invalid_reason`` words them. These are sim-state diagnostics,
            stripped with the rest of ``"privileged"``. Collection never stores an
            invalid episode. Distances are measured from the nearest of the env origin
            and the reset positions of the episode's dynamic actors, so objects a task
            parks far away on purpose (and brings back to a start position) are no
            blow-up; ``("privileged", "blow_up_object")`` (uint8 [B, 48]) names the actor
            nearest to or past the limits (``object_name`` decodes it).
        control_mode, reward_mode: ManiSkill's; the action spec is the env's action space
            (default: our tasks' 4-d ``pd_ee_delta_pos`` and sparse reward).
        wrappers: callables ``gym_env -> gym_env`` applied in order right after ``gym.make``
            (e.g. a suite's own wrappers); the env steps through them.
        suite: a benchmark suite of ``envs.suites`` (e.g. ``"mikasa-vla"``): its controller,
            reward mode and wrappers, unless given here. Its evaluation seeds are the evaluator's
            part (``envs.suites.evaluation_kwargs``): a collection under a suite plays its own seeds.
        reset_seed_base: scheduled episode ``i`` is reset with seed ``reset_seed_base + i``
            instead of ``episode_seed(i, seed)`` (a benchmark's own evaluation seeds), see
            ``seeding.reset_seed``.
    """

    def __init__(self, task: str, *, num_envs: int = 1, obs_mode: str = "rgb", image_size: int = 64,
                 views=("base", "wrist"), sim_backend: str = "auto", render_backend: str = "auto",
                 seed: int | None = None, unbatched: bool = False, max_episode_steps: int | None = None,
                 episode_schedule=None, frame_every: int = 1, nonfinite_action: str = "raise",
                 record_sim_state: bool = False,
                 max_object_speed: float = MAX_OBJECT_SPEED, workspace_radius: float = WORKSPACE_RADIUS,
                 control_mode: str | None = None, reward_mode: str | None = None, wrappers=(),
                 suite: str | None = None, reset_seed_base: int | None = None, fresh_scene: bool = False,
                 **task_kwargs):
        self.validate_args(task, obs_mode=obs_mode, views=views, nonfinite_action=nonfinite_action,
                           image_size=image_size, suite=suite, **task_kwargs)
        if suite is not None:
            from .suites import suite_env_kwargs

            protocol = suite_env_kwargs(suite, task)
            control_mode = control_mode or protocol["control_mode"]
            reward_mode = reward_mode or protocol["reward_mode"]
            wrappers = tuple(protocol["wrappers"]) + tuple(wrappers)
        self.suite = suite
        self.control_mode = control_mode or CONTROL_MODE
        self.reward_mode = reward_mode or REWARD_MODE
        self._reset_seed_base = reset_seed_base
        if unbatched and num_envs != 1:
            raise ValueError("unbatched=True needs num_envs=1")
        if fresh_scene and num_envs != 1:
            raise ValueError(f"fresh_scene=True needs num_envs=1, got num_envs={num_envs}: a rebuilt scene resets "
                             "every sub-env, also those still in an episode")
        self.task = task
        self.nonfinite_action = nonfinite_action
        self.record_sim_state = bool(record_sim_state)
        self.max_object_speed, self.workspace_radius = float(max_object_speed), float(workspace_radius)
        self.obs_mode = obs_mode
        self.views = tuple(views) if obs_mode == "rgb" else ()
        self.unbatched = unbatched
        if task in STANDARD_TASKS:
            task_kwargs = {**standard_task_kwargs(task), **task_kwargs}
        sim = resolve_sim_backend(sim_backend)
        render = resolve_render_backend(render_backend, obs_mode)
        sensor_configs = camera_sensor_configs(image_size, render)
        from mani_skill.utils import download_asset

        prompt, download_asset.prompt_yes_no = download_asset.prompt_yes_no, _no_download_prompt
        try:
            self._gym_env = gym.make(
                # Cameras are read by _render_views, only on the steps that need a frame.
                task, num_envs=num_envs, obs_mode="state",
                control_mode=self.control_mode, reward_mode=self.reward_mode, sim_backend=sim,
                render_backend=render, sensor_configs=sensor_configs, **task_kwargs)
        finally:
            download_asset.prompt_yes_no = prompt
        self.base = self._gym_env.unwrapped
        try:
            for wrap in wrappers:
                self._gym_env = wrap(self._gym_env)
        except Exception:
            self.base.close()
            raise
        if uses_lut_free_pack(sensor_configs) and any(s.render_system.cubemap is not None for s in self.base.scene.sub_scenes):
            self.base.close()
            raise RuntimeError(f"task {task!r} sets an environment map, which the camera shader without the "
                               f"BRDF look-up table would light wrongly: run with {LUT_FREE_SHADER_ENV}=0")
        self.max_episode_steps = int(max_episode_steps or getattr(self.base, "episode_steps", None)
                                     or STANDARD_TASKS.get(task) or registered_max_steps(task))
        sensors = set(getattr(self.base, "_sensors", {}))
        missing = [v for v in self.views if VIEWS[v][0] not in sensors]
        if missing:
            self.base.close()
            raise ValueError(f"task {task!r} with robot {self.base.robot_uids!r} has no camera for view(s) "
                             f"{missing}; its cameras are {sorted(sensors)}")
        device = self.base.device
        batch = torch.Size([] if unbatched else [num_envs])
        super().__init__(device=device, batch_size=batch)
        self._blow_up = BlowUpCheck(self.base, max_object_speed=self.max_object_speed,
                                    workspace_radius=self.workspace_radius, device=device)
        if frame_every < 1:
            raise ValueError(f"frame_every must be >= 1, got {frame_every}")
        self.frame_every = int(frame_every)
        self._frames: dict = {}
        self._pending_seed = seed
        if episode_schedule is not None and num_envs != 1:
            raise ValueError("episode_schedule needs one env per process (num_envs=1)")
        self._schedule = None if episode_schedule is None else [int(i) for i in episode_schedule]
        self._seed_base = 0 if seed is None else int(seed)
        self._episode_index = -1
        self.fresh_scene = bool(fresh_scene)
        self._make_specs(image_size)

    @staticmethod
    def validate_args(task: str, *, obs_mode: str = "rgb", views=("base", "wrist"), nonfinite_action: str = "raise",
                      image_size: int = 64, suite: str | None = None, **options) -> None:
        """Fail early, naming the bad value, before any simulator is started. ``options``: the rest of the
        constructor's keywords; those it does not take itself must be options of the task's env class."""
        if suite is not None:
            from .suites import suite_check_assets, suite_env_kwargs

            suite_env_kwargs(suite, task)  # registers the suite's tasks and checks the id
            suite_check_assets(suite, task, rendering=obs_mode == "rgb" and bool(views))
        check_task(task)
        check_task_options(task, set(options) - ENV_KEYWORDS)
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 1:
            raise ValueError(f"image_size={image_size!r}: must be a positive integer (square camera resolution)")
        check_views(views)
        check_assets(task)
        if nonfinite_action not in NONFINITE_ACTIONS:
            raise ValueError(f"unknown nonfinite_action {nonfinite_action!r}; choose one of {NONFINITE_ACTIONS}")
        if obs_mode not in OBS_MODES:
            raise ValueError(f"unknown obs_mode {obs_mode!r}; choose one of {OBS_MODES}")
        unknown = [v for v in views if v not in VIEWS]
        if unknown:
            raise ValueError(f"unknown view(s) {unknown}; available views: {list(VIEWS)}")

    # -- specs -----------------------------------------------------------------
    def _make_specs(self, image_size: int) -> None:
        b, dev = self.batch_size, self.device
        obs = {}
        for view in self.views:
            obs[VIEWS[view][1][1]] = Bounded(0, 255, shape=(*b, 3, image_size, image_size),
                                             dtype=torch.uint8, device=dev)
        obs["state"] = Unbounded(shape=(*b, self._proprio().shape[-1]), device=dev)
        priv = {k: Unbounded(shape=(*b, *v.shape[1:]), dtype=v.dtype, device=dev)
                for k, v in self._privileged().items()}
        # numbers, not a reason string: ParallelEnv workers cannot pass nested non-tensor keys back
        priv["invalid"] = Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev)
        priv["object_speed"] = Unbounded(shape=(*b, 1), device=dev)
        priv["object_distance"] = Unbounded(shape=(*b, 1), device=dev)
        priv["blow_up_object"] = Unbounded(shape=(*b, OBJECT_NAME_BYTES), dtype=torch.uint8, device=dev)
        # the whole env state (ManiSkill's get_state(); a memory task appends its progress): an episode replays from it
        if self.record_sim_state:
            priv["sim_state"] = Unbounded(shape=(*b, self.base.get_state().shape[-1]), device=dev)
        self.observation_spec = Composite(
            observation=Composite(obs, shape=b, device=dev),
            privileged=Composite(priv, shape=b, device=dev),
            language_instruction=NonTensor(shape=b, example_data="an instruction", device=dev),
            success=Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev),
            fail=Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev),
            stage=Unbounded(shape=(*b, 1), dtype=torch.int64, device=dev),
            episode_index=Unbounded(shape=(*b, 1), dtype=torch.int64, device=dev),
            shape=b, device=dev)
        if self.nonfinite_action == "clamp":
            self.observation_spec["nonfinite_action"] = Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev)
        self.action_spec = self._action_spec_of_env()
        self.reward_spec = Unbounded(shape=(*b, 1), device=dev)
        self.done_spec = Composite(
            done=Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev),
            terminated=Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev),
            truncated=Binary(n=1, shape=(*b, 1), dtype=torch.bool, device=dev),
            shape=b, device=dev)

    def _action_spec_of_env(self) -> Bounded:
        """The env's own (per sub-env) action space as a TorchRL spec."""
        space = self.base.single_action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"task {self.task!r} with control mode {self.control_mode!r} has action space {space}; "
                             "only a flat Box is supported")
        b, dev = self.batch_size, self.device
        low, high = torch.as_tensor(space.low, dtype=torch.float32), torch.as_tensor(space.high, dtype=torch.float32)
        if (low == low[0]).all() and (high == high[0]).all():
            low, high = float(low[0]), float(high[0])
        else:
            low, high = low.expand(*b, -1).clone(), high.expand(*b, -1).clone()
        return Bounded(low, high, shape=(*b, space.shape[0]), device=dev)

    @property
    def action_dim(self) -> int:
        return int(self.action_spec.shape[-1])

    # -- reading the simulator -------------------------------------------------
    def _proprio(self) -> torch.Tensor:
        agent = self.base.agent
        return torch.cat([agent.robot.get_qpos(), agent.tcp_pose.raw_pose], -1).float()

    def _privileged(self) -> dict:
        if hasattr(self.base, "privileged_state"):
            return self.base.privileged_state()
        agent = self.base.agent
        priv = {"tcp_pos": agent.tcp_pose.p.clone(),
                "gripper_width": agent.robot.get_qpos()[:, -2:].sum(-1, keepdim=True)}
        for name in STANDARD_PRIVILEGED_ACTORS:
            actor = getattr(self.base, name, None)
            if actor is not None:
                priv[f"{name}_pos"] = actor.pose.p.clone()
                if name in ("cube", "obj", "cubeA", "cubeB"):
                    priv[f"{name}_grasped"] = agent.is_grasping(actor)[:, None]
        return priv

    def _instructions(self, info: dict | None = None) -> list[str]:
        """Ours (``instructions``), else the env's own (``language_instruction`` / ``LANGUAGE_INSTRUCTION``,
        or ``info["language_instruction"]``), else our table of standard tasks, else the task id."""
        n = self.base.num_envs
        if hasattr(self.base, "instructions"):
            return list(self.base.instructions)
        for text in (getattr(self.base, "language_instruction", None), getattr(self.base, "LANGUAGE_INSTRUCTION", None),
                     (info or {}).get("language_instruction")):
            if isinstance(text, str) and text:
                return [text] * n
            if isinstance(text, (list, tuple)) and len(text) == n and all(isinstance(t, str) for t in text):
                return list(text)
        return [INSTRUCTIONS.get(self.task, self.task)] * n

    def _squeeze(self, x):
        return x[0] if self.unbatched else x

    def _render_views(self) -> dict:
        """Current camera frames [N,3,H,W] uint8 of the requested views.

        ManiSkill's own rgb observation path, for our views only and without depth.
        """
        base = self.base
        shown = [getattr(base, name, None) for name in SHOWN_OBJECTS.get(self.task, ())]
        for obj in base._hidden_objects:
            if any(obj is s for s in shown):  # the task's instruction names it (SHOWN_OBJECTS)
                obj.show_visual()
            else:
                obj.hide_visual()
        base.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        sensors = [base.scene.sensors[VIEWS[view][0]] for view in self.views]
        for sensor in sensors:
            sensor.capture()
        return {VIEWS[view][1]: sensor.get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"]
                .permute(0, 3, 1, 2).contiguous() for view, sensor in zip(self.views, sensors)}

    def _observation(self, obs, info: dict) -> TensorDict:
        n = self.base.num_envs
        if self.views and (not self._frames or bool((self.base.elapsed_steps % self.frame_every == 0).any())):
            self._frames = self._render_views()
        out = {key: frame.clone() for key, frame in self._frames.items()}
        out[("observation", "state")] = self._proprio()
        for k, v in self._privileged().items():
            out[("privileged", k)] = v
        if self.record_sim_state:
            out[("privileged", "sim_state")] = self.base.get_state().float()
        success = info.get("success", torch.zeros(n, dtype=torch.bool, device=self.device))
        fail = info.get("fail", torch.zeros(n, dtype=torch.bool, device=self.device))
        stage = info.get("stage", success.long())
        out["success"] = success.reshape(n, 1).bool()
        out["fail"] = fail.reshape(n, 1).bool()
        out["stage"] = stage.reshape(n, 1).long()
        out["episode_index"] = torch.full((n, 1), self._episode_index, dtype=torch.long, device=self.device)
        td = TensorDict({k: self._squeeze(v) for k, v in out.items()}, batch_size=self.batch_size,
                        device=self.device)
        texts = self._instructions(info)
        td.set("language_instruction", NonTensorData(texts[0], device=self.device) if self.unbatched
               else NonTensorStack.from_list(texts))
        return td

    # -- EnvBase API -----------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1)
        options = {}
        if mask is not None and not mask.all() and self.base.num_envs > 1:
            options["env_idx"] = mask.nonzero().squeeze(-1).to(self.device)
        seed, self._pending_seed = self._pending_seed, None
        if self.fresh_scene:  # a new scene: nothing of the previous episodes' physics carries over
            options["reconfigure"] = True
        if self._schedule is not None:
            self._episode_index = self._schedule.pop(0) if self._schedule else -1
            if self._episode_index >= 0:
                seed = reset_seed(self._episode_index, self._seed_base, self._reset_seed_base)
        obs, info = self._gym_env.reset(seed=seed, options=options)
        if self.fresh_scene:  # the blow-up check must watch the new scene's actors, not the old ones
            self._blow_up.forget()
        self._blow_up.record_start(options.get("env_idx"))
        td = self._observation(obs, info)
        zeros = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        td.update({"done": zeros, "terminated": zeros.clone(), "truncated": zeros.clone(),
                   ("privileged", "invalid"): zeros.clone()})
        invalid, speed, distance, name = self._blow_up()
        td.update({("privileged", "object_speed"): self._squeeze(speed[:, None]),
                   ("privileged", "object_distance"): self._squeeze(distance[:, None]),
                   ("privileged", "blow_up_object"): self._squeeze(name)})
        if self.nonfinite_action == "clamp":
            td.set("nonfinite_action", zeros.clone())
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.base.num_envs
        dim = self.action_dim
        action = tensordict.get("action")
        if action.numel() != n * dim or action.shape[-1] != dim:
            raise ValueError(f"{self.task}: action of shape {list(action.shape)}; this env takes "
                             f"{[*self.batch_size, dim]} (batch {list(self.batch_size)}, {dim} values)")
        action = action.reshape(n, dim)
        nonfinite = ~torch.isfinite(action).all(-1)
        if nonfinite.any():
            if self.nonfinite_action == "raise":
                raise nonfinite_action_error(self.task, action)
            space = self.action_spec.space
            action = torch.where(torch.isnan(action), torch.zeros_like(action), action).clamp(
                space.low.reshape(-1, dim), space.high.reshape(-1, dim))
        obs, reward, terminated, _, info = self._gym_env.step(action)
        truncated = self.base.elapsed_steps.reshape(n) >= self.max_episode_steps
        invalid, speed, distance, name = self._blow_up()
        terminated = terminated.reshape(n).bool() | invalid
        td = self._observation(obs, info)
        td.update({
            "reward": self._squeeze(reward.reshape(n, 1).float()),
            "terminated": self._squeeze(terminated[:, None]),
            "truncated": self._squeeze(truncated[:, None]),
            "done": self._squeeze((terminated | truncated)[:, None]),
            ("privileged", "invalid"): self._squeeze(invalid[:, None]),
            ("privileged", "object_speed"): self._squeeze(speed[:, None]),
            ("privileged", "object_distance"): self._squeeze(distance[:, None]),
            ("privileged", "blow_up_object"): self._squeeze(name),
        })
        if self.nonfinite_action == "clamp":
            td.set("nonfinite_action", self._squeeze(nonfinite[:, None]))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self._pending_seed = seed

    def close(self, *, raise_if_closed: bool = True):
        self._gym_env.close()
        super().close(raise_if_closed=raise_if_closed)


# The keywords ManiSkillEnv takes itself; the others it is given are the task env's options.
ENV_KEYWORDS = frozenset(inspect.signature(ManiSkillEnv.__init__).parameters) - {"self", "task", "task_kwargs"}
