"""Transactional LeRobot v3 dataset writer for `vtam convert`.

A conversion either publishes a complete, verified dataset or leaves `root` exactly as it was:

* the new version is built in a staging directory beside `root` (same filesystem, so publishing is a rename);
* extending an existing dataset stages it cheaply: lerobot 0.6.1 never reopens the data, video or episode
  metadata files of earlier sessions when it resumes (each session starts new ``file-NNN`` files), so those are
  hard-linked, while the files it rewrites in place (``meta/info.json``, ``meta/stats.json``,
  ``meta/tasks.parquet``, anything else outside those trees) and the files it will create next are real
  copies;
* every episode's videos are decoded back and their frame counts checked against the table's rows;
* `commit()` swaps the staged tree in atomically (``renameat2(RENAME_EXCHANGE)`` where the kernel has it) and
  only then deletes the previous version;
* a lock file beside `root` keeps a second conversion out, and leftovers of a killed one are cleaned up (or a
  half-done swap rolled back) by the next writer.

lerobot (and torch with it) is imported only when a `DatasetWriter` is created, so `features()` stays light.

Usage::

    with DatasetWriter(root, features(), fps=30) as writer:
        for episode in episodes:
            writer.add_episode(frames_of(episode), task=episode.task)
        writer.commit()
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import logging
import os
import secrets
import shutil
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Literal, TextIO

import numpy as np

from collect.files import fsync_path

if TYPE_CHECKING:
    from lerobot.configs import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

logger = logging.getLogger(__name__)

ActionSpace = Literal["joint", "ee"]

JOINT_NAMES = [f"joint{i}" for i in range(1, 7)]
ROT6D_NAMES = [f"rot6d_{i}" for i in range(6)]
TCP_NAMES = ["tcp_x", "tcp_y", "tcp_z"]
STATE_NAMES = [*JOINT_NAMES, "gripper", *TCP_NAMES, *ROT6D_NAMES]
ACTION_NAMES: dict[str, list[str]] = {
    # Absolute joint targets (rad) and the gripper target (xArm units, 0 closed .. 850 open).
    "joint": [*JOINT_NAMES, "gripper"],
    # Absolute TCP target in the base frame: position (m), the continuous 6-D rotation (first two columns of R,
    # as `collect.geometry.rotation_6d`), then the gripper target. 10 values: Euler angles or quaternions
    # would be 7-or-fewer but are discontinuous, which hurts regression.
    "ee": [*TCP_NAMES, *ROT6D_NAMES, "gripper"],
}
FORCE_NAMES = ["fx", "fy", "fz"]
CAPTURE_STREAMS = ["front", "wrist", "tactile", "arm", "gripper"]
CAMERAS = ["front", "wrist", "tactile"]
# lerobot 0.6.1 computes a 1-frame episode's stats by another path (int64 min/max instead of float64), which
# then fails to serialise beside other episodes' when int64 values exceed 2**53 (nanosecond clocks do); its
# streaming encoder also skips video stats below 2 frames.
MIN_EPISODE_FRAMES = 2

STATE_KEY = "observation.state"
ACTION_KEY = "action"
FORCE_KEY = "observation.virtual_force"
# Deliberately not under "observation.": lerobot's `dataset_to_policy_features` turns every "observation.*" key
# into a policy STATE input, and raw nanosecond clocks must never be fed to a policy.
CAPTURE_KEY = "capture_ns"
SUCCESS_KEY = "next.success"
DONE_KEY = "next.done"


def image_key(camera: str) -> str:
    """The feature key of a camera stream, e.g. ``observation.images.front``."""
    return f"observation.images.{camera}"


def features(
    *,
    front: tuple[int, int] = (480, 640),
    wrist: tuple[int, int] = (480, 640),
    tactile: tuple[int, int] = (240, 320),
    action_space: ActionSpace = "joint",
) -> dict[str, dict[str, Any]]:
    """The LeRobot feature spec of a vtam dataset (image sizes are (height, width)).

    * ``observation.images.{front,wrist,tactile}``: video, (H, W, 3) uint8 RGB.
    * ``observation.state``: float32 (16,) = joint1..6 (rad), gripper (xArm units), tcp_x/y/z (m), rot6d_0..5.
    * ``action``: float32, absolute targets. ``joint``: (7,) = joint1..6 targets + gripper target;
      ``ee``: (10,) = tcp_x/y/z + rot6d_0..5 + gripper target.
    * ``observation.virtual_force``: float32 (3,) fx, fy, fz (N, base frame).
    * ``capture_ns``: int64 (5,) the device capture time (host clock, ns) of the sample each stream contributed
      to this frame: front, wrist, tactile, arm, gripper. int64 is a dtype lerobot stores as-is (its own
      ``index``/``frame_index`` are int64); float64 seconds would lose sub-microsecond resolution after 2**52 ns.
    * ``next.success``, ``next.done``: bool (1,), LeRobot's RL convention (true on the last frame when the
      episode succeeded / on the last frame).
    """
    if action_space not in ACTION_NAMES:
        raise ValueError(f"action_space must be one of {sorted(ACTION_NAMES)}, not {action_space!r}")
    sizes = {"front": front, "wrist": wrist, "tactile": tactile}
    spec: dict[str, dict[str, Any]] = {}
    for camera in CAMERAS:
        height, width = sizes[camera]
        spec[image_key(camera)] = {
            "dtype": "video",
            "shape": (int(height), int(width), 3),
            "names": ["height", "width", "channels"],
        }
    action_names = ACTION_NAMES[action_space]
    spec[STATE_KEY] = {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)}
    spec[ACTION_KEY] = {"dtype": "float32", "shape": (len(action_names),), "names": list(action_names)}
    spec[FORCE_KEY] = {"dtype": "float32", "shape": (3,), "names": list(FORCE_NAMES)}
    spec[CAPTURE_KEY] = {"dtype": "int64", "shape": (len(CAPTURE_STREAMS),), "names": list(CAPTURE_STREAMS)}
    spec[SUCCESS_KEY] = {"dtype": "bool", "shape": (1,), "names": None}
    spec[DONE_KEY] = {"dtype": "bool", "shape": (1,), "names": None}
    return spec


# ---------------------------------------------------------------------------------------------------------
# Codecs

# Software encoders only: lerobot's "auto" probes hardware encoders (NVENC, VAAPI, QSV, VideoToolbox), which
# would make the output depend on the machine that converted it.
# Measured at 640x480 on the 2-core dev VM (one stream, busy machine, so rough): libx264 "veryfast" crf 23
# encodes 170-195 frames/s, SVT-AV1 preset 10 crf 30 60-107 frames/s, at about the same size and PSNR; h264
# decodes about 2x faster (~630 vs ~300 frames/s with dav1d), which training pays on every sample. Through the
# whole writer (2 x 640x480 + 320x240 per frame, stats and verification included) it is ~30-40 vs ~25 frames/s.
# g=2 (a keyframe every other frame) keeps random access cheap for training, as lerobot's defaults do.
# The h264 preset is "ultrafast": `vtam convert` of 3 x 10 s sim episodes on the 2-core machine (quiet) took
# 19.8 s with veryfast (1.50x real time, 20.3 MiB of video), 18.2 s with superfast (1.64x, 33.9 MiB) and 14.8 s
# with ultrafast (2.01x, 32.8 MiB): at the same crf the quality target is the same, the files ~1.6x larger.
# Machines with cores to spare can pass `--preset veryfast`.
CODEC_DEFAULTS: dict[str, dict[str, Any]] = {
    "h264": {"crf": 23, "preset": "ultrafast"},  # libx264
    "libsvtav1": {"crf": 30, "preset": 10},  # lerobot's default codec; SVT-AV1 3.0 maps presets 11-13 to 10
    "hevc": {"crf": 28, "preset": "veryfast"},  # libx265
}
DEFAULT_CODEC = "h264"
# Names the stream reports (info.json "video.codec") for each encoder name.
_STREAM_CODEC = {"h264": "h264", "libsvtav1": "av1", "hevc": "hevc"}


def encoder_config(
    codec: str = DEFAULT_CODEC,
    *,
    crf: int | None = None,
    preset: int | str | None = None,
    gop: int = 2,
) -> RGBEncoderConfig:
    """A lerobot `RGBEncoderConfig` for one of the CPU codecs in `CODEC_DEFAULTS` (never "auto")."""
    if codec not in CODEC_DEFAULTS:
        raise ValueError(
            f"codec {codec!r} is not allowed: use one of the CPU encoders {sorted(CODEC_DEFAULTS)} "
            "('auto' and hardware encoders would make the output depend on the converting machine)"
        )
    from lerobot.configs import RGBEncoderConfig

    defaults = CODEC_DEFAULTS[codec]
    return RGBEncoderConfig(
        vcodec=codec,
        pix_fmt="yuv420p",
        g=gop,
        crf=defaults["crf"] if crf is None else crf,
        preset=defaults["preset"] if preset is None else preset,
    )


# ---------------------------------------------------------------------------------------------------------
# Errors


class DatasetLockedError(RuntimeError):
    """Another conversion holds the dataset's lock."""


class VideoFrameCountError(RuntimeError):
    """A video holds a different number of frames for an episode than the table has rows."""


class TransactionError(RuntimeError):
    """The writer can no longer commit (closed, or an episode failed half-way through being saved)."""


# ---------------------------------------------------------------------------------------------------------
# Filesystem helpers

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def exchange_paths(a: Path, b: Path) -> bool:
    """Atomically swap two directory entries (Linux renameat2). False where the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, f"renameat2({a}, {b}, RENAME_EXCHANGE): {os.strerror(err)}")


@dataclass(frozen=True)
class LinkedFile:
    """Identity of a hard-linked original, to prove at commit that nobody wrote into it."""

    ino: int
    size: int
    mtime_ns: int


# Trees whose existing files lerobot 0.6.1 never opens for writing when resuming (it starts the next
# chunk/file index in each), so they can be shared with the previous version by hard links.
_APPEND_ONLY_TREES = ("data", "videos", "meta/episodes")


def _in_append_only_tree(rel: Path) -> bool:
    text = rel.as_posix()
    return any(text.startswith(tree + "/") for tree in _APPEND_ONLY_TREES)


def _next_chunk_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """lerobot's `update_chunk_file_indices`: the (chunk, file) a resumed session writes first."""
    file += 1
    if file == chunks_size:
        return chunk + 1, 0
    return chunk, file


def _files_written_on_resume(root: Path, info: Mapping[str, Any]) -> set[Path]:
    """The relative paths lerobot will create when resuming `root` (the next file of every tree).

    They should not exist, but if one does (an orphan left by some tool), lerobot would truncate and rewrite
    it: it must then be a private copy, never a hard link shared with the published version.
    """
    import pyarrow.parquet as pq

    episode_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not episode_files:
        return set()
    table = pq.read_table(episode_files[-1])
    if table.num_rows == 0:
        return set()
    last = {
        name: table.column(name)[-1].as_py() for name in table.column_names if not name.startswith("stats/")
    }
    chunks_size = int(info.get("chunks_size", 1000))
    written: set[Path] = set()

    def add(template: str, chunk_col: str, file_col: str, **extra: str) -> None:
        if last.get(chunk_col) is None or last.get(file_col) is None:
            return
        chunk, file = _next_chunk_file(int(last[chunk_col]), int(last[file_col]), chunks_size)
        written.add(Path(template.format(chunk_index=chunk, file_index=file, **extra)))

    add(str(info["data_path"]), "data/chunk_index", "data/file_index")
    add(
        "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
    )
    video_path = info.get("video_path")
    if video_path:
        for key, ft in info["features"].items():
            if ft.get("dtype") == "video":
                add(str(video_path), f"videos/{key}/chunk_index", f"videos/{key}/file_index", video_key=key)
    return written


def stage_tree(src: Path, dst: Path, written_next: set[Path]) -> tuple[set[Path], dict[Path, LinkedFile]]:
    """Recreate `src` under `dst`: hard links for append-only trees, real copies for everything else.

    Returns every staged relative path, and the identities of the hard-linked ones.
    """
    staged: set[Path] = set()
    linked: dict[Path, LinkedFile] = {}
    link_failed = False
    for dirpath, dirnames, filenames in os.walk(src):
        here = Path(dirpath)
        rel_dir = here.relative_to(src)
        if rel_dir == Path("."):
            # `images/` only ever holds lerobot's temporary PNG frames of an interrupted non-streaming write.
            dirnames[:] = [d for d in dirnames if d != "images"]
        (dst / rel_dir).mkdir(parents=True, exist_ok=True)
        for name in filenames:
            rel = rel_dir / name
            staged.add(rel)
            source, target = here / name, dst / rel
            if (
                not link_failed
                and _in_append_only_tree(rel)
                and rel not in written_next
                and not source.is_symlink()
            ):
                try:
                    os.link(source, target)
                except OSError as exc:
                    # e.g. a filesystem without hard links: correct, just no longer cheap.
                    logger.warning("cannot hard-link %s (%s); copying the dataset instead", source, exc)
                    link_failed = True
                else:
                    st = target.stat()
                    linked[rel] = LinkedFile(st.st_ino, st.st_size, st.st_mtime_ns)
                    continue
            shutil.copy2(source, target, follow_symlinks=False)
    return staged, linked


def quiet_encoders() -> None:
    """Keep libx264's per-file summaries and SVT-AV1's banners off stderr (one per episode and camera).

    lerobot's encoder threads reinstall FFmpeg's default log callback when they finish, which prints at the
    global libav level (INFO by default): lower that level process-wide to WARNING.
    """
    import av.logging

    av.logging.set_libav_level(av.logging.WARNING)
    os.environ.setdefault("SVT_LOG", "2")  # SVT-AV1 reads it when an encoder starts: 2 = warnings


def _count_video_frames(path: Path, from_s: float, to_s: float, fps: int) -> int:
    """Count the frames of `path` whose timestamps fall in [from_s, to_s) (half a frame of tolerance).

    Counts the demuxed packets (one per frame) instead of decoding them: decoding three videos back after
    every episode cost ~15% of a conversion, and a frame the streaming encoder dropped is a missing packet.
    """
    import av

    half = 0.5 / fps
    count = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        base = stream.time_base
        if base is None:
            raise VideoFrameCountError(f"{path}: the video stream has no time base")
        if from_s > half:
            # Episodes are appended to shared files: seek to the keyframe before this one's first frame.
            container.seek(int((from_s - half) / base), stream=stream, backward=True)
        for packet in container.demux(stream):
            if packet.pts is None:
                continue  # the demuxer's final flush packet
            t = float(packet.pts * base)
            if from_s - half <= t < to_s - half:
                count += 1
            elif packet.dts is not None and float(packet.dts * base) >= to_s + 1.0:
                break  # decode order runs ahead of presentation order by far less than a second
    return count


# ---------------------------------------------------------------------------------------------------------
# Feature compatibility


def _normalise(ft: Mapping[str, Any]) -> dict[str, Any]:
    names = ft.get("names")
    return {
        "dtype": ft.get("dtype"),
        "shape": tuple(int(s) for s in ft.get("shape", ())),
        "names": list(names) if isinstance(names, list | tuple) else names,
    }


def check_compatible(
    existing: Mapping[str, Any],
    new_features: Mapping[str, Mapping[str, Any]],
    *,
    fps: int,
    robot_type: str | None,
    codec: str,
    where: Path | str = "the dataset",
) -> None:
    """Raise ValueError unless episodes with `new_features` can extend a dataset whose info.json is `existing`."""
    from lerobot.utils.constants import DEFAULT_FEATURES

    problems: list[str] = []
    if int(existing.get("fps", -1)) != int(fps):
        problems.append(f"fps: existing {existing.get('fps')!r}, new {fps!r}")
    if robot_type is not None and existing.get("robot_type") != robot_type:
        problems.append(f"robot_type: existing {existing.get('robot_type')!r}, new {robot_type!r}")
    old = {k: v for k, v in existing.get("features", {}).items() if k not in DEFAULT_FEATURES}
    for key in sorted(set(old) | set(new_features)):
        if key not in new_features:
            problems.append(f"feature {key!r}: existing {_normalise(old[key])!r}, new: (absent)")
            continue
        if key not in old:
            problems.append(f"feature {key!r}: existing: (absent), new {_normalise(new_features[key])!r}")
            continue
        a, b = _normalise(old[key]), _normalise(new_features[key])
        for attr in ("dtype", "shape", "names"):
            if a[attr] != b[attr]:
                problems.append(f"feature {key!r} {attr}: existing {a[attr]!r}, new {b[attr]!r}")
        if a["dtype"] == "video":
            stored = (old[key].get("info") or {}).get("video.codec")
            if stored is not None and stored != _STREAM_CODEC.get(codec, codec):
                problems.append(
                    f"feature {key!r} codec: existing {stored!r}, new {_STREAM_CODEC.get(codec, codec)!r}"
                )
    if problems:
        raise ValueError(f"cannot extend {where}: " + "; ".join(problems))


# ---------------------------------------------------------------------------------------------------------
# The writer


class DatasetWriter:
    """Build a new LeRobot v3 dataset at `root`, or extend the one there, all-or-nothing.

    Use as a context manager; nothing is published unless `commit()` is called inside the block. Leaving the
    block without committing (normally or through an exception) discards the staged work: `root` keeps every
    byte it had.

    Args:
        root: The dataset directory (published path). Its parent holds the lock and staging directories.
        features: The feature spec (see `features()`); must match the existing dataset when extending.
        fps: Frame rate of the episodes.
        robot_type: Stored in info.json.
        codec: A CPU encoder from `CODEC_DEFAULTS` ("h264" = libx264, "libsvtav1", ...). Never "auto".
        crf, preset, gop: Encoder tuning; `None` takes the codec's defaults.
        repo_id: The name lerobot records; a local name is derived from `root` when omitted.
        encoder_threads: Threads per encoder (`None`: the codec decides).
        encoder_queue_frames: Frames buffered per camera between the converter and its encoder thread.
    """

    def __init__(
        self,
        root: Path | str,
        features: Mapping[str, Mapping[str, Any]],
        *,
        fps: int = 30,
        robot_type: str | None = "xarm6",
        codec: str = DEFAULT_CODEC,
        crf: int | None = None,
        preset: int | str | None = None,
        gop: int = 2,
        repo_id: str | None = None,
        encoder_threads: int | None = None,
        encoder_queue_frames: int = 30,
    ) -> None:
        root = Path(root)
        if root.is_symlink():
            raise ValueError(f"{root} is a symbolic link; pass the directory it points to")
        self.root = root.parent.resolve() / root.name
        self.features = {k: dict(v) for k, v in features.items()}
        self.fps = int(fps)
        self.robot_type = robot_type
        self.codec = codec
        self._crf, self._preset, self._gop = crf, preset, gop
        self._encoder()  # fail on a bad codec before touching anything
        self.repo_id = repo_id or f"local/{self.root.name}"
        self._encoder_threads = encoder_threads
        self._queue_frames = encoder_queue_frames

        name = self.root.name
        self.lock_path = self.root.parent / f".{name}.lock"
        self._staging_prefix = f".{name}.staging-"
        self._old_prefix = f".{name}.old-"
        self.staging: Path | None = None
        self.extending = False

        self._lock_file: TextIO | None = None
        self._ds: LeRobotDataset | None = None
        self._staged: set[Path] = set()  # files of the previous version, as staged
        self._linked: dict[Path, LinkedFile] = {}
        self._lengths: dict[int, int] = {}
        self._first_new_episode = 0
        self._frames_before = 0
        self._state: Literal["new", "open", "poisoned", "committed", "closed"] = "new"

    # -- context manager ------------------------------------------------------------------------------------

    def __enter__(self) -> DatasetWriter:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._state != "committed":
            if exc_type is None and self._state in ("open", "poisoned"):
                logger.warning("leaving the DatasetWriter for %s without commit(): discarding", self.root)
            self.abort()

    # -- public API -----------------------------------------------------------------------------------------

    @property
    def episodes_added(self) -> list[int]:
        """Indices of the episodes saved in this transaction so far."""
        return sorted(self._lengths)

    def open(self) -> None:
        """Lock, clean up after a killed writer, and stage the dataset (called by ``with``)."""
        if self._state != "new":
            raise TransactionError("a DatasetWriter can be opened only once")
        self.root.parent.mkdir(parents=True, exist_ok=True)
        quiet_encoders()
        self._acquire_lock()
        try:
            self._recover()
            self._stage()
        except BaseException:
            self._discard_staging()
            self._release_lock()
            self._state = "closed"
            raise
        self._state = "open"

    def add_episode(self, frames: Iterable[Mapping[str, Any]], task: str) -> int:
        """Append one episode (an iterable of per-frame dicts keyed by feature) and return its index.

        An episode needs at least `MIN_EPISODE_FRAMES` frames. Frames hold every feature of the spec (no
        ``task``/``timestamp``/``frame_index``: lerobot adds them). Numeric values may be any array-like of the
        right size; they are cast to the feature's dtype. Images are (H, W, 3) uint8 RGB.

        If iterating `frames` or validating a frame fails, the partial episode is dropped and the writer stays
        usable. If saving fails, or the saved videos don't decode to as many frames as the table has rows, the
        transaction can only be aborted.
        """
        self._require_open()
        ds = self._dataset()
        index = ds.meta.total_episodes
        count = 0
        try:
            for frame in frames:
                self._wait_for_encoders()
                ds.add_frame(self._prepare(frame, task))
                count += 1
            if count < MIN_EPISODE_FRAMES:
                raise ValueError(
                    f"episode {index} has {count} frame(s); at least {MIN_EPISODE_FRAMES} are needed"
                )
        except BaseException:
            # Nothing of this episode reached lerobot's metadata yet: drop its buffer and the encoder threads'
            # partial videos so that the next episode starts clean.
            with contextlib.suppress(Exception):
                ds.clear_episode_buffer()
            raise
        from lerobot.utils.utils import SuppressProgressBars

        try:
            with SuppressProgressBars():  # a `datasets` progress bar per episode is only noise in a converter
                ds.save_episode()
            self._verify_episode(index, count)
        except BaseException:
            self._state = "poisoned"
            raise
        self._lengths[index] = count
        return index

    def commit(self) -> None:
        """Finalize, verify and publish the staged dataset atomically; then drop the previous version.

        With no episode added, nothing is published (an existing dataset stays as it is; no new one appears).
        """
        self._require_open()
        ds = self._dataset()
        staging = self._staging()
        try:
            # finalize() writes the parquet footers and flushes the buffered episode metadata: without it the
            # files are unreadable.
            ds.finalize()
            self._ds = None
            if not self._lengths:
                self._discard_staging()
                self._release_lock()
                self._state = "committed"
                return
            self._verify_tables()
            self._verify_links()
            self._tidy(staging)
            self._publish(staging)
        except BaseException:
            self._state = "poisoned"
            raise
        self._release_lock()
        self._state = "committed"

    def abort(self) -> None:
        """Discard everything staged; `root` is left as it was. Idempotent."""
        if self._state in ("closed", "committed"):
            return
        if self._ds is not None:
            _shut_down(self._ds)
            self._ds = None
        self._discard_staging()
        self._release_lock()
        self._state = "closed"

    def _encoder(self) -> RGBEncoderConfig:
        return encoder_config(self.codec, crf=self._crf, preset=self._preset, gop=self._gop)

    # -- opening --------------------------------------------------------------------------------------------

    def _acquire_lock(self) -> None:
        lock = open(self.lock_path, "a+", encoding="utf-8")  # noqa: SIM115 (held until commit/abort)
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            lock.close()
            raise DatasetLockedError(
                f"dataset {self.root} is being written by another conversion (pid {holder}); "
                f"wait for it or remove the stale lock {self.lock_path}"
            ) from None
        except BaseException:
            lock.close()
            raise
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        self._lock_file = lock

    def _release_lock(self) -> None:
        # The lock file itself stays: unlinking it would let a waiting writer lock an orphaned inode while a
        # third one creates a fresh file.
        if self._lock_file is not None:
            with contextlib.suppress(OSError):
                self._lock_file.seek(0)
                self._lock_file.truncate()
                fcntl.flock(self._lock_file.fileno(), fcntl.LOCK_UN)
            self._lock_file.close()
            self._lock_file = None

    def _recover(self) -> None:
        """Under the lock, every staging/old directory is a leftover of a writer that died."""
        parent = self.root.parent
        olds = sorted(
            (p for p in parent.iterdir() if p.name.startswith(self._old_prefix) and p.is_dir()),
            key=lambda p: p.stat().st_mtime_ns,
        )
        if olds and not self.root.exists():
            # A swap without RENAME_EXCHANGE died between its two renames: the commit never completed, so put
            # the previous version back.
            logger.warning("restoring %s from the interrupted commit's %s", self.root, olds[-1].name)
            os.rename(olds[-1], self.root)
            fsync_path(parent)
            olds = olds[:-1]
        for old in olds:
            logger.warning("removing %s, a previous version left by an interrupted commit", old)
            shutil.rmtree(old, ignore_errors=True)
        for stale in parent.iterdir():
            if stale.name.startswith(self._staging_prefix) and stale.is_dir():
                logger.warning("removing %s, left by a conversion that did not finish", stale)
                shutil.rmtree(stale, ignore_errors=True)

    def _stage(self) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        staging = self.root.parent / f"{self._staging_prefix}{os.getpid()}-{secrets.token_hex(4)}"
        rgb_encoder = self._encoder()
        info_path = self.root / "meta" / "info.json"
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"{self.root} exists and is not a directory")
        self.extending = self.root.exists() and any(self.root.iterdir())
        if self.extending:
            if not info_path.is_file():
                raise ValueError(f"{self.root} is not empty and holds no LeRobot dataset (no meta/info.json)")
            info = json.loads(info_path.read_text(encoding="utf-8"))
            check_compatible(
                info,
                self.features,
                fps=self.fps,
                robot_type=self.robot_type,
                codec=self.codec,
                where=self.root,
            )
            self.staging = staging
            staging.mkdir()
            self._staged, self._linked = stage_tree(
                self.root, staging, _files_written_on_resume(self.root, info)
            )
            self._ds = LeRobotDataset.resume(
                self.repo_id,
                root=staging,
                rgb_encoder=rgb_encoder,
                encoder_threads=self._encoder_threads,
                streaming_encoding=True,
                encoder_queue_maxsize=self._queue_frames,
            )
        else:
            self.staging = staging  # created by lerobot, which insists on a fresh directory
            self._ds = LeRobotDataset.create(
                self.repo_id,
                fps=self.fps,
                features=self.features,
                root=staging,
                robot_type=self.robot_type,
                use_videos=True,
                rgb_encoder=rgb_encoder,
                encoder_threads=self._encoder_threads,
                # Frames go straight to per-camera encoder threads: no PNG round trip through the disk.
                streaming_encoding=True,
                encoder_queue_maxsize=self._queue_frames,
            )
        self._first_new_episode = self._ds.meta.total_episodes
        self._frames_before = self._ds.meta.total_frames

    # -- writing --------------------------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._state == "poisoned":
            raise TransactionError(
                f"an earlier failure left the staged dataset for {self.root} inconsistent; it can only be aborted"
            )
        if self._state != "open":
            raise TransactionError(f"the DatasetWriter for {self.root} is not open (state: {self._state})")

    def _dataset(self) -> LeRobotDataset:
        if self._ds is None:
            raise TransactionError("no dataset is staged")
        return self._ds

    def _staging(self) -> Path:
        if self.staging is None:
            raise TransactionError("no dataset is staged")
        return self.staging

    def _prepare(self, frame: Mapping[str, Any], task: str) -> dict[str, Any]:
        """A copy of `frame` for lerobot (which pops keys), numeric values cast to the feature's dtype."""
        out: dict[str, Any] = {}
        for key, value in frame.items():
            ft = self.features.get(key)
            if ft is not None and ft["dtype"] not in ("video", "image", "string"):
                array = np.asarray(value)
                shape = tuple(ft["shape"])
                if array.size == int(np.prod(shape)) and array.dtype.kind in "biuf":
                    value = array.astype(ft["dtype"], copy=False).reshape(shape)
            out[key] = value
        out["task"] = task
        return out

    def _wait_for_encoders(self) -> None:
        """Back-pressure: lerobot's streaming encoder *drops* a frame when a camera's queue stays full for
        0.1 s (made for live recording). A converter can outrun the encoder, so wait for room instead."""
        assert self._ds is not None
        encoder = getattr(self._ds.writer, "_streaming_encoder", None)
        queues = getattr(encoder, "_frame_queues", None) or {}
        threads = getattr(encoder, "_threads", None) or {}
        while True:
            full = [k for k, q in queues.items() if q.full() and k in threads and threads[k].is_alive()]
            if not full:
                return
            time.sleep(0.002)

    def _verify_episode(self, index: int, rows: int) -> None:
        """Each video of the episode decodes to exactly as many frames as its table has rows."""
        ds = self._dataset()
        latest = ds.meta.latest_episode
        if latest is None or int(latest["episode_index"][0]) != index:
            raise RuntimeError(f"lerobot did not record episode {index}'s metadata")
        if int(latest["length"][0]) != rows:
            raise VideoFrameCountError(
                f"episode {index}: lerobot recorded {latest['length'][0]} rows, {rows} frames were added"
            )
        staging = self._staging()
        for key in ds.meta.video_keys:
            path = staging / ds.meta.video_path.format(
                video_key=key,
                chunk_index=int(latest[f"videos/{key}/chunk_index"][0]),
                file_index=int(latest[f"videos/{key}/file_index"][0]),
            )
            start = float(latest[f"videos/{key}/from_timestamp"][0])
            end = float(latest[f"videos/{key}/to_timestamp"][0])
            decoded = _count_video_frames(path, start, end, self.fps)
            if decoded != rows:
                raise VideoFrameCountError(
                    f"episode {index}: video {key} ({path.relative_to(staging)}, {start:.3f}-{end:.3f} s) "
                    f"decodes to {decoded} frames but the table has {rows} rows"
                )

    # -- committing -----------------------------------------------------------------------------------------

    def _new_files(self, tree: str) -> list[Path]:
        """The parquet files of `tree` that this transaction created."""
        staging = self._staging()
        return sorted(
            p for p in (staging / tree).glob("*/*.parquet") if p.relative_to(staging) not in self._staged
        )

    def _verify_tables(self) -> None:
        """After finalize: the new parquet files hold exactly the episodes and rows that were added."""
        import pyarrow.parquet as pq

        rows: dict[int, int] = {}
        for path in self._new_files("data"):
            column = pq.read_table(path, columns=["episode_index"]).column("episode_index").to_numpy()
            for episode, n in zip(*np.unique(column, return_counts=True), strict=True):
                rows[int(episode)] = rows.get(int(episode), 0) + int(n)
        if rows != self._lengths:
            raise RuntimeError(f"data files hold rows per episode {rows}, expected {self._lengths}")
        recorded: dict[int, int] = {}
        for path in self._new_files("meta/episodes"):
            table = pq.read_table(path, columns=["episode_index", "length"])
            for episode, n in zip(
                table.column("episode_index").to_pylist(), table.column("length").to_pylist(), strict=True
            ):
                recorded[int(episode)] = int(n)
        if recorded != self._lengths:
            raise RuntimeError(f"episode metadata records lengths {recorded}, expected {self._lengths}")
        info = json.loads((self._staging() / "meta" / "info.json").read_text(encoding="utf-8"))
        expected = (
            self._first_new_episode + len(self._lengths),
            self._frames_before + sum(self._lengths.values()),
        )
        if (info["total_episodes"], info["total_frames"]) != expected:
            raise RuntimeError(
                f"info.json counts {info['total_episodes']} episodes / {info['total_frames']} frames, "
                f"expected {expected[0]} / {expected[1]}"
            )

    def _verify_links(self) -> None:
        """Hard links share their inode with the published version: none may have been written in place."""
        staging = self._staging()
        for rel, before in self._linked.items():
            try:
                st = (staging / rel).stat()
            except FileNotFoundError:
                continue  # replaced or removed: the original inode is untouched
            if st.st_ino == before.ino and (st.st_size, st.st_mtime_ns) != (before.size, before.mtime_ns):
                raise RuntimeError(
                    f"{rel} was modified in place although it is shared with the published dataset "
                    f"{self.root}; that file may be damaged"
                )

    def _tidy(self, staging: Path) -> None:
        """Drop lerobot's empty temporary directories and make the new files durable before the swap."""
        for leftover in (staging / "images",):
            if leftover.is_dir():
                shutil.rmtree(leftover)
        for child in staging.iterdir():
            if child.is_dir() and child.name.startswith("tmp") and not any(child.iterdir()):
                child.rmdir()
        for dirpath, _, filenames in os.walk(staging):
            for name in filenames:
                path = Path(dirpath) / name
                if path.relative_to(staging) not in self._linked:
                    fsync_path(path)
            fsync_path(Path(dirpath))

    def _publish(self, staging: Path) -> None:
        parent = self.root.parent
        if not self.root.exists():
            os.rename(staging, self.root)
            self.staging = None
            fsync_path(parent)
            return
        if exchange_paths(staging, self.root):
            old = staging  # now names the previous version
        else:
            old = parent / f"{self._old_prefix}{os.getpid()}-{secrets.token_hex(4)}"
            os.rename(self.root, old)
            try:
                os.rename(staging, self.root)
            except BaseException:
                os.rename(old, self.root)
                raise
        # Published. Nothing below may fail the commit; a leftover `old` is removed by the next writer.
        self.staging = None
        try:
            fsync_path(parent)
            shutil.rmtree(old)
        except OSError as exc:
            logger.warning(
                "published %s but could not finish removing the previous version: %s", self.root, exc
            )

    def _discard_staging(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None


def _shut_down(ds: LeRobotDataset) -> None:
    """Stop lerobot's encoder threads and writers so nothing writes into a staging dir being removed."""
    writer = getattr(ds, "writer", None)
    with contextlib.suppress(Exception):
        if writer is not None:
            writer.cancel_pending_videos()
    with contextlib.suppress(Exception):
        ds.finalize()
    # If finalize() failed half-way, its __del__ safety nets would run it again later and could recreate
    # directories inside the removed staging tree: mark everything finalized.
    for obj in (ds, writer, getattr(ds, "meta", None)):
        if obj is not None:
            with contextlib.suppress(Exception):
                obj._finalized = True
    with contextlib.suppress(Exception):
        ds._is_finalized = True
