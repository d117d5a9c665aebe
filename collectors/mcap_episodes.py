"""One episode per MCAP file, readable in Foxglove and with the plain ``mcap`` reader.

Channels (all protobuf):

=====================  =========================  =====================================
topic                  schema                     content
=====================  =========================  =====================================
/camera/base           foxglove.CompressedImage   base camera, frames 0..T (PNG or JPEG)
/camera/wrist          foxglove.CompressedImage   wrist camera, frames 0..T
/robot/state           google.protobuf.Struct     proprioception, frames 0..T
/action                google.protobuf.Struct     executed action, steps 0..T-1
/expert/action         google.protobuf.Struct     expert label, steps 0..T-1 (if any)
/label/scene           google.protobuf.Struct     scene labels (where things are, metres; see
                                                  envs/privileged.py), frames 0..T-1 (if any)
/task/step             google.protobuf.Struct     stage, success, fail, done flags after reset
                                                  (t=0) and each step's outcome and reward
/task/events           foxglove.Log               instruction, stage changes, success/fail
/sim/state             google.protobuf.BytesValue the env state, frames 0..T (if any; see below)
=====================  =========================  =====================================

``/sim/state`` holds, per frame, ``env.get_state()`` of the simulator (ManiSkill's
flat state vector: 13 numbers per non-static actor (pose, velocities), then each
articulation's root pose, velocities, qpos and qvel; a memory task appends its
progress, ``envs/tasks/common.py``) as little-endian float32 bytes, ``sim_state_dim``
(metadata) of them. ``env.set_state(vector)`` of an env made with the episode's
task and ``env_kwargs`` restores that moment, physics and progress alike, so the
file can be replayed or re-rendered (``collectors/replay.py``). It is read back as
``("sim", "state")`` (and ``("next", "sim", "state")``); files written without it
read as before, without that key.

Frame ``t`` is logged at simulation time ``t / control_freq``; the outcome of
step ``t`` at the time of frame ``t + 1``. The episode metadata (task id, seed,
env kwargs, controller, control frequency, package versions, the views and
topics written) is an MCAP metadata record named ``episode``. Chunks carry their
CRC and the data section its own (which covers the metadata record); a file that
is damaged, crafted or incomplete in any way is refused by ``read_episode`` with
an ``EpisodeFileError`` naming it (tests/test_fuzz_mcap.py, docs/RELIABILITY.md).

The same episode and metadata give the same bytes in every process: messages are
serialized deterministically (a Struct's fields sorted), the times come from the
step index, and the metadata keys and JSON values are sorted.
"""

from __future__ import annotations

import io
import json
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import torch
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf.struct_pb2 import Struct
from google.protobuf.wrappers_pb2 import BytesValue
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.well_known import MessageEncoding
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import register_schema
from PIL import Image
from tensordict import NonTensorStack, TensorDict, TensorDictBase

from .disk import write_bytes

CAMERA_TOPICS = {("observation", "image"): "/camera/base", ("observation", "wrist_image"): "/camera/wrist"}
STATE_TOPIC, ACTION_TOPIC, EXPERT_TOPIC = "/robot/state", "/action", "/expert/action"
SCENE_TOPIC, SCENE_KEY = "/label/scene", ("label", "scene")
STEP_TOPIC, EVENT_TOPIC = "/task/step", "/task/events"
SIM_STATE_TOPIC, SIM_STATE_KEY = "/sim/state", ("sim", "state")
SCHEMAS = {
    "/camera/base": "foxglove.CompressedImage", "/camera/wrist": "foxglove.CompressedImage",
    STATE_TOPIC: "google.protobuf.Struct", ACTION_TOPIC: "google.protobuf.Struct",
    EXPERT_TOPIC: "google.protobuf.Struct", SCENE_TOPIC: "google.protobuf.Struct", STEP_TOPIC: "google.protobuf.Struct", EVENT_TOPIC: "foxglove.Log",
    SIM_STATE_TOPIC: "google.protobuf.BytesValue",
}
REQUIRED_TOPICS = (STATE_TOPIC, ACTION_TOPIC, STEP_TOPIC, EVENT_TOPIC)
STEP_FIELDS = {"reward": torch.float32, "stage": torch.int64, "success": torch.bool, "fail": torch.bool,
               "done": torch.bool, "terminated": torch.bool, "truncated": torch.bool}
FORMAT_VERSION = "1"
PACKAGES = ("nativemem_rl", "torch", "torchrl", "tensordict", "mani_skill", "sapien", "mcap")


class EpisodeFileError(ValueError):
    """A dataset file that cannot be read as an episode; the message names the file."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = str(path), problem


def package_versions() -> dict:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name.replace("_", "-"))
        except importlib_metadata.PackageNotFoundError:
            try:
                versions[name] = importlib_metadata.version(name)
            except importlib_metadata.PackageNotFoundError:
                versions[name] = "unknown"
    return versions


def _ns(step: int, control_freq: float) -> int:
    return int(round(step * 1e9 / control_freq))


def _struct(**fields) -> Struct:
    msg = Struct()
    msg.update({k: (v.tolist() if isinstance(v, (torch.Tensor, np.ndarray)) else v) for k, v in fields.items()})
    return msg


def _encode_image(chw: torch.Tensor, fmt: str, quality: int) -> bytes:
    buf = io.BytesIO()
    img = Image.fromarray(chw.permute(1, 2, 0).cpu().numpy())
    if fmt == "png":
        img.save(buf, format="PNG", compress_level=1)
    else:
        img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def write_episode(path: str | Path, episode: TensorDictBase, meta: dict, *, image_format: str = "png",
                  jpeg_quality: int = 90) -> Path:
    """Write one episode ([T] TensorDict, time-major, no privileged keys) atomically.

    The episode is encoded in memory, so its exact size is checked against the free space before anything
    is written (``disk.write_bytes``); the file appears under its final name only once complete and
    synced: it is written to a temporary name in the same folder and renamed. A full disk is a
    ``DiskFullError`` naming the file and its size, with no partial file left.
    """
    if image_format not in ("png", "jpeg"):
        raise ValueError(f"image_format must be 'png' or 'jpeg', got {image_format!r}")
    path = Path(path)
    if episode.ndim != 1 or episode.shape[0] < 1:
        raise EpisodeFileError(path, f"not written: an episode needs shape [T>=1], got {list(episode.shape)} "
                                     "(a zero-length episode holds no step)")
    freq = float(meta.get("control_freq", 20))
    length = episode.shape[0]
    stream = io.BytesIO()
    _write_file(stream, episode, meta, freq, length, image_format, jpeg_quality)
    return write_bytes(path, stream.getvalue(), what="episode file")


def _write_file(stream, episode: TensorDictBase, meta: dict, freq: float, length: int, image_format: str,
                jpeg_quality: int) -> None:
    # enable_data_crcs: the metadata and header records sit outside the chunks, whose own CRCs
    # do not cover them; without the data-section CRC a flipped byte there is read silently.
    writer = Writer(stream, enable_data_crcs=True)
    writer.start(profile="", library="nativemem_rl")
    channels = {}

    def channel(topic, cls):
        if topic not in channels:
            schema_id = register_schema(writer, cls)
            channels[topic] = writer.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf,
                                                      schema_id=schema_id)
        return channels[topic]

    def put(topic, cls, msg, step):
        t = _ns(step, freq)
        # deterministic: a Struct's fields (a protobuf map) in sorted order, not in the process's hash order,
        # so the same episode gives the same bytes in every process (a rebuild sees it unchanged)
        writer.add_message(channel(topic, cls), log_time=t, publish_time=t,
                           data=msg.SerializeToString(deterministic=True))

    keys = episode.keys(include_nested=True)
    for key, topic in CAMERA_TOPICS.items():
        if key not in keys:
            continue
        frames = torch.cat([episode.get(key), episode.get(("next", *key))[-1:]])
        for t, frame in enumerate(frames):
            msg = CompressedImage(frame_id=topic.rsplit("/", 1)[1], format=image_format,
                                  data=_encode_image(frame, image_format, jpeg_quality))
            msg.timestamp.FromNanoseconds(_ns(t, freq))
            put(topic, CompressedImage, msg, t)
    states = torch.cat([episode.get(("observation", "state")), episode.get(("next", "observation", "state"))[-1:]])
    for t, state in enumerate(states):
        put(STATE_TOPIC, Struct, _struct(state=state.double()), t)
    for t, action in enumerate(episode.get("action")):
        put(ACTION_TOPIC, Struct, _struct(action=action.double()), t)
    if ("expert", "action") in keys:
        for t, action in enumerate(episode.get(("expert", "action"))):
            put(EXPERT_TOPIC, Struct, _struct(action=action.double()), t)
    if SCENE_KEY in keys:
        for t, labels in enumerate(episode.get(SCENE_KEY)):
            put(SCENE_TOPIC, Struct, _struct(scene=labels.double()), t)
    sim_state_dim = None
    if SIM_STATE_KEY in keys:
        sim = torch.cat([episode.get(SIM_STATE_KEY), episode.get(("next", *SIM_STATE_KEY))[-1:]])
        sim_state_dim = sim.shape[-1]
        for t, state in enumerate(sim.float().cpu().numpy().astype("<f4")):
            put(SIM_STATE_TOPIC, BytesValue, BytesValue(value=state.tobytes()), t)
    nxt = episode.get("next")
    # message 0 is the state after reset (root of step 0), message t+1 the outcome of step t
    first = {k: episode.get(k)[0].reshape(()).item() if k in episode.keys() else 0 for k in STEP_FIELDS}
    put(STEP_TOPIC, Struct, _struct(**first), 0)
    for t in range(length):
        put(STEP_TOPIC, Struct, _struct(**{k: nxt.get(k)[t].reshape(()).item() for k in STEP_FIELDS}), t + 1)

    def event(text, step):
        msg = Log(level=Log.INFO, message=text, name="task")
        msg.timestamp.FromNanoseconds(_ns(step, freq))
        put(EVENT_TOPIC, Log, msg, step)

    event(f"instruction: {meta.get('instruction', '')}", 0)
    stages = nxt.get("stage").reshape(-1)
    previous = int(episode.get("stage").reshape(-1)[0]) if "stage" in episode.keys() else 0
    for t, stage in enumerate(stages.tolist()):
        if stage != previous:
            event(f"stage: S{stage}", t + 1)
            previous = stage
    if bool(nxt.get("success")[-1]):
        event("success", length)
    elif bool(nxt.get("fail")[-1]):
        event("fail", length)
    # what this file holds wins over ``meta`` (which may be the metadata of an episode read back)
    full_meta = {"packages": package_versions(), **meta, "format_version": FORMAT_VERSION, "length": length,
                 "image_format": image_format, "views": [CAMERA_TOPICS[k] for k in CAMERA_TOPICS if k in keys],
                 "topics": sorted(channels), **({"sim_state_dim": sim_state_dim} if sim_state_dim else {})}
    writer.add_metadata("episode", {k: json.dumps(full_meta[k], sort_keys=True) for k in sorted(full_meta)})
    writer.finish()


def _decode_image(msg, path, topic) -> torch.Tensor:
    try:
        arr = np.array(Image.open(io.BytesIO(msg.data)).convert("RGB"))
    except Exception as err:  # noqa: BLE001 - any decoder failure means a corrupt frame
        raise EpisodeFileError(path, f"channel {topic}: undecodable {msg.format!r} image ({err})") from err
    return torch.from_numpy(arr).permute(2, 0, 1).contiguous()


def _reader(data: bytes) -> NonSeekingReader:
    # Read from memory: a corrupt length field then yields a short read (an error) instead of a
    # file read that allocates the gigabytes it asks for; no record can be longer than the file.
    return NonSeekingReader(io.BytesIO(data), validate_crcs=True, record_size_limit=max(1, len(data)))


def read_episode(path: str | Path) -> tuple[TensorDict, dict]:
    """Read an episode back as the [T] TensorDict it was written from, plus its metadata.

    Anything that is not a whole, well-formed episode raises ``EpisodeFileError`` naming the
    file and the problem; no other exception type escapes for a bad file.
    """
    return _read(Path(path), images=True)


def check_episode(path: str | Path) -> dict:
    """Validate a whole episode file as ``read_episode`` does (every record read and CRC-checked, schemas,
    channels, message counts and vectors checked) without decoding its images; -> its metadata."""
    return _read(Path(path), images=False)[1]


def _read(path: Path, *, images: bool) -> tuple[TensorDict, dict]:
    if not path.is_file():
        raise EpisodeFileError(path, "no such file")
    messages: dict[str, list] = {}
    meta_raw = None
    decoders = DecoderFactory()
    try:
        data = path.read_bytes()
        for schema, channel, message in _reader(data).iter_messages():
            want = SCHEMAS.get(channel.topic)
            if want is None:
                continue
            if schema is None or schema.name != want:
                raise EpisodeFileError(path, f"channel {channel.topic} has schema "
                                             f"{getattr(schema, 'name', None)!r}, expected {want!r}")
            decoder = decoders.decoder_for(channel.message_encoding, schema)
            if decoder is None:
                raise EpisodeFileError(path, f"channel {channel.topic} has message encoding "
                                             f"{channel.message_encoding!r}, expected 'protobuf'")
            messages.setdefault(channel.topic, []).append(decoder(message.data))
        for record in _reader(data).iter_metadata():
            if record.name == "episode":
                meta_raw = record.metadata
    except EpisodeFileError:
        raise
    except (McapError, EOFError, ValueError, KeyError, OSError) as err:
        raise EpisodeFileError(path, f"corrupt or truncated MCAP ({type(err).__name__}: {err})") from err
    except Exception as err:  # noqa: BLE001 - protobuf/zstd/struct raise many types on flipped bytes
        raise EpisodeFileError(path, f"corrupt MCAP ({type(err).__name__}: {err})") from err
    if meta_raw is None:
        raise EpisodeFileError(path, "episode metadata record missing")
    meta = _parse_metadata(path, meta_raw)
    try:
        return _episode_from_messages(path, messages, meta, images=images), meta
    except EpisodeFileError:
        raise
    except Exception as err:  # noqa: BLE001 - well-formed records, malformed content (a crafted file)
        raise EpisodeFileError(path, f"malformed episode content ({type(err).__name__}: {err})") from err


def _parse_metadata(path: Path, raw: dict) -> dict:
    try:
        meta = {k: json.loads(v) for k, v in raw.items()}
    except json.JSONDecodeError as err:
        raise EpisodeFileError(path, f"episode metadata is not valid JSON ({err})") from err
    if meta.get("format_version") != FORMAT_VERSION:
        raise EpisodeFileError(path, f"episode format version {meta.get('format_version')!r}, "
                                     f"this code reads {FORMAT_VERSION!r}")
    missing = [k for k in ("task", "length", "views") if k not in meta]
    if missing:
        raise EpisodeFileError(path, f"episode metadata lacks {missing}")
    if not isinstance(meta["task"], str) or isinstance(meta["length"], bool) or not isinstance(meta["length"], int):
        raise EpisodeFileError(path, f"episode metadata task {meta['task']!r} / length {meta['length']!r} "
                                     "are not a string and an integer")
    return meta


def _episode_from_messages(path: Path, messages: dict, meta: dict, *, images: bool = True) -> TensorDict:
    views = meta.get("views", [])
    if not isinstance(views, list) or any(v not in CAMERA_TOPICS.values() for v in views):
        raise EpisodeFileError(path, f"metadata views {views!r} are not a list of {list(CAMERA_TOPICS.values())}")
    if ACTION_TOPIC not in messages and meta["length"] == 0:
        raise EpisodeFileError(path, "zero-length episode: metadata length 0 and no /action message "
                                     "(an episode needs >= 1 step)")
    # "topics" lists every channel written (older files lack it): a dropped optional channel is caught too
    missing = [t for t in dict.fromkeys([*REQUIRED_TOPICS, *views, *meta.get("topics", [])]) if t not in messages]
    if missing:
        raise EpisodeFileError(path, f"missing channel(s) {missing}")
    unlisted = [t for t in CAMERA_TOPICS.values() if t in messages and t not in views]
    if unlisted:
        raise EpisodeFileError(path, f"camera channel(s) {unlisted} are not in the metadata views {views}")
    length = len(messages[ACTION_TOPIC])
    if meta.get("length") != length:
        raise EpisodeFileError(path, f"episode length {length} does not match metadata length {meta.get('length')}")
    counts = {t: len(messages[t]) for t in [STATE_TOPIC, *views]}
    counts[STEP_TOPIC] = len(messages[STEP_TOPIC])
    if EXPERT_TOPIC in messages:
        counts[EXPERT_TOPIC] = len(messages[EXPERT_TOPIC]) + 1
    if SCENE_TOPIC in messages:
        counts[SCENE_TOPIC] = len(messages[SCENE_TOPIC]) + 1
    if SIM_STATE_TOPIC in messages:
        counts[SIM_STATE_TOPIC] = len(messages[SIM_STATE_TOPIC])
    bad = {t: c for t, c in counts.items() if c != length + 1}
    if bad:
        raise EpisodeFileError(path, f"message counts {bad} do not match {length} steps")

    def vectors(topic, field):
        values = torch.tensor([list(m[field]) for m in messages[topic]], dtype=torch.float32)
        if values.ndim != 2:
            raise EpisodeFileError(path, f"channel {topic}: field {field!r} is not one vector per message")
        return values

    td = TensorDict({}, batch_size=[length])
    nxt = TensorDict({}, batch_size=[length])
    for key, topic in CAMERA_TOPICS.items():
        if topic in views and images:
            frames = [_decode_image(m, path, topic) for m in messages[topic]]
            sizes = sorted({tuple(f.shape) for f in frames})
            if len(sizes) != 1:
                raise EpisodeFileError(path, f"channel {topic}: frames of different sizes {sizes}")
            frames = torch.stack(frames)
            td.set(key, frames[:-1])
            nxt.set(key, frames[1:])
    states = vectors(STATE_TOPIC, "state")
    td.set(("observation", "state"), states[:-1])
    nxt.set(("observation", "state"), states[1:])
    td.set("action", vectors(ACTION_TOPIC, "action"))
    if EXPERT_TOPIC in messages:
        td.set(("expert", "action"), vectors(EXPERT_TOPIC, "action"))
    if SCENE_TOPIC in messages:
        td.set(SCENE_KEY, vectors(SCENE_TOPIC, "scene"))
    if SIM_STATE_TOPIC in messages:
        dim = meta.get("sim_state_dim")
        if any(len(m.value) != 4 * dim for m in messages[SIM_STATE_TOPIC]) if isinstance(dim, int) else True:
            raise EpisodeFileError(path, f"channel {SIM_STATE_TOPIC}: messages are not {dim!r} float32 numbers each "
                                         "(metadata sim_state_dim)")
        sim = torch.from_numpy(np.stack([np.frombuffer(m.value, dtype="<f4") for m in messages[SIM_STATE_TOPIC]])
                               .astype(np.float32))
        td.set(SIM_STATE_KEY, sim[:-1])
        nxt.set(SIM_STATE_KEY, sim[1:])
    for name, dtype in STEP_FIELDS.items():
        values = torch.tensor([m[name] for m in messages[STEP_TOPIC]], dtype=torch.float64).to(dtype)
        nxt.set(name, values[1:].reshape(length, 1))
        if name != "reward":
            td.set(name, values[:-1].reshape(length, 1))
    td.set("next", nxt)
    td.set("language_instruction", NonTensorStack.from_list([meta.get("instruction", "")] * length))
    return td


def read_metadata(path: str | Path) -> dict:
    """Only the episode metadata record (cheap: no images decoded)."""
    path = Path(path)
    try:
        raw = None
        for record in _reader(path.read_bytes()).iter_metadata():
            if record.name == "episode":
                raw = record.metadata
                break
    except Exception as err:  # noqa: BLE001
        raise EpisodeFileError(path, f"corrupt or truncated MCAP ({type(err).__name__}: {err})") from err
    if raw is None:
        raise EpisodeFileError(path, "episode metadata record missing")
    return _parse_metadata(path, raw)
