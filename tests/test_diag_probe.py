"""``scripts/diag_probe.py``: how precisely a checkpoint's vision encoder localises the block."""

import importlib.util
import json
import math
from pathlib import Path

import torch

from nativemem_rl.policy import NativeMemPolicy

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "diag_probe.py"
spec = importlib.util.spec_from_file_location("diag_probe", SCRIPT)
diag = importlib.util.module_from_spec(spec)
spec.loader.exec_module(diag)


def test_errors_are_per_coordinate_rms_and_median_xy_distance_in_millimetres():
    target = torch.zeros(4, 3)
    prediction = torch.tensor([[0.003, 0.004, 0.0], [0.003, 0.004, 0.0], [0.0, 0.0, 0.002], [0.0, 0.0, -0.002]])
    errors = diag.errors_mm(prediction, target)
    assert math.isclose(errors["rms_x_mm"], math.sqrt(2 * 9 / 4), rel_tol=1e-5)
    assert math.isclose(errors["rms_z_mm"], math.sqrt(2 * 4 / 4), rel_tol=1e-5)
    assert math.isclose(errors["median_xy_mm"], 2.5, rel_tol=1e-5)  # distances 5, 5, 0, 0


def test_the_probe_finds_a_position_the_features_hold_and_not_one_they_do_not():
    generator = torch.Generator().manual_seed(0)
    features = torch.randn(1200, 64, generator=generator)
    position = features[:, :3] * 0.05 + torch.tensor([0.0, 0.1, 0.02])  # metres, read off three features
    unrelated = torch.randn(1200, 3, generator=generator) * 0.05
    for target, expect_found in ((position, True), (unrelated, False)):
        probe = diag.fit_probe(features[:1000], target[:1000], steps=600)
        with torch.no_grad():
            fitted = diag.errors_mm(probe(features[1000:]), target[1000:])
        baseline = diag.errors_mm(target[:1000].mean(0).expand(200, 3), target[1000:])
        ratio = fitted["median_xy_mm"] / baseline["median_xy_mm"]
        assert (ratio < 0.3) if expect_found else (ratio > 0.8), (expect_found, ratio)


def test_the_report_probes_a_real_checkpoint_on_rendered_episodes(tiny_run, tmp_path):
    out = tmp_path / "probe.json"
    model = str(tiny_run / "stage0" / "model")
    diag.main([model, "--fit-episodes", "1", "--test-episodes", "1", "--steps", "50", "--json", str(out),
               "--closed-loop", "1", "--state-demos", "2", "--no-progress"])
    report = json.loads(out.read_text())
    assert list(report["rows"]) == ["mean of the fitting frames (32 px)", model, f"{model} architecture, untrained"]
    for row in report["rows"].values():
        assert all(math.isfinite(row[k]) and row[k] > 0 for k in ("rms_x_mm", "rms_y_mm", "rms_z_mm", "median_xy_mm"))
    assert report["rows"][model]["image_size"] == 32
    loop = report["closed_loop"]["rows"]  # real rendered episodes driven through the probe's estimate
    assert list(loop) == ["true block position", f"block position probed from {model}"]
    assert all(0 <= row["success_rate"] <= 1 and "S1" in row["stage_success"] for row in loop.values())


def test_the_camera_policy_replaces_only_the_block_position_the_state_policy_reads():
    from tensordict import TensorDict

    from nativemem_rl.config import NativeMemConfig
    from nativemem_rl.language import Vocabulary

    seen = {}

    class Recorder(torch.nn.Module):
        in_keys = [("privileged", "block_pos"), ("privileged", "pad_xy")]

        def forward(self, td):
            seen.update(td.get("privileged").to_dict())
            return td.set("action", torch.zeros(*td.batch_size, 4))

    config = NativeMemConfig(image_size=32, patch_size=16, vision_width=16, vision_depth=1, vision_heads=2, width=16,
                             depth=1, heads=2)
    encoder = NativeMemPolicy(config, Vocabulary.from_instructions(["pick the block"])).eval()
    estimate = torch.tensor([0.1, -0.2, 0.03])
    policy = diag.CameraBlockPolicy(encoder, lambda features: estimate.expand(len(features), 3), Recorder())
    td = TensorDict({("observation", "image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
                     ("observation", "wrist_image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
                     ("privileged", "block_pos"): torch.ones(2, 3), ("privileged", "pad_xy"): torch.full((2, 3, 2), 7.0)},
                    batch_size=[2])
    out = policy(td)
    assert torch.equal(seen["block_pos"], estimate.expand(2, 3)) and torch.equal(seen["pad_xy"], td["privileged", "pad_xy"])
    assert torch.equal(td["privileged", "block_pos"], torch.ones(2, 3))  # the env's own state is left as it was
    assert out["action"].shape == (2, 4)
