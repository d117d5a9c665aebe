"""``scripts/diag_probe.py``: how precisely a checkpoint's vision encoder localises the block."""

import importlib.util
import json
import math
from pathlib import Path

import torch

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
               "--no-progress"])
    report = json.loads(out.read_text())
    assert list(report["rows"]) == ["mean of the fitting frames (32 px)", model, f"{model} architecture, untrained"]
    for row in report["rows"].values():
        assert all(math.isfinite(row[k]) and row[k] > 0 for k in ("rms_x_mm", "rms_y_mm", "rms_z_mm", "median_xy_mm"))
    assert report["rows"][model]["image_size"] == 32
