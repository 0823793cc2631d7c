"""Reading one recorded episode (MCAP + sidecar) for conversion: timestamps first, images on demand.

Pass 1 (`read_episode`) reads every message once, keeping only what is small: the timestamps of every stream,
the arm, gripper and teleop samples as arrays, and the metadata. Images stay in the file; pass 2
(`Episode.frames`) decodes exactly the frames the 30 Hz grid asks for, in order, so memory does not grow with
the episode's length.

Damaged input gets an `EpisodeError` naming the file and what is wrong with it. A truncated episode (no
footer, e.g. the recorder was killed) is recovered first, in place with the original kept aside, and says so.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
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


def decode_ticks(path: Path, positions: dict[str, Sequence[int]]) -> Iterator[dict[str, np.ndarray]]:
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
                cache = recent[topic]
                cache[key] = frame
                if len(cache) > 4:
                    del cache[next(iter(cache))]
                out[topic] = frame
            yield out


def _decode_compressed(payload: bytes) -> np.ndarray:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    msg = CompressedImage()
    msg.ParseFromString(payload)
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
    except EpisodeError:
        raise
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
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for topic, schema in REQUIRED_SCHEMAS.items():
            if topic not in topics:
                raise EpisodeError(
                    f"{path}: missing stream {topic}; this episode cannot be converted without it"
                )
            if topics[topic] != schema:
                raise EpisodeError(f"{path}: {topic} has schema {topics[topic]}, expected {schema}")
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        reference = None
        if "/tactile/reference" in topics:
            for _, _, message in reader.iter_messages(topics=["/tactile/reference"]):
                reference = _decode_compressed(message.data)  # the last one taken wins
        times: dict[str, tuple[list[int], list[int], list[int]]] = {}
        arm: dict[str, list[Any]] = {"joints": [], "velocities": [], "tcp_position": [], "tcp_quat": []}
        grip: dict[str, list[float]] = {"position": [], "target": []}
        tele: dict[str, list[Any]] = {"tcp_position": [], "tcp_quat": [], "gripper": [], "sent_joints": []}
        image_topics = set(IMAGE_TOPICS.values())
        stream_of = {t: t.split("/")[1] for t in REQUIRED_SCHEMAS}
        for name in stream_of.values():
            times[name] = ([], [], [])
        wanted = list(REQUIRED_SCHEMAS)
        # images are only timed in this pass (no protobuf decode of the large payloads)
        for _, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
            topic = channel.topic
            t = times[stream_of[topic]]
            t[0].append(message.publish_time)
            t[1].append(message.log_time)
            t[2].append(message.sequence)
            if topic in image_topics:
                continue
            decoded = _decode(summary.schemas[channel.schema_id].name, message.data, path, topic)
            if topic == "/arm/state":
                arm["joints"].append(_vec(decoded.joints, 6, path, topic))
                arm["velocities"].append(_vec(decoded.joint_velocities, 6, path, topic))
                arm["tcp_position"].append(_vec(decoded.tcp_position, 3, path, topic))
                arm["tcp_quat"].append(_vec(decoded.tcp_orientation, 4, path, topic))
            elif topic == "/gripper/state":
                grip["position"].append(decoded.position)
                grip["target"].append(decoded.target)
            else:
                tele["tcp_position"].append(_vec(decoded.tcp_position, 3, path, topic))
                tele["tcp_quat"].append(_vec(decoded.tcp_orientation, 4, path, topic))
                tele["gripper"].append(decoded.gripper)
                sent = decoded.sent_joints
                tele["sent_joints"].append(_vec(sent, 6, path, topic) if len(sent) else [np.nan] * 6)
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
    )
    for name, stream in streams.items():
        if len(stream.capture_ns) == 0:
            raise EpisodeError(f"{path}: stream {name} has no samples; check that the device was streaming")
        if stream.reordered:
            episode.warnings.append(f"{name}: {stream.reordered} capture times went backwards (sorted)")
    return episode


def _decode(schema: str, data: bytes, path: Path, topic: str) -> Any:
    from collect.recorder.messages import ArmStateMsg, GripperStateMsg, TeleopCommandMsg

    cls = {"vtam.ArmState": ArmStateMsg, "vtam.GripperState": GripperStateMsg}.get(schema, TeleopCommandMsg)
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
