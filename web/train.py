"""The Train view's session: launch `vtam train` as background jobs, follow their progress, cancel them.

    DATA/runs/<name>/job.json        what was launched: argv, pid, start time, preset, stage, steps, dataset, status
    DATA/runs/<name>/train.log       the trainer's stdout and stderr
    DATA/runs/<name>/exit.json       the trainer's exit code, written by the wrapper process when it ends
    DATA/runs/<name>/metrics.jsonl   and checkpoints/: the trainer's own (train/loop.py)

A job is `python -m web.train RUN/exit.json -- python -m vtam train ...`, started in a session of its own: it
survives the browser and the app, and its exit code reaches the disk even when no app runs when it ends. The
state of every job is derived from these files and the process table (Linux /proc), never from memory, so a
restarted app shows the truth. The app stays light: nothing here imports torch or train/ (the preset names are
a constant that a test compares with train.config.PRESETS). Every method may be called from concurrent
callbacks and returns quickly: nothing waits on a process.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from collect.files import write_json_atomic
from train.checkpoints import CHECKPOINTS, LATEST
from web.paths import DataRoot, check_name, shown

# train.config.PRESETS
PRESETS = ("tiny", "cpu", "small", "paper", "vision-only", "late-fusion", "no-force-reg")
TRAINER = (sys.executable, "-m", "vtam", "train")
JOB_FILE, EXIT_FILE, LOG_FILE, METRICS_FILE = "job.json", "exit.json", "train.log", "metrics.jsonl"
STEP_RE = re.compile(r"^step_(\d+)$")
INTERRUPTED = 130  # `vtam train` after Ctrl-C (SIGINT): a checkpoint was saved
# flags the job sets itself; extra arguments may override anything else (e.g. --optim.lr)
MANAGED_FLAGS = ("--preset", "--dataset", "--stage", "--steps", "--out", "--init", "--resume")
# the trainer's other file and folder options (train.config.TrainConfig's Path fields): from the page they
# must name a place inside the data root (relative to it, or absolute), so a run reads and writes nowhere else
PATH_FLAGS = ("--vae-path", "--text-encoder", "--cache-dir", "--deepspeed")

Status = Literal["running", "cancelling", "finished", "failed", "cancelled", "external"]
ACTIVE: tuple[Status, ...] = ("running", "cancelling")


class JobError(ValueError):
    """A job that cannot be launched or cancelled; the message says why and what to do instead."""


@dataclass(frozen=True)
class Job:
    """One run folder as it stands now."""

    name: str
    run: Path
    status: Status  # "external": a run folder made outside the app (no job.json)
    message: str  # one line for the UI: why it failed, how it was stopped, ...
    preset: str | None = None
    stage: int | None = None
    steps: int | None = None  # the target step count
    dataset: str | None = None
    init: str | None = None  # stage 2: the checkpoint folder it started from
    started_at: float | None = None  # Unix time
    ended_at: float | None = None
    exit_code: int | None = None  # negative: killed by that signal; None while running or when unknown
    pid: int | None = None
    argv: tuple[str, ...] = ()  # the trainer's command line


@dataclass(frozen=True)
class Progress:
    name: str
    status: Status
    step: int  # the last logged step (0 before the first)
    steps: int | None
    eta_s: float | None  # from the recent steps' wall-clock rate; None unless running with a known rate
    samples_per_s: float | None  # mean over the recent steps
    losses: dict[str, float]  # the last logged value of "loss" and of each "loss/<term>"
    exit_code: int | None
    elapsed_s: float | None


@dataclass(frozen=True)
class Checkpoint:
    name: str  # step_NNNNNN
    path: Path
    step: int
    size_bytes: int
    saved_at: float  # Unix time
    latest: bool  # what checkpoints/latest names (what --init and --resume load)


@dataclass
class _Metrics:
    """metrics.jsonl read so far: the file is only ever appended to, so each read starts where the last ended."""

    offset: int = 0
    partial: bytes = b""  # a last line the trainer has not finished writing
    series: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    last: dict[str, Any] = field(default_factory=dict)
    recent: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=20))


class TrainJobs:
    """Training jobs under DATA/runs. Thread-safe; no method blocks on a process."""

    def __init__(
        self,
        data: DataRoot,
        *,
        trainer: Sequence[str] = TRAINER,
        term_after_s: float = 60.0,
        kill_after_s: float = 30.0,
    ) -> None:
        """`trainer`: the command that takes `vtam train`'s arguments. A cancelled job gets SIGINT (the trainer
        saves a checkpoint), SIGTERM after `term_after_s` more seconds, SIGKILL `kill_after_s` after that."""
        self.data = data
        self.trainer = tuple(trainer)
        self.term_after_s = term_after_s
        self.kill_after_s = kill_after_s
        self._lock = threading.Lock()
        self._metrics: dict[Path, _Metrics] = {}
        self._children: dict[Path, subprocess.Popen[bytes]] = {}  # ours to reap once they exit
        self._watched: set[str] = set()  # cancelling jobs with a refresh timer armed

    # ---- launching ----------------------------------------------------------------------------------------

    def launch(
        self,
        name: str,
        dataset: str,
        preset: str,
        stage: int,
        steps: int,
        *,
        init: str | None = None,
        extra_args: Sequence[str] = (),
    ) -> Job:
        """Start `vtam train` into the new run DATA/runs/<name> on DATA/datasets/<dataset>.

        `init` (stage 2 only, required there): a finished stage-1 run's name (its latest checkpoint) or
        `RUN/step_NNNNNN`. Every check runs before anything is written or started."""
        if preset not in PRESETS:
            raise JobError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        if stage not in (1, 2):
            raise JobError(f"stage must be 1 (video backbone) or 2 (action expert), not {stage!r}")
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise JobError(f"steps must be a whole number >= 1, not {steps!r}")
        run = self.data.resolve("runs", name)
        data_dir = self.data.resolve("datasets", dataset)
        if not (data_dir / "meta" / "info.json").is_file():
            raise JobError(
                f"no dataset named {dataset!r} in {self.data.area('datasets')}: convert recordings into one first"
            )
        if stage == 1 and init is not None:
            raise JobError("stage 1 trains the backbone from scratch: leave init empty (it is for stage 2)")
        if stage == 2 and not init:
            raise JobError("stage 2 trains on a stage-1 backbone: choose a finished stage-1 run as init")
        extra = self._extra_args(extra_args)
        with self._lock:
            checkpoint = self._init_checkpoint(init) if init else None
            if run.exists():
                raise JobError(f"a run named {name!r} already exists; choose another name")
            argv = [*self.trainer, "--preset", preset, "--dataset", str(data_dir), "--stage", str(stage)]
            argv += ["--steps", str(steps), "--out", str(run)]
            argv += ["--init", str(checkpoint)] if checkpoint else []
            argv += extra
            self.data.area("runs").mkdir(parents=True, exist_ok=True)
            try:
                run.mkdir()  # atomic: of two apps launching the same name, one gets the folder
            except FileExistsError:
                raise JobError(f"a run named {name!r} already exists; choose another name") from None
            wrapper = [sys.executable, "-m", "web.train", str(run / EXIT_FILE), "--", *argv]
            try:
                with (run / LOG_FILE).open("ab") as log:
                    child = subprocess.Popen(
                        wrapper,
                        stdin=subprocess.DEVNULL,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        cwd=run,
                        env={**os.environ, "PYTHONUNBUFFERED": "1"},  # the log shows lines as printed
                        start_new_session=True,  # own process group: survives the app, cancellable as a whole
                    )
            except OSError as e:
                shutil.rmtree(run, ignore_errors=True)
                raise JobError(f"cannot start the trainer: {e}") from e
            self._children[run] = child
            record = {
                "argv": argv,
                "pid": child.pid,
                "pid_start": _process_start(child.pid),  # with the pid, names this process and no later one
                "started_at": time.time(),
                "preset": preset,
                "stage": stage,
                "steps": steps,
                "dataset": dataset,
                "init": str(checkpoint) if checkpoint else None,
                "status": "running",
            }
            write_json_atomic(run / JOB_FILE, record)
            return self._job(name)

    def _extra_args(self, extra_args: Sequence[str]) -> list[str]:
        """The extra arguments as the trainer gets them: no flag the job sets itself, and every file or folder
        option confined to the data root (made absolute, so the run folder as working directory changes
        nothing)."""
        if isinstance(extra_args, str):
            raise JobError("extra_args is a list of arguments, e.g. shlex.split(text), not one string")
        out: list[str] = []
        args = iter(extra_args)
        for arg in args:
            if not isinstance(arg, str) or "\0" in arg:
                raise JobError(f"extra argument {shown(arg)} is not allowed: plain text only")
            flag, eq, value = arg.partition("=")
            flag = flag.replace("_", "-") if flag.startswith("--") else flag  # tyro takes --cache_dir too
            if flag in MANAGED_FLAGS:
                raise JobError(f"{flag} is set by the job itself; remove it from the extra arguments")
            if flag not in PATH_FLAGS:
                out.append(arg)
                continue
            if not eq:
                value = next(args, "")
            out.append(f"{flag}={self._inside_root(flag, value)}")
        return out

    def _inside_root(self, flag: str, value: str) -> Path:
        if "\0" in value:
            raise JobError(f"{flag} {shown(value)} is not allowed: plain text only")
        if not value.strip() or value.startswith("-"):
            raise JobError(f"{flag} needs a file or folder inside the data root {self.data.root}")
        path = Path(value).expanduser()
        real = (path if path.is_absolute() else self.data.root / path).resolve()
        if not real.is_relative_to(self.data.root):
            raise JobError(
                f"{flag} {shown(value)} is outside the data root {self.data.root}: a run started from the app "
                "reads and writes only there (copy it in, or start the run with `vtam train` in a shell)"
            )
        return real

    def _init_checkpoint(self, init: str) -> Path:
        """The checkpoint folder named by `RUN` or `RUN/step_NNNNNN`, which must be a finished stage-1 run's."""
        run_name, _, step = init.strip().partition("/")
        if not run_name or "/" in step:
            raise JobError(
                f"init {shown(init)} is not allowed: name a finished stage-1 run as RUN or RUN/step_NNNNNN"
            )
        if step:  # the checkpoint's name is checked before anything is looked up
            step = check_name(step, what="init checkpoint")
        run = self.data.resolve("runs", run_name)
        if not run.is_dir():
            raise JobError(f"init: no run named {run_name!r}")
        if self._job(run_name).status in ACTIVE:
            raise JobError(f"init: run {run_name!r} is still training; wait for it to finish or cancel it")
        pointer = run / CHECKPOINTS / LATEST
        if not step and not pointer.is_file():
            raise JobError(f"init: run {run_name!r} has no checkpoint")
        step = step or pointer.read_text().strip()
        folder = run / CHECKPOINTS / step
        if not STEP_RE.fullmatch(step) or not (folder / "model.safetensors").is_file():
            raise JobError(f"init: run {run_name!r} has no checkpoint {step!r}")
        self.data.inside(folder, what=f"init: checkpoint {f'{run_name}/{step}'!r}")
        trained = _read_json(folder / "config.json") or {}
        if trained.get("stage") != 1:
            raise JobError(
                f"init: {run_name}/{step} is a stage-{trained.get('stage')} checkpoint, not stage 1"
            )
        return folder

    # ---- state --------------------------------------------------------------------------------------------

    def jobs(self) -> list[Job]:
        """Every run under DATA/runs, newest first: running, finished, failed, cancelled and external ones."""
        with self._lock:
            found = [self._job(name) for name in self.data.names("runs")]
        return sorted(found, key=lambda job: (job.started_at or 0.0, job.name), reverse=True)

    def job(self, name: str) -> Job:
        with self._lock:
            return self._job(name)

    def progress(self, name: str) -> Progress:
        """Step, ETA, throughput and the latest losses, from what metrics.jsonl holds by now."""
        with self._lock:
            job = self._job(name)
            metrics = self._read_metrics(job.run)
        step = int(metrics.last.get("step", 0))
        rates = [r["samples_per_s"] for r in metrics.recent if r.get("samples_per_s")]
        eta = None
        if job.status == "running" and job.steps is not None and len(metrics.recent) >= 2:
            first, last = metrics.recent[0], metrics.recent[-1]
            dt, ds = last["time"] - first["time"], last["step"] - first["step"]
            if dt > 0 and ds > 0:
                eta = max(0.0, (job.steps - step) * dt / ds)
        elapsed = None
        if job.started_at is not None:
            elapsed = (job.ended_at or time.time()) - job.started_at
        return Progress(
            name=job.name,
            status=job.status,
            step=step,
            steps=job.steps,
            eta_s=eta,
            samples_per_s=sum(rates) / len(rates) if rates else None,
            losses={k: float(v) for k, v in metrics.last.items() if _is_loss(k)},
            exit_code=job.exit_code,
            elapsed_s=elapsed,
        )

    def curves(self, name: str) -> dict[str, list[tuple[int, float]]]:
        """(step, value) of "loss" and each "loss/<term>" so far (a copy: the UI may keep it)."""
        with self._lock:
            metrics = self._read_metrics(self._run(name))
            return {term: list(points) for term, points in metrics.series.items()}

    def log_tail(self, name: str, lines: int = 200) -> str:
        """The last `lines` lines of the run's train.log ("" before it has any)."""
        path = self._run(name) / LOG_FILE
        if path.is_symlink() and not path.resolve().is_relative_to(self.data.root):
            return f"({LOG_FILE} of run {name!r} leads outside the data root: not shown)"
        try:
            with path.open("rb") as f:
                end = f.seek(0, os.SEEK_END)
                start = end
                # read back in blocks until enough lines are in (at most 1 MiB: a log line can be a progress bar)
                while start > 0 and end - start < 1 << 20:
                    start = max(0, start - 65536)
                    f.seek(start)
                    if f.read(end - start).count(b"\n") > lines:
                        break
                f.seek(start)
                text = f.read(end - start).decode("utf-8", errors="replace")
        except FileNotFoundError:
            return ""
        # split on newlines only: a line redrawn with carriage returns (a progress bar) shows its last state
        kept = [line.rsplit("\r", 1)[-1] for line in text.removesuffix("\n").split("\n")]
        return "\n".join(kept[-lines:] if lines > 0 else [])

    def checkpoints(self, name: str) -> list[Checkpoint]:
        """The run's checkpoint folders, oldest first (the trainer keeps the last three)."""
        folder = self._run(name) / CHECKPOINTS
        latest = None
        with contextlib.suppress(OSError):
            latest = (folder / LATEST).read_text().strip()
        found = []
        for path in sorted(folder.glob("step_*")):
            match = STEP_RE.fullmatch(path.name)
            if not match or not path.is_dir() or not path.resolve().is_relative_to(self.data.root):
                continue  # not a checkpoint, or a symlink out of the data root
            try:  # the trainer may be deleting an old one right now
                files = [f.stat() for f in path.iterdir() if f.is_file()]
            except FileNotFoundError:
                continue
            found.append(
                Checkpoint(
                    name=path.name,
                    path=path,
                    step=int(match.group(1)),
                    size_bytes=sum(s.st_size for s in files),
                    saved_at=max((s.st_mtime for s in files), default=0.0),
                    latest=path.name == latest,
                )
            )
        return found

    # ---- cancelling ---------------------------------------------------------------------------------------

    def cancel(self, name: str) -> Job:
        """Ask a running job to stop: SIGINT to its process group (the trainer saves a checkpoint and exits
        130), SIGTERM and then SIGKILL if it is still there after the timeouts. Returns at once."""
        with self._lock:
            job = self._job(name)
            if job.status not in ACTIVE:
                raise JobError(f"run {name!r} is not running ({job.status})")
            if job.status == "running":
                record = _read_json(job.run / JOB_FILE) or {}
                if not _signal(record, signal.SIGINT):
                    return self._job(name)  # it ended a moment ago
                record |= {"status": "cancelling", "cancel_requested_at": time.time(), "signals": ["SIGINT"]}
                write_json_atomic(job.run / JOB_FILE, record)
            return self._job(name)  # which starts watching it

    def _watch(self, name: str) -> None:
        """Refresh a cancelling job every half second (escalating its signals, recording its end) whether or
        not anyone polls it. The caller holds the lock."""
        if name in self._watched:
            return
        self._watched.add(name)

        def tick() -> None:
            with self._lock:
                self._watched.discard(name)
                with contextlib.suppress(JobError, OSError):  # e.g. the run folder was deleted meanwhile
                    self._job(name)  # watches it again while it is still cancelling

        timer = threading.Timer(0.5, tick)
        timer.daemon = True
        timer.start()

    def _escalate(self, run: Path, record: dict[str, Any]) -> None:
        elapsed = time.time() - record["cancel_requested_at"]
        sent = record.setdefault("signals", [])
        for sig, after in (
            (signal.SIGTERM, self.term_after_s),
            (signal.SIGKILL, self.term_after_s + self.kill_after_s),
        ):
            if elapsed >= after and sig.name not in sent and _signal(record, sig):
                sent.append(sig.name)
                write_json_atomic(run / JOB_FILE, record)

    # ---- internals (the caller holds the lock) ------------------------------------------------------------

    def _run(self, name: str) -> Path:
        run = self.data.resolve("runs", name)
        if not run.is_dir():
            raise JobError(f"no run named {name!r} in {self.data.area('runs')}")
        return run

    def _job(self, name: str) -> Job:
        run = self._run(name)
        record = _read_json(run / JOB_FILE)
        if record is None:
            return Job(
                name=run.name, run=run, status="external", message="not launched from the app (no job.json)"
            )
        child = self._children.get(run)
        if child is not None and child.poll() is not None:  # reap it: an unreaped child is a zombie
            del self._children[run]
        # alive first, exit.json second: the wrapper writes exit.json before it exits, so a job seen dead
        # here has its exit.json on disk by now, if it will ever have one
        alive = record.get("pid_start") is not None and _process_start(record["pid"]) == record["pid_start"]
        ended = _read_json(run / EXIT_FILE)
        status, exit_code, message = _status(record, ended, alive)
        if status == "cancelling":
            self._escalate(run, record)
            self._watch(run.name)
        elif status != record.get("status"):  # the end, seen for the first time: job.json says it too
            record |= {"status": status, "exit_code": exit_code, "message": message}
            record["ended_at"] = (ended or {}).get("ended_at", time.time())
            write_json_atomic(run / JOB_FILE, record)
        return Job(
            name=run.name,
            run=run,
            status=status,
            message=message,
            preset=record.get("preset"),
            stage=record.get("stage"),
            steps=record.get("steps"),
            dataset=record.get("dataset"),
            init=record.get("init"),
            started_at=record.get("started_at"),
            ended_at=None if status in ACTIVE else record.get("ended_at"),
            exit_code=exit_code,
            pid=record.get("pid"),
            argv=tuple(record.get("argv", ())),
        )

    def _read_metrics(self, run: Path) -> _Metrics:
        metrics = self._metrics.setdefault(run, _Metrics())
        try:
            with (run / METRICS_FILE).open("rb") as f:
                if f.seek(0, os.SEEK_END) < metrics.offset:  # a new file (the run folder was replaced)
                    metrics = self._metrics[run] = _Metrics()
                f.seek(metrics.offset)
                chunk = f.read()
        except FileNotFoundError:
            return metrics
        metrics.offset += len(chunk)
        *lines, metrics.partial = (metrics.partial + chunk).split(b"\n")
        for line in lines:
            try:
                record = json.loads(line)
                step = int(record["step"])
            except (ValueError, KeyError, TypeError):
                continue  # not a metrics record; skip it rather than stop reading the run
            for key, value in record.items():
                if _is_loss(key) and isinstance(value, int | float):
                    metrics.series.setdefault(key, []).append((step, float(value)))
            metrics.last = record
            if isinstance(record.get("time"), int | float):
                metrics.recent.append(record)
        return metrics


def _status(
    record: dict[str, Any], ended: dict[str, Any] | None, alive: bool
) -> tuple[Status, int | None, str]:
    """(status, exit code, message) from job.json, exit.json and whether the job's process is alive."""
    cancelled = "cancel_requested_at" in record
    if ended is not None:
        code = int(ended["exit_code"])
        if code == 0:
            return "finished", code, "finished"
        if code == INTERRUPTED or cancelled:
            return (
                "cancelled",
                code,
                "cancelled" + (": a checkpoint was saved" if code == INTERRUPTED else ""),
            )
        what = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
        return "failed", code, f"failed ({what}): see train.log"
    if alive:
        return ("cancelling" if cancelled else "running"), None, "stopping" if cancelled else "training"
    if record.get("status") in ("finished", "failed", "cancelled"):
        return record["status"], record.get("exit_code"), record.get("message", record["status"])
    if cancelled:
        return "cancelled", None, f"cancelled: killed ({', '.join(record.get('signals', []))}), no exit code"
    return "failed", None, "the process ended without recording an exit code (killed?): see train.log"


def _is_loss(key: str) -> bool:
    return key == "loss" or key.startswith("loss/")


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _process_start(pid: int) -> int | None:
    """When the process `pid` started (clock ticks after boot), None if there is none or only its zombie.
    With the pid it names one process: a later one that reuses the pid started later."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) ": the name may hold spaces
    return None if fields[0] in ("Z", "X") else int(fields[19])


def _signal(record: dict[str, Any], sig: signal.Signals) -> bool:
    """Send `sig` to the job's process group if its leader is still the process we started; True if sent."""
    pid = record.get("pid")
    if not isinstance(pid, int) or record.get("pid_start") is None:
        return False
    if _process_start(pid) != record["pid_start"]:
        return False  # gone, or the pid now names someone else's process: never signal it
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        return False
    return True


def _run_and_record(args: list[str]) -> int:
    """`python -m web.train EXIT_FILE -- COMMAND...`: run COMMAND, then write its exit code to EXIT_FILE."""
    if len(args) < 3 or args[1] != "--":
        print("usage: python -m web.train EXIT_FILE -- COMMAND...", file=sys.stderr)
        return 2
    # outlive the signals a cancel sends the group, so that the trainer's exit code is written; a handler
    # (unlike SIG_IGN) is reset by exec, so the trainer still gets SIGINT as KeyboardInterrupt
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: None)
    try:
        code = subprocess.call(args[2:])
    except OSError as e:
        print(f"error: cannot start {args[2]}: {e}", file=sys.stderr)
        code = 127
    write_json_atomic(Path(args[0]), {"exit_code": code, "ended_at": time.time()})
    return 0


if __name__ == "__main__":
    sys.exit(_run_and_record(sys.argv[1:]))
