"""Headless recording sessions: N timed episodes back to back (what `vtam record` runs).

Before recording, any episode a crash left behind in the output folder (its sidecar still says "recording",
or its MCAP has no footer) is recovered, so an interrupted session never leaves a broken file for later tools.
"""

from __future__ import annotations

import contextlib
import getpass
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from collect import __version__
from collect.clock import now_ns
from collect.config import RigConfig
from collect.devices import Device, DeviceError, Role, device_notes
from collect.files import folder_lock, write_json_atomic
from collect.recorder.episode import (
    EpisodeInfo,
    Outcome,
    episode_stem,
    read_sidecar,
    sidecar_path,
)
from collect.recorder.recorder import EpisodeResult, Recorder, RecorderSettings
from collect.recorder.recover import RecoveryError, RecoveryReport, is_complete, recover
from collect.rig import Rig
from collect.tactile_reference import SessionReferences, capture_frame


@runtime_checkable
class GroundTruth(Protocol):
    """A device that knows whether the task succeeded (the simulator does; a real rig asks the operator)."""

    def succeeded(self) -> bool: ...


TASK_DECIDED = ("success", "crushed", "dropped")
POST_TASK_S = 1.0  # a demo goes on this long after the sim decides the task (the arm moves off), then ends


class TaskEnd:
    """Ends a demonstration `after_s` after a device that knows the truth (the sim) decides the task, so a dataset
    holds no long idle tails (`vtam record`, the app's Autopilot and the benches share this rule).

    Without such a device (a real rig) it never ends an episode: the operator does.
    """

    def __init__(self, devices: Iterable[object], *, after_s: float = POST_TASK_S) -> None:
        judges = [d for d in devices if getattr(d, "can_judge", False) and hasattr(d, "task_outcome")]
        self._judge = judges[0] if judges else None
        self.after_s = after_s
        self.verdict: str | None = None
        self._since: float | None = None

    def reset(self) -> None:
        """A new episode: nothing decided yet."""
        self.verdict, self._since = None, None

    def due(self, now_s: float) -> bool:
        """Whether the episode should end now (`now_s` on the monotonic clock)."""
        if self._judge is None:
            return False
        if self._since is None:
            verdict = self._judge.task_outcome()
            if verdict in TASK_DECIDED:
                self.verdict, self._since = verdict, now_s
        return self._since is not None and now_s - self._since >= self.after_s

    def note(self, who: str = "recorder") -> str:
        return f"[{who}] ended {self.after_s:g} s after the sim decided the task ({self.verdict})"


@dataclass
class SessionPlan:
    out: Path
    episodes: int = 1
    seconds: float = 10.0
    task: str = "pick_place_chip"
    instruction: str = "pick up the chip and place it on the plate"
    operator: str = field(default_factory=getpass.getuser)
    seed: int = 0
    reset_seconds: float = 0.0
    calibrate_tactile: bool = False  # capture the no-contact tactile reference first, for every episode
    extra: dict[str, str] = field(default_factory=dict)


def recover_folder(folder: Path, *, log: Callable[[str], None] = print) -> list[RecoveryReport]:
    """Recover every interrupted episode in `folder`; returns what was done (nothing for clean folders)."""
    reports: list[RecoveryReport] = []
    if not folder.is_dir():
        return reports
    for mcap in sorted(folder.glob("*.mcap")):
        sidecar = read_sidecar(mcap)
        interrupted = sidecar is not None and sidecar.get("status") == "recording"
        if not interrupted and is_complete(mcap):
            continue
        try:
            report = recover_episode(mcap)
        except RecoveryError as e:
            log(f"cannot recover {mcap.name}: {e}")
            continue
        reports.append(report)
        log(f"recovered interrupted episode: {report.summary()}")
    return reports


def recover_episode(path: Path) -> RecoveryReport:
    """Repair one episode file in place (the original is kept aside) and mark its sidecar."""
    report = recover(path)
    sidecar = read_sidecar(path)
    if sidecar is not None and sidecar.get("status") == "recording":
        outcome = sidecar.get("outcome") or {}
        outcome.setdefault("success", None)
        outcome["stop_reason"] = "interrupted"
        outcome["notes"] = (
            outcome.get("notes", "") + "\n[recorder] recovered after the recorder was killed"
        ).strip()
        sidecar.update(status="recovered", outcome=outcome, recovery=report.summary())
        write_json_atomic(sidecar_path(path), sidecar)
    return report


def record_episodes(
    plan: SessionPlan,
    rig_config: RigConfig | None = None,
    settings: RecorderSettings | None = None,
    *,
    log: Callable[[str], None] = print,
) -> list[EpisodeResult]:
    """Record `plan.episodes` episodes of `plan.seconds` each into `plan.out`, one MCAP per episode."""
    rig_config = rig_config or RigConfig(seed=plan.seed)
    results: list[EpisodeResult] = []
    with folder_lock(plan.out, what="recording"):
        recover_folder(plan.out, log=log)
        _record(plan, rig_config, settings, results, log)
    return results


def _record(
    plan: SessionPlan,
    rig_config: RigConfig,
    settings: RecorderSettings | None,
    results: list[EpisodeResult],
    log: Callable[[str], None],
) -> None:
    with Rig(rig_config) as rig, Recorder(rig.streams(), settings) as recorder:
        rig.subscribe(recorder.sink)
        wait_until_live(rig)
        references = session_references(plan.out, rig, log, calibrate=plan.calibrate_tactile)
        judge = next((d for d in rig.devices.values() if isinstance(d, GroundTruth)), None)
        task_end = TaskEnd(rig.devices.values())
        for index in range(plan.episodes):
            rig.start_episode(index, seed=plan.seed * 100_003 + index, task=plan.task)
            path, missing = begin_episode(
                recorder,
                rig,
                references,
                plan.out,
                task=plan.task,
                instruction=plan.instruction,
                operator=plan.operator,
                rig_config=rig_config,
                index=index,
                extra={"kind": "demo", "index": str(index), "seed": str(plan.seed), **plan.extra},
                planned_seconds=plan.seconds,
            )
            if plan.calibrate_tactile and missing:  # no session reference could be taken: the old way
                _store_tactile_reference(rig, recorder, missing)
            log(f"[{index + 1}/{plan.episodes}] recording {path.name} for {plan.seconds:g} s")
            reason, notes = "completed", ""
            task_end.reset()
            try:
                deadline = time.monotonic() + plan.seconds
                while time.monotonic() < deadline and recorder.failure is None:
                    time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
                    silent = silent_streams(rig)
                    if silent:  # a device unplugged or stalled: keep what was recorded, marked
                        reason, notes = "device_error", silence_note(rig, silent)
                        break
                    if task_end.due(time.monotonic()):
                        notes = task_end.note()
                        break
            except KeyboardInterrupt:
                reason = "interrupted"
            success = judge.succeeded() if judge is not None else None
            notes = with_device_notes(notes, rig.devices)
            result = recorder.stop(Outcome(success=success, stop_reason=reason, notes=notes))
            results.append(result)
            log(episode_summary(result, rig.errors, device_notes(rig.devices)))
            if reason == "interrupted":
                raise KeyboardInterrupt
            if result.outcome.stop_reason in ("disk_full", "write_error", "device_error"):
                log("stopping the session: " + result.outcome.notes.splitlines()[-1])
                break
            if plan.reset_seconds > 0 and index + 1 < plan.episodes:
                time.sleep(plan.reset_seconds)


def begin_episode(
    recorder: Recorder,
    rig: Rig,
    references: SessionReferences,
    out: Path,
    *,
    task: str,
    instruction: str,
    operator: str,
    rig_config: RigConfig,
    index: int,
    extra: dict[str, str],
    planned_seconds: float,
) -> tuple[Path, list[str]]:
    """Start recording episode `index` into `out`: its file, its EpisodeInfo (with `extra`), the cameras'
    calibrations and the session's tactile references. Returns the file and the tactile streams that have no
    session reference."""
    start = now_ns()
    path = out / f"{episode_stem(task, start, index)}.mcap"
    info = EpisodeInfo(
        episode_id=uuid.uuid4().hex,
        task=task,
        instruction=instruction,
        operator=operator,
        rig=rig_config.to_dict(),
        software_version=__version__,
        start_time_ns=start,
        extra={**extra, **references.episode_extra()},
    )
    recorder.start(path, info, planned_seconds=planned_seconds, calibrations=rig.calibrations())
    return path, references.write_into(recorder)


def session_references(
    out: Path, rig: Rig, log: Callable[[str], None], *, calibrate: bool = False
) -> SessionReferences:
    """The recording set's no-contact tactile references: captured now with `calibrate_tactile` (nothing may
    touch the gel), else the ones stored with the set (if they fit this rig's devices); warnings are logged."""
    references = SessionReferences(out, rig)
    if calibrate and references.streams:
        try:
            for reference in references.capture(timeout_s=2.0):
                log(
                    f"captured the {reference.stream} no-contact reference on {reference.device}; "
                    "every episode of this session carries it"
                )
        except (DeviceError, OSError, ValueError) as e:
            log(f"warning: {e}; each episode stores its first tactile frame instead")
    else:
        for name, reference in references.usable().items():
            log(f"using the {name} reference stored with {out}, {reference.describe()}")
    for problem in references.problems():
        log(f"warning: {problem}")
    return references


def _store_tactile_reference(rig: Rig, recorder: Recorder, streams: list[str]) -> None:
    """The first tactile frame after the episode starts, stored as the calibration reference (the scene was
    just reset, the gripper is open: nothing touches the gel). A silent stream stores none."""
    for stream in streams:
        with contextlib.suppress(DeviceError):
            recorder.write_reference(stream, capture_frame(rig, stream, timeout_s=1.0))


SILENT_STREAM_S = 2.0  # a stream silent this long during a recording stops the episode (kept, marked)


def silent_streams(rig: Rig, timeout_s: float = SILENT_STREAM_S) -> list[str]:
    """The streams (teleop aside) whose newest sample was received more than `timeout_s` ago, or never."""
    now = now_ns()
    silent = []
    for stream in rig.streams():
        if stream.kind == "teleop":
            continue
        sample = rig.latest(stream.name)
        if sample is None or (now - sample.stamp.receive_ns) / 1e9 > timeout_s:
            silent.append(stream.name)
    return silent


def silence_note(rig: Rig, silent: list[str], *, who: str = "recorder") -> str:
    """Why an episode stopped early on silent streams, with each device's own error when it has one."""
    details = rig.error_summary()
    return f"[{who}] no data from {', '.join(silent)} for {SILENT_STREAM_S:g} s" + (
        f" ({details})" if details else ""
    )


def wait_until_live(rig: Rig, timeout_s: float = 10.0) -> None:
    """Every stream must deliver a first sample before recording starts; name the ones that do not."""
    deadline = time.monotonic() + timeout_s
    streams = [s.name for s in rig.streams() if s.kind != "teleop"]
    while time.monotonic() < deadline:
        if all(rig.latest(name) is not None for name in streams):
            return
        time.sleep(0.02)
    silent = [name for name in streams if rig.latest(name) is None]
    details = rig.error_summary()
    raise DeviceError(
        f"no data from {', '.join(silent)} after {timeout_s:.0f} s" + (f" ({details})" if details else "")
    )


def with_device_notes(notes: str, devices: dict[Role, Device]) -> str:
    """What the devices noted (a camera whose timestamps fell back to system time, a sensor below its rate, a
    controller warning), then an episode's outcome notes: the file says so, not only the screen. The notes'
    last line stays the reason the episode ended."""
    noted = [f"[{role}] {text}" for role, texts in device_notes(devices).items() for text in texts]
    return "\n".join(line for line in (*noted, notes) if line)


def episode_summary(
    result: EpisodeResult, errors: dict[str, str], notes: dict[str, list[str]] | None = None
) -> str:
    label = {None: "unlabelled", True: "success", False: "failure"}[result.outcome.success]
    lines = [
        f"saved {result.path.name}: {result.duration_s:.1f} s, {result.messages} messages, "
        f"{result.bytes / 2**20:.1f} MiB, {label}, stop -> ready {result.stop_to_ready_s * 1e3:.0f} ms",
        result.sync.format_table(),
    ]
    if result.outcome.stop_reason != "completed":
        lines.append(f"stopped: {result.outcome.stop_reason}. {result.outcome.notes}")
    lines += [f"device {role}: {err}" for role, err in errors.items()]
    lines += [f"note {role}: {note}" for role, texts in (notes or {}).items() for note in texts]
    return "\n".join(lines)
