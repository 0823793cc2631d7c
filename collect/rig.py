"""A running rig: its devices opened, each read by its own thread, and the 30 Hz teleoperation loop.

Samples fan out to subscribers (the recorder's `sink`, the app's live views) from the device threads;
subscribers must return at once. The latest sample of every stream is kept for whoever polls. Errors are kept
per device in plain words; a device that fails is retried, and the arm is stopped if the teleop loop cannot
run or the arm reports a fault (`Faulted`: releasing the stop is what re-enables it). Devices that drive the arm
(`ArmBound`, the free-drive input) are bound to it once everything is open. Use it as a context manager:

    with Rig(RigConfig()) as rig, Recorder(rig.streams()) as rec:
        rig.subscribe(rec.sink)
        ...
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol, runtime_checkable

from collect.clock import Ticker, now_ns
from collect.config import RigConfig
from collect.devices import (
    Arm,
    ArmState,
    Calibrated,
    CameraCalibration,
    Device,
    DeviceError,
    Gripper,
    GripperState,
    Role,
    Sample,
    StreamInfo,
    TeleopInput,
)

Subscriber = Callable[[str, Sample], None]


@runtime_checkable
class EpisodeAware(Protocol):
    """Devices that prepare for a new episode (the sim's scripted operator resets the scene)."""

    def on_episode_start(self, index: int, seed: int, task: str) -> None: ...


@runtime_checkable
class Holdable(Protocol):
    """Teleop inputs that can drop their target and hold the arm where it is."""

    def hold(self) -> None: ...


@runtime_checkable
class GripperInput(Protocol):
    """Teleop inputs whose gripper target is set from a separate control (the app's slider and keys)."""

    def set_gripper(self, value: float) -> None: ...


@runtime_checkable
class ArmBound(Protocol):
    """Devices that work through the rig's arm (the free-drive input switches it to free drive). The rig binds
    them to its arm once every device is open; they release the arm in their own `close()`."""

    def bind(self, arm: Arm) -> None: ...


@runtime_checkable
class Faulted(Protocol):
    """Devices that keep streaming while they cannot do their job (an arm controller error, a lost link).

    `fault()` says what is wrong and what to do, or None. A faulted arm refuses motion commands until
    `resume()`, so the rig engages its emergency stop: the operator sees the fault, clears its cause and
    releases the stop, which is what re-enables the arm.
    """

    def fault(self) -> str | None: ...


class Rig:
    def __init__(self, config: RigConfig | None = None, *, control_hz: float = 30.0) -> None:
        self.config = config or RigConfig()
        self.control_hz = control_hz
        self.devices: dict[Role, Device] = self.config.build()
        self._subscribers: list[Subscriber] = []
        self._latest: dict[str, Sample] = {}
        self.errors: dict[str, str] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._stack = contextlib.ExitStack()
        self.teleop_enabled = threading.Event()
        self.teleop_enabled.set()
        self._halting = threading.RLock()  # a stop and a resume take turns, so the last one called wins
        self._driver: TeleopInput | None = None  # drives the arm instead of the teleop input (a policy)

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def __enter__(self) -> Rig:
        try:
            for role, device in self.devices.items():
                try:
                    device.open()
                except DeviceError:
                    raise
                except Exception as e:
                    raise DeviceError(f"{role} device {device.name} failed to open: {e}") from e
                self._stack.callback(device.close)
            arm = self.devices.get("arm")
            for role, device in self.devices.items():
                if isinstance(device, ArmBound):
                    if not isinstance(arm, Arm):
                        raise DeviceError(f"{role} device {device.name} drives the arm; the rig has none")
                    device.bind(arm)
            self._stack.callback(self._join)
            for role, device in self.devices.items():
                if hasattr(device, "read"):
                    t = threading.Thread(
                        target=self._read_loop, args=(role, device), name=f"rig-{role}", daemon=True
                    )
                    self._threads.append(t)
            if "teleop" in self.devices and "arm" in self.devices:
                self._threads.append(
                    threading.Thread(target=self._control_loop, name="rig-control", daemon=True)
                )
            for t in self._threads:
                t.start()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is not None:
            self.emergency_stop()
        self._stop.set()
        self._stack.close()

    def _join(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)

    # ---- data out -----------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        return [s for d in self.devices.values() for s in d.streams()]

    def calibrations(self) -> dict[str, CameraCalibration]:
        """The intrinsics (and measured pose) of every opened camera that knows them, by its stream name; the
        recorder writes them into each episode."""
        out: dict[str, CameraCalibration] = {}
        for device in self.devices.values():
            if isinstance(device, Calibrated):
                calibration = device.calibration()
                if calibration is not None:
                    out[device.streams()[0].name] = calibration
        return out

    def subscribe(self, subscriber: Subscriber) -> None:
        self._subscribers.append(subscriber)

    def unsubscribe(self, subscriber: Subscriber) -> None:
        with contextlib.suppress(ValueError):
            self._subscribers.remove(subscriber)

    def latest(self, stream: str) -> Sample | None:
        return self._latest.get(stream)

    def _publish(self, stream: str, sample: Sample) -> None:
        self._latest[stream] = sample
        for subscriber in tuple(self._subscribers):
            subscriber(stream, sample)

    # ---- control ------------------------------------------------------------------------------------------
    def start_episode(self, index: int, *, seed: int, task: str) -> None:
        """Let every device that cares prepare for episode `index` of `task` (e.g. the sim places a new scene of
        that task from `seed`)."""
        for device in self.devices.values():
            if isinstance(device, EpisodeAware):
                device.on_episode_start(index, seed, task)

    def emergency_stop(self) -> None:
        """Stop the arm now and stop streaming teleop commands to it."""
        with self._halting:
            self.teleop_enabled.clear()
            arm = self.devices.get("arm")
            if isinstance(arm, Arm):
                with contextlib.suppress(Exception):
                    arm.stop()

    def resume(self) -> None:
        """Clear an emergency stop: the arm accepts commands again and teleop resumes from where it is. A stop
        still under way finishes first (else it would halt the arm after this, with the rig showing it running)."""
        with self._halting:
            arm = self.devices.get("arm")
            if isinstance(arm, Arm):
                arm.resume()
            teleop = self.devices.get("teleop")
            if isinstance(teleop, Holdable):
                teleop.hold()  # never resume toward a target set before the stop
            self.errors.pop("teleop", None)
            self.teleop_enabled.set()

    def drive(self, driver: TeleopInput | None) -> None:
        """Let `driver` (a policy's pilot) command the arm in place of the teleop input, from the next control
        tick, through the same arm limits; None hands the arm back to the teleop input, which holds where the
        arm is (never heads back to a target it had before)."""
        teleop = self.devices.get("teleop")
        if driver is None and self._driver is not None:
            if isinstance(teleop, Holdable):
                teleop.hold()
            grip = (
                self._latest.get(self.devices["gripper"].streams()[0].name)
                if "gripper" in self.devices
                else None
            )
            if isinstance(teleop, GripperInput) and isinstance(grip, GripperState):
                teleop.set_gripper(grip.target)  # keep what the policy holds in the gripper
        self._driver = driver

    @property
    def driver(self) -> TeleopInput | None:
        return self._driver

    def error_summary(self) -> str:
        """Every device's current error, "role: words; role: words" ("" when all is well)."""
        return "; ".join(f"{role}: {err}" for role, err in self.errors.items())

    @property
    def stopped(self) -> bool:
        return not self.teleop_enabled.is_set()

    # ---- threads ------------------------------------------------------------------------------------------
    def _read_loop(self, role: Role, device: Any) -> None:
        name = device.streams()[0].name
        faulted = isinstance(device, Faulted)
        backoff = 0.1
        while not self._stop.is_set():
            try:
                sample = device.read(timeout_s=1.0)
            except Exception as e:  # a failing driver is reported and retried; it never ends the loop
                if self._stop.is_set():
                    return
                self.errors[role] = str(e) if isinstance(e, DeviceError) else f"{device.name} failed: {e!r}"
                if faulted:
                    self._on_fault(role, device.fault())
                time.sleep(backoff)
                backoff = min(2.0, backoff * 2)
                continue
            backoff = 0.1
            fault = device.fault() if faulted else None
            if fault is None:
                self.errors.pop(role, None)
            else:
                self.errors[role] = fault
                self._on_fault(role, fault)
            self._publish(name, sample)

    def _on_fault(self, role: Role, fault: str | None) -> None:
        # a faulted arm takes commands again only through resume(): the emergency stop is how the operator
        # gets there (and it keeps the teleop from streaming at an arm that refuses)
        if fault is not None and role == "arm" and not self.stopped:
            self.emergency_stop()

    def _control_loop(self) -> None:
        teleop: TeleopInput = self.devices["teleop"]  # type: ignore[assignment]
        arm: Arm = self.devices["arm"]  # type: ignore[assignment]
        gripper: Gripper | None = self.devices.get("gripper")  # type: ignore[assignment]
        arm_stream = arm.streams()[0].name
        grip_stream = gripper.streams()[0].name if gripper is not None else ""
        teleop_stream = teleop.streams()[0].name
        ticker = Ticker(self.control_hz)
        while ticker.wait(self._stop):
            state = self._latest.get(arm_stream)
            if not isinstance(state, ArmState) or not self.teleop_enabled.is_set():
                continue
            grip = self._latest.get(grip_stream)
            source = self._driver or teleop
            try:
                command = source.next_command(
                    state, grip if isinstance(grip, GripperState) else None, now_ns()
                )
                if command is None:
                    continue
                if command.joints is not None:
                    sent = arm.command_joints(command.joints)
                else:
                    sent = arm.command_pose(command.tcp_position, command.tcp_rotation)
                if gripper is not None:
                    gripper.command(command.gripper)
            except Exception as e:  # losing the input must never leave the arm moving
                self.errors["teleop"] = f"{source.name} failed ({e}); the arm was stopped"
                self.emergency_stop()
                continue
            self._publish(teleop_stream, replace(command, sent_joints=sent))
