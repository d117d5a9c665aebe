"""Training configuration: one dataclass per concern, YAML maps onto them 1:1.

``configs/train/stage{0,1,2}.yaml`` has the sections ``model`` (``NativeMemConfig``),
``data`` (``DataConfig``), ``memory`` (``MemorySchedule``: capacity, update_every, pin_first,
image_keys), ``optim`` (``OptimConfig``), ``stage`` (``StageConfig``) and ``run`` (``RunConfig``). ``load_train_config(path, ["optim.lr=1e-4", ...])``
applies ``key=value`` overrides (dotted keys, values parsed as YAML scalars);
an unknown key or a value of the wrong type is an error naming the dotted key.
For stages 1 and 2 (and stage 0 when it is set) the model comes from the ``stage.init`` checkpoint; a
``model`` section that disagrees with it is an error (see ``training``).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ..collectors.yaml_errors import read_yaml_file, yaml_problem
from ..memory.schedule import MemorySchedule, renamed_key_error
from ..model.config import NativeMemConfig, from_dict

STAGES = (0, 1, 2)


@dataclass
class DataConfig:
    cache: str = ""                       # dataset cache folder (`nativemem dataset build` output)
    exclude_tasks: tuple[str, ...] = ()   # tasks never sampled (stage 1 holds out GroceryCheckout)
    batch_size: int = 32
    window: int = 4                       # stage 1: recent frames besides the first and the current one
    target: str = "action"                # action chunks to imitate: "action" (executed) or "expert"
                                          # (the expert label of each visited state: DART / DAgger data)
    shift: int = 0                        # stages 0 and 2: random-shift augmentation of the current views,
                                          # up to this many pixels (DrQ); 0 = none
    prioritized: float = 0.0              # fraction of each batch drawn by each row's last loss (prioritized
                                          # replay; see collectors.dataset.HistorySampler), the rest uniformly
    state_dropout: float = 0.0            # stages 0 and 2: fraction of samples whose proprioceptive state is
                                          # zeroed, so the action cannot be read off the arm's pose alone


@dataclass
class OptimConfig:
    steps: int = 1000                     # optimizer steps of the stage
    lr: float = 3e-4                      # peak learning rate (AdamW)
    weight_decay: float = 0.01
    warmup_steps: int = 50                # linear warm-up from 0 to lr ...
    min_lr_ratio: float = 0.1             # ... then cosine decay to lr * min_lr_ratio at `steps`
    clip_norm: float = 1.0                # global gradient-norm clip (<= 0: no clipping)
    ema_decay: float = 0.0                # > 0: keep an exponential moving average of the weights, updated
                                          # after every step from the first step's weights (horizon about
                                          # 1 / (1 - ema_decay) steps); out/model and the periodic evaluation
                                          # use it, the step checkpoints keep the raw weights; 0 = off
    max_nonfinite_steps: int = 10         # a step whose loss or gradient is NaN/inf is dropped (no weight or
                                          # optimizer change); the run stops with an error at this many


@dataclass
class StageConfig:
    stage: int = 0                        # 0: single-frame VLA; 1: memory tokenizer; 2: fine-tune with memory
    init: str = ""                        # checkpoint to start from (stage 1: stage 0's, stage 2: stage 1's;
                                          # stage 0: optional, continues a stage 0 checkpoint, as DAgger does)
    train_vision: bool = True             # stages 0 and 2: also train the VLA's vision encoder
    token_cache: str = ""                 # stage 2: q̂ cache file; "" = the one of init's tokenizer in data.cache
    train_vla: bool = False               # stage 1 ablation: also train the VLA (the paper freezes it)
    scene_weight: float = 0.0             # stages 0 and 2: weight of the scene read-out loss (the vision
                                          # encoder learns where things are from the ("label", "scene")
                                          # labels, as a pretrained VLA is co-trained on localisation);
                                          # stage 0 sizes model.scene_dim from the data; 0 = off
    progress_weight: float = 0.0          # stages 1 and 2: weight of the progress read-out loss (cross-entropy
                                          # of the task stage reached so far, read from the backbone's memory
                                          # tokens: memory learns to carry the task's progress); stage 1 adds
                                          # the head (model.progress_classes from the data); 0 = off
    grounding_weight: float = 0.0         # stages 0 and 2: weight of the grounding read-out loss (each row of a
                                          # task naming its objects also reads one object's xy off the words
                                          # of a phrase naming it: train.grounding); adds the head; 0 = off
    recall_weight: float = 0.0            # stage 2: weight of the recall read-out loss (the backbone's memory
                                          # tokens read out where the object the memory must name is now:
                                          # train.recall); adds the head; 0 = off


@dataclass
class RunConfig:
    out: str = "runs/train"               # run folder: checkpoints/, logs/, result.json
    seed: int = 0
    threads: int = 1                      # torch CPU threads (1 is fastest for tiny models on a loaded machine)
    checkpoint_every: int = 100           # optimizer steps between checkpoints (the last step always saves)
    keep_checkpoints: int = 3             # most recent checkpoints kept
    log_every: int = 10                   # optimizer steps between logged scalars
    eval_every: int = 0                   # optimizer steps between calls of the evaluation hook (0: never)
    resume: bool = True                   # continue from the newest checkpoint in out/checkpoints
    progress: bool = True                 # tqdm progress bar with loss and steps/s
    tensorboard: bool = True              # also log to TensorBoard when it is installed
    device: str = "auto"                  # "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...


@dataclass
class TrainConfig:
    model: NativeMemConfig = field(default_factory=NativeMemConfig)
    data: DataConfig = field(default_factory=DataConfig)
    memory: MemorySchedule = field(default_factory=MemorySchedule)  # stage 1 reads update_every, stage 2 all
    optim: OptimConfig = field(default_factory=OptimConfig)
    stage: StageConfig = field(default_factory=StageConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self):
        problems = []
        if self.stage.stage not in STAGES:
            problems.append(f"stage.stage must be one of {STAGES}, got {self.stage.stage}")
        if self.stage.stage in (1, 2) and not self.stage.init:
            problems.append(f"stage.init: stage {self.stage.stage} starts from a checkpoint of stage "
                            f"{self.stage.stage - 1}")
        for key, value in [("data.batch_size", self.data.batch_size), ("optim.steps", self.optim.steps),
                           ("run.checkpoint_every", self.run.checkpoint_every), ("run.log_every", self.run.log_every),
                           ("run.threads", self.run.threads), ("run.keep_checkpoints", self.run.keep_checkpoints),
                           ("optim.max_nonfinite_steps", self.optim.max_nonfinite_steps)]:
            if value < 1:
                problems.append(f"{key} must be >= 1, got {value}")
        if self.data.window < 0 or self.optim.warmup_steps < 0 or self.run.eval_every < 0:
            problems.append("data.window, optim.warmup_steps and run.eval_every must be >= 0")
        if not 0.0 <= self.data.prioritized <= 1.0:
            problems.append(f"data.prioritized must be in [0, 1], got {self.data.prioritized}")
        if not 0.0 <= self.data.state_dropout <= 1.0:
            problems.append(f"data.state_dropout must be in [0, 1], got {self.data.state_dropout}")
        if self.stage.grounding_weight < 0:
            problems.append(f"stage.grounding_weight must be >= 0, got {self.stage.grounding_weight}")
        if self.stage.recall_weight < 0:
            problems.append(f"stage.recall_weight must be >= 0, got {self.stage.recall_weight}")
        if self.stage.recall_weight and self.stage.stage != 2:
            problems.append("stage.recall_weight: only stage 2 trains with memory tokens it can read from")
        if self.stage.grounding_weight and self.stage.stage == 1:
            problems.append("stage.grounding_weight: stage 1 trains the memory tokenizer only (stages 0 and 2 "
                            "train the words)")
        if self.data.shift < 0:
            problems.append(f"data.shift must be >= 0 pixels, got {self.data.shift}")
        if self.data.target not in ("action", "expert"):
            problems.append(f"data.target must be 'action' or 'expert', got {self.data.target!r}")
        if not 0.0 <= self.optim.min_lr_ratio <= 1.0:
            problems.append(f"optim.min_lr_ratio must be in [0, 1], got {self.optim.min_lr_ratio}")
        if self.optim.lr <= 0:
            problems.append(f"optim.lr must be > 0, got {self.optim.lr}")
        if self.optim.weight_decay < 0:
            problems.append(f"optim.weight_decay must be >= 0, got {self.optim.weight_decay}")
        if not 0.0 <= self.optim.ema_decay < 1.0:
            problems.append(f"optim.ema_decay must be in [0, 1) (0 = off), got {self.optim.ema_decay}")
        if problems:
            raise ValueError("train config: " + "; ".join(problems))

    def to_dict(self) -> dict:
        out = {"model": self.model.to_dict(), "memory": self.memory.to_dict()}
        for name in ("data", "optim", "stage", "run"):
            section = dataclasses.asdict(getattr(self, name))
            out[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in section.items()}
        return out

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        if not isinstance(values, dict):
            raise TypeError(f"train config: expected a mapping of sections, got {type(values).__name__}")
        sections = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(sections))
        if unknown:
            raise KeyError(f"unknown section(s) {unknown}; known sections are {sorted(sections)}")
        hints = typing.get_type_hints(cls)
        built = {}
        for name, section in values.items():
            section = section if section is not None else {}
            if isinstance(section, dict):
                renamed = renamed_key_error(name, section)
                if renamed:
                    raise KeyError(renamed)
                known = {f.name for f in dataclasses.fields(hints[name])}
                bad = sorted(set(section) - known)
                if bad:
                    raise KeyError(f"unknown key(s) {[f'{name}.{k}' for k in bad]}; "
                                   f"known keys of {name} are {sorted(known)}")
            try:
                built[name] = from_dict(hints[name], section)
            except TypeError as err:  # from_dict names the field: "lr: expected a number ..."
                raise TypeError(f"{name}.{err}") from err
            except ValueError as err:  # "lr: expected a finite number" -> "optim.lr: ..."; checks of the model
                field_error = str(err).split(":")[0] in {f.name for f in dataclasses.fields(hints[name])}
                raise ValueError(f"{name}.{err}" if field_error else f"{name}: {err}") from err
        return cls(**built)


def parse_override(text: str) -> tuple[list[str], object]:
    """``"optim.lr=1e-4"`` -> (["optim", "lr"], 0.0001); the value is read as a YAML scalar."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"override {text!r}: expected section.key=value, e.g. optim.lr=1e-4")
    parts = key.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise KeyError(f"override {text!r}: key must be section.field (e.g. optim.lr), got {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ValueError(f"override {text!r}: the value is not valid YAML ({yaml_problem(err)})") from err
    if isinstance(value, str) and _looks_numeric(value):  # YAML 1.1 reads "1e-4" as a string
        value = float(value)
    return parts, value


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def apply_overrides(values: dict, overrides: list[str]) -> dict:
    values = {k: dict(v or {}) for k, v in values.items()}
    for text in overrides:
        (section, name), value = parse_override(text)
        values.setdefault(section, {})[name] = value
    return values


def read_yaml(path: str | Path) -> dict:
    values = read_yaml_file(path) or {}
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a mapping of sections (model, data, optim, stage, run)")
    return values


def load_train_config(path: str | Path | None = None, overrides: list[str] = (),
                      base: dict | None = None) -> tuple[TrainConfig, dict]:
    """-> (config, the raw section dict it came from, overrides applied). Errors name the file and key."""
    values = read_yaml(path) if path else dict(base or {})
    values = apply_overrides(values, list(overrides))
    try:
        return TrainConfig.from_dict(values), values
    except (KeyError, TypeError, ValueError) as err:
        where = f"{path}: " if path else ""
        message = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
        raise type(err)(f"{where}{message}") from err


__all__ = ["DataConfig", "OptimConfig", "StageConfig", "RunConfig", "TrainConfig", "load_train_config",
           "parse_override", "apply_overrides"]
