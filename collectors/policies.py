"""Policies a collection can run, and expert labelling of every visited state."""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import RandomPolicy

from nativemem_rl.envs import make_expert

SCRIPTED = ("expert", "memory-free", "random")


class ExpertLabeller(TensorDictModuleBase):
    """Runs ``policy`` and also writes the scripted expert's action at the same state.

    The expert is closed loop, so its label is valid at any state the policy
    visits: this is the relabelling DAgger needs.
    """

    def __init__(self, policy, expert, label_key=("expert", "action")):
        super().__init__()
        self.policy, self.expert, self.label_key = policy, expert, label_key
        self.in_keys = list(dict.fromkeys([*getattr(policy, "in_keys", []), *expert.in_keys]))
        self.out_keys = [label_key, *getattr(policy, "out_keys", ["action"])]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        label = self.expert(tensordict.select(*self.expert.in_keys).clone(False)).get("action")
        tensordict = self.policy(tensordict)
        tensordict.set(self.label_key, label)
        return tensordict


def make_policy(name: str, task: str, action_spec, *, seed: int = 0, expert_labels: bool = False):
    """``expert`` | ``memory-free`` | ``random`` (a checkpoint loader arrives with the model)."""
    if name == "expert":
        policy = make_expert(task, seed=seed)
    elif name == "memory-free":
        policy = make_expert(task, memory_free=True, seed=seed)
    elif name == "random":
        policy = RandomPolicy(action_spec)
    else:
        raise ValueError(f"unknown policy {name!r}; choose one of {list(SCRIPTED)} "
                         "(learned-policy checkpoints need nativemem_rl's model, not part of this release)")
    if expert_labels:
        policy = ExpertLabeller(policy, make_expert(task, seed=seed))
    return policy
