"""The Curate view's session: browse, play back and edit the episodes of recording sets and datasets, and
convert selected recordings into a dataset, all inside the app's data root (`web.paths.DataRoot`).

    DATA/recordings/<set>/*.mcap   episodes not yet converted, named by file name ("ref" in the rows)
    DATA/datasets/<name>/          LeRobot datasets, episodes named by episode_index

The app process never imports torch (lerobot does): what needs lerobot, decoding a dataset's video and
relabelling, deleting and restoring dataset episodes, runs in `web.curate_worker.Worker`, one long-lived
process; each conversion runs in a process of its own (`ConversionJob`), so it never holds up the worker.
Listing, statistics, annotating, everything on recordings and the JPEG encoding run here.

Every method may be called from concurrent callbacks. Names from the caller go through `DataRoot.resolve`
(and recording file names through the same kind of check) before anything touches the disk; the errors of
`dataset.curation` come through with their messages (ValueError, `DatasetLockedError`, ...), also from
the worker. Edits of one source are serialised here, and a source that a conversion of this session is
using is not edited until it has finished (the dataset lock keeps other processes out).

The worker processes are spawned, so the app's entry point must be safe to import (its work under
``if __name__ == "__main__":``, as console scripts are). Call `close()` (or use the session as a context
manager) when the app stops: it cancels running conversions, which roll back, and stops the worker.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Any, Literal, TypedDict

import numpy as np

from collect.recorder.episode import read_sidecar
from dataset import curation
from dataset.convert import ConvertOptions
from dataset.episode import IMAGE_TOPICS
from dataset.lerobot_writer import DatasetLockedError, features, image_key
from web.curate_worker import ConversionJob, Worker
from web.paths import DataRoot, PathError, shown

logger = logging.getLogger(__name__)

Kind = Literal["recordings", "datasets"]
Label = Literal["success", "failure", "unlabelled"]
SyncQuality = Literal["ok", "bad", "unknown"]
KINDS: tuple[Kind, ...] = ("recordings", "datasets")
CAMERAS: tuple[str, ...] = tuple(IMAGE_TOPICS)
LABELS: tuple[Label, ...] = ("success", "failure", "unlabelled")
# a recording's file name, never a path; with ".mcap" at most 255 bytes, what the file system takes
_FILE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,249}$")


class EpisodeRow(TypedDict):
    """One episode as the browser lists it (plain, JSON-friendly values)."""

    ref: int | str  # how to name it in calls: a dataset's episode index (the trash's if deleted), a file name
    index: int  # position: dataset episode_index / trash index; recordings: place in the sorted listing
    file: str  # recordings: the MCAP's name; datasets: the name of the MCAP it was converted from
    deleted: bool  # in the trash (restore it by `ref`)
    task: str
    instruction: str
    operator: str
    duration_s: float
    frames: int
    success: bool | None
    label: Label  # `success` as the filter names it
    sync: SyncQuality  # the recorder's synchronisation verdict
    problems: list[str]  # what the synchronisation check found
    notes: str
    tags: list[str]
    events: list[tuple[float, str]]  # (seconds from the episode's start, label)


class Curation:
    """The Curate view's logic for one data root; one instance serves every browser tab."""

    def __init__(
        self,
        data: DataRoot,
        *,
        thumbnail_cache: int = 2048,
        frame_timeout_s: float = 60.0,
        edit_timeout_s: float = 3600.0,
        conversion_gate: Event | None = None,
    ) -> None:
        """`thumbnail_cache`: JPEGs kept in memory; the timeouts bound a worker request (a worker that takes
        longer is stopped and restarted). `conversion_gate` is for tests: a "spawn"-context event that every
        conversion waits for after each recording, so a test can act on a conversion known to be midway."""
        self.data = data
        self._conversion_gate = conversion_gate
        self._worker = Worker()
        self._frame_timeout_s, self._edit_timeout_s = frame_timeout_s, edit_timeout_s
        self._lock = threading.Lock()  # guards the dictionaries below, never held across slow work
        self._jobs: dict[str, ConversionJob] = {}
        self._job_count = 0
        self._edit_locks: dict[tuple[Kind, str], threading.Lock] = {}
        self._thumbnails: OrderedDict[tuple[Any, ...], bytes] = OrderedDict()
        self._thumbnail_cache = thumbnail_cache

    def __enter__(self) -> Curation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Cancel running conversions (they roll back), wait for them, and stop the worker."""
        with self._lock:
            jobs = [j for j in self._jobs.values() if j.active]
        for job in jobs:
            job.cancel()
        for job in jobs:
            job.wait(30.0)
        self._worker.close()

    def warm_up(self) -> None:
        """Start the worker and import lerobot there (seconds), so the first dataset frame comes quickly.
        Blocking: call it from a background thread when the app starts."""
        self._worker.call("warm_up", timeout_s=self._edit_timeout_s)

    # ---- listing ------------------------------------------------------------------------------------------

    def sources(self) -> list[dict[str, Any]]:
        """Recording sets and datasets: kind, name, episodes, deleted (in the trash). Recording sets first."""
        out: list[dict[str, Any]] = []
        for name in self.data.names("recordings"):
            folder = self.data.resolve("recordings", name)
            trash = folder / curation.RECORDINGS_TRASH
            out.append(
                {
                    "kind": "recordings",
                    "name": name,
                    "episodes": sum(1 for _ in folder.glob("*.mcap")),
                    "deleted": sum(1 for _ in trash.glob("*.mcap")),
                }
            )
        for name in self.data.names("datasets"):
            root = self.data.resolve("datasets", name)
            info = _read_info(root)
            if info is None:
                continue  # not a dataset (yet)
            trash_info = _read_info(curation.trash_of(root)) or {}
            out.append(
                {
                    "kind": "datasets",
                    "name": name,
                    "episodes": int(info.get("total_episodes", 0)),
                    "deleted": int(trash_info.get("total_episodes", 0)),
                }
            )
        return out

    def episodes(
        self,
        kind: Kind,
        name: str,
        *,
        task: str | None = None,
        success: Label | None = None,
        operator: str | None = None,
        sync: SyncQuality | None = None,
        text: str | None = None,
        include_deleted: bool = False,
    ) -> list[EpisodeRow]:
        """The episodes of a source in order (then the trash's, if asked), filtered: `task` and `operator`
        exactly, `success` by label, `sync` by verdict, `text` case-insensitively anywhere in the file name,
        task, instruction, operator, notes, tags and event labels."""
        if success is not None and success not in LABELS:
            raise ValueError(f"success must be one of {', '.join(LABELS)}, not {success!r}")
        if sync is not None and sync not in ("ok", "bad", "unknown"):
            raise ValueError(f"sync must be 'ok', 'bad' or 'unknown', not {sync!r}")
        path = self._existing(kind, name)
        if kind == "recordings" and not _has_recordings(path):
            return []
        summaries = _settled(lambda: curation.list_episodes(path, include_deleted=include_deleted))
        rows = [_row(s.to_dict(), kind) for s in summaries]
        needle = text.strip().lower() if text else ""

        def keep(row: EpisodeRow) -> bool:
            if task is not None and row["task"] != task:
                return False
            if operator is not None and row["operator"] != operator:
                return False
            if success is not None and row["label"] != success:
                return False
            if sync is not None and row["sync"] != sync:
                return False
            if needle:
                words = [row["file"], row["task"], row["instruction"], row["operator"], row["notes"]]
                haystack = " ".join([*words, *row["tags"], *(label for _, label in row["events"])])
                return needle in haystack.lower()
            return True

        return [r for r in rows if keep(r)]

    def episode(self, kind: Kind, name: str, ref: int | str, *, deleted: bool = False) -> EpisodeRow:
        """One episode's row (e.g. its duration and frame count for the playback scrubber)."""
        path, ref = self._episode_ref(kind, name, ref, deleted=deleted)
        return _row(_settled(lambda: curation.episode_summary(path, ref, deleted=deleted)).to_dict(), kind)

    def stats(self, kind: Kind, name: str) -> dict[str, Any]:
        """Episodes, frames, total duration, success rate (over the labelled episodes) and sync verdicts,
        overall and per task, plus episodes per operator and how many are in the trash."""
        path = self._existing(kind, name)
        if kind == "recordings" and not _has_recordings(path):
            totals = {"episodes": 0, "frames": 0, "duration_s": 0.0, "labelled": 0, "succeeded": 0}
            return {
                "kind": "recordings",
                **totals,
                "success_rate": None,
                "sync_ok": 0,
                "deleted": 0,
                "tasks": {},
                "operators": {},
            }
        return _settled(lambda: curation.dataset_stats(path))

    # ---- images -------------------------------------------------------------------------------------------

    def thumbnail(
        self,
        kind: Kind,
        name: str,
        ref: int | str,
        *,
        camera: str = "front",
        width: int = 160,
        at: float = 0.5,
        deleted: bool = False,
    ) -> bytes:
        """A JPEG of `camera`, `at` (0..1) of the way through the episode, `width` pixels wide (the camera's
        aspect ratio). Cached in memory, keyed by the file's (or the dataset version's) identity."""
        _check_camera(camera)
        _check_width(width)
        path, ref = self._episode_ref(kind, name, ref, deleted=deleted)
        key = (kind, name, ref, deleted, camera, width, float(at), _version(kind, path, ref, deleted))
        with self._lock:
            cached = self._thumbnails.get(key)
            if cached is not None:
                self._thumbnails.move_to_end(key)
                return cached
        jpeg = _jpeg(self._image(kind, path, ref, camera=camera, at=at, width=width, deleted=deleted))
        with self._lock:
            self._thumbnails[key] = jpeg
            while len(self._thumbnails) > self._thumbnail_cache:
                self._thumbnails.popitem(last=False)
        return jpeg

    def frame(
        self,
        kind: Kind,
        name: str,
        ref: int | str,
        *,
        t_s: float,
        camera: str = "front",
        width: int | None = None,
        deleted: bool = False,
    ) -> np.ndarray:
        """The `camera` frame at `t_s` seconds into the episode (clamped to it), (H, W, 3) uint8 RGB, at the
        camera's resolution or `width` pixels wide; `episode(...)["duration_s"]` is the scrubber's end."""
        _check_camera(camera)
        if width is not None:
            _check_width(width)
        if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not math.isfinite(t_s):
            raise ValueError(f"t_s must be seconds from the episode's start, not {t_s!r}")
        path, ref = self._episode_ref(kind, name, ref, deleted=deleted)
        summary = _settled(lambda: curation.episode_summary(path, ref, deleted=deleted))
        if kind == "datasets":
            fps = float((_read_info(curation.trash_of(path) if deleted else path) or {}).get("fps", 30))
            # the dataset's frame k sits at k / fps: aim at it exactly
            at = round(t_s * fps) / max(summary.frames - 1, 1)
        else:
            at = t_s / summary.duration_s if summary.duration_s > 0 else 0.0
        return self._image(
            kind, path, ref, camera=camera, at=min(max(at, 0.0), 1.0), width=width, deleted=deleted
        )

    def _image(
        self,
        kind: Kind,
        path: Path,
        ref: int | str,
        *,
        camera: str,
        at: float,
        width: int | None,
        deleted: bool,
    ) -> np.ndarray:
        height_px, width_px = _camera_shape(kind, path, ref, camera, deleted)
        size = (width_px, height_px)
        if width is not None:
            size = (width, max(1, round(width * height_px / width_px)))
        if kind == "datasets":  # decoding the video takes lerobot
            image: np.ndarray = self._worker.call(
                "thumbnail",
                str(path),
                ref,
                camera=camera,
                at=at,
                size=size,
                deleted=deleted,
                timeout_s=self._frame_timeout_s,
            )
            return image
        return curation.thumbnail(path, ref, camera=camera, at=at, size=size, deleted=deleted)

    # ---- editing ------------------------------------------------------------------------------------------

    def relabel(self, kind: Kind, name: str, ref: int | str, success: bool | None) -> EpisodeRow:
        """Set an episode's success label (None: unlabelled); returns its new row."""
        if success is not None and not isinstance(success, bool):
            raise ValueError(f"success must be True, False or None, not {success!r}")
        path, ref = self._episode_ref(kind, name, ref)
        with self._editing(kind, name, [ref]):
            if kind == "datasets":
                summary = self._worker.call(
                    "relabel", str(path), ref, success, timeout_s=self._edit_timeout_s
                )
                return _row(summary, kind)
            return _row(curation.relabel(path, ref, success).to_dict(), kind)

    def annotate(
        self,
        kind: Kind,
        name: str,
        ref: int | str,
        *,
        notes: str | None = None,
        tags_add: Sequence[str] = (),
        tags_remove: Sequence[str] = (),
        event: tuple[float, str] | None = None,
    ) -> EpisodeRow:
        """Replace the notes, add and remove tags, add an event (seconds from the start, label); returns the
        new row."""
        path, ref = self._episode_ref(kind, name, ref)
        with self._editing(kind, name, [ref]):
            summary = curation.annotate(
                path, ref, notes=notes, tags_add=tags_add, tags_remove=tags_remove, event=event
            )
        return _row(summary.to_dict(), kind)

    def delete(self, kind: Kind, name: str, refs: Sequence[int | str]) -> list[int | str]:
        """Move episodes to the trash; returns their refs there (trash indices, or file names). A dataset's
        remaining episodes are renumbered 0..N-1 in their order."""
        path, names = self._episode_refs(kind, name, refs, deleted=False)
        with self._editing(kind, name, names):
            if kind == "datasets":
                where: list[int | str] = self._worker.call(
                    "delete", str(path), names, timeout_s=self._edit_timeout_s
                )
                return where
            return curation.delete(path, names)

    def restore(self, kind: Kind, name: str, refs: Sequence[int | str]) -> list[int | str]:
        """Bring episodes back from the trash (their refs there); returns their refs now. Restored dataset
        episodes are appended after the others."""
        path, names = self._episode_refs(kind, name, refs, deleted=True)
        with self._editing(kind, name, names):
            if kind == "datasets":
                where: list[int | str] = self._worker.call(
                    "restore", str(path), names, timeout_s=self._edit_timeout_s
                )
                return where
            return curation.restore(path, names)

    @contextlib.contextmanager
    def _editing(self, kind: Kind, name: str, files: Sequence[int | str]) -> Iterator[None]:
        with self._lock:
            for job in self._jobs.values():
                if not job.active:
                    continue
                if kind == "datasets" and job.dataset == name:
                    raise DatasetLockedError(
                        f"dataset {name!r} is being converted into (job {job.id}); edit it when the "
                        "conversion has finished, or cancel it"
                    )
                busy = [f for f in files if isinstance(f, str) and job.recording_set == name and job.uses(f)]
                if kind == "recordings" and busy:
                    raise DatasetLockedError(
                        f"recording {busy[0]} is being converted (job {job.id} into {job.dataset!r}); edit it "
                        "when the conversion has finished, or cancel it"
                    )
            lock = self._edit_locks.setdefault((kind, name), threading.Lock())
        with lock:
            yield

    # ---- converting ---------------------------------------------------------------------------------------

    def start_conversion(
        self,
        recording_set: str,
        refs: Sequence[int | str],
        dataset: str,
        *,
        options: ConvertOptions | None = None,
    ) -> str:
        """Convert the named recordings of a set into the dataset `dataset` (created or extended) in the
        background; returns the job id for `conversion`. Raises at once, without starting anything, for bad
        names and for a dataset another conversion (of this session, or any process now writing it) holds."""
        folder, files = self._episode_refs("recordings", recording_set, refs, deleted=False)
        root = self.data.resolve("datasets", dataset)
        if root.exists() and _read_info(root) is None:
            raise ValueError(f"datasets/{dataset} exists but is not a dataset; choose another name")
        sources = [folder / str(f) for f in files]
        for source in sources:
            if (read_sidecar(source) or {}).get("status") == "recording":
                raise ValueError(f"{source.name} is still being recorded; stop the recording first")
        with self._lock:
            for job in self._jobs.values():
                if job.active and job.dataset == dataset:
                    raise DatasetLockedError(
                        f"dataset {dataset!r} is already being converted into (job {job.id}); wait for it "
                        "to finish or cancel it"
                    )
            _check_unlocked(root)
            self._job_count += 1
            job = ConversionJob(
                f"convert-{self._job_count}",
                recording_set=recording_set,
                dataset=dataset,
                root=root,
                sources=sources,
                options=options or ConvertOptions(),
                gate=self._conversion_gate,
            )
            self._jobs[job.id] = job
            job.start()
        logger.info(
            "conversion %s: %d recording(s) of %s into %s", job.id, len(sources), recording_set, dataset
        )
        return job.id

    def conversion(self, job_id: str) -> dict[str, Any]:
        """A conversion's state ('starting', 'running', 'done', 'failed', 'cancelled'), progress (`done` of
        `total` recordings, `current`: the one last finished), per-recording outcome and summary once done,
        `error` and `error_type` once failed."""
        return self._job(job_id).snapshot()

    def conversions(self) -> list[dict[str, Any]]:
        """Every conversion of this session, newest first."""
        with self._lock:
            jobs = list(self._jobs.values())
        return [j.snapshot() for j in reversed(jobs)]

    def wait_conversion(self, job_id: str, *, timeout_s: float | None = None) -> dict[str, Any]:
        """Block until the conversion has finished (a TimeoutError after `timeout_s`); returns its state."""
        job = self._job(job_id)
        if not job.wait(timeout_s):
            raise TimeoutError(f"conversion {job_id} is still running after {timeout_s} s")
        return job.snapshot()

    def cancel_conversion(self, job_id: str) -> bool:
        """Stop a conversion; the dataset is left as it was. False if it had already finished."""
        return self._job(job_id).cancel()

    def _job(self, job_id: str) -> ConversionJob:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise ValueError(f"no conversion {job_id!r} in this session")
        return job

    # ---- names to paths -----------------------------------------------------------------------------------

    def _existing(self, kind: Kind, name: str) -> Path:
        if kind not in KINDS:
            raise PathError(f"unknown kind {kind!r}; choose 'recordings' or 'datasets'")
        path = self.data.resolve(kind, name)
        if kind == "recordings" and not path.is_dir():
            raise ValueError(f"no recording set named {name!r} (no folder recordings/{name})")
        if kind == "datasets" and _read_info(path) is None:
            raise ValueError(f"no dataset named {name!r} (datasets/{name} has no meta/info.json)")
        return path

    def _episode_ref(
        self, kind: Kind, name: str, ref: int | str, *, deleted: bool = False
    ) -> tuple[Path, int | str]:
        """The source's path and the episode's ref: a dataset index, or a recording's file name (a position
        in the listing is turned into the name, so a cache key or a busy check means one file)."""
        path = self._existing(kind, name)
        if kind == "datasets":
            if isinstance(ref, bool) or not isinstance(ref, int) or ref < 0:
                raise ValueError(f"a dataset's episodes are named by their index (0, 1, ...), not {ref!r}")
            return path, ref
        base = path / curation.RECORDINGS_TRASH if deleted else path
        if isinstance(ref, int) and not isinstance(ref, bool):
            files = sorted(base.glob("*.mcap"))
            if not 0 <= ref < len(files):
                raise ValueError(f"recording {ref} is out of range: {kind}/{name} holds {len(files)}")
            self.data.inside(files[ref], what=f"recording {files[ref].name!r}")
            return path, files[ref].name
        if not isinstance(ref, str) or not _FILE_RE.fullmatch(ref) or ".." in ref:
            raise PathError(f"recording name {shown(ref)} is not allowed: name a file of the set, not a path")
        file = ref if ref.endswith(".mcap") else f"{ref}.mcap"
        if not (base / file).is_file():
            where = f"the trash of {kind}/{name}" if deleted else f"{kind}/{name}"
            raise ValueError(f"no recording named {ref!r} in {where}")
        self.data.inside(base / file, what=f"recording {file!r}")  # a symlink planted in the set
        return path, file

    def _episode_refs(
        self, kind: Kind, name: str, refs: Sequence[int | str], *, deleted: bool
    ) -> tuple[Path, list[Any]]:
        if isinstance(refs, int | str):
            refs = [refs]
        if not refs:
            raise ValueError("select at least one episode")
        resolved = [self._episode_ref(kind, name, ref, deleted=deleted) for ref in refs]
        return resolved[0][0], list(dict.fromkeys(ref for _, ref in resolved))


# ---- helpers ----------------------------------------------------------------------------------------------


def _row(summary: dict[str, Any], kind: Kind) -> EpisodeRow:
    success = summary["success"]
    sync_ok = summary["sync_ok"]
    return EpisodeRow(
        ref=summary["file"] if kind == "recordings" else int(summary["index"]),
        index=int(summary["index"]),
        file=summary["file"] or Path(summary.get("source") or "").name,
        deleted=bool(summary["deleted"]),
        task=summary["task"],
        instruction=summary["instruction"],
        operator=summary["operator"],
        duration_s=float(summary["duration_s"]),
        frames=int(summary["frames"]),
        success=success,
        label="unlabelled" if success is None else "success" if success else "failure",
        sync="unknown" if sync_ok is None else "ok" if sync_ok else "bad",
        problems=list(summary["problems"]),
        notes=summary["notes"],
        tags=list(summary["tags"]),
        events=[(float(t), str(label)) for t, label in summary["events"]],
    )


def _read_info(root: Path) -> dict[str, Any] | None:
    try:
        info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


def _has_recordings(folder: Path) -> bool:
    return any(folder.glob("*.mcap")) or any((folder / curation.RECORDINGS_TRASH).glob("*.mcap"))


def _settled[T](read: Callable[[], T]) -> T:
    """`read` again once if it fails: a dataset swapped to its new version mid-read looks broken for an
    instant (the files vanish, or the index and the episodes disagree)."""
    try:
        return read()
    except (OSError, ValueError):
        time.sleep(0.2)
        return read()


def _check_camera(camera: str) -> None:
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, not {camera!r}")


def _check_width(width: int) -> None:
    if isinstance(width, bool) or not isinstance(width, int) or not 8 <= width <= 4096:
        raise ValueError(f"width must be a whole number of pixels between 8 and 4096, not {width!r}")


def _camera_shape(kind: Kind, path: Path, ref: int | str, camera: str, deleted: bool) -> tuple[int, int]:
    """(height, width) of `camera`'s images: the dataset's feature, the recording's stream info, or the
    rig's defaults."""
    if kind == "datasets":
        info = _read_info(curation.trash_of(path) if deleted else path) or {}
        feature = info.get("features", {}).get(image_key(camera))
        if feature is None:
            raise ValueError(f"dataset {path.name!r} has no {camera} video")
        return int(feature["shape"][0]), int(feature["shape"][1])
    mcap = (path / curation.RECORDINGS_TRASH if deleted else path) / str(ref)
    streams = ((read_sidecar(mcap) or {}).get("episode") or {}).get("streams") or []
    for stream in streams:
        if isinstance(stream, dict) and stream.get("name") == camera and stream.get("width"):
            return int(stream["height"]), int(stream["width"])
    shape = features()[image_key(camera)]["shape"]
    return int(shape[0]), int(shape[1])


def _version(kind: Kind, path: Path, ref: int | str, deleted: bool) -> tuple[int, ...]:
    """What changes when the pixels of an episode may have: the MCAP file's identity, or the dataset
    version's (every edit of a dataset publishes a new folder in its place)."""
    if kind == "datasets":
        target = curation.trash_of(path) if deleted else path
    else:
        target = (path / curation.RECORDINGS_TRASH if deleted else path) / str(ref)
    st = target.stat()
    return st.st_ino, st.st_mtime_ns, st.st_size


def _jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buffer = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("could not encode the thumbnail as JPEG")
    return buffer.tobytes()


def _check_unlocked(root: Path) -> None:
    """A DatasetLockedError now if a process holds the dataset's lock (a conversion or a curation), rather
    than from the conversion's process seconds later."""
    with curation.dataset_lock(root):
        pass
