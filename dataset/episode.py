"""Reading one recorded episode (MCAP + sidecar) for conversion: timestamps first, images on demand.

Pass 1 (`read_episode`) reads every message once, keeping only what is small: the timestamps of every stream,
the arm, gripper and teleop samples as arrays, and the metadata. Images stay in the file; pass 2
(`Episode.frames`) decodes exactly the frames the 30 Hz grid asks for, in order, so memory does not grow with
the episode's length.

Damaged input gets an `EpisodeError` naming the file and what is wrong with it. A truncated episode (no
footer, e.g. the recorder was killed) is recovered first, in place with the original kept aside, and says so.
Every channel of a required topic must carry its protobuf schema; a sample holding a non-finite number (a
sensor glitch) is dropped with a warning, so the gap policy decides about the hole instead of a NaN reaching the
dataset; the frames of an image stream must all have one size.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from collect.geometry import quat_xyzw_to_matrix, rotation_6d
from collect.recorder.episode import read_sidecar
from collect.recorder.messages import decode_image
from collect.recorder.recover import RecoveryError, recover, scan

IMAGE_TOPICS = {"front": "/front/image", "wrist": "/wrist/image", "tactile": "/tactile/image"}
REQUIRED_SCHEMAS = {
    "/front/image": "foxglove.CompressedImage",
    "/wrist/image": "foxglove.CompressedImage",
    "/tactile/image": "foxglove.CompressedImage",
    "/arm/state": "vtam.ArmState",
    "/gripper/state": "vtam.GripperState",
    "/teleop/command": "vtam.TeleopCommand",
}


class EpisodeError(ValueError):
    """An episode file cannot be converted; the message names the file and the problem."""


@dataclass
class Stream:
    """Timestamps of one stream, sorted by capture time; `position[i]` is sample i's place in file order."""

    capture_ns: np.ndarray
    receive_ns: np.ndarray
    seq: np.ndarray
    position: np.ndarray
    reordered: int = 0  # samples whose capture time went backwards in file order (sorted here)

    @classmethod
    def build(cls, capture: list[int], receive: list[int], seq: list[int]) -> Stream:
        c = np.asarray(capture, dtype=np.int64)
        order = np.argsort(c, kind="stable")
        backwards = int(np.sum(np.diff(c) < 0)) if len(c) > 1 else 0
        return cls(
            capture_ns=c[order],
            receive_ns=np.asarray(receive, dtype=np.int64)[order],
            seq=np.asarray(seq, dtype=np.int64)[order],
            position=order.astype(np.int64),
            reordered=backwards,
        )


@dataclass
class Episode:
    path: Path
    metadata: dict[str, dict[str, str]]  # MCAP metadata records by name ("episode", "outcome", "sync")
    sidecar: dict[str, Any] | None
    streams: dict[str, Stream]  # front, wrist, tactile, arm, gripper, teleop
    arm: dict[str, np.ndarray]  # joints (N,6), velocities (N,6), tcp_position (N,3), tcp_rot6d (N,6)
    gripper: dict[str, np.ndarray]  # position (N,), target (N,)
    teleop: dict[
        str, np.ndarray
    ]  # tcp_position (N,3), tcp_rot6d (N,6), gripper (N,), sent_joints (N,6) NaN=rejected
    recovered: str | None = None  # what recovery did, when the file was truncated
    tactile_reference: np.ndarray | None = None  # the calibration frame stored in the episode, if any
    warnings: list[str] = field(default_factory=list)

    @property
    def task(self) -> str:
        return str(self.info.get("task") or "")

    @property
    def info(self) -> dict[str, Any]:
        if self.sidecar and isinstance(self.sidecar.get("episode"), dict):
            return dict(self.sidecar["episode"])
        return dict(self.metadata.get("episode", {}))

    @property
    def outcome(self) -> dict[str, Any]:
        """The latest label: the sidecar (which the app edits during review) wins over the MCAP's record."""
        if self.sidecar and isinstance(self.sidecar.get("outcome"), dict):
            return dict(self.sidecar["outcome"])
        raw = self.metadata.get("outcome", {})
        success = {"success": True, "failure": False}.get(raw.get("success", ""))
        return {"success": success, "notes": raw.get("notes", ""), "stop_reason": raw.get("stop_reason", "")}

    @property
    def sync(self) -> dict[str, Any] | None:
        report = self.metadata.get("sync", {}).get("report")
        if report:
            try:
                value = json.loads(report)
            except ValueError:
                return None
            return value if isinstance(value, dict) else None
        if self.sidecar and isinstance(self.sidecar.get("sync"), dict):
            return dict(self.sidecar["sync"])
        return None

    def frames(self, stream: str, indices: Sequence[int]) -> Iterator[np.ndarray]:
        """Decode the frames of `stream` at `indices` (into the capture-sorted samples), in that order."""
        positions = self.streams[stream].position
        return decode_frames(self.path, IMAGE_TOPICS[stream], [int(positions[i]) for i in indices])


def decode_frames(path: Path, topic: str, positions: Sequence[int]) -> Iterator[np.ndarray]:
    """Decode the images of `topic` at `positions` (their order in the file), yielding them in that order."""
    for frames in decode_ticks(path, {topic: positions}):
        yield frames[topic]


def decode_ticks(path: Path, positions: Mapping[str, Sequence[int]]) -> Iterator[dict[str, np.ndarray]]:
    """Per tick, the decoded image of every topic at the given file positions (all topics equally long).

    One front-to-back pass over all the topics together (the chunks are read once, not once per topic),
    holding back only payloads wanted later than their place in the file; a frame wanted again soon after
    (a slower stream on a faster grid takes some frames twice) is decoded once.
    """
    wanted = {topic: [int(p) for p in pos] for topic, pos in positions.items()}
    ticks = {len(w) for w in wanted.values()}
    if len(ticks) > 1:
        raise ValueError("every topic needs one position per tick")
    count = ticks.pop() if ticks else 0
    if count == 0:
        return
    needed = {topic: set(w) for topic, w in wanted.items()}
    pending: dict[str, dict[int, bytes]] = {topic: {} for topic in wanted}
    recent: dict[str, dict[int, np.ndarray]] = {topic: {} for topic in wanted}
    seen = dict.fromkeys(wanted, -1)
    sizes: dict[str, tuple[int, tuple[int, ...]]] = {}  # topic -> (first frame decoded, its shape)
    with path.open("rb") as f:
        reader = make_reader(f)
        messages = reader.iter_messages(topics=list(wanted), log_time_order=True)
        for tick in range(count):
            out: dict[str, np.ndarray] = {}
            for topic, keys in wanted.items():
                key = keys[tick]
                if key in recent[topic]:
                    out[topic] = recent[topic][key]
                    continue
                while key not in pending[topic]:
                    try:
                        _, channel, message = next(messages)
                    except StopIteration:
                        raise EpisodeError(f"{path}: {topic} ended before its frame {key}") from None
                    other = channel.topic
                    seen[other] += 1
                    if seen[other] in needed[other]:
                        pending[other][seen[other]] = message.data
                try:
                    frame = _decode_compressed(pending[topic].pop(key))
                except ValueError as e:
                    raise EpisodeError(f"{path}: {topic} frame {key} is damaged: {e}") from e
                first, shape = sizes.setdefault(topic, (key, frame.shape))
                if frame.shape != shape:
                    raise EpisodeError(
                        f"{path}: {topic} frames differ in size (frame {first} is {_size(shape)}, frame {key} "
                        f"{_size(frame.shape)}); one stream must keep one image size"
                    )
                cache = recent[topic]
                cache[key] = frame
                if len(cache) > 4:
                    del cache[next(iter(cache))]
                out[topic] = frame
            yield out


def _size(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}x{shape[0]}" if len(shape) >= 2 else str(shape)


def _decode_compressed(payload: bytes) -> np.ndarray:
    """The RGB image of a serialized CompressedImage; ValueError if either layer does not decode."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from google.protobuf.message import DecodeError

    msg = CompressedImage()
    try:
        msg.ParseFromString(payload)
    except DecodeError as e:  # not a ValueError: without this it would escape as a crash
        raise ValueError(f"not a CompressedImage message ({e})") from e
    return decode_image(msg.data)


def read_episode(path: Path, *, recover_truncated: bool = True) -> Episode:
    """Pass 1 over an episode file; see the module docstring."""
    path = Path(path)
    if not path.is_file():
        raise EpisodeError(f"{path}: no such episode file")
    with path.open("rb") as f:
        head = f.read(8)
    if head != b"\x89MCAP0\r\n":
        raise EpisodeError(
            f"{path}: not an MCAP file (it does not start with the MCAP magic); is it an episode?"
        )
    recovered = None
    check = scan(path)
    if not check.complete:
        if not recover_truncated:
            raise EpisodeError(
                f"{path}: the file is incomplete ({check.error}); run `vtam record --recover {path}`"
            )
        try:
            report = recover(path)
        except (RecoveryError, OSError) as e:
            raise EpisodeError(f"{path}: incomplete and could not be recovered: {e}") from e
        recovered = report.summary()
    try:
        return _read(path, recovered)
    except EpisodeError as e:
        if recovered is None:
            raise
        raise EpisodeError(f"{e} (the file was damaged: {recovered})") from e
    except (McapError, OSError, ValueError, KeyError) as e:
        raise EpisodeError(
            f"{path}: cannot read it ({type(e).__name__}: {e}); the file may be damaged"
        ) from e


def _read(path: Path, recovered: str | None) -> Episode:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        if summary is None:
            raise EpisodeError(f"{path}: it has no summary section; run `vtam record --recover {path}`")
        _check_channels(path, summary)
        topics = {c.topic for c in summary.channels.values()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        warnings: list[str] = []
        reference = None
        if "/tactile/reference" in topics:
            for _, _, message in reader.iter_messages(topics=["/tactile/reference"]):
                try:
                    reference = _decode_compressed(message.data)  # the last one taken wins
                except ValueError as e:
                    warnings.append(f"tactile reference frame damaged, not used ({e})")
        times: dict[str, tuple[list[int], list[int], list[int]]] = {}
        arm: dict[str, list[Any]] = {"joints": [], "velocities": [], "tcp_position": [], "tcp_quat": []}
        grip: dict[str, list[Any]] = {"position": [], "target": []}
        tele: dict[str, list[Any]] = {"tcp_position": [], "tcp_quat": [], "gripper": [], "sent_joints": []}
        image_topics = set(IMAGE_TOPICS.values())
        stream_of = {t: t.split("/")[1] for t in REQUIRED_SCHEMAS}
        for name in stream_of.values():
            times[name] = ([], [], [])
        not_finite: dict[str, int] = {}  # samples dropped per stream
        columns: dict[str, list[Any]]
        wanted = list(REQUIRED_SCHEMAS)
        # images are only timed in this pass (no protobuf decode of the large payloads)
        for _, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
            topic = channel.topic
            name = stream_of[topic]
            if topic not in image_topics:
                decoded = _decode(topic, message.data, path)
                if topic == "/arm/state":
                    sample = {
                        "joints": _vec(decoded.joints, 6, path, topic),
                        "velocities": _vec(decoded.joint_velocities, 6, path, topic),
                        "tcp_position": _vec(decoded.tcp_position, 3, path, topic),
                        "tcp_quat": _vec(decoded.tcp_orientation, 4, path, topic),
                    }
                    columns = arm
                elif topic == "/gripper/state":
                    sample = {"position": decoded.position, "target": decoded.target}
                    columns = grip
                else:
                    sample = {
                        "tcp_position": _vec(decoded.tcp_position, 3, path, topic),
                        "tcp_quat": _vec(decoded.tcp_orientation, 4, path, topic),
                        "gripper": decoded.gripper,
                    }
                    if len(decoded.sent_joints):
                        sample["sent_joints"] = _vec(decoded.sent_joints, 6, path, topic)
                    columns = tele
                if not all(np.isfinite(v).all() for v in sample.values()):
                    not_finite[name] = not_finite.get(name, 0) + 1
                    continue
                if columns is tele:  # NaN: the driver rejected the command and sent nothing
                    sample.setdefault("sent_joints", [np.nan] * 6)
                for key, value in sample.items():
                    columns[key].append(value)
            t = times[name]
            t[0].append(message.publish_time)
            t[1].append(message.log_time)
            t[2].append(message.sequence)
    streams = {name: Stream.build(*t) for name, t in times.items()}
    episode = Episode(
        path=path,
        metadata=metadata,
        sidecar=read_sidecar(path),
        streams=streams,
        arm=_sorted(streams["arm"], arm),
        gripper=_sorted(streams["gripper"], {k: np.asarray(v, float) for k, v in grip.items()}),
        teleop=_sorted(streams["teleop"], tele),
        recovered=recovered,
        tactile_reference=reference,
        warnings=warnings,
    )
    for name, stream in streams.items():
        if len(stream.capture_ns) == 0:
            dropped = f" ({not_finite[name]} dropped for non-finite values)" if name in not_finite else ""
            raise EpisodeError(
                f"{path}: stream {name} has no samples{dropped}; check that the device was streaming"
            )
        if stream.reordered:
            episode.warnings.append(f"{name}: {stream.reordered} capture times went backwards (sorted)")
    for name, count in not_finite.items():
        episode.warnings.append(f"{name}: {count} sample(s) holding NaN or infinity dropped")
    return episode


def _check_channels(path: Path, summary: Any) -> None:
    """Every channel of a required topic carries protobuf messages of its schema (a topic may have several
    channels; their messages are merged, so each must be right)."""
    found: set[str] = set()
    for channel in summary.channels.values():
        expected = REQUIRED_SCHEMAS.get(channel.topic)
        if expected is None:
            continue
        found.add(channel.topic)
        schema = summary.schemas.get(channel.schema_id)
        name = schema.name if schema is not None else f"id {channel.schema_id} (not in the file)"
        if name != expected:
            raise EpisodeError(f"{path}: {channel.topic} has schema {name}, expected {expected}")
        encodings = (channel.message_encoding, schema.encoding if schema is not None else "")
        if encodings != ("protobuf", "protobuf"):
            raise EpisodeError(
                f"{path}: {channel.topic} is encoded as {encodings[0]!r} (schema {encodings[1]!r}), expected "
                f"protobuf; it was not written by `vtam record`"
            )
    for topic in REQUIRED_SCHEMAS:
        if topic not in found:
            raise EpisodeError(f"{path}: missing stream {topic}; this episode cannot be converted without it")


def _decode(topic: str, data: bytes, path: Path) -> Any:
    from collect.recorder.messages import ArmStateMsg, GripperStateMsg, TeleopCommandMsg

    cls = {"/arm/state": ArmStateMsg, "/gripper/state": GripperStateMsg}.get(topic, TeleopCommandMsg)
    msg = cls()
    try:
        msg.ParseFromString(data)
    except Exception as e:  # protobuf raises its own DecodeError
        raise EpisodeError(f"{path}: a {topic} message is damaged ({e})") from e
    return msg


def _vec(values: Any, n: int, path: Path, topic: str) -> list[float]:
    out = list(values)
    if len(out) != n:
        raise EpisodeError(f"{path}: a {topic} message has {len(out)} values where {n} belong")
    return out


def _sorted(stream: Stream, columns: dict[str, Any]) -> dict[str, np.ndarray]:
    """Columns in capture order; quaternions become the 6-D rotation representation."""
    out: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        array = np.asarray(values, dtype=np.float64)[stream.position]
        if name == "tcp_quat":
            out["tcp_rot6d"] = (
                np.stack([rotation_6d(quat_xyzw_to_matrix(q)) for q in array]) if len(array) else array
            )
        else:
            out[name] = array
    return out
