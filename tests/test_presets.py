"""The pipeline's presets and variants are YAML files of ``configs/`` (shipped as package data), loaded to
exactly the overrides they had as Python lists; a missing config file is an error that names it."""

from __future__ import annotations

from pathlib import Path

import pytest

from nativemem_rl import config_files
from nativemem_rl.config_files import config_file, load_preset, load_variants, preset_names

ROOT = Path(__file__).resolve().parents[1]

# the presets and variants as nativemem_rl/pipeline.py defined them in Python before they became files
TINY_MODEL = ["model.image_size=32", "model.patch_size=16", "model.vision_width=32", "model.vision_depth=1",
              "model.vision_heads=2", "model.width=32", "model.depth=2", "model.heads=2", "model.head_depth=1",
              "model.chunk_size=4", "model.mlp_ratio=2.0"]
PRESETS = {
    "tiny": {
        "collect": {"episodes": 3, "image_size": 32, "workers": 1, "noise_std": 0.05, "expert_labels": True},
        "common": ["data.batch_size=8", "run.log_every=5", "run.checkpoint_every=10", "memory.update_every=4",
                   "optim.warmup_steps=5", "optim.lr=3e-3", "run.threads=1", "data.target=expert"],
        "stages": {0: TINY_MODEL + ["optim.steps=40"], 1: ["optim.steps=20", "data.window=2"],
                   2: ["optim.steps=20", "memory.capacity=6"]},
    },
    "cpu-small": {
        "collect": {"episodes": 64, "image_size": 64, "workers": 2, "noise_std": 0.05, "expert_labels": True},
        "common": ["data.batch_size=32", "run.log_every=20", "run.checkpoint_every=250", "memory.update_every=8",
                   "run.threads=1", "data.target=expert"],
        "stages": {0: ["model.image_size=64", "model.patch_size=16", "model.layout_token=true", "optim.steps=4000"],
                   1: ["optim.steps=1000", "data.window=3"],
                   2: ["optim.steps=1500", "memory.capacity=16"]},
    },
    "full": {
        "collect": {"episodes": 200, "image_size": 64, "workers": 8, "noise_std": 0.05, "expert_labels": True},
        "task_episodes": {"ClickButtons-v1": 1024},
        "common": ["data.batch_size=128", "run.log_every=50", "run.checkpoint_every=1000", "memory.update_every=4",
                   "run.threads=4", "data.target=expert"],
        "stages": {0: ["model.image_size=64", "model.patch_size=8", "optim.steps=30000"],
                   1: ["optim.steps=15000", "data.window=6"],
                   2: ["optim.steps=20000", "memory.capacity=48"]},
    },
}
VARIANTS = {
    "nativemem": {},
    "no-stage1": {"skip_stage1": True},
    "unfrozen-vla": {1: ["stage.train_vla=true"]},
    "sparse-0.5hz": {1: ["memory.update_every=40"], 2: ["memory.update_every=40"]},
    "short-2s": {"horizon_s": 2}, "short-4s": {"horizon_s": 4}, "short-6s": {"horizon_s": 6},
}


def test_presets_load_to_the_overrides_they_had_in_python():
    assert preset_names() == sorted([*PRESETS, "base-cpu"])  # base-cpu came after, as a file
    for name, preset in PRESETS.items():
        assert load_preset(name) == preset, name
    assert load_variants() == VARIANTS


def test_the_base_preset_mixes_all_nine_tasks():
    from nativemem_rl.envs import MEMORY_TASKS, STANDARD_TASKS

    base = load_preset("base-cpu")
    assert sorted(base["tasks"]) == sorted([*MEMORY_TASKS, *STANDARD_TASKS])
    assert base["collect"]["expert_labels"] and "data.target=expert" in base["common"]


def test_the_base_tokenizer_trains_on_the_five_memory_tasks_without_grocery_checkout(tmp_path):
    from nativemem_rl.envs import MEMORY_TASKS
    from nativemem_rl.eval.pipeline import stage_config

    s1, _ = stage_config(1, "base-cpu", tmp_path)
    seen = [t for t in load_preset("base-cpu")["tasks"] if t not in s1.data.exclude_tasks]
    assert sorted(seen) == sorted(t for t in MEMORY_TASKS if t != "GroceryCheckout-v1") and len(seen) == 5


def test_the_files_are_the_checkout_copy():
    """One copy of each file: the checkout's configs/, which the package data maps (no nativemem_rl/configs/)."""
    assert config_file("presets/tiny.yaml") == ROOT / "configs" / "presets" / "tiny.yaml"
    assert config_file("train/stage0.yaml") == ROOT / "configs" / "train" / "stage0.yaml"
    assert not (ROOT / "nativemem_rl" / "configs").exists()


def test_stage_configs_apply_the_preset_and_variant(tmp_path):
    from nativemem_rl.eval.pipeline import stage_config

    cfg, _ = stage_config(0, "tiny", tmp_path)
    assert (cfg.model.width, cfg.optim.steps, cfg.data.batch_size, cfg.memory.update_every) == (32, 40, 8, 4)
    cfg, _ = stage_config(2, "cpu-small", tmp_path, variant="sparse-0.5hz")
    assert (cfg.optim.steps, cfg.memory.capacity, cfg.memory.update_every) == (1500, 16, 40)
    assert cfg.run.out == str(tmp_path / "variants" / "sparse-0.5hz" / "stage2")
    with pytest.raises(ValueError, match="--variant must be one of"):
        stage_config(1, "tiny", tmp_path, variant="no-such-variant")
    with pytest.raises(ValueError, match=r"--preset must be one of \['base-cpu', 'cpu-small', 'full', 'tiny'\]"):
        load_preset("huge")


def test_a_stage_override_applies_to_its_stage_only(tmp_path):
    from nativemem_rl.eval.pipeline import stage_config

    given = ["0:optim.steps=18000", "0:stage.init=models/base", "run.threads=1"]
    s0, _ = stage_config(0, "base-cpu", tmp_path, given)
    s1, _ = stage_config(1, "base-cpu", tmp_path, given)
    assert (s0.optim.steps, s0.stage.init, s0.run.threads) == (18000, "models/base", 1)
    assert (s1.optim.steps, s1.stage.init, s1.run.threads) == (3000, str(tmp_path / "stage0" / "model"), 1)
    for bad in ("3:optim.steps=1", "0:optim.steps"):
        with pytest.raises(ValueError, match=f"override {bad!r}: a stage override is N:key=value"):
            stage_config(0, "base-cpu", tmp_path, [bad])


def test_a_missing_config_file_is_an_error_naming_it(tmp_path, monkeypatch):
    from nativemem_rl.eval.pipeline import stage_config

    (tmp_path / "configs" / "presets").mkdir(parents=True)
    for name in ("presets/tiny.yaml", "variants.yaml"):
        (tmp_path / "configs" / name).write_text(config_file(name).read_text())
    monkeypatch.setattr(config_files, "roots", lambda: [tmp_path / "configs"])  # an install without train/
    with pytest.raises(FileNotFoundError, match=r"configs/train/stage0\.yaml not found .*" + str(tmp_path)):
        stage_config(0, "tiny", tmp_path / "run")
    (tmp_path / "configs" / "variants.yaml").unlink()
    with pytest.raises(FileNotFoundError, match=r"configs/variants\.yaml"):
        load_variants()
    monkeypatch.setattr(config_files, "roots", lambda: [tmp_path / "nothing"])
    with pytest.raises(FileNotFoundError, match=r"configs/presets/\*\.yaml"):
        load_preset("tiny")


def test_the_cli_reports_a_missing_config_in_one_line(tmp_path, monkeypatch, capsys):
    from nativemem_rl.cli import main

    (tmp_path / "configs" / "presets").mkdir(parents=True)
    (tmp_path / "configs" / "presets" / "tiny.yaml").write_text(config_file("presets/tiny.yaml").read_text())
    monkeypatch.setattr(config_files, "roots", lambda: [tmp_path / "configs"])  # no variants.yaml there
    code = main(["pipeline", "--task", "PutBackBlock-v1", "--preset", "tiny", "--out", str(tmp_path / "run"),
                 "--no-progress"])
    assert code == 2
    assert "configs/variants.yaml not found" in capsys.readouterr().err
