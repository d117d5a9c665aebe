"""A memory-free RL baseline: Stable-Baselines3 PPO (MLP on the learner-visible state), evaluated like the VLAs.

PPO trains online on ``make_sb3_vec_env`` (one ManiSkill simulator per SB3 worker process), then
the trained policy runs as a TensorDict module (reads ``("observation", "state")``, writes
``"action"``) through ``nativemem_rl.eval.evaluation``: the same held-out episodes, the same
success CI, stage rates and failure reasons as every other policy, written as ``OUT/eval.json``
(``eval.md``, ``eval.png``) in the evaluator's format.

Heavy imports (torch, SB3) happen inside the functions so that ``nativemem --help`` stays fast.
The MLP sees only proprioception (qpos, TCP pose): no camera, no instruction, no history and
no object pose (those are privileged), so it cannot locate the objects and cannot remember;
with the task's sparse reward and a short budget expect 0%.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..collectors.disk import write_text

ALGOS = ("ppo",)
MODEL_FILE = "model.zip"
RESULT_FILE = "sb3_baseline.json"


def _progress_callback(total: int, enabled: bool):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        def _on_training_start(self):
            self.bar = tqdm(total=total, desc="sb3 ppo", unit="step", disable=not enabled)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self):
            self.bar.close()

    return Progress()


def train_sb3_baseline(task: str, *, steps: int, out: str | Path, algo: str = "ppo", n_envs: int = 2, seed: int = 0,
                       reward_mode: str = "sparse", n_steps: int = 256, batch_size: int = 64, n_epochs: int = 4,
                       learning_rate: float = 3e-4, eval_episodes: int = 20, eval_envs: int = 2,
                       eval_seed: int | None = None, threads: int = 1, progress: bool = True,
                       task_kwargs: dict | None = None) -> dict:
    """Train, save ``OUT/model.zip``, evaluate; returns the summary also written to ``OUT/sb3_baseline.json``.

    ``n_steps`` is PPO's rollout length per env (a rollout is ``n_steps * n_envs`` steps)."""
    import torch
    from stable_baselines3 import PPO

    from ..envs.sb3 import REWARD_MODES, make_sb3_vec_env
    from ..eval.episodes import HELDOUT_SEED

    checks = [("algo", algo, algo in ALGOS, f"one of {list(ALGOS)}"), ("steps", steps, steps >= 1, ">= 1"),
              ("n_envs", n_envs, n_envs >= 1, ">= 1"), ("n_steps", n_steps, n_steps >= 2, ">= 2"),
              ("batch_size", batch_size, 2 <= batch_size <= n_steps * n_envs,
               f"in 2..n_steps*n_envs={n_steps * n_envs}"),
              ("n_epochs", n_epochs, n_epochs >= 1, ">= 1"),
              ("eval_episodes", eval_episodes, eval_episodes >= 1, ">= 1"),
              ("reward_mode", reward_mode, reward_mode in REWARD_MODES, f"one of {list(REWARD_MODES)}"),
              ("threads", threads, threads >= 1, ">= 1")]
    bad = [f"{name}={value!r} (must be {rule})" for name, value, ok, rule in checks if not ok]
    if bad:
        raise ValueError("sb3-baseline: " + "; ".join(bad))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        venv = make_sb3_vec_env(task, n_envs, "state", seed=seed, reward_mode=reward_mode, **(task_kwargs or {}))
        try:
            model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=batch_size, n_epochs=n_epochs,
                        learning_rate=learning_rate, seed=seed, device="cpu", verbose=0)
            began = time.perf_counter()
            model.learn(total_timesteps=steps, callback=_progress_callback(steps, progress))
            seconds = time.perf_counter() - began
            train_episodes = [float(s) for s in model.ep_success_buffer]
            model.save(out / MODEL_FILE)
        finally:
            venv.close()
        train = {"algo": algo, "policy": "MlpPolicy", "obs": "state", "reward_mode": reward_mode, "n_envs": n_envs,
                 "n_steps": n_steps, "batch_size": batch_size, "n_epochs": n_epochs, "learning_rate": learning_rate,
                 "seed": seed, "steps": int(model.num_timesteps), "seconds": round(seconds, 2),
                 "steps_per_s": round(model.num_timesteps / seconds, 2),
                 "train_success_recent": (sum(train_episodes) / len(train_episodes)) if train_episodes else None,
                 "train_episodes_recent": len(train_episodes), "model": str(out / MODEL_FILE)}
        report = evaluate_sb3(out / MODEL_FILE, task, episodes=eval_episodes, num_envs=eval_envs,
                              seed=HELDOUT_SEED if eval_seed is None else eval_seed, out=out, progress=progress,
                              train=train, task_kwargs=task_kwargs)
    finally:
        torch.set_num_threads(previous)
    summary = {"task": task, "out": str(out), "train": train,
               "eval": {k: report[k] for k in ("episodes", "seed", "success_rate", "ci_low", "ci_high",
                                               "stage_success", "failures", "mean_length")},
               "eval_json": str(out / "eval.json")}
    write_text(out / RESULT_FILE, json.dumps(summary, indent=2))
    return summary


def evaluate_sb3(model_path: str | Path, task: str, *, episodes: int, num_envs: int = 2, seed: int | None = None,
                 out: str | Path | None = None, progress: bool = True, train: dict | None = None,
                 task_kwargs: dict | None = None) -> dict:
    """A saved SB3 model through the evaluator's episodes and statistics; the evaluator's report format."""
    from stable_baselines3 import PPO

    from ..eval.episodes import HELDOUT_SEED, StepPolicy, num_stages, run_episodes
    from ..eval.report import summarize, write_report
    from .sb3_policy import SB3Policy

    seed = HELDOUT_SEED if seed is None else seed
    model = PPO.load(str(model_path), device="cpu")
    policy = StepPolicy(SB3Policy(model))
    records, kept, steps_per_s = run_episodes(task, policy, episodes=episodes, num_envs=num_envs, seed=seed,
                                              obs_mode="state", progress=progress, task_kwargs=task_kwargs)
    report = {"task": task, "policy": f"sb3-ppo:{model_path}", "seed": seed, "num_envs": num_envs,
              "kind": "sb3", "query_every": 1, "memory": False,
              # Online RL has no dataset manifest: SB3 seeds the first reset of worker i with seed + i and
              # later resets draw from ManiSkill's own episode RNG, not from episode_seed(i, eval seed).
              "heldout": {"checked": False, "reason": "online RL: no training episode seeds recorded"},
              "env_steps_per_s": round(steps_per_s, 2),
              **summarize(records, num_stages(task), policy.latencies), "episode_records": records}
    if train is not None:
        report["train"] = train
    if out is not None:
        write_report(report, kept, Path(out))
    return report


def sb3_baseline_cmd(args) -> int:
    """Train a Stable-Baselines3 PPO (MLP on state, no memory) as a memory-free RL baseline and evaluate it."""
    out = args.out or f"runs/sb3_{args.algo}_{args.task.split('-v')[0]}"
    summary = train_sb3_baseline(args.task, steps=args.steps, out=out, algo=args.algo, n_envs=args.n_envs,
                                 seed=args.seed, reward_mode=args.reward, n_steps=args.n_steps,
                                 batch_size=args.batch_size, n_epochs=args.n_epochs, learning_rate=args.lr,
                                 eval_episodes=args.eval_episodes, eval_envs=args.eval_envs, eval_seed=args.eval_seed,
                                 threads=args.threads, progress=not args.no_progress,
                                 task_kwargs={"max_episode_steps": args.max_episode_steps}
                                 if args.max_episode_steps else None)
    t, e = summary["train"], summary["eval"]
    print(f"sb3 {t['algo']} {args.task}: {t['steps']} steps in {t['seconds']} s ({t['steps_per_s']} steps/s); "
          f"held-out success {e['success_rate']:.1%} (95% CI {e['ci_low']:.1%} - {e['ci_high']:.1%}) over "
          f"{e['episodes']} episodes; {summary['eval_json']}")
    print(json.dumps(summary))
    return 0


def add_sb3_verb(sub) -> None:
    p = sub.add_parser("sb3-baseline", help=sb3_baseline_cmd.__doc__, description=sb3_baseline_cmd.__doc__)
    p.add_argument("--task", required=True, help="e.g. PutBackBlock-v1")
    p.add_argument("--algo", default="ppo", choices=list(ALGOS))
    p.add_argument("--steps", type=int, required=True, help="environment steps of training (all envs together)")
    p.add_argument("--out", help="run folder (default runs/sb3_<algo>_<task>)")
    p.add_argument("--n-envs", type=int, default=2, help="SB3 SubprocVecEnv workers (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reward", default="sparse", choices=["sparse", "dense"],
                   help="sparse: the env's reward (default); dense: the task's normalised dense reward")
    p.add_argument("--n-steps", type=int, default=256, help="PPO rollout length per env (default 256)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--n-epochs", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--eval-episodes", type=int, default=20, help="held-out evaluation episodes (default 20)")
    p.add_argument("--eval-envs", type=int, default=2)
    p.add_argument("--eval-seed", type=int, default=None, help="evaluation seed (default the evaluator's held-out seed)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="time limit (default the task's own)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the learner (default 1)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=sb3_baseline_cmd)


__all__ = ["train_sb3_baseline", "evaluate_sb3", "add_sb3_verb"]
