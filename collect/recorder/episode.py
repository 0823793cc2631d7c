"""One episode on disk: an MCAP file plus a JSON sidecar beside it.

Layout of `<name>.mcap` (protobuf encoding throughout; log_time = host receive time, publish_time = device
capture time mapped to the host clock, sequence = the device's frame counter, truncated to 32 bits):

    /front/image, /wrist/image   foxglove.CompressedImage (JPEG)
    /<camera>/depth              foxglove.CompressedImage (16-bit PNG, millimetres; cameras with depth on)
    /<camera>/calibration        foxglove.CameraCalibration, once at the start (cameras that know intrinsics)
    /<camera>/extrinsics         foxglove.FrameTransform, once at the start (cameras whose pose is calibrated)
    /tactile/image               foxglove.CompressedImage (JPEG q95, see `recorder.TACTILE_JPEG_QUALITY`)
    /tactile/reference           foxglove.CompressedImage (PNG): a no-contact calibration frame, if one was taken
    /arm/state                   vtam.ArmState       (~100 Hz)
    /tf                          foxglove.FrameTransforms (the arm's links, with each arm state)
    /gripper/state               vtam.GripperState
    /teleop/command              vtam.TeleopCommand  (30 Hz control ticks)
    metadata "episode"           at the start: task, operator, rig, software version, start time, streams
    metadata "calibration"       at the start, with calibrated cameras: each one's CameraCalibration (JSON)
    metadata "outcome", "sync"   at the end: success, notes, stop reason; synchronisation diagnostics (JSON)

`<name>.json` (the sidecar) is rewritten atomically at the start (status "recording") and the end (status
"complete" or "interrupted"); it holds the same episode and outcome fields, so a label survives a crash, and a
sidecar still saying "recording" marks a file to recover.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from collect.devices import CameraCalibration, StreamInfo
from collect.recorder import messages

PROFILE = "vtam-episode"
SCHEMA_VERSION = "1"
CHUNK_SIZE = 1 << 20  # ~1 MiB chunks: large enough to compress, small enough to lose little on a crash


def topic_for(stream: StreamInfo) -> str:
    suffix = {"image": "image", "tactile": "image", "arm": "state", "gripper": "state", "teleop": "command"}
    return f"/{stream.name}/{suffix[stream.kind]}"


def depth_topic(stream: StreamInfo) -> str:
    return f"/{stream.name}/depth"


def reference_topic(stream: StreamInfo) -> str:
    """A tactile stream's no-contact calibration frame(s), written when the operator calibrates."""
    return f"/{stream.name}/reference"


def calibration_topic(stream: StreamInfo | str) -> str:
    """A camera's intrinsics, written once at the start of the episode."""
    return f"/{stream if isinstance(stream, str) else stream.name}/calibration"


def extrinsics_topic(stream: StreamInfo | str) -> str:
    """A camera's calibrated pose on the rig, written once at the start of the episode."""
    return f"/{stream if isinstance(stream, str) else stream.name}/extrinsics"


TF_TOPIC = "/tf"


@dataclass
class EpisodeInfo:
    """What is known when an episode starts (recorded in metadata "episode" and the sidecar)."""

    episode_id: str
    task: str
    instruction: str = ""  # the language instruction the policy is conditioned on
    operator: str = ""
    rig: dict[str, Any] = field(default_factory=dict)  # RigConfig.to_dict()
    software_version: str = ""
    start_time_ns: int = 0
    streams: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, str] = field(default_factory=dict)  # e.g. {"kind": "demo"} or evaluation details

    def to_metadata(self) -> dict[str, str]:
        return {
            "schema_version": SCHEMA_VERSION,
            "episode_id": self.episode_id,
            "task": self.task,
            "instruction": self.instruction,
            "operator": self.operator,
            "rig": json.dumps(self.rig, sort_keys=True),
            "software_version": self.software_version,
            "start_time_ns": str(self.start_time_ns),
            "streams": json.dumps(self.streams),
            **{f"extra.{k}": v for k, v in self.extra.items()},
        }


@dataclass
class Outcome:
    """What is known when it ends. `success` None = not labelled yet (the app labels during review)."""

    success: bool | None = None
    notes: str = ""
    stop_reason: str = "completed"  # completed | stopped | disk_full | device_error | interrupted
    end_time_ns: int = 0

    def to_metadata(self) -> dict[str, str]:
        label = "unknown" if self.success is None else ("success" if self.success else "failure")
        return {
            "success": label,
            "notes": self.notes,
            "stop_reason": self.stop_reason,
            "end_time_ns": str(self.end_time_ns),
        }


def episode_stem(task: str, start_time_ns: int, index: int) -> str:
    """A file-system safe, sortable name: `<task>_<UTC yyyymmdd-hhmmss>_<index>`."""
    import time

    safe = re.sub(r"[^A-Za-z0-9_-]+", "-", task).strip("-")[:48] or "episode"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(start_time_ns / 1e9))
    return f"{safe}_{stamp}_{index:03d}"


def sidecar_path(mcap_path: Path) -> Path:
    return mcap_path.with_suffix(".json")


def read_sidecar(mcap_path: Path) -> dict[str, Any] | None:
    path = sidecar_path(mcap_path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


class EpisodeFile:
    """Writes one episode's MCAP. Not thread-safe: only the recorder's writer thread calls it."""

    def __init__(
        self,
        path: Path,
        info: EpisodeInfo,
        streams: list[StreamInfo],
        *,
        calibrations: Mapping[str, CameraCalibration] | None = None,
    ) -> None:
        self.path = path
        self.info = info
        self._stream: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed in finish()/abandon()
        self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"vtam-studio {info.software_version}")
        self.channels: dict[str, int] = {}
        for stream in streams:
            cls: Any = {
                "image": messages.CompressedImage,
                "tactile": messages.CompressedImage,
                "arm": messages.ArmStateMsg,
                "gripper": messages.GripperStateMsg,
                "teleop": messages.TeleopCommandMsg,
            }[stream.kind]
            self._register(topic_for(stream), cls)
            if stream.has_depth:
                self._register(depth_topic(stream), messages.CompressedImage)
            if stream.kind == "tactile":
                self._register(reference_topic(stream), messages.CompressedImage)
            if stream.kind == "arm":
                self._register(TF_TOPIC, messages.FrameTransforms)
        self._writer.add_metadata("episode", info.to_metadata())
        self.messages = 0
        if calibrations:
            self._write_calibrations(calibrations, info.start_time_ns)
        self.flush()
        self.bytes_written = self.good_offset

    def _write_calibrations(self, calibrations: Mapping[str, CameraCalibration], stamp_ns: int) -> None:
        """One CameraCalibration (and, if measured, one extrinsics transform) per camera, before any sample;
        the full records, with the vendor's model name, also go into metadata "calibration"."""
        for stream, cal in calibrations.items():
            frame_id = stream  # the images' frame_id: Foxglove pairs the two by it
            self._register(calibration_topic(stream), messages.CameraCalibrationMsg)
            data = messages.camera_calibration(cal, frame_id=frame_id, stamp_ns=stamp_ns)
            self.write(calibration_topic(stream), stamp_ns, stamp_ns, 0, data)
            if cal.extrinsics is not None:
                self._register(extrinsics_topic(stream), messages.FrameTransform)
                data = messages.camera_extrinsics(cal, frame_id=frame_id, stamp_ns=stamp_ns)
                self.write(extrinsics_topic(stream), stamp_ns, stamp_ns, 0, data)
        self._writer.add_metadata(
            "calibration", {stream: json.dumps(asdict(cal)) for stream, cal in calibrations.items()}
        )

    def _register(self, topic: str, cls: Any) -> None:
        name = cls.DESCRIPTOR.full_name
        schema_id = self._writer.register_schema(
            name=name, encoding="protobuf", data=messages.schema_bytes(cls)
        )
        self.channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="protobuf", schema_id=schema_id
        )

    def write(self, topic: str, log_time: int, publish_time: int, seq: int, data: bytes) -> None:
        self._writer.add_message(
            self.channels[topic],
            log_time=log_time,
            data=data,
            publish_time=publish_time,
            sequence=seq & 0xFFFFFFFF,
        )
        self.messages += 1

    def flush(self, *, fsync: bool = False) -> None:
        """Close the open chunk and push it to the OS; afterwards the file ends on a record boundary."""
        self._writer.flush()
        if fsync:
            os.fsync(self._stream.fileno())
        self.good_offset = self._stream.tell()
        self.bytes_written = self.good_offset

    def finish(self, outcome: Outcome, sync: dict[str, Any]) -> None:
        self._writer.add_metadata("outcome", outcome.to_metadata())
        self._writer.add_metadata("sync", {"report": json.dumps(sync)})
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self.bytes_written = self._stream.tell()
        self._stream.close()

    def abandon(self) -> int:
        """Drop the writer after a write failed (e.g. disk full); returns the last good offset to seal at."""
        with contextlib.suppress(OSError):
            self._stream.close()
        return self.good_offset


def episode_sidecar(
    info: EpisodeInfo, *, status: str, outcome: Outcome | None = None, **more: Any
) -> dict[str, Any]:
    data: dict[str, Any] = {"status": status, "episode": asdict(info)}
    if outcome is not None:
        data["outcome"] = asdict(outcome)
    data.update(more)
    return data
