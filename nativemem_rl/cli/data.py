"""``nativemem quickstart``, ``collect``, ``dataset`` and ``tasks``: demonstrations and their dataset cache."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from nativemem_rl.collectors.supervise import summary as restart_summary

from .flags import add_schedule_flags
from nativemem_rl.collectors.disk import write_text


def quickstart(args) -> int:
    """Collect expert demonstrations to MCAP, print the dataset summary, draw a contact sheet."""
    from nativemem_rl.collectors.collect import CollectConfig, collect
    from nativemem_rl.collectors.dataset import dataset_info, episode_files, format_info
    from nativemem_rl.collectors.mcap_episodes import read_episode
    from nativemem_rl.eval.visualize import contact_sheet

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
               "env_steps_per_s": result.steps_per_second, **restart_summary(result.restarts)}
    write_text(out / "summary.json", json.dumps(summary, indent=2))
    rate = info["tasks"][args.task]["success_rate"]
    print(f"success rate {rate:.2f}; demos: {demos}; contact sheet: {sheet}; summary: {out / 'summary.json'}")
    return 0 if rate > 0 else 1


def collect_cmd(args) -> int:
    """Collect episodes of a task with a scripted policy or a checkpoint into one MCAP file per episode."""
    from nativemem_rl.collectors.collect import CollectConfig
    from nativemem_rl.eval.rollouts import collect

    given = {k: v for k, v in vars(args).items() if k in CollectConfig.__dataclass_fields__ and v is not None}
    if args.delay_steps is not None:
        given["task_kwargs"] = {"delay_steps": args.delay_steps}
    if args.orders_per_layout is not None:  # a task that lacks the option: CollectConfig's error, nothing written
        given["task_kwargs"] = {**given.get("task_kwargs", {}), "orders_per_layout": args.orders_per_layout}
    if args.suite is not None:  # the suite's controller, reward and wrappers; the collection's own seeds
        given["task_kwargs"] = {**given.get("task_kwargs", {}), "suite": args.suite}
    if args.config:
        cfg = CollectConfig.from_yaml(args.config, **given)
    else:
        missing = [f"--{k}" for k in ("task", "episodes", "out") if k not in given]
        if missing:
            raise SystemExit(f"nativemem collect: {', '.join(missing)} required (or --config FILE)")
        cfg = CollectConfig(**given)
    try:
        result = collect(cfg, capacity=args.capacity, update_every=args.update_every,
                         override_schedule=args.override_schedule)
    except KeyboardInterrupt:
        from nativemem_rl.collectors.collect import EPISODE_FILE

        kept = sum(1 for p in Path(cfg.out).glob("episode_*.mcap") if EPISODE_FILE.match(p.name))
        print(f"\nnativemem collect: interrupted; the {kept} complete episode file(s) in {cfg.out} are kept (no partial "
              f"file); complete the set with the same command and --resume", file=sys.stderr)
        # End now: the files are complete and synced, the workers ended and the folder lock goes with the process;
        # the interpreter's exit would wait ~10 s more on the ended workers' pipe threads.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    args.out = cfg.out
    report = {"out": args.out, "written": len(result.written), "already_there": result.skipped_existing,
              "successes": result.successes, "env_steps": result.env_steps,
              "env_steps_per_s": round(result.steps_per_second, 2), **restart_summary(result.restarts)}
    print(json.dumps(report))
    return 0


def _some(names: list[str], shown: int = 3) -> str:
    """``names`` for one line: all of a few, else the first ones and how many more (--json lists them all)."""
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return f"{len(names)} ({', '.join(names[:shown])}{more})"


def dataset_cmd(args) -> int:
    """Inspect an MCAP episode folder, build its TensorDict memmap cache (a rebuild reads only the added and
    changed files), render its episodes anew from their stored states (render --out NEW --image-size S), export
    it (LeRobot, ManiSkill trajectories) or import ManiSkill trajectories."""
    from dataclasses import asdict

    from nativemem_rl.collectors.dataset import build_cache, dataset_info, format_info

    if args.action == "info":
        report = dataset_info(args.dir, skip_bad=args.skip_bad)
        print(json.dumps(report, indent=2) if args.json else format_info(report))
        return 0
    if args.action == "export" and (args.format or "lerobot") == "lerobot":
        from nativemem_rl.collectors.lerobot import export_cmd

        return export_cmd(args)
    if args.action in ("export", "import"):  # ManiSkill's .h5 + .json trajectories
        if (args.format or "maniskill") != "maniskill":
            raise SystemExit(f"dataset import: --format {args.format}: a LeRobot dataset is read by dataset build as "
                             "it is; import reads --format maniskill")
        if args.action == "export":
            from nativemem_rl.collectors.maniskill_trajectory import export_cmd as command
        else:
            from nativemem_rl.collectors.maniskill_import import import_cmd as command
        return command(args)
    if not args.out:
        raise SystemExit(f"dataset {args.action} needs --out FOLDER")
    if args.action == "render":  # new episode files with frames rendered from the stored states
        return _render(args)
    result = build_cache(args.dir, args.out, skip_bad=args.skip_bad, force=args.force)
    if args.json:
        print(json.dumps(asdict(result), indent=2))
        return 0
    for bad in result.skipped:
        print(f"skipped bad file: {bad}")
    state = "rebuilt" if result.rebuilt else "up to date"
    changes = "".join(f"; {what} {_some(names)}" for what, names in
                      [("added", result.added), ("changed", result.changed), ("removed", result.removed)] if names)
    print(f"cache {args.out} {state}: {result.episodes} episodes ({result.read} read, {result.reused} reused), "
          f"{result.steps} steps{changes}")
    return 0


def _render(args) -> int:
    from nativemem_rl.collectors.collect import EPISODE_FILE
    from nativemem_rl.collectors.render import render_dataset

    try:
        result = render_dataset(args.dir, args.out, image_size=args.image_size, views=args.views,
                                workers=args.workers, resume=args.resume, progress=True)
    except KeyboardInterrupt:
        kept = sum(1 for p in Path(args.out).glob("episode_*.mcap") if EPISODE_FILE.match(p.name))
        print(f"\nnativemem dataset render: interrupted; the {kept} complete episode file(s) in {args.out} are kept "
              "(no partial file); complete the set with the same command and --resume", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    print(json.dumps({"out": args.out, "rendered": len(result.written), "already_there": result.skipped_existing,
                      "frames": result.frames, "frames_per_s": round(result.frames_per_second, 2)}))
    return 0


def tasks(args) -> int:
    """List the tasks, their time limits and whether a scripted expert exists."""
    from nativemem_rl.envs import MEMORY_TASKS, STANDARD_TASKS
    from nativemem_rl.envs.experts import EXPERTS

    for task in list(MEMORY_TASKS) + list(STANDARD_TASKS):
        kind = "memory" if task in MEMORY_TASKS else "standard"
        print(f"{task:20s} {kind:9s} expert={'yes' if task in EXPERTS else 'no'}")
    return 0


def add_data_verbs(sub) -> None:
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
    p.add_argument("--orders-per-layout", type=int, default=None, metavar="K",
                   help="ClickButtons option: K consecutive episodes share one button layout under K orders with "
                   "different first buttons (1..3), so the layout does not give the order away (default 1)")
    p.add_argument("--suite", choices=["mikasa-vla"], help="a benchmark suite's task under its controller, reward and "
                   "wrappers (task_kwargs suite); episode i still gets the collection seed's reset seed")
    p.add_argument("--video", type=int, help="mp4 files of the first N episodes in <out>/videos (default 0)")
    p.add_argument("--max-restarts", type=int, help="dead env workers survived (envs rebuilt, the episodes left "
                   "replayed from their seeds) before the run stops, resumable (default 3)")
    p.add_argument("--render-later", action="store_true", default=None,
                   help="no cameras now: store the env states and all but the frames, rendered later by "
                        "nativemem dataset render (a build refuses the folder until then)")
    add_schedule_flags(p, default=None)
    p.set_defaults(func=collect_cmd)
    p = sub.add_parser("dataset", help=dataset_cmd.__doc__, description=dataset_cmd.__doc__)
    p.add_argument("action", choices=["info", "build", "export", "import", "render"])
    p.add_argument("dir", help="folder of episode_*.mcap files (build: or a LeRobotDataset v3 folder; import: a "
                               "ManiSkill trajectory .h5 or a folder of them)")
    p.add_argument("dest", nargs="?", help="export: the new dataset folder; import: the new episode folder")
    p.add_argument("--format", choices=["lerobot", "maniskill"],
                   help="export: LeRobotDataset v3.0 (default) or ManiSkill's trajectory .h5 + .json; import: "
                        "maniskill (the default)")
    p.add_argument("--out", help="cache folder (build), new episode folder (render)")
    p.add_argument("--image-size", type=int, help="render: camera resolution of the new frames (default: each "
                                                  "episode's own)")
    p.add_argument("--views", nargs="+", metavar="VIEW",
                   help="render: the views to draw, of base and wrist (default: each episode's own, or those a "
                        "--render-later collection records)")
    p.add_argument("--workers", type=int, default=1, help="render: worker processes")
    p.add_argument("--resume", action="store_true", help="render: complete an interrupted render into --out")
    p.add_argument("--skip-bad", action="store_true", help="list and skip unreadable files instead of failing")
    p.add_argument("--force", action="store_true",
                   help="build: read every episode file again (by default only added and changed files are read)")
    p.add_argument("--json", action="store_true", help="print the info or the build result as JSON")
    p.set_defaults(func=dataset_cmd)
    p = sub.add_parser("tasks", help=tasks.__doc__, description=tasks.__doc__)
    p.set_defaults(func=tasks)
