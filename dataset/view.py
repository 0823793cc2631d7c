"""`vtam view`: one episode, from its MCAP or from a converted dataset, as a Rerun recording (.rrd).

Both exports lay out the same views: the front, wrist and tactile images in a row (the tactile image with an
arrow for the shear, fx and fy of the virtual force), and below them plots whose series carry their names.

* From an MCAP episode (`export_mcap`) every stream keeps its own rate and its own device capture times, on one
  ``capture_time`` timestamp timeline: the camera JPEGs go into the recording as they were recorded (no decode
  or re-encode), the arm joints, TCP position, gripper and teleop command are plotted as sampled, and the
  virtual force is computed on every tactile frame the way `vtam convert` computes it.
* From a dataset (`export_dataset`) one episode is shown as training sees it: one row per frame of the 30 Hz
  grid, ``observation.state``, ``action`` and ``observation.virtual_force`` named by the features' ``names``, on
  the dataset's ``timestamp`` timeline and ``frame_index`` sequence, plus ``capture_time`` (the grid tick's
  capture time, from ``capture_ns``) so that the two exports of one episode line up.

Entity paths (`image_entity`, `SHEAR_ENTITY`, `FORCE_ENTITY`, ...) are a contract the tests read back. Viewing
never writes to the episode or the dataset: the recording is written beside a temporary name and renamed into
place when complete. Open it with ``rerun FILE.rrd``, or pass ``serve=True`` to host a web viewer on
127.0.0.1.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import rerun as rr
import rerun.blueprint as rrb
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader

from collect.recorder.messages import decode_image
from dataset import virtual_force
from dataset.convert import force_estimator, read_index
from dataset.episode import IMAGE_TOPICS, Episode, EpisodeError, read_episode
from dataset.lerobot_writer import (
    ACTION_KEY,
    CAPTURE_KEY,
    FORCE_KEY,
    FORCE_NAMES,
    JOINT_NAMES,
    STATE_KEY,
    TCP_NAMES,
)

APPLICATION_ID = "vtam-studio"
CAPTURE_TIMELINE = "capture_time"  # device capture time, host clock (Unix-epoch ns): both exports
TIMESTAMP_TIMELINE = "timestamp"  # a dataset's seconds since the episode's first frame
FRAME_TIMELINE = "frame_index"  # a dataset's frame number within the episode
CAMERAS = ("front", "wrist", "tactile")
SHEAR_ENTITY = "camera/tactile/shear"  # a child of the tactile image, so it is drawn on it
FORCE_ENTITY = "force"
INFO_ENTITY = "info"
# MCAP export: the raw streams
ARM_JOINTS_ENTITY, ARM_TCP_ENTITY, GRIPPER_ENTITY = "arm/joints", "arm/tcp", "gripper"
TELEOP_JOINTS_ENTITY = "teleop/joints"
TELEOP_TCP_ENTITY = "teleop/tcp"
TELEOP_GRIPPER_ENTITY = "teleop/gripper"
# Dataset export: one entity per feature
DATASET_SERIES = {STATE_KEY: "state", ACTION_KEY: "action", FORCE_KEY: FORCE_ENTITY}
# A press shears the gel's markers by a few pixels: drawn at 10x so that the arrow is visible on the image.
SHEAR_SCALE = 10.0
MEDIA_TYPES = {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png"}
DATASET_JPEG_QUALITY = 90  # dataset frames are decoded from video; raw RGB would be ~1 MB a frame in the .rrd
_DECODE_BATCH = 32  # video frames decoded per call: bounded memory, one seek per batch
_VIDEO_TOLERANCE_S = 1e-4  # LeRobotDataset's default: a frame must sit at its row's timestamp


def image_entity(camera: str) -> str:
    """The entity path of a camera's images, e.g. ``camera/front``."""
    return f"camera/{camera}"


# ---- shared plumbing ---------------------------------------------------------------------------------------


def default_output(target: Path, episode: int | None = None) -> Path:
    """``<episode stem>.rrd`` for an MCAP file, ``<dataset name>_episode_<n>.rrd`` for a dataset episode.

    Relative, so it lands in the current directory: writing beside the dataset would change the dataset.
    """
    return Path(f"{target.stem}.rrd" if episode is None else f"{target.name}_episode_{episode}.rrd")


def _output_path(out: Path, default_name: Path) -> Path:
    """`out` itself, or `default_name` inside it when `out` is a folder; it must end in .rrd."""
    out = Path(out)
    if out.is_dir():
        out = out / default_name
    if out.suffix != ".rrd":
        raise ValueError(f"{out}: a Rerun recording must end in .rrd (the viewer goes by the extension)")
    return out


@contextlib.contextmanager
def _recording(out: Path, name: str, blueprint: rrb.Blueprint) -> Iterator[rr.RecordingStream]:
    """A recording stream of its own (no global state) saving to `out`, complete or not there at all."""
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial")
    recording = rr.RecordingStream(APPLICATION_ID)
    # Only the episode's own clocks: the wall-clock time of the export would be a meaningless timeline.
    recording.set_log_time_enabled(False)
    recording.save(partial, default_blueprint=blueprint)
    try:
        recording.send_recording_name(name)
        yield recording
        recording.flush()
    except BaseException:
        recording.disconnect()
        partial.unlink(missing_ok=True)
        raise
    recording.disconnect()
    os.replace(partial, out)


def _series(
    recording: rr.RecordingStream,
    entity: str,
    names: Sequence[str],
    indexes: Sequence[rr.TimeColumn],
    values: np.ndarray,
    *,
    width: float | None = None,
) -> None:
    """Plot `values` (N, K) as K named lines at the N times of `indexes`, in one columnar send."""
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    if values.shape[1] != len(names):
        raise ValueError(f"{entity}: {values.shape[1]} columns but {len(names)} names ({list(names)})")
    recording.log(entity, rr.SeriesLines(names=list(names), widths=width), static=True)
    if len(values):
        columns = rr.Scalars.columns(scalars=values.ravel()).partition(np.full(len(values), values.shape[1]))
        recording.send_columns(entity, indexes=list(indexes), columns=columns)


def _capture_column(capture_ns: np.ndarray) -> rr.TimeColumn:
    # As datetime64[ns]: rerun reads a plain number as seconds, and float seconds would lose the nanoseconds.
    return rr.TimeColumn(
        CAPTURE_TIMELINE, timestamp=np.asarray(capture_ns, np.int64).astype("datetime64[ns]")
    )


def _shear(recording: rr.RecordingStream, force: np.ndarray, width: int, height: int) -> None:
    """The shear (fx, fy) as an arrow from the tactile image's centre; cleared when the force is unknown."""
    fx, fy = float(force[0]), float(force[1])
    if not (np.isfinite(fx) and np.isfinite(fy)):
        # a markers estimate with too few tracked markers: do not leave the previous frame's arrow standing
        recording.log(SHEAR_ENTITY, rr.Clear(recursive=False))
        return
    recording.log(
        SHEAR_ENTITY,
        rr.Arrows2D(
            origins=[[width / 2.0, height / 2.0]],
            vectors=[[SHEAR_SCALE * fx, SHEAR_SCALE * fy]],
            colors=[[255, 60, 60]],
            radii=[1.5],
        ),
    )


def _blueprint(plots: Sequence[rrb.View], *, timeline: str) -> rrb.Blueprint:
    """The images in a row, the plots below (two to a row), the time panel on `timeline`."""
    images = rrb.Horizontal(
        *(rrb.Spatial2DView(origin=image_entity(camera), name=camera) for camera in CAMERAS),
        column_shares=[4, 4, 3],  # the tactile image is 320x240, the cameras 640x480
    )
    return rrb.Blueprint(
        rrb.Vertical(images, rrb.Grid(*plots, grid_columns=2), row_shares=[2, 3]),
        rrb.TimePanel(timeline=timeline),
        collapse_panels=False,
    )


def _plot(name: str, *entities: str) -> rrb.View:
    return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ /{e}" for e in entities])


def _info_view() -> rrb.View:
    return rrb.TextDocumentView(origin=INFO_ENTITY, name="episode")


def _info(recording: rr.RecordingStream, title: str, fields: dict[str, Any]) -> None:
    lines = [f"# {title}", ""] + [f"- **{k}**: {v}" for k, v in fields.items() if v not in (None, "", [])]
    recording.log(INFO_ENTITY, rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)


# ---- from an MCAP episode ----------------------------------------------------------------------------------


def raw_images(path: Path, topic: str) -> Iterator[tuple[int, bytes, str]]:
    """(capture ns, encoded payload, media type) of every image on `topic`, in file order, undecoded.

    The capture time is the message's publish time, as `dataset.episode` reads it.
    """
    with Path(path).open("rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[topic], log_time_order=True):
            image = CompressedImage()
            try:
                image.ParseFromString(message.data)
            except Exception as e:  # protobuf raises its own DecodeError
                raise EpisodeError(f"{path}: a {topic} message is damaged ({e})") from e
            media_type = MEDIA_TYPES.get(image.format.lower())
            if media_type is None:
                raise EpisodeError(
                    f"{path}: {topic} holds {image.format!r} images; only JPEG and PNG are shown"
                )
            yield message.publish_time, image.data, media_type


def export_mcap(path: Path, out: Path, *, force_method: str | None = None) -> Path:
    """Export the episode at `path` (.mcap) to the Rerun recording `out` (.rrd); returns `out`.

    Images are logged straight from the file's JPEG payloads; the virtual force is estimated on every
    tactile frame (`force_method`: one of `dataset.virtual_force.METHODS`, default its `DEFAULT_METHOD`)
    against a no-contact reference chosen as `vtam convert` chooses it. Raises `EpisodeError` for a file
    that is not a readable episode (a truncated one included: viewing never repairs it in place).
    """
    path = Path(path)
    method = force_method or virtual_force.DEFAULT_METHOD
    if method not in virtual_force.METHODS:
        raise ValueError(
            f"unknown virtual-force method {method!r}; choose one of {', '.join(virtual_force.METHODS)}"
        )
    out = _output_path(out, default_output(path))
    episode = read_episode(path, recover_truncated=False)
    estimator, reference = force_estimator(episode, method)
    plots = [
        _plot("joints (rad): measured, sent", ARM_JOINTS_ENTITY, TELEOP_JOINTS_ENTITY),
        _plot("TCP position (m): measured, commanded", ARM_TCP_ENTITY, TELEOP_TCP_ENTITY),
        _plot("gripper (0 closed .. 850 open)", GRIPPER_ENTITY, TELEOP_GRIPPER_ENTITY),
        _plot(f"virtual force ({method}): fx, fy px; fz px/px", FORCE_ENTITY),
        _info_view(),
    ]
    with _recording(out, path.stem, _blueprint(plots, timeline=CAPTURE_TIMELINE)) as recording:
        _info(recording, path.name, _mcap_info(episode, method, reference))
        _log_mcap_series(recording, episode)
        for camera in ("front", "wrist"):
            _log_raw_images(recording, episode, camera)
        force = _log_tactile(recording, episode, estimator)
        _series(recording, FORCE_ENTITY, FORCE_NAMES, [_capture_column(force[0])], force[1])
    return out


def _log_mcap_series(recording: rr.RecordingStream, episode: Episode) -> None:
    streams, arm, grip, tele = episode.streams, episode.arm, episode.gripper, episode.teleop
    at = {name: [_capture_column(streams[name].capture_ns)] for name in ("arm", "gripper", "teleop")}
    _series(recording, ARM_JOINTS_ENTITY, JOINT_NAMES, at["arm"], arm["joints"])
    _series(recording, ARM_TCP_ENTITY, TCP_NAMES, at["arm"], arm["tcp_position"])
    position_target = np.column_stack([grip["position"], grip["target"]])
    _series(recording, GRIPPER_ENTITY, ["gripper", "gripper target"], at["gripper"], position_target)
    # The command's series are thinner: in one plot with the measured ones, the gap between them is the lag.
    # sent_joints is NaN where the driver rejected the command, which the plot shows as a gap.
    cmd_joints = [f"cmd {n}" for n in JOINT_NAMES]
    _series(recording, TELEOP_JOINTS_ENTITY, cmd_joints, at["teleop"], tele["sent_joints"], width=1.0)
    cmd_tcp = [f"cmd {n}" for n in TCP_NAMES]
    _series(recording, TELEOP_TCP_ENTITY, cmd_tcp, at["teleop"], tele["tcp_position"], width=1.0)
    _series(recording, TELEOP_GRIPPER_ENTITY, ["cmd gripper"], at["teleop"], tele["gripper"], width=1.0)


def _log_raw_images(recording: rr.RecordingStream, episode: Episode, camera: str) -> None:
    for capture_ns, data, media_type in raw_images(episode.path, IMAGE_TOPICS[camera]):
        recording.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(capture_ns, "ns"))
        recording.log(image_entity(camera), rr.EncodedImage(contents=data, media_type=media_type))


def _log_tactile(
    recording: rr.RecordingStream, episode: Episode, estimator: virtual_force.Estimator
) -> tuple[np.ndarray, np.ndarray]:
    """Log the tactile images with their shear arrows; (capture ns (T,), force (T, 3)) per tactile frame."""
    times: list[int] = []
    forces: list[np.ndarray] = []
    topic = IMAGE_TOPICS["tactile"]
    for n, (capture_ns, data, media_type) in enumerate(raw_images(episode.path, topic)):
        try:
            frame = decode_image(data)
        except ValueError as e:
            raise EpisodeError(f"{episode.path}: {topic} frame {n} is damaged: {e}") from e
        force = estimator(frame, name=f"{topic} frame {n}")
        recording.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(capture_ns, "ns"))
        recording.log(image_entity("tactile"), rr.EncodedImage(contents=data, media_type=media_type))
        _shear(recording, force, frame.shape[1], frame.shape[0])
        times.append(capture_ns)
        forces.append(force)
    force_array = np.array(forces, dtype=np.float64).reshape(len(forces), 3)
    return np.array(times, dtype=np.int64), force_array


def _mcap_info(episode: Episode, method: str, reference: dict[str, Any]) -> dict[str, Any]:
    info, outcome = episode.info, episode.outcome
    counts = {name: len(s.capture_ns) for name, s in episode.streams.items()}
    return {
        "task": episode.task,
        "instruction": info.get("instruction"),
        "operator": info.get("operator"),
        "success": outcome.get("success"),
        "notes": outcome.get("notes"),
        "stop reason": outcome.get("stop_reason"),
        "samples": ", ".join(f"{k} {v}" for k, v in counts.items()),
        "warnings": "; ".join(episode.warnings),
        "virtual force": f"{method}; reference: {reference.get('reason')}",
        "shear arrow": f"fx, fy drawn x{SHEAR_SCALE:g}",
    }


# ---- from a dataset ----------------------------------------------------------------------------------------


def dataset_info(root: Path) -> dict[str, Any]:
    """The dataset's ``meta/info.json``; ValueError when `root` is not a LeRobot dataset."""
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise ValueError(f"{root}: not a LeRobot dataset (it has no meta/info.json)")
    try:
        info = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from e
    if not isinstance(info, dict) or "features" not in info:
        raise ValueError(f"{path} has no features: is it a LeRobot v3 dataset?")
    return info


def _names(key: str, feature: dict[str, Any]) -> list[str]:
    """A vector feature's component names; lerobot also allows {"axes": [...]} or none at all."""
    names = feature.get("names")
    if isinstance(names, dict) and names:
        names = next(iter(names.values()))
    size = int(np.prod(feature.get("shape") or (1,)))
    if isinstance(names, list) and len(names) == size:
        return [str(n) for n in names]
    return [f"{key}[{i}]" for i in range(size)]


def _column(table: pa.Table, key: str) -> np.ndarray:
    """A parquet column as (N, K) numpy: lerobot stores vectors as fixed-size lists."""
    column = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        return np.asarray(column.flatten().to_numpy(zero_copy_only=False)).reshape(len(column), -1)
    return np.asarray(column.to_numpy(zero_copy_only=False)).reshape(len(column), -1)


def episode_record(root: Path, episode_index: int) -> dict[str, Any]:
    """The episode's row of ``meta/episodes`` (its length, tasks, data and video file indices), stats left out."""
    for path in sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet")):
        wanted = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
        rows = pq.read_table(path, columns=wanted, filters=[("episode_index", "=", episode_index)])
        if rows.num_rows:
            return dict(rows.to_pylist()[0])
    raise ValueError(
        f"{root}: meta/episodes has no record of episode {episode_index}; the dataset is damaged"
    )


def export_dataset(root: Path, episode_index: int, out: Path) -> Path:
    """Export episode `episode_index` of the LeRobot v3 dataset at `root` to the Rerun recording `out`.

    The rows come straight from the episode's parquet files (as the dataset's ``meta/info.json`` lays them
    out), the images from its videos through lerobot's decoder, re-encoded as JPEG for the recording. Raises
    ValueError when `root` is not a dataset or the episode is out of range.
    """
    root = Path(root)
    info = dataset_info(root)
    total = int(info.get("total_episodes", 0))
    if isinstance(episode_index, bool) or not 0 <= int(episode_index) < total:
        span = f"0..{total - 1}" if total else "none"
        raise ValueError(f"{root}: no episode {episode_index}; the dataset has {total} episode(s) ({span})")
    episode_index = int(episode_index)
    out = _output_path(out, default_output(root, episode_index))
    features: dict[str, dict[str, Any]] = info["features"]
    episode = episode_record(root, episode_index)
    data_path = root / info["data_path"].format(
        chunk_index=episode["data/chunk_index"], file_index=episode["data/file_index"]
    )
    table = pq.read_table(data_path, filters=[("episode_index", "=", episode_index)]).sort_by("frame_index")
    if table.num_rows != int(episode["length"]):
        raise ValueError(
            f"{data_path}: episode {episode_index} has {table.num_rows} rows, its metadata {episode['length']}"
        )
    timestamps = _column(table, "timestamp")[:, 0].astype(np.float64)
    frame_index = _column(table, "frame_index")[:, 0].astype(np.int64)
    indexes = [
        rr.TimeColumn(TIMESTAMP_TIMELINE, duration=timestamps),
        rr.TimeColumn(FRAME_TIMELINE, sequence=frame_index),
    ]
    tick_ns = _tick_capture_ns(table, features)
    if tick_ns is not None:
        indexes.append(_capture_column(tick_ns))

    series = {key: entity for key, entity in DATASET_SERIES.items() if key in features}
    plots = [_plot(f"{key} ({entity})", entity) for key, entity in series.items()] + [_info_view()]
    name = f"{root.name} episode {episode_index}"
    with _recording(out, name, _blueprint(plots, timeline=TIMESTAMP_TIMELINE)) as recording:
        _info(recording, name, _dataset_episode_info(root, episode, info))
        for key, entity in series.items():
            _series(recording, entity, _names(key, features[key]), indexes, _column(table, key))
        force = _column(table, FORCE_KEY) if FORCE_KEY in features else None
        for key in (k for k, feature in features.items() if feature.get("dtype") == "video"):
            camera = key.removeprefix("observation.images.")
            video = root / info["video_path"].format(
                video_key=key,
                chunk_index=episode[f"videos/{key}/chunk_index"],
                file_index=episode[f"videos/{key}/file_index"],
            )
            # the episode's place in a video file that may hold several; python floats, as lerobot passes
            # them (its decoders compare them with float32 frame times)
            start = float(episode[f"videos/{key}/from_timestamp"])
            frames = _video_frames(video, [start + t for t in timestamps.tolist()])
            for row, frame in enumerate(frames):
                recording.set_time(TIMESTAMP_TIMELINE, duration=float(timestamps[row]))
                recording.set_time(FRAME_TIMELINE, sequence=int(frame_index[row]))
                if tick_ns is not None:
                    recording.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(int(tick_ns[row]), "ns"))
                recording.log(image_entity(camera), _jpeg(frame))
                if camera == "tactile" and force is not None:
                    _shear(recording, force[row], frame.shape[1], frame.shape[0])
    return out


def _tick_capture_ns(table: pa.Table, features: dict[str, dict[str, Any]]) -> np.ndarray | None:
    """Each row's grid tick in capture time (the arm's column: it is interpolated at the tick), if stored."""
    if CAPTURE_KEY not in features:
        return None
    names = _names(CAPTURE_KEY, features[CAPTURE_KEY])
    column = names.index("arm") if "arm" in names else 0
    return _column(table, CAPTURE_KEY)[:, column].astype(np.int64)


def _video_frames(video: Path, timestamps: Sequence[float]) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 RGB frames of `video` at `timestamps` (s), decoded a batch at a time."""
    # lerobot (and torch with it) only here: viewing an MCAP does not need the ML stack
    from lerobot.datasets.video_utils import decode_video_frames

    for start in range(0, len(timestamps), _DECODE_BATCH):
        batch = list(timestamps[start : start + _DECODE_BATCH])
        try:
            frames = decode_video_frames(video, batch, _VIDEO_TOLERANCE_S, return_uint8=True)
        # the decoders raise their own types (lerobot's FrameTimestampError, PyAV's and torchcodec's errors)
        except Exception as e:
            raise ValueError(
                f"{video}: cannot decode frames at {batch[0]:.3f}..{batch[-1]:.3f} s: {e}"
            ) from e
        yield from frames.permute(0, 2, 3, 1).numpy()


def _jpeg(rgb: np.ndarray) -> rr.EncodedImage:
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, DATASET_JPEG_QUALITY]
    )
    if not ok:
        raise ValueError(f"cv2 could not encode a {rgb.shape} frame")
    return rr.EncodedImage(contents=buffer.tobytes(), media_type="image/jpeg")


def _dataset_episode_info(root: Path, episode: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
    episode_index = episode["episode_index"]
    record: dict[str, Any] = {}
    with contextlib.suppress(ValueError, OSError):  # a dataset vtam did not write has no index
        record = next((r for r in read_index(root) if r.get("episode_index") == episode_index), {})
    force = record.get("virtual_force") or {}
    return {
        "tasks": ", ".join(episode["tasks"]) if episode.get("tasks") else None,
        "frames": f"{episode['length']} at {info.get('fps')} fps",
        "source": record.get("source"),
        "span": record.get("span"),
        "success": record.get("success"),
        "notes": record.get("notes"),
        "gaps": record.get("gaps"),
        "virtual force": force.get("method"),
        "shear arrow": f"fx, fy drawn x{SHEAR_SCALE:g}",
    }


# ---- dispatch and serving ----------------------------------------------------------------------------------


def view(
    target: Path,
    *,
    episode: int | None = None,
    out: Path | None = None,
    serve: bool = False,
    port: int = 9876,
    web_port: int = 9090,
    force_method: str | None = None,
    log: Callable[[str], None] = print,
) -> Path:
    """Export `target` (an .mcap episode, or a dataset folder with `episode`) to a .rrd and return its path.

    `out`: the .rrd to write, or a folder for it; default `default_output(...)` in the current directory.
    With `serve`, then host it in a web viewer on 127.0.0.1 (gRPC on `port`, HTTP on `web_port`) until
    interrupted. `force_method` applies to MCAP episodes (a dataset stores its own virtual force).
    """
    target = Path(target)
    if target.is_dir():
        if not (target / "meta" / "info.json").is_file():
            hint = "; it holds .mcap episodes: name one of them" if any(target.glob("*.mcap")) else ""
            raise ValueError(f"{target}: not a LeRobot dataset (it has no meta/info.json){hint}")
        total = int(dataset_info(target).get("total_episodes", 0))
        if episode is None:
            raise ValueError(
                f"{target} is a dataset of {total} episode(s): choose one with --episode (0..{total - 1})"
            )
        if force_method is not None:
            raise ValueError("--force-method applies to MCAP episodes; a dataset stores its virtual force")
        path = export_dataset(
            target, episode, _output_path(out or Path.cwd(), default_output(target, episode))
        )
    elif target.is_file():
        if episode is not None:
            raise ValueError(
                f"{target} is one episode file; --episode selects an episode of a dataset folder"
            )
        path = export_mcap(
            target, _output_path(out or Path.cwd(), default_output(target)), force_method=force_method
        )
    else:
        raise EpisodeError(f"{target}: no such episode file or dataset folder")
    log(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it with `rerun {path}`")
    if serve:
        _serve_until_interrupted(path, port=port, web_port=web_port, log=log)
    return path


def _serve_until_interrupted(path: Path, *, port: int, web_port: int, log: Callable[[str], None]) -> None:
    process = serve_recording(path, port=port, web_port=web_port)
    log(f"serving it at {web_url(port, web_port)} (Ctrl-C to stop)")

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    # The server runs in a session of its own, out of reach of the terminal's Ctrl-C and of a SIGTERM sent
    # to this process: both must come through here to stop it.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, interrupt) if main_thread else None
    try:
        process.wait()
    except KeyboardInterrupt:
        pass
    finally:
        stop(process)
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def web_url(port: int, web_port: int) -> str:
    """The address of the web viewer `serve_recording` hosts, connected to its gRPC server."""
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{port}%2Fproxy"


def rerun_executable() -> str:
    """The Rerun viewer binary the installed rerun-sdk ships (``RERUN_CLI_PATH`` overrides it, as for `rerun`).

    The binary itself, not the ``rerun`` Python entry point: that wrapper runs the binary as a child of its
    own, which terminating the wrapper leaves running.
    """
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    import rerun_cli

    bundled = Path(rerun_cli.__file__).parent / "rerun"
    if bundled.is_file():
        return str(bundled)
    found = shutil.which("rerun")
    if found is None:
        raise RuntimeError("cannot find the rerun viewer binary; is rerun-sdk installed in this environment?")
    return found


def serve_recording(
    recording: Path, *, port: int = 9876, web_port: int = 9090, timeout_s: float = 20.0
) -> subprocess.Popen[bytes]:
    """Start rerun's web viewer and gRPC server for `recording`, bound to 127.0.0.1; stop it with `stop`.

    The Python SDK's `serve_grpc` / `serve_web_viewer` (0.41) take no bind address, so this runs rerun's own
    CLI (`rerun --serve-web --bind 127.0.0.1`), which also keeps the server out of this process's memory.
    Returns once the web viewer answers; RuntimeError when the server exits first (most often: a port is
    taken) or does not answer within `timeout_s`.
    """
    command = [
        *(rerun_executable(), "--serve-web", "--bind", "127.0.0.1"),
        *("--port", str(port), "--web-viewer-port", str(web_port), str(recording)),
    ]
    # a session of its own: `stop` signals the whole group, so nothing it starts outlives it
    process = subprocess.Popen(command, stdin=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(
                f"the Rerun server exited at once (code {process.returncode}); is port {port} or {web_port} taken?"
            )
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", web_port), timeout=0.2):
            return process
        time.sleep(0.1)
    stop(process)
    raise RuntimeError(f"the Rerun web viewer did not answer on 127.0.0.1:{web_port} within {timeout_s:g} s")


def stop(process: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    """Stop a server `serve_recording` started, with its process group: SIGTERM, SIGKILL after `timeout_s`."""
    if process.poll() is not None:
        return
    # the group `serve_recording` created has the server's pid as its id
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
