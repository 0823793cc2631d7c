"""Curating episodes: list and inspect them, relabel, annotate, delete to a trash and restore, split, merge.

Two kinds of folder hold episodes, and every function takes either:

* a **dataset root**: a LeRobot v3 dataset plus its `vtam_episodes.jsonl` (see `dataset.convert`); episodes
  are named by their ``episode_index``;
* a **recordings folder**: MCAP episodes with their JSON sidecars (see `collect.recorder.episode`), not yet
  converted; episodes are named by file name (``<stem>`` or ``<stem>.mcap``) or by their position in the
  sorted listing.

A dataset is only ever changed under its lock (the lock file `DatasetWriter` takes, so a conversion running
at the same time gets the writer's `DatasetLockedError`, and so does a curation started during a conversion),
and, except for annotations (which touch only the jsonl, replaced atomically), by building the new version
beside it and swapping it in atomically:

* `relabel` stages a copy (hard links for the data, video and episode-metadata files, real copies of the
  files it or lerobot's `recompute_stats` rewrite; rewritten files are replaced, never written in place, and
  the hard links are checked untouched before the swap), rewrites ``next.success`` of the episode's rows and
  its per-episode stats, and recomputes ``meta/stats.json``;
* `delete`, `restore`, `split` and `merge` use lerobot's `delete_episodes`, `split_dataset` and
  `merge_datasets`, which write *new* datasets (copying video files whole where every episode in them is
  kept, re-encoding the kept ranges where a file mixes kept and dropped episodes) and aggregate the stats
  from the per-episode stats; their output is written into a staging directory and swapped in.

lerobot numbers episodes 0..N-1 and renumbers them after every delete (kept episodes keep their order) and
merge (each source's episodes follow the previous sources'). The jsonl is rewritten to match, and every
staged version is verified before it is published: the records' ``episode_index`` run 0..N-1 and each
record's ``span`` length equals the episode's length in the dataset.

Deleted dataset episodes go to a trash beside the dataset, ``.<name>.trash/``: itself a small LeRobot
dataset of the removed episodes (with their jsonl records, plus ``deleted_at`` and ``deleted_from``).
Restored episodes are merged back at the end of the dataset. A delete publishes the trash before the dataset
and a restore the dataset before the trash, so a crash between the two swaps can duplicate episodes but
never lose one. Deleted recordings move to a ``.trash/`` subfolder and back.

lerobot (and torch) are imported inside the functions that need them: listing, stats, annotating and every
recordings-folder operation stay light, so the web app can import this module.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import json
import logging
import math
import os
import random
import re
import secrets
import shutil
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from collect.files import fsync_path, write_json_atomic
from collect.recorder.episode import read_sidecar, sidecar_path
from dataset.convert import read_index, write_index
from dataset.episode import IMAGE_TOPICS, REQUIRED_SCHEMAS, decode_frames

# The underscored names are the writer's staging and swapping primitives, shared on purpose: curation must
# stage, check and publish exactly as a conversion does (and uses its prefixes, so each cleans up after the other).
from dataset.lerobot_writer import (
    SUCCESS_KEY,
    DatasetLockedError,
    LinkedFile,
    exchange_paths,
    image_key,
    quiet_encoders,
    stage_tree,
)

if TYPE_CHECKING:
    import pyarrow as pa
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

logger = logging.getLogger(__name__)

EpisodeRef = int | str  # a dataset's episode_index; a recording's file name or position in the listing
SplitBy = Literal["episode", "source"]
RECORDINGS_TRASH = ".trash"  # the subfolder deleted recordings move to


@dataclass(frozen=True)
class EpisodeSummary:
    """What the list shows about one episode (JSON-friendly through `to_dict`)."""

    index: int  # dataset: episode_index (the trash's, when deleted); recordings: position in the listing
    file: str | None  # recordings: the MCAP file name; None for a dataset episode
    duration_s: float
    frames: int  # dataset: rows; recordings: front camera frames
    task: str
    success: bool | None  # None: not labelled
    operator: str
    sync_ok: bool | None  # the recorder's synchronisation verdict (None: no report)
    problems: list[str]  # what the synchronisation check found
    notes: str
    tags: list[str]
    events: list[tuple[float, str]]  # (seconds from the episode's start, label), in time order
    deleted: bool = False  # in the trash
    source: str | None = None  # dataset: the MCAP the episode was converted from
    instruction: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---- what a path holds ------------------------------------------------------------------------------------


def _absolute(path: Path | str) -> Path:
    path = Path(os.path.abspath(path))
    if path.is_symlink():
        raise ValueError(f"{path} is a symbolic link; pass the directory it points to")
    return path


def _kind(path: Path | str) -> tuple[Path, Literal["dataset", "recordings"]]:
    """A dataset root or a recordings folder, or a ValueError saying why it is neither."""
    path = _absolute(path)
    if (path / "meta" / "info.json").is_file():
        return path, "dataset"
    if path.is_dir() and (any(path.glob("*.mcap")) or any((path / RECORDINGS_TRASH).glob("*.mcap"))):
        return path, "recordings"
    if not path.exists():
        raise ValueError(f"unknown dataset: {path} does not exist")
    raise ValueError(
        f"unknown dataset: {path} is neither a LeRobot dataset (no meta/info.json) nor a folder of "
        "recordings (no .mcap files)"
    )


def _dataset_root(path: Path | str) -> Path:
    root, kind = _kind(path)
    if kind != "dataset":
        raise ValueError(
            f"{root} is a folder of recordings, not a dataset; convert it first (`vtam convert`)"
        )
    return root


def trash_of(root: Path | str) -> Path:
    """Where the deleted episodes of the dataset at `root` are kept: ``<parent>/.<name>.trash``."""
    root = _absolute(root)
    return root.parent / f".{root.name}.trash"


def _info(root: Path) -> dict[str, Any]:
    info: dict[str, Any] = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
    return info


def _episode_rows(root: Path) -> list[dict[str, Any]]:
    """meta/episodes without the stats columns, in episode order (pyarrow only: no torch)."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        rows += table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist()
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def _records(root: Path, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The jsonl records of `root`, one per episode in order; a ValueError if they are out of step."""
    records = sorted(read_index(root), key=lambda r: int(r.get("episode_index", -1)))
    if not records and rows:
        # a dataset made by other tools: curate it all the same, from what lerobot knows
        records = [
            {"episode_index": int(r["episode_index"]), "task": (r.get("tasks") or [""])[0], "success": None}
            for r in rows
        ]
    indices = [r.get("episode_index") for r in records]
    if indices != list(range(len(rows))):
        raise ValueError(
            f"{root}/vtam_episodes.jsonl lists episodes {indices[:20]} but the dataset holds {len(rows)} "
            "episode(s); the index is out of step with the dataset, so it cannot be curated safely"
        )
    return records


def _index(ref: object, count: int, where: object) -> int:
    if isinstance(ref, bool) or not isinstance(ref, int):
        raise ValueError(f"{where} numbers its episodes: {ref!r} is not an episode index")
    if not 0 <= ref < count:
        holds = f"episodes 0..{count - 1}" if count else "no episodes"
        raise ValueError(f"episode {ref} is out of range: {where} has {holds}")
    return ref


def _indices(refs: EpisodeRef | Sequence[EpisodeRef], count: int, where: object) -> list[int]:
    items = [refs] if isinstance(refs, int | str) else list(refs)
    if not items:
        raise ValueError("name at least one episode")
    return sorted({_index(ref, count, where) for ref in items})


def _recording(folder: Path, ref: object, *, deleted: bool = False) -> Path:
    """The MCAP a reference names inside `folder` (or its trash); never a path outside it."""
    base = folder / RECORDINGS_TRASH if deleted else folder
    if isinstance(ref, bool) or not isinstance(ref, int | str):
        raise ValueError(f"{ref!r} is neither a recording name nor a position in the listing")
    if isinstance(ref, int):
        files = sorted(base.glob("*.mcap"))
        if not 0 <= ref < len(files):
            raise ValueError(f"recording {ref} is out of range: {base} holds {len(files)} recording(s)")
        return files[ref]
    if not ref or ".." in ref or "/" in ref or "\\" in ref or Path(ref).is_absolute():
        raise ValueError(f"recording name {ref!r} must be a file name inside {base}, not a path")
    path = base / (ref if ref.endswith(".mcap") else f"{ref}.mcap")
    if not path.is_file():
        raise ValueError(f"no recording named {ref!r} in {base}")
    return path


# ---- listing ----------------------------------------------------------------------------------------------


def _events(raw: Iterable[Any]) -> list[tuple[float, str]]:
    out = []
    for e in raw:
        if isinstance(e, dict):
            out.append((float(e.get("t_s", 0.0)), str(e.get("label", ""))))
        elif isinstance(e, list | tuple) and len(e) == 2:
            out.append((float(e[0]), str(e[1])))
    return sorted(out)


def _dataset_summaries(root: Path, *, deleted: bool) -> list[EpisodeSummary]:
    rows = _episode_rows(root)
    records = _records(root, rows)
    fps = float(_info(root)["fps"])
    out = []
    for record, row in zip(records, rows, strict=True):
        sync = record.get("sync") or {}
        out.append(
            EpisodeSummary(
                index=int(row["episode_index"]),
                file=None,
                duration_s=int(row["length"]) / fps,
                frames=int(row["length"]),
                task=str(record.get("task") or (row.get("tasks") or [""])[0]),
                success=record.get("success"),
                operator=str(record.get("operator", "")),
                sync_ok=sync.get("ok"),
                problems=list(sync.get("problems", [])),
                notes=str(record.get("notes", "")),
                tags=list(record.get("tags", [])),
                events=_events(record.get("events", [])),
                deleted=deleted,
                source=record.get("source"),
                instruction=str(record.get("instruction", "")),
            )
        )
    return out


def _mcap_facts(path: Path) -> dict[str, Any]:
    """A sidecar-shaped dict from the MCAP itself (for an episode whose sidecar is missing)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    incomplete = (
        f"{path} is incomplete (still being recorded, or cut short): if no recorder is writing it, repair "
        f"it with `vtam record --recover {path}`"
    )
    with path.open("rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except (McapError, EOFError, struct.error) as e:  # e.g. no footer yet, or fewer bytes than a header
            raise ValueError(f"{incomplete} ({e})") from e
        if summary is None:
            raise ValueError(incomplete)
    stats = summary.statistics
    topics = {c.id: c.topic for c in summary.channels.values()}
    per_topic = {
        topics[i]: n for i, n in (stats.channel_message_counts if stats else {}).items() if i in topics
    }
    # by stream name, as the sidecar counts them: the main topic of each stream (not depth or references)
    counts = {topic.split("/")[1]: n for topic, n in per_topic.items() if topic in REQUIRED_SCHEMAS}
    episode = metadata.get("episode", {})
    raw = metadata.get("outcome", {})
    sync = json.loads(metadata.get("sync", {}).get("report", "{}") or "{}")
    start = int(episode.get("start_time_ns", 0) or 0) or (stats.message_start_time if stats else 0)
    return {
        "episode": {k: episode.get(k, "") for k in ("task", "instruction", "operator")}
        | {"start_time_ns": start},
        "outcome": {
            "success": {"success": True, "failure": False}.get(raw.get("success", "")),
            "notes": raw.get("notes", ""),
            "stop_reason": raw.get("stop_reason", ""),
            "end_time_ns": int(raw.get("end_time_ns", 0) or 0) or (stats.message_end_time if stats else 0),
        },
        "sync": sync,
        "counts": counts,
    }


def _recording_summary(path: Path, index: int, *, deleted: bool) -> EpisodeSummary:
    sidecar = read_sidecar(path)
    if sidecar is None:
        try:
            sidecar = _mcap_facts(path)
        except (ValueError, OSError) as e:  # one damaged file must not hide the others
            logger.warning("%s: %s", path, e)
            sidecar = {}
    info = sidecar.get("episode") or {}
    outcome = sidecar.get("outcome") or {}
    sync = sidecar.get("sync") or {}
    start, end = int(info.get("start_time_ns") or 0), int(outcome.get("end_time_ns") or 0)
    return EpisodeSummary(
        index=index,
        file=path.name,
        duration_s=max(0.0, (end - start) / 1e9) if start and end else 0.0,
        frames=int((sidecar.get("counts") or {}).get("front", 0)),
        task=str(info.get("task", "")),
        success=outcome.get("success"),
        operator=str(info.get("operator", "")),
        sync_ok=sync.get("ok"),
        problems=list(sync.get("problems", [])),
        notes=str(outcome.get("notes", "")),
        tags=list(outcome.get("tags", [])),
        events=_events(outcome.get("events", [])),
        deleted=deleted,
        instruction=str(info.get("instruction", "")),
    )


def list_episodes(path: Path | str, *, include_deleted: bool = False) -> list[EpisodeSummary]:
    """Every episode of a dataset root or a recordings folder, in order; then the trash's, if asked."""
    path, kind = _kind(path)
    if kind == "dataset":
        out = _dataset_summaries(path, deleted=False)
        trash = trash_of(path)
        if include_deleted and trash.is_dir():
            out += _dataset_summaries(trash, deleted=True)
        return out
    out = [_recording_summary(p, i, deleted=False) for i, p in enumerate(sorted(path.glob("*.mcap")))]
    if include_deleted:
        trashed = sorted((path / RECORDINGS_TRASH).glob("*.mcap"))
        out += [_recording_summary(p, i, deleted=True) for i, p in enumerate(trashed)]
    return out


def episode_summary(path: Path | str, ref: EpisodeRef, *, deleted: bool = False) -> EpisodeSummary:
    """One episode's summary (a dataset index or a recording name; `deleted`: from the trash)."""
    path, kind = _kind(path)
    if kind == "recordings":
        mcap = _recording(path, ref, deleted=deleted)
        files = sorted(mcap.parent.glob("*.mcap"))
        return _recording_summary(mcap, files.index(mcap), deleted=deleted)
    base = trash_of(path) if deleted else path
    if deleted and not base.is_dir():
        raise ValueError(f"{path} has no deleted episodes (no {base})")
    summaries = _dataset_summaries(base, deleted=deleted)
    return summaries[_index(ref, len(summaries), base)]


def dataset_stats(path: Path | str) -> dict[str, Any]:
    """Episodes, frames and duration, overall and per task, with success rates over the labelled episodes."""
    path, kind = _kind(path)
    live = list_episodes(path)
    deleted = len(list_episodes(path, include_deleted=True)) - len(live)

    def totals(episodes: list[EpisodeSummary]) -> dict[str, Any]:
        labelled = [e for e in episodes if e.success is not None]
        succeeded = sum(1 for e in labelled if e.success)
        return {
            "episodes": len(episodes),
            "frames": sum(e.frames for e in episodes),
            "duration_s": sum(e.duration_s for e in episodes),
            "labelled": len(labelled),
            "succeeded": succeeded,
            "success_rate": succeeded / len(labelled) if labelled else None,
            "sync_ok": sum(1 for e in episodes if e.sync_ok),
        }

    tasks = sorted({e.task for e in live})
    return {
        "kind": kind,
        **totals(live),
        "deleted": deleted,
        "tasks": {t: totals([e for e in live if e.task == t]) for t in tasks},
        "operators": {o: sum(1 for e in live if e.operator == o) for o in sorted({e.operator for e in live})},
    }


def thumbnail(
    path: Path | str,
    episode: EpisodeRef,
    *,
    camera: str = "front",
    at: float = 0.5,
    size: tuple[int, int] = (160, 120),
    deleted: bool = False,
) -> np.ndarray:
    """One frame of `camera`, `at` (0..1) of the way through the episode, resized to `size` = (width, height).

    Returns (height, width, 3) uint8 RGB. From a dataset the frame is decoded from its video with lerobot's
    video decoding; from a recording, from the MCAP's JPEG.
    """
    import cv2

    if camera not in IMAGE_TOPICS:
        raise ValueError(f"camera must be one of {sorted(IMAGE_TOPICS)}, not {camera!r}")
    if not 0.0 <= at <= 1.0:
        raise ValueError(f"at must be between 0 and 1 (a fraction of the episode), not {at}")
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"size must be (width, height) in pixels, not {size}")
    path, kind = _kind(path)
    if kind == "dataset":
        rgb = _dataset_frame(trash_of(path) if deleted else path, episode, camera, at)
    else:
        rgb = _recording_frame(_recording(path, episode, deleted=deleted), camera, at)
    return np.ascontiguousarray(cv2.resize(rgb, (int(size[0]), int(size[1])), interpolation=cv2.INTER_AREA))


def _dataset_frame(root: Path, ref: EpisodeRef, camera: str, at: float) -> np.ndarray:
    from lerobot.datasets.video_utils import decode_video_frames

    if not root.is_dir():
        raise ValueError(f"no deleted episodes: {root} does not exist")
    info = _info(root)
    key = image_key(camera)
    if info["features"].get(key, {}).get("dtype") != "video":
        raise ValueError(f"{root} has no video for camera {camera!r}")
    rows = _episode_rows(root)
    row = rows[_index(ref, len(rows), root)]
    fps = float(info["fps"])
    frame = round(at * (int(row["length"]) - 1))
    video = root / str(info["video_path"]).format(
        video_key=key,
        chunk_index=int(row[f"videos/{key}/chunk_index"]),
        file_index=int(row[f"videos/{key}/file_index"]),
    )
    # episodes share video files: the episode's frame k plays at its from_timestamp + k / fps
    timestamp = float(row[f"videos/{key}/from_timestamp"]) + frame / fps
    decoded = decode_video_frames(video, [timestamp], tolerance_s=0.5 / fps, return_uint8=True)
    return np.asarray(decoded[0].permute(1, 2, 0).numpy(), dtype=np.uint8)


def _recording_frame(mcap: Path, camera: str, at: float) -> np.ndarray:
    count = int(_mcap_facts(mcap)["counts"].get(camera, 0))
    if count == 0:
        raise ValueError(f"{mcap} holds no {camera} images")
    # file order is capture order up to a little jitter: close enough for a thumbnail
    return next(iter(decode_frames(mcap, IMAGE_TOPICS[camera], [round(at * (count - 1))])))


# ---- locking, staging, publishing -------------------------------------------------------------------------


def _prefixes(root: Path) -> dict[str, str]:
    name = root.name
    # the live dataset's prefixes are DatasetWriter's, so a conversion cleans up after a killed curation
    return {
        "staging": f".{name}.staging-",
        "old": f".{name}.old-",
        "trash_staging": f".{name}.trash.staging-",
        "trash_old": f".{name}.trash.old-",
        "trash_removed": f".{name}.trash.removed-",
    }


def _recover(root: Path) -> None:
    """Under the lock, leftovers of a killed writer or curation: roll back a half-done swap, drop the rest."""
    parent, p = root.parent, _prefixes(root)
    for target, staging, old in ((root, "staging", "old"), (trash_of(root), "trash_staging", "trash_old")):
        olds = sorted(
            (c for c in parent.iterdir() if c.name.startswith(p[old]) and c.is_dir()),
            key=lambda c: c.stat().st_mtime_ns,
        )
        if olds and not target.exists():
            logger.warning("restoring %s from the interrupted swap's %s", target, olds[-1].name)
            os.rename(olds[-1], target)
            fsync_path(parent)
            olds = olds[:-1]
        leftovers = [c for c in parent.iterdir() if c.is_dir() and c.name.startswith(p[staging])]
        for leftover in [*olds, *leftovers]:
            logger.warning("removing %s, left by an operation that did not finish", leftover)
            shutil.rmtree(leftover, ignore_errors=True)
    for removed in parent.iterdir():
        if removed.is_dir() and removed.name.startswith(p["trash_removed"]):
            shutil.rmtree(removed, ignore_errors=True)


@contextlib.contextmanager
def dataset_lock(root: Path | str) -> Iterator[Path]:
    """Hold the dataset's lock (the one `DatasetWriter` takes) and yield its absolute root.

    Raises `DatasetLockedError` at once if a conversion or another curation holds it.
    """
    root = _absolute(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    lock_path = root.parent / f".{root.name}.lock"
    with open(lock_path, "a+", encoding="utf-8") as lock:
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            raise DatasetLockedError(
                f"dataset {root} is being changed by another process (pid {holder}: a conversion or a "
                f"curation); wait for it or remove the stale lock {lock_path}"
            ) from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        try:
            _recover(root)
            yield root
        finally:
            # the lock file stays, as DatasetWriter's does: unlinking it would let two writers lock two inodes
            lock.seek(0)
            lock.truncate()
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def _scratch(root: Path, prefix: str = "staging") -> Iterator[Path]:
    """A fresh, not yet created path beside `root` for a staged version; removed unless published."""
    path = root.parent / f"{_prefixes(root)[prefix]}{os.getpid()}-{secrets.token_hex(4)}"
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _durable(tree: Path, linked: dict[Path, LinkedFile] | None = None) -> None:
    """fsync the files of `tree` but those still hard-linked to the published version, then its folders."""
    linked = linked or {}
    for dirpath, _, filenames in os.walk(tree):
        for name in filenames:
            path = Path(dirpath) / name
            shared = linked.get(path.relative_to(tree))
            if shared is None or path.stat().st_ino != shared.ino:
                fsync_path(path)
        fsync_path(Path(dirpath))


def _publish(staging: Path, target: Path, old_prefix: str) -> None:
    """Swap `staging` in at `target` atomically (where the kernel can), then drop the previous version."""
    parent = target.parent
    if not target.exists():
        os.rename(staging, target)
        fsync_path(parent)
        return
    if exchange_paths(staging, target):
        old = staging  # now names the previous version
    else:
        old = parent / f"{old_prefix}{os.getpid()}-{secrets.token_hex(4)}"
        os.rename(target, old)
        try:
            os.rename(staging, target)
        except BaseException:
            os.rename(old, target)
            raise
    fsync_path(parent)
    shutil.rmtree(old, ignore_errors=True)


def _discard(target: Path, removed_prefix: str) -> None:
    """Remove a directory by renaming it out of the way first, so a crash never leaves half of it."""
    gone = target.parent / f"{removed_prefix}{os.getpid()}-{secrets.token_hex(4)}"
    os.rename(target, gone)
    fsync_path(target.parent)
    shutil.rmtree(gone, ignore_errors=True)


def _check_links(staging: Path, linked: dict[Path, LinkedFile], root: Path) -> None:
    """No file shared by hard link with the published dataset may have been written in place."""
    for rel, before in linked.items():
        try:
            st = (staging / rel).stat()
        except FileNotFoundError:
            continue
        if st.st_ino == before.ino and (st.st_size, st.st_mtime_ns) != (before.size, before.mtime_ns):
            raise RuntimeError(
                f"{rel} was modified in place although {root} shares it; that file may be damaged"
            )


def _verify(root: Path, records: list[dict[str, Any]]) -> None:
    """A staged version is consistent: lerobot's episodes 0..N-1, one record each, lengths matching spans."""
    rows = _episode_rows(root)
    info = _info(root)
    if [int(r["episode_index"]) for r in rows] != list(range(len(rows))) or info["total_episodes"] != len(
        rows
    ):
        raise RuntimeError(f"{root}: lerobot's episode metadata does not number episodes 0..{len(rows) - 1}")
    if [r["episode_index"] for r in records] != list(range(len(rows))):
        raise RuntimeError(f"{root}: the index records do not match the dataset's {len(rows)} episodes")
    for record, row in zip(records, rows, strict=True):
        if record.get("task") and record["task"] not in (row.get("tasks") or []):
            raise RuntimeError(
                f"{root}: episode {row['episode_index']} is not of its record's task {record['task']!r}"
            )
        span = record.get("span")
        if span and int(span[1]) - int(span[0]) != int(row["length"]):
            raise RuntimeError(
                f"{root}: episode {row['episode_index']} has {row['length']} frames but its record "
                f"({record.get('source')}, span {span}) has {int(span[1]) - int(span[0])}"
            )


def _renumber(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    return [dict(r, episode_index=i) for i, r in enumerate(records)]


def _repo_id(root: Path) -> str:
    return "local/" + (re.sub(r"[^A-Za-z0-9_.-]+", "-", root.name).strip(".-") or "dataset")


def _load(root: Path) -> LeRobotDataset:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(_repo_id(root), root=root)


@contextlib.contextmanager
def _lerobot_quiet() -> Iterator[None]:
    from lerobot.utils.utils import SuppressProgressBars

    quiet_encoders()  # lerobot's tools re-encode and concatenate videos
    with SuppressProgressBars():
        yield


# ---- relabel and annotate ---------------------------------------------------------------------------------


def relabel(path: Path | str, episode: EpisodeRef, success: bool | None) -> EpisodeSummary:
    """Set an episode's success label (None: unlabelled); returns its new summary.

    Dataset: the jsonl record and the ``next.success`` column (true on the last frame of a successful
    episode), with its stats, in one transaction. Recording: the sidecar, atomically.
    """
    if success is not None and not isinstance(success, bool):
        raise ValueError(f"success must be True, False or None, not {success!r}")
    path, kind = _kind(path)
    if kind == "recordings":
        mcap = _recording(path, episode)
        _edit_sidecar(mcap, lambda outcome: outcome.update(success=success))
        return episode_summary(path, mcap.name)
    with dataset_lock(path) as root:
        rows = _episode_rows(root)
        records = _records(root, rows)
        index = _index(episode, len(rows), root)
        records[index]["success"] = success
        info = _info(root)
        with _scratch(root) as staging:
            _, linked = stage_tree(root, staging, set())
            if SUCCESS_KEY in info["features"]:
                values = _rewrite_success(staging, info, rows[index], bool(success))
                _rewrite_episode_stats(
                    staging, rows[index], SUCCESS_KEY, values, info["features"][SUCCESS_KEY]
                )
                from lerobot.datasets.dataset_tools import recompute_stats

                with _lerobot_quiet():
                    recompute_stats(_load(staging))
            write_index(staging, records)
            _check_links(staging, linked, root)
            _verify(staging, records)
            _durable(staging, linked)
            _publish(staging, root, _prefixes(root)["old"])
    return _dataset_summaries(root, deleted=False)[index]


def _replace_parquet(table: pa.Table, path: Path, *, per_episode: bool) -> None:
    """Write a new file and rename it over `path`: a hard-linked original keeps its bytes."""
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        if per_episode:
            write_table_one_row_group_per_episode(table, tmp)  # as lerobot writes its data files
        else:
            pq.write_table(table, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _rewrite_success(staging: Path, info: dict[str, Any], row: dict[str, Any], success: bool) -> np.ndarray:
    """Set ``next.success`` of one episode's rows (true on its last frame iff `success`); returns them."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    index = int(row["episode_index"])
    path = staging / str(info["data_path"]).format(
        chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
    )
    table = pq.read_table(path)
    mine = table.column("episode_index").to_numpy() == index
    if int(mine.sum()) != int(row["length"]):
        raise RuntimeError(
            f"{path} holds {int(mine.sum())} rows of episode {index}, expected {row['length']}"
        )
    frames = table.column("frame_index").to_numpy()
    last = mine & (frames == frames[mine].max())
    old = table.column(SUCCESS_KEY).to_numpy(zero_copy_only=False).astype(bool)
    new = np.where(mine, last & success, old)
    field = table.schema.get_field_index(SUCCESS_KEY)
    table = table.set_column(
        field, table.schema.field(field), pa.array(new, type=table.schema.field(field).type)
    )
    _replace_parquet(table, path, per_episode=True)
    values = pq.read_table(path, columns=["episode_index", SUCCESS_KEY])
    check = values.column(SUCCESS_KEY).to_numpy(zero_copy_only=False)[mine]
    if not np.array_equal(check, new[mine]):
        raise RuntimeError(f"{path}: next.success of episode {index} did not read back as written")
    return np.asarray(new[mine]).reshape(-1, 1)


def _rewrite_episode_stats(
    staging: Path, row: dict[str, Any], key: str, values: np.ndarray, feature: dict[str, Any]
) -> None:
    """Recompute one feature's per-episode stats in meta/episodes, which later deletes and merges aggregate."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import compute_episode_stats
    from lerobot.datasets.utils import DEFAULT_EPISODES_PATH

    stats = compute_episode_stats({key: values}, {key: feature})[key]
    path = staging / DEFAULT_EPISODES_PATH.format(
        chunk_index=int(row["meta/episodes/chunk_index"]), file_index=int(row["meta/episodes/file_index"])
    )
    table = pq.read_table(path)
    position = table.column("episode_index").to_pylist().index(int(row["episode_index"]))
    for stat, value in stats.items():
        name = f"stats/{key}/{stat}"
        if name not in table.column_names:
            continue
        field = table.schema.get_field_index(name)
        cells = table.column(name).to_pylist()
        cells[position] = np.asarray(value).reshape(-1).tolist()
        table = table.set_column(
            field, table.schema.field(field), pa.array(cells, type=table.schema.field(field).type)
        )
    _replace_parquet(table, path, per_episode=False)


def annotate(
    path: Path | str,
    episode: EpisodeRef,
    *,
    notes: str | None = None,
    tags_add: Iterable[str] = (),
    tags_remove: Iterable[str] = (),
    event: tuple[float, str] | None = None,
) -> EpisodeSummary:
    """Replace the notes, add and remove tags, add a time-stamped event (seconds from the episode's start,
    label, e.g. ``(1.2, "contact")``); returns the new summary. Stored in the jsonl or the sidecar."""
    add, remove = _tags(tags_add), _tags(tags_remove)
    if notes is not None and not isinstance(notes, str):
        raise ValueError(f"notes must be text, not {notes!r}")
    if event is not None:
        if not isinstance(event, tuple | list) or len(event) != 2:
            raise ValueError(f"an event is (seconds from the episode's start, label), not {event!r}")
        t, label = event
        if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t) or t < 0:
            raise ValueError(
                f"an event's time must be seconds >= 0 from the episode's start, not {event[0]!r}"
            )
        if not isinstance(label, str) or not label.strip():
            raise ValueError(f"an event needs a label, such as 'contact' or 'slip', not {label!r}")

    def apply(fields: dict[str, Any], duration_s: float, slack_s: float) -> None:
        if notes is not None:
            fields["notes"] = notes
        tags = [t for t in fields.get("tags", []) if t not in remove]
        fields["tags"] = tags + [t for t in add if t not in tags]
        if event is not None:
            if duration_s and float(event[0]) > duration_s + slack_s:
                raise ValueError(f"event at {event[0]} s is after the episode's end ({duration_s:.2f} s)")
            events = _events(fields.get("events", []))
            events.append((float(event[0]), str(event[1]).strip()))
            fields["events"] = [{"t_s": t, "label": lab} for t, lab in sorted(events)]

    path, kind = _kind(path)
    if kind == "recordings":
        mcap = _recording(path, episode)
        duration = _recording_summary(mcap, 0, deleted=False).duration_s
        _edit_sidecar(mcap, lambda outcome: apply(outcome, duration, 0.1))
        return episode_summary(path, mcap.name)
    with dataset_lock(path) as root:
        rows = _episode_rows(root)
        records = _records(root, rows)
        index = _index(episode, len(rows), root)
        fps = float(_info(root)["fps"])
        apply(records[index], int(rows[index]["length"]) / fps, 1.0 / fps)
        # the jsonl is never hard-linked and write_index replaces it atomically: no staged copy is needed
        write_index(root, records)
    return _dataset_summaries(root, deleted=False)[index]


def _tags(tags: Iterable[str]) -> list[str]:
    if isinstance(tags, str):
        tags = [tags]
    out = []
    for tag in tags:
        if not isinstance(tag, str) or not tag.strip():
            raise ValueError(f"a tag must be non-empty text, not {tag!r}")
        if tag.strip() not in out:
            out.append(tag.strip())
    return out


def _edit_sidecar(mcap: Path, change: Callable[[dict[str, Any]], None]) -> None:
    """Apply `change` to the recording's outcome and rewrite its sidecar atomically."""
    side = sidecar_path(mcap)
    sidecar = read_sidecar(mcap)
    if sidecar is None and side.exists():
        raise ValueError(f"{side} is not valid JSON; repair or remove it before editing the episode")
    if sidecar is None:
        # keep the episode info in the MCAP's metadata (a partial "episode" here would shadow it)
        sidecar = {"outcome": _mcap_facts(mcap)["outcome"]}
    if sidecar.get("status") == "recording":
        raise ValueError(
            f"{mcap.name} is still being recorded, or its recording was interrupted: "
            f"run `vtam record --recover {mcap}` first"
        )
    outcome = dict(sidecar.get("outcome") or {})
    change(outcome)
    sidecar["outcome"] = outcome
    write_json_atomic(side, sidecar)


# ---- delete and restore -----------------------------------------------------------------------------------


def delete(path: Path | str, episodes: EpisodeRef | Sequence[EpisodeRef]) -> list[EpisodeRef]:
    """Move episodes to the trash; returns where they are there (trash indices, or file names).

    The dataset's remaining episodes are renumbered 0..N-1 in their order (lerobot's `delete_episodes`).
    """
    path, kind = _kind(path)
    if kind == "recordings":
        return _move_recordings(path, episodes, to_trash=True)
    from lerobot.datasets.dataset_tools import delete_episodes, merge_datasets

    with dataset_lock(path) as root:
        rows = _episode_rows(root)
        records = _records(root, rows)
        doomed = _indices(episodes, len(rows), root)
        if len(doomed) == len(rows):
            raise ValueError(
                f"cannot delete all {len(rows)} episodes of {root}; remove the folder itself instead"
            )
        kept = [i for i in range(len(rows)) if i not in doomed]
        trash = trash_of(root)
        trash_records = _records(trash, _episode_rows(trash)) if trash.is_dir() else []
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        removed = [dict(records[i], deleted_at=stamp, deleted_from=i) for i in doomed]
        live_records = _renumber(records[i] for i in kept)
        new_trash_records = _renumber([*trash_records, *removed])
        with (
            _lerobot_quiet(),
            _scratch(root) as live_stage,
            _scratch(root, "trash_staging") as trash_stage,
            _scratch(root, "trash_staging") as removed_stage,
        ):
            source = _load(root)
            delete_episodes(source, doomed, output_dir=live_stage, repo_id=_repo_id(root))
            write_index(live_stage, live_records)
            if trash.is_dir():
                # the removed episodes as a dataset of their own (delete the kept ones), appended to the trash
                extracted = delete_episodes(source, kept, output_dir=removed_stage, repo_id=_repo_id(trash))
                merge_datasets(
                    [_load(trash), extracted], output_repo_id=_repo_id(trash), output_dir=trash_stage
                )
            else:
                delete_episodes(source, kept, output_dir=trash_stage, repo_id=_repo_id(trash))
            write_index(trash_stage, new_trash_records)
            _verify(live_stage, live_records)
            _verify(trash_stage, new_trash_records)
            _durable(live_stage)
            _durable(trash_stage)
            # trash first: a crash between the two swaps duplicates the episodes instead of losing them
            _publish(trash_stage, trash, _prefixes(root)["trash_old"])
            _publish(live_stage, root, _prefixes(root)["old"])
    return list(range(len(trash_records), len(new_trash_records)))


def restore(path: Path | str, episodes: EpisodeRef | Sequence[EpisodeRef]) -> list[EpisodeRef]:
    """Bring episodes back from the trash (trash indices, or recording names); returns where they are now.

    Restored dataset episodes are appended after the dataset's (lerobot's `merge_datasets`), in trash order;
    the trash's remaining episodes are renumbered.
    """
    path, kind = _kind(path)
    if kind == "recordings":
        return _move_recordings(path, episodes, to_trash=False)
    from lerobot.datasets.dataset_tools import delete_episodes, merge_datasets

    with dataset_lock(path) as root:
        trash = trash_of(root)
        if not trash.is_dir():
            raise ValueError(f"{root} has no deleted episodes to restore (no {trash})")
        trash_rows = _episode_rows(trash)
        trash_records = _records(trash, trash_rows)
        back = _indices(episodes, len(trash_rows), f"the trash {trash}")
        stay = [i for i in range(len(trash_rows)) if i not in back]
        records = _records(root, _episode_rows(root))
        restored = [
            {k: v for k, v in trash_records[i].items() if k not in ("deleted_at", "deleted_from")}
            for i in back
        ]
        live_records = _renumber([*records, *restored])
        rest_records = _renumber(trash_records[i] for i in stay)
        with (
            _lerobot_quiet(),
            _scratch(root) as live_stage,
            _scratch(root, "trash_staging") as trash_stage,
            _scratch(root, "trash_staging") as subset_stage,
        ):
            in_trash = _load(trash)
            subset = in_trash
            if stay:
                subset = delete_episodes(in_trash, stay, output_dir=subset_stage, repo_id=_repo_id(trash))
                delete_episodes(in_trash, back, output_dir=trash_stage, repo_id=_repo_id(trash))
                write_index(trash_stage, rest_records)
                _verify(trash_stage, rest_records)
                _durable(trash_stage)
            merge_datasets([_load(root), subset], output_repo_id=_repo_id(root), output_dir=live_stage)
            write_index(live_stage, live_records)
            _verify(live_stage, live_records)
            _durable(live_stage)
            # the dataset first: a crash between the two swaps duplicates the episodes instead of losing them
            _publish(live_stage, root, _prefixes(root)["old"])
            if stay:
                _publish(trash_stage, trash, _prefixes(root)["trash_old"])
            else:
                _discard(trash, _prefixes(root)["trash_removed"])
    return list(range(len(records), len(live_records)))


def _move_recordings(
    folder: Path, refs: EpisodeRef | Sequence[EpisodeRef], *, to_trash: bool
) -> list[EpisodeRef]:
    items = [refs] if isinstance(refs, int | str) else list(refs)
    if not items:
        raise ValueError("name at least one recording")
    mcaps = list(dict.fromkeys(_recording(folder, ref, deleted=not to_trash) for ref in items))
    target = folder / RECORDINGS_TRASH if to_trash else folder
    moves: list[tuple[Path, Path]] = []
    for mcap in mcaps:
        if (read_sidecar(mcap) or {}).get("status") == "recording":
            raise ValueError(f"{mcap.name} is still being recorded; stop the recording first")
        # the MCAP first, then its sidecar and any original that recovery kept aside (`<name>.mcap.truncated`)
        files = [mcap, sidecar_path(mcap), *sorted(mcap.parent.glob(f"{glob.escape(mcap.name)}.*"))]
        for f in (f for f in files if f.exists()):
            if (target / f.name).exists():
                raise ValueError(f"{target / f.name} already exists; nothing was moved")
            moves.append((f, target / f.name))
    target.mkdir(exist_ok=True)
    for src, dst in moves:
        os.rename(src, dst)
    fsync_path(target)
    fsync_path(mcaps[0].parent)
    return [m.name for m in mcaps]


# ---- split and merge --------------------------------------------------------------------------------------


def _new_output(out: Path | str, inputs: Sequence[Path]) -> Path:
    out = _absolute(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"{out} already exists and is not an empty folder; name a new one")
    for root in inputs:
        if out == root or root in out.parents or out in root.parents:
            raise ValueError(f"the output {out} must lie outside the input dataset {root}")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _validation_episodes(records: list[dict[str, Any]], fraction: float, seed: int, by: SplitBy) -> list[int]:
    groups: dict[str, list[int]] = {}
    for i, record in enumerate(records):
        # by source: every span of one recording lands on the same side, so validation never sees training data
        key = str(record.get("sha256") or record.get("source") or i) if by == "source" else str(i)
        groups.setdefault(key, []).append(i)
    order = list(groups.values())
    random.Random(seed).shuffle(order)
    wanted = max(1, round(fraction * len(records)))
    val: list[int] = []
    for group in order:
        if len(val) >= wanted:
            break
        val += group
    if len(val) >= len(records):
        raise ValueError(
            f"cannot split {len(records)} episode(s) from {len(groups)} {by}(s) into non-empty train and "
            "validation sets; record more episodes or lower --val-fraction"
        )
    return sorted(val)


def split(
    root: Path | str,
    out_dir: Path | str,
    *,
    val_fraction: float = 0.1,
    seed: int = 0,
    by: SplitBy = "episode",
) -> dict[str, Path]:
    """Split a dataset into ``out_dir/train`` and ``out_dir/val`` (lerobot's `split_dataset`), each with its
    jsonl subset renumbered. `by="source"` keeps every span of one recording on the same side."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be between 0 and 1 (exclusive), not {val_fraction}")
    if by not in ("episode", "source"):
        raise ValueError(f"by must be 'episode' or 'source', not {by!r}")
    from lerobot.datasets.dataset_tools import split_dataset

    source = _dataset_root(root)
    out = _new_output(out_dir, [source])
    with dataset_lock(source):
        records = _records(source, _episode_rows(source))
        val = _validation_episodes(records, val_fraction, seed, by)
        parts = {"train": [i for i in range(len(records)) if i not in val], "val": val}
        splits: dict[str, float | list[int]] = dict(parts)
        with _lerobot_quiet(), _scratch(out) as staging:
            staging.mkdir()
            split_dataset(_load(source), splits, output_dir=staging)
            for name, indices in parts.items():
                subset = _renumber(records[i] for i in indices)
                write_index(staging / name, subset)
                _verify(staging / name, subset)
            _durable(staging)
            _publish(staging, out, f".{out.name}.old-")
    return {name: out / name for name in parts}


def _feature_problems(names: Sequence[str], infos: Sequence[dict[str, Any]]) -> list[str]:
    """Why datasets cannot be merged, each problem naming the feature (or fps / robot type)."""
    from lerobot.datasets.feature_utils import features_equal_for_merge

    base_name, base = names[0], infos[0]
    problems = []
    for name, info in zip(names[1:], infos[1:], strict=True):
        for attr in ("fps", "robot_type"):
            if info.get(attr) != base.get(attr):
                problems.append(f"{attr}: {base.get(attr)!r} in {base_name}, {info.get(attr)!r} in {name}")
        a, b = base["features"], info["features"]
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                where = name if key in b else base_name
                problems.append(f"feature {key!r} is only in {where}")
            elif not features_equal_for_merge({key: a[key]}, {key: b[key]}):
                differs = [
                    f"{attr} {a[key].get(attr)!r} in {base_name}, {b[key].get(attr)!r} in {name}"
                    for attr in ("dtype", "shape", "names")
                    if a[key].get(attr) != b[key].get(attr)
                ] or [f"video info {a[key].get('info')!r} in {base_name}, {b[key].get('info')!r} in {name}"]
                problems.append(f"feature {key!r}: " + "; ".join(differs))
    return problems


def merge(roots: Sequence[Path | str], out: Path | str) -> Path:
    """Merge datasets into a new one at `out` (lerobot's `merge_datasets`): their episodes in order, the jsonl
    concatenated and renumbered. Refuses datasets whose features differ, naming the feature."""
    from lerobot.datasets.dataset_tools import merge_datasets

    sources = [_dataset_root(r) for r in roots]
    if len(sources) < 2:
        raise ValueError("name at least two datasets to merge")
    if len(set(sources)) != len(sources):
        raise ValueError("a dataset is named twice; merging it with itself would duplicate its episodes")
    target = _new_output(out, sources)
    problems = _feature_problems([str(s) for s in sources], [_info(s) for s in sources])
    if problems:
        raise ValueError("cannot merge datasets with different features: " + "; ".join(problems))
    with contextlib.ExitStack() as stack:
        for source in sorted(sources):
            stack.enter_context(dataset_lock(source))
        stack.enter_context(dataset_lock(target))
        records: list[dict[str, Any]] = []
        seen: dict[tuple[Any, Any], str] = {}
        for source in sources:
            for record in _records(source, _episode_rows(source)):
                key = (record.get("sha256"), json.dumps(record.get("span")))
                if record.get("sha256") and key in seen:
                    raise ValueError(
                        f"episode {record['episode_index']} of {source} ({record.get('source')}) is also in "
                        f"{seen[key]}; merging would duplicate it"
                    )
                seen[key] = str(source)
                records.append(record)
        merged = _renumber(records)
        with _lerobot_quiet(), _scratch(target) as staging:
            merge_datasets([_load(s) for s in sources], output_repo_id=_repo_id(target), output_dir=staging)
            write_index(staging, merged)
            _verify(staging, merged)
            _durable(staging)
            _publish(staging, target, _prefixes(target)["old"])
    return target
