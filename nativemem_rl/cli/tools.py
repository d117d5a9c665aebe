"""``nativemem bench`` (the efficiency benchmarks of ``benchmarks/``) and ``nativemem diag`` (diagnostics)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from nativemem_rl.tools.bench import BENCHMARKS, load_benchmark, machine
from nativemem_rl.tools.bench_report import lscpu, markdown, plot
from nativemem_rl.tools.diag_args import instruction_arguments, memory_arguments, state_bc_arguments
from nativemem_rl.collectors.disk import write_text


def bench_cmd(args) -> int:
    """Latency/memory vs history length, tokenizer cost, training throughput -> BENCHMARKS.md, JSON, PNG."""
    from tqdm import tqdm

    out = Path(args.out)
    figures = out / "bench"
    figures.mkdir(parents=True, exist_ok=True)
    command = "nativemem bench" + (" --quick" if args.quick else "") + f" --out {args.out}" + (
        f" --device {args.device}" if args.device != "cpu" else "") + (
        f" --threads {args.threads}" if args.threads != 1 else "")
    only = [b for b in (args.only.split(",") if args.only else BENCHMARKS)]
    unknown = sorted(set(only) - set(BENCHMARKS))
    if unknown:
        raise ValueError(f"--only: unknown benchmark(s) {unknown}; choose from {list(BENCHMARKS)}")
    import torch

    torch.set_num_threads(args.threads)
    started = time.time()
    results = {"command": command, "quick": args.quick, "machine": machine(args.device),
               "lscpu": lscpu(), "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(started))}
    bar = tqdm(only, desc="bench", unit="benchmark", disable=not args.progress)
    for name in bar:
        bar.set_postfix(running=name)
        script = load_benchmark(name)
        script_args = script.parser().parse_args(
            (["--quick"] if args.quick else []) + ["--device", args.device, "--threads", str(args.threads)]
            + ([] if args.progress else ["--no-progress"]))
        results[name] = script.run(script_args)
        results[name]["command"] = command
        json_path = figures / "benchmarks.json"
        write_text(json_path, json.dumps(results, indent=2))  # what is done so far survives a later failure
    results["seconds"] = round(time.time() - started, 1)
    write_text(json_path, json.dumps(results, indent=2))
    pngs = plot(results, figures)
    md = out / "BENCHMARKS.md"
    write_text(md, markdown(results, {k: v.relative_to(out).as_posix() for k, v in pngs.items()}))
    print(f"wrote {md}, {json_path} and {', '.join(str(p) for p in pngs.values())} in {results['seconds']} s")
    for name in only:
        for t in results[name].get("targets", []):
            print(f"target {t['name']}: {t['value']} (want {t['target']}) -> {'met' if t['met'] else 'MISSED'}")
    return 0


def add_bench_verb(sub) -> None:
    p = sub.add_parser("bench", help=bench_cmd.__doc__, description=bench_cmd.__doc__)
    p.add_argument("--quick", action="store_true", help="few history lengths and repetitions (about a minute)")
    p.add_argument("--out", default="runs/bench", help="BENCHMARKS.md here, JSON and PNGs in OUT/bench/")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the machine is shared)")
    p.add_argument("--only", help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.set_defaults(func=bench_cmd)


def diag_cmd(args) -> int:
    """Diagnostics that explain a result, each printing and writing its own report."""
    if args.diagnostic == "instruction":
        from nativemem_rl.tools import instruction_use

        instruction_use.run(args)
        return 0
    if args.diagnostic == "memory":
        from nativemem_rl.tools import memory_use

        memory_use.run(args)
        return 0
    from nativemem_rl.tools import diag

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
    about = ("does a policy act on its instruction? On recorded rows, its action chunk with the episode's "
             "instruction against another of the same task, and each one's distance to the expert's chunk")
    instruction_arguments(names.add_parser("instruction", help=about, description=about))
    names.choices["instruction"].set_defaults(func=diag_cmd)
    about = ("does a policy act on its memory? On recorded rows, its action chunk with the episode's own "
             "memory against another episode's of the same task and against none, and each one's distance to "
             "the expert's chunk")
    memory_arguments(names.add_parser("memory", help=about, description=about))
    names.choices["memory"].set_defaults(func=diag_cmd)


def ship_cmd(args) -> int:
    """Copy a trained checkpoint into models/NAME with its training seeds (so the held-out check works on a
    fresh clone) and a model card (data, steps, CPU-hours, commit, evaluations with their commands)."""
    from nativemem_rl.tools.ship import record_evaluations, ship

    if args.dest is None:  # an already shipped model: only its card changes
        card = record_evaluations(args.checkpoint, args.eval or [], notes=args.notes)
        print(f"{args.checkpoint}: {len(card['evaluations'])} evaluation(s) on its card")
        return 0
    card = ship(args.checkpoint, args.dest, name=args.name or "", evals=args.eval or [], cpu_hours=args.cpu_hours,
                commit=args.commit, notes=args.notes or "")
    print(f"shipped {args.checkpoint} -> {args.dest} ({len(card['evaluations'])} evaluation(s) on its card)")
    print(json.dumps(card))
    return 0


def add_ship_verb(sub) -> None:
    p = sub.add_parser("ship", help=ship_cmd.__doc__, description=ship_cmd.__doc__)
    p.add_argument("checkpoint", help="a trained checkpoint folder (e.g. runs/base/stage0/model)")
    p.add_argument("dest", nargs="?", help="the new model folder, e.g. models/base; left out, CHECKPOINT is a "
                   "shipped model whose card takes the --eval reports (each replacing the one of the same task, "
                   "episodes and memory setting) and --notes")
    p.add_argument("--name", help="the card's title (default: the folder name)")
    p.add_argument("--eval", nargs="+", metavar="EVAL_JSON", help="eval.json reports of this model to put on its card")
    p.add_argument("--cpu-hours", type=float, help="CPU-hours of the whole chain (default: the runs' last records)")
    p.add_argument("--notes", help="a paragraph for the card: what the model is for, how it was made")
    p.add_argument("--commit", help="the commit that trained it (default: the one the checkpoint records; a "
                   "checkpoint from before commits were recorded: the shipping checkout's, said so on the card)")
    p.set_defaults(func=ship_cmd)
