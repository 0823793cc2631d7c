"""MCAP episodes to a LeRobot v3 dataset (`vtam convert`).

Per episode: read it (recovering a truncated file, saying so), put every stream on one 30 Hz grid of capture
times (`dataset.align`), apply the gap policy, compute the virtual force from the tactile stream
(`dataset.virtual_force`), and feed one frame dict per tick to lerobot's own writer through the transactional
`DatasetWriter`: the dataset is extended in a staging copy and published only when every episode is in.

Preparing an episode (reading, aligning, virtual force) runs in worker processes, one per spare core, while the
main process decodes the camera frames and lerobot encodes the videos.

Beside the dataset, `vtam_episodes.jsonl` (one JSON object per line, ignored by lerobot) keeps what LeRobot has
no place for, per dataset episode:

    episode_index, source (the MCAP path), sha256 (of the MCAP), task, instruction, operator, success, notes,
    tags, events, sync (the recorder's diagnostics: ok + problems), recovered, gaps, span (first/last tick
    of the source episode kept), partial (a span cut off by a gap: its success is left unlabelled),
    virtual_force (method + reference choice), converted_at, software_version

A source whose sha256 is already listed is skipped, so converting an episode twice does not duplicate it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NoReturn

import numpy as np

from dataset.align import (
    Span,
    align_nearest,
    common_span,
    default_tolerance_ns,
    gap_report,
    interpolate,
    keep_spans,
    make_grid,
)
from dataset.episode import IMAGE_TOPICS, Episode, EpisodeError, decode_ticks, read_episode

GapPolicy = Literal["drop-episode", "drop-span"]
INDEX_FILE = "vtam_episodes.jsonl"
GRIPPER_OPEN = 850.0
NOMINAL_HZ = {"front": 30.0, "wrist": 30.0, "tactile": 25.0, "arm": 100.0, "gripper": 30.0, "teleop": 30.0}


@dataclass(frozen=True)
class ConvertOptions:
    fps: int = 30  # the dataset's frame rate: every stream is resampled onto this grid
    action_space: Literal["joint", "ee"] = "joint"  # absolute joint targets + gripper, or TCP pose + gripper
    on_gap: GapPolicy = (
        "drop-episode"  # a stream missing beyond tolerance: drop the episode, or keep the spans
    )
    min_span_s: float = 2.0  # with drop-span, shorter spans between gaps are dropped too
    force_method: str | None = None  # virtual-force estimator (None: dataset.virtual_force.DEFAULT_METHOD)
    codec: str = "h264"  # a CPU video encoder (never 'auto')
    preset: str | int | None = None  # encoder speed preset (None: the codec's default, see lerobot_writer)
    crf: int | None = None  # encoder quality (None: the codec's default)
    workers: int | None = None  # processes preparing episodes (None: one per core, at least one)
    tolerance_ms: float | None = None  # override every stream's alignment tolerance (None: from its rate)

    def __post_init__(self) -> None:
        if self.fps <= 0:
            raise ValueError("fps must be positive")
        if self.on_gap not in ("drop-episode", "drop-span"):
            raise ValueError(f"on_gap must be 'drop-episode' or 'drop-span', not {self.on_gap!r}")
        if self.min_span_s < 0:
            raise ValueError("min_span_s must be >= 0")


@dataclass
class Prepared:
    """Everything about one episode except its camera frames, small enough to cross a process boundary."""

    source: Path
    sha256: str
    task: str
    info: dict[str, Any]
    outcome: dict[str, Any]
    sync: dict[str, Any] | None
    recovered: str | None
    warnings: list[str]
    gaps: str
    spans: list[Span]
    ticks: int  # length of the episode's whole grid
    positions: dict[str, np.ndarray]  # per image stream: the file position of the frame each tick takes
    state: np.ndarray  # (M, 16)
    action: np.ndarray  # (M, 7) or (M, 10)
    force: np.ndarray  # (M, 3)
    capture_ns: np.ndarray  # (M, 5)
    force_info: dict[str, Any]
    shapes: dict[str, tuple[int, int]]  # (height, width) per image stream, measured on its frames


@dataclass
class EpisodeOutcome:
    source: Path
    status: Literal["converted", "skipped", "dropped", "failed"]
    message: str = ""
    dataset_episodes: list[int] = field(default_factory=list)
    frames: int = 0


@dataclass
class ConvertReport:
    dataset: Path
    episodes: list[EpisodeOutcome]
    seconds: float = 0.0
    # seconds per phase: read_align and virtual_force in the workers (summed), decode and write (decode + lerobot
    # encoding and saving, the main process's share) in the main process
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def converted(self) -> list[EpisodeOutcome]:
        return [e for e in self.episodes if e.status == "converted"]

    def summary(self) -> str:
        counts = {
            s: sum(1 for e in self.episodes if e.status == s) for s in ("converted", "skipped", "dropped")
        }
        frames = sum(e.frames for e in self.episodes)
        failed = [e for e in self.episodes if e.status == "failed"]
        line = (
            f"{self.dataset}: {counts['converted']} episode(s) converted ({frames} frames), "
            f"{counts['skipped']} already there, {counts['dropped']} dropped"
        )
        details = [f"  {e.status}: {e.source.name}: {e.message}" for e in self.episodes if e.message]
        if failed:
            line += f", {len(failed)} failed"
        return "\n".join([line, *details])


def find_episodes(paths: list[Path]) -> list[Path]:
    """Episode files named directly, or every .mcap in the folders named, in order; errors name the path."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            files = sorted(path.glob("*.mcap"))
            if not files:
                raise EpisodeError(f"{path}: no .mcap episode files in this folder")
            found += files
        elif path.is_file():
            found.append(path)
        else:
            raise EpisodeError(f"{path}: no such file or folder")
    return found


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_index(root: Path) -> list[dict[str, Any]]:
    """The per-episode records of a dataset (empty for a new one)."""
    path = root / INDEX_FILE
    if not path.exists():
        return []
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except ValueError as e:
                raise ValueError(
                    f"{path}:{n} is not valid JSON ({e}); restore it from the dataset's history"
                ) from e
    return records


def write_index(root: Path, records: list[dict[str, Any]]) -> None:
    tmp = root / f".{INDEX_FILE}.tmp"
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    os.replace(tmp, root / INDEX_FILE)


# ---- preparing one episode (runs in a worker process) ---------------------------------------------------


def prepare(path: Path, options: ConvertOptions) -> Prepared:
    """Read, align and compute the virtual force of one episode; raises EpisodeError for bad input."""
    from dataset import virtual_force

    t0 = time.perf_counter()
    episode = read_episode(path)
    sha = sha256_file(path)
    streams = episode.streams
    start, end = common_span({name: s.capture_ns for name, s in streams.items()})
    _check_span(path, episode, end - start, options.fps)
    grid = make_grid(start, end, fps=options.fps)
    if len(grid) < 2:
        raise EpisodeError(f"{path}: the streams overlap for less than one frame; nothing to convert")

    def tolerance(name: str) -> int:
        if options.tolerance_ms is not None:
            return int(options.tolerance_ms * 1e6)
        return default_tolerance_ns(NOMINAL_HZ[name], grid_hz=options.fps)

    nearest = {
        name: align_nearest(streams[name].capture_ns, grid, tolerance(name))
        for name in ("front", "wrist", "tactile", "gripper", "teleop")
    }
    arm_columns = np.concatenate(
        [episode.arm["joints"], episode.arm["tcp_position"], episode.arm["tcp_rot6d"]], 1
    )
    arm_values, arm_valid = interpolate(streams["arm"].capture_ns, arm_columns, grid, tolerance("arm"))
    valid = {name: a.valid for name, a in nearest.items()} | {"arm": arm_valid}
    report = gap_report(valid, options.fps)
    all_valid = np.logical_and.reduce(list(valid.values()))
    if report.ok:
        spans = [Span(0, len(grid))]
    elif options.on_gap == "drop-episode":
        raise _Dropped(
            f"gaps beyond tolerance ({report.describe()}); use --on-gap drop-span to keep the rest"
        )
    else:
        spans = keep_spans(all_valid, min_ticks=max(1, round(options.min_span_s * options.fps)))
        if not spans:
            raise _Dropped(f"no span of at least {options.min_span_s:g} s without gaps ({report.describe()})")

    safe = {name: np.where(a.valid, a.index, 0) for name, a in nearest.items()}
    grip = episode.gripper["position"][safe["gripper"]] / GRIPPER_OPEN
    state = np.concatenate([arm_values[:, :6], grip[:, None], arm_values[:, 6:]], axis=1)
    action = _actions(episode, safe["teleop"], arm_values, options)
    capture = np.stack(
        [
            streams["front"].capture_ns[safe["front"]],
            streams["wrist"].capture_ns[safe["wrist"]],
            streams["tactile"].capture_ns[safe["tactile"]],
            grid,  # the arm is interpolated at the tick itself
            streams["gripper"].capture_ns[safe["gripper"]],
        ],
        axis=1,
    ).astype(np.int64)
    shapes = _frame_shapes(episode, {name: safe[name][0] for name in IMAGE_TOPICS})
    t_read = time.perf_counter()

    method = options.force_method or virtual_force.DEFAULT_METHOD
    force, force_info = _virtual_force(episode, safe["tactile"], method)
    force_info["seconds"] = time.perf_counter() - t_read
    force_info["read_align_seconds"] = t_read - t0
    return Prepared(
        source=path,
        sha256=sha,
        task=episode.task,
        info=episode.info,
        outcome=episode.outcome,
        sync=episode.sync,
        recovered=episode.recovered,
        warnings=episode.warnings + _declared_shape_warnings(episode, shapes),
        gaps=report.describe(),
        spans=spans,
        ticks=len(grid),
        positions={name: streams[name].position[safe[name]] for name in ("front", "wrist", "tactile")},
        state=state.astype(np.float32),
        action=action.astype(np.float32),
        force=force.astype(np.float32),
        capture_ns=capture,
        force_info=force_info,
        shapes=shapes,
    )


# A grid this many times longer than the densest stream has samples is no recording but a clock that jumped
# (one sample stamped days away); building it would take minutes and gigabytes for nothing.
MAX_TICKS_PER_SAMPLE = 10


def _check_span(path: Path, episode: Episode, span_ns: int, fps: int) -> None:
    """Refuse a grid the samples could not fill, before building it."""
    samples = max(len(s.capture_ns) for s in episode.streams.values())
    if span_ns / 1e9 * fps > MAX_TICKS_PER_SAMPLE * samples + 10 * fps:
        longest = max(episode.streams, key=lambda n: int(np.ptp(episode.streams[n].capture_ns)))
        seconds = np.ptp(episode.streams[longest].capture_ns) / 1e9
        raise EpisodeError(
            f"{path}: the streams' capture times span {span_ns / 1e9:.0f} s but the densest stream has only "
            f"{samples} samples ({longest} spans {seconds:.0f} s): a clock jumped while recording (check the rig's "
            "clock sync); this episode cannot be converted as it is"
        )


def _frame_shapes(episode: Episode, first: dict[str, int]) -> dict[str, tuple[int, int]]:
    """(height, width) of each image stream, from a frame it holds: the dataset's features follow the data,
    not what the sidecar says (`decode_ticks` then holds every frame of a stream to that size)."""
    wanted = {IMAGE_TOPICS[name]: [int(episode.streams[name].position[i])] for name, i in first.items()}
    frames = next(decode_ticks(episode.path, wanted))
    return {
        name: (frames[IMAGE_TOPICS[name]].shape[0], frames[IMAGE_TOPICS[name]].shape[1]) for name in first
    }


def _declared_shape_warnings(episode: Episode, shapes: dict[str, tuple[int, int]]) -> list[str]:
    declared = {s.get("name"): s for s in episode.info.get("streams", []) if isinstance(s, dict)}
    out = []
    for name, (height, width) in shapes.items():
        s = declared.get(name, {})
        if s.get("height") and s.get("width") and (int(s["height"]), int(s["width"])) != (height, width):
            out.append(
                f"{name}: the episode says {s['width']}x{s['height']}, its frames are {width}x{height}"
            )
    return out


class _Dropped(Exception):
    """The gap policy dropped this episode (not an error in the file)."""


def _actions(
    episode: Episode, teleop_index: np.ndarray, arm_values: np.ndarray, options: ConvertOptions
) -> np.ndarray:
    """Absolute targets per tick: the joint target the driver sent (a rejected command keeps the previous one;
    before the first, the measured joints) or the commanded TCP pose; plus the gripper target, 0..1."""
    tele = episode.teleop
    gripper = tele["gripper"][teleop_index] / GRIPPER_OPEN
    if options.action_space == "ee":
        return np.concatenate(
            [tele["tcp_position"][teleop_index], tele["tcp_rot6d"][teleop_index], gripper[:, None]], 1
        )
    sent = tele["sent_joints"].copy()
    for i in range(len(sent)):
        if np.isnan(sent[i]).any():
            sent[i] = sent[i - 1] if i > 0 else np.nan
    joints = sent[teleop_index]
    missing = np.isnan(joints).any(axis=1)
    joints[missing] = arm_values[missing, :6]
    return np.concatenate([joints, gripper[:, None]], axis=1)


def force_estimator(episode: Episode, method: str) -> tuple[Any, dict[str, Any]]:
    """A virtual-force `Estimator` against the episode's no-contact reference, and a record of that choice.

    The reference is the calibration frame the episode stores, else chosen among a bounded sample (at most
    ~200) of its tactile frames. `vtam view` uses this too, so it plots exactly the force the dataset stores.
    """
    from dataset import virtual_force

    count = len(episode.streams["tactile"].capture_ns)
    step = max(1, count // 200)
    candidates = list(range(0, count, step))
    sample = np.stack(list(episode.frames("tactile", candidates)))
    choice = virtual_force.choose_reference(sample, calibration=episode.tactile_reference)
    reference = choice.metadata()
    # the choice's indices count sampled frames: record them as the episode's tactile frame numbers
    reference["tactile_frames"] = [candidates[i] for i in choice.indices]
    return virtual_force.Estimator(choice.frame, method=method), reference


def _virtual_force(
    episode: Episode, tactile_index: np.ndarray, method: str
) -> tuple[np.ndarray, dict[str, Any]]:
    """fx, fy, fz per tick from the tactile frame each tick takes (each distinct frame estimated once)."""
    estimator, reference = force_estimator(episode, method)
    unique = np.unique(tactile_index)
    per_frame = np.zeros((len(episode.streams["tactile"].capture_ns), 3), dtype=np.float32)
    for i, frame in zip(unique, episode.frames("tactile", unique.tolist()), strict=True):
        per_frame[i] = estimator(frame)
    return per_frame[tactile_index], {"method": method, "reference": reference}


# ---- writing ----------------------------------------------------------------------------------------------


def _prefetch(items: Iterator[Any], *, depth: int) -> Iterator[Any]:
    """Iterate `items` in a background thread, at most `depth` ahead; its exceptions re-raise here."""
    done = object()
    buffer: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def run() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        buffer.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            buffer.put(done)
        except BaseException as e:  # handed to the consumer, which raises it
            buffer.put(_Raised(e))

    thread = threading.Thread(target=run, name="decode-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = buffer.get()
            if item is done:
                return
            if isinstance(item, _Raised):
                raise item.error
            yield item
    finally:
        stop.set()
        thread.join(timeout=5.0)


@dataclass
class _Raised:
    error: BaseException


def frames_of(
    prepared: Prepared, span: Span, timings: dict[str, float] | None = None
) -> Iterator[dict[str, Any]]:
    """One lerobot frame dict per tick of `span`, decoding the camera frames as they are needed.

    Seconds spent decoding are added to `timings["decode"]` when given."""
    from dataset import lerobot_writer as lw

    ticks = range(span.start, span.stop)
    # decode in a thread of its own, a few ticks ahead: cv2 releases the GIL while it decodes, so the JPEGs
    # are unpacked on the other core while lerobot's writer works on the previous frames
    wanted = {IMAGE_TOPICS[n]: prepared.positions[n][span.start : span.stop].tolist() for n in IMAGE_TOPICS}
    images = _prefetch(decode_ticks(prepared.source, wanted), depth=8)
    success = bool(span_success(prepared, span))
    last = span.stop - 1
    for t in ticks:
        t0 = time.perf_counter()
        decoded = next(images)
        frame: dict[str, Any] = {lw.image_key(name): decoded[topic] for name, topic in IMAGE_TOPICS.items()}
        if timings is not None:
            timings["decode"] = timings.get("decode", 0.0) + time.perf_counter() - t0
        frame[lw.STATE_KEY] = prepared.state[t]
        frame[lw.ACTION_KEY] = prepared.action[t]
        frame[lw.FORCE_KEY] = prepared.force[t]
        frame[lw.CAPTURE_KEY] = prepared.capture_ns[t]
        frame[lw.SUCCESS_KEY] = np.array([t == last and success])
        frame[lw.DONE_KEY] = np.array([t == last])
        yield frame


def convert(
    sources: list[Path],
    root: Path,
    options: ConvertOptions | None = None,
    *,
    progress: Callable[[str, int, int], None] | None = None,
) -> ConvertReport:
    """Convert `sources` into the dataset at `root` (created or extended), all-or-nothing.

    `progress(file name, done, total)` is called after each source, whether converted, skipped or dropped."""
    from collect import __version__
    from dataset.lerobot_writer import DatasetWriter, features

    options = options or ConvertOptions()
    t0 = time.perf_counter()
    report = ConvertReport(dataset=root, episodes=[])
    known = {r["sha256"] for r in read_index(root)}  # read again once the writer holds the lock
    todo: list[Path] = []
    seen: set[Path] = set()
    for source in sources:
        source = Path(source).resolve()
        if source in seen:
            continue
        seen.add(source)
        todo.append(source)
    workers = options.workers or max(1, os.cpu_count() or 1)
    records: list[dict[str, Any]] = []
    timings = {"read_align": 0.0, "virtual_force": 0.0, "decode": 0.0, "write": 0.0}
    # spawn, not fork: the parent runs threads (lerobot's encoders), and forking a threaded process can deadlock
    context = multiprocessing.get_context("spawn")
    with (
        ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool,
        contextlib.ExitStack() as stack,
    ):
        futures = [(s, pool.submit(prepare, s, options)) for s in todo]
        writer: DatasetWriter | None = None
        for n, (source, future) in enumerate(futures, 1):
            try:
                prepared = future.result()
            except _Dropped as e:
                _settle(report, EpisodeOutcome(source, "dropped", str(e)), progress, n, len(futures))
                continue
            except ValueError as e:  # EpisodeError, or bad data the reader let through
                _refuse(report, futures, source, e)
            except Exception as e:
                e.add_note(f"while preparing {source}")
                raise
            if prepared.sha256 in known:
                _settle(
                    report,
                    EpisodeOutcome(source, "skipped", "already in the dataset"),
                    progress,
                    n,
                    len(futures),
                )
                continue
            timings["read_align"] += prepared.force_info["read_align_seconds"]
            timings["virtual_force"] += prepared.force_info["seconds"]
            notes = [f"recovered: {prepared.recovered}" if prepared.recovered else "", *prepared.warnings]
            outcome = EpisodeOutcome(source, "converted", "; ".join(filter(None, notes)))
            t_write = time.perf_counter()
            try:
                if writer is None:
                    spec = features(**prepared.shapes, action_space=options.action_space)
                    writer = stack.enter_context(
                        DatasetWriter(
                            root,
                            spec,
                            fps=options.fps,
                            codec=options.codec,
                            preset=options.preset,
                            crf=options.crf,
                        )
                    )
                    # another conversion may have committed while this one prepared: under the writer's lock the
                    # index is read again, so its episodes keep their records and are not converted twice
                    records = read_index(root)
                    known = {r["sha256"] for r in records}
                    if prepared.sha256 in known:
                        skipped = EpisodeOutcome(source, "skipped", "already in the dataset")
                        _settle(report, skipped, progress, n, len(futures))
                        continue
                for span in prepared.spans:
                    index = writer.add_episode(frames_of(prepared, span, timings), task=prepared.task)
                    outcome.dataset_episodes.append(index)
                    outcome.frames += len(span)
                    records.append(_record(prepared, index, span, __version__))
            except ValueError as e:  # a frame that is not what the dataset holds, or an undecodable one
                _refuse(report, futures, source, e)
            except Exception as e:
                e.add_note(f"while writing {source}")
                raise
            timings["write"] += time.perf_counter() - t_write
            known.add(prepared.sha256)
            _settle(report, outcome, progress, n, len(futures))
        if writer is not None:
            assert writer.staging is not None
            write_index(writer.staging, records)
            writer.commit()
    report.seconds = time.perf_counter() - t0
    report.timings = timings
    return report


def _settle(
    report: ConvertReport,
    outcome: EpisodeOutcome,
    progress: Callable[[str, int, int], None] | None,
    done: int,
    total: int,
) -> None:
    """Record what became of one source and tell `progress`."""
    report.episodes.append(outcome)
    if progress is not None:
        progress(outcome.source.name, done, total)


def _refuse(
    report: ConvertReport, futures: list[tuple[Path, Any]], source: Path, error: ValueError
) -> NoReturn:
    """Stop the conversion at `source`: cancel what is queued, record the failure, and raise an
    `EpisodeError` that names the file (the dataset is then left as it was, by `DatasetWriter`)."""
    for _, other in futures:
        other.cancel()
    refused = error
    if not isinstance(error, EpisodeError):
        refused = EpisodeError(f"{source}: cannot convert it ({type(error).__name__}: {error})")
    report.episodes.append(EpisodeOutcome(source, "failed", str(refused)))
    if refused is error:
        raise error
    raise refused from error


def span_success(prepared: Prepared, span: Span) -> bool | None:
    """The episode's label applies to the span that reaches its end; an earlier span (cut off by a gap)
    did not finish the task, so it is left unlabelled."""
    return prepared.outcome.get("success") if span.stop == prepared.ticks else None


def _record(prepared: Prepared, index: int, span: Span, version: str) -> dict[str, Any]:
    info, outcome, sync = prepared.info, prepared.outcome, prepared.sync or {}
    return {
        "episode_index": index,
        "source": str(prepared.source),
        "sha256": prepared.sha256,
        "task": prepared.task,
        "instruction": info.get("instruction", ""),
        "operator": info.get("operator", ""),
        "success": span_success(prepared, span),
        "partial": span != Span(0, prepared.ticks),
        "notes": outcome.get("notes", ""),
        "tags": list(outcome.get("tags", [])),
        "events": list(outcome.get("events", [])),
        "sync": {"ok": sync.get("ok"), "problems": sync.get("problems", [])},
        "recovered": prepared.recovered,
        "gaps": prepared.gaps,
        "span": [span.start, span.stop],
        "virtual_force": {k: v for k, v in prepared.force_info.items() if k in ("method", "reference")},
        "converted_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "software_version": version,
    }
