"""Stage 0/1/2 losses: freezing, overfitting, cached vs on-the-fly memory, a non-Markovian task, real episode files."""

import pytest
import torch
from tensordict import TensorDict

from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache, history_indices, step_buffer
from nativemem_rl.collectors.mcap_episodes import write_episode
from nativemem_rl.memory.tokens import MemoryTokens
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
from nativemem_rl.model.policy import Memory
from nativemem_rl.train.batches import loss_batch
from nativemem_rl.train.losses import ActionLoss, Stage1MemoryLoss, Stage2FinetuneLoss, tokenize_history
from tiny_models import one_thread  # noqa: F401  (module fixture)
from tiny_models import INSTRUCTIONS, fit, random_batch, tiny_policy


def cache_memory(td, tokenizer):
    """The stage-2 input: q̂ of the history frames computed beforehand by the (frozen) tokenizer."""
    with torch.no_grad():
        memory = tokenize_history(tokenizer, td["history", "images"], td["history", "mask"], td["history", "step"])
    out = td.exclude("history")
    out.update({("memory", "tokens"): memory.tokens, ("memory", "mask"): memory.mask,
                ("memory", "step"): memory.step})
    return out


def snapshot(module):
    return {name: p.detach().clone() for name, p in module.named_parameters()}


# -- freezing ------------------------------------------------------------------------------------------
def make_stage(stage, policy):
    tok = MemoryTokenizer.from_policy(policy)
    if stage == "stage0":
        return ActionLoss(policy), tok, ["vision.", "backbone", "head."], ["w_mem", "b_mem", "tokenizer"]
    if stage == "stage1":
        return Stage1MemoryLoss(policy, tok), tok, ["tokenizer", "w_mem", "b_mem"], ["vision.", "backbone", "head."]
    if stage == "stage2":
        return (Stage2FinetuneLoss(policy, tok), tok, ["vision.", "backbone", "head.", "w_mem", "b_mem"],
                ["tokenizer"])
    return (Stage2FinetuneLoss(policy, tok, train_vision=False), tok, ["backbone", "head.", "w_mem", "b_mem"],
            ["vision.", "tokenizer"])


def role(name):
    for prefix in ("tokenizer", "vision.", "head.", "w_mem", "b_mem"):
        if name.startswith(prefix):
            return prefix
    return "backbone"


@pytest.mark.parametrize("stage", ["stage0", "stage1", "stage2", "stage2_frozen_vision"])
def test_frozen_parameters_stay_bit_identical_and_trainable_ones_move(stage):
    policy = tiny_policy()
    loss, tok, trains, freezes = make_stage(stage, policy)
    td = random_batch(policy, 4, frames=3)
    if stage.startswith("stage2"):
        td = cache_memory(td, tok)
    named = dict(policy.named_parameters())
    named.update({f"tokenizer.{k}": v for k, v in tok.named_parameters()})
    trainable = {id(p) for p in loss.trainable_parameters()}
    assert {role(n) for n, p in named.items() if id(p) in trainable} == set(trains)
    assert {role(n) for n, p in named.items() if id(p) not in trainable} == set(freezes)
    assert all(p.requires_grad == (id(p) in trainable) for p in loss.parameters())  # what the loss holds
    before = {n: p.detach().clone() for n, p in named.items()}
    optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=1e-3)
    loss.train()
    if stage == "stage1":
        assert not policy.training and tok.training
    for _ in range(3):
        value = loss(td)["loss_action"]
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
    for name, param in named.items():
        if id(param) in trainable:
            assert not torch.equal(param, before[name]), f"trainable {name} did not change"
        else:
            assert torch.equal(param, before[name]), f"frozen {name} changed"
            assert param.grad is None, f"frozen {name} got a gradient"


# -- overfitting a tiny batch -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def stage0_policy():
    """A VLA trained at stage 0 on 32 single frames (stand-in for a pretrained one), plus its losses."""
    policy = tiny_policy(seed=1)
    before, after = fit(ActionLoss(policy), random_batch(policy, 32, seed=10), steps=300)
    return policy, before, after


def test_action_loss_overfits(stage0_policy):
    _, before, after = stage0_policy
    print(f"stage 0 (flow): {before:.3f} -> {after:.4f}")
    assert after < before / 10


def test_action_loss_overfits_with_the_l1_head():
    policy = tiny_policy(action_head="l1")
    before, after = fit(ActionLoss(policy), random_batch(policy, 8), steps=250)
    print(f"stage 0 (l1): {before:.3f} -> {after:.4f}")
    assert after < before / 10


def test_stage1_memory_loss_overfits_through_the_memory_branch_alone(stage0_policy):
    """New targets on new frames: only E_mem, q_mem, W_mem, b_mem can move the frozen VLA there."""
    policy, _, _ = stage0_policy
    tok = MemoryTokenizer.from_policy(policy)
    policy.init_memory_projection()
    frozen = snapshot(policy.vision)
    td = random_batch(policy, 8, frames=6, seed=11)  # first frame + 4 window frames + current frame
    before, after = fit(Stage1MemoryLoss(policy, tok), td, steps=450)
    print(f"stage 1 (flow): {before:.3f} -> {after:.4f}")
    assert after < before / 10
    assert all(torch.equal(p, frozen[n]) for n, p in policy.vision.named_parameters())


def test_stage2_finetune_loss_overfits():
    policy = tiny_policy(seed=2)
    tok = MemoryTokenizer.from_policy(policy)
    td = cache_memory(random_batch(policy, 8, frames=3, seed=12), tok)
    before, after = fit(Stage2FinetuneLoss(policy, tok), td, steps=450)
    print(f"stage 2 (flow): {before:.3f} -> {after:.4f}")
    assert after < before / 10


# -- cached and on-the-fly memory ------------------------------------------------------------------------
def test_cached_and_on_the_fly_memory_give_the_same_stage2_loss():
    policy = tiny_policy()
    tok = MemoryTokenizer.from_policy(policy)
    td = random_batch(policy, 6, frames=4)
    td["history", "mask"][0, 1:] = False  # an episode start with only its first frame so far
    td["history", "mask"][3, 2] = False
    loss = Stage2FinetuneLoss(policy, tok)
    cached = cache_memory(td, tok)
    torch.manual_seed(0)
    from_cache = loss(cached)["loss_action"]
    torch.manual_seed(0)
    on_the_fly = loss(td.exclude("memory"))["loss_action"]
    assert torch.allclose(from_cache, on_the_fly, atol=1e-6, rtol=1e-6)
    with pytest.raises(KeyError, match=r"\('memory', 'tokens'\)"):
        Stage2FinetuneLoss(policy)(td.exclude("history"))


def test_loss_keys_can_be_renamed():
    policy = tiny_policy()
    loss = Stage1MemoryLoss(policy, MemoryTokenizer.from_policy(policy))
    td = random_batch(policy, 2, frames=2)
    torch.manual_seed(0)
    expected = loss(td)["loss_action"]
    loss.set_keys(history_images="frames", action_chunk="expert_chunk")
    renamed = td.clone()
    renamed.set("frames", renamed.pop(("history", "images")))
    renamed.set("expert_chunk", renamed.pop(("vla_action", "chunk")))
    torch.manual_seed(0)
    assert torch.equal(loss(renamed)["loss_action"], expected)
    assert "frames" in loss.in_keys and "expert_chunk" in loss.in_keys


# -- a non-Markovian task ------------------------------------------------------------------------------
def non_markovian_batch(policy):
    """Four pairs: same current frame, state, instruction and middle frame; the FIRST frame (red or blue)
    decides whether the chunk is shifted by +0.5 or -0.5."""
    td = random_batch(policy, 8, frames=3, seed=1)
    images = td["history", "images"]
    images[1::2, 1:] = images[0::2, 1:]
    images[:, 0] = 0
    images[0::2, 0, :, 0] = 255
    images[1::2, 0, :, 2] = 255
    td["observation", "image"], td["observation", "wrist_image"] = images[:, -1, 0], images[:, -1, 1]
    td["observation", "state"][1::2] = td["observation", "state"][0::2]
    td["language", "tokens"][1::2] = td["language", "tokens"][0::2]
    base = td["vla_action", "chunk"][0::2].repeat_interleave(2, 0) * 0.4
    td["vla_action", "chunk"] = base + 0.5 * torch.tensor([1.0, -1.0]).repeat(4)[:, None, None]
    return td


def chunk_error(policy, td, memory=None):
    with torch.no_grad():
        images, state, words, _ = policy.read_observation(td)
        return (policy.sample_chunk(images, state, words, memory) - td["vla_action", "chunk"]).abs().mean().item()


def test_memory_solves_a_non_markovian_task_the_single_frame_vla_cannot():
    single = tiny_policy(seed=0)
    td = non_markovian_batch(single)
    _, single_loss = fit(ActionLoss(single), td.exclude("history"), steps=400)
    single_error = chunk_error(single, td)

    policy = tiny_policy(seed=0)
    tok = MemoryTokenizer.from_policy(policy)
    cached = cache_memory(td, tok)
    _, memory_loss = fit(Stage2FinetuneLoss(policy, tok), cached, steps=400)
    memory = Memory(cached["memory", "tokens"], cached["memory", "mask"], cached["memory", "step"])
    memory_error = chunk_error(policy, td, memory)
    print(f"flow loss {single_loss:.3f} (single frame) vs {memory_loss:.3f} (memory); "
          f"chunk error {single_error:.3f} vs {memory_error:.3f}")
    assert single_error > 0.4  # it can only hedge between +0.5 and -0.5
    assert memory_error < 0.2 and memory_error < single_error / 3
    assert memory_loss < single_loss * 0.7


# -- real episode files -----------------------------------------------------------------------------------
def synthetic_episode(length, seed):
    gen = torch.Generator().manual_seed(seed)

    def frames():
        return torch.randint(0, 256, (length + 1, 3, 64, 64), dtype=torch.uint8, generator=gen)

    base, wrist, state = frames(), frames(), torch.randn(length + 1, 16, generator=gen)
    flags = {k: torch.zeros(length, 1, dtype=torch.bool) for k in ("success", "fail", "done", "terminated",
                                                                   "truncated")}
    flags["done"][-1] = flags["truncated"][-1] = True
    nxt = TensorDict({("observation", "image"): base[1:], ("observation", "wrist_image"): wrist[1:],
                      ("observation", "state"): state[1:], "reward": torch.zeros(length, 1),
                      "stage": torch.zeros(length, 1, dtype=torch.long), **flags}, batch_size=[length])
    return TensorDict({("observation", "image"): base[:-1], ("observation", "wrist_image"): wrist[:-1],
                       ("observation", "state"): state[:-1],
                       "action": torch.rand(length, 4, generator=gen) * 2 - 1, "next": nxt}, batch_size=[length])


@pytest.fixture(scope="module")
def episode_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("episodes")
    (root / "src").mkdir()
    for i, length in enumerate([9, 14, 11]):
        write_episode(root / "src" / f"episode_{i:06d}.mcap", synthetic_episode(length, i),
                      {"task": "PutBackBlock-v1", "instruction": INSTRUCTIONS[i % 2], "seed": i, "episode_index": i,
                       "control_freq": 20})
    build_cache(root / "src", root / "cache")
    return EpisodeDataset(root / "cache")


def test_losses_run_on_batches_from_real_episode_files(episode_dataset):
    ds = episode_dataset
    policy = tiny_policy(vocabulary=Vocabulary.from_instructions(ds.instructions), image_size=64, state_dim=16)
    tok = MemoryTokenizer.from_policy(policy)
    rows = step_buffer(ds, batch_size=6, update_every=2, capacity=4, generator=torch.Generator().manual_seed(0)).sample()
    common = dict(lengths=ds.lengths, vocabulary=policy.vocabulary, instructions=ds.instructions,
                  horizon=policy.config.chunk_size, max_words=policy.config.max_words)
    with torch.no_grad():  # the token cache stage 2 reads: q̂ of every stored frame-view
        views = torch.stack([ds.data["observation", "image"], ds.data["observation", "wrist_image"]], 1)
        token_cache = tok(views)
    batches = {"stage0": loss_batch(ds.data, rows, memory="none", **common),
               "stage1": loss_batch(ds.data, rows, memory="frames", **common),
               "stage2": loss_batch(ds.data, rows, memory="cached", token_cache=token_cache, **common)}
    # chunks stop at the episode end
    step, length = rows["step"], ds.lengths[rows["episode"]]
    assert torch.equal(batches["stage0"]["action_is_pad"].sum(1), (step + 4 - length).clamp(0, 4))
    assert torch.equal(batches["stage0"]["vla_action", "chunk"][:, 0], rows["action"])
    # stage 1 history ends with the current frame
    stage1 = batches["stage1"]
    last = stage1["history", "step"].masked_fill(~stage1["history", "mask"], -1).max(1).values
    assert torch.equal(last, step)
    losses = {"stage0": lambda: ActionLoss(policy), "stage1": lambda: Stage1MemoryLoss(policy, tok),
              "stage2": lambda: Stage2FinetuneLoss(policy, tok)}
    for name, make in losses.items():
        value = make()(batches[name])["loss_action"]
        assert torch.isfinite(value), name
        value.backward()
    # stage-2 training memory == the memory MemoryTokens builds online along an episode
    # (also with pin_first=False, the short-horizon memory: the last 4 updates, first frame not kept)
    episode = ds.episode(1)
    for pin_first in (True, False):
        transform = MemoryTokens(tok, capacity=4, update_every=2, pin_first=pin_first)
        td = transform._reset(None, episode[:1].clone())
        for t in range(1, episode.shape[0]):
            td = transform._step(td, episode[t:t + 1].clone())
            index, mask = history_indices(episode[t:t + 1], ds.starts, update_every=2, capacity=4, pin_first=pin_first)
            online = sorted(zip(td["memory", "step"][0][td["memory", "mask"][0]].tolist(),
                                td["memory", "tokens"][0][td["memory", "mask"][0]]), key=lambda x: x[0])
            offline_steps = ds.data["step"][index[mask]].tolist()
            assert [s for s, _ in online] == offline_steps
            assert torch.allclose(torch.stack([tok_ for _, tok_ in online]), token_cache[index[mask]], atol=1e-5)
            if not pin_first and t >= 8:
                assert offline_steps == [t - t % 2 - 6, t - t % 2 - 4, t - t % 2 - 2, t - t % 2]
