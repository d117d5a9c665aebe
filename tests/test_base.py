"""``nativemem base`` (a memory-free stage 0 and the tokenizer on a mix of tasks) and the conversion of a task
from it (``nativemem pipeline --from`` / ``--tokenizer``), at the tiny preset on real collections."""

import json
import os
from pathlib import Path

import pytest

from nativemem_rl.cli import main
from nativemem_rl.collectors.dataset import EpisodeDataset
from nativemem_rl.eval.base import dagger_round_seed, run_base
from nativemem_rl.eval.dagger import DaggerConfig, run_dagger
from nativemem_rl.eval.pipeline import run_pipeline
from nativemem_rl.model.checkpoint import lineage, read_meta

TASKS = ["PickCube-v1", "PutBackBlock-v1"]


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("base")
    report = run_base("tiny", out, tasks=TASKS, episodes=2, stages=(0, 1), progress=False)
    return out, report


def test_the_base_trains_one_stage0_and_tokenizer_on_the_mix_of_every_task(base_run):
    out, report = base_run
    ds = EpisodeDataset(out / "cache")
    assert sorted({f["task"] for f in ds.manifest["files"]}) == TASKS and len(ds.manifest["files"]) == 4
    for task in TASKS:  # the mix links the collected files (no copy), under names that keep the task
        for f in (out / "demos" / task).glob("episode_*.mcap"):
            assert os.path.samefile(f, out / "mix" / f"episode_{task.split('-v')[0]}_{f.name[8:]}")
    assert read_meta(report["base"])["extra"]["stage"] == 0 and read_meta(report["tokenizer"])["extra"]["stage"] == 1
    again = run_base("tiny", out, tasks=TASKS, episodes=2, stages=(0, 1), progress=False)  # everything is done
    assert [s["step"] for s in again["steps"]][-2:] == ["stage0", "stage1"]
    assert read_meta(report["base"]) == read_meta(again["base"])
    with pytest.raises(ValueError, match=r"stage0 was trained with other settings: optim\.lr"):
        run_base("tiny", out, tasks=TASKS, episodes=2, overrides=["optim.lr=1e-2"], progress=False)
    with pytest.raises(ValueError, match=r"finished base trained on other data \(episodes: .*'PickCube-v1': 2.* then"):
        run_base("tiny", out, tasks=TASKS, episodes=3, stages=(0, 1), progress=False)  # before any collection
    assert len(list((out / "demos" / "PickCube-v1").glob("episode_*.mcap"))) == 2


def test_a_piece_with_a_dagger_round_adds_the_expert_labelled_rollouts_of_the_model_it_continues(base_run, tmp_path):
    """The next piece of a long base: the demonstrations reused (linked), one rollout per task of the model it
    continues, beta-mixed with the expert and labelled by it, in the mix beside them; stage 0 continues it
    (on PickCube alone: its episodes are the short ones)."""
    from nativemem_rl.collectors.mcap_episodes import read_metadata
    from nativemem_rl.envs.seeding import SEED_STRIDE

    out, report = base_run
    piece = tmp_path / "piece"
    piece.mkdir()
    (piece / "demos").symlink_to(out / "demos")
    init, tasks = [f"0:stage.init={report['base']}", "0:optim.steps=10"], TASKS[:1]
    with pytest.raises(ValueError, match="give 0:stage.init=MODEL"):
        run_base("tiny", piece, tasks=tasks, episodes=2, dagger_episodes=1, progress=False)
    with pytest.raises(ValueError, match="memory-free stage 0 model, got stage 1"):
        run_base("tiny", piece, tasks=tasks, episodes=2, dagger_episodes=1, progress=False,
                 overrides=[f"0:stage.init={report['tokenizer']}"])
    with pytest.raises(ValueError, match="--dagger-seed 1000 is the seed of the held-out evaluation"):
        run_base("tiny", piece, tasks=tasks, episodes=2, dagger_episodes=1, dagger_seed=1000, overrides=init,
                 progress=False)
    result = run_base("tiny", piece, tasks=tasks, episodes=2, dagger_episodes=1, beta=0.5, overrides=init,
                      progress=False)
    for task in tasks:  # the first round takes seed 3000
        rollouts = sorted((piece / "rollouts" / "dagger_3000" / task).glob("episode_*.mcap"))
        assert len(rollouts) == 1
        meta = read_metadata(rollouts[0])
        assert (meta["collection_seed"], meta["beta"], meta["policy"]) == (3000, 0.5, report["base"])
        assert meta["expert_labels"] and meta["policy_weights"] == read_meta(report["base"])["sha256"]["model.safetensors"]
        assert os.path.samefile(rollouts[0], piece / "mix" / f"episode_{task.split('-v')[0]}_dagger_3000_000000.mcap")
    files = EpisodeDataset(piece / "cache").manifest["files"]
    assert len(files) == 3 and sum(f["seed"] // SEED_STRIDE == 3000 for f in files) == 1
    # run again, the same weights resume their round (nothing new); other weights would take seed 3001
    again = run_base("tiny", piece, tasks=tasks, episodes=2, dagger_episodes=1, overrides=init, progress=False)
    assert [s["written"] for s in again["steps"] if s["step"].startswith("dagger")] == [0]
    assert sorted(p.name for p in (piece / "rollouts").iterdir()) == ["dagger_3000"]
    assert dagger_round_seed(piece / "rollouts", "other weights") == 3001
    with pytest.raises(ValueError, match=r"other data \(dagger: \{'episodes': 1, 'beta': 0\.5, 'seed': 3000\} then"):
        run_base("tiny", piece, tasks=tasks, episodes=2, dagger_episodes=2, overrides=init, progress=False)
    with pytest.raises(ValueError, match="dagger_3000 holds rollouts of other weights"):
        dagger_round_seed(piece / "rollouts", "other weights", 3000)
    # nativemem dagger continues one task's dataset; on the base's mix it says where the base's rounds are
    with pytest.raises(ValueError, match="holds episode_PickCube_000000.mcap .* nativemem base --dagger-episodes"):
        run_dagger(DaggerConfig(policy=report["base"], task="PickCube-v1", out=str(tmp_path / "dagger"), iters=1))
    assert [str(f) for f, _ in lineage(result["base"])] == [result["base"], report["base"]]
    assert [s["step"] for s in result["steps"]][:2] == ["collect PickCube-v1", "dagger PickCube-v1"]


def test_a_task_is_converted_from_the_base_without_training_stage0(base_run, tmp_path, capsys):
    out, report = base_run
    run = tmp_path / "from_base"
    assert main(["pipeline", "--task", "PutBackBlock-v1", "--preset", "tiny", "--out", str(run),
                 "--from", report["base"], "--no-progress"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [s["step"] for s in result["steps"] if s["step"].startswith("stage")] == [
        "stage0 (given)", "stage1", "stage2"]
    assert not (run / "stage0").exists()
    chain = [str(folder) for folder, _ in lineage(result["model"])]
    assert chain[-1] == report["base"]  # stage 2 <- stage 1 <- the base: the held-out check follows it
    # from the tokenizer only stage 2 is trained
    run2 = tmp_path / "from_tokenizer"
    converted = run_pipeline("PutBackBlock-v1", "tiny", run2, tokenizer=report["tokenizer"], progress=False)
    assert [s["step"] for s in converted["steps"] if s["step"].startswith("stage")] == [
        "stage0 (given)", "stage1 (given)", "stage2"]
    assert [str(f) for f, _ in lineage(converted["model"])][1] == report["tokenizer"]
    with pytest.raises(ValueError, match="is a stage 1 checkpoint; --from takes a stage 0 one"):
        run_pipeline("PutBackBlock-v1", "tiny", tmp_path / "wrong", base=report["tokenizer"], progress=False)


def test_a_shipped_model_keeps_its_held_out_check_without_the_run_folders(base_run, tmp_path, capsys):
    import shutil

    from nativemem_rl.eval.evaluation import training_seeds
    from nativemem_rl.model.checkpoint import load_checkpoint

    out, report = base_run
    seeds_before, _ = training_seeds(report["base"])
    assert main(["ship", report["base"], str(tmp_path / "models" / "base"), "--cpu-hours", "0.01",
                 "--notes", "tiny test base"]) == 0
    shipped = tmp_path / "models" / "base"
    card = json.loads((shipped / "card.json").read_text())
    assert card["chain"][0]["tasks"] == TASKS and card["chain"][0]["episodes"] == 4 and card["cpu_hours"] == 0.01
    assert "tiny test base" in (shipped / "MODEL_CARD.md").read_text()
    # the commit that trained it, recorded in the checkpoint, not whatever the shipping checkout is at
    from nativemem_rl.model.checkpoint import read_meta, source_commit
    assert card["commit"] == read_meta(report["base"])["extra"]["commit"] == source_commit()
    assert len(card["commit"].removesuffix("-dirty")) == 40 or card["commit"] == "unknown"
    load_checkpoint(shipped)  # checksums recomputed for the shipped config
    shutil.move(out / "cache", tmp_path / "cache_gone")  # the training cache is not there, as on a fresh clone
    try:
        seeds, sources = training_seeds(shipped)
    finally:
        shutil.move(tmp_path / "cache_gone", out / "cache")
    assert seeds == seeds_before and sources == [str(shipped / "training_seeds.json")]
    assert main(["eval", "--policy", str(shipped), "--task", "PutBackBlock-v1", "--episodes", "1", "--seed", "0",
                 "--num-envs", "1", "--max-episode-steps", "5", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "reuses" in err and "training_seeds.json" in err, err  # seed 0: the training episodes, refused
    assert main(["ship", report["base"], str(shipped)]) == 2 and "not empty" in capsys.readouterr().err
    # re-measured later: the card takes the new report, replacing the one of the same task and episodes
    assert main(["eval", "--policy", str(shipped), "--task", "PutBackBlock-v1", "--episodes", "1", "--seed", "1000",
                 "--num-envs", "1", "--max-episode-steps", "5", "--no-progress", "--out", str(tmp_path / "e1")]) == 0
    weights = (shipped / "model.safetensors").read_bytes()
    for _ in range(2):
        assert main(["ship", str(shipped), "--eval", str(tmp_path / "e1" / "eval.json"), "--notes", "re-measured"]) == 0
    card = json.loads((shipped / "card.json").read_text())
    assert len(card["evaluations"]) == 1 and card["evaluations"][0]["command"].startswith(
        f"nativemem eval --policy {shipped} --task PutBackBlock-v1 --episodes 1 --seed 1000 --query-every "
        f"{card['evaluations'][0]['query_every']} --sampling deterministic --max-episode-steps 5")
    assert card["notes"] == "re-measured" and "re-measured" in (shipped / "MODEL_CARD.md").read_text()
    assert (shipped / "model.safetensors").read_bytes() == weights
    load_checkpoint(shipped)


def test_a_shipped_tokenizer_lists_the_tasks_its_stage_trained_on_not_the_whole_cache(base_run, tmp_path):
    """Stage 1 may leave tasks of the base's mix out (base-cpu: GroceryCheckout and the ManiSkill tasks); the
    card's row of that stage names the tasks it trained on. Made here by editing the recorded setting of a
    copy of the tiny tokenizer (its mix has no task the tiny preset leaves out) and taking out its record of
    the data, as a checkpoint from before that record has none."""
    import shutil

    from nativemem_rl.tools.ship import chain_data

    out, report = base_run
    assert read_meta(report["tokenizer"])["extra"]["dataset"] == {"tasks": TASKS, "episodes": 4, "rows": len(
        EpisodeDataset(out / "cache"))}  # what the stage trained on, recorded when it trained
    tokenizer = tmp_path / "tokenizer"
    shutil.copytree(report["tokenizer"], tokenizer)
    config = json.loads((tokenizer / "config.json").read_text())
    config["extra"]["train_config"]["data"]["exclude_tasks"] = ["PickCube-v1"]
    del config["extra"]["dataset"]
    (tokenizer / "config.json").write_text(json.dumps(config))
    seeds, chain = chain_data(tokenizer)
    assert [(row["stage"], row["tasks"], row["episodes"]) for row in chain] == [
        (1, ["PutBackBlock-v1"], 2), (0, TASKS, 4)]
    assert sorted(seeds) == TASKS  # the held-out check still covers every episode of the shared cache


def test_a_card_row_keeps_the_data_its_stage_saw_when_the_cache_grows_after_it(base_run, tmp_path):
    """DAgger adds each iteration's rollouts to one cache, so a cache read at shipping time can hold episodes
    an earlier iteration never saw. The row comes from the checkpoint's own record; one without the record
    says that its counts are an upper bound. The grown cache is a copy of the real manifest with one more
    episode listed."""
    import shutil

    from nativemem_rl.tools.ship import chain_data, model_card

    out, report = base_run
    cache = tmp_path / "cache"
    cache.mkdir()
    listing = json.loads((out / "cache" / "manifest.json").read_text())
    listing["files"].append({**listing["files"][-1], "seed": 10**6})
    base = tmp_path / "stage0"
    shutil.copytree(report["base"], base)
    config = json.loads((base / "config.json").read_text())
    config["extra"]["train_config"]["data"]["cache"] = str(cache)
    (base / "config.json").write_text(json.dumps(config))
    (cache / "manifest.json").write_text(json.dumps(listing))
    os.utime(base / "config.json", (1, 1))  # trained before the cache grew
    seeds, [row] = chain_data(base)
    assert (row["episodes"], "cache_grown_since" in row) == (4, False)
    assert 10**6 in seeds[listing["files"][-1]["task"]]  # the held-out check refuses the added episode too
    del config["extra"]["dataset"]
    (base / "config.json").write_text(json.dumps(config))
    os.utime(base / "config.json", (1, 1))
    seeds, [row] = chain_data(base)
    assert (row["episodes"], row["cache_grown_since"]) == (5, True)
    card = {"name": "b", "notes": "", "stage": 0, "commit": "c", "cpu_hours": 0, "model": {}, "memory": {},
            "chain": [{**row, "resumed": False}], "evaluations": []}
    assert "| at most 5 | at most " in model_card(card)


def test_a_no_memory_evaluation_on_a_card_keeps_its_flag_in_the_command():
    """A card may list the shipped model's ablation beside its own score; its command must reproduce that
    ablation, not the memory-on number. A memory-free model (stage 0, the base) reports memory off on every
    run; its card names no ablation. The report is the fields an eval.json holds."""
    from nativemem_rl.tools.ship import _evaluation, model_card

    report = {"task": "PutBackBlock-v1", "episodes": 50, "success_rate": 0.0, "ci_low": 0.0, "ci_high": 0.07,
              "stage_success": {}, "seed": 1000, "query_every": 4, "sampling": "deterministic", "task_kwargs": {}}
    with_memory, without = (_evaluation(report | {"memory": m}, Path("models/m"), 2) for m in (True, False))
    assert not with_memory["command"].endswith("--no-memory") and without["command"].endswith(" --no-memory")
    card = {"name": "m", "notes": "", "stage": 2, "commit": "c", "cpu_hours": 0, "model": {}, "memory": {},
            "chain": [], "evaluations": [with_memory, without]}
    assert "- PutBackBlock-v1 without its memory: success 0.0%" in model_card(card)
    base = _evaluation(report | {"memory": False}, Path("models/base"), 0)
    assert base["command"].endswith("--sampling deterministic") and base["memory"] is False
    card = card | {"stage": 0, "evaluations": [base]}
    assert "- PutBackBlock-v1: success 0.0%" in model_card(card) and "without its memory" not in model_card(card)
