"""The no-contact tactile reference: one frame of the gel with nothing touching it, the zero of the virtual force.

It is captured once per session ("capture now, nothing touching the gel"), stored with the recording set and
written into every episode of it (`Recorder.write_reference`, the episode's `/<stream>/reference` topic, which
the converter prefers to guessing a contact-free frame), and the app's live force view uses the same frame, so
what the operator sees and what conversion computes agree:

    <recording set>/calibration/<stream>-reference.png    the frame, lossless (RGB stored as a BGR PNG)
    <recording set>/calibration/<stream>-reference.json   when, on which device (its ident), image statistics

A stored reference is not used when it came from another device (a different sensor has different markers and
lighting) or has another image size; one older than `STALE_AFTER_S` is still used but the operator is told to
capture a new one (LED and gel ageing, a sensor re-seated on the finger).
"""

from __future__ import annotations

import datetime
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import cv2
import numpy as np

from collect.clock import now_ns
from collect.devices import DeviceError, Frame, Stamp, StreamInfo
from collect.files import write_json_atomic

if TYPE_CHECKING:
    from collect.recorder.recorder import Recorder
    from collect.rig import Rig

STALE_AFTER_S = 4 * 3600.0  # a reference older than this is flagged (still used): capture a new one
CALIBRATION_DIR = "calibration"
VERSION = 1


@runtime_checkable
class Identified(Protocol):
    """Devices that know which physical unit they are once opened (e.g. the GelSight's by-id name)."""

    ident: str


def device_ident(device: object) -> str:
    """Which unit a device is: its `ident` when it has one (real sensors), else its name (the simulator)."""
    if isinstance(device, Identified) and device.ident:
        return device.ident
    return str(getattr(device, "name", type(device).__name__))


@dataclass(frozen=True)
class TactileReference:
    """One stored no-contact frame and where it came from."""

    stream: str  # the tactile stream's name, e.g. "tactile"
    device: str  # the ident of the device that took it
    captured_ns: int  # host time (collect.clock.now_ns) of the frame's capture
    rgb: np.ndarray  # (H, W, 3) uint8 RGB, read-only
    stats: dict[str, Any]  # mean/std/min/max per channel, for a glance at the lighting

    def age_s(self, now: int | None = None) -> float:
        return max(0.0, ((now_ns() if now is None else now) - self.captured_ns) / 1e9)

    def problems(self, *, device: str | None = None, shape: tuple[int, int] | None = None) -> list[str]:
        """Why this reference must not be used with `device` / an (height, width) stream, or is stale."""
        out = []
        if device is not None and device != self.device:
            out.append(
                f"the {self.stream} reference was taken on another device ({self.device}, this rig has {device}): "
                "it is not used; capture a new one with nothing touching the gel"
            )
        if shape is not None and tuple(self.rgb.shape[:2]) != tuple(shape):
            h, w = self.rgb.shape[:2]
            out.append(
                f"the {self.stream} reference is {w}x{h}, the stream is {shape[1]}x{shape[0]}: it is not used; "
                "capture a new one"
            )
        if self.age_s() > STALE_AFTER_S:
            out.append(
                f"the {self.stream} reference is {format_age(self.age_s())} old: capture a new one with nothing "
                "touching the gel (lighting and the gel drift over hours)"
            )
        return out

    def usable(self, *, device: str, shape: tuple[int, int]) -> bool:
        """Right device and image size (a stale one is still usable, with a warning)."""
        return device == self.device and tuple(self.rgb.shape[:2]) == tuple(shape)

    def describe(self) -> str:
        when = datetime.datetime.fromtimestamp(self.captured_ns / 1e9).strftime("%Y-%m-%d %H:%M")
        return f"taken {format_age(self.age_s())} ago ({when}) on {self.device}"

    def frame(self) -> Frame:
        """As a frame for `Recorder.write_reference`: stamped with its capture time, received now."""
        return Frame(Stamp(capture_ns=self.captured_ns, receive_ns=now_ns(), seq=0), self.rgb)


def format_age(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.0f} days"


def reference_paths(folder: Path, stream: str) -> tuple[Path, Path]:
    """(png, json) of `stream`'s reference in recording set `folder`."""
    base = Path(folder) / CALIBRATION_DIR / f"{stream}-reference"
    return base.with_suffix(".png"), base.with_suffix(".json")


def image_stats(rgb: np.ndarray) -> dict[str, Any]:
    pixels = rgb.reshape(-1, 3).astype(np.float64)
    return {
        "width": int(rgb.shape[1]),
        "height": int(rgb.shape[0]),
        "mean_rgb": [round(float(v), 2) for v in pixels.mean(axis=0)],
        "std_rgb": [round(float(v), 2) for v in pixels.std(axis=0)],
        "min": int(rgb.min()),
        "max": int(rgb.max()),
    }


def save_reference(folder: Path, stream: str, frame: Frame, *, device: str) -> TactileReference:
    """Store `frame` as `stream`'s reference of recording set `folder` (the image first, then its record)."""
    png, meta = reference_paths(folder, stream)
    png.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"cannot encode the {stream} reference frame {frame.rgb.shape} as PNG")
    tmp = png.with_name(f".{png.name}.tmp")
    tmp.write_bytes(data.tobytes())
    tmp.replace(png)
    stats = image_stats(frame.rgb)
    when = datetime.datetime.fromtimestamp(frame.stamp.capture_ns / 1e9).astimezone()
    write_json_atomic(
        meta,
        {
            "version": VERSION,
            "stream": stream,
            "device": device,
            "captured_ns": frame.stamp.capture_ns,
            "captured_at": when.isoformat(timespec="seconds"),
            "image": png.name,
            "stats": stats,
        },
    )
    rgb = np.array(frame.rgb, dtype=np.uint8)
    rgb.setflags(write=False)
    return TactileReference(stream, device, frame.stamp.capture_ns, rgb, stats)


def load_reference(folder: Path, stream: str) -> TactileReference | None:
    """`stream`'s stored reference in recording set `folder`; None when there is none.

    Raises ValueError (naming the file) when the files exist but cannot be read."""
    png, meta = reference_paths(folder, stream)
    if not meta.is_file():
        return None
    try:
        record = json.loads(meta.read_text())
        bgr = cv2.imread(str(png), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{png} is missing or not an image")
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        rgb.setflags(write=False)
        return TactileReference(
            stream=str(record["stream"]),
            device=str(record["device"]),
            captured_ns=int(record["captured_ns"]),
            rgb=rgb,
            stats=dict(record.get("stats", {})),
        )
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"{meta}: cannot read the tactile reference ({e}); capture a new one") from e


def tactile_streams(rig: Rig) -> list[tuple[StreamInfo, str]]:
    """The rig's tactile streams with the ident of the device producing each."""
    out = []
    for device in rig.devices.values():
        for stream in device.streams():
            if stream.kind == "tactile":
                out.append((stream, device_ident(device)))
    return out


def capture_frame(rig: Rig, stream: str, *, timeout_s: float = 1.0) -> Frame:
    """The first frame of `stream` received after this call (so it shows the gel as it is now)."""
    start = now_ns()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = rig.latest(stream)
        if isinstance(sample, Frame) and sample.stamp.receive_ns >= start:
            return sample
        time.sleep(0.005)
    error = rig.errors.get(stream, "")
    raise DeviceError(
        f"no new {stream} frame within {timeout_s:.1f} s, so no reference was taken"
        + (f" ({error})" if error else "; check that the tactile sensor is streaming")
    )


class SessionReferences:
    """The tactile references of one recording set on one rig: load, capture, check, write into episodes."""

    def __init__(self, folder: Path, rig: Rig) -> None:
        self.folder = Path(folder)
        self.rig = rig
        self.streams = tactile_streams(rig)
        self.stored: dict[str, TactileReference] = {}
        self.load_problems: list[str] = []
        for stream, _ in self.streams:
            try:
                reference = load_reference(self.folder, stream.name)
            except ValueError as e:
                self.load_problems.append(str(e))
                continue
            if reference is not None:
                self.stored[stream.name] = reference

    def capture(self, *, timeout_s: float = 1.0) -> list[TactileReference]:
        """Take and store a reference of every tactile stream now (nothing may touch the gel)."""
        taken = []
        for stream, ident in self.streams:
            frame = capture_frame(self.rig, stream.name, timeout_s=timeout_s)
            self.stored[stream.name] = save_reference(self.folder, stream.name, frame, device=ident)
            taken.append(self.stored[stream.name])
        self.load_problems = []
        return taken

    def usable(self) -> dict[str, TactileReference]:
        """The stored references this rig's devices can use (right device and size), by stream."""
        out = {}
        for stream, ident in self.streams:
            reference = self.stored.get(stream.name)
            if reference is not None and reference.usable(device=ident, shape=(stream.height, stream.width)):
                out[stream.name] = reference
        return out

    def problems(self) -> list[str]:
        """What the operator should hear about the stored references (none stored is not a problem)."""
        out = list(self.load_problems)
        for stream, ident in self.streams:
            reference = self.stored.get(stream.name)
            if reference is not None:
                out += reference.problems(device=ident, shape=(stream.height, stream.width))
        return out

    def episode_extra(self) -> dict[str, str]:
        """What goes into the episode's metadata about the reference it carries."""
        return {
            f"{name}_reference": f"session reference, {reference.describe()}"
            for name, reference in self.usable().items()
        }

    def write_into(self, recorder: Recorder) -> list[str]:
        """Write every usable reference into the episode being recorded; returns the streams left without."""
        usable = self.usable()
        for name, reference in usable.items():
            recorder.write_reference(name, reference.frame())
        return [stream.name for stream, _ in self.streams if stream.name not in usable]
