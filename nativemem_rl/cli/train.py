"""``nativemem train``, ``cache-tokens`` and ``pipeline``: training stages, alone or as the whole method."""

from __future__ import annotations

import json
from pathlib import Path

from nativemem_rl.config_files import preset_names


def train_cmd(args) -> int:
    """Train one stage (0, 1 or 2) from a YAML config with key=value overrides; resumes from out/checkpoints.
    Data-parallel under torchrun: torchrun --standalone --nproc_per_node N -m nativemem_rl.cli train ..."""
    from nativemem_rl.train.config import load_train_config
    from nativemem_rl.train.trainer import train

    cfg, raw = load_train_config(args.config, args.overrides)
    if args.no_progress:
        cfg.run.progress = False
    evaluate = None
    if args.eval_task:
        from nativemem_rl.eval.evaluation import periodic_evaluator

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
    from nativemem_rl.train.token_cache import write_token_cache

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
    from nativemem_rl.eval.pipeline import run_pipeline

    out = args.out or f"runs/pipeline_{args.task.split('-v')[0]}_{args.preset}"
    from nativemem_rl.eval.pipeline import stage_root

    report = run_pipeline(args.task, args.preset, out, progress=not args.no_progress, overrides=args.overrides,
                          variant=args.variant, episodes=args.episodes, restart_from=args.restart_from,
                          base=args.base, tokenizer=args.tokenizer)
    print(Path(stage_root(Path(out), args.variant), "pipeline.md").read_text())
    print(json.dumps(report))
    return 0


def base_cmd(args) -> int:
    """The base VLA: collect every task's demonstrations, mix them, train a memory-free stage 0 on the mix
    (and with --stages 0 1 the memory tokenizer too); each step resumes."""
    from nativemem_rl.eval.base import run_base

    report = run_base(args.preset, args.out, tasks=args.tasks, episodes=args.episodes, overrides=args.overrides,
                      stages=tuple(args.stages), dagger_episodes=args.dagger_episodes, beta=args.beta,
                      dagger_seed=args.dagger_seed, progress=not args.no_progress)
    print(json.dumps(report))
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
    p.add_argument("--preset", required=True, choices=preset_names(), help="configs/presets/<name>.yaml")
    p.add_argument("--out", help="run folder (default runs/pipeline_<task>_<preset>)")
    p.add_argument("--episodes", type=int, help="demonstrations to collect (default: the preset's; cpu-small 64)")
    p.add_argument("--variant", default="nativemem",
                   help="ablation of stages 1-2 (configs/variants.yaml): nativemem | no-stage1 | unfrozen-vla | "
                        "sparse-0.5hz | short-Ns (shares the demos, cache and stage 0 of --out; stages in "
                        "<out>/variants/<name>)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="applied to every stage, e.g. run.threads=2; N:key=value to stage N only, e.g. "
                   "2:optim.steps=3000")
    p.add_argument("--from", dest="base", metavar="BASE",
                   help="a memory-free stage 0 checkpoint to convert (e.g. the base VLA): stage 0 is not trained")
    p.add_argument("--tokenizer", metavar="STAGE1",
                   help="a stage 1 checkpoint (memory tokenizer on its base): only stage 2 is trained")
    p.add_argument("--restart-from", choices=["stage0", "stage1", "stage2"],
                   help="train this stage and the later ones anew (their old folders are kept as stageN.replaced-K); "
                        "a finished stage trained with other settings is otherwise refused")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=pipeline_cmd)
    p = sub.add_parser("base", help=base_cmd.__doc__, description=base_cmd.__doc__)
    p.add_argument("--preset", default="base-cpu", choices=preset_names(), help="configs/presets/<name>.yaml")
    p.add_argument("--out", default="runs/base", help="run folder: demos/<task>, mix, cache, stage0, stage1")
    p.add_argument("--tasks", nargs="+", help="tasks of the mix (default: the preset's)")
    p.add_argument("--episodes", type=int, help="demonstrations per task (default: the preset's)")
    p.add_argument("--stages", type=int, nargs="+", default=[0], choices=[0, 1],
                   help="0: the base; 0 1: also the memory tokenizer on the memory tasks of the mix (the preset's "
                        "stage 1 keys; base-cpu: five, GroceryCheckout held out)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="applied to every stage, e.g. run.threads=1; N:key=value to stage N only, e.g. "
                   "0:optim.steps=18000 0:stage.init=models/base (continue the shipped base)")
    p.add_argument("--dagger-episodes", type=int, default=0, metavar="N",
                   help="a DAgger round first: N rollouts per task of the model given by 0:stage.init, mixed with "
                   "the expert, every state labelled by the expert, added to the mix (default 0: none)")
    p.add_argument("--beta", type=float, default=0.5, help="probability that the expert acts in the rollouts")
    p.add_argument("--dagger-seed", type=int, help="collection seed of the round (out/rollouts/dagger_SEED); "
                   "default: the round these weights began, else the next free seed from 3000")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=base_cmd)
