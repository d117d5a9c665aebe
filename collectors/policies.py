"""Policies a collection can run, and expert labelling of every visited state."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import RandomPolicy
from torchrl.envs import ExplorationType

from nativemem_rl.envs import make_expert

SCRIPTED = ("expert", "memory-free", "random")
# how a checkpoint's flow head samples its chunks: from zero noise (as TorchRL evaluates) or from
# Gaussian noise (a collector's default exploration type)
SAMPLING = {"deterministic": ExplorationType.DETERMINISTIC, "random": ExplorationType.RANDOM}


LABEL_KEY = ("expert", "action")


def expert_action(expert, tensordict: TensorDictBase) -> torch.Tensor:
    """The expert's action at this state: the label already written by ``ExpertLabeller``, else computed."""
    label = tensordict.get(LABEL_KEY, None)
    if label is not None:
        return label
    return expert(tensordict.select(*expert.in_keys).clone(False)).get("action")


class ExpertLabeller(TensorDictModuleBase):
    """Runs ``policy`` and also writes the scripted expert's action at the same state.

    The expert is closed loop, so its label is valid at any state the policy
    visits: this is the relabelling DAgger needs. The label is written before
    ``policy`` runs, so a behaviour policy built on the expert (``NoisyExpert``,
    ``BetaMixture``) reads it instead of running the expert a second time.
    """

    def __init__(self, policy, expert, label_key=LABEL_KEY):
        super().__init__()
        self.policy, self.expert, self.label_key = policy, expert, label_key
        self.in_keys = list(dict.fromkeys([*getattr(policy, "in_keys", []), *expert.in_keys]))
        self.out_keys = [label_key, *getattr(policy, "out_keys", ["action"])]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        label = self.expert(tensordict.select(*self.expert.in_keys).clone(False)).get("action")
        tensordict.set(self.label_key, label)
        return self.policy(tensordict)


class NoisyExpert(TensorDictModuleBase):
    """DART-style behaviour policy: the expert's action plus Gaussian noise on the motion (dx, dy, dz).

    The gripper command is left clean. Collected with ``expert_labels`` the clean
    expert action at every visited state is stored too, so the learner sees the
    states a slightly-off policy reaches, labelled with how to recover.
    """

    def __init__(self, expert, std: float, seed: int = 0):
        super().__init__()
        self.expert, self.std = expert, float(std)
        self.in_keys, self.out_keys = list(expert.in_keys), ["action"]
        self._generator = torch.Generator().manual_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = expert_action(self.expert, tensordict)
        noise = torch.randn(action.shape, generator=self._generator) * self.std
        noise[..., 3:] = 0
        return tensordict.set("action", (action + noise.to(action.device)).clamp(-1.0, 1.0))


class BetaMixture(TensorDictModuleBase):
    """DAgger's behaviour policy: each step and env, the expert acts with probability ``beta``."""

    def __init__(self, policy, expert, beta: float, seed: int = 0):
        super().__init__()
        self.policy, self.expert, self.beta = policy, expert, float(beta)
        self.in_keys = list(dict.fromkeys([*getattr(policy, "in_keys", []), *expert.in_keys]))
        self.out_keys = list(getattr(policy, "out_keys", ["action"]))
        self._generator = torch.Generator().manual_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        expert = expert_action(self.expert, tensordict)
        tensordict = self.policy(tensordict)
        action = tensordict.get("action")
        pick = torch.rand(action.shape[:-1], generator=self._generator).to(action.device) < self.beta
        return tensordict.set("action", torch.where(pick[..., None], expert.to(action.device), action))


class FirstActionOfChunk(TensorDictModuleBase):
    """A chunk-predicting VLA queried every step, executing the first action (receding horizon).

    Chunked execution at a lower query rate is the evaluator's business; for
    collection and DAgger every visited state gets a fresh prediction. The
    collector's exploration type (``CollectConfig.sampling``, see ``SAMPLING``)
    decides whether the chunk starts from Gaussian or zero noise.
    """

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.in_keys = list(policy.in_keys)
        self.out_keys = ["action", *policy.out_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        tensordict.set("action", tensordict.get(("vla_action", "chunk"))[..., 0, :].clamp(-1.0, 1.0))
        return tensordict


def is_checkpoint(name: str) -> bool:
    return Path(name).is_dir() and (Path(name) / "config.json").is_file()


def make_policy(name: str, task: str, action_spec, *, seed: int = 0, expert_labels: bool = False,
                noise_std: float = 0.0, beta: float = 0.0, learned=None):
    """``expert`` | ``memory-free`` | ``random`` | a checkpoint folder, whose loaded policy the caller
    hands in as ``learned`` (collectors load no models: ``nativemem_rl.eval.rollouts`` does).

    ``noise_std`` > 0 makes the expert a ``NoisyExpert``; ``beta`` > 0 mixes the expert into a
    checkpoint policy (``BetaMixture``); ``expert_labels`` stores the clean expert action."""
    if name == "expert":
        policy = make_expert(task, seed=seed)
        if noise_std > 0:
            policy = NoisyExpert(policy, noise_std, seed=seed)
    elif name == "memory-free":
        policy = make_expert(task, memory_free=True, seed=seed)
    elif name == "random":
        policy = RandomPolicy(action_spec)
    elif is_checkpoint(name):
        if learned is None:
            raise ValueError(f"policy {name!r} is a checkpoint: its loaded policy must be handed in as learned= "
                             "(nativemem_rl.eval.rollouts.collect does it)")
        policy = learned
        if beta > 0:
            policy = BetaMixture(policy, make_expert(task, seed=seed), beta, seed=seed)
    else:
        raise ValueError(f"unknown policy {name!r}; choose one of {list(SCRIPTED)} or a checkpoint folder "
                         "(one holding config.json and weights.safetensors)")
    if expert_labels:
        policy = ExpertLabeller(policy, make_expert(task, seed=seed))
    return policy
