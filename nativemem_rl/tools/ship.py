"""``nativemem ship CHECKPOINT models/NAME``: a trained checkpoint as a model that ships with the project.

A shipped model is the checkpoint (weights, config, vocabulary; their checksums are checked on load) plus what
a fresh clone needs without the run folders it came from:

- ``training_seeds.json``: the episode seeds, per task, of every dataset the model's chain (``stage.init``
  back to the first stage) was trained on. ``nativemem eval`` reads it where the training caches are gone,
  so held-out episodes are still checked. The shipped config's ``stage.init`` is cleared (the chain's run
  folders do not ship); ``card.json`` keeps the original chain.
- ``card.json`` and ``MODEL_CARD.md``: the data (tasks, episodes, rows), each stage's steps and CPU-hours,
  the commit that trained it, and the evaluation reports given with ``--eval`` (success with its interval
  and the exact command that reproduces it).

A model over 25 MB is refused: models ship in git.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ..collectors.dataset import MANIFEST, trained_on
from ..model.checkpoint import CARD_JSON, CHECKED, CONFIG, SEEDS_FILE, file_sha256, read_meta, shipped_lineage, source_commit
from ..collectors.disk import write_text
from ..eval.curve import cpu_hours as chain_cpu_hours

CARD_MD = "MODEL_CARD.md"
MAX_BYTES = 25 * 2**20


def chain_data(checkpoint: str | Path) -> tuple[dict[str, list[int]], list[dict]]:
    """(seeds per task of every training dataset of the chain, one record per stage of the chain)."""
    seeds: dict[str, set[int]] = {}
    stages = []
    walked, shipped, card, row = shipped_lineage(checkpoint)
    for folder, meta in walked:
        cfg = meta.get("extra", {}).get("train_config") or {}
        manifest = Path(cfg.get("data", {}).get("cache", "")) / MANIFEST
        if not manifest.is_file():
            raise FileNotFoundError(f"{folder} was trained on {manifest.parent}, which is not there: its training "
                                    "seeds cannot be recorded")
        listing = json.loads(manifest.read_text())
        for f in listing["files"]:  # every episode of the cache: a stage that left a task out still shares its dataset
            seeds.setdefault(f["task"], set()).add(int(f["seed"]))
        # the chain row: what this stage trained on, as its checkpoint recorded it; a checkpoint from before
        # that record is read from the cache as it is now (so "grown" where the cache changed after it)
        trained = meta.get("extra", {}).get("dataset")
        grown = False
        if trained is None:
            excluded = cfg.get("data", {}).get("exclude_tasks") or ()
            trained = trained_on(listing, excluded)
            grown = manifest.stat().st_mtime > (folder / CONFIG).stat().st_mtime
        result = folder.parent / "result.json"
        run = json.loads(result.read_text()) if result.is_file() else {}
        threads = int(cfg.get("run", {}).get("threads", 1))
        stages.append({"checkpoint": str(folder), "stage": meta.get("extra", {}).get("stage"),
                       "steps": meta.get("extra", {}).get("step"), "dataset": str(manifest.parent),
                       **trained, **({"cache_grown_since": True} if grown else {}),
                       "cpu_hours_last_run": round(run.get("seconds", 0) * threads / 3600, 2),
                       "resumed": bool(run.get("resumed_from"))})
    if shipped is not None:  # a shipped model: its seeds and rows cover the chain below where the walk joins it
        for task, values in json.loads((shipped / SEEDS_FILE).read_text())["seeds"].items():
            seeds.setdefault(task, set()).update(values)
        stages.extend(card.get("chain", [])[row:])
    return {t: sorted(v) for t, v in sorted(seeds.items())}, stages


def ship(checkpoint: str | Path, dest: str | Path, *, name: str = "", evals=(), cpu_hours: float | None = None,
         commit: str | None = None, notes: str = "") -> dict:
    """Copy ``checkpoint`` to ``dest`` with its training seeds and model card; -> the card."""
    checkpoint, dest = Path(checkpoint), Path(dest)
    meta = read_meta(checkpoint)
    size = sum((checkpoint / f).stat().st_size for f in (*CHECKED, CONFIG))
    if size > MAX_BYTES:
        raise ValueError(f"{checkpoint}: {size / 2**20:.1f} MB, over the {MAX_BYTES // 2**20} MB a shipped model may hold")
    if dest.exists() and any(dest.iterdir()):
        raise FileExistsError(f"{dest} exists and is not empty; ship into a new folder")
    seeds, chain = chain_data(checkpoint)
    stage = meta.get("extra", {}).get("stage")
    reports = [_evaluation(json.loads(Path(path).read_text()), dest, stage) for path in evals]
    dest.mkdir(parents=True, exist_ok=True)
    for f in CHECKED:
        shutil.copy2(checkpoint / f, dest / f)
    meta.setdefault("extra", {}).setdefault("train_config", {}).setdefault("stage", {})["init"] = ""
    meta["sha256"] = {f: file_sha256(dest / f) for f in CHECKED}
    write_text(dest / CONFIG, json.dumps(meta, indent=2))
    write_text(dest / SEEDS_FILE, json.dumps({"seeds": seeds}, indent=1))
    card = {"name": name or dest.name, "stage": stage, "model": meta.get("model"),
            "memory": meta["extra"]["train_config"].get("memory"), "commit": commit or meta["extra"].get("commit") or f"{source_commit()} (the shipping checkout: the checkpoint records no commit)",
            "cpu_hours": round(cpu_hours if cpu_hours is not None else chain_cpu_hours(checkpoint)[0], 2),
            "chain": chain, "evaluations": reports, "notes": notes}
    write_text(dest / CARD_JSON, json.dumps(card, indent=2))
    write_text(dest / CARD_MD, model_card(card))
    return card


def record_evaluations(model: str | Path, evals=(), notes: str | None = None) -> dict:
    """Put new eval reports on a shipped model's card, each replacing the one of the same task, episode count
    and memory setting (a re-measured number replaces its stale one, the weights untouched); ``notes`` (if
    given) replaces the card's paragraph. -> the card."""
    model = Path(model)
    card = json.loads((model / CARD_JSON).read_text())
    same = lambda e: (e["task"], e["episodes"], e.get("memory"))  # noqa: E731
    for report in (_evaluation(json.loads(Path(path).read_text()), model, card["stage"]) for path in evals):
        card["evaluations"] = [e for e in card["evaluations"] if same(e) != same(report)] + [report]
    card["notes"] = card["notes"] if notes is None else notes
    write_text(model / CARD_JSON, json.dumps(card, indent=2))
    write_text(model / CARD_MD, model_card(card))
    return card


def _evaluation(report: dict, dest: Path, stage: int | None) -> dict:
    """An eval report's numbers and the command that reproduces them from the shipped model (of training
    ``stage``: ``--no-memory`` only where the model has a memory to leave out, stage 1 on)."""
    limit = (report.get("task_kwargs") or {}).get("max_episode_steps")
    command = (f"nativemem eval --policy {dest} --task {report['task']} --episodes {report['episodes']} "
               f"--seed {report['seed']} --query-every {report['query_every']} --sampling {report['sampling']}"
               + (f" --max-episode-steps {limit}" if limit else "")
               + (" --no-memory" if report.get("memory") is False and (stage or 0) >= 1 else ""))
    return {k: report.get(k) for k in ("task", "episodes", "success_rate", "ci_low", "ci_high", "stage_success",
                                       "seed", "query_every", "sampling", "task_kwargs", "memory")} \
        | {"command": command}


def _count(stage: dict, key: str) -> str:
    return f"at most {stage[key]}" if stage.get("cache_grown_since") else str(stage[key])


def model_card(card: dict) -> str:
    lines = [f"# {card['name']}", "", card["notes"] or "", "",
             f"- stage {card['stage']}; trained at commit `{card['commit']}`; {card['cpu_hours']} CPU-hours in all",
             f"- model: {json.dumps(card['model'])}", f"- memory schedule: {json.dumps(card['memory'])}", "",
             "## Training chain", "", "| stage | steps | tasks | episodes | rows | CPU-hours (last run) |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {s['stage']} | {s['steps']} | {', '.join(s['tasks'])} | {_count(s, 'episodes')} | "
              f"{_count(s, 'rows')} | {s['cpu_hours_last_run']}{' (resumed)' if s['resumed'] else ''} |"
              for s in card["chain"]]
    if any(s.get("cache_grown_since") for s in card["chain"]):
        lines += ["", "\"At most\": the checkpoint predates the record of its data, and its cache grew after it "
                  "was trained (a DAgger run adds each iteration's rollouts to one cache)."]
    lines += ["", "## Evaluations", ""]
    ablation = (card["stage"] or 0) >= 1  # memory off in a memory model; a memory-free model has none to leave out
    lines += [f"- {e['task']}{' without its memory' if ablation and e.get('memory') is False else ''}: success "
              f"{e['success_rate']:.1%} over {e['episodes']} held-out episodes (95% Wilson interval "
              f"{e['ci_low']:.1%} - {e['ci_high']:.1%}); `{e['command']}`" for e in card["evaluations"]] \
        or ["- none recorded"]
    return "\n".join(lines) + "\n"


__all__ = ["ship", "record_evaluations", "chain_data", "SEEDS_FILE"]
