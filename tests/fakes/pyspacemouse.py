"""A fake of `pyspacemouse` 2.1.0 and of the easyhid/hidapi layer under it, for the SpaceMouse driver's tests.

Install it with `monkeypatch.setitem(sys.modules, "pyspacemouse", fake)` after `fake.reset()`; plug devices in
with `fake.plug(...)` and script the operator's hand on the returned `FakeHid`. What it mimics of the SDK:

- `open(device=None, device_index=0, axis_convention=None, ...)`: RuntimeError("No connected or supported
  devices found.") with nothing plugged in, ValueError for an unknown name, RuntimeError("Device 'X' not
  found."), RuntimeError("Failed to open device") when hidapi's hid_open_path fails (the hidraw node is not
  readable: no udev rule); it prints "X found" like the SDK, and warns (DeprecationWarning) when no
  `axis_convention` is given, then uses the LEGACY axes. `open_by_path(path, ...)`: FileNotFoundError for a
  path with no device, ValueError for an unsupported one.
- `SpaceMouseDevice.read()`: non-blocking; it processes at most one pending HID report per call (translation,
  rotation and buttons are separate reports, as on the SpaceNavigator/Compact) and returns the same mutable
  `SpaceMouseState` every time, `t` being `timeit.default_timer()` of the last report (-1.0 before the first).
  While the cap is deflected (or touched, `noise` > 0) the device reports at `report_hz`; at rest it is silent.
  Closed, `read()` returns the unchanged state (the SDK does); unplugged, it raises
  `HIDException("Failed to read from HID device: -1")` (hidapi's hid_read returns -1).
- `get_connected_devices()`, `get_connected_devices_by_path()`, `get_all_hid_devices()`: from the devices
  plugged in; with `hidapi_missing` set they raise the SDK's RuntimeError("HID API is probably not installed...")
  (what easyhid's AttributeError on the missing hidapi symbols becomes).
The bus stands for /dev/hidraw*: a path is "there" when a plugged-in device has it.
"""

from __future__ import annotations

import random
import threading
import timeit
import warnings
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum

__version__ = "2.1.0"

AXIS_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
_SCALE = 350.0  # raw counts at full deflection (devices.toml's axis_scale)


class HIDException(Exception):
    """easyhid's exception (pyspacemouse.device re-raises it unchanged from read())."""


class AxisConvention(StrEnum):  # the SDK's is (str, Enum)
    LEGACY = "legacy"
    HID = "hid"
    HID_Z_UP = "hid_z_up"
    ROS = "ros"
    UNITY = "unity"


# output axis <- (HID axis, sign), from pyspacemouse.config_helpers._HID_TO_CONVENTION
_FROM_HID: dict[AxisConvention, dict[str, tuple[str, int]]] = {
    AxisConvention.HID: {a: (a, 1) for a in AXIS_NAMES},
    AxisConvention.LEGACY: {
        "x": ("x", 1),
        "y": ("y", -1),
        "z": ("z", -1),
        "roll": ("pitch", -1),
        "pitch": ("roll", -1),
        "yaw": ("yaw", 1),
    },
    AxisConvention.HID_Z_UP: {
        "x": ("x", 1),
        "y": ("y", -1),
        "z": ("z", -1),
        "roll": ("roll", 1),
        "pitch": ("pitch", -1),
        "yaw": ("yaw", -1),
    },
}


class ButtonState(list[int]):
    def __int__(self) -> int:
        return sum((b << i) for (i, b) in enumerate(reversed(self)))


@dataclass(slots=True)
class SpaceMouseState:
    t: float = -1.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    buttons: ButtonState = field(default_factory=lambda: ButtonState([]))


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    name: str
    vendor_id: int
    product_id: int
    button_names: tuple[str, ...]


# a few real entries of pyspacemouse's devices.toml
_SPECS = {
    "SpaceNavigator": DeviceInfo("SpaceNavigator", 0x046D, 0xC626, ("LEFT", "RIGHT")),
    "SpaceMouseCompact": DeviceInfo("SpaceMouseCompact", 0x256F, 0xC635, ("LEFT", "RIGHT")),
    "SpaceMouseWireless": DeviceInfo("SpaceMouseWireless", 0x256F, 0xC62E, ("LEFT", "RIGHT")),
    "SpaceMouseUSB": DeviceInfo("SpaceMouseUSB", 0x256F, 0xC641, ()),
}


def get_device_specs() -> dict[str, DeviceInfo]:
    return dict(_SPECS)


class FakeHid:
    """One HID device on the bus, and the operator's hand on it."""

    def __init__(
        self,
        name: str,
        path: str,
        *,
        vendor_id: int | None = None,
        product_id: int | None = None,
        product: str = "",
        readable: bool = True,
        report_hz: float = 125.0,
        noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        spec = _SPECS.get(name)
        self.name = name
        self.path = path
        self.vendor_id = vendor_id if vendor_id is not None else (spec.vendor_id if spec else 0)
        self.product_id = product_id if product_id is not None else (spec.product_id if spec else 0)
        self.product = product or name
        self.readable = readable
        self.plugged = True
        self.silent = False  # a wireless link that stopped delivering reports
        self.report_hz = report_hz
        self.noise = noise  # amplitude of the jitter of a lightly touched cap, in axis units
        self.opened = 0  # successful opens (reconnects included)
        self.convention: AxisConvention | None = None
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._deflection = dict.fromkeys(AXIS_NAMES, 0.0)  # HID_Z_UP: x right, y away, z up
        self._buttons = [0] * (len(spec.button_names) if spec else 0)
        self._queue: deque[tuple[str, dict[str, float] | list[int]]] = deque()
        self._last_periodic = 0.0

    # ---- the hand --------------------------------------------------------------------------------------
    def move(self, **axes: float) -> None:
        """Deflect the cap (HID_Z_UP axis units; axes not named return to 0)."""
        with self._lock:
            self._deflection = {a: float(axes.get(a, 0.0)) for a in AXIS_NAMES}
            self._queue_axes()

    def release(self) -> None:
        self.move()

    def press(self, button: int) -> None:
        with self._lock:
            self._buttons[button] = 1
            self._queue.append(("buttons", list(self._buttons)))

    def let_go(self, button: int) -> None:
        with self._lock:
            self._buttons[button] = 0
            self._queue.append(("buttons", list(self._buttons)))

    def click(self, button: int) -> None:
        self.press(button)
        self.let_go(button)

    def unplug(self) -> None:
        self.plugged = False

    def replug(self) -> None:
        with self._lock:
            self.plugged, self.silent = True, False
            self._queue.clear()
            self._deflection = dict.fromkeys(AXIS_NAMES, 0.0)
            self._buttons = [0] * len(self._buttons)

    # ---- reports ---------------------------------------------------------------------------------------
    def _queue_axes(self) -> None:
        values = dict(self._deflection)
        if self.noise:
            for a in AXIS_NAMES:
                values[a] += self._rng.uniform(-self.noise, self.noise)
        counts = {a: max(-1.0, min(1.0, round(v * _SCALE) / _SCALE)) for a, v in values.items()}
        self._queue.append(("translation", {a: counts[a] for a in AXIS_NAMES[:3]}))
        self._queue.append(("rotation", {a: counts[a] for a in AXIS_NAMES[3:]}))

    def _next_report(self) -> tuple[str, dict[str, float] | list[int]] | None:
        if not self.plugged:
            raise HIDException("Failed to read from HID device: -1")
        with self._lock:
            if self.silent:
                return None
            now = timeit.default_timer()
            touched = self.noise > 0 or any(self._deflection.values())
            if not self._queue and touched and now - self._last_periodic >= 1.0 / self.report_hz:
                self._last_periodic = now
                self._queue_axes()
            return self._queue.popleft() if self._queue else None


class SpaceMouseDevice:
    def __init__(self, info: DeviceInfo, hid: FakeHid, convention: AxisConvention) -> None:
        self._info = info
        self._hid: FakeHid | None = hid
        self._remap = _FROM_HID[convention]
        self._state = SpaceMouseState(buttons=ButtonState([0] * len(info.button_names)))

    def __enter__(self) -> SpaceMouseDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def info(self) -> DeviceInfo:
        return self._info

    @property
    def name(self) -> str:
        return self._info.name

    @property
    def connected(self) -> bool:
        return self._hid is not None

    def close(self) -> None:
        self._hid = None

    def read(self) -> SpaceMouseState:
        if self._hid is None:
            return self._state
        report = self._hid._next_report()
        if report is None:
            return self._state
        kind, values = report
        if kind == "buttons":
            assert isinstance(values, list)
            self._state.buttons[:] = values
        else:
            assert isinstance(values, dict)
            hid = _to_hid(values)
            for out, (source, sign) in self._remap.items():
                if source in hid:
                    setattr(self._state, out, sign * hid[source])
        self._state.t = timeit.default_timer()
        return self._state


def _to_hid(values: dict[str, float]) -> dict[str, float]:
    """HID_Z_UP values of one report -> raw HID axes (z down, y toward the operator)."""
    inverse = {src: (out, sign) for out, (src, sign) in _FROM_HID[AxisConvention.HID_Z_UP].items()}
    return {hid_axis: sign * values[out] for hid_axis, (out, sign) in inverse.items() if out in values}


# ---- the bus -----------------------------------------------------------------------------------------------
_bus: list[FakeHid] = []
hidapi_missing = False


def reset() -> None:
    global hidapi_missing
    _bus.clear()
    hidapi_missing = False


def plug(name: str = "SpaceMouseCompact", path: str = "/dev/hidraw0", **kwargs: object) -> FakeHid:
    hid = FakeHid(name, path, **kwargs)  # type: ignore[arg-type]
    _bus.append(hid)
    return hid


def _enumerate() -> list[FakeHid]:
    if hidapi_missing:
        raise RuntimeError(
            "HID API is probably not installed. See https://spacemouse.kubaandrysek.cz for details."
        )
    return [h for h in _bus if h.plugged]


def _supported(hid: FakeHid) -> str | None:
    for name, spec in _SPECS.items():
        if (hid.vendor_id, hid.product_id) == (spec.vendor_id, spec.product_id):
            return name
    return None


def get_connected_devices() -> list[str]:
    return [n for h in _enumerate() if (n := _supported(h)) is not None]


def get_connected_devices_by_path() -> dict[str, str]:
    return {h.path: n for h in _enumerate() if (n := _supported(h)) is not None}


def get_all_hid_devices() -> list[tuple[str, str, int, int]]:
    return [(h.product, "3Dconnexion", h.vendor_id, h.product_id) for h in _enumerate()]


def _open_hid(hid: FakeHid, name: str, convention: AxisConvention | None) -> SpaceMouseDevice:
    if convention is None:
        warnings.warn("AxisConvention.LEGACY is deprecated for built-in device specs", DeprecationWarning, 3)
        convention = AxisConvention.LEGACY
    if not hid.readable:  # hid_open_path returned NULL: easyhid's HIDException, re-raised as RuntimeError
        raise RuntimeError("Failed to open device")
    hid.opened += 1
    hid.convention = AxisConvention(convention)
    return SpaceMouseDevice(_SPECS[name], hid, AxisConvention(convention))


def open(
    callback: object = None,
    dof_callback: object = None,
    dof_callbacks: object = None,
    button_callback: object = None,
    button_callbacks: object = None,
    nonblocking: bool = True,
    device: str | None = None,
    device_index: int = 0,
    device_spec: DeviceInfo | None = None,
    axis_convention: AxisConvention | None = None,
) -> SpaceMouseDevice:
    if device is None:
        connected = get_connected_devices()
        if not connected:
            raise RuntimeError("No connected or supported devices found.")
        device = connected[0]
    if device not in _SPECS:
        raise ValueError(f"Unknown device: '{device}'. Available: {list(_SPECS)}")
    found = [h for h in _enumerate() if _supported(h) == device]
    if not found:
        raise RuntimeError(f"Device '{device}' not found.")
    hid = found[device_index if device_index < len(found) else 0]
    print(f"{device} found")
    return _open_hid(hid, device, axis_convention)


def open_by_path(
    path: str,
    callback: object = None,
    dof_callback: object = None,
    dof_callbacks: object = None,
    button_callback: object = None,
    button_callbacks: object = None,
    nonblocking: bool = True,
    device_spec: DeviceInfo | None = None,
    axis_convention: AxisConvention | None = None,
) -> SpaceMouseDevice:
    matches = [h for h in _enumerate() if h.path == str(path)]
    if not matches:
        raise FileNotFoundError(f"Device path '{path}' does not exist.")
    name = _supported(matches[0])
    if name is None:
        raise ValueError(f"Device at '{path}' is not a supported SpaceMouse.")
    print(f"{name} found at {path}")
    return _open_hid(matches[0], name, axis_convention)
