"""3Dconnexion SpaceMouse teleoperation through `pyspacemouse` (2.1.0, on easyhid/hidapi's hidraw backend).

The cap's six axes (each in [-1, 1]) become a TCP velocity, integrated into a target pose every control tick:

- a deadband per axis, rescaled so that motion starts from zero at the deadband's edge rather than jumping;
- full deflection moves at `max_speed_m_s` / turns at `max_rot_speed_rad_s` (the norm is capped too, so a
  diagonal push is not faster than a straight one);
- the pose is integrated from the measured pose whenever motion starts and held (neither integrated nor
  following the measurement) while the cap is released; it is clamped to `DEFAULT_WORKSPACE`, kept within a
  few centimetres of the measured pose (a blocked arm does not build up a target it would later jump to) and
  moved by a bounded step per tick; the arm driver clamps again;
- the buttons drive the gripper (held: close/open at `gripper_speed`; fixed: go to a position; toggle).

pyspacemouse's `read()` is non-blocking: it processes at most one HID report (translation, rotation and
buttons are separate reports on most models) and returns the SDK's own mutable `SpaceMouseState`, whose `t`
(seconds on `timeit.default_timer`) changes only when a report arrived. A reading thread drains it and keeps
a copy of the latest state with its host time. The device reports only while the cap is touched (a hand
never holds the raw counts still), so silence while the cap was deflected means the link stalled (a wireless
receiver out of range): after `stale_s` the input counts as released and the arm holds. An unplugged device
makes hidapi's read fail (easyhid raises `HIDException`); the next `next_command` raises `DeviceError`, and
the rig's control loop then emergency-stops the arm. With `reconnect`, the thread keeps trying to reopen the
device; teleop resumes only when the operator clears the emergency stop (`hold()`).

Axis convention: the device is opened with `AxisConvention.HID_Z_UP`, a right-handed frame seen by the
operator: x to the right, y away from the operator, z up; roll, pitch and yaw turn about x, y and z
(counter-clockwise positive). `axis_map` says which device axis drives each base (or tool) axis; see
`SpaceMouseConfig.axis_map`.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from collect.clock import now_ns
from collect.devices import ArmState, DeviceError, GripperState, Role, Stamp, StreamInfo, TeleopCommand
from collect.drivers import Found
from collect.kinematics import DEFAULT_WORKSPACE
from collect.teleop import GRIPPER_RANGE, axis_angle_matrix, rotate_toward, step_toward

if TYPE_CHECKING:
    from collect.config import BuildContext

SDK_AXES = ("x", "y", "z", "roll", "pitch", "yaw")  # the order of `SpaceMouseSample.axes`
GRIPPER_MODES = ("hold", "fixed", "toggle", "none")
FRAMES = ("base", "tool")
VENDOR_3DCONNEXION = 0x256F  # older models (SpaceNavigator, SpaceExplorer, SpacePilot) carry Logitech's 046d

UDEV_HINT = (
    "the hidraw udev rule for 3Dconnexion devices (/etc/udev/rules.d/99-spacemouse.rules with "
    'KERNEL=="hidraw*", ATTRS{idVendor}=="256f", MODE="0660", GROUP="plugdev", and the same line with 046d '
    "for the older Logitech-made models; then `sudo udevadm control --reload && sudo udevadm trigger` and "
    "replug) and that the user is in that group (`sudo usermod -aG plugdev $USER`, then log in again)"
)
HIDAPI_FIX = "install hidapi: `sudo apt-get install libhidapi-hidraw0` (pyspacemouse's easyhid loads it)"

_CONTROL_DT_S = 1.0 / 30.0  # the rig's control period
_MAX_TICK_S = 2.0 / 30.0  # the longest tick integrated: a late tick catches up once, a stall never jumps
_MAX_LEAD_M = 0.03  # how far the target may run ahead of the measured TCP
_MAX_LEAD_RAD = 0.25
_POLL_S = 0.002  # reading thread's sleep when no report is pending (the devices report at ~60-125 Hz)
_DRAIN = 64  # reports processed per wake-up at most


def parse_axis_map(text: str) -> tuple[np.ndarray, np.ndarray]:
    """Indices into `SDK_AXES` (6,) and signs (6,) of an `axis_map` such as "y,-x,z,pitch,-roll,yaw"."""
    entries = [e.strip() for e in text.split(",")]
    if len(entries) != 6:
        raise ValueError(
            f"needs 6 comma-separated entries (x, y, z, then the 3 rotations), got {len(entries)}"
        )
    indices, signs = [], []
    for i, entry in enumerate(entries):
        name = entry[1:].strip() if entry[:1] in ("+", "-") else entry
        allowed = SDK_AXES[:3] if i < 3 else SDK_AXES[3:]
        if name not in allowed:
            what = "translation" if i < 3 else "rotation"
            raise ValueError(f"entry {i + 1} ({entry!r}) must be a {what} axis: one of {', '.join(allowed)}")
        indices.append(SDK_AXES.index(name))
        signs.append(-1.0 if entry.startswith("-") else 1.0)
    if len(set(indices)) != 6:
        raise ValueError("each device axis may appear once")
    return np.array(indices), np.array(signs)


def apply_deadband(axes: np.ndarray, deadband: float) -> np.ndarray:
    """0 inside +-deadband, then rescaled to rise from 0 at its edge to +-1 at full deflection (no jump)."""
    a = np.clip(np.asarray(axes, dtype=float), -1.0, 1.0)
    return np.sign(a) * np.maximum(np.abs(a) - deadband, 0.0) / (1.0 - deadband)


@dataclass(frozen=True)
class SpaceMouseConfig:
    """A 3Dconnexion SpaceMouse as the teleop input: the cap moves the TCP, two buttons drive the gripper."""

    type: ClassVar[str] = "spacemouse"
    device: str = ""  # "" = the first SpaceMouse found; else a pyspacemouse name ("SpaceMouseCompact") or a
    #                   hidraw path ("/dev/hidraw3"); `vtam doctor` lists both
    deadband: float = 0.08  # per axis, in the [-1, 1] axis units; motion starts smoothly at its edge
    max_speed_m_s: float = 0.10  # TCP speed at full deflection
    max_rot_speed_rad_s: float = 0.8  # TCP turn rate at full twist/tilt
    frame: str = "base"  # "base": axes move along the base frame; "tool": along the TCP's own axes
    axis_map: str = "y,-x,z,pitch,-roll,yaw"  # the device axis (optionally negated) driving base (or tool)
    #   x, y, z, then rotations about x, y, z. The default suits an operator behind the arm looking along
    #   the base's +x (push away = +x, right = -y, lift = +z); facing the arm across the table use
    #   "-y,x,z,-pitch,roll,yaw". Keep each rotation the counterpart of its translation, same sign, so the
    #   tool turns the way the cap turns.
    gripper_mode: str = "hold"  # "hold": while close_button/open_button is held the gripper closes/opens
    #   at gripper_speed; "fixed": a press goes to gripper_closed/gripper_open; "toggle": each press of
    #   close_button toggles between them; "none": the buttons are ignored
    close_button: int = 0  # button index in the SDK's list (LEFT on the Compact, Wireless, SpaceNavigator)
    open_button: int = 1  # (RIGHT on those); `vtam doctor` lists each device's buttons in order
    gripper_speed: float = 600.0  # gripper units per second while a button is held ("hold")
    gripper_closed: float = 0.0  # "fixed"/"toggle" positions, gripper units (0 closed .. 850 open)
    gripper_open: float = 850.0
    stale_s: float = 0.5  # no HID report this long while the cap is deflected or a button held -> hold
    reconnect: bool = True  # keep reopening a lost device; teleop resumes once the stop is cleared

    def __post_init__(self) -> None:
        from collect.config import ConfigError

        def bad(key: str, problem: str) -> ConfigError:
            return ConfigError(f"SpaceMouse {key} = {getattr(self, key)!r}: {problem}")

        if not 0.0 <= self.deadband < 0.9:
            raise bad("deadband", "must be in [0, 0.9) (axis units; 0.05-0.15 suits most caps)")
        if not 0.0 < self.max_speed_m_s <= 1.0:
            raise bad("max_speed_m_s", "must be in (0, 1] m/s (0.05-0.25 for teleop)")
        if not 0.0 < self.max_rot_speed_rad_s <= 3.5:
            raise bad("max_rot_speed_rad_s", "must be in (0, 3.5] rad/s")
        if self.frame not in FRAMES:
            raise bad("frame", 'choose "base" (the base frame) or "tool" (the TCP frame)')
        try:
            parse_axis_map(self.axis_map)
        except ValueError as e:
            raise bad("axis_map", f'{e}; e.g. "y,-x,z,pitch,-roll,yaw"') from None
        if self.gripper_mode not in GRIPPER_MODES:
            raise bad("gripper_mode", f"choose one of {', '.join(GRIPPER_MODES)}")
        for key in ("close_button", "open_button"):
            if getattr(self, key) < 0:
                raise bad(key, "must be a button index >= 0")
        if self.gripper_mode in ("hold", "fixed") and self.close_button == self.open_button:
            raise bad("open_button", 'must differ from close_button (or use gripper_mode = "toggle")')
        if self.gripper_speed <= 0:
            raise bad("gripper_speed", "must be > 0 gripper units per second")
        for key in ("gripper_closed", "gripper_open"):
            if not GRIPPER_RANGE[0] <= getattr(self, key) <= GRIPPER_RANGE[1]:
                raise bad(
                    key, f"must be in [{GRIPPER_RANGE[0]:g}, {GRIPPER_RANGE[1]:g}] (0 closed, 850 open)"
                )
        if self.stale_s <= 0:
            raise bad("stale_s", "must be > 0 s")

    def build(self, role: Role, ctx: BuildContext) -> SpaceMouseTeleop:
        return SpaceMouseTeleop(role, self)


@dataclass(frozen=True)
class SpaceMouseSample:
    """The latest state the reading thread saw."""

    axes: np.ndarray  # (6,) x, y, z, roll, pitch, yaw in [-1, 1] (HID_Z_UP convention, before the deadband)
    buttons: tuple[int, ...]  # 1 while held, in the SDK's button order
    presses: tuple[int, ...]  # presses counted per button since open (a click between two ticks still counts)
    capture_ns: int  # the report's SDK time mapped onto the host clock
    receive_ns: int  # host time the reading thread took it
    seq: int  # reports seen since open


def _import_sdk() -> Any:
    try:
        import pyspacemouse
    except ImportError as e:
        raise DeviceError(
            f"SpaceMouse: cannot import pyspacemouse ({e}): install it with "
            "`pip install pyspacemouse==2.1.0` (the project pins it)"
        ) from e
    except OSError as e:  # easyhid dlopens hidapi while it is imported
        raise DeviceError(f"SpaceMouse: hidapi failed to load ({e}): {HIDAPI_FIX}") from e
    return pyspacemouse


def _listing(sdk: Any) -> dict[str, str]:
    """{hidraw path: pyspacemouse device name} of the supported devices plugged in."""
    try:
        return dict(sdk.get_connected_devices_by_path())
    except (RuntimeError, AttributeError, OSError) as e:
        # pyspacemouse turns easyhid's missing hidapi symbols (AttributeError) into this RuntimeError
        if isinstance(e, RuntimeError) and "HID API" not in str(e):
            raise DeviceError(f"SpaceMouse: listing the HID devices failed ({e}); check {UDEV_HINT}") from e
        raise DeviceError(f"SpaceMouse: hidapi is missing ({e}): {HIDAPI_FIX}") from e


def _readable(path: str) -> bool:
    return os.access(path, os.R_OK | os.W_OK)


def discover() -> list[Found]:
    """The 3Dconnexion devices plugged in ([] when none), each with what stops it from being opened.

    Raises `DeviceError` (with the fix) when pyspacemouse or hidapi is missing."""
    sdk = _import_sdk()
    listing = _listing(sdk)
    specs = sdk.get_device_specs()
    found: list[Found] = []
    for path, name in listing.items():
        spec = specs[name]
        buttons = ", ".join(f"{i} {b}" for i, b in enumerate(spec.button_names)) or "none"
        problems = (
            [] if _readable(path) else [f"{path} is not readable and writable by you: check {UDEV_HINT}"]
        )
        details = {"usb_id": f"{spec.vendor_id:04x}:{spec.product_id:04x}", "buttons": buttons}
        found.append(Found("spacemouse", name, path, details, problems))
    known = {(s.vendor_id, s.product_id) for s in specs.values()}
    unknown: set[tuple[str, int, int]] = set()
    for product, _manufacturer, vendor_id, product_id in sdk.get_all_hid_devices():
        if vendor_id == VENDOR_3DCONNEXION and (vendor_id, product_id) not in known:
            unknown.add((product or "3Dconnexion device", vendor_id, product_id))
    for product, vendor_id, product_id in sorted(unknown):
        usb_id = f"{vendor_id:04x}:{product_id:04x}"
        problem = (
            f"pyspacemouse {getattr(sdk, '__version__', '')} has no spec for {usb_id}: it cannot be opened "
            "(update pyspacemouse, or use a supported model)"
        )
        found.append(Found("spacemouse", product, usb_id, {"usb_id": usb_id}, [problem]))
    return found


class SpaceMouseTeleop:
    """The SpaceMouse as a `TeleopInput`: `next_command` integrates the cap's motion into a bounded target."""

    def __init__(
        self,
        role: Role,
        config: SpaceMouseConfig,
        *,
        clock: Callable[[], int] = now_ns,
        reconnect_interval_s: float = 1.0,
    ) -> None:
        self.role = role
        self.config = config
        self.name = f"SpaceMouse {config.device}" if config.device else "SpaceMouse"
        self._clock = clock
        self._reconnect_interval_s = reconnect_interval_s
        self._map_index, self._map_sign = parse_axis_map(config.axis_map)
        self._sdk: Any = None
        self._device: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sample: SpaceMouseSample | None = None
        self._lost: str | None = None  # why the input was lost; latched until hold() after a reconnect
        self._reconnected = False
        # control state, touched by the control thread and by hold() under the lock
        self._command_p: np.ndarray | None = None
        self._command_r: np.ndarray | None = None
        self._gripper: float | None = None
        self._last_tick_ns: int | None = None
        self._seen_presses: tuple[int, ...] = ()
        self._moving = False
        self._tick = 0

    # ---- Device --------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "teleop", 1.0 / _CONTROL_DT_S)]

    def open(self) -> None:
        self._sdk = _import_sdk()
        self._device = self._connect()
        with self._lock:
            self._lost, self._reconnected, self._sample = None, False, None
        self._stop.clear()
        self._thread = threading.Thread(target=self._read_loop, name=f"{self.role}-spacemouse", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_device()

    def latest(self) -> SpaceMouseSample | None:
        """The latest input state (for live views and tests); None before the first report."""
        with self._lock:
            return self._sample

    # ---- opening -------------------------------------------------------------------------------------------
    def _connect(self) -> Any:
        """Open the configured device through the SDK; `DeviceError` naming it and what to check otherwise."""
        sdk, want = self._sdk, self.config.device
        listing = _listing(sdk)
        connected = ", ".join(f"{n} at {p}" for p, n in listing.items()) or "none"
        if want.startswith("/"):
            matches = [(p, n) for p, n in listing.items() if os.path.realpath(p) == os.path.realpath(want)]
        else:
            matches = [(p, n) for p, n in listing.items() if n == want or not want]
        if not matches:
            what = f"SpaceMouse {want}" if want else "SpaceMouse"
            raise DeviceError(
                f"{what} not found (connected 3Dconnexion devices: {connected}): check that it is plugged in "
                f"(`lsusb` lists a 256f: or 046d: device), {UDEV_HINT}"
                + (", and devices.teleop.device (empty = the first found)" if want else "")
            )
        path, name = matches[0]
        label = f"SpaceMouse {name} at {path}"
        try:
            if want.startswith("/"):
                device = sdk.open_by_path(want, axis_convention=sdk.AxisConvention.HID_Z_UP)
            else:
                device = sdk.open(device=name, axis_convention=sdk.AxisConvention.HID_Z_UP)
        except (RuntimeError, ValueError, OSError, AttributeError) as e:
            cause = "no read/write permission on it" if not _readable(path) else "hidapi could not open it"
            raise DeviceError(f"{label} failed to open ({e}; {cause}): check {UDEV_HINT}") from e
        self.name = label
        n_buttons = len(device.info.button_names)
        close, open_ = self.config.close_button, self.config.open_button
        needed = {"hold": (close, open_), "fixed": (close, open_), "toggle": (close,)}
        missing = [b for b in needed.get(self.config.gripper_mode, ()) if b >= n_buttons]
        if missing:
            with contextlib.suppress(Exception):
                device.close()
            names = ", ".join(f"{i} {b}" for i, b in enumerate(device.info.button_names)) or "none"
            raise DeviceError(
                f"{label} has {n_buttons} button(s) ({names}); button {missing[0]} does not exist: set "
                'devices.teleop.close_button/open_button to existing ones or gripper_mode = "none"'
            )
        return device

    def _close_device(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            with contextlib.suppress(Exception):  # closing what was unplugged may fail; it is gone either way
                device.close()

    # ---- the reading thread --------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        presses: list[int] = []
        previous: tuple[int, ...] = ()
        last_t: float | None = None
        seq = 0
        while not self._stop.is_set():
            try:
                device = self._device
                if device is None or not device.connected:
                    raise DeviceError("the SDK reports the device closed")
                for _ in range(_DRAIN):
                    state = device.read()
                    if state.t == last_t or state.t < 0:  # t changes only when a report was processed
                        break
                    last_t = state.t
                    receive = self._clock()
                    buttons = tuple(int(b) for b in state.buttons)
                    if len(presses) < len(buttons):
                        presses += [0] * (len(buttons) - len(presses))
                    for i, b in enumerate(buttons):
                        if b and not (i < len(previous) and previous[i]):
                            presses[i] += 1
                    previous = buttons
                    seq += 1
                    sample = SpaceMouseSample(
                        axes=np.array([float(getattr(state, a)) for a in SDK_AXES]),
                        buttons=buttons,
                        presses=tuple(presses),
                        capture_ns=receive - int((time.perf_counter() - state.t) * 1e9),
                        receive_ns=receive,
                        seq=seq,
                    )
                    with self._lock:
                        self._sample = sample
            except Exception as e:  # hidapi's read fails once the device is unplugged
                if self._stop.is_set():
                    return
                self._on_lost(e)
                if not self.config.reconnect or not self._reopen():
                    return
                last_t, previous = None, ()
                continue
            self._stop.wait(_POLL_S)

    def _on_lost(self, error: Exception) -> None:
        message = (
            f"{self.name} was lost (read failed: {error}): check its USB cable and port (a wireless one: the "
            "receiver and the battery) and plug it back in"
            + ("; teleop resumes when the emergency stop is cleared" if self.config.reconnect else "")
        )
        with self._lock:
            self._lost, self._reconnected, self._sample = message, False, None
        self._close_device()

    def _reopen(self) -> bool:
        """Retry opening until it works (True) or the input is closed (False)."""
        while not self._stop.wait(self._reconnect_interval_s):
            try:
                device = self._connect()
            except DeviceError:
                continue
            self._device = device
            with self._lock:
                self._reconnected = True
            return True
        return False

    # ---- the control loop ----------------------------------------------------------------------------------
    def hold(self) -> None:
        """Hold the arm where it is measured at the next tick (the rig calls it when the stop is cleared)."""
        with self._lock:
            self._command_p = self._command_r = None
            self._last_tick_ns = None
            if self._lost is not None and self._reconnected:
                self._lost, self._reconnected = None, False
            if self._sample is not None:
                self._seen_presses = self._sample.presses  # presses made while stopped do nothing

    def set_gripper(self, value: float) -> None:
        """Set the gripper target from another control (the app's slider; `collect.rig.GripperInput`)."""
        with self._lock:
            self._gripper = float(np.clip(value, *GRIPPER_RANGE))

    def on_episode_start(self, index: int, seed: int, task: str) -> None:
        self.hold()
        with self._lock:
            self._gripper = None

    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand | None:
        with self._lock:
            if self._lost is not None:
                raise DeviceError(self._lost)
            if self._thread is None or not self._thread.is_alive():
                raise DeviceError(f"{self.name} is not being read (not opened, or its reading thread ended)")
            return self._step(arm, gripper, now_ns, self._sample)

    def _step(
        self, arm: ArmState, gripper: GripperState | None, now_ns: int, sample: SpaceMouseSample | None
    ) -> TeleopCommand:
        cfg = self.config
        self._tick += 1
        last, self._last_tick_ns = self._last_tick_ns, now_ns
        dt = 0.0 if last is None else min(max((now_ns - last) / 1e9, 0.0), _MAX_TICK_S)
        measured_p, measured_r = arm.tcp_position, arm.tcp_rotation
        if self._gripper is None:
            self._gripper = gripper.target if gripper is not None else GRIPPER_RANGE[1]
        if self._command_p is None or self._command_r is None:
            self._command_p, self._command_r = measured_p.copy(), measured_r.copy()
            self._moving = False
            self._seen_presses = sample.presses if sample is not None else ()

        axes, held, status = self._input(sample, now_ns)
        moving = bool(np.any(axes))
        if moving and not self._moving:  # motion starts from where the arm is, not from an old target
            self._command_p, self._command_r = measured_p.copy(), measured_r.copy()
        elif moving:  # a blocked arm must not leave the target far ahead of it
            lead = self._command_p - measured_p
            dist = float(np.linalg.norm(lead))
            if dist > _MAX_LEAD_M:
                self._command_p = measured_p + lead * (_MAX_LEAD_M / dist)
            self._command_r = rotate_toward(measured_r, self._command_r, _MAX_LEAD_RAD)
        self._moving = moving

        velocity = _capped(axes[:3] * cfg.max_speed_m_s, cfg.max_speed_m_s)
        spin = _capped(axes[3:] * cfg.max_rot_speed_rad_s, cfg.max_rot_speed_rad_s)
        rotation = self._command_r
        if cfg.frame == "tool":
            velocity, spin = rotation @ velocity, rotation @ spin
        desired_p = DEFAULT_WORKSPACE.clamp(self._command_p + velocity * dt)
        self._command_p = step_toward(self._command_p, desired_p, cfg.max_speed_m_s * _MAX_TICK_S)
        if moving:
            desired_r = _orthonormal(axis_angle_matrix(spin * dt) @ rotation)
            self._command_r = rotate_toward(rotation, desired_r, cfg.max_rot_speed_rad_s * _MAX_TICK_S)
        self._gripper = self._gripper_target(self._gripper, held, sample, dt)
        return TeleopCommand(
            stamp=Stamp(capture_ns=now_ns, receive_ns=now_ns, seq=self._tick),
            tcp_position=self._command_p.copy(),
            tcp_rotation=self._command_r.copy(),
            gripper=self._gripper,
            source="spacemouse",
            meta={"input": status},
        )

    def _input(self, sample: SpaceMouseSample | None, now_ns: int) -> tuple[np.ndarray, tuple[int, ...], str]:
        """Mapped, deadbanded axes (6,), the held buttons and "idle" / "active" / "stale"."""
        if sample is None:
            return np.zeros(6), (), "idle"
        shaped = apply_deadband(sample.axes, self.config.deadband)
        touched = bool(np.any(shaped)) or any(sample.buttons)
        if touched and now_ns - sample.receive_ns > self.config.stale_s * 1e9:
            return np.zeros(6), (), "stale"  # the link stalled mid-motion: hold rather than keep moving
        return shaped[self._map_index] * self._map_sign, sample.buttons, "active" if touched else "idle"

    def _gripper_target(
        self, current: float, held: tuple[int, ...], sample: SpaceMouseSample | None, dt: float
    ) -> float:
        cfg = self.config
        presses = sample.presses if sample is not None else ()
        new = [
            n - (self._seen_presses[i] if i < len(self._seen_presses) else 0) for i, n in enumerate(presses)
        ]
        self._seen_presses = presses

        def pressed(button: int) -> int:
            return new[button] if button < len(new) else 0

        def down(button: int) -> bool:
            return button < len(held) and bool(held[button])

        target = current
        if cfg.gripper_mode == "hold":
            target += cfg.gripper_speed * dt * (int(down(cfg.open_button)) - int(down(cfg.close_button)))
        elif cfg.gripper_mode == "fixed":
            if pressed(cfg.close_button):
                target = cfg.gripper_closed
            if pressed(cfg.open_button):
                target = cfg.gripper_open
        elif cfg.gripper_mode == "toggle" and pressed(cfg.close_button) % 2:  # 2 clicks in a tick cancel
            nearer_closed = abs(target - cfg.gripper_closed) < abs(target - cfg.gripper_open)
            target = cfg.gripper_open if nearer_closed else cfg.gripper_closed
        return float(np.clip(target, *GRIPPER_RANGE))


def _capped(v: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    return v if norm <= limit else v * (limit / norm)


def _orthonormal(r: np.ndarray) -> np.ndarray:
    """The rotation nearest to `r`: integrating many small turns must not let the matrix drift off SO(3)."""
    u, _, vt = np.linalg.svd(r)
    return np.asarray(u @ vt)
