"""``nativemem eval``, ``dagger``, ``experiment`` and ``curve``: held-out evaluation and what is built on it."""

from __future__ import annotations

import json
from pathlib import Path

from nativemem_rl.config_files import preset_names

from .flags import add_max_episode_steps, add_schedule_flags


def eval_cmd(args) -> int:
    """Evaluate a policy on held-out episodes with vectorized envs: success with its 95 percent interval, stages, failures, latency."""
    from nativemem_rl.envs.suites import suite_module, suite_protocol, suite_split
    from nativemem_rl.eval.evaluation import EvalConfig, evaluate, time_limit

    if args.split and not args.suite:
        raise SystemExit("nativemem eval: --split needs --suite (a benchmark's split, e.g. --suite mikasa-vla --split short)")
    if bool(args.split) == bool(args.task):
        raise SystemExit("nativemem eval: give --task, or --suite with --split (not both)")
    if args.ray is not None and args.ray < 1:
        raise SystemExit(f"nativemem eval: --ray {args.ray}: give the number of Ray actors (>= 1), or leave --ray "
                         "out for local env workers")
    if args.ray is not None and args.num_envs not in (None, args.ray):
        raise SystemExit(f"nativemem eval: --ray {args.ray} with --num-envs {args.num_envs}: with --ray the envs "
                         "are the Ray actors' (one each); leave --num-envs out or give the same number")
    if args.ray_address and args.ray is None:
        raise SystemExit("nativemem eval: --ray-address needs --ray WORKERS")
    num_envs = args.ray if args.ray is not None else 2 if args.num_envs is None else args.num_envs
    name = args.task or f"{args.suite}_{args.split}"
    out = args.out or str(Path(args.policy if Path(args.policy).is_dir() else "runs") / f"eval_{name}")
    protocol = suite_protocol(args.suite) if args.suite else {}  # a suite's own episode count and reset seeds
    tasks = suite_split(args.suite, args.split) if args.split else [args.task]
    if args.split:  # every task's assets, before the first episode: a split stops at none of them half-way
        from nativemem_rl.envs.maniskill_env import ManiSkillEnv

        unable = []
        for task in tasks:
            try:
                ManiSkillEnv.validate_args(task, suite=args.suite)
            except (FileNotFoundError, ValueError) as err:
                unable.append(f"{task}: {err}")
        if unable:
            raise SystemExit(f"nativemem eval: {len(unable)} of the {len(tasks)} tasks of {args.suite} split "
                             f"{args.split!r} cannot run here:\n  " + "\n  ".join(unable))
    results = []
    for task in tasks:
        task_out = str(Path(out, task)) if args.split else out
        cfg = EvalConfig(task=task, policy=args.policy, episodes=args.episodes or protocol.get("episodes", 50),
                         num_envs=num_envs, seed=args.seed, query_every=args.query_every, capacity=args.capacity,
                         update_every=args.update_every, override_schedule=args.override_schedule,
                         use_memory=not args.no_memory, sampling=args.sampling, out=task_out,
                         check_heldout=not args.no_heldout_check, progress=not args.no_progress,
                         task_kwargs={**time_limit(args.max_episode_steps),
                                      **({"suite": args.suite} if args.suite else {})},
                         video=args.video, max_restarts=args.max_restarts, ray_workers=args.ray or 0,
                         ray_address=args.ray_address)
        report = evaluate(cfg)
        print(Path(task_out, "eval.md").read_text().split("\n| episode")[0])
        print(f"written: {task_out}/eval.json, eval.md, eval.png, episodes.png")
        results.append(report.get("benchmark"))
        report.pop("episode_records")
        print(json.dumps(report))
    if args.suite:  # the suite's own result files: <task>.json per task and summary.json
        summary = suite_module(args.suite).write_benchmark(out, results)
        print(f"{args.suite} {summary['split']}: success rate {summary['sr_split']:.3f} over {len(results)} task(s); "
              f"written: {out}/summary.json and {out}/<task>.json")
    return 0


def add_eval_verbs(sub) -> None:
    from nativemem_rl.eval.episodes import HELDOUT_SEED

    p = sub.add_parser("eval", help=eval_cmd.__doc__, description=eval_cmd.__doc__)
    p.add_argument("--policy", required=True, help="checkpoint folder, or expert | memory-free | random")
    p.add_argument("--task", help="e.g. PutBackBlock-v1 (or --suite with --split)")
    p.add_argument("--episodes", type=int, default=0, help="held-out episodes 0..N-1 of --seed (default 50, or the suite's)")
    p.add_argument("--num-envs", type=int, help="env worker processes (CPU) or batched envs (GPU); default 2")
    p.add_argument("--ray", type=int, metavar="WORKERS", help="play the episodes on this many Ray actors, one env "
                   "each (TorchRL's RayCollector; the same episodes and reset seeds as a local run); CPU envs only")
    p.add_argument("--ray-address", metavar="ADDR", help="with --ray: the Ray cluster to join (HOST:PORT, or auto); "
                   "default a new local cluster on 127.0.0.1, shut down after the run")
    p.add_argument("--suite", choices=["mikasa-vla"], help="a benchmark suite's own protocol: controller, reward, "
                   "wrappers, reset seeds (mikasa-vla: START_SEED + i) and episode count; also writes the suite's "
                   "result files (<out>/<task>.json, <out>/summary.json)")
    p.add_argument("--split", help="with --suite: every task of one of the benchmark's splits, each in <out>/<task> "
                   "(mikasa-vla: short, medium, long, all)")
    p.add_argument("--seed", type=int, default=HELDOUT_SEED,
                   help=f"evaluation collection seed (default {HELDOUT_SEED}); checked against the training seeds")
    p.add_argument("--query-every", type=int, default=0,
                   help="control steps per policy query, executed from the chunk (default: half the chunk)")
    add_schedule_flags(p, default=0)
    p.add_argument("--no-memory", action="store_true", help="run a memory checkpoint without its memory")
    p.add_argument("--sampling", choices=["deterministic", "random"], default="deterministic",
                   help="chunk sampling: deterministic (flow from zero noise, default) or random (from Gaussian noise)")
    add_max_episode_steps(p)
    p.add_argument("--no-heldout-check", action="store_true", help="skip the training-seed overlap check")
    p.add_argument("--video", type=int, default=0, help="mp4 files of the first N episodes in <out>/videos")
    p.add_argument("--max-restarts", type=int, default=3, help="dead env workers survived (envs rebuilt, the "
                   "episodes left replayed from their seeds) before the evaluation stops (default 3; with --ray a "
                   "lost actor ends the run)")
    p.add_argument("--out", help="report folder (default <policy>/eval_<task>)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=eval_cmd)
    p = sub.add_parser("dagger", help=dagger_cmd.__doc__, description=dagger_cmd.__doc__)
    p.add_argument("--policy", required=True, help="stage 2 checkpoint folder to start from, or a memory-free "
                   "stage 0 one (continued by stage 0: the memory-free baseline trained the same way)")
    p.add_argument("--task", required=True)
    p.add_argument("--out", required=True, help="run folder: data/, cache/, iter_NN/, dagger.json/.md/.png")
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--episodes-per-iter", type=int, default=16)
    p.add_argument("--beta", default="0.5,0.25,0",
                   help="expert-mixing probability per iteration: comma list (last repeats) or exp:BASE")
    p.add_argument("--steps-per-iter", type=int, default=500, help="optimizer steps per iteration")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-sampling", choices=["deterministic", "random"], default="deterministic",
                   help="chunk sampling of the evaluations (see nativemem eval --sampling)")
    p.add_argument("--eval-query-every", type=int, default=0,
                   help="control steps per policy query in the evaluations (default: half the chunk)")
    p.add_argument("--rollout-sampling", choices=["random", "deterministic"], default="random",
                   help="chunk sampling of the policy in the rollouts: from Gaussian noise (random, default) or "
                        "zero noise (deterministic, as the evaluations run it)")
    add_max_episode_steps(p)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--bc-baseline", action="store_true",
                   help="also run behaviour cloning with as many new (noisy-expert) labels, for the comparison plot")
    p.add_argument("--bc-only", action="store_true",
                   help="run only that behaviour-cloning chain (e.g. in its own --out, beside a DAgger run)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides of the continued stage")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=dagger_cmd)
    p = sub.add_parser("experiment", help=experiment_cmd.__doc__, description=experiment_cmd.__doc__)
    p.add_argument("--suite", required=True, choices=["table1", "table4"],
                   help="table1: memory-free VLA vs NativeMEM; table4: NativeMEM and its ablations")
    p.add_argument("--tasks", nargs="+", required=True, help="e.g. PutBackBlock-v1 ClickButtons-v1")
    p.add_argument("--preset", default="cpu-small", choices=preset_names(), help="configs/presets/<name>.yaml")
    p.add_argument("--out", default="runs/experiment", help="one run folder per task inside")
    p.add_argument("--episodes", type=int, default=50, help="held-out episodes per cell")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--scripted", action="store_true", help="add the expert and memory-free expert reference rows")
    add_max_episode_steps(p)
    p.add_argument("--no-train", action="store_true", help="only evaluate the models already there")
    p.add_argument("--models", metavar="DIR", help="evaluate the shipped models of DIR instead of training: "
                   "DIR/base for the memory-free row, DIR/<row>-<task> for the others (e.g. "
                   "models/nativemem-putbackblock); --preset is then unused")
    p.add_argument("--results", help="also put the Markdown table in this file, between "
                   "<!-- nativemem experiment SUITE --> markers: the rest of the file is kept")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=experiment_cmd)
    p = sub.add_parser("curve", help=curve_cmd.__doc__, description=curve_cmd.__doc__)
    p.add_argument("evals", nargs="+", metavar="EVAL", help="eval.json files of nativemem eval (or their folders), "
                   "one per checkpoint and task, and curve.json files of an earlier curve to extend")
    p.add_argument("--out", default="runs/curve", help="folder for curve.json, curve.md and curve.png")
    p.add_argument("--drop", nargs="+", default=[], metavar="EVAL", help="leave out these points (their \"eval\" "
                   "path in curve.json): a measurement that no longer holds")
    p.set_defaults(func=curve_cmd)


def dagger_cmd(args) -> int:
    """DAgger: roll out a policy (beta-mixed with the expert), label every state, aggregate, fine-tune, evaluate."""
    from nativemem_rl.eval.dagger import DaggerConfig, run_dagger

    cfg = DaggerConfig(policy=args.policy, task=args.task, out=args.out, iters=args.iters,
                       episodes_per_iter=args.episodes_per_iter, beta=args.beta, steps_per_iter=args.steps_per_iter,
                       eval_episodes=args.eval_episodes, eval_sampling=args.eval_sampling,
                       eval_query_every=args.eval_query_every, rollout_sampling=args.rollout_sampling, workers=args.workers,
                       bc_baseline=args.bc_baseline, bc_only=args.bc_only, max_episode_steps=args.max_episode_steps,
                       progress=not args.no_progress, overrides=args.overrides)
    report = run_dagger(cfg)
    print(Path(args.out, "dagger.md").read_text())
    print(json.dumps(report))
    return 0


def experiment_cmd(args) -> int:
    """Train (pipeline + ablation variants) and evaluate every row of a results table; write JSON/Markdown/PNG."""
    from nativemem_rl.eval.experiment import run_experiment

    table = run_experiment(args.suite, args.tasks, args.preset, args.out, episodes=args.episodes,
                           num_envs=args.num_envs, scripted=args.scripted, train=not args.no_train,
                           results=args.results, progress=not args.no_progress,
                           max_episode_steps=args.max_episode_steps, models=args.models)
    print(Path(args.out, f"results_{args.suite}.md").read_text())
    print(json.dumps({k: v for k, v in table.items() if k != "rows"}))
    return 0


def curve_cmd(args) -> int:
    """Time to success: held-out success of each evaluated checkpoint against the CPU-hours of training behind
    it, one curve per task."""
    from nativemem_rl.eval.curve import write_curves

    write_curves(args.evals, args.out, args.drop)
    print(Path(args.out, "curve.md").read_text())
    print(f"written: {args.out}/curve.json, curve.md, curve.png")
    return 0
