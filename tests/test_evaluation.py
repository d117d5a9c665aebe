"""The evaluator (held-out episodes, chunked execution with the memory queue, statistics) and DAgger, on the
tiny pipeline's checkpoints, with real ManiSkill envs in ParallelEnv workers and a real Collector."""

import json
import math
import os
import shutil
from types import SimpleNamespace

import pytest
import torch
from safetensors.torch import load_file

from nativemem_rl.cli import main
from nativemem_rl.collectors.mcap_episodes import read_metadata
from nativemem_rl.envs.maniskill_env import episode_seed
from nativemem_rl.eval.curve import cpu_hours, read_point
from nativemem_rl.eval.episodes import ChunkPolicy, StepPolicy, run_episodes, stuck_runs, stuck_since
from nativemem_rl.eval.evaluation import EvalConfig, evaluate
from nativemem_rl.eval.report import compare, wilson_interval
from nativemem_rl.model.checkpoint import CheckpointError, read_meta, weights_sha256
from nativemem_rl.tools.ship import chain_data, ship

TASK = "PutBackBlock-v1"
# DAgger's rollouts and evaluations in this process: each env worker is a fresh Python that imports torch and
# ManiSkill and builds its env (about 6 s here) before its first step; the worker paths are covered by the eval
# CLI test (ParallelEnv), tests/test_reliability.py (a NaN in one of two env workers) and tests/test_collect.py
# (two collector workers).
ONE_WORKER = ["--workers", "1"]
# and their episodes end after 20 control steps instead of the task's 280: the smoke-size policy never
# finishes one, so every rollout and evaluation episode would otherwise play all 280 (20 steps: 10 queries
# at the default cadence, 5 memory updates, already past the tiny preset's 6 memory slots with the pinned frame)
LIMIT = 20
SHORT = ["--max-episode-steps", str(LIMIT)]


def test_eval_cli_reports_heldout_episodes_stages_latency_and_files(tiny_run, tmp_path, capfd):
    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(tiny_run / "stage2" / "model"), "--task", TASK, "--episodes", "3",
                 "--num-envs", "2", "--out", str(out), "--no-progress", "--max-episode-steps", "60"]) == 0
    report = json.loads((out / "eval.json").read_text())
    assert [e["episode_index"] for e in report["episode_records"]] == [0, 1, 2]
    assert report["task_kwargs"] == {"max_episode_steps": 60} and all(e["length"] <= 60 for e in report["episode_records"])
    assert [e["seed"] for e in report["episode_records"]] == [episode_seed(i, 1000) for i in range(3)]
    assert report["heldout"]["checked"] and report["heldout"]["training_episodes"] == 3
    assert report["memory"] and report["memory_schedule"]["capacity"] == 6
    assert report["memory_schedule"]["update_every"] == 4 and report["memory_schedule"]["pin_first"] is True
    assert 0 <= report["ci_low"] <= report["success_rate"] <= report["ci_high"] <= 1
    stages = list(report["stage_success"].values())
    assert len(stages) == 3 and stages == sorted(stages, reverse=True)
    assert report["queries"] > 0 and report["latency_ms_median"] > 0
    assert 0.0 <= report["stuck_share_of_steps"] <= 1.0
    for e in report["episode_records"]:
        assert (e["failure"] is None) == e["success"]
    for name in ("eval.md", "eval.png", "episodes.png"):
        assert (out / name).stat().st_size > 0
    md = (out / "eval.md").read_text()
    assert "held out: checked against 3 training episodes" in md and "(task options {'max_episode_steps': 60})" in md


def test_curve_puts_each_evaluation_at_the_cpu_hours_of_its_chain(tiny_run, tmp_path, capfd):
    """``nativemem curve``: x is the training CPU seconds of the checkpoint and of every stage it started from
    (a shipped model: its card's CPU-hours); a checkpoint without them is estimated from its run's
    result.json, or refused naming it."""
    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(tiny_run / "stage2" / "model"), "--task", TASK, "--episodes", "1",
                 "--num-envs", "1", "--out", str(out), "--no-progress", *SHORT]) == 0
    chain = [read_meta(tiny_run / f"stage{s}" / "model")["extra"] for s in (0, 1, 2)]
    assert all(e["train_cpu_seconds"] == pytest.approx(e["train_seconds"] * e["train_config"]["run"]["threads"],
                                                       rel=0.05, abs=0.2) for e in chain)
    expected = sum(e["train_cpu_seconds"] for e in chain) / 3600
    assert main(["curve", str(out), "--out", str(tmp_path / "curve")]) == 0
    point = json.loads((tmp_path / "curve" / "curve.json").read_text())[TASK][0]
    assert point["cpu_hours"] == pytest.approx(expected, abs=1e-3) and point["estimated"] is False
    assert (tmp_path / "curve" / "curve.png").stat().st_size > 0 and TASK in capfd.readouterr().out
    # a shipped model counts by its card, whose CPU-hours nativemem ship takes from the chain's records
    report = json.loads((out / "eval.json").read_text())
    assert main(["ship", str(tiny_run / "stage0" / "model"), str(tmp_path / "models" / "base")]) == 0
    (out / "eval.json").write_text(json.dumps({**report, "policy": str(tmp_path / "models" / "base")}))
    card = json.loads((tmp_path / "models" / "base" / "card.json").read_text())
    assert card["cpu_hours"] == round(chain[0]["train_cpu_seconds"] / 3600, 2) == read_point(out)["cpu_hours"]
    # a checkpoint from before checkpoints recorded their time: refused alone, estimated beside its result.json
    old = tmp_path / "run" / "model"
    shutil.copytree(tiny_run / "stage0" / "model", old)
    meta = json.loads((old / "config.json").read_text())
    meta["extra"]["train_seconds"] = meta["extra"]["train_cpu_seconds"] = None
    (old / "config.json").write_text(json.dumps(meta))
    (out / "eval.json").write_text(json.dumps({**report, "policy": str(old)}))
    capfd.readouterr()
    assert main(["curve", str(out), "--out", str(tmp_path / "curve2")]) == 2
    assert f"policy {old}: {old}: the checkpoint records no training time" in capfd.readouterr().err
    result = json.loads((tiny_run / "stage0" / "result.json").read_text())
    (old.parent / "result.json").write_text(json.dumps(result))
    point = read_point(out)
    rate = result["seconds"] / result["steps_this_run"] * chain[0]["train_config"]["run"]["threads"] / 3600
    assert point["estimated"] and point["cpu_hours"] == pytest.approx(meta["extra"]["step"] * rate, abs=1e-3)
    # an earlier curve.json goes on with new evaluations after the evaluation behind its point is gone
    shutil.copytree(out, tmp_path / "eval_b")
    shutil.rmtree(out)
    earlier = tmp_path / "curve" / "curve.json"
    assert main(["curve", str(earlier), str(tmp_path / "eval_b"), "--out", str(tmp_path / "curve3")]) == 0
    points = json.loads((tmp_path / "curve3" / "curve.json").read_text())[TASK]
    by_eval = {p["eval"]: p for p in points}
    assert len(points) == 2 and by_eval[str(out / "eval.json")] == json.loads(earlier.read_text())[TASK][0]
    assert by_eval[str(tmp_path / "eval_b" / "eval.json")]["estimated"]
    # a point found stale leaves the curve by its eval path, the rest kept; a path that is no point is refused
    stale = str(out / "eval.json")
    assert main(["curve", str(tmp_path / "curve3" / "curve.json"), "--drop", stale,
                 "--out", str(tmp_path / "curve5")]) == 0
    assert json.loads((tmp_path / "curve5" / "curve.json").read_text()) == {
        TASK: [by_eval[str(tmp_path / "eval_b" / "eval.json")]]}
    capfd.readouterr()
    assert main(["curve", str(earlier), "--drop", str(tmp_path / "nowhere.json"), "--out", str(tmp_path / "c6")]) == 2
    assert f"--drop {tmp_path / 'nowhere.json'}: no such point" in capfd.readouterr().err
    assert not (tmp_path / "c6").exists()
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({TASK: [{"task": TASK, "policy": "p"}]}))
    capfd.readouterr()
    assert main(["curve", str(broken), "--out", str(tmp_path / "curve4")]) == 2
    assert f"{broken}: not a curve.json of nativemem curve (a point without task, policy" in capfd.readouterr().err


def test_a_chain_shipped_back_under_the_name_it_started_from_is_counted_once(tiny_run, tmp_path):
    """DAgger from ``models/x`` shipped back as ``models/x``: the first iteration's ``stage.init`` now names the
    ship of its own chain. Its CPU-hours and chain rows come from the card once, from the row the walk joins."""
    models = tmp_path / "models"
    ship(tiny_run / "stage2" / "model", models / "x")
    start = json.loads((models / "x" / "card.json").read_text())
    previous, hours = models / "x", {}
    for name, seconds in (("iter_00", 3600.0), ("iter_01", 7200.0)):  # two DAgger iterations, 1 and 2 CPU-hours
        folder = tmp_path / name / "model"
        shutil.copytree(tiny_run / "stage2" / "model", folder)
        meta = json.loads((folder / "config.json").read_text())
        meta["extra"]["train_cpu_seconds"] = seconds
        meta["extra"]["train_config"]["stage"]["init"] = str(previous)
        meta["extra"]["init_sha256"] = weights_sha256(read_meta(previous))  # what training from it records
        meta["extra"]["train_config"]["run"]["threads"] = 1
        (folder / "config.json").write_text(json.dumps(meta))
        (folder.parent / "result.json").write_text(json.dumps({"seconds": seconds, "steps_this_run": 1}))
        previous, hours[name] = folder, seconds / 3600
    before = cpu_hours(previous)[0]
    assert before == pytest.approx(start["cpu_hours"] + 3, abs=1e-6)
    ship(previous, tmp_path / "shipped")
    shutil.rmtree(models / "x")
    shutil.copytree(tmp_path / "shipped", models / "x")  # the start's folder now holds the ship of its own chain
    card = json.loads((models / "x" / "card.json").read_text())
    assert [row["checkpoint"] for row in card["chain"][:2]] == [str(previous), str(tmp_path / "iter_00" / "model")]
    assert cpu_hours(previous)[0] == pytest.approx(before, abs=0.01)
    assert cpu_hours(tmp_path / "iter_00" / "model")[0] == pytest.approx(before - hours["iter_01"], abs=0.01)
    assert chain_data(previous)[1] == card["chain"]  # its rows once each, not the two iterations twice


def test_a_start_replaced_by_another_model_is_an_error_not_its_hours(tiny_run, tmp_path):
    """Training records its start's weights checksum; a start folder that later holds another model (not a ship
    of this chain) would lend the chain its card's CPU-hours and seeds, so the walk refuses it and names it."""
    stage2 = tiny_run / "stage2" / "model"
    assert read_meta(stage2)["extra"]["init_sha256"] == weights_sha256(read_meta(tiny_run / "stage1" / "model"))
    models = tmp_path / "models"
    ship(stage2, models / "x")
    folder = tmp_path / "iter_00" / "model"
    shutil.copytree(stage2, folder)
    meta = json.loads((folder / "config.json").read_text())
    meta["extra"]["train_config"]["stage"]["init"] = str(models / "x")
    meta["extra"]["init_sha256"] = weights_sha256(read_meta(models / "x"))
    (folder / "config.json").write_text(json.dumps(meta))
    hours = cpu_hours(folder)[0]  # the start as it was trained from: its card counts below the copy's own
    card = json.loads((models / "x" / "card.json").read_text())
    assert hours == pytest.approx(card["cpu_hours"] + meta["extra"]["train_cpu_seconds"] / 3600, abs=0.01)
    shutil.rmtree(models / "x")
    ship(tiny_run / "stage1" / "model", models / "x")  # another model under the start's name
    for walk in (cpu_hours, chain_data):
        with pytest.raises(CheckpointError, match=f"{models / 'x'} was replaced after {folder} trained from it"):
            walk(folder)


def test_eval_refuses_episodes_that_were_trained_on(tiny_run):
    with pytest.raises(ValueError, match="reuses 3 training episode seed"):
        evaluate(EvalConfig(task=TASK, policy=str(tiny_run / "stage2" / "model"), episodes=3, seed=0,
                            progress=False))


def test_expert_succeeds_random_fails_and_paired_comparison_says_so(tmp_path):
    expert = evaluate(EvalConfig(task=TASK, policy="expert", episodes=2, num_envs=1, progress=False))
    random = evaluate(EvalConfig(task=TASK, policy="random", episodes=2, num_envs=1, progress=False))
    assert expert["success_rate"] == 1.0 and expert["stage_success"]["S3"] == 1.0 and not expert["failures"]
    assert random["success_rate"] == 0.0 and sum(random["failures"].values()) == 2
    assert all(e["length"] == 280 for e in random["episode_records"])  # the task's time limit
    assert compare(expert, random)["estimate"] == 1.0


class PushAwayFromTheBase(torch.nn.Module):
    """Commands full speed in +x with the gripper open: the arm runs into its reach and stays there.

    As a chunk VLA (``chunk_size`` set) it writes the same action for every step of a chunk."""

    in_keys, out_keys = [], ["action"]
    push = torch.tensor([1.0, 0.0, 0.0, 1.0])

    def __init__(self, chunk_size: int | None = None):
        super().__init__()
        self.config = SimpleNamespace(chunk_size=chunk_size)

    def forward(self, tensordict):
        if self.config.chunk_size is None:
            return tensordict.set("action", self.push.expand(*tensordict.batch_size, 4))
        return tensordict.set(("vla_action", "chunk"), self.push.expand(*tensordict.batch_size, self.config.chunk_size, 4))


@pytest.mark.parametrize("task", ["GroceryCheckout-v1", "SwapBlocks-v1"])
def test_a_task_judged_failed_when_its_clock_runs_out_reports_a_time_limit(task):
    """These two tasks mark an unfinished episode failed at their time limit; the record says time limit (as
    for any task), not task failure, which is kept for a wrong act (an item scanned twice, a wrong press)."""
    records, _, _ = run_episodes(task, StepPolicy(PushAwayFromTheBase()), episodes=1, num_envs=1,
                                 obs_mode="state", progress=False)
    assert records[0]["failure"].startswith("time limit at S0"), records[0]


@pytest.mark.parametrize("chunked", [False, True], ids=["per-step", "chunks of 4"])
def test_an_arm_pushing_against_its_reach_fails_as_stuck(chunked):
    # a chunked policy is stepped 4 control steps per collector frame: stuck steps count control steps
    policy = ChunkPolicy(PushAwayFromTheBase(chunk_size=4), query_every=4) if chunked else StepPolicy(PushAwayFromTheBase())
    records, _, _ = run_episodes(TASK, policy, episodes=1, num_envs=1, obs_mode="state", progress=False)
    record = records[0]
    assert record["failure"] == "time limit at S0, arm stuck"
    assert 0 < record["stuck_since"] <= record["length"] - 20
    assert record["stuck_steps"] >= record["length"] - record["stuck_since"]


def test_stuck_since_counts_control_steps_of_chunked_frames():
    def since(tcp, command, steps_per_frame):
        return stuck_since(stuck_runs(tcp, command, steps_per_frame), len(command) * steps_per_frame)

    tcp = torch.zeros(11, 3)
    tcp[:4, 0] = torch.arange(4) * 0.02  # moves 20 mm per frame (5 mm per step at 4 steps per frame), then still
    tcp[4:, 0] = 0.06
    push = torch.tensor([0.5, 0.0, 0.0]).expand(10, 3)
    assert since(tcp, push, steps_per_frame=4) == 12  # still from frame 3 to the end: 7 frames, 28 steps
    assert since(tcp, push, steps_per_frame=2) is None  # 7 frames of 2 steps: too short to count
    assert since(tcp[-7:], push[-6:], steps_per_frame=1) is None
    assert since(tcp, push * 0.1, steps_per_frame=4) is None  # holding still on purpose is not stuck
    moving_again = torch.cat([tcp, tcp[-1:] + 0.01])
    assert since(moving_again, torch.cat([push, push[:1]]), steps_per_frame=4) is None


def test_chunks_run_query_every_steps_per_policy_query(tiny_run):
    from nativemem_rl.model.checkpoint import load_checkpoint

    policy, _, _ = load_checkpoint(tiny_run / "stage0" / "model")
    chunked = ChunkPolicy(policy.eval(), query_every=3)
    # a 20-step time limit: 7 queries, the last one cut to 2 steps by the limit
    records, kept, _ = run_episodes(TASK, chunked, episodes=1, num_envs=1, image_size=32, progress=False, keep=1,
                                    task_kwargs={"max_episode_steps": 20})
    length = records[0]["length"]
    assert length == 20 and kept[0].shape[0] == math.ceil(length / 3) == 7  # one outer (MultiAction) step per query
    assert kept[0]["action_chunk"].shape[-2:] == (3, 4)


def test_deterministic_sampling_repeats_an_episode_and_random_sampling_does_not(tiny_run):
    from nativemem_rl.model.checkpoint import load_checkpoint

    policy, _, _ = load_checkpoint(tiny_run / "stage0" / "model")
    chunked = ChunkPolicy(policy.eval(), query_every=4)

    def first_chunks(sampling):
        # five chunks of 4 steps are compared: a 20-step time limit plays no step more
        _, kept, _ = run_episodes(TASK, chunked, episodes=1, num_envs=1, image_size=32, progress=False, keep=1,
                                  sampling=sampling, task_kwargs={"max_episode_steps": 20})
        assert kept[0]["action_chunk"].shape[0] == 5
        return kept[0]["action_chunk"]

    deterministic = first_chunks("deterministic")
    assert torch.equal(deterministic, first_chunks("deterministic"))  # same scene, zero noise: same actions
    assert not torch.allclose(deterministic, first_chunks("random"))  # flow from Gaussian noise
    with pytest.raises(ValueError, match=r"sampling='greedy' \(must be one of \['deterministic', 'random'\]\)"):
        EvalConfig(task=TASK, policy="expert", sampling="greedy")


def test_reset_seeds_must_fit_maniskill_seeding(tmp_path):
    from nativemem_rl.collectors.collect import CollectConfig

    with pytest.raises(ValueError, match=r"outside 0..2\*\*32-1; use a collection seed <= 4294"):
        EvalConfig(task=TASK, policy="expert", episodes=50, seed=5000)
    with pytest.raises(ValueError, match=r"collect config: seed 5000, episode 9"):
        CollectConfig(task=TASK, episodes=10, out=str(tmp_path), seed=5000)
    assert episode_seed(49, 4294) == 4294 * 1_000_003 + 49  # the largest collection seed still fits


def test_wilson_interval_is_informative_at_the_extremes():
    low, high = wilson_interval(0, 50)
    assert low == 0.0 and 0.05 < high < 0.1
    low, high = wilson_interval(40, 50)
    assert 0.66 < low < 0.8 < high < 0.9
    # n/n: the upper end is 1 exactly (rounding put it at 1 - 1e-16 for n = 4, 10, 14, ..., and the report's
    # error bar of an all-successful evaluation then failed to draw: "'yerr' must not contain negative values")
    assert all(wilson_interval(n, n)[1] == 1.0 and wilson_interval(0, n)[0] == 0.0 for n in range(1, 200))


# about 700 s alone; 1,801 s measured beside a training run, past the suite's 900 s limit
@pytest.mark.timeout(2700)
def test_dagger_aggregates_labelled_rollouts_and_fine_tunes(tiny_run, tmp_path, capfd):
    start = tiny_run / "stage2" / "model"
    out = tmp_path / "dagger"
    assert main(["dagger", "--policy", str(start), "--task", TASK, "--out", str(out), "--iters", "1",
                 "--episodes-per-iter", "2", "--steps-per-iter", "4", "--eval-episodes", "1", "--beta", "0.5",
                 "--no-progress", *ONE_WORKER, *SHORT]) == 0
    report = json.loads((out / "dagger.json").read_text())
    start_row, row = report["rows"]
    data = sorted((out / "dagger" / "data").glob("episode_*.mcap"))
    assert len(data) == 5 and row["episodes"] == 5
    demo = tiny_run / "demos" / "episode_000000.mcap"
    assert os.stat(demo).st_ino == os.stat(out / "dagger" / "data" / "episode_000000.mcap").st_ino  # linked
    manifest = json.loads((out / "dagger" / "cache" / "manifest.json").read_text())
    rollouts = [f for f in manifest["files"] if f["name"].startswith("episode_1")]
    assert len(rollouts) == 2 and row["expert_labels"] == start_row["expert_labels"] + sum(f["length"] for f in rollouts)
    assert all(f["length"] <= LIMIT for f in rollouts) and report["max_episode_steps"] == LIMIT
    evaluated = json.loads((out / "dagger" / "iter_00" / "eval" / "eval.json").read_text())
    assert evaluated["task_kwargs"] == {"max_episode_steps": LIMIT} and evaluated["mean_length"] <= LIMIT
    assert row["rollouts"] == 2 and row["rollout_successes"] == sum(f["success"] for f in rollouts)
    before = load_file(str(start / "model.safetensors"))
    after = load_file(row["model"] + "/model.safetensors")
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("policy."))
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("tokenizer."))  # frozen
    assert (out / "dagger.png").stat().st_size > 0 and "| dagger | 0 | 0.5 |" in (out / "dagger.md").read_text()
    assert list(row["stage_success"]) == ["S1", "S2", "S3"]
    assert row["dataset_episodes"] == {"read": 5, "reused": 0}  # a new cache: every file and row
    assert row["q_hat_rows"] == {"computed": row["expert_labels"], "reused": 0}
    assert set(row["seconds_this_run"]) == {"rollouts", "dataset", "q_hat", "train", "eval"}
    # dead env workers survived (none here): per iteration, and for the run (tests/test_supervise.py kills one)
    assert row["restarts_this_run"] == {"rollouts": [], "eval": []}
    assert report["restarts"] == 0 and report["restart_events"] == []
    capfd.readouterr()
    # go on for one more iteration: iteration 0 is not collected, trained or evaluated again and its row
    # (counted before iteration 1's episodes joined the cache) stays the same
    eval_report = (out / "dagger" / "iter_00" / "eval" / "eval.json").stat().st_mtime_ns
    assert main(["dagger", "--policy", str(start), "--task", TASK, "--out", str(out), "--iters", "2",
                 "--episodes-per-iter", "2", "--steps-per-iter", "4", "--eval-episodes", "1", "--beta", "0.5",
                 "--no-progress", *ONE_WORKER, *SHORT]) == 0
    assert capfd.readouterr().out.count("[dagger] reusing") == 2  # the start and iteration 0
    assert (out / "dagger" / "iter_00" / "eval" / "eval.json").stat().st_mtime_ns == eval_report
    rows = json.loads((out / "dagger.json").read_text())["rows"]

    def without_run_record(r):
        return {k: v for k, v in r.items()
                if k not in ("seconds_this_run", "dataset_episodes", "q_hat_rows", "restarts_this_run")}

    assert [without_run_record(r) for r in rows[:2]] == [without_run_record(r) for r in report["rows"]]
    assert rows[1]["dataset_episodes"] == {"read": 0, "reused": 5}  # nothing new
    assert rows[1]["q_hat_rows"] == {"computed": 0, "reused": row["expert_labels"]}
    assert rows[2]["iteration"] == 1 and rows[2]["episodes"] == 7 and rows[2]["expert_labels"] > row["expert_labels"]
    # iteration 1 reads and tokenizes only its two rollouts (the previous build's rows and q̂ reused)
    assert rows[2]["dataset_episodes"] == {"read": 2, "reused": 5}
    assert rows[2]["q_hat_rows"] == {"computed": rows[2]["expert_labels"] - row["expert_labels"],
                                     "reused": row["expert_labels"]}
    # a chain of its own from that model: the 7 aggregated episodes are its demonstrations (linked, names
    # kept), the new rollouts come after them (prefix 3, seed 2002), deterministic, evaluated every step
    more = tmp_path / "more"
    more_args = ["dagger", "--policy", rows[2]["model"], "--task", TASK, "--out", str(more), "--iters", "1",
                 "--episodes-per-iter", "2", "--steps-per-iter", "4", "--eval-episodes", "1", "--beta", "0",
                 "--rollout-sampling", "deterministic", "--no-progress", *ONE_WORKER, *SHORT]
    assert main(more_args + ["--eval-query-every", "1"]) == 0
    more_report = json.loads((more / "dagger.json").read_text())
    more_start, more_row = more_report["rows"]
    names = sorted(p.name for p in (more / "dagger" / "data").glob("episode_*.mcap"))
    assert names == sorted(p.name for p in data) + ["episode_200000.mcap", "episode_200001.mcap",
                                                     "episode_300000.mcap", "episode_300001.mcap"]
    assert os.stat(out / "dagger" / "data" / "episode_200000.mcap").st_ino == os.stat(
        more / "dagger" / "data" / "episode_200000.mcap").st_ino
    new = [read_metadata(more / "dagger" / "data" / f"episode_30000{i}.mcap") for i in range(2)]
    assert {(m["collection_seed"], m["sampling"], m["beta"]) for m in new} == {(2002, "deterministic", 0.0)}
    assert more_start["expert_labels"] == rows[2]["expert_labels"]
    assert more_row["rollouts"] == 2 and more_row["episodes"] == 9
    assert more_row["expert_labels"] == more_start["expert_labels"] + sum(m["length"] for m in new)
    assert more_report["eval_query_every"] == 1 and "a query every 1 control steps" in (more / "dagger.md").read_text()
    assert json.loads((more / "dagger" / "iter_00" / "eval" / "eval.json").read_text())["query_every"] == 1
    # a report at another cadence is not reused; at the default cadence (half the chunk) it is, once written
    capfd.readouterr()
    chunk = read_meta(rows[2]["model"])["model"]["chunk_size"]
    assert main(more_args + ["--eval-query-every", str(chunk // 2)]) == 0
    assert capfd.readouterr().out.count("[dagger] reusing") == 0
    assert json.loads((more / "dagger" / "iter_00" / "eval" / "eval.json").read_text())["query_every"] == chunk // 2
    assert main(more_args) == 0
    assert capfd.readouterr().out.count("[dagger] reusing") == 2
    # another time limit: the start is evaluated again, and the rollout folder it began is refused, untouched
    rollout_files = sorted((more / "dagger" / "iter_00" / "rollouts").glob("episode_*.mcap"))
    assert main(more_args[:-2] + ["--max-episode-steps", "30"]) == 2
    captured = capfd.readouterr()
    assert captured.out.count("[dagger] reusing") == 0
    assert "rollouts/episode_000000.mcap" in captured.err and "'max_episode_steps': 30" in captured.err
    assert sorted((more / "dagger" / "iter_00" / "rollouts").glob("episode_*.mcap")) == rollout_files
    # the behaviour-cloning chain alone, in its own folder: no DAgger chain, the noisy expert's labels added
    bc_out = tmp_path / "bc"
    assert main(["dagger", "--policy", str(start), "--task", TASK, "--out", str(bc_out), "--iters", "1",
                 "--episodes-per-iter", "2", "--steps-per-iter", "4", "--eval-episodes", "1", "--bc-only",
                 "--no-progress", *ONE_WORKER, *SHORT]) == 0
    bc_rows = json.loads((bc_out / "dagger.json").read_text())["rows"]
    assert [r["chain"] for r in bc_rows] == ["bc", "bc"] and not (bc_out / "dagger").exists()
    assert bc_rows[1]["rollouts"] == 2 and bc_rows[1]["expert_labels"] > bc_rows[0]["expert_labels"]


def test_dagger_continues_a_memory_free_stage0_policy_by_stage0(tiny_run, tmp_path):
    from nativemem_rl.eval.dagger import DaggerConfig
    from nativemem_rl.model.checkpoint import CheckpointError, read_meta, weights_sha256

    with pytest.raises(ValueError, match="got stage 1, tokenizer True"):
        DaggerConfig(policy=str(tiny_run / "stage1" / "model"), task=TASK, out=str(tmp_path / "refused"))
    start = tiny_run / "stage0" / "model"
    out = tmp_path / "memory_free"
    assert main(["dagger", "--policy", str(start), "--task", TASK, "--out", str(out), "--iters", "1",
                 "--episodes-per-iter", "2", "--steps-per-iter", "4", "--eval-episodes", "1", "--beta", "0.5",
                 "--no-progress", *ONE_WORKER, *SHORT]) == 0
    row = json.loads((out / "dagger.json").read_text())["rows"][1]
    assert row["rollouts"] == 2 and row["episodes"] == 5
    meta = read_meta(row["model"])
    assert meta["extra"]["train_config"]["stage"]["stage"] == 0 and not meta["has_tokenizer"]
    assert meta["extra"]["train_config"]["stage"]["init"] == str(start)
    before, after = load_file(str(start / "model.safetensors")), load_file(row["model"] + "/model.safetensors")
    assert set(after) == set(before) and any(not torch.equal(before[k], after[k]) for k in before)  # continued
    assert not list((out / "dagger" / "cache").glob("tokens_*"))  # no memory, no token cache
    report = json.loads((out / "dagger" / "iter_00" / "eval" / "eval.json").read_text())
    assert not report["memory"] and report["stage"] == 0
    # the held-out check follows stage.init from the DAgger cache back to the demonstrations' cache
    assert report["heldout"]["manifests"] == [str(out / "dagger" / "cache" / "manifest.json"),
                                              str(tiny_run / "cache" / "manifest.json")]


def test_experiment_reuses_only_a_report_of_the_same_policy_episodes_seed_sampling_and_time_limit(tmp_path):
    from nativemem_rl.eval.experiment import _cached_eval

    run = tmp_path / "run"
    (run / "stage2" / "model").mkdir(parents=True)
    (tmp_path / "experiment").mkdir()
    (tmp_path / "experiment" / TASK).symlink_to(run)  # the experiment's task folder links to the run
    policy = str(tmp_path / "experiment" / TASK / "stage2" / "model")
    path = tmp_path / "eval.json"

    def cached(limit=None, **report):
        path.write_text(json.dumps({"episodes": 50, "seed": 1000, "policy": str(run / "stage2" / "model"),
                                    "sampling": "deterministic", **report}))
        return _cached_eval(path, 50, 1000, policy, limit or {})

    assert cached()["episodes"] == 50                       # the same checkpoint through the link
    assert cached(sampling="random") is None
    assert cached(sampling=None) is None
    path.write_text(json.dumps({"episodes": 50, "seed": 1000, "policy": policy}))  # before the sampling key
    assert _cached_eval(path, 50, 1000, policy, {}) is None
    # a report without task options ran the task's own time limit
    assert cached(task_kwargs={"max_episode_steps": 40}) is None and cached({"max_episode_steps": 40}) is None
    assert cached({"max_episode_steps": 40}, task_kwargs={"max_episode_steps": 40})["episodes"] == 50
    assert cached(episodes=20) is None and cached(seed=0) is None
    assert cached(policy=str(run / "stage0" / "model")) is None
    assert _cached_eval(tmp_path / "missing.json", 50, 1000, policy, {}) is None


def test_the_results_file_keeps_its_hand_written_text_around_the_generated_table(tmp_path):
    from nativemem_rl.eval.experiment import write_marked_section

    path = tmp_path / "RESULTS.md"
    path.write_text("# Results\n\nWritten by hand.")
    write_marked_section(path, "nativemem experiment table1", "| a |\n")
    write_marked_section(path, "nativemem experiment table4", "| b |\n")
    write_marked_section(path, "nativemem experiment table1", "| c |\n")  # replaces its own section only
    assert path.read_text() == ("# Results\n\nWritten by hand.\n\n"
                                "<!-- nativemem experiment table1 -->\n| c |\n<!-- /nativemem experiment table1 -->\n\n"
                                "<!-- nativemem experiment table4 -->\n| b |\n<!-- /nativemem experiment table4 -->\n")
    broken = tmp_path / "BROKEN.md"
    broken.write_text("text\n<!-- nativemem experiment table1 -->\nno end marker\n")
    with pytest.raises(ValueError, match="BROKEN.md: expected at most one"):
        write_marked_section(broken, "nativemem experiment table1", "| d |")
    assert broken.read_text() == "text\n<!-- nativemem experiment table1 -->\nno end marker\n"  # untouched
    broken.write_text("<!-- /nativemem experiment table1 -->\n<!-- nativemem experiment table1 -->\n")
    with pytest.raises(ValueError, match="comes before"):
        write_marked_section(broken, "nativemem experiment table1", "| d |")


def test_table4_experiment_trains_each_ablation_and_writes_the_table(tiny_run, tmp_path, capfd):
    import shutil

    from nativemem_rl.model.checkpoint import CheckpointError, read_meta, weights_sha256

    out = tmp_path / "experiment"
    shutil.copytree(tiny_run, out / TASK, symlinks=True)  # the plain run is done: only the variants train
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\nHand-written notes that must survive.\n")
    assert main(["experiment", "--suite", "table4", "--tasks", TASK, "--preset", "tiny", "--out", str(out),
                 "--episodes", "1", "--num-envs", "1", "--results", str(results), "--no-progress",
                 *SHORT]) == 0
    table = json.loads((out / "results_table4.json").read_text())
    assert table["max_episode_steps"] == LIMIT
    assert all(r["cells"][TASK]["mean_length"] <= LIMIT and r["cells"][TASK]["command"].endswith(" ".join(SHORT))
               for r in table["rows"])
    assert [r["key"] for r in table["rows"]] == ["nativemem", "no-stage1", "unfrozen-vla", "sparse-0.5hz",
                                                 "short-2s", "short-4s", "short-6s", "memory-free-vla"]
    assert all(TASK in r["cells"] and r["average"] is not None for r in table["rows"])
    variants = out / TASK / "variants"
    meta = read_meta(variants / "no-stage1" / "stage1" / "model")
    assert meta["tokenizer_pool"] == "mean" and meta["extra"]["untrained"]
    assert read_meta(variants / "no-stage1" / "stage2" / "model")["tokenizer_pool"] == "mean"
    stage0 = load_file(str(out / TASK / "stage0" / "model" / "model.safetensors"))

    def vla_changed(folder):
        weights = load_file(str(folder / "model.safetensors"))
        return any(not torch.equal(stage0[k], weights[k]) for k in stage0
                   if not k.startswith(("policy.w_mem", "policy.b_mem")))

    assert not vla_changed(out / TASK / "stage1" / "model")          # the paper's stage 1: VLA frozen
    assert vla_changed(variants / "unfrozen-vla" / "stage1" / "model")
    sparse = json.loads((out / TASK / "evals" / "sparse-0.5hz" / "eval.json").read_text())
    assert sparse["memory_schedule"]["update_every"] == 40
    short = json.loads((out / TASK / "evals" / "short-2s" / "eval.json").read_text())
    assert short["memory_schedule"]["pin_first"] is False and short["memory_schedule"]["capacity"] == 10  # 2 s x 20 Hz / every 4
    assert json.loads((out / TASK / "evals" / "memory-free-vla" / "eval.json").read_text())["memory"] is False
    text = results.read_text()
    assert text.startswith("# Results\n\nHand-written notes that must survive.\n")
    assert "w/o stage 1 (mean-pooled encoder features)" in text and "NativeMEM - memory-free VLA" in text
    assert f"(seed 1000, time limit {LIMIT} control steps)" in text
    assert (out / "results_table4.png").stat().st_size > 0


def test_table1_from_shipped_models_trains_nothing_and_names_each_model(tiny_run, tmp_path, capfd):
    models = tmp_path / "models"
    models.mkdir()
    (models / "base").symlink_to(tiny_run / "stage0" / "model")
    (models / "nativemem-putbackblock").symlink_to(tiny_run / "stage2" / "model")
    out = tmp_path / "experiment"
    assert main(["experiment", "--suite", "table1", "--tasks", TASK, "PushCube-v1", "--models", str(models),
                 "--out", str(out), "--episodes", "1", "--num-envs", "1", "--no-progress", *SHORT]) == 0
    table = json.loads((out / "results_table1.json").read_text())
    assert table["models"] == str(models) and table["preset"] is None
    cells = {r["key"]: r["cells"] for r in table["rows"]}
    assert cells["memory-free-vla"][TASK]["command"].startswith(f"nativemem eval --policy {models / 'base'} ")
    assert cells["nativemem"][TASK]["command"].startswith(
        f"nativemem eval --policy {models / 'nativemem-putbackblock'} ")
    assert "PushCube-v1" not in cells["nativemem"]  # no shipped model for it: said, not trained
    assert f"no model at {models / 'nativemem-pushcube'} (not shipped)" in capfd.readouterr().out
    assert not any((out / task / "stage0").exists() for task in (TASK, "PushCube-v1"))
    text = (out / "results_table1.md").read_text()
    assert f"table1: the models of {models}, 1 held-out" in text
    assert "| NativeMEM | 0% [0%, 79%] | not shipped |" in text
    sheet = out / TASK / "evals" / "nativemem" / "episodes.png"
    assert cells["nativemem"][TASK]["contact_sheet"] == str(sheet) and sheet.stat().st_size > 0
    assert f"contact sheet {sheet}" in text


def test_trainer_periodic_evaluation_uses_the_evaluator(tiny_run, tmp_path, capfd):
    from nativemem_rl.config_files import load_preset

    tiny = load_preset("tiny")
    out = tmp_path / "stage0"
    args = ["train", "--config", "configs/train/stage0.yaml", f"data.cache={tiny_run / 'cache'}", f"run.out={out}",
            *tiny["common"], *tiny["stages"][0], "optim.steps=10", "run.eval_every=5", "--eval-task", TASK,
            "--eval-episodes", "1", "--eval-envs", "1", "--no-progress"]
    assert main(args) == 0
    evaluations = json.loads((out / "result.json").read_text())["evaluations"]
    assert [e["step"] for e in evaluations] == [5, 10]
    assert all(0 <= e["success_rate"] <= 1 and e["mean_length"] > 0 for e in evaluations)
    logged = (out / "logs" / "stage0" / "scalars" / "eval" / "success_rate.csv").read_text().strip().splitlines()
    assert [int(line.split(",")[0]) for line in logged] == [5, 10]
