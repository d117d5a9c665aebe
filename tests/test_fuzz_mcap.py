"""Fuzzing the MCAP episode reader: a damaged or crafted file is refused with ``EpisodeFileError``
naming it, or (a byte that carries no content: message indexes, summary, padding) decodes to exactly
the original episode. Anything else is a file silently accepted, or a raw exception escaping: a bug.

``test_long_fuzz_run_tally`` runs the same checks with many more inputs and prints the tally; it is
skipped unless asked for:

    NATIVEMEM_FUZZ_INPUTS=20000 NATIVEMEM_FUZZ_CRAFTED=2000 NATIVEMEM_FUZZ_SEED=0 \
        .venv/bin/python -m pytest tests/test_fuzz_mcap.py -k long_fuzz -s
"""

from __future__ import annotations

import collections
import io
import json
import os
import random
import time
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer
from PIL import Image
from tensordict import TensorDict

from nativemem_rl.collectors.mcap_episodes import EpisodeFileError, read_episode, write_episode

BYTE_MUTATIONS = ("flip_bit", "set_byte", "xor_block", "zero_block", "truncate", "insert", "delete")
# edits of a re-encoded, structurally valid file that break one invariant of an episode
CRAFTED = ("drop_message", "duplicate_message", "drop_field", "ragged_vector", "string_value", "garbage_image",
           "resized_image", "drop_channel", "drop_all_actions", "json_encoding", "meta_drop_key", "meta_length",
           "meta_version", "meta_views")
TOPICS = ("/camera/base", "/camera/wrist", "/robot/state", "/action", "/expert/action", "/task/step")
FIELDS = {"/robot/state": "state", "/action": "action", "/expert/action": "action", "/task/step": "stage"}


def synthetic_episode(length: int = 4, size: int = 8, seed: int = 0) -> TensorDict:
    """A [T] episode in the schema ``write_episode`` takes: both views, state, action, expert labels, flags."""
    gen = torch.Generator().manual_seed(seed)

    def images():
        return torch.randint(0, 256, (length, 3, size, size), dtype=torch.uint8, generator=gen)

    def flags():
        return torch.zeros(length, 1, dtype=torch.bool)

    stage = torch.arange(length).clamp_max(2)[:, None]
    nxt = TensorDict({"observation": {"image": images(), "wrist_image": images(),
                                      "state": torch.randn(length, 5, generator=gen)},
                      "reward": torch.randn(length, 1, generator=gen), "stage": stage.clone(), "success": flags(),
                      "fail": flags(), "done": flags(), "terminated": flags(), "truncated": flags()}, [length])
    for key in ("done", "success", "terminated"):
        nxt[key][-1] = True
    return TensorDict({"observation": {"image": images(), "wrist_image": images(),
                                       "state": torch.randn(length, 5, generator=gen)},
                       "action": torch.rand(length, 4, generator=gen) * 2 - 1,
                       ("expert", "action"): torch.rand(length, 4, generator=gen) * 2 - 1,
                       "stage": torch.cat([torch.zeros(1, 1, dtype=torch.long), stage[:-1]]), "success": flags(),
                       "fail": flags(), "done": flags(), "terminated": flags(), "truncated": flags(), "next": nxt},
                      [length])


def write_original(folder: Path, image_format: str = "png") -> tuple[bytes, tuple]:
    path = write_episode(folder / "episode_000000.mcap", synthetic_episode(),
                         {"task": "PutBackBlock-v1", "instruction": "put the block back", "control_freq": 20},
                         image_format=image_format)
    return path.read_bytes(), read_episode(path)


def same_episode(a: tuple, b: tuple) -> bool:
    (td_a, meta_a), (td_b, meta_b) = a, b
    keys = set(td_a.keys(True, True))
    if meta_a != meta_b or keys != set(td_b.keys(True, True)) or td_a.shape != td_b.shape:
        return False
    for key in keys:
        x, y = td_a.get(key), td_b.get(key)
        if isinstance(x, torch.Tensor):
            if not isinstance(y, torch.Tensor) or x.dtype != y.dtype or x.shape != y.shape or not torch.equal(x, y):
                return False
        elif list(x) != list(y):
            return False
    return True


def mutate_bytes(data: bytes, kind: str, offset: int, payload: bytes) -> bytes:
    out = bytearray(data)
    offset %= len(out)
    if kind == "flip_bit":
        out[offset] ^= 1 << (payload[0] % 8)
    elif kind == "set_byte":
        out[offset] = payload[0]
    elif kind == "xor_block":
        for i in range(offset, min(len(out), offset + 8 * len(payload))):
            out[i] ^= payload[i % len(payload)] | 1
    elif kind == "zero_block":
        out[offset:offset + 4 * len(payload)] = bytes(len(out[offset:offset + 4 * len(payload)]))
    elif kind == "truncate":
        del out[offset:]
    elif kind == "insert":
        out[offset:offset] = payload
    elif kind == "delete":
        del out[offset:offset + len(payload)]
    else:
        raise ValueError(kind)
    return bytes(out)


def classify(path: Path, data: bytes, original_bytes: bytes, original: tuple) -> str:
    """'rejected', 'harmless' (decodes to the original) or 'unchanged'; raises AssertionError otherwise."""
    if data == original_bytes:
        return "unchanged"
    path.write_bytes(data)
    try:
        decoded = read_episode(path)
    except EpisodeFileError as err:
        assert err.path == str(path) and path.name in str(err), err
        return "rejected"
    except Exception as err:  # noqa: BLE001 - the point: nothing but EpisodeFileError may escape
        raise AssertionError(f"{type(err).__name__} escaped read_episode: {err}") from err
    assert same_episode(decoded, original), "a damaged file was read silently with different content"
    return "harmless"


# -- crafted, structurally valid files ----------------------------------------------------------------
def load_records(data: bytes):
    reader = make_reader(io.BytesIO(data))
    records = [[channel.topic, (schema.name, schema.encoding, schema.data), channel.message_encoding,
                message.log_time, message.data] for schema, channel, message in reader.iter_messages()]
    metadata = {m.name: dict(m.metadata) for m in make_reader(io.BytesIO(data)).iter_metadata()}
    return records, metadata


def encode_records(records, metadata) -> bytes:
    stream = io.BytesIO()
    writer = Writer(stream)
    writer.start()
    schemas, channels = {}, {}
    for topic, schema, encoding, log_time, payload in records:
        if schema not in schemas:
            schemas[schema] = writer.register_schema(*schema)
        if (topic, encoding) not in channels:
            channels[topic, encoding] = writer.register_channel(topic, encoding, schemas[schema])
        writer.add_message(channels[topic, encoding], log_time, payload, log_time)
    for name, values in metadata.items():
        writer.add_metadata(name, values)
    writer.finish()
    return stream.getvalue()


def craft(data: bytes, kind: str, topic: str, index: int, rng_bytes: bytes) -> bytes:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from google.protobuf.struct_pb2 import Struct

    records, metadata = load_records(data)
    meta = metadata["episode"]
    of_topic = [r for r in records if r[0] == topic]
    record = of_topic[index % len(of_topic)]
    if kind == "drop_message":
        records.remove(record)
    elif kind == "duplicate_message":
        records.insert(records.index(record), list(record))
    elif kind in ("drop_field", "ragged_vector", "string_value"):
        if topic.startswith("/camera"):
            topic = "/robot/state"
            record = [r for r in records if r[0] == topic][index % 5]
        msg = Struct.FromString(record[4])
        field = FIELDS[topic]
        if kind == "drop_field":
            del msg[field]
        elif kind == "ragged_vector" and topic != "/task/step":
            msg[field].append(0.5)
        else:
            msg[field] = "not a number"
        record[4] = msg.SerializeToString()
    elif kind in ("garbage_image", "resized_image"):
        if not topic.startswith("/camera"):
            topic = "/camera/base"
            record = [r for r in records if r[0] == topic][index % 5]
        msg = CompressedImage.FromString(record[4])
        if kind == "garbage_image":
            msg.data = rng_bytes * 8
        else:
            buf = io.BytesIO()
            Image.new("RGB", (9, 8), (1, 2, 3)).save(buf, format="PNG")
            msg.data = buf.getvalue()
        record[4] = msg.SerializeToString()
    elif kind == "drop_channel":
        records = [r for r in records if r[0] != topic]
    elif kind == "drop_all_actions":
        records = [r for r in records if r[0] != "/action"]
        meta["length"] = "0"
    elif kind == "json_encoding":
        for r in records:
            if r[0] == topic:
                r[2] = "json"
    elif kind == "meta_drop_key":
        del meta[("task", "length", "views", "format_version")[index % 4]]
    elif kind == "meta_length":
        meta["length"] = json.dumps(json.loads(meta["length"]) + 1 + index % 3)
    elif kind == "meta_version":
        meta["format_version"] = json.dumps(str(2 + index % 5))
    elif kind == "meta_views":
        meta["views"] = json.dumps([["/camera/base"], [], ["/camera/top"], "/camera/base"][index % 4])
    else:
        raise ValueError(kind)
    return encode_records(records, metadata)


# -- the tests ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def original(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    return folder, *write_original(folder)


def test_the_reencoder_is_faithful(original):
    """Guard for the crafted-file test: re-encoding unchanged records gives the same episode."""
    folder, data, decoded = original
    path = folder / "episode_000001.mcap"
    path.write_bytes(encode_records(*load_records(data)))
    assert same_episode(read_episode(path), decoded)


FUZZ_EXAMPLES = 1500


def test_byte_mutations_are_refused_or_harmless(original):
    folder, data, decoded = original
    tally = collections.Counter()

    @settings(max_examples=FUZZ_EXAMPLES, derandomize=True, database=None, deadline=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(kind=st.sampled_from(BYTE_MUTATIONS), offset=st.integers(0, len(data) - 1),
           payload=st.binary(min_size=1, max_size=16))
    def check(kind, offset, payload):
        tally[kind, classify(folder / "episode_000002.mcap", mutate_bytes(data, kind, offset, payload), data,
                             decoded)] += 1

    check()
    outcomes = collections.Counter(outcome for _, outcome in tally.elements())
    print(f"byte mutations: {sum(tally.values())} inputs, {dict(outcomes)}")
    assert sum(tally.values()) >= FUZZ_EXAMPLES
    assert outcomes["rejected"] > FUZZ_EXAMPLES // 2  # most bytes carry content
    for kind in ("truncate", "flip_bit", "xor_block"):
        assert tally[kind, "rejected"] > 0


def test_crafted_files_are_refused_or_harmless(original):
    folder, data, decoded = original
    tally = collections.Counter()

    @settings(max_examples=300, derandomize=True, database=None, deadline=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(kind=st.sampled_from(CRAFTED), topic=st.sampled_from(TOPICS), index=st.integers(0, 20),
           rng_bytes=st.binary(min_size=1, max_size=8))
    def check(kind, topic, index, rng_bytes):
        tally[kind, classify(folder / "episode_000003.mcap", craft(data, kind, topic, index, rng_bytes), data,
                             decoded)] += 1

    check()
    print(f"crafted files: {sum(tally.values())} inputs, {dict(collections.Counter(o for _, o in tally.elements()))}")
    rejected = {kind for kind, outcome in tally if outcome == "rejected"}
    assert rejected == set(CRAFTED), set(CRAFTED) - rejected  # every kind of breakage seen and refused


@pytest.mark.parametrize("kind, problem", [
    ("drop_all_actions", "zero-length episode"), ("drop_channel", r"missing channel\(s\) \['/expert/action'\]"),
    ("meta_version", "episode format version '2', this code reads '1'"), ("json_encoding", "message encoding 'json'"),
    ("ragged_vector", "malformed episode content"), ("resized_image", "frames of different sizes"),
])
def test_crafted_file_errors_say_what_is_wrong(original, kind, problem):
    folder, data, _ = original
    path = folder / f"episode_{CRAFTED.index(kind) + 10:06d}.mcap"
    path.write_bytes(craft(data, kind, "/expert/action", 0, b"x"))
    with pytest.raises(EpisodeFileError, match=problem) as err:
        read_episode(path)
    assert str(err.value).startswith(str(path))


def test_zero_length_episode_is_refused_on_write(tmp_path):
    empty = synthetic_episode()[:0]
    with pytest.raises(EpisodeFileError, match="zero-length episode") as err:
        write_episode(tmp_path / "episode_000000.mcap", empty, {"task": "PutBackBlock-v1"})
    assert "episode_000000.mcap" in str(err.value)
    assert not list(tmp_path.iterdir())  # nothing written, not even a temporary file


@pytest.mark.skipif("NATIVEMEM_FUZZ_INPUTS" not in os.environ, reason="long fuzz run: set NATIVEMEM_FUZZ_INPUTS")
def test_long_fuzz_run_tally(tmp_path):
    """Seeded random byte mutations (PNG and JPEG episodes) and crafted files; prints one row per input kind
    with how many were rejected, harmless (decoded to the original), unchanged (no real input) or FAILED
    (silently accepted, or a raw exception), and fails if any FAILED."""
    inputs = int(os.environ["NATIVEMEM_FUZZ_INPUTS"])
    crafted = int(os.environ.get("NATIVEMEM_FUZZ_CRAFTED", "2000"))
    seed = int(os.environ.get("NATIVEMEM_FUZZ_SEED", "0"))
    rng = random.Random(seed)
    tally: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    failures = []
    began = time.perf_counter()
    for image_format in ("png", "jpeg"):
        sub = tmp_path / image_format
        sub.mkdir()
        data, original_episode = write_original(sub, image_format)
        target = sub / "episode_000001.mcap"
        for _ in range(inputs):
            kind = rng.choice(BYTE_MUTATIONS)
            offset, payload = rng.randrange(len(data)), rng.randbytes(rng.randint(1, 16))
            try:
                outcome = classify(target, mutate_bytes(data, kind, offset, payload), data, original_episode)
            except AssertionError as err:
                outcome = "FAILED"
                failures.append({"format": image_format, "kind": kind, "offset": offset, "payload": payload.hex(),
                                 "error": str(err)})
            tally[f"{image_format} {kind}"][outcome] += 1
    data, original_episode = write_original(tmp_path, "png")
    target = tmp_path / "episode_000002.mcap"
    for _ in range(crafted):
        kind, topic, index = rng.choice(CRAFTED), rng.choice(TOPICS), rng.randrange(21)
        try:
            outcome = classify(target, craft(data, kind, topic, index, rng.randbytes(4)), data, original_episode)
        except AssertionError as err:
            outcome = "FAILED"
            failures.append({"crafted": kind, "topic": topic, "index": index, "error": str(err)})
        tally[f"crafted {kind}"][outcome] += 1
    total = collections.Counter()
    for counts in tally.values():
        total.update(counts)
    outcomes = ("rejected", "harmless", "unchanged", "FAILED")
    print("\n| input | " + " | ".join(outcomes) + " |")
    print("|---|" + "---|" * len(outcomes))
    for name in sorted(tally):
        print(f"| {name} | " + " | ".join(str(tally[name][o]) for o in outcomes) + " |")
    print("| **all** | " + " | ".join(f"**{total[o]}**" for o in outcomes) + " |")
    print(f"{sum(total.values())} inputs in {time.perf_counter() - began:.0f} s (seed {seed}); silently accepted "
          f"or escaped: {total['FAILED']}")
    if "NATIVEMEM_FUZZ_JSON" in os.environ:
        Path(os.environ["NATIVEMEM_FUZZ_JSON"]).write_text(json.dumps(
            {"seed": seed, "total": dict(total), "by_input": {k: dict(v) for k, v in tally.items()},
             "failures": failures}, indent=2))
    assert not failures, failures[:10]
