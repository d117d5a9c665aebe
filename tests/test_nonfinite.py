"""Non-finite training steps: a NaN batch is dropped before the optimizer sees it, the run stops after
optim.max_nonfinite_steps of them naming the step, the loss terms and the dataset rows, the checkpoint
before stays as it was and the run resumes from it to the losses of an undisturbed run. Also: the
TensorBoard event file next to the CSV logs."""

from pathlib import Path

import pytest
import torch

import nativemem_rl.train.trainer as training
from nativemem_rl.model.checkpoint import read_tensors, weights_hash
from nativemem_rl.train.checkpointing import latest_checkpoint
from nativemem_rl.train.config import load_train_config
from nativemem_rl.train.stepper import NonFiniteTrainingError
from nativemem_rl.train.trainer import train
from test_ddp import synthetic_cache
from tiny_models import TINY_MODEL, one_thread  # noqa: F401  (module fixture)

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("nonfinite")
    (root / "demos").mkdir()
    return synthetic_cache(root, swap=False)


def config(cache, out, *extra):
    cfg, _ = load_train_config(CONFIGS / "stage0.yaml", [
        *TINY_MODEL, f"data.cache={cache}", "data.batch_size=8", "optim.warmup_steps=2", "optim.lr=3e-3",
        "optim.steps=10", "run.checkpoint_every=4", "run.log_every=1", "run.threads=1", "run.progress=false",
        "optim.max_nonfinite_steps=2", "run.eval_every=1", f"run.out={out}", *extra])
    return cfg


def hashes():
    seen = {}
    return seen, lambda policy, tokenizer, step: seen.setdefault(step, weights_hash(policy)) and {}


@pytest.mark.timeout(300)
def test_nan_steps_are_dropped_then_stop_the_run_naming_step_terms_rows_and_resume_works(cache, tmp_path,
                                                                                          monkeypatch):
    whole_seen, evaluate = hashes()
    whole = train(config(cache, tmp_path / "whole"), evaluate=evaluate)

    poisoned_rows, calls = {}, []
    original = training.loss_batch

    def poisoned(data, rows, **kwargs):
        batch = original(data, rows, **kwargs)
        calls.append(1)
        if len(calls) in (6, 7):  # the inputs of steps 6 and 7 hold a NaN
            batch.get(("observation", "state"))[0, 0] = float("nan")
            poisoned_rows[len(calls)] = rows.get("index").tolist()
        return batch

    monkeypatch.setattr(training, "loss_batch", poisoned)
    seen, evaluate = hashes()
    with pytest.raises(NonFiniteTrainingError) as err:
        train(config(cache, tmp_path / "nan"), evaluate=evaluate)
    message = str(err.value)
    assert message.startswith("step 7: ") and "loss_action" in message and "max_nonfinite_steps=2" in message
    assert f"dataset rows {poisoned_rows[7]}" in message and "[6, 7]" in message
    # step 5 trained, step 6 changed nothing (its weights are those of step 5), step 7 stopped the run
    assert seen[5] == whole_seen[5] and seen[4] != seen[5]
    assert seen[6] == seen[5] and sorted(seen) == [1, 2, 3, 4, 5, 6]
    # the checkpoint of step 4 is the one of the undisturbed run, and nothing later was written
    assert latest_checkpoint(tmp_path / "nan").name == "step_0000004"
    assert not (tmp_path / "nan" / "checkpoints" / "step_0000008").exists()
    assert not (tmp_path / "nan" / "model").exists()
    for name in ("model.safetensors",):
        ours = read_tensors(tmp_path / "nan" / "checkpoints" / "step_0000004" / name)
        theirs = read_tensors(tmp_path / "whole" / "checkpoints" / "step_0000004" / name)
        assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)

    monkeypatch.setattr(training, "loss_batch", original)
    resumed = train(config(cache, tmp_path / "nan"))
    assert resumed["resumed_from"].endswith("step_0000004")
    assert resumed["losses"] == whole["losses"]  # bit-identical, as if the NaN steps had never been


@pytest.mark.timeout(300)
def test_train_logs_the_loss_to_tensorboard_next_to_the_csv(cache, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    result = train(config(cache, tmp_path / "tb", "optim.steps=4", "run.eval_every=0"))
    events = list(Path(result["tensorboard"]).rglob("events.out.tfevents.*"))
    assert events and Path(result["tensorboard"]).is_relative_to(tmp_path / "tb" / "logs" / "tensorboard")
    accumulator = EventAccumulator(str(events[0].parent))
    accumulator.Reload()
    scalars = accumulator.Scalars("loss_action")
    assert [s.step for s in scalars] == [1, 2, 3, 4]
    assert [pytest.approx(s.value) for s in scalars] == [v for _, v in result["losses"]]
    assert (Path(result["logs"]) / "loss_action.csv").is_file()


@pytest.mark.timeout(300)
def test_a_version_1_trainer_state_still_resumes_exactly(cache, tmp_path):
    """Checkpoints written before the Trainer's state went through Trainer.state_dict() resume as before."""
    from nativemem_rl.train.checkpointing import STATE_FILE

    whole = train(config(cache, tmp_path / "whole", "run.eval_every=0"))
    train(config(cache, tmp_path / "old", "run.eval_every=0"), stop_after=6)
    folder = latest_checkpoint(tmp_path / "old")
    state = torch.load(folder / STATE_FILE, weights_only=True)
    t, mine = state["trainer"], state["ranks"][0]
    torch.save({"version": 1, "step": state["step"], "optimizer": t["optimizer"], "scheduler": t["scheduler"],
                "torch_rng": mine["torch_rng"], "sampler_rng": mine["sampler"]["rng"],
                "sampler_priority": mine["sampler"]["priority"], "last_log": t["state"]["_last_log"],
                "losses": t["log"]["losses"]}, folder / STATE_FILE)
    resumed = train(config(cache, tmp_path / "old", "run.eval_every=0"))
    assert resumed["resumed_from"] == str(folder) and resumed["losses"] == whole["losses"]
