"""The processes behind the Curate view that need lerobot (and so torch), which the app itself never imports.

* `Worker`: one long-lived process, spawned on first use and again after it dies, that runs one request at a
  time from a fixed table of tasks (decode a frame of a dataset's video, relabel, delete and restore dataset
  episodes). Requests and replies are plain data over a pipe; an error in the worker is raised again in the
  app as the same kind of exception with the worker's message (`raise_remote`).
* `ConversionJob`: one `dataset.convert.convert` in a process of its own, so a conversion of many minutes
  never holds up the worker, reporting its progress over a pipe to a thread that keeps the job's state.

Both use the "spawn" start method: the app runs threads (viser, callbacks), and forking a threaded process
can deadlock; a spawned child also starts without the app's memory.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Any, Literal

from dataset.convert import ConvertOptions
from dataset.episode import EpisodeError
from dataset.lerobot_writer import DatasetLockedError
from web.paths import PathError

logger = logging.getLogger(__name__)

_SPAWN = multiprocessing.get_context("spawn")
# exceptions a caller may want to catch by kind; any other is raised as WorkerError with its name
_PASSED_THROUGH: dict[str, type[Exception]] = {
    cls.__name__: cls
    for cls in (
        DatasetLockedError,
        EpisodeError,
        PathError,
        ValueError,
        FileNotFoundError,
        PermissionError,
        OSError,
        RuntimeError,
    )
}
RemoteError = tuple[list[str], str, str]  # the exception's class names (its MRO), message, traceback
JobState = Literal["starting", "running", "done", "failed", "cancelled"]
# read-only tasks, asked again once in a fresh worker if the worker was found dead (killed while idle, say)
_RETRIED = frozenset({"pid", "warm_up", "thumbnail"})
CANCEL_GRACE_S = 15.0  # after SIGINT, how long a conversion may take to roll back before it is terminated


class WorkerError(RuntimeError):
    """A worker process failed in a way that has no ordinary exception: it died, timed out, or raised
    something unexpected. The message is the worker's."""


class _WorkerDied(Exception):
    """The worker process ended without answering."""


def describe(error: BaseException) -> RemoteError:
    """An exception as plain data that crosses a process boundary."""
    names = [cls.__name__ for cls in type(error).__mro__]
    return names, str(error), "".join(traceback.format_exception(error))


def remote_exception(error: RemoteError) -> Exception:
    """The exception to raise in the app for an error `describe`d in a worker."""
    names, message, trace = error
    logger.debug("worker error:\n%s", trace)
    for name in names:
        if name in _PASSED_THROUGH:
            return _PASSED_THROUGH[name](message)
    return WorkerError(f"{names[0]}: {message}")


# ---- the long-lived worker --------------------------------------------------------------------------------


def _tasks() -> dict[str, Callable[..., Any]]:
    """What the worker may be asked to run (by name: never a callable from the caller)."""
    from dataset import curation

    def relabel(path: str, ref: int | str, success: bool | None) -> dict[str, Any]:
        return curation.relabel(path, ref, success).to_dict()

    def warm_up() -> int:
        import lerobot.datasets.lerobot_dataset  # noqa: F401  (the import is the point: seconds, once)

        return os.getpid()

    return {
        "pid": os.getpid,
        "warm_up": warm_up,
        "thumbnail": curation.thumbnail,
        "relabel": relabel,
        "delete": curation.delete,
        "restore": curation.restore,
    }


def _serve(conn: Connection) -> None:
    """The worker's loop: one request at a time until the pipe closes or a None arrives."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in the app's terminal is the app's to handle
    tasks = _tasks()
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        task, args, kwargs = request
        try:
            reply: tuple[Any, ...] = ("ok", tasks[task](*args, **kwargs))
        except Exception as e:  # every failure goes back to the caller, the worker carries on
            reply = ("error", describe(e))
        try:
            conn.send(reply)
        except Exception as e:  # e.g. a value that cannot be pickled
            conn.send(("error", describe(e)))


class Worker:
    """A process that runs lerobot-backed curation tasks for the app, one request at a time.

    Started on the first `call`, and again on the next call after it died. Safe to call from any thread:
    callers queue on a lock.
    """

    def __init__(self, *, name: str = "vtam-curate-worker") -> None:
        self._name = name
        self._lock = threading.Lock()
        self._process: BaseProcess | None = None
        self._conn: Connection | None = None

    @property
    def pid(self) -> int | None:
        """The worker's process id, or None while none runs."""
        process = self._process
        return process.pid if process is not None and process.is_alive() else None

    def call(self, task: str, *args: Any, timeout_s: float | None = None, **kwargs: Any) -> Any:
        """Run `task` in the worker and return its result; its exception is raised here (see module doc).

        A worker that dies during a request is restarted for the next; a read-only request is retried once
        in the new worker, an edit never (it may have been done before the worker died)."""
        try:
            return self._call(task, args, kwargs, timeout_s)
        except _WorkerDied as e:
            if task not in _RETRIED:
                raise WorkerError(str(e)) from None
            logger.warning("%s; asking a fresh worker", e)
        try:
            return self._call(task, args, kwargs, timeout_s)
        except _WorkerDied as e:
            raise WorkerError(str(e)) from None

    def _call(self, task: str, args: tuple[Any, ...], kwargs: dict[str, Any], timeout_s: float | None) -> Any:
        with self._lock:
            conn, process = self._ensure()
            try:
                conn.send((task, args, kwargs))
            except (BrokenPipeError, OSError) as e:
                self._reset()
                raise _WorkerDied(f"the curation worker is gone ({e})") from None
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while True:
                try:
                    if conn.poll(0.2):
                        reply = conn.recv()
                        break
                except (EOFError, OSError):
                    reply = None
                    break
                if not process.is_alive():
                    reply = None
                    break
                if deadline is not None and time.monotonic() > deadline:
                    self._reset()
                    raise WorkerError(
                        f"the curation worker took longer than {timeout_s:g} s for {task!r}; it was stopped "
                        "and will be restarted for the next request"
                    )
            if reply is None:
                process.join(timeout=1.0)
                code = process.exitcode
                self._reset()
                raise _WorkerDied(
                    f"the curation worker stopped (exit code {code}) while running {task!r}; it will be "
                    "restarted for the next request"
                )
        if reply[0] == "ok":
            return reply[1]
        raise remote_exception(reply[1])

    def close(self) -> None:
        """Stop the worker (it is started again by the next call). A request still running (e.g. the warm-up's
        lerobot import) is not waited for: the app is shutting down, and its edits are staged and swapped in whole."""
        if not self._lock.acquire(timeout=1.0):
            process = self._process
            if process is not None and process.is_alive():
                process.kill()  # the request's caller gets the worker's death as an error
            return
        try:
            if self._conn is not None:
                with contextlib.suppress(OSError):
                    self._conn.send(None)
            if self._process is not None:
                self._process.join(timeout=1.0)
            self._reset()
        finally:
            self._lock.release()

    def _ensure(self) -> tuple[Connection, BaseProcess]:
        if self._process is None or self._conn is None or not self._process.is_alive():
            self._reset()
            ours, theirs = _SPAWN.Pipe()
            # a daemon: it never outlives the app, and none of its tasks starts processes of its own
            process = _SPAWN.Process(target=_serve, args=(theirs,), name=self._name, daemon=True)
            process.start()
            theirs.close()
            self._process, self._conn = process, ours
            logger.info("started the curation worker (pid %s)", process.pid)
        return self._conn, self._process

    def _reset(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5.0)
        if self._conn is not None:
            self._conn.close()
        self._process, self._conn = None, None


# ---- conversions ------------------------------------------------------------------------------------------


def _convert(
    conn: Connection, sources: list[str], root: str, options: ConvertOptions, gate: Event | None = None
) -> None:
    """A conversion process: progress messages, then one final message (done, cancelled or error).

    `gate` (tests only) holds the conversion after each recording until it is set: a test cancels it there,
    midway through by construction, instead of racing the conversion's speed."""

    def progress(name: str, done: int, total: int) -> None:
        conn.send(("progress", name, done, total))
        if gate is not None:
            gate.wait()  # SIGINT (a cancel) interrupts the wait as it would the work

    try:
        from dataset.convert import convert

        conn.send(("started", len(sources)))
        report = convert([Path(s) for s in sources], Path(root), options, progress=progress)
        conn.send(
            (
                "done",
                {
                    "summary": report.summary(),
                    "seconds": report.seconds,
                    "episodes": [
                        {
                            "file": e.source.name,
                            "status": e.status,
                            "message": e.message,
                            "dataset_episodes": list(e.dataset_episodes),
                            "frames": e.frames,
                        }
                        for e in report.episodes
                    ],
                },
            )
        )
    except KeyboardInterrupt:  # cancel_conversion's SIGINT: convert rolled back on the way out
        conn.send(("cancelled", f"cancelled: the dataset at {root} was left as it was"))
    except Exception as e:
        conn.send(("error", describe(e)))


class ConversionJob:
    """One conversion running in a process of its own; `snapshot()` says where it stands.

    A thread follows the process's messages. Cancelling sends SIGINT, on which `convert` rolls the dataset
    back (as `vtam convert` does on Ctrl-C); a process that has not ended `CANCEL_GRACE_S` later is terminated
    (the staging folder it leaves is removed by the next writer of that dataset).
    """

    def __init__(
        self,
        job_id: str,
        *,
        recording_set: str,
        dataset: str,
        root: Path,
        sources: list[Path],
        options: ConvertOptions,
        gate: Event | None = None,
    ) -> None:
        """`gate` (tests only, from a "spawn" context): the conversion waits for it after each recording."""
        self.id = job_id
        self.recording_set, self.dataset, self.root = recording_set, dataset, root
        self.files = [s.name for s in sources]
        self._sources, self._options, self._gate = sources, options, gate
        self._lock = threading.Lock()
        self._state: JobState = "starting"
        self._done, self._total, self._current = 0, len(sources), ""
        self._result: dict[str, Any] | None = None
        self._error: str | None = None
        self._error_type: str | None = None
        self._started: float = time.time()
        self._finished: float | None = None
        self._cancel_at: float | None = None
        self._finished_event = threading.Event()
        self._process: BaseProcess | None = None

    def start(self) -> None:
        ours, theirs = _SPAWN.Pipe(duplex=False)
        # not a daemon: convert runs a process pool of its own, which daemons may not have
        process = _SPAWN.Process(
            target=_convert,
            args=(theirs, [str(s) for s in self._sources], str(self.root), self._options, self._gate),
            name=f"vtam-convert-{self.id}",
        )
        process.start()
        theirs.close()
        self._process = process
        threading.Thread(
            target=self._follow, args=(ours, process), name=f"follow-{self.id}", daemon=True
        ).start()

    @property
    def active(self) -> bool:
        return not self._finished_event.is_set()

    def uses(self, file: str) -> bool:
        return file in self.files

    def cancel(self) -> bool:
        """Ask the conversion to stop and roll back; False if it had already finished."""
        with self._lock:
            if not self.active or self._process is None or self._process.pid is None:
                return False
            if self._cancel_at is None:
                self._cancel_at = time.monotonic()
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self._process.pid, signal.SIGINT)
            return True

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the job has finished (True) or `timeout_s` passed (False)."""
        return self._finished_event.wait(timeout_s)

    def snapshot(self) -> dict[str, Any]:
        """The job as plain data: state, progress (done of total, the file last finished), result or error."""
        with self._lock:
            result = self._result or {}
            return {
                "id": self.id,
                "recording_set": self.recording_set,
                "dataset": self.dataset,
                "files": list(self.files),
                "state": self._state,
                "done": self._done,
                "total": self._total,
                "current": self._current,
                "episodes": [dict(e) for e in result.get("episodes", [])],
                "summary": result.get("summary", ""),
                "error": self._error,
                "error_type": self._error_type,
                "started_at": self._started,
                "finished_at": self._finished,
                "cancelling": self._cancel_at is not None and self.active,
            }

    def _follow(self, conn: Connection, process: BaseProcess) -> None:
        final = False
        try:
            while not final:
                with self._lock:
                    overdue = (
                        self._cancel_at is not None and time.monotonic() - self._cancel_at > CANCEL_GRACE_S
                    )
                if overdue and process.is_alive():
                    logger.warning(
                        "conversion %s did not stop %g s after SIGINT; terminating", self.id, CANCEL_GRACE_S
                    )
                    process.terminate()
                try:
                    if not conn.poll(0.2):
                        if process.is_alive():
                            continue
                        if not conn.poll(0):
                            raise EOFError
                    message = conn.recv()
                except (EOFError, OSError):
                    process.join(timeout=5.0)
                    self._finish(
                        "cancelled" if self._cancel_at is not None else "failed", died=process.exitcode
                    )
                    return
                final = self._handle(message)
            process.join(timeout=30.0)
        finally:
            conn.close()
            self._finished_event.set()

    def _handle(self, message: tuple[Any, ...]) -> bool:
        kind = message[0]
        with self._lock:
            if kind == "started":
                self._state, self._total = "running", int(message[1])
            elif kind == "progress":
                _, name, done, total = message
                # never backwards: the bar only moves on
                self._done, self._total, self._current = max(self._done, int(done)), int(total), str(name)
            elif kind == "done":
                self._result = message[1]
                self._done = self._total
        if kind == "done":
            self._finish("done")
        elif kind == "cancelled":
            self._finish("cancelled", error=str(message[1]))
        elif kind == "error":
            names, text, trace = message[1]
            logger.debug("conversion %s failed:\n%s", self.id, trace)
            self._finish("failed", error=text, error_type=names[0])
        return kind in ("done", "cancelled", "error")

    def _finish(
        self,
        state: JobState,
        *,
        error: str | None = None,
        error_type: str | None = None,
        died: int | None = None,
    ) -> None:
        with self._lock:
            self._state = state
            if died is not None and error is None:
                error = (
                    "cancelled"
                    if state == "cancelled"
                    else f"the conversion process stopped unexpectedly (exit code {died}); the dataset at "
                    f"{self.root} was left as it was"
                )
                error_type = None if state == "cancelled" else "WorkerError"
            self._error, self._error_type = error, error_type
            self._finished = time.time()
        # over as far as anyone waits for it: the dataset's lock is released before the final message
        self._finished_event.set()
        logger.info(
            "conversion %s into %s: %s%s", self.id, self.dataset, state, f" ({error})" if error else ""
        )
