"""The operator's recording loop, held by the server: idle -> countdown -> recording -> review -> reset -> idle.

The session owns the running rig and the recorder for the app's whole life, so closing or reloading a tab
never touches an episode. An evaluation trial (web/evaluate.py's `TrialRun`) is a recording like any other,
into the set "eval", during which a policy drives the arm: the same states, review, keep and discard.

An episode a crash cut short (the app killed mid-recording) is recovered when its recording set is opened
again and offered for review first, like one just recorded: it was never reviewed. So is a trial, when the
Evaluate view opens the eval folder (`open_eval_folder`): it keeps its checkpoint, seed and trial number, and
keeping or discarding it rebuilds the results tables like any trial.

Every method that changes something takes the calling tab's id and checks, under one lock, that the tab holds
control and that the action is allowed in the current state: the page's disabled buttons are only a hint (any
websocket client can press any button). The emergency stop is the exception: every tab, watching or not, may
press it.
"""

from __future__ import annotations

import contextlib
import getpass
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from collect.config import RigConfig, TargetTeleopConfig
from collect.devices import DeviceError, Frame, device_notes
from collect.eval.protocol import write_tables
from collect.files import FolderLockedError, folder_lock
from collect.monitor import RigMonitor, StreamHealth
from collect.recorder.episode import Outcome, read_sidecar
from collect.recorder.recorder import EpisodeResult, Recorder, RecorderError, RecorderSettings
from collect.rig import GripperInput, Rig
from collect.session import (
    TaskEnd,
    begin_episode,
    recover_folder,
    silence_note,
    silent_streams,
    with_device_notes,
)
from collect.sim.state import WorldSnapshot
from collect.sim.world import SimWorld
from collect.tactile_reference import SessionReferences, TactileReference
from collect.teleop import TargetTeleop
from web.paths import DataRoot, check_name

if TYPE_CHECKING:
    from web.evaluate import TrialRun, TrialStatus

State = Literal["idle", "countdown", "recording", "review", "reset"]


class NotAllowed(RuntimeError):
    """The action is not allowed now (another tab holds control, or the state does not permit it)."""


@dataclass(frozen=True)
class Setup:
    """What the operator chose before recording."""

    recordings: str = "demos"  # recording set: DATA/recordings/<recordings>/ (a dataset is converted from it)
    task: str = "pick_place_chip"  # task name, in every episode and in the file names
    instruction: str = "pick up the chip and place it on the plate"  # the language instruction
    operator: str = field(default_factory=getpass.getuser)
    countdown_s: float = 3.0  # between Start and the first recorded frame (0: none)
    reset_s: float = 0.0  # pause after an episode is kept or discarded, to reset the scene
    max_seconds: float = 300.0  # an episode stops by itself after this long
    autopilot: bool = False  # the sim's scripted operator drives during recording (sim rig only)
    sound: bool = True  # a short tone in the page when a recording starts

    def __post_init__(self) -> None:
        # stored as typed, " demos" would be a second name for the folder "demos" (which this app holds)
        object.__setattr__(self, "recordings", check_name(self.recordings, what="recording set"))
        for name in ("task", "instruction", "operator"):
            object.__setattr__(self, name, str(getattr(self, name)).strip())
        if not self.task:
            raise ValueError("the task needs a name, e.g. pick_place_chip")
        if not self.instruction:
            raise ValueError("the task needs its language instruction, e.g. 'pick up the chip'")
        if not self.operator:
            raise ValueError("enter the operator's name")
        for name in ("countdown_s", "reset_s"):
            if not 0 <= getattr(self, name) <= 60:
                raise ValueError(f"{name.replace('_s', '')} must be between 0 and 60 seconds")
        if not 1 <= self.max_seconds <= 3600:
            raise ValueError("the maximum episode length must be between 1 s and 1 hour")


@dataclass(frozen=True)
class Review:
    """The episode just recorded, waiting for the operator's verdict."""

    path: Path
    duration_s: float
    counts: dict[str, int]
    stop_reason: str
    notes: str  # the recorder's own notes (why it stopped early), shown to the operator
    sim_success: bool | None  # the simulator's ground truth, when there is one
    sync_table: str
    success: bool | None = None  # the operator's label so far
    operator_notes: str = ""
    verdict: str | None = None  # an evaluation trial's: the sim's ("success", "crushed", "dropped"), if any


@dataclass(frozen=True)
class ReferenceStatus:
    """The recording set's no-contact tactile reference (the virtual force's zero), as the page shows it."""

    stream: str  # the tactile stream
    text: str  # e.g. "taken 12 min ago (2025-06-01 10:12) on usb-...-video-index0", or what happens if none
    problems: list[str]  # stale, other device, unreadable: each says what to do
    captured_ns: int | None  # of the reference in use; None when there is none


@dataclass(frozen=True)
class Status:
    """Everything a page shows, as one consistent snapshot."""

    state: State
    setup: Setup
    controller: str | None
    elapsed_s: float
    countdown_left_s: float
    reset_left_s: float
    counts: dict[str, int]
    episode: str | None  # file name being recorded
    review: Review | None
    estopped: bool
    errors: dict[str, str]  # per device, plain words
    health: list[StreamHealth]
    message: str  # the last notable event, for the page's banner
    episodes_in_set: int
    can_autopilot: bool
    version: int  # increases with every change of state, so pages redraw only when needed
    notes: dict[str, list[str]] = field(default_factory=dict)  # per device: what the operator should know
    tactile_reference: ReferenceStatus | None = None  # None: the rig has no tactile sensor
    trial: TrialStatus | None = None  # the evaluation trial recording or in review


class RecordSession:
    def __init__(
        self,
        data: DataRoot,
        rig_config: RigConfig,
        *,
        settings: RecorderSettings | None = None,
        setup: Setup | None = None,
    ) -> None:
        self.data = data.ensure()
        self.rig_config = rig_config
        self.settings = settings
        self._setup = setup or Setup()
        self._lock = threading.RLock()
        self._stack = contextlib.ExitStack()
        self._state: State = "idle"
        self._controller: str | None = None
        self._deadline = 0.0  # monotonic end of the countdown or reset period
        self._review: Review | None = None
        self._message = ""
        self._version = 0
        self._episode_index = 0
        self._folder_lock: contextlib.ExitStack | None = None
        self._references: SessionReferences | None = None  # the recording set's tactile references
        self._trial: TrialRun | None = None  # the evaluation trial recording or in review
        # the trials' folder and its lock, held from the first trial on (unless it is the recording set)
        self._eval_lock: tuple[Path, contextlib.ExitStack] | None = None
        self._listeners: list[Callable[[], None]] = []
        # interrupted episodes recovered when the recording set was opened, each waiting for its review
        self._recovered: list[Path] = []
        self._recovered_trial: TrialStatus | None = None  # the recovered episode in review is this trial
        self.rig: Rig
        self.recorder: Recorder
        self.monitor: RigMonitor
        self.last_result: EpisodeResult | None = None

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def __enter__(self) -> RecordSession:
        try:
            self.rig = self._stack.enter_context(Rig(self.rig_config))
            self.recorder = self._stack.enter_context(Recorder(self.rig.streams(), self.settings))
            self.monitor = RigMonitor(self.rig.streams())
            self.rig.subscribe(self.monitor.add)
            self.rig.subscribe(self.recorder.sink)
            self._task_end = TaskEnd(
                self.rig.devices.values()
            )  # an Autopilot demo ends soon after the verdict
            self._stack.callback(self._release_folder)
            self._stack.callback(self._release_eval_folder)
            self._use_folder(self._setup.recordings)
            self._next_scene()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            if self._state == "recording":
                self._finish(Outcome(stop_reason="stopped", notes="[app] the app was closed while recording"))
        self._stack.close()

    def on_change(self, listener: Callable[[], None]) -> None:
        """Call `listener` (no arguments, must return at once) after every change of state."""
        self._listeners.append(listener)

    @property
    def teleop(self) -> TargetTeleop | None:
        device = self.rig.devices.get("teleop")
        return device if isinstance(device, TargetTeleop) else None

    # ---- control of the session by one tab ------------------------------------------------------------------
    def claim(self, client: str, *, force: bool = False) -> bool:
        """Take control if nobody holds it (or `force`); returns whether `client` now holds it."""
        with self._lock:
            if self._controller is None or force or self._controller == client:
                if self._controller != client:
                    self._controller = client
                    self._changed(f"control taken by {client}" if force else "")
                return True
            return False

    def release(self, client: str) -> None:
        """`client` gives up control (its tab closed): the arm holds where it is."""
        with self._lock:
            if self._controller == client:
                self._controller = None
                if self.teleop is not None:
                    self.teleop.hold()
                self._changed()

    def require(self, client: str, *states: State) -> None:
        """Refuse (NotAllowed) unless `client` holds control and the session is in one of `states` (any if none)."""
        with self._lock:
            self._require(client, *states)

    def _require(self, client: str, *states: State) -> None:
        if self._controller != client:
            raise NotAllowed("this tab is watching: press 'Take control' first")
        if states and self._state not in states:
            raise NotAllowed(f"not possible while {self._state}")

    def _require_devices(self) -> None:
        """Refuse to start while a device that was streaming has gone silent (unplugged): the episode would
        stop again at once. Streams that have not delivered yet (the rig is still starting) are let through."""
        lost = [name for name in silent_streams(self.rig) if self.rig.latest(name) is not None]
        if lost:
            details = self.rig.error_summary()
            raise NotAllowed(
                f"no data from {', '.join(lost)}"
                + (f" ({details})" if details else "")
                + ": reconnect it and wait until Devices shows it streaming again"
            )

    # ---- the loop -----------------------------------------------------------------------------------------
    def configure(self, client: str, **changes: object) -> Setup:
        """Change the setup (only between episodes); a new recording set is locked for this app."""
        with self._lock:
            self._require(client, "idle")
            new = replace(self._setup, **changes)  # type: ignore[arg-type]  # validated by Setup itself
            if new.autopilot and not (self.teleop is not None and self.teleop.can_autopilot):
                raise NotAllowed("autopilot needs the simulated rig")
            if new.recordings != self._setup.recordings:
                self._use_folder(new.recordings)
            task_changed = new.task != self._setup.task
            self._setup = new
            if task_changed:
                self._next_scene()  # the sim lays out the new task's chip (its hidden physics) before Start
            self._changed()
            return new

    def start(self, client: str) -> None:
        with self._lock:
            self._require(client, "idle")
            if self.rig.stopped:
                raise NotAllowed("the emergency stop is engaged: release it first")
            self._require_devices()
            if self._setup.countdown_s > 0:
                self._state = "countdown"
                self._deadline = time.monotonic() + self._setup.countdown_s
                self._changed()
            else:
                self._begin()

    def stop(self, client: str) -> None:
        """Stop the recording (or cancel the countdown)."""
        with self._lock:
            self._require(client, "countdown", "recording")
            if self._state == "countdown":
                self._state = "idle"
                self._changed("countdown cancelled")
            elif self._trial is not None:
                self._finish(Outcome(stop_reason="stopped", notes="[eval] stopped by the operator"))
            else:
                self._finish(Outcome(stop_reason="completed"))

    def label(self, client: str, success: bool | None, notes: str | None = None) -> None:
        with self._lock:
            self._require(client, "review")
            assert self._review is not None
            self._review = replace(
                self._review,
                success=success,
                operator_notes=self._review.operator_notes if notes is None else notes,
            )
            self._changed()

    def keep(self, client: str) -> Path:
        """Write the label and notes into the episode's sidecar and go on to the next episode."""
        from dataset.curation import annotate, relabel

        with self._lock:
            self._require(client, "review")
            review = self._review
            assert review is not None
            relabel(review.path.parent, review.path.name, review.success)
            if review.operator_notes.strip():
                notes = "\n".join(x for x in (review.notes, review.operator_notes.strip()) if x)
                annotate(review.path.parent, review.path.name, notes=notes)
            self._write_tables()
            self._after_review(f"kept {review.path.name}")
            return review.path

    def discard(self, client: str) -> Path:
        """Move the episode to the recording set's trash (it can be restored from the Curate view)."""
        from dataset.curation import delete

        with self._lock:
            self._require(client, "review")
            review = self._review
            assert review is not None
            delete(review.path.parent, review.path.name)
            self._write_tables()
            self._after_review(f"discarded {review.path.name} (restorable from the trash)")
            return review.path

    def emergency_stop(self, client: str | None = None) -> None:
        """Stop the arm now. Any tab may press it; a recording in progress is stopped and kept for review."""
        self.rig.emergency_stop()
        with self._lock:
            who = f" by {client}" if client else ""
            if self._state == "recording":
                self._finish(Outcome(stop_reason="stopped", notes=f"[app] emergency stop{who}"))
            elif self._state == "countdown":
                self._state = "idle"
            self._changed(f"EMERGENCY STOP{who}: the arm is stopped")

    def resume(self, client: str) -> None:
        with self._lock:
            self._require(client)
            self.rig.resume()
            self._changed("emergency stop released")

    # ---- evaluation trials (web/evaluate.py builds them) --------------------------------------------------------
    def start_trial(self, client: str, trial: TrialRun) -> None:
        """Record an evaluation trial now (no countdown): `trial`'s policy drives until the sim's verdict, its
        time limit or Stop; then it waits for review like any episode."""
        with self._lock:
            self._require(client, "idle")
            if self.rig.stopped:
                raise NotAllowed("the emergency stop is engaged: release it first")
            self._require_devices()
            if self._lock_eval_folder(trial.folder) and self._review_recovered():  # a crash's trials first
                self._changed()
                raise NotAllowed(f"{self._message}; then start the next trial")
            self._trial = trial
            self._begin()
            if self._state != "recording":
                self._trial = None

    def pause_trial(self, client: str, paused: bool) -> None:
        """Pause (the arm holds where it is) or resume the policy of the trial being recorded."""
        with self._lock:
            self._running_trial(client).pause(paused)
            self._changed("trial paused: the arm holds" if paused else "trial resumed")

    def take_over(self, client: str) -> None:
        """Hand the arm from the policy to the operator's input (gizmo, keys) for the rest of the trial, which
        keeps recording; its notes say so."""
        with self._lock:
            trial = self._running_trial(client)
            trial.take_over(self.rig, self.recorder.elapsed_s())
            self._changed("taken over: you drive the arm; the trial keeps recording")

    def _running_trial(self, client: str) -> TrialRun:
        self._require(client, "recording")
        if self._trial is None:
            raise NotAllowed("no evaluation trial is running (this is a demonstration)")
        return self._trial

    # ---- the no-contact tactile reference --------------------------------------------------------------------
    def capture_tactile_reference(self, client: str) -> list[TactileReference]:
        """Store the tactile sensor's current frame as the recording set's no-contact reference (nothing may
        touch the gel): every episode recorded from now on carries it and the live force view zeroes on it."""
        with self._lock:
            self._require(client, "idle")
            references = self._references
            if references is None or not references.streams:
                raise NotAllowed("this rig has no tactile sensor")
            try:
                taken = references.capture(timeout_s=1.0)
            except (DeviceError, OSError, ValueError) as e:
                raise NotAllowed(f"no tactile reference taken: {e}") from e
            self._changed(
                f"tactile reference captured on {taken[0].device}: the episodes of "
                f"{self._setup.recordings} carry it from now on"
            )
            return taken

    def tactile_reference(self) -> TactileReference | None:
        """The reference the episodes get (and the live view should zero on), if one fits this rig."""
        with self._lock:
            usable = self._references.usable() if self._references is not None else {}
            return next(iter(usable.values()), None)

    def _reference_status(self) -> ReferenceStatus | None:
        references = self._references
        if references is None or not references.streams:
            return None
        stream = references.streams[0][0].name
        reference = references.usable().get(stream)
        if reference is not None:
            text, captured = reference.describe(), reference.captured_ns
        else:
            text = (
                "none for this recording set: the live view zeroes on its first frame and the converter picks "
                "contact-free frames; capture one with nothing touching the gel"
            )
            captured = None
        return ReferenceStatus(stream, text, references.problems(), captured)

    # ---- teleoperation (the gizmo, the keys and the gripper slider) ---------------------------------------
    def set_target(self, client: str, position: np.ndarray, rotation: np.ndarray | None = None) -> None:
        with self._lock:
            self._require(client)
            self._teleop().set_target(position, rotation)

    def nudge(self, client: str, delta: np.ndarray) -> None:
        with self._lock:
            self._require(client)
            self._teleop().nudge(delta)

    def set_gripper(self, client: str, value: float) -> None:
        with self._lock:
            self._require(client)
            # the target input (unless its autopilot drives), or any input with a gripper control of its own
            control = self._teleop() if self.teleop is not None else self.rig.devices.get("teleop")
            if not isinstance(control, GripperInput):
                raise NotAllowed("this rig's teleop input has no gripper control (see the rig config)")
            control.set_gripper(value)

    def _teleop(self) -> TargetTeleop:
        teleop = self.teleop
        if teleop is None:
            raise NotAllowed("this rig's teleop input is not the app's target input (see the rig config)")
        if teleop.autopilot:
            raise NotAllowed("the autopilot is driving; stop the recording to take over")
        return teleop

    # ---- time passes ----------------------------------------------------------------------------------------
    def tick(self) -> None:
        """Advance timers and react to the recorder and the devices; the app calls this ~10 times a second."""
        with self._lock:
            now = time.monotonic()
            if self._state == "countdown" and now >= self._deadline:
                self._begin()
            elif self._state == "recording":
                failure = self.recorder.failure
                silent = silent_streams(self.rig)
                if failure is not None:
                    self._finish(Outcome(stop_reason="stopped"))
                elif silent:
                    note = silence_note(self.rig, silent, who="app")
                    kinds = {s.name: s.kind for s in self.rig.streams()}
                    if any(kinds.get(name) == "arm" for name in silent):
                        self.rig.emergency_stop()  # never command an arm whose state cannot be seen
                    self._finish(Outcome(stop_reason="device_error", notes=note))
                    self._changed(
                        f"DEVICE LOST: {note.removeprefix('[app] ')}. Reconnect it and wait until Devices shows "
                        "it streaming again"
                        + (", then release the emergency stop" if self.rig.stopped else "")
                        + f"; {self._review.path.name if self._review else 'the episode'} is kept: review it"
                    )
                elif self._trial is not None and (ended := self._trial.check(self.rig)):
                    self._finish(ended)
                    if self._trial.failed:
                        self._changed(f"TRIAL STOPPED: {self._trial.ended}")
                elif self.rig.stopped:  # the rig stopped the arm itself (an arm fault, a lost teleop input)
                    details = self.rig.error_summary()
                    note = "[app] the rig stopped the arm" + (f" ({details})" if details else "")
                    self._finish(Outcome(stop_reason="device_error", notes=note))
                    self._changed(
                        f"EMERGENCY STOP by the rig: {details or 'see Devices'}. Fix the cause, then release the "
                        "emergency stop; the episode is kept: review it"
                    )
                elif self._trial is None and self._setup.autopilot and self._task_end.due(now):
                    self._finish(Outcome(stop_reason="completed", notes=self._task_end.note("app")))
                elif self.recorder.elapsed_s() >= self._setup.max_seconds:
                    self._finish(Outcome(stop_reason="completed", notes="[app] reached the maximum length"))
            elif self._state == "reset" and now >= self._deadline:
                self._state = "idle"
                self._changed()

    def status(self) -> Status:
        with self._lock:
            now = time.monotonic()
            recording = self._state == "recording"
            path = self.recorder.path if recording else None
            return Status(
                state=self._state,
                setup=self._setup,
                controller=self._controller,
                elapsed_s=self.recorder.elapsed_s() if recording else 0.0,
                countdown_left_s=max(0.0, self._deadline - now) if self._state == "countdown" else 0.0,
                reset_left_s=max(0.0, self._deadline - now) if self._state == "reset" else 0.0,
                counts=self.recorder.counts() if recording else {},
                episode=path.name if path is not None else None,
                review=self._review,
                estopped=self.rig.stopped,
                errors=dict(self.rig.errors),
                health=self.monitor.snapshot(),
                message=self._message,
                episodes_in_set=self._episode_index,
                can_autopilot=self.teleop is not None and self.teleop.can_autopilot,
                version=self._version,
                notes=device_notes(self.rig.devices),
                tactile_reference=self._reference_status(),
                trial=self._trial.status() if self._trial is not None else self._recovered_trial,
            )

    def objects(self) -> WorldSnapshot | None:
        """Where the chip and the plate are: only the simulator knows (None on a real rig)."""
        for device in self.rig.devices.values():
            world = getattr(device, "world", None)
            if isinstance(world, SimWorld):
                return world.snapshot()
        return None

    def latest(self, stream: str) -> Frame | None:
        sample = self.rig.latest(stream)
        return sample if isinstance(sample, Frame) else None

    # ---- internals (called with the lock held) ---------------------------------------------------------
    def _begin(self) -> None:
        setup, trial = self._setup, self._trial
        if trial is not None:  # the trial's own scene (the sim places it from the seed; the arm goes home)
            self.rig.start_episode(trial.number, seed=trial.seed, task=setup.task)
        assert self._references is not None  # the recording set's, held from __enter__ on
        demo = {"kind": "demo", "index": str(self._episode_index), "seed": str(self._seed())}
        try:
            path, _ = begin_episode(
                self.recorder,
                self.rig,
                self._references,
                trial.folder if trial is not None else self.data.resolve("recordings", setup.recordings),
                task=setup.task,
                instruction=setup.instruction,
                operator=setup.operator,
                rig_config=self.rig_config,
                index=trial.number if trial is not None else self._episode_index,
                extra=trial.extra() if trial is not None else demo,
                planned_seconds=trial.seconds if trial is not None else min(setup.max_seconds, 120.0),
            )
        except RecorderError as e:
            self._state = "idle"
            self._changed(f"cannot start recording: {e}")
            return
        if trial is not None:
            trial.begin(self.rig)
        elif setup.autopilot and self.teleop is not None:
            self.teleop.set_autopilot(True)
        self._task_end.reset()
        self._state = "recording"
        self._changed(f"recording {path.name}" + (f": {trial.describe()}" if trial is not None else ""))

    def _finish(self, outcome: Outcome) -> None:
        teleop = self.teleop
        if teleop is not None and teleop.autopilot:
            teleop.set_autopilot(False)
            teleop.hold()
        verdict = None
        if self._trial is not None:
            outcome = self._trial.end(self.rig, outcome)  # the operator's input has the arm again
            verdict = self._trial.verdict
            sim_success = None if not self._trial.sim else verdict == "success"
        else:
            sim_success = teleop.ground_truth() if teleop is not None else None
        outcome.notes = with_device_notes(outcome.notes, self.rig.devices)
        result = self.recorder.stop(outcome)
        self.last_result = result
        in_set = result.path.parent == self.data.resolve("recordings", self._setup.recordings)
        if in_set:  # a trial in the eval folder is not an episode of the recording set
            self._episode_index += 1
        self._review = Review(
            path=result.path,
            duration_s=result.duration_s,
            counts=result.counts,
            stop_reason=result.outcome.stop_reason,
            notes=result.outcome.notes,
            sim_success=sim_success,
            sync_table=result.sync.format_table(),
            success=sim_success,
            verdict=verdict,
        )
        self._state = "review"
        why = "" if result.outcome.stop_reason == "completed" else f" ({result.outcome.stop_reason})"
        self._changed(f"saved {result.path.name}: {result.duration_s:.1f} s{why}; review it")

    def _after_review(self, message: str) -> None:
        self._review = None
        self._trial = None
        self._recovered_trial = None
        if self._review_recovered():
            self._changed(f"{message}; {self._message}")
            return
        self._next_scene()
        if self._setup.reset_s > 0:
            self._state = "reset"
            self._deadline = time.monotonic() + self._setup.reset_s
        else:
            self._state = "idle"
        self._changed(message)

    def _seed(self) -> int:
        return self.rig_config.seed * 100_003 + self._episode_index

    def _next_scene(self) -> None:
        """The sim lays out the next episode's scene now, so the operator sees it before pressing Start."""
        self.rig.start_episode(self._episode_index, seed=self._seed(), task=self._setup.task)

    def _use_folder(self, name: str) -> None:
        folder = self.data.resolve("recordings", name)
        if self._eval_lock is not None and self._eval_lock[0] == folder:
            self._release_eval_folder()  # the set's own lock covers the trials' folder from now on
        stack = contextlib.ExitStack()
        try:
            stack.enter_context(folder_lock(folder, what="recording"))
        except FolderLockedError as e:
            raise NotAllowed(str(e)) from e
        recovered = _recover(folder)
        self._release_folder()
        self._folder_lock = stack
        self._references = SessionReferences(folder, self.rig)
        self._episode_index = len(list(folder.glob("*.mcap")))
        self._recovered = [*self._recovered, *recovered]
        self._review_recovered()

    def _review_recovered(self) -> bool:
        """Offer the next episode recovered after a crash for review (label, keep or discard) like one just
        recorded: it was never reviewed. Returns whether there was one."""
        from dataset.episode import EpisodeError, read_episode
        from web.evaluate import recovered_trial

        while self._recovered:
            path = self._recovered.pop(0)
            try:
                episode = read_episode(path)
            except (EpisodeError, OSError) as e:
                self._message = f"cannot review the recovered {path.name}: {e}; see it in Curate"
                continue
            start = int(episode.info.get("start_time_ns") or 0)
            last = max(
                (int(s.capture_ns[-1]) for s in episode.streams.values() if len(s.capture_ns)), default=0
            )
            outcome = episode.outcome
            recovery = (episode.sidecar or {}).get("recovery") or ""
            self._review = Review(
                path=path,
                duration_s=max(0.0, (last - start) / 1e9) if start else 0.0,
                counts={name: len(s.capture_ns) for name, s in episode.streams.items()},
                stop_reason=str(outcome.get("stop_reason") or "interrupted"),
                notes="\n".join(x for x in (str(outcome.get("notes") or ""), str(recovery)) if x),
                sim_success=None,
                sync_table="",
                success=outcome.get("success"),
            )
            extra = episode.info.get("extra")
            self._recovered_trial = recovered_trial(extra, self._review) if isinstance(extra, dict) else None
            self._state = "review"
            waiting = f" ({len(self._recovered)} more after it)" if self._recovered else ""
            what = "trial " if self._recovered_trial is not None else ""
            self._message = (
                f"recovered {what}{path.name}, interrupted by a crash: {self._review.duration_s:.1f} s "
                f"kept{waiting}; label it, then keep or discard it"
            )
            return True
        return False

    def _write_tables(self) -> None:
        """After a trial is kept or discarded: results.md and results.csv of its folder, rebuilt."""
        trial = self._trial is not None or self._recovered_trial is not None
        if trial and self._review is not None:
            write_tables(self._review.path.parent)

    def open_eval_folder(self, folder: Path) -> None:
        """Hold the trials' folder for this app (the Evaluate view opens it) and offer the trials a crash cut
        short for review, after any episode under review now. Another app holding it is no error here: the
        first trial asks again."""
        with self._lock:
            try:
                found = self._lock_eval_folder(folder)
            except NotAllowed:
                return
            if found and self._state == "idle" and self._review_recovered():
                self._changed()

    def _lock_eval_folder(self, folder: Path) -> list[Path]:
        """Hold the trials' folder for this app too (unless it is the recording set, already held); the trials
        it recovers there join the queue of those waiting for review, and are returned."""
        if folder == self.data.resolve("recordings", self._setup.recordings):
            return []
        if self._eval_lock is not None and self._eval_lock[0] == folder:
            return []
        stack = contextlib.ExitStack()
        try:
            stack.enter_context(folder_lock(folder, what="evaluation"))
        except FolderLockedError as e:
            raise NotAllowed(str(e)) from e
        found = _recover(folder)
        self._release_eval_folder()
        self._eval_lock = (folder, stack)
        self._recovered = [*self._recovered, *found]
        return found

    def _release_eval_folder(self) -> None:
        if self._eval_lock is not None:
            self._eval_lock[1].close()
            self._eval_lock = None

    def _release_folder(self) -> None:
        if self._folder_lock is not None:
            self._folder_lock.close()
            self._folder_lock = None

    def _changed(self, message: str = "") -> None:
        if message:
            self._message = message
        self._version += 1
        for listener in tuple(self._listeners):
            listener()


def _recover(folder: Path) -> list[Path]:
    """Recover the episodes a crash cut short in `folder`; returns those that need a review."""
    recovered = recover_folder(folder, log=lambda _line: None)
    return [r.path for r in recovered if not r.already_complete and read_sidecar(r.path)]


def app_rig(seed: int = 0) -> RigConfig:
    """The simulated rig, driven by the app's target input (with the scripted operator as autopilot)."""
    rig = RigConfig(seed=seed)
    return replace(rig, devices={**rig.devices, "teleop": TargetTeleopConfig()})
