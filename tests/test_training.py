"""Stage 0/1/2 training on real (tiny) episodes: CLI runs, checkpoints and logs, exact resume, the token
cache's tokenizer tag, config errors, and the tiny pipeline end to end."""

import contextlib
import io
import json
import shutil
from pathlib import Path

import pytest
import torch

from nativemem_rl.cli import main
from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache
from nativemem_rl.model.checkpoint import load_checkpoint, read_meta, read_tensors, save_checkpoint, weights_hash
from nativemem_rl.train.checkpointing import completed_model, latest_checkpoint, load_trainer_state
from nativemem_rl.train.config import load_train_config
from nativemem_rl.train.hooks import lr_factor
from nativemem_rl.train.token_cache import TokenCacheError, write_token_cache
from nativemem_rl.train.trainer import train
from tiny_models import TINY_MODEL, one_thread  # noqa: F401  (module fixture)

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"
FAST = ["data.batch_size=8", "optim.warmup_steps=5", "optim.lr=3e-3", "run.log_every=5", "run.threads=1",
        "run.progress=false"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """Two real PutBackBlock episodes at 32x32, as a dataset cache."""
    root = tmp_path_factory.mktemp("demos")
    result = collect(CollectConfig(task="PutBackBlock-v1", episodes=2, out=str(root / "demos"), obs_mode="rgb",
                                   image_size=32, workers=1, progress=False))
    assert result.successes == 2
    build_cache(root / "demos", root / "cache")
    return root / "cache"


def mean(values):
    return sum(values) / len(values)


@pytest.fixture(scope="module")
def stages(cache, tmp_path_factory):
    """stage 0 -> stage 1 -> cache-tokens -> stage 2 through the CLI; the results of each."""
    root = tmp_path_factory.mktemp("stages")
    results = {}
    common = [f"data.cache={cache}", *FAST]
    argv = {0: ["--config", str(CONFIGS / "stage0.yaml"), *TINY_MODEL, *common, f"run.out={root / 's0'}",
                "optim.steps=60", "run.checkpoint_every=30"],
            1: ["--config", str(CONFIGS / "stage1.yaml"), *common, f"run.out={root / 's1'}", "optim.steps=60",
                f"stage.init={root / 's0' / 'model'}", "data.window=2", "run.checkpoint_every=30"],
            2: ["--config", str(CONFIGS / "stage2.yaml"), *common, f"run.out={root / 's2'}", "optim.steps=100",
                f"stage.init={root / 's1' / 'model'}", "memory.capacity=6", "run.checkpoint_every=50"]}
    for stage in (0, 1, 2):
        if stage == 2:
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                assert main(["cache-tokens", "--tokenizer", str(root / "s1" / "model"), "--data", str(cache),
                             "--no-progress"]) == 0
            results["cache"] = json.loads(out.getvalue().strip().splitlines()[-1])
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["train", *argv[stage]]) == 0
        results[stage] = json.loads(out.getvalue().strip().splitlines()[-1])
    results["root"] = root
    return results


def test_a_checkpoint_continued_on_instructions_it_never_read_learns_their_words(stages, cache, tmp_path, capfd):
    from nativemem_rl.model.language import PAD, UNK, Vocabulary, words
    from nativemem_rl.model.policy import NativeMemPolicy

    trained, _, _ = load_checkpoint(stages[0]["model"])
    wordless = tmp_path / "wordless"  # the same model knowing no word: as a base meets a task it was not trained on
    save_checkpoint(wordless, NativeMemPolicy(trained.config, Vocabulary([PAD, UNK])))
    assert main(["train", "--config", str(CONFIGS / "stage0.yaml"), f"data.cache={cache}", *FAST,
                 *TINY_MODEL, "optim.steps=2", f"stage.init={wordless}", f"run.out={tmp_path / 'continued'}"]) == 0
    known = sorted({w for text in EpisodeDataset(cache).instructions for w in words(text)})
    assert f"[train] stage.init {wordless}: {len(known)} instruction words new to it" in capfd.readouterr().out
    continued, _, _ = load_checkpoint(tmp_path / "continued" / "model")
    assert continued.vocabulary.tokens == [PAD, UNK, *known] == trained.vocabulary.tokens


def test_stages_write_checkpoints_and_logs_and_losses_fall(stages, cache):
    for stage in (0, 1, 2):
        r = stages[stage]
        assert r["steps"] == r["total_steps"]
        model = Path(r["model"])
        meta = read_meta(model)
        assert meta["extra"]["complete"] and meta["extra"]["train_config"]["stage"]["stage"] == stage
        assert (model / "model.safetensors").is_file() and (model / "vocabulary.json").is_file()
        assert len(r["checkpoints"]) == 2 and all((Path(c) / "trainer_state.pt").is_file() for c in r["checkpoints"])
        rows = [line.split(",") for line in (Path(r["logs"]) / "loss_action.csv").read_text().splitlines()]
        steps = [int(s) for s, _ in rows]
        assert steps == list(range(5, r["total_steps"] + 1, 5))
        losses = [float(v) for _, v in rows]
        assert mean(losses[-5:]) < mean(losses[:5]), (stage, losses)  # 5 logged windows of 5 batches each
    # the stages hand over the right parts
    _, tok1, meta1 = load_checkpoint(stages[1]["model"])
    _, tok2, meta2 = load_checkpoint(stages[2]["model"])
    assert tok1 is not None and weights_hash(tok1) == weights_hash(tok2) == stages["cache"]["tokenizer_hash"]
    assert meta2["extra"]["tokenizer_hash"] == stages["cache"]["tokenizer_hash"]
    assert Path(stages["cache"]["path"]).parent == cache
    assert stages["cache"]["rows"] == len(EpisodeDataset(cache))


def test_resume_continues_with_identical_losses(cache, tmp_path):
    def config(out):
        cfg, _ = load_train_config(CONFIGS / "stage0.yaml", [*TINY_MODEL, f"data.cache={cache}", *FAST,
                                                              f"run.out={out}", "optim.steps=10",
                                                              "run.checkpoint_every=4", "run.log_every=2"])
        return cfg

    whole = train(config(tmp_path / "whole"))["losses"]
    killed = train(config(tmp_path / "killed"), stop_after=6)["losses"]  # steps 5 and 6 are lost with the kill
    assert killed == whole[:6]
    assert latest_checkpoint(tmp_path / "killed").name == "step_0000004"
    state = load_trainer_state(latest_checkpoint(tmp_path / "killed"))
    assert state["step"] == 4
    # the training time goes on from the checkpoint's: a known one written into it is carried over
    killed_config = latest_checkpoint(tmp_path / "killed") / "config.json"
    meta = json.loads(killed_config.read_text())
    assert meta["extra"]["train_seconds"] > 0 and meta["extra"]["train_cpu_seconds"] > 0
    meta["extra"].update(train_seconds=1e4, train_cpu_seconds=2e4)
    killed_config.write_text(json.dumps(meta))
    resumed = train(config(tmp_path / "killed"))
    extra = read_meta(tmp_path / "killed" / "model")["extra"]
    assert 1e4 < extra["train_seconds"] < 1e4 + resumed["seconds"] + 1
    assert 2e4 < extra["train_cpu_seconds"] < 2e4 + resumed["seconds"] + 1  # one thread
    assert resumed["resumed_from"].endswith("step_0000004") and resumed["steps_this_run"] == 6
    assert resumed["losses"] == whole  # bit-identical, not approximately
    csv = (tmp_path / "killed" / "logs" / "stage0" / "scalars" / "loss_action.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in csv] == [2, 4, 6, 8, 10]
    # a finished run is not trained again; a changed config does not resume silently
    assert completed_model(tmp_path / "killed")
    changed = config(tmp_path / "killed")
    changed.optim.lr = 1e-4
    with pytest.raises(ValueError, match="optim.lr"):
        train(changed)


def test_stage2_refuses_a_cache_made_by_another_tokenizer(stages, cache, tmp_path, capfd):
    policy, tokenizer, meta = load_checkpoint(stages[1]["model"])
    with torch.no_grad():
        tokenizer.query.add_(0.01)
    other = save_checkpoint(tmp_path / "other_stage1", policy, tokenizer, extra=meta["extra"])
    own, theirs = weights_hash(tokenizer), stages["cache"]["tokenizer_hash"]
    argv = ["train", "--config", str(CONFIGS / "stage2.yaml"), f"data.cache={cache}", *FAST, "optim.steps=2",
            f"run.out={tmp_path / 's2'}", f"stage.init={other}", f"stage.token_cache={stages['cache']['path']}"]
    assert main(argv) == 2
    err = capfd.readouterr().err
    assert own in err and theirs in err and err.count("\n") == 1
    # without an explicit file stage 2 looks for this tokenizer's own cache, and says how to make it
    assert main(argv[:-1]) == 2
    assert "cache-tokens" in capfd.readouterr().err
    made = write_token_cache(other, cache)
    assert made["computed"] and made["tokenizer_hash"] == own and made["path"] != stages["cache"]["path"]
    cfg, _ = load_train_config(CONFIGS / "stage2.yaml", [f"data.cache={cache}", *FAST, "optim.steps=2",
                                                         f"run.out={tmp_path / 's2b'}", f"stage.init={other}"])
    assert train(cfg)["tokenizer_hash"] == own
    with pytest.raises(TokenCacheError, match=own):
        cfg.stage.token_cache = stages["cache"]["path"]
        cfg.run.out = str(tmp_path / "s2c")
        train(cfg)


@pytest.mark.parametrize("override, message", [
    ("optim.lrr=1", "optim.lrr"),
    ("optim.lr=fast", "optim.lr: expected a number"),
    ("data.batch_size=2.5", "data.batch_size: expected an integer"),
    ("model.views=[image, side]", "views"),
    ("model.width=33", "width"),
    ("trainer.steps=3", "unknown section"),
    ("optim=3", "section.field"),
    ("steps", "section.key=value"),
    ("data.batch_size=0", "data.batch_size must be >= 1"),
    ("optim.ema_decay=1", "optim.ema_decay must be in [0, 1)"),
])
def test_config_errors_name_the_key(override, message, capfd):
    assert main(["train", "--config", str(CONFIGS / "stage0.yaml"), override]) == 2
    err = capfd.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_config_file_errors_and_stage1_model_mismatch(stages, cache, tmp_path, capfd):
    bad = tmp_path / "bad.yaml"
    bad.write_text("stage: {stage: 0}\noptim: {steps: 10, momentum: 0.9}\n")
    assert main(["train", "--config", str(bad)]) == 2
    err = capfd.readouterr().err
    assert "bad.yaml" in err and "optim.momentum" in err
    assert main(["train", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "does not exist" in capfd.readouterr().err
    assert main(["train", "--config", str(CONFIGS / "stage1.yaml"), f"data.cache={cache}", *FAST,
                 f"stage.init={stages[0]['model']}", f"run.out={tmp_path / 's1'}", "model.width=64"]) == 2
    assert "model.width" in capfd.readouterr().err
    # stage 0 continues a memory-free checkpoint only (DAgger's baseline chain); a tokenizer would be dropped
    assert main(["train", "--config", str(CONFIGS / "stage0.yaml"), f"data.cache={cache}", *FAST,
                 f"stage.init={stages[1]['model']}", f"run.out={tmp_path / 's0'}"]) == 2
    assert "holds a memory tokenizer; stage 0 continues" in capfd.readouterr().err
    resolved = read_meta(stages[1]["model"])["extra"]["train_config"]
    assert resolved["model"]["width"] == 32 and resolved["data"]["window"] == 2  # the checkpoint's model, resolved


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    f = [lr_factor(s, warmup=4, total=20, min_ratio=0.1) for s in range(21)]
    assert f[:4] == [0.25, 0.5, 0.75, 1.0] and f[4] == 1.0
    assert all(a >= b for a, b in zip(f[4:], f[5:])) and f[20] == pytest.approx(0.1)


def test_tiny_pipeline_end_to_end_then_skips_everything(tiny_run, tmp_path, capfd):
    """The session's tiny pipeline (``tiny_run``, tests/conftest.py) ran every step; ``nativemem pipeline`` again on
    its folder prints the report it writes and skips everything (on a copy: the session's folder stays as it is)."""
    report = json.loads((tiny_run / "pipeline.json").read_text())
    assert [s["step"] for s in report["steps"]] == ["collect", "dataset", "stage0", "stage1", "cache-tokens",
                                                    "stage2"]
    assert not any(s["skipped"] for s in report["steps"])
    for stage in (0, 1, 2):
        assert completed_model(tiny_run / f"stage{stage}")
    assert (tiny_run / "pipeline.md").is_file()
    out = tmp_path / "pipe"
    shutil.copytree(tiny_run, out)
    capfd.readouterr()
    assert main(["pipeline", "--task", "PutBackBlock-v1", "--preset", "tiny", "--out", str(out), "--no-progress"]) == 0
    again = json.loads(capfd.readouterr().out.strip().splitlines()[-1])
    assert [s["step"] for s in again["steps"]] == [s["step"] for s in report["steps"]]
    assert all(s["skipped"] for s in again["steps"]) and json.loads((out / "pipeline.json").read_text()) == again


def test_the_pipeline_renders_demonstrations_at_the_stage0_image_size(tmp_path):
    from nativemem_rl.config_files import load_preset
    from nativemem_rl.eval.pipeline import collect_settings, run_pipeline

    PRESETS = {name: load_preset(name) for name in ("cpu-small", "full")}

    assert collect_settings("cpu-small", tmp_path, []) == PRESETS["cpu-small"]["collect"]
    bigger = collect_settings("cpu-small", tmp_path, ["model.image_size=128", "model.patch_size=32"])
    assert bigger == {**PRESETS["cpu-small"]["collect"], "image_size": 128}
    assert collect_settings("tiny", tmp_path, [])["image_size"] == 32
    assert collect_settings("cpu-small", tmp_path, [], episodes=256) == {**PRESETS["cpu-small"]["collect"],
                                                                          "episodes": 256}
    # the full preset collects more where a task needs them; an explicit count still wins
    assert collect_settings("full", tmp_path, [], task="ClickButtons-v1")["episodes"] == 1024
    assert collect_settings("full", tmp_path, [], task="PutBackBlock-v1")["episodes"] == PRESETS["full"]["collect"][
        "episodes"]
    assert collect_settings("full", tmp_path, [], episodes=8, task="ClickButtons-v1")["episodes"] == 8
    with pytest.raises(ValueError, match=r"episodes=0 \(must be >= 1\)"):
        run_pipeline("PutBackBlock-v1", "tiny", tmp_path / "run", progress=False, episodes=0)
    assert not (tmp_path / "run" / "demos").exists()


def test_prioritized_sampling_prefers_high_loss_rows_and_resumes_exactly(cache, tmp_path):
    from nativemem_rl.collectors.dataset import step_buffer

    buffer = step_buffer(EpisodeDataset(cache), batch_size=40, update_every=4, capacity=4, prioritized=0.5)
    sampler = buffer.sampler
    assert sampler.prioritized == 20
    every_row = sampler.rows
    buffer.update_priority(every_row, torch.full((len(every_row),), 0.01))
    hard = every_row[:5]
    buffer.update_priority(hard, torch.full((5,), 10.0))
    drawn = torch.cat([buffer.sample()["index"][:20] for _ in range(10)])
    assert torch.isin(drawn, hard).float().mean() > 0.9      # the prioritized half is the high-loss rows
    # a real run with prioritized rows, random shifts and state dropout resumes bit-identically
    def config(out):
        cfg, _ = load_train_config(CONFIGS / "stage0.yaml", [*TINY_MODEL, f"data.cache={cache}", *FAST,
                                                              f"run.out={out}", "optim.steps=8", "run.checkpoint_every=4",
                                                              "run.log_every=2", "data.prioritized=0.5",
                                                              "data.shift=2", "data.state_dropout=0.3"])
        return cfg

    whole = train(config(tmp_path / "whole"))["losses"]
    train(config(tmp_path / "killed"), stop_after=6)
    assert train(config(tmp_path / "killed"))["losses"] == whole


def test_the_trainer_samples_from_the_step_buffer_replay_buffer_and_its_sampler_state_resumes_it(
        cache, tmp_path, monkeypatch):
    """Training draws its rows from a TorchRL replay buffer: ``step_buffer`` (a ``TensorDictReplayBuffer``
    over the cache's ``TensorStorage`` with a ``Sampler`` subclass) built from the run's config draws the
    trainer's first batch, and the sampler's checkpointed ``state_dict`` makes a fresh buffer draw the
    trainer's next batch."""
    from torchrl.data import ReplayBuffer, TensorStorage
    from torchrl.data.replay_buffers.samplers import Sampler

    import nativemem_rl.train.trainer as trainer_module
    from nativemem_rl.collectors.dataset import step_buffer

    built, drawn = [], []
    real = trainer_module.training_buffer

    def recording(*args, **kwargs):  # the trainer's buffer, each batch it samples kept
        buffer = real(*args, **kwargs)
        sample = buffer.sample

        def sample_and_keep(*a, **k):
            rows = sample(*a, **k)
            drawn.append(rows.clone())
            return rows

        buffer.sample = sample_and_keep
        built.append(buffer)
        return buffer

    monkeypatch.setattr(trainer_module, "training_buffer", recording)
    cfg, _ = load_train_config(CONFIGS / "stage0.yaml", [*TINY_MODEL, f"data.cache={cache}", *FAST,
                                                          f"run.out={tmp_path / 'run'}", "optim.steps=4",
                                                          "run.checkpoint_every=4", "data.prioritized=0.5"])
    result = train(cfg)
    assert result["steps"] == 4
    (buffer,) = built
    assert isinstance(buffer, ReplayBuffer) and isinstance(buffer.sampler, Sampler)
    assert isinstance(buffer.storage, TensorStorage) and len(drawn) == 4
    keys = ["index", ("history", "index"), ("history", "mask"), "action", "step", "episode"]
    # the README's buffer, built from the same config, is the trainer's: the same first batch
    dataset = EpisodeDataset(cache)
    by_hand = step_buffer(dataset, batch_size=cfg.data.batch_size, schedule=cfg.memory, capacity=1,
                          prioritized=cfg.data.prioritized, seed=cfg.run.seed)
    first = by_hand.sample()
    assert all(torch.equal(first.get(k), drawn[0].get(k)) for k in keys)
    assert torch.equal(first["action"], dataset.data["action"][first["index"]])
    # the checkpoint holds the sampler's state (generator and priorities): a fresh buffer resumes the draws
    saved = load_trainer_state(latest_checkpoint(tmp_path / "run"))["ranks"][0]["sampler"]
    assert torch.equal(saved["priority"], buffer.sampler.state_dict()["priority"])
    resumed = step_buffer(dataset, batch_size=cfg.data.batch_size, schedule=cfg.memory, capacity=1,
                          prioritized=cfg.data.prioritized, seed=cfg.run.seed)
    resumed.sampler.load_state_dict(saved)
    state = buffer.sampler.state_dict()
    following = buffer.sample()
    again = resumed.sample()
    assert all(torch.equal(again.get(k), following.get(k)) for k in keys)
    buffer.sampler.load_state_dict(state)  # and the same buffer, set back, draws it again
    again = buffer.sample()
    assert all(torch.equal(again.get(k), following.get(k)) for k in keys)


def test_the_weight_average_is_the_ema_of_every_step_evaluated_saved_and_resumed_exactly(stages, cache, tmp_path):
    """Stage 2 with optim.ema_decay: out/model holds the EMA of the raw weights of every step (each step's raw
    weights are kept as a checkpoint here), the periodic evaluation gets that average, the frozen tokenizer
    keeps its hash, and a killed run resumes to the same average bit for bit."""
    decay, steps = 0.7, 6

    def config(out, every):
        cfg, _ = load_train_config(CONFIGS / "stage2.yaml", [f"data.cache={cache}", *FAST, f"run.out={out}",
                                                              f"stage.init={stages[1]['model']}", "memory.capacity=6",
                                                              f"optim.steps={steps}", f"optim.ema_decay={decay}",
                                                              f"run.checkpoint_every={every}", "run.log_every=2",
                                                              "run.keep_checkpoints=10", "run.eval_every=3"])
        return cfg

    seen = {}

    def evaluate(policy, tokenizer, step):
        seen[step] = {k: v.clone() for k, v in policy.state_dict().items()}
        return {"steps_seen": step}

    whole = train(config(tmp_path / "whole", 1), evaluate=evaluate)
    assert whole["ema_decay"] == decay and len(whole["checkpoints"]) == steps
    raw = [read_tensors(Path(c) / "model.safetensors") for c in whole["checkpoints"]]
    model = read_tensors(tmp_path / "whole" / "model" / "model.safetensors")
    expected = dict(raw[0])
    for step in raw[1:]:
        expected = {k: v + (1 - decay) * (step[k] - v) for k, v in expected.items()}
    policy_keys = [k for k in model if k.startswith("policy.")]
    trained = [k for k in policy_keys if not torch.equal(raw[0][k], raw[-1][k])]
    assert trained, "no weight changed in training"
    for key in trained:
        assert torch.allclose(model[key], expected[key], atol=1e-6), key
        assert not torch.equal(model[key], raw[-1][key]), key  # the average, not the last raw weights
    meta = read_meta(tmp_path / "whole" / "model")["extra"]
    assert meta["weights"] == "ema" and meta["ema_decay"] == decay
    assert read_meta(whole["checkpoints"][-1])["extra"]["weights"] == "raw"
    _, tokenizer, _ = load_checkpoint(tmp_path / "whole" / "model")
    assert weights_hash(tokenizer) == stages["cache"]["tokenizer_hash"]  # frozen: not averaged away
    # the evaluation at the last step saw the saved average (its policy.state_dict keys lack the prefix)
    assert sorted(seen) == [3, 6]
    assert all(torch.equal(seen[6][k[len("policy."):]], model[k]) for k in trained)
    # killed after step 5 with a checkpoint at 4: the average's state comes back with the optimizer's
    train(config(tmp_path / "killed", 4), stop_after=5)
    resumed = train(config(tmp_path / "killed", 4))
    assert resumed["resumed_from"].endswith("step_0000004")
    again = read_tensors(tmp_path / "killed" / "model" / "model.safetensors")
    assert all(torch.equal(again[k], model[k]) for k in model)
