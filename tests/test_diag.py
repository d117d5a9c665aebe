"""``nativemem diag state-bc`` (``nativemem_rl/tools/diag.py``): behaviour cloning from privileged state, on real
state-mode episodes."""

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from nativemem_rl.collectors.policies import LABEL_KEY

from nativemem_rl.cli import main as cli_main
from nativemem_rl.tools import diag
TASK = "PutBackBlock-v1"


def test_memory_free_features_are_the_expert_inputs_without_the_recorded_progress_and_clock():
    memory, timer, free = (diag.feature_fields(TASK, f) for f in ("memory", "timer", "memory-free"))
    assert {"stage", "original_pad", "steps_since_event"} <= set(memory)
    assert set(timer) == set(memory) - {"stage", "original_pad"}
    assert set(free) == set(timer) - {"steps_since_event", "delay_steps"} and "block_pos" in free
    with pytest.raises(ValueError, match="'pixels'"):
        diag.feature_fields(TASK, "pixels")


@pytest.fixture(scope="module")
def demonstrations():
    return diag.collect_demonstrations(TASK, episodes=2, noise_std=0.05, progress=False)


def test_the_state_policy_fits_the_expert_labels_of_real_episodes(demonstrations):
    trajectories, success = demonstrations
    assert success == 1.0 and all(LABEL_KEY in t.keys(True) for t in trajectories)
    fields = diag.feature_fields(TASK, "memory")
    policy, first, last, rows = diag.fit(trajectories, fields, steps=400)
    assert rows == sum(t.shape[0] for t in trajectories)
    x = torch.cat([diag.encode(t.get("privileged"), fields) for t in trajectories])
    y = torch.cat([t.get(LABEL_KEY) for t in trajectories])
    with torch.no_grad():
        fitted = (policy.predict(x) - y).pow(2).mean()
    mean_only = (y - y.mean(0)).pow(2).mean()
    assert last < first / 3 and fitted < mean_only / 3, (first, last, fitted, mean_only)
    # one-hot categories: stage 0..3 and the pad index take 4 + 5 columns
    assert x.shape[-1] == sum(diag.encode(trajectories[0][:1].get("privileged"), [f]).shape[-1] for f in fields)
    assert diag.encode(trajectories[0][:1].get("privileged"), ["stage"]).shape[-1] == 4


def test_position_noise_perturbs_only_the_object_positions_the_policy_reads(demonstrations):
    trajectories, _ = demonstrations
    fields = diag.feature_fields(TASK, "memory")
    policy, *_ = diag.fit(trajectories, fields, steps=5)
    frame = trajectories[0][:8].clone()
    features = diag.encode(frame.get("privileged"), fields)
    seen = []
    policy.predict = lambda x: seen.append(x) or torch.zeros(*x.shape[:-1], 4)
    policy(frame.clone())
    assert torch.equal(seen[-1], features)
    policy.position_noise = 0.01
    policy(frame)
    changed = (seen[-1] - features).abs() > 0
    columns = iter(range(features.shape[-1]))
    for name in fields:  # each field's columns change exactly when it is a position
        width = diag.encode(frame[:1].get("privileged"), [name]).shape[-1]
        block = [next(columns) for _ in range(width)]
        assert bool(changed[:, block].any()) == (name in diag.POSITION_FIELDS), name
    assert (seen[-1] - features).abs().max() < 0.06  # 1 cm std: no error past 6 std
    assert torch.equal(diag.encode(frame.get("privileged"), fields), features)  # the input is not modified


def test_the_report_runs_both_feature_sets_closed_loop(tmp_path):
    out = tmp_path / "report.json"
    report = diag.main(["--task", TASK, "--episodes", "2", "--steps", "20", "--eval-episodes", "1",
                        "--json", str(out), "--no-progress"])
    assert json.loads(out.read_text()) == report
    assert report["demonstration_success"] == 1.0 and set(report["rows"]) == {"memory", "memory-free"}
    for row in report["rows"].values():
        assert set(row["stage_success"]) == {"S1", "S2", "S3"} and sum(row["failures"].values()) + \
            round(row["success_rate"]) == 1


def test_a_learning_curve_fits_nested_prefixes_of_one_collection_and_plots_them(tmp_path, demonstrations):
    plot = tmp_path / "curve.png"
    report = diag.main(["--task", TASK, "--episodes", "2", "1", "--steps", "20", "--eval-episodes", "1",
                        "--features", "memory", "--plot", str(plot), "--no-progress"])
    assert report["episodes"] == [1, 2] and list(report["rows"]) == ["memory, 1 demonstrations",
                                                                     "memory, 2 demonstrations"]
    small, large = report["rows"].values()
    trajectories, _ = demonstrations  # the same two seed-0 episodes, collected on their own
    assert (small["rows"], large["rows"]) == (trajectories[0].shape[0], sum(t.shape[0] for t in trajectories))
    assert (small["demonstrations"], large["demonstrations"]) == (1, 2)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="at least 1"):
        diag.main(["--task", TASK, "--episodes", "0"])
    assert cli_main(["diag", "state-bc", "--task", TASK, "--episodes", "0"]) == 2
    assert cli_main(["diag", "state-bc", "--task", TASK, "--orders-per-layout", "3"]) == 2  # a ClickButtons option


def test_stored_demonstrations_are_read_back_instead_of_collected_again(tmp_path, monkeypatch, demonstrations):
    demos = tmp_path / "demos.pt"
    args = ["--task", TASK, "--steps", "20", "--eval-episodes", "1", "--features", "memory", "--demos", str(demos),
            "--no-progress"]
    diag.main(args + ["--episodes", "2"])

    class Collected(Exception):
        pass

    def collect_again(*_):
        raise Collected

    monkeypatch.setattr(diag, "_collect", collect_again)
    report = diag.main(args + ["--episodes", "1"])  # fewer than stored: the first one, not collected again
    trajectories, _ = demonstrations
    assert report["rows"]["memory"]["rows"] == trajectories[0].shape[0] and report["demonstration_success"] == 1.0
    with pytest.raises(Collected):  # other task options of the demonstrations
        diag.stored_demonstrations(str(demos), TASK, 1, 0.05, False, {"delay_steps": 10})
    for other in (["--episodes", "3"], ["--episodes", "1", "--noise-std", "0.1"]):  # more, or another noise
        with pytest.raises(Collected):
            diag.main(args + other)


def test_ordered_buttons_are_the_buttons_the_expert_presses_in_turn():
    fields = diag.feature_fields("ClickButtons-v1", "memory-ordered")
    assert "button_xy_in_order" in fields and not {"button_xy", "order"} & set(fields) and "stage" in fields
    assert diag.source_fields(fields).count("button_xy") == 1 and "order" in diag.source_fields(fields)
    with pytest.raises(ValueError, match="'button_xy', 'order'"):
        diag.feature_fields(TASK, "memory-ordered")
    xy = torch.rand(5, 3, 2)
    order = torch.stack([torch.randperm(3) for _ in range(5)])
    ordered = diag.buttons_in_order(TensorDict({"button_xy": xy, "order": order}, batch_size=[5]))
    rows = torch.arange(5)
    for presses in range(3):  # the expert's target after `presses` correct presses: button order[presses]
        assert torch.equal(ordered[:, presses], xy[rows, order[:, presses]])
