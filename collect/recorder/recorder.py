"""The synchronized episode recorder.

Device threads hand samples to `Recorder.sink()`, which never blocks: it stamps the diagnostics and puts the
sample on a bounded queue (a full queue drops the sample and counts it as a *recorder* drop, so capture timing
is never disturbed by the disk). Encoder threads turn samples into protobuf bytes (JPEG for images, which
release the GIL); one writer thread appends them to the episode's MCAP file, closes a chunk at least every
`flush_interval_s` and watches free disk space. Memory is bounded by the queue sizes, whatever the length of
the episode.

    rig threads --sink()--> [encode queue] --encoders--> [write queue] --writer--> episode.mcap
"""

from __future__ import annotations

import contextlib
import errno
import queue
import shutil
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from collect.clock import now_ns
from collect.devices import (
    ArmState,
    CameraCalibration,
    Frame,
    GripperState,
    Sample,
    StreamInfo,
    TeleopCommand,
)
from collect.files import write_json_atomic
from collect.recorder import messages
from collect.recorder.diagnostics import StreamAccumulator, SyncReport
from collect.recorder.episode import (
    TF_TOPIC,
    EpisodeFile,
    EpisodeInfo,
    Outcome,
    depth_topic,
    episode_sidecar,
    reference_topic,
    sidecar_path,
    topic_for,
)
from collect.recorder.recover import RecoveryError, seal

# Tactile frames are JPEG at quality 95, chosen by measurement (bench/tactile_quality.py, Farneback flow and LK
# marker tracking against the raw frames over the marker region): q95 gave a flow end-point error p95 of
# 0.034 px and <0.6% error in every virtual-force component for 16.5 kB and 0.2 ms per frame, while PNG (exact)
# costs ~115 kB and 4.5-8.5 ms per frame and q90 only just met the 0.05 px bar. For scale, raw LK tracking
# itself is 0.043 px (median) from the true marker motion, ten times the q95 encoding error.
TACTILE_JPEG_QUALITY = 95


class RecorderError(RuntimeError):
    """The recorder cannot start or continue; the message says why and what to do."""


@dataclass(frozen=True)
class RecorderSettings:
    jpeg_quality: int = 90  # camera JPEG quality
    queue_seconds: float = 2.0  # how much capture the queues absorb while the disk stalls
    encoder_threads: int = 2
    flush_interval_s: float = 0.5  # a chunk is closed at least this often: a crash loses at most this much
    fsync: bool = True  # also push each flushed chunk to the disk, surviving power loss
    min_free_bytes: int = 1 << 30  # refuse to start below this much free space
    planned_margin: float = 1.5  # ... or below this many times the planned episode's estimated size (0: off)
    reserve_bytes: int = 128 << 20  # stop cleanly when free space falls below this during a recording


@dataclass
class EpisodeResult:
    path: Path
    sidecar: Path
    outcome: Outcome
    sync: SyncReport
    messages: int
    bytes: int
    duration_s: float
    stop_to_ready_s: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)


_Encoded = tuple[str, int, int, int, bytes]  # topic, log_time, publish_time, sequence, data
_TICK: Any = object()  # wakes the writer to flush on time when no message arrives


class _Active:
    """State of the episode being recorded."""

    def __init__(self, file: EpisodeFile, streams: list[StreamInfo]) -> None:
        self.file = file
        self.accumulators = {s.name: StreamAccumulator(s.name, s.rate_hz) for s in streams}
        self.counts: dict[str, int] = {s.name: 0 for s in streams}
        self.failure: str | None = None
        self.failure_reason = ""
        self.broken = False  # the file could not be finished and was sealed at its last whole chunk
        self.encode_errors = 0
        self.started_ns = now_ns()


class Recorder:
    """Records the rig's streams into one MCAP file per episode (see the module docstring)."""

    def __init__(self, streams: list[StreamInfo], settings: RecorderSettings | None = None) -> None:
        self.streams = streams
        self.settings = settings or RecorderSettings()
        self._by_name = {s.name: s for s in streams}
        self._primary_topics = {topic_for(s): s.name for s in streams}
        rate = sum(s.rate_hz for s in streams)
        size = max(64, int(rate * self.settings.queue_seconds))
        self._encode_q: queue.Queue[tuple[_Active, StreamInfo, Sample] | None] = queue.Queue(maxsize=size)
        self._write_q: queue.Queue[tuple[_Active, _Encoded] | None] = queue.Queue(maxsize=size)
        self._active: _Active | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._encoders = [
            threading.Thread(target=self._encode_loop, name=f"rec-encode-{i}", daemon=True)
            for i in range(self.settings.encoder_threads)
        ]
        for t in self._encoders:
            t.start()
        self._writer: threading.Thread | None = None

    # ---- called from device threads ---------------------------------------------------------------------
    def sink(self, stream: str, sample: Sample) -> None:
        """Accept one sample; never blocks (a full queue drops the sample and counts it)."""
        active = self._active
        if active is None or active.failure is not None:
            return
        acc = active.accumulators.get(stream)
        if acc is None:
            return
        acc.add(sample.stamp.capture_ns, sample.stamp.receive_ns, sample.stamp.seq)
        try:
            self._encode_q.put_nowait((active, self._by_name[stream], sample))
        except queue.Full:
            acc.count_recorder_drop()

    def write_reference(self, stream: str, frame: Frame) -> None:
        """Store a no-contact calibration frame of a tactile stream in the episode (lossless PNG); the
        converter takes it as the virtual force's reference instead of guessing one from the episode."""
        active = self._active
        info = self._by_name.get(stream)
        if active is None or info is None or info.kind != "tactile":
            raise RecorderError(
                f"cannot store a reference for {stream!r}: not recording a tactile stream by that name"
            )
        ok, png = cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RecorderError(f"cannot encode the {stream} reference frame {frame.rgb.shape}")
        s = frame.stamp
        data = messages.compressed_image(frame, frame_id=stream, data=png.tobytes(), fmt="png")
        self._write_q.put((active, (reference_topic(info), s.receive_ns, s.capture_ns, s.seq, data)))

    # ---- episode lifecycle ------------------------------------------------------------------------------
    @property
    def recording(self) -> bool:
        return self._active is not None

    @property
    def failure(self) -> str | None:
        """Why the current episode stopped on its own (disk full, write error), else None."""
        active = self._active
        return None if active is None else active.failure

    @property
    def path(self) -> Path | None:
        """The episode file being written, if any."""
        active = self._active
        return None if active is None else active.file.path

    def elapsed_s(self) -> float:
        active = self._active
        return 0.0 if active is None else (now_ns() - active.started_ns) / 1e9

    def counts(self) -> dict[str, int]:
        active = self._active
        return {} if active is None else dict(active.counts)

    def start(
        self,
        path: Path,
        info: EpisodeInfo,
        *,
        planned_seconds: float | None = None,
        calibrations: Mapping[str, CameraCalibration] | None = None,
    ) -> None:
        """Open `path` (must not exist) and start recording into it.

        `calibrations` (by image stream name, e.g. `Rig.calibrations()`) are written at the start of the file."""
        with self._lock:
            if self._closed:
                raise RecorderError("the recorder is closed")
            if self._active is not None:
                raise RecorderError(f"already recording {self._active.file.path.name}; stop it first")
            path.parent.mkdir(parents=True, exist_ok=True)
            self._check_free_space(path.parent, planned_seconds)
            if path.exists():
                raise RecorderError(f"{path} already exists; episodes are never overwritten")
            for stream in calibrations or {}:
                if stream not in self._by_name or self._by_name[stream].kind != "image":
                    raise RecorderError(
                        f"a calibration for {stream!r}, which is not a camera stream of this rig"
                    )
            info.start_time_ns = info.start_time_ns or now_ns()
            if not info.streams:
                info.streams = [asdict(s) | {"topic": topic_for(s)} for s in self.streams]
            try:
                write_json_atomic(sidecar_path(path), episode_sidecar(info, status="recording"))
                file = EpisodeFile(path, info, self.streams, calibrations=calibrations)
            except OSError as e:
                sidecar_path(path).unlink(missing_ok=True)
                raise RecorderError(
                    f"cannot create {path}: {e.strerror}; check the folder is writable"
                ) from e
            active = _Active(file, self.streams)
            self._writer = threading.Thread(
                target=self._write_loop, args=(active,), name="rec-writer", daemon=True
            )
            self._writer.start()
            self._active = active

    def stop(self, outcome: Outcome | None = None) -> EpisodeResult:
        """Finish the episode: drain the queues, write the outcome and diagnostics, close the file."""
        t_stop = time.perf_counter()
        with self._lock:
            active = self._active
            if active is None:
                raise RecorderError("not recording")
            self._active = None  # from here on sink() ignores new samples
            outcome = outcome or Outcome()
            outcome.end_time_ns = now_ns()
            if active.failure is not None and outcome.stop_reason == "completed":
                outcome.stop_reason = active.failure_reason
            self._encode_q.join()  # every sample accepted so far is encoded ...
            self._write_q.put(None)  # ... then written: the writer ends at this marker
            assert self._writer is not None
            self._writer.join()
            self._writer = None
            report = SyncReport.build(list(active.accumulators.values()))
            file = active.file
            if active.failure is not None:  # e.g. the disk ran low: said in the file's outcome record too
                outcome.notes = (outcome.notes + f"\n[recorder] {active.failure}").strip()
            if not active.broken:
                try:
                    file.finish(outcome, report.to_dict())
                except OSError as e:
                    self._fail(active, e)
                    outcome.notes = (outcome.notes + f"\n[recorder] {active.failure}").strip()
            status = "interrupted" if active.broken else "complete"
            result = EpisodeResult(
                path=file.path,
                sidecar=sidecar_path(file.path),
                outcome=outcome,
                sync=report,
                messages=file.messages,
                bytes=file.bytes_written,
                duration_s=(outcome.end_time_ns - active.started_ns) / 1e9,
                counts=dict(active.counts),
            )
            with contextlib.suppress(OSError):  # on a full disk the MCAP holds what matters
                write_json_atomic(
                    result.sidecar,
                    episode_sidecar(
                        file.info,
                        status=status,
                        outcome=outcome,
                        sync=report.to_dict(),
                        messages=result.messages,
                        counts=result.counts,
                    ),
                )
            result.stop_to_ready_s = time.perf_counter() - t_stop
            return result

    def close(self) -> None:
        """Stop an episode in progress (kept as 'stopped') and end the worker threads."""
        if self._active is not None:
            self.stop(Outcome(stop_reason="stopped"))
        with self._lock:
            self._closed = True
            for _ in self._encoders:
                self._encode_q.put(None)
        for t in self._encoders:
            t.join(timeout=5.0)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- workers ----------------------------------------------------------------------------------------
    def _encode_loop(self) -> None:
        while True:
            item = self._encode_q.get()
            try:
                if item is None:
                    return
                active, stream, sample = item
                if active.failure is None:
                    for encoded in self._encode(stream, sample):
                        self._write_q.put((active, encoded))
            except Exception as e:  # a bad sample must not kill the recorder: count it, say it once, go on
                if item is not None:
                    item[0].encode_errors += 1
                    if item[0].encode_errors == 1:
                        print(f"[recorder] cannot encode a {item[1].name} sample: {e!r}")
            finally:
                self._encode_q.task_done()

    def _encode(self, stream: StreamInfo, sample: Sample) -> list[_Encoded]:
        s = sample.stamp
        topic = topic_for(stream)
        if isinstance(sample, Frame):
            bgr = cv2.cvtColor(np.ascontiguousarray(sample.rgb), cv2.COLOR_RGB2BGR)
            quality = TACTILE_JPEG_QUALITY if stream.kind == "tactile" else self.settings.jpeg_quality
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
            if not ok:
                raise ValueError(f"cv2 could not encode a {sample.rgb.shape} frame")
            data = messages.compressed_image(sample, frame_id=stream.name, data=buf.tobytes(), fmt="jpeg")
            out = [(topic, s.receive_ns, s.capture_ns, s.seq, data)]
            if sample.depth is not None and stream.has_depth:
                # depth in millimetres as a 16-bit PNG: lossless, and what Foxglove decodes as a depth image
                ok, png = cv2.imencode(
                    ".png", sample.depth.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1]
                )
                if not ok:
                    raise ValueError(f"cv2 could not encode a {sample.depth.shape} depth frame")
                depth = messages.compressed_image(sample, frame_id=stream.name, data=png.tobytes(), fmt="png")
                out.append((depth_topic(stream), s.receive_ns, s.capture_ns, s.seq, depth))
            return out
        if isinstance(sample, ArmState):
            out = [(topic, s.receive_ns, s.capture_ns, s.seq, messages.arm_state(sample))]
            if sample.link_poses is not None:
                tcp = np.eye(4)
                tcp[:3, :3], tcp[:3, 3] = sample.tcp_rotation, sample.tcp_position
                tf = messages.frame_transforms(s.capture_ns, sample.link_poses, tcp)
                out.append((TF_TOPIC, s.receive_ns, s.capture_ns, s.seq, tf))
            return out
        if isinstance(sample, GripperState):
            return [(topic, s.receive_ns, s.capture_ns, s.seq, messages.gripper_state(sample))]
        if isinstance(sample, TeleopCommand):
            return [(topic, s.receive_ns, s.capture_ns, s.seq, messages.teleop_command(sample))]
        raise TypeError(f"unknown sample type {type(sample).__name__}")

    def _write_loop(self, active: _Active) -> None:
        file = active.file
        last_flush = time.monotonic()
        while True:
            try:
                item = self._write_q.get(timeout=0.05)
            except queue.Empty:
                item = _TICK
            if item is None:
                return
            if active.failure is not None:
                continue  # after a failure, drain without writing
            try:
                if item is not _TICK and item[0] is active:
                    topic, log_time, publish_time, seq, data = item[1]
                    file.write(topic, log_time, publish_time, seq, data)
                    stream = self._primary_topics.get(topic)
                    if stream is not None:  # one count per sample, not per message (arm -> state + tf)
                        active.counts[stream] += 1
                if time.monotonic() - last_flush >= self.settings.flush_interval_s:
                    file.flush(fsync=self.settings.fsync)
                    last_flush = time.monotonic()
                    free = shutil.disk_usage(file.path.parent).free
                    if free < self.settings.reserve_bytes:
                        self._low_disk(active, free)
            except OSError as e:
                self._fail(active, e)

    def _low_disk(self, active: _Active, free: int) -> None:
        """Free space fell below the reserve: stop taking samples; stop() then finishes the file normally."""
        reserve = self.settings.reserve_bytes >> 20
        active.failure_reason = "disk_full"
        active.failure = (
            f"the disk holding {active.file.path.parent} is nearly full ({free >> 20} MiB left, below the "
            f"{reserve} MiB reserve); the episode was stopped and kept. Free space and record again"
        )

    def _fail(self, active: _Active, error: OSError) -> None:
        """Stop writing after `error`, keeping a valid file: cut back to the last whole chunk and seal it."""
        disk_full = error.errno in (errno.ENOSPC, errno.EDQUOT)
        active.failure_reason = "disk_full" if disk_full else "write_error"
        active.broken = True
        where = active.file.path
        if disk_full:
            active.failure = (
                f"the disk holding {where.parent} is full ({error.strerror}); free space and record again"
            )
        else:
            active.failure = f"writing {where} failed: {error.strerror or error}; check the disk"
        offset = active.file.abandon()
        try:
            seal(where, offset)
        except (OSError, ValueError, RecoveryError) as e:
            active.failure += f"; sealing the file also failed ({e}): run `vtam record --recover {where}`"

    def _check_free_space(self, folder: Path, planned_seconds: float | None) -> None:
        free = shutil.disk_usage(folder).free
        need = self.settings.min_free_bytes
        if planned_seconds is not None and self.settings.planned_margin > 0:
            planned = self.estimated_bytes_per_second() * planned_seconds * self.settings.planned_margin
            need = max(need, int(planned))
        if free < need:
            raise RecorderError(
                f"only {free / 2**30:.2f} GiB free in {folder}, need {need / 2**30:.2f} GiB to record; "
                "free space or choose another --out folder"
            )

    def estimated_bytes_per_second(self) -> float:
        """A generous estimate of the episode data rate, for the free-space check."""
        return estimate_bytes_per_second(self.streams)


def estimate_bytes_per_second(streams: list[StreamInfo]) -> float:
    """A generous estimate of an episode's data rate from its streams (JPEG cameras, PNG-ish tactile)."""
    total = 0.0
    for s in streams:
        pixels = s.width * s.height
        per = {"image": 0.25 * pixels, "tactile": 0.5 * pixels}.get(s.kind, 600.0)
        total += per * s.rate_hz
    return total
