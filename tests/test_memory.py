"""MemoryTokens on real ManiSkill envs with a small real tokenizer."""

import pytest
import torch
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from nativemem_rl.envs import make_env, make_expert
from nativemem_rl.memory.tokens import MemoryTokens

TASK = "ClickButtons-v1"


class TinyTokenizer(nn.Module):
    """A real (random, fixed) conv tokenizer: [N,3,64,64] uint8 -> [N,8]."""

    def __init__(self):
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.conv = nn.Conv2d(3, 4, 16, 16)
        self.proj = nn.Linear(64, 8)
        for p in self.parameters():
            p.data = torch.randn(p.shape, generator=gen) * 0.1
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        return self.proj(self.conv(x.float() / 255).flatten(1))


def memory_env(num_envs=1, capacity=4, every=2, seed=0):
    tok = TinyTokenizer()
    env = TransformedEnv(make_env(TASK, num_envs=num_envs, obs_mode="rgb", seed=seed),
                         MemoryTokens(tok, capacity=capacity, update_every=every))
    return env, tok


def expected_token(tok, td):
    images = torch.stack([td["observation", "image"], td["observation", "wrist_image"]], -4)
    with torch.no_grad():
        return tok(images.reshape(-1, 3, 64, 64)).reshape(*images.shape[:-3], -1)


def test_pinning_ring_order_update_rate_and_overflow():
    env, tok = memory_env(capacity=4, every=2)
    check_env_specs(env)
    rollout = env.rollout(11, make_expert(TASK))[0]  # [T]
    mem = rollout["next", "memory"]
    # slot 0 pins the first frame of the episode, forever
    first = expected_token(tok, rollout[0])
    assert torch.allclose(mem["tokens"][:, 0], first.expand_as(mem["tokens"][:, 0]), atol=1e-6)
    # updates every 2 steps into ring slots 1,2,3,1,2 ... (capacity 4 = first + 3 ring slots)
    assert mem["step"][-1].tolist() == [0, 8, 10, 6]
    assert mem["step"][5].tolist() == [0, 2, 4, 6]
    assert mem["mask"][0].tolist() == [True, False, False, False]
    assert mem["mask"][2].tolist() == [True, True, False, False]  # clock 3: one update (at 2)
    assert mem["mask"][3].tolist() == [True, True, True, False]
    assert mem["clock"].view(-1).tolist() == list(range(1, 12))
    # the token in a slot is the tokenizer's output for the frame of that step
    for t, slot in [(1, 1), (7, 1), (9, 2)]:  # clock t+1 = 2, 8, 10
        assert torch.allclose(mem["tokens"][t, slot], expected_token(tok, rollout[t]["next"]), atol=1e-6)
    # between updates nothing changes
    assert torch.equal(mem["tokens"][2], mem["tokens"][1])
    env.close()


def test_one_forward_batches_all_envs_and_views_and_partial_reset_resets_only_that_env():
    env, tok = memory_env(num_envs=2, capacity=3, every=1)
    td = env.reset()
    calls = tok.calls
    policy = make_expert(TASK)
    for _ in range(3):
        td = step_mdp(env.step(policy(td)))
    assert tok.calls - calls == 3  # one tokenizer call per step for 2 envs x 2 views
    assert td["memory", "clock"].view(-1).tolist() == [3, 3]
    before = td["memory"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(td)
    assert out["memory", "clock"].view(-1).tolist() == [0, 3]
    assert out["memory", "mask"][0].tolist() == [True, False, False]
    assert torch.equal(out["memory", "tokens"][1], before["tokens"][1])
    assert torch.equal(out["memory", "step"][1], before["step"][1])
    env.close()


def test_parallel_env_and_single_env_give_the_same_memory():
    single, _ = memory_env(num_envs=1, capacity=3, every=2, seed=5)
    parallel, _ = memory_env(num_envs=2, capacity=3, every=2, seed=5)  # worker 0 gets seed 5
    a = single.rollout(6, make_expert(TASK))[0]
    b = parallel.rollout(6, make_expert(TASK))[0]
    for key in ["tokens", "mask", "step", "clock"]:
        assert torch.allclose(a["next", "memory", key].float(), b["next", "memory", key].float(), atol=1e-5), key
    single.close()
    parallel.close()


def test_bad_arguments():
    with pytest.raises(ValueError, match="capacity must be >= 2"):
        MemoryTokens(TinyTokenizer(), capacity=1)
    with pytest.raises(ValueError, match="update_every must be >= 1"):
        MemoryTokens(TinyTokenizer(), capacity=4, update_every=0)
