"""The ``nativemem`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from nativemem_rl.bench import add_bench_verb
from nativemem_rl.sb3_baseline import add_sb3_verb


def quickstart(args) -> int:
    """Collect expert demonstrations to MCAP, print the dataset summary, draw a contact sheet."""
    from nativemem_rl.collectors.collect import CollectConfig, collect
    from nativemem_rl.collectors.dataset import dataset_info, episode_files, format_info
    from nativemem_rl.collectors.mcap_episodes import read_episode
    from nativemem_rl.visualize import contact_sheet

    out = Path(args.out)
    demos = out / "demos"
    result = collect(CollectConfig(task=args.task, episodes=args.episodes, out=str(demos), workers=args.workers,
                                   seed=args.seed, image_size=args.image_size, resume=True))
    info = dataset_info(demos)
    print(format_info(info))
    episodes = []
    for path in episode_files(demos)[:2]:
        td, meta = read_episode(path)
        episodes.append((f"ep {meta['episode_index']}", td))
    sheet = contact_sheet(episodes, out / "contact_sheet.png")
    summary = {"task": args.task, "dataset": info, "collected_now": len(result.written),
               "env_steps_per_s": result.steps_per_second}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    rate = info["tasks"][args.task]["success_rate"]
    print(f"success rate {rate:.2f}; demos: {demos}; contact sheet: {sheet}; summary: {out / 'summary.json'}")
    return 0 if rate > 0 else 1


def collect_cmd(args) -> int:
    """Collect episodes of a task with a scripted policy or a checkpoint into one MCAP file per episode."""
    from nativemem_rl.collectors.collect import CollectConfig
    from nativemem_rl.rollouts import collect

    given = {k: v for k, v in vars(args).items() if k in CollectConfig.__dataclass_fields__ and v is not None}
    if args.delay_steps is not None:
        given["task_kwargs"] = {"delay_steps": args.delay_steps}
    if args.config:
        cfg = CollectConfig.from_yaml(args.config, **given)
    else:
        missing = [f"--{k}" for k in ("task", "episodes", "out") if k not in given]
        if missing:
            raise SystemExit(f"nativemem collect: {', '.join(missing)} required (or --config FILE)")
        cfg = CollectConfig(**given)
    result = collect(cfg, capacity=args.capacity, update_every=args.update_every,
                     override_schedule=args.override_schedule)
    args.out = cfg.out
    report = {"out": args.out, "written": len(result.written), "already_there": result.skipped_existing,
              "successes": result.successes, "env_steps": result.env_steps,
              "env_steps_per_s": round(result.steps_per_second, 2)}
    print(json.dumps(report))
    return 0


def dataset_cmd(args) -> int:
    """Inspect an MCAP episode folder or build its TensorDict memmap cache (a rebuild reads only the added and
    changed files)."""
    from dataclasses import asdict

    from nativemem_rl.collectors.dataset import build_cache, dataset_info, format_info

    if args.action == "info":
        report = dataset_info(args.dir, skip_bad=args.skip_bad)
        print(json.dumps(report, indent=2) if args.json else format_info(report))
        return 0
    if not args.out:
        raise SystemExit("dataset build needs --out CACHE")
    result = build_cache(args.dir, args.out, skip_bad=args.skip_bad, force=args.force)
    if args.json:
        print(json.dumps(asdict(result), indent=2))
        return 0
    for bad in result.skipped:
        print(f"skipped bad file: {bad}")
    state = "rebuilt" if result.rebuilt else "up to date"
    print(f"cache {args.out} {state}: {result.episodes} episodes ({result.read} read, {result.reused} reused), "
          f"{result.steps} steps"
          + (f"; added {result.added}" if result.added else "") + (f"; changed {result.changed}" if result.changed
                                                                   else "")
          + (f"; removed {result.removed}" if result.removed else ""))
    return 0


def tasks(args) -> int:
    """List the tasks, their time limits and whether a scripted expert exists."""
    from nativemem_rl.envs import MEMORY_TASKS, STANDARD_TASKS
    from nativemem_rl.envs.experts import EXPERTS

    for task in list(MEMORY_TASKS) + list(STANDARD_TASKS):
        kind = "memory" if task in MEMORY_TASKS else "standard"
        print(f"{task:20s} {kind:9s} expert={'yes' if task in EXPERTS else 'no'}")
    return 0


def train_cmd(args) -> int:
    """Train one stage (0, 1 or 2) from a YAML config with key=value overrides; resumes from out/checkpoints.
    Data-parallel under torchrun: torchrun --standalone --nproc_per_node N -m nativemem_rl.cli train ..."""
    from nativemem_rl.train_config import load_train_config
    from nativemem_rl.training import train

    cfg, raw = load_train_config(args.config, args.overrides)
    if args.no_progress:
        cfg.run.progress = False
    evaluate = None
    if args.eval_task:
        from nativemem_rl.evaluation import periodic_evaluator

        if not cfg.run.eval_every:
            raise ValueError("--eval-task needs run.eval_every=N (optimizer steps between evaluations)")
        evaluate = periodic_evaluator(args.eval_task, cfg.memory, episodes=args.eval_episodes,
                                      num_envs=args.eval_envs)
    result = train(cfg, given_model=raw.get("model"), evaluate=evaluate)
    result.pop("losses", None)
    if result.get("rank", 0) != 0:  # under torchrun rank 0 reports for all (result["ranks"])
        return 0
    print(f"stage {result['stage']}: {result['steps']}/{result['total_steps']} steps, "
          f"{result['steps_per_s']} steps/s, loss {result['loss_first']} -> {result['loss_last']}; "
          f"model {result['model']}; logs {result['logs']}; result {Path(result['out']) / 'result.json'}")
    print(json.dumps(result))
    return 0


def cache_tokens_cmd(args) -> int:
    """Store q̂ of every frame-view of a dataset cache, computed by a stage 1 tokenizer, next to the cache
    (after a rebuild of the dataset only new and changed episodes are computed)."""
    from nativemem_rl.token_cache import write_token_cache

    result = write_token_cache(args.tokenizer, args.data, batch_size=args.batch_size, progress=not args.no_progress,
                               force=args.force)
    state = "written" if result["computed"] else "already there"
    print(f"token cache {result['path']} {state}: {result['rows']} rows x {len(result['views'])} views "
          f"({result['computed_rows']} computed, {result['reused_rows']} reused), "
          f"tokenizer {result['tokenizer_hash'][:16]}")
    print(json.dumps(result))
    return 0


def pipeline_cmd(args) -> int:
    """collect -> dataset -> stage 0 -> stage 1 -> cache tokens -> stage 2; finished steps are skipped."""
    from nativemem_rl.pipeline import run_pipeline

    out = args.out or f"runs/pipeline_{args.task.split('-v')[0]}_{args.preset}"
    from nativemem_rl.pipeline import stage_root

    report = run_pipeline(args.task, args.preset, out, progress=not args.no_progress, overrides=args.overrides,
                          variant=args.variant, episodes=args.episodes)
    print(Path(stage_root(Path(out), args.variant), "pipeline.md").read_text())
    print(json.dumps(report))
    return 0


def eval_cmd(args) -> int:
    """Evaluate a policy on held-out episodes with vectorized envs: success with its 95 percent interval, stages, failures, latency."""
    from nativemem_rl.evaluation import EvalConfig, evaluate, time_limit

    out = args.out or str(Path(args.policy if Path(args.policy).is_dir() else "runs") / f"eval_{args.task}")
    cfg = EvalConfig(task=args.task, policy=args.policy, episodes=args.episodes, num_envs=args.num_envs,
                     seed=args.seed, query_every=args.query_every, capacity=args.capacity,
                     update_every=args.update_every, override_schedule=args.override_schedule,
                     use_memory=not args.no_memory, sampling=args.sampling, out=out,
                     check_heldout=not args.no_heldout_check, progress=not args.no_progress,
                     task_kwargs=time_limit(args.max_episode_steps))
    report = evaluate(cfg)
    print(Path(out, "eval.md").read_text().split("\n| episode")[0])
    print(f"written: {out}/eval.json, eval.md, eval.png, episodes.png")
    report.pop("episode_records")
    print(json.dumps(report))
    return 0


class _Renamed(argparse.Action):
    """A flag that was renamed: using it is an error that names the new one."""

    def __init__(self, option_strings, dest, new: str = "", **kwargs):
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is now {self.new}")


def add_schedule_flags(p, default) -> None:
    """--capacity / --update-every (checked against the checkpoint's memory schedule) and --override-schedule."""
    p.add_argument("--capacity", type=int, default=default,
                   help="memory slots of a memory checkpoint (default: as trained; another value needs "
                        "--override-schedule)")
    p.add_argument("--update-every", type=int, default=default,
                   help="control steps between memory updates (default: as trained; another value needs "
                        "--override-schedule)")
    p.add_argument("--override-schedule", action="store_true",
                   help="run the checkpoint with another --capacity / --update-every than it was trained with")
    p.add_argument("--memory-capacity", action=_Renamed, new="--capacity")
    p.add_argument("--memory-every", action=_Renamed, new="--update-every")


def add_max_episode_steps(p) -> None:
    p.add_argument("--max-episode-steps", type=int, default=0,
                   help="time limit in control steps (default 0: the task's own); shorter episodes for a quick run")


def add_eval_verbs(sub) -> None:
    from nativemem_rl.evaluation import HELDOUT_SEED

    p = sub.add_parser("eval", help=eval_cmd.__doc__, description=eval_cmd.__doc__)
    p.add_argument("--policy", required=True, help="checkpoint folder, or expert | memory-free | random")
    p.add_argument("--task", required=True, help="e.g. PutBackBlock-v1")
    p.add_argument("--episodes", type=int, default=50, help="held-out episodes 0..N-1 of --seed (default 50)")
    p.add_argument("--num-envs", type=int, default=2, help="env worker processes (CPU) or batched envs (GPU)")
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
    p.add_argument("--preset", default="cpu-small", choices=["cpu-small", "tiny", "full"])
    p.add_argument("--out", default="runs/experiment", help="one run folder per task inside")
    p.add_argument("--episodes", type=int, default=50, help="held-out episodes per cell")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--scripted", action="store_true", help="add the expert and memory-free expert reference rows")
    add_max_episode_steps(p)
    p.add_argument("--no-train", action="store_true", help="only evaluate the models already there")
    p.add_argument("--results", help="also put the Markdown table in this file, between "
                   "<!-- nativemem experiment SUITE --> markers: the rest of the file is kept")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=experiment_cmd)


def dagger_cmd(args) -> int:
    """DAgger: roll out a policy (beta-mixed with the expert), label every state, aggregate, fine-tune, evaluate."""
    from nativemem_rl.dagger import DaggerConfig, run_dagger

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
    from nativemem_rl.experiment import run_experiment

    table = run_experiment(args.suite, args.tasks, args.preset, args.out, episodes=args.episodes,
                           num_envs=args.num_envs, scripted=args.scripted, train=not args.no_train,
                           results=args.results, progress=not args.no_progress,
                           max_episode_steps=args.max_episode_steps)
    print(Path(args.out, f"results_{args.suite}.md").read_text())
    print(json.dumps({k: v for k, v in table.items() if k != "rows"}))
    return 0


def add_training_verbs(sub) -> None:
    p = sub.add_parser("train", help=train_cmd.__doc__, description=train_cmd.__doc__)
    p.add_argument("--config", required=True, help="configs/train/stage{0,1,2}.yaml")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. optim.lr=1e-4")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--eval-task", help="evaluate on this task every run.eval_every steps (logged as eval/*)")
    p.add_argument("--eval-episodes", type=int, default=10, help="held-out episodes per periodic evaluation")
    p.add_argument("--eval-envs", type=int, default=2, help="env workers of the periodic evaluation")
    p.set_defaults(func=train_cmd)
    p = sub.add_parser("cache-tokens", help=cache_tokens_cmd.__doc__, description=cache_tokens_cmd.__doc__)
    p.add_argument("--tokenizer", required=True, help="checkpoint folder with a memory tokenizer (stage 1 model)")
    p.add_argument("--data", required=True, help="dataset cache folder; the cache file is written inside it")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--force", action="store_true", help="recompute every row, even of a valid or updatable cache")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cache_tokens_cmd)
    p = sub.add_parser("pipeline", help=pipeline_cmd.__doc__, description=pipeline_cmd.__doc__)
    p.add_argument("--task", required=True, help="e.g. PutBackBlock-v1")
    p.add_argument("--preset", required=True, choices=["cpu-small", "tiny", "full"])
    p.add_argument("--out", help="run folder (default runs/pipeline_<task>_<preset>)")
    p.add_argument("--episodes", type=int, help="demonstrations to collect (default: the preset's; cpu-small 64)")
    p.add_argument("--variant", default="nativemem",
                   help="ablation of stages 1-2: nativemem | no-stage1 | unfrozen-vla | sparse-0.5hz "
                        "(shares the demos, cache and stage 0 of --out; stages in <out>/variants/<name>)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="applied to every stage, e.g. run.threads=2")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=pipeline_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nativemem", description="NativeMEM on TorchRL and ManiSkill3")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("quickstart", help=quickstart.__doc__, description=quickstart.__doc__)
    p.add_argument("--task", default="PutBackBlock-v1")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--out", default="runs/quickstart")
    p.set_defaults(func=quickstart)
    p = sub.add_parser("collect", help=collect_cmd.__doc__, description=collect_cmd.__doc__)
    p.add_argument("--config", help="YAML file of CollectConfig fields (configs/collect/); flags override it")
    p.add_argument("--task")
    p.add_argument("--episodes", type=int)
    p.add_argument("--out", help="folder for episode_NNNNNN.mcap files")
    p.add_argument("--workers", type=int, help="env processes (ParallelEnv workers); default 1")
    p.add_argument("--policy", help="expert (default) | memory-free | random | a checkpoint folder")
    p.add_argument("--expert-labels", action="store_true", default=None,
                   help="also store the expert's action at every state")
    p.add_argument("--resume", action="store_true", default=None, help="complete an interrupted collection in --out")
    p.add_argument("--sampling", choices=["random", "deterministic"],
                   help="checkpoint policy: chunks from Gaussian noise (random, default: the collector's exploration) "
                        "or from zero noise (deterministic, as nativemem eval runs it)")
    p.add_argument("--seed", type=int, help="collection seed (default 0); episode i uses a seed derived from (seed, i)")
    p.add_argument("--obs-mode", choices=["rgb", "state"], help="default rgb")
    p.add_argument("--image-size", type=int, help="default 64")
    p.add_argument("--image-format", choices=["png", "jpeg"], help="default png")
    p.add_argument("--jpeg-quality", type=int, help="default 90")
    p.add_argument("--delay-steps", type=int, default=None, help="task delay_steps option")
    add_schedule_flags(p, default=None)
    p.set_defaults(func=collect_cmd)
    p = sub.add_parser("dataset", help=dataset_cmd.__doc__, description=dataset_cmd.__doc__)
    p.add_argument("action", choices=["info", "build"])
    p.add_argument("dir", help="folder of episode_*.mcap files")
    p.add_argument("--out", help="cache folder (build)")
    p.add_argument("--skip-bad", action="store_true", help="list and skip unreadable files instead of failing")
    p.add_argument("--force", action="store_true",
                   help="build: read every episode file again (by default only added and changed files are read)")
    p.add_argument("--json", action="store_true", help="print the info or the build result as JSON")
    p.set_defaults(func=dataset_cmd)
    p = sub.add_parser("tasks", help=tasks.__doc__, description=tasks.__doc__)
    p.set_defaults(func=tasks)
    add_training_verbs(sub)
    add_eval_verbs(sub)
    add_sb3_verb(sub)
    add_bench_verb(sub)
    add_diag_verb(sub)
    return parser


def state_bc_arguments(parser) -> None:
    """The options of ``nativemem diag state-bc`` (``nativemem_rl/diag.py``; kept here so that building the
    command line imports no torch)."""
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--episodes", type=int, nargs="+", default=[64],
                        help="training demonstrations (seed 0); several numbers: a learning curve on nested sets")
    parser.add_argument("--noise-std", type=float, default=0.05, help="DART noise of the demonstrations")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps per feature set")
    parser.add_argument("--eval-episodes", type=int, default=50, help="held-out episodes (seed 1000)")
    parser.add_argument("--features", nargs="+", default=["memory", "memory-free"],
                        choices=["memory", "timer", "memory-free", "memory-ordered"],
                        help="feature sets to fit (nativemem_rl.diag.FEATURE_SETS)")
    parser.add_argument("--position-noise", type=float, nargs="+", default=[0.0], metavar="MM",
                        help="evaluate each fit with this much noise (mm, std) on the object positions")
    parser.add_argument("--demos", metavar="FILE", help="keep the collected demonstrations in FILE and, on a "
                        "later run, read them from it (of the same task and noise, enough episodes)")
    parser.add_argument("--json", help="write the report here")
    parser.add_argument("--plot", help="write the learning curve (success against demonstrations) here, a PNG")
    parser.add_argument("--no-progress", action="store_true")


def diag_cmd(args) -> int:
    """Diagnostics that explain a result, each printing and writing its own report."""
    from nativemem_rl import diag

    diag.state_bc(args)
    return 0


def add_diag_verb(sub) -> None:
    p = sub.add_parser("diag", help=diag_cmd.__doc__, description=diag_cmd.__doc__)
    names = p.add_subparsers(dest="diagnostic", required=True)
    about = ("behaviour cloning from privileged state, what the demonstrations teach without vision: collects "
             "state-mode noisy-expert episodes, fits MLPs on the fields the expert reads (with or without the "
             "recorded progress) and evaluates them closed loop on held-out episodes")
    state_bc_arguments(names.add_parser("state-bc", help=about, description=about))
    names.choices["state-bc"].set_defaults(func=diag_cmd)


USER_ERRORS = (ValueError, KeyError, TypeError, FileExistsError, FileNotFoundError)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as err:  # bad input: one clear line, no traceback
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"nativemem {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
