"""Held-out episodes as the evaluator plays them: the policies it runs (per step, or a chunk every
``query_every`` control steps through TorchRL's ``MultiAction``, each query timed), the episode records
(success, stage, failure and its reason, stuck arm), and ``run_episodes`` over a TorchRL ``Collector``
with a fixed set of episode indices (see ``evaluation`` for why not ``torchrl.collectors.Evaluator``), or
``run_ray_episodes`` over TorchRL's ``RayCollector``, the same episodes played by Ray actors."""

from __future__ import annotations

import functools
import time
import uuid
import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import Compose, MultiAction, StepCounter, TransformedEnv
from tqdm import tqdm

from ..collectors.policies import SAMPLING
from ..collectors.supervise import DEFAULT_MAX_RESTARTS, Restarts, RestartsExhausted, release_after_loss
from ..envs.factory import WorkerLost, make_scheduled_env
from ..envs.seeding import reset_seed
from ..memory.tokens import MemoryTokens

HELDOUT_SEED = 1000  # collection seed of evaluation episodes; training collections use small seeds
CHUNK_KEY = "action_chunk"  # the actions MultiAction executes, [*B, query_every, A]
NONFINITE_KEY = ("eval", "nonfinite_action")
LATENCY_KEY = ("eval", "query_latency")  # on Ray actors only: each query's seconds, brought back with its frame


def num_stages(task: str) -> int:
    from mani_skill.utils.registration import REGISTERED_ENVS

    if task not in REGISTERED_ENVS:
        raise ValueError(f"unknown task {task!r}")
    return int(getattr(REGISTERED_ENVS[task].cls, "NUM_STAGES", 1))


# -- policies as the evaluator runs them ---------------------------------------------------------------
class _TimedPolicy(TensorDictModuleBase):
    """Times every query; a non-finite action is replaced by 0 (hold still) and flagged for that env only."""

    query_every = 1  # control steps per query (one collector frame)
    latency_key = None  # also write each query's seconds into its frame, under this key (``record_latency_in``)

    def __init__(self, policy, out_key):
        super().__init__()
        self.policy, self.out_key = policy, out_key
        self.in_keys = list(getattr(policy, "in_keys", []))
        self.out_keys = [out_key, NONFINITE_KEY]
        self.latencies: list[float] = []

    def record_latency_in(self, key) -> None:
        """Write every query's latency into the tensordict too, under ``key``: a policy on a Ray actor times
        its queries there, and the driver reads them from the frames it gets back."""
        self.latency_key = key
        self.out_keys = [*self.out_keys, key]

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.policy(tensordict).get("action")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t0 = time.perf_counter()
        action = self.act(tensordict)
        self.latencies.append(time.perf_counter() - t0)
        batch = tensordict.batch_dims
        finite = torch.isfinite(action).flatten(batch).all(-1)
        action = torch.where(finite.reshape(*finite.shape, *[1] * (action.ndim - batch)), action,
                             torch.zeros_like(action))
        tensordict.set(self.out_key, action)
        tensordict.set(NONFINITE_KEY, (~finite).reshape(*finite.shape, 1))
        if self.latency_key is not None:
            tensordict.set(self.latency_key, torch.full((*finite.shape, 1), self.latencies[-1], dtype=torch.float64))
        return tensordict


class StepPolicy(_TimedPolicy):
    """A per-step policy (writes ``"action"``), queried every control step."""

    def __init__(self, policy):
        super().__init__(policy, "action")


class ChunkPolicy(_TimedPolicy):
    """A chunk VLA queried every ``query_every`` steps; the first ``query_every`` actions are executed."""

    def __init__(self, policy, query_every: int):
        chunk = policy.config.chunk_size
        if not 1 <= query_every <= chunk:
            raise ValueError(f"query_every must be in 1..{chunk} (the chunk size), got {query_every}")
        super().__init__(policy, CHUNK_KEY)
        self.query_every = query_every

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        chunk = self.policy(tensordict).get(("vla_action", "chunk"))
        return chunk[..., : self.query_every, :].clamp(-1.0, 1.0)


class UniformRandom(TensorDictModuleBase):
    """Uniform actions in [-1, 1] for whatever batch the env has (the chance-level reference)."""

    in_keys, out_keys = [], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("action", torch.rand(*tensordict.batch_size, getattr(self, "action_dim", 4)) * 2 - 1)


# -- episodes --------------------------------------------------------------------------------------------
STILL_MM_PER_STEP = 1.0  # tool-centre motion counted as still; the experts move it ~5-25 mm per control step
STUCK_STEPS = 20         # control steps (1 s at 20 Hz) of commanded motion without moving that make "stuck"
MOVING_COMMAND = 0.1     # |a_xyz| above this commands motion (the experts command 0.5 when far from a goal)


def stuck_runs(tcp: torch.Tensor, command: torch.Tensor, steps_per_frame: int = 1) -> list[tuple[int, int]]:
    """(first control step, control steps) of every stretch in which the arm was stuck.

    tcp [T+1, 3]: tool-centre positions (m) before and after each of T frames; command [T, 3]: the xyz
    command of each frame (a frame = ``steps_per_frame`` control steps). Stuck: the tool centre moves
    less than ``STILL_MM_PER_STEP`` per step while commanded to move, for at least ``STUCK_STEPS`` steps
    (the arm pushes against its reach, the table or an object instead of going anywhere)."""
    moved_mm = (tcp[1:] - tcp[:-1]).norm(dim=-1) * 1000 / steps_per_frame
    still = (moved_mm < STILL_MM_PER_STEP) & (command.norm(dim=-1) > MOVING_COMMAND)
    values, counts = torch.unique_consecutive(still, return_counts=True)
    starts = counts.cumsum(0) - counts
    return [(int(s) * steps_per_frame, int(n) * steps_per_frame) for v, s, n in zip(values, starts, counts)
            if v and n * steps_per_frame >= STUCK_STEPS]


def stuck_since(runs: list[tuple[int, int]], steps: int) -> int | None:
    """The first step of the stuck run (``stuck_runs``) that lasts to the end of a ``steps``-step episode, or None."""
    return runs[-1][0] if runs and sum(runs[-1]) == steps else None


def _stuck(trajectory: TensorDictBase, steps_per_frame: int) -> tuple[int | None, int]:
    """-> (``stuck_since``, control steps stuck in all) of one episode."""
    tcp = trajectory.get(("privileged", "tcp_pos"))
    tcp = torch.cat([tcp, trajectory.get(("next", "privileged", "tcp_pos"))[-1:]]).double()
    chunk = trajectory.get(CHUNK_KEY, None)  # [T, k, A] executed per frame; per-step policies: "action" [T, A]
    command = (chunk[..., :3].mean(-2) if chunk is not None else trajectory.get("action")[..., :3]).double()
    runs = stuck_runs(tcp, command, steps_per_frame)
    return stuck_since(runs, len(command) * steps_per_frame), sum(n for _, n in runs)


def _failed_by_the_clock(nxt: TensorDictBase) -> bool:
    """True where the task marked the episode failed only in its last frame, the one its time limit cut:
    GroceryCheckout and SwapBlocks judge an unfinished task failed when their clock runs out. That is a time
    limit, as on every other task, so the failure table tells a slow policy from a wrong one."""
    fail, truncated = nxt.get("fail").reshape(-1), nxt.get("truncated", None)
    return truncated is not None and bool(truncated.reshape(-1)[-1]) and not (len(fail) > 1 and bool(fail[-2]))


def _episode_record(trajectory: TensorDictBase, seed: int, steps_per_frame: int,
                    reset_seed_base: int | None = None) -> dict:
    """One episode's record. Its ``seed`` is the reset seed the episode played: ``seeding.reset_seed`` of its
    index, the evaluation ``seed`` and the env's ``reset_seed_base``, as the env computes it."""
    nxt = trajectory.get("next")
    stuck, stuck_steps = _stuck(trajectory, steps_per_frame)
    stage = int(nxt.get("stage")[-1])
    nonfinite = trajectory.get(NONFINITE_KEY, None)
    invalid = nxt.get(("privileged", "invalid"), None)
    reason = detail = None
    if nonfinite is not None and bool(nonfinite.any()):  # a policy that emitted NaN/inf fails, whatever followed
        reason = "non-finite action"
    elif invalid is not None and bool(invalid.any()):
        from ..envs.maniskill_env import invalid_reason

        # the reason is a category, so the failure table counts blow-ups together; the numbers go in the detail
        reason = f"simulation blow-up at S{stage}"
        detail = invalid_reason(float(nxt.get(("privileged", "object_speed"))[-1]),
                                float(nxt.get(("privileged", "object_distance"))[-1]),
                                name=nxt.get(("privileged", "blow_up_object"), [None])[-1])
    elif bool(nxt.get("success")[-1]):
        pass
    elif bool(nxt.get("fail")[-1]) and not _failed_by_the_clock(nxt):
        reason = f"task failure at S{stage}"
    else:
        reason = f"time limit at S{stage}" + (", arm stuck" if stuck is not None else "")
    index = int(trajectory.get("episode_index")[0])
    reward = nxt.get("reward", None)  # every control step's reward, summed (a chunk's frame holds its steps' sum)
    return {"episode_index": index, "seed": reset_seed(index, seed, reset_seed_base), "success": reason is None,
            "stage": stage, "length": int(nxt.get("step_count")[-1]), "failure": reason, "failure_detail": detail,
            "stuck_since": stuck, "stuck_steps": stuck_steps,
            "return": float(reward.sum()) if reward is not None else None}


def run_episodes(task: str, policy, *, episodes: int, num_envs: int = 2, seed: int = HELDOUT_SEED,
                 image_size: int = 64, obs_mode: str = "rgb", memory: MemoryTokens | None = None,
                 progress: bool = True, keep: int = 0, task_kwargs=None,
                 sampling: str = "deterministic", max_restarts: int = DEFAULT_MAX_RESTARTS,
                 restarts: list | None = None):
    """Roll ``policy`` (a ``StepPolicy`` or ``ChunkPolicy``) over episodes ``0..episodes-1`` of ``seed``
    (reset seeds ``seeding.reset_seed(i, seed, task_kwargs["reset_seed_base"])``, as the env resets them).

    A dead env worker is survived up to ``max_restarts`` times (``collectors.supervise``): the envs are
    built anew for the episodes not yet recorded, which are replayed from their seeds; each restart (its
    cause, the dead worker's exit code) is appended to ``restarts`` when a list is given. One more raises
    ``RestartsExhausted``.

    -> (records sorted by episode index, the first ``keep`` trajectories, env steps/s)."""
    supervisor = Restarts(max_restarts, f"eval {task}",
                          resume_hint="; no episode record is kept: run the evaluation again")
    records, kept, steps = {}, {}, 0
    bar = tqdm(total=episodes, desc=f"eval {task}", unit="ep", disable=not progress)
    began = time.perf_counter()
    try:
        with torch.no_grad():
            while len(records) < episodes:
                todo = [i for i in range(episodes) if i not in records]
                # (a transform belongs to one env: a rebuilt env gets a copy of the memory queue)
                queue = memory.clone() if len(supervisor) and memory is not None else memory
                try:
                    steps += _episodes_pass(task, policy, todo, records, kept, bar, seed=seed, num_envs=num_envs,
                                            image_size=image_size, obs_mode=obs_mode, memory=queue, keep=keep,
                                            task_kwargs=task_kwargs, sampling=sampling)
                except WorkerLost as err:  # rebuild for the episodes left, replayed from their seeds
                    supervisor.record(err, left=episodes - len(records))
                    steps += sum(records[i]["length"] for i in records if i in todo)
                finally:
                    if restarts is not None:
                        restarts[:] = supervisor.events
    finally:
        bar.close()
    seconds = time.perf_counter() - began
    return [records[i] for i in sorted(records)], [kept[i] for i in sorted(kept)], steps / max(seconds, 1e-9)


def _episodes_pass(task: str, policy, todo: list[int], records: dict, kept: dict, bar, *, seed: int,
                   num_envs: int, image_size: int, obs_mode: str, memory, keep: int, task_kwargs, sampling) -> int:
    """Play the episode indices ``todo`` on fresh envs into ``records`` / ``kept``; -> env steps recorded."""
    workers = max(1, min(num_envs, len(todo)))
    schedules = [todo[w::workers] for w in range(workers)]
    env = make_scheduled_env(task, schedules, seed=seed, obs_mode=obs_mode, image_size=image_size,
                             **(task_kwargs or {}))
    env = _evaluated_env(env, policy, memory)
    collector = Collector(env, policy, frames_per_batch=16 * workers, total_frames=-1, trajs_per_batch=1,
                          traj_format="cat", auto_register_policy_transforms=False,
                          exploration_type=SAMPLING[sampling])
    wanted, steps, lost = set(todo), 0, False
    try:
        for trajectory in collector:
            steps += _take_episode(trajectory, wanted, records, kept, bar, seed=seed, query_every=policy.query_every,
                                   keep=keep, task_kwargs=task_kwargs)
            if not wanted:
                break
    except WorkerLost:  # the episodes in flight are dropped: the caller replays them in fresh envs
        lost = True
        raise
    finally:
        if lost:
            release_after_loss(env, collector)
        else:
            collector.shutdown()
            if not env.is_closed:
                env.close()
    return steps


def _evaluated_env(env, policy, memory):
    """``env`` with the evaluator's transforms: the memory queue (if any), a step counter and, for a chunk
    policy, ``MultiAction`` (the transforms before it run at every control step)."""
    if isinstance(getattr(policy, "policy", None), UniformRandom):  # the env's action size (a suite's may differ)
        policy.policy.action_dim = env.action_spec.shape[-1]
    transforms = ([memory] if memory is not None else []) + [StepCounter()]
    if isinstance(policy, ChunkPolicy):
        transforms.append(MultiAction(action_key="action", chunk_key=CHUNK_KEY, reward_aggregation="sum"))
    return TransformedEnv(env, Compose(*transforms))


def _take_episode(trajectory, wanted: set, records: dict, kept: dict, bar, *, seed: int, query_every: int,
                  keep: int, task_kwargs) -> int:
    """Record one whole episode if its index is still ``wanted`` (keep its trajectory if below ``keep``);
    -> its control steps (0 for an episode not wanted: one played after a worker's schedule ran out)."""
    index = int(trajectory.get("episode_index")[0])
    if index not in wanted:
        return 0
    record = _episode_record(trajectory, seed, query_every, (task_kwargs or {}).get("reset_seed_base"))
    records[index] = record
    if index < keep:
        kept[index] = trajectory.exclude("memory").clone()
    wanted.discard(index)
    bar.update(1)
    bar.set_postfix(success=f"{sum(r['success'] for r in records.values()) / len(records):.2f}")
    return record["length"]


# -- the same episodes on Ray actors ----------------------------------------------------------------------
_ON_ACTOR: dict[str, tuple] = {}  # in a Ray actor's process: run token -> (policy, memory) built there


def _actor_built(build, token: str) -> tuple:
    """This actor's (policy, memory transform), built once by ``build()``: its env factory and its policy factory
    both need them, and they are unpickled separately on the actor, so they meet here."""
    if token not in _ON_ACTOR:
        policy, memory = build()
        policy.record_latency_in(LATENCY_KEY)
        _ON_ACTOR[token] = policy, memory
    return _ON_ACTOR[token]


def _actor_policy(build, token: str):
    return _actor_built(build, token)[0]


def _actor_env(build, token: str, env):
    return _evaluated_env(env, *_actor_built(build, token))


def whole_episodes(batch: TensorDictBase) -> list[TensorDictBase]:
    """The episodes of a batch one worker yielded, its frames in time order (env dims of one allowed): cut after
    every ``("next", "done")``; each piece must be one episode index and end done, or the batch is refused."""
    frames = batch.reshape(-1)
    done = frames.get(("next", "done")).reshape(len(frames), -1).any(-1)
    ends = (torch.nonzero(done).flatten() + 1).tolist()
    if not ends or ends[-1] != len(frames):
        raise RuntimeError(f"a collected batch of {len(frames)} frames ends inside an episode (not done)")
    episodes = [frames[start:end] for start, end in zip([0, *ends[:-1]], ends)]
    for episode in episodes:
        indices = episode.get("episode_index").unique().tolist()
        if len(indices) != 1:
            raise RuntimeError(f"a collected episode of {len(episode)} frames holds episode indices {indices}")
    return episodes


def run_ray_episodes(task: str, build, *, episodes: int, workers: int, address: str | None = None,
                     seed: int = HELDOUT_SEED, image_size: int = 64, obs_mode: str = "rgb", query_every: int = 1,
                     progress: bool = True, keep: int = 0, task_kwargs=None, sampling: str = "deterministic"):
    """``run_episodes`` on ``workers`` Ray actors: TorchRL's ``RayCollector`` (``make_distributed_collector``,
    ``kind="ray"``) on the cluster at ``address``, by default a new local one on loopback, shut down after.

    Actor ``w`` has one env that plays episode indices ``w, w + workers, ...`` (``todo[w::workers]``, as the
    local path splits them) with the same reset seeds, wrapped there in the same memory queue, step counter
    and ``MultiAction``; its collector gives back one whole episode at a time (``trajs_per_batch=1``), which is
    recorded by the same ``_episode_record``, so the records equal a local run's. ``build`` is a picklable
    callable run once on each actor -> (``StepPolicy`` or ``ChunkPolicy``, ``MemoryTokens`` or None): a
    checkpoint is loaded there (collectors load none), a scripted policy built there. ``query_every``: the
    policy's, for the records. The query latencies are timed on the actors, one env per query, over the
    recorded episodes.

    A lost actor is not replaced (no restarts, unlike ``run_episodes``): the run ends with a one-line
    ``RestartsExhausted`` and no record is kept.

    -> (records sorted by episode index, the first ``keep`` trajectories, env steps/s,
    ``{"latencies": [...], "address": the cluster's GCS address}``)."""
    import ray

    from ..collectors.distributed import make_distributed_collector

    todo = list(range(episodes))
    workers = max(1, min(workers, episodes))
    token = uuid.uuid4().hex  # names this run's policy and memory in each actor's process
    records, kept, latencies, steps, wanted = {}, {}, [], 0, set(todo)
    bar = tqdm(total=episodes, desc=f"eval {task} (ray)", unit="ep", disable=not progress)
    began, collector = time.perf_counter(), None
    try:
        with warnings.catch_warnings():
            # TorchRL's notes for a central policy whose weights it would send out: here each actor builds its own
            for note in ("The policy is not an nn.Module", "RayCollector iteration started before weight sync"):
                warnings.filterwarnings("ignore", message=note, category=UserWarning)
            collector = make_distributed_collector(
                task, workers=workers, kind="ray", sync=False, policy=functools.partial(_actor_policy, build, token),
                env_transform=functools.partial(_actor_env, build, token), seed=seed,
                schedules=[todo[w::workers] for w in range(workers)], obs_mode=obs_mode, image_size=image_size,
                task_kwargs=task_kwargs, ray_address=address, frames_per_batch=16, total_frames=-1,
                trajs_per_batch=1, exploration_type=SAMPLING[sampling],
                collector_kwargs={"traj_format": "cat", "auto_register_policy_transforms": False})
            cluster = ray.get_runtime_context().gcs_address
            for batch in collector:
                for trajectory in whole_episodes(batch):
                    if int(trajectory.get("episode_index")[0]) in wanted:
                        latencies += trajectory.get(LATENCY_KEY).reshape(-1).tolist()
                    steps += _take_episode(trajectory.exclude(LATENCY_KEY), wanted, records, kept, bar, seed=seed,
                                           query_every=query_every, keep=keep, task_kwargs=task_kwargs)
                if not wanted:
                    break
    except ray.exceptions.RayActorError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise RestartsExhausted(f"eval {task}: a Ray actor was lost after {len(records)} of {episodes} episodes "
                                f"({first}); Ray evaluations are not restarted and no episode record is kept: "
                                "run the evaluation again", []) from None
    finally:
        if collector is not None:
            collector.shutdown()
        bar.close()
    seconds = time.perf_counter() - began
    return ([records[i] for i in sorted(records)], [kept[i] for i in sorted(kept)], steps / max(seconds, 1e-9),
            {"latencies": latencies, "address": cluster})


__all__ = ["HELDOUT_SEED", "num_stages", "StepPolicy", "ChunkPolicy", "UniformRandom", "run_episodes",
           "run_ray_episodes", "whole_episodes", "stuck_runs", "stuck_since"]
