"""Vision encoder, vocabulary, config, memory tokenizer, NativeMemPolicy and checkpoints (tiny sizes)."""

import json
import pickle

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules.vla import VLAWrapperBase

from nativemem_rl.memory.tokens import MemoryTokens
from nativemem_rl.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, weights_hash
from nativemem_rl.model.config import NativeMemConfig
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
from nativemem_rl.model.policy import Memory
from nativemem_rl.model.vision import VisionEncoder
from tiny_models import one_thread  # noqa: F401  (module fixture)
from tiny_models import INSTRUCTIONS, random_batch, tiny_config, tiny_policy


def with_memory(td, tokens, mask, step):
    td = td.clone()
    td.set(("memory", "tokens"), tokens)
    td.set(("memory", "mask"), mask)
    td.set(("memory", "step"), step)
    return td


def chunk(policy, td):
    return policy(td.clone())["vla_action", "chunk"]


# -- vision and language ---------------------------------------------------------------------
def test_vision_encoder_gives_patch_tokens():
    enc = VisionEncoder(image_size=32, patch_size=8, width=16, depth=1, heads=2)
    images = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    tokens = enc(images)
    assert tokens.shape == (3, 16, 16)
    assert not torch.allclose(tokens[0], tokens[1])
    assert torch.allclose(enc(images.float() / 255), tokens, atol=1e-6)
    with pytest.raises(ValueError, match="32x32"):
        enc(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_vocabulary_splits_words_keeps_order_and_round_trips(tmp_path):
    vocab = Vocabulary.from_instructions(["Press red, then blue.", "press blue then red"])
    assert vocab.tokens[:2] == ["<pad>", "<unk>"] and "," in vocab.tokens and "Press" not in vocab.tokens
    a, b = vocab.encode("red then blue"), vocab.encode("blue then red")
    assert sorted(a) == sorted(b) and a != b and a[0] != b[0] and a[2] != b[2]
    assert vocab.encode("press purple") == [vocab.index["press"], 1]  # unknown word -> <unk>
    ids = vocab.encode_batch(["red then blue", "press red , then blue . extra words"], max_words=5)
    assert ids.shape == (2, 5) and ids[0, 3:].eq(0).all() and ids[1].ne(0).all()
    vocab.save(tmp_path / "vocab.json")
    assert json.loads((tmp_path / "vocab.json").read_text()) == vocab.tokens
    assert Vocabulary.load(tmp_path / "vocab.json") == vocab
    (tmp_path / "bad.json").write_text(json.dumps({"red": 2}))
    with pytest.raises(ValueError, match="bad.json"):
        Vocabulary.load(tmp_path / "bad.json")


def test_a_policy_given_new_instructions_starts_their_words_at_unk_and_saves_them(tmp_path):
    policy = tiny_policy()
    images, state, _, _ = policy.read_observation(random_batch(policy, 2))
    texts = ["swap the red block", INSTRUCTIONS[0]]
    as_unk = policy.tokenize(texts)
    assert as_unk[0, 0] == 1 and as_unk[0, 2] == policy.vocabulary.index["red"]
    with torch.no_grad():
        before = policy.encode(images, state, as_unk)[0]
    assert policy.extend_vocabulary(texts + ["put the block back"]) == ["swap"]
    assert policy.extend_vocabulary(texts) == []  # already known
    ids = policy.tokenize(texts)
    assert ids[0, 0] == policy.vocabulary.index["swap"] == len(policy.vocabulary) - 1
    with torch.no_grad():
        after = policy.encode(images, state, ids)[0]
    assert torch.equal(before, after)  # the new word acts as <unk> did until it is trained
    policy.word_embed.weight.data[-1] += 1.0
    with torch.no_grad():
        assert not torch.allclose(policy.encode(images, state, ids)[0][0], after[0])
    save_checkpoint(tmp_path / "m", policy)
    loaded, _, _ = load_checkpoint(tmp_path / "m")
    assert loaded.vocabulary == policy.vocabulary
    assert torch.equal(loaded.word_embed.weight, policy.word_embed.weight)


def test_word_order_changes_the_prompt_tokens():
    policy = tiny_policy()
    words = policy.tokenize(["press red then blue", "press blue then red"])
    tokens, valid = policy.prompt_tokens(words, torch.zeros(2, policy.config.state_dim))
    assert valid[:, :4].all() and not valid[:, 4:-1].any() and valid[:, -1].all()
    assert not torch.allclose(tokens[0, :4], tokens[1, :4])


def test_conv_stem_keeps_the_patch_grid_and_sees_where_inside_a_patch_a_dot_is():
    enc = VisionEncoder(image_size=32, patch_size=8, width=16, depth=1, heads=2, stem="conv")
    images = torch.zeros(2, 3, 32, 32, dtype=torch.uint8)
    images[0, :, 1, 1] = 255   # a one-pixel dot in the top-left corner of patch 0 ...
    images[1, :, 6, 6] = 255   # ... and in its bottom-right corner
    assert enc(images).shape == (2, 16, 16)
    stem = enc.patchify(images.float() / 127.5 - 1)
    assert stem.shape == (2, 16, 4, 4)
    assert not torch.allclose(stem[0, :, 0, 0], stem[1, :, 0, 0])  # the two dots embed differently
    # a tokenizer made from a conv-stem policy copies the stem along with the encoder
    policy = tiny_policy(stem="conv")
    tok = MemoryTokenizer.from_policy(policy)
    assert weights_hash(tok.encoder) == weights_hash(policy.vision)
    with pytest.raises(ValueError, match="stem"):
        NativeMemConfig.from_dict({"stem": "resnet"})
    with pytest.raises(ValueError, match="power of 2"):
        NativeMemConfig.from_dict({"stem": "conv", "image_size": 48, "patch_size": 12})


def test_layout_token_adds_one_token_per_view_that_reads_every_patch():
    policy = tiny_policy(layout_token=True)
    images = torch.randint(0, 256, (2, 2, 3, 32, 32), dtype=torch.uint8)
    tokens = policy.observation_tokens(images)
    assert tokens.shape == (2, 2 * (policy.config.tokens_per_view + 1), policy.config.width)
    moved = images.clone()
    moved[1, 0, :, :16, :16] = 0  # change one patch of view 0 of sample 1
    after = policy.observation_tokens(moved)
    layout = policy.config.tokens_per_view  # index of view 0's layout token
    assert not torch.allclose(after[1, layout], tokens[1, layout])
    assert torch.allclose(after[0], tokens[0])
    td = random_batch(policy, 3)
    assert policy(td)["vla_action", "chunk"].shape == (3, policy.config.chunk_size, policy.config.action_dim)


def test_random_shift_moves_each_image_by_at_most_pad_pixels():
    from nativemem_rl.train.batches import random_shift

    images = torch.zeros(16, 2, 3, 16, 16, dtype=torch.uint8)
    images[..., 7, 7] = 255  # one dot per image
    shifted = random_shift(images, 2, torch.Generator().manual_seed(0))
    assert shifted.shape == images.shape and shifted.dtype == torch.uint8
    assert torch.equal(random_shift(images, 0), images)
    where = shifted[:, :, 0].flatten(-2).argmax(-1)
    rows, cols = where // 16, where % 16
    assert int((rows - 7).abs().max()) <= 2 and int((cols - 7).abs().max()) <= 2
    assert len(set(zip(rows.flatten().tolist(), cols.flatten().tolist()))) > 1  # they do move
    assert torch.equal(shifted.sum((-1, -2)), images.sum((-1, -2)))  # the dot stays inside the frame


def test_state_dropout_zeroes_the_state_of_about_that_fraction_of_samples():
    from nativemem_rl.train.batches import augment

    batch = TensorDict({("observation", "state"): torch.ones(2000, 5)}, batch_size=[2000])
    out = augment(batch.clone(), [], state_dropout=0.3, generator=torch.Generator().manual_seed(0))
    zeroed = (out["observation", "state"] == 0).all(-1)
    assert (out["observation", "state"][~zeroed] == 1).all()
    assert 0.25 < zeroed.float().mean() < 0.35
    assert torch.equal(augment(batch.clone(), [])["observation", "state"], batch["observation", "state"])


# -- config -------------------------------------------------------------------------------------
def test_config_round_trip_and_errors_name_the_key():
    cfg = tiny_config(views=("image",), action_head="l1")
    assert NativeMemConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert NativeMemConfig.from_dict({"mlp_ratio": 2}).mlp_ratio == 2.0
    with pytest.raises(KeyError, match="widht"):
        NativeMemConfig.from_dict({"widht": 64})
    with pytest.raises(TypeError, match="depth"):
        NativeMemConfig.from_dict({"depth": "4"})
    with pytest.raises(TypeError, match="chunk_size"):
        NativeMemConfig.from_dict({"chunk_size": True})
    with pytest.raises(TypeError, match=r"views\[1\]"):
        NativeMemConfig.from_dict({"views": ["image", 3]})
    with pytest.raises(ValueError, match="patch_size"):
        NativeMemConfig.from_dict({"image_size": 64, "patch_size": 24})
    with pytest.raises(ValueError, match="action_head"):
        NativeMemConfig.from_dict({"action_head": "diffusion"})


# -- memory tokenizer ------------------------------------------------------------------------------
def test_memory_tokenizer_starts_as_the_vla_encoder_and_gives_one_token_per_frame_view():
    policy = tiny_policy()
    tok = MemoryTokenizer.from_policy(policy)
    assert tok.encoder is not policy.vision
    assert weights_hash(tok.encoder) == weights_hash(policy.vision)
    frames = random_batch(policy, 3, frames=4)["history", "images"]  # [B, K, V, 3, H, W]
    q_hat = tok(frames)
    assert q_hat.shape == (3, 4, 2, policy.config.vision_width)
    assert torch.allclose(tok(frames[1, 2]), q_hat[1, 2], atol=1e-6)  # one token per frame-view, independently
    with torch.no_grad():
        tok.encoder.norm.weight.add_(1.0)
    assert weights_hash(tok.encoder) != weights_hash(policy.vision)  # a copy, not shared weights
    # plugs straight into the MemoryTokens transform
    transform = MemoryTokens(tok, capacity=3)
    td = random_batch(policy, 2)
    assert transform.token_dim((3, 32, 32)) == policy.config.vision_width
    assert torch.allclose(transform.encode(td), tok(td["history", "images"][:, 0]), atol=1e-6)


# -- policy -----------------------------------------------------------------------------------------
def test_policy_is_a_vla_wrapper_reading_canonical_keys():
    policy = tiny_policy()
    assert isinstance(policy, VLAWrapperBase)
    td = random_batch(policy, 3).exclude("history")
    assert ("vla_action", "chunk") in policy.out_keys and ("memory", "tokens") in policy.in_keys
    out = policy(td.clone())
    assert out["vla_action", "chunk"].shape == (3, 4, 4)
    # instruction strings give the same result as word ids
    strings = td.exclude(("language", "tokens"))
    strings.set("language_instruction", NonTensorStack(*[INSTRUCTIONS[i] for i in range(3)]))
    assert torch.equal(chunk(policy, strings), out["vla_action", "chunk"])
    # deterministic by default, noise under RANDOM interaction
    assert torch.equal(chunk(policy, td), out["vla_action", "chunk"])
    with set_interaction_type(InteractionType.RANDOM):
        assert not torch.equal(chunk(policy, td), out["vla_action", "chunk"])
    # extra batch dims are flattened inside
    stacked = torch.stack([td, td], 0)
    assert torch.allclose(chunk(policy, stacked)[1], out["vla_action", "chunk"], atol=1e-6)


def test_l1_head_policy_predicts_chunks():
    policy = tiny_policy(action_head="l1")
    assert chunk(policy, random_batch(policy, 2).exclude("history")).shape == (2, 4, 4)


def test_empty_memory_is_exactly_the_single_frame_vla():
    policy = tiny_policy()
    td = random_batch(policy, 4).exclude("history")
    d = policy.config.vision_width
    tokens, step = torch.randn(4, 3, 2, d), torch.tensor([0, 5, 10]).expand(4, 3)
    single = chunk(policy, td)
    empty = with_memory(td, tokens, torch.zeros(4, 3, dtype=torch.bool), step)
    assert torch.equal(chunk(policy, empty), single)  # bit for bit
    images, state, words, _ = policy.read_observation(td)
    target = td["vla_action", "chunk"]
    torch.manual_seed(0)
    plain = policy.objective(images, state, words, target)
    torch.manual_seed(0)
    masked = policy.objective(images, state, words, target, memory=Memory(tokens, torch.zeros(4, 3).bool(), step))
    assert torch.equal(plain, masked)
    # memory changes the action; in a mixed batch the memory-free samples still match (zero-weight keys)
    mask = torch.tensor([[True, True, False], [False] * 3, [True, False, False], [False] * 3])
    mixed = chunk(policy, with_memory(td, tokens, mask, step))
    assert not torch.allclose(mixed[0], single[0], atol=1e-4)
    assert torch.allclose(mixed[[1, 3]], single[[1, 3]], atol=1e-6, rtol=0)


def test_memory_slots_are_read_by_step_not_by_slot_order():
    """MemoryTokens keeps a ring buffer: the same frames in another slot order are the same memory."""
    policy = tiny_policy()
    td = random_batch(policy, 2).exclude("history")
    tokens = torch.randn(2, 3, 2, policy.config.vision_width)
    step, mask = torch.tensor([[0, 10, 5], [0, 5, 10]]), torch.ones(2, 3, dtype=torch.bool)
    a = chunk(policy, with_memory(td, tokens, mask, step))
    order = torch.tensor([0, 2, 1])
    b = chunk(policy, with_memory(td, tokens[:, order], mask, step[:, order]))
    assert torch.allclose(a, b, atol=1e-5)
    c = chunk(policy, with_memory(td, tokens, mask, step.flip(1)))  # same frames at other times
    assert not torch.allclose(a, c, atol=1e-4)


def test_policy_memory_keys_can_be_renamed():
    policy = tiny_policy()
    td = random_batch(policy, 2).exclude("history")
    tokens, mask = torch.randn(2, 3, 2, policy.config.vision_width), torch.ones(2, 3, dtype=torch.bool)
    step = torch.tensor([0, 5, 10]).expand(2, 3)
    expected = chunk(policy, with_memory(td, tokens, mask, step))
    policy.set_keys(memory_tokens=("cache", "q_hat"), memory_mask=("cache", "mask"), memory_step=("cache", "step"))
    renamed = td.clone().update({("cache", "q_hat"): tokens, ("cache", "mask"): mask, ("cache", "step"): step})
    assert torch.equal(chunk(policy, renamed), expected)
    assert ("cache", "q_hat") in policy.in_keys


# -- checkpoints -----------------------------------------------------------------------------------------
def test_checkpoint_round_trip(tmp_path):
    policy = tiny_policy(seed=3)
    tok = MemoryTokenizer.from_policy(policy)
    with torch.no_grad():
        tok.query.add_(1.0)
    save_checkpoint(tmp_path / "ckpt", policy, tok, extra={"stage": 1})
    loaded, loaded_tok, meta = load_checkpoint(tmp_path / "ckpt")
    assert loaded.config == policy.config and loaded.vocabulary == policy.vocabulary
    assert meta["extra"] == {"stage": 1}
    assert weights_hash(loaded) == weights_hash(policy) and weights_hash(loaded_tok) == weights_hash(tok)
    td = random_batch(policy, 2, frames=2)
    assert torch.equal(chunk(loaded, td), chunk(policy, td))
    assert torch.equal(loaded_tok(td["history", "images"]), tok(td["history", "images"]))
    save_checkpoint(tmp_path / "policy_only", policy)
    assert load_checkpoint(tmp_path / "policy_only")[1] is None


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_pickle_is_refused_and_never_run(tmp_path):
    folder = save_checkpoint(tmp_path / "ckpt", tiny_policy())
    marker = tmp_path / "pwned"
    (folder / "model.safetensors").write_bytes(pickle.dumps({"policy.b_mem": _Exploit(str(marker))}))
    with pytest.raises(CheckpointError, match="never unpickled"):
        load_checkpoint(folder)
    assert not marker.exists()
    torch.save(tiny_policy().state_dict(), folder / "model.safetensors")  # a torch pickle archive
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_checkpoint(folder)


def test_checkpoint_shape_and_version_mismatch_name_the_problem(tmp_path):
    folder = save_checkpoint(tmp_path / "ckpt", tiny_policy())
    meta = json.loads((folder / "config.json").read_text())
    meta["model"]["chunk_size"] = 5
    (folder / "config.json").write_text(json.dumps(meta))
    mismatch = r"tensor policy\.head\.decoder\.position .*shape \[1, 4, 32\].*\[1, 5, 32\]"
    with pytest.raises(CheckpointError, match=mismatch):
        load_checkpoint(folder)
    meta["model"]["chunk_size"], meta["version"] = 4, 99
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(folder)
    meta["version"] = 1
    meta["model"]["widht"] = 3
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="widht"):
        load_checkpoint(folder)
