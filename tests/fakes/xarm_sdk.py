"""A fake of `xarm-python-sdk` 1.18.4 (`xarm.wrapper.XArmAPI`) and the control box behind it.

It mimics what the driver can observe:
- return codes: set_* return a bare code, get_* return (code, value); 0 ok, -1 not connected, 1 the controller
  has an error, 3 no reply in time, 9 not ready to move (stopped or not enabled), -8 outside the SDK's joint range
  check. As in the SDK, non-motion calls map 1/2/9 to 0 (the error stays in the value), and
  get_gripper_position returns a bare 102 (not a tuple) when the gripper has a fault;
- `XArmAPI(ip, is_radian=..., do_not_open=..., report_type=...)`; `connect()` raises a bare Exception when the
  controller is unreachable; angles come as 7 values (the 7th 0 on an xArm6), poses in mm and rad (degrees
  without is_radian);
- the 'real' report stream: the control box's thread calls every registered report callback at ~100 Hz with the
  SDK's dict ('cartesian', 'joints', 'error_code', 'warn_code', 'state', ...). The stream carries no error codes:
  the dict holds the SDK's cached ones, which only get_err_warn_code() refreshes;
- modes and states: set_mode takes effect at set_state(0), which needs the motors enabled and no error; an error
  drops the arm to mode 0, state 4 until clean_error + motion_enable + set_mode + set_state(0); while the
  hardware emergency stop is pressed, clean_error leaves error 1 in place;
- motion: servo mode follows set_servo_angle_j targets at `joint_speed`; mode 7 solves IK for set_position;
  in mode 2 (free drive) only `hand_move()` (the operator's hand) moves the joints;
- the gripper's Modbus calls take `gripper_delay_s` each, and wait for `modbus_gate` when one is set;
- failures: inject_error(code), press_estop(), unplug() (the link closes), go_silent() (no reports, every call
  times out), command_delay_s or command_gate (a motion command in flight for that long, or until the
  test sets the gate: what a test controls, however slow the machine);
- a record of every motion command (`commands`), every call by name (`calls`) and every emergency stop.

`install(monkeypatch)` puts this module in sys.modules as `xarm` and `xarm.wrapper`; `controller(ip)` is the
control box at that IP (create it before the driver connects to configure it).
"""

from __future__ import annotations

import math
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from collect.geometry import rpy_matrix, transform
from collect.kinematics import HOME_JOINTS, JOINT_LIMITS, IKError, flange_pose, ik

GATE_TIMEOUT_S = (
    60.0  # a gated call gives up after this (a test that forgot to open its gate fails, not hangs)
)
NOT_CONNECTED, HAS_ERROR, TIMEOUT, NOT_READY, OUT_OF_RANGE, END_EFFECTOR_FAULT = -1, 1, 3, 9, -8, 102

CONTROLLERS: dict[str, FakeController] = {}
INSTANCES: list[XArmAPI] = []


def controller(ip: str) -> FakeController:
    if ip not in CONTROLLERS:
        CONTROLLERS[ip] = FakeController(ip)
    return CONTROLLERS[ip]


def install(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make `import xarm` / `from xarm.wrapper import XArmAPI` load this fake (undone by monkeypatch)."""
    module = sys.modules[__name__]
    monkeypatch.setitem(sys.modules, "xarm", module)
    monkeypatch.setitem(sys.modules, "xarm.wrapper", module)


def reset() -> None:
    """Disconnect everything and forget every controller (between tests)."""
    for api in list(INSTANCES):
        api.disconnect()
    for c in CONTROLLERS.values():
        c.join()
    INSTANCES.clear()
    CONTROLLERS.clear()


class ControlBoxPorts:
    """The control box's network face for the driver's reachability check: a command port that accepts, and a
    report port that pushes a report header to every client (`reporting=False`: another device that accepts
    connections but sends nothing)."""

    def __init__(self, *, reporting: bool = True) -> None:
        self.reporting = reporting
        self._servers = [socket.create_server(("127.0.0.1", 0)) for _ in range(2)]
        self.command_port, self.report_port = (srv.getsockname()[1] for srv in self._servers)
        self._stop = threading.Event()
        self._clients: list[socket.socket] = []
        self._thread = threading.Thread(target=self._serve, name="fake-xarm-ports", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        for srv in self._servers:
            srv.settimeout(0.02)
        while not self._stop.is_set():
            for k, srv in enumerate(self._servers):
                try:
                    client, _ = srv.accept()
                except OSError:
                    continue
                if k == 1 and self.reporting:
                    client.sendall(struct.pack(">I", 87) + bytes(83))  # a 'real' report's length header
                self._clients.append(client)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for sock in self._servers + self._clients:
            sock.close()


def _matrix_to_rpy(r: np.ndarray) -> tuple[float, float, float]:
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])


@dataclass
class Command:
    t: float  # time.monotonic() when the controller received it
    kind: str  # "servo_j" or "set_position"
    values: np.ndarray  # joints (6,) rad, or the pose [x, y, z mm, roll, pitch, yaw rad]
    kwargs: dict[str, Any] = field(default_factory=dict)


class FakeController:
    """The control box at one IP, shared by every XArmAPI connected to it."""

    def __init__(self, ip: str) -> None:
        self.ip = ip
        self.lock = threading.RLock()
        self.reachable = True
        self.joints: np.ndarray = np.zeros(7)
        self.joints[:6] = HOME_JOINTS
        self.target: np.ndarray = self.joints.copy()
        self.mode = 0
        self.requested_mode = 0
        self.state = 4  # powered on: stopped until enabled
        self.enabled = False
        self.error_code = 0
        self.warn_code = 0
        self.estop_pressed = False
        self.collision_sensitivity = 0
        self.teach_sensitivity = 0
        self.tcp_offset_m = 0.172  # the TCP offset set in UFACTORY Studio (the xArm Gripper's)
        self.version = "v2.4.101"
        self.sn = "XI130422C1F7E1"
        self.report_hz = 100.0
        self.joint_speed = 3.0  # rad/s: servo mode runs to the latest target at full speed
        self.command_delay_s = 0.0
        self.command_gate: threading.Event | None = None  # a motion command in flight until it is set
        self.gripper_delay_s = 0.01  # one Modbus transaction through the arm
        self.modbus_gate: threading.Event | None = None  # every Modbus call waits until it is set
        self.gripper_position = 850.0
        self.gripper_target = 850.0
        self.gripper_enabled = False
        self.gripper_mode: int | None = None
        self.gripper_speed = 0.0
        self.gripper_error = 0
        self.silent = False
        self.commands: list[Command] = []
        self.calls: list[str] = []
        self.emergency_stops: list[float] = []
        self.gripper_commands: list[tuple[float, dict[str, Any]]] = []
        self.connections: list[XArmAPI] = []
        self.reports = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ---- test controls ----------------------------------------------------------------------------------
    def inject_error(self, code: int) -> None:
        """A controller error: the arm stops (mode 0, state 4) until it is cleared and re-enabled."""
        with self.lock:
            self.error_code = code
            self.state = 4
            self.mode = self.requested_mode = 0
            self.target = self.joints.copy()

    def press_estop(self) -> None:
        with self.lock:
            self.estop_pressed = True
            self.enabled = False
            self.inject_error(1)

    def release_estop(self) -> None:
        with self.lock:
            self.estop_pressed = False

    def hand_move(self, joints: np.ndarray) -> bool:
        """The operator pushes the arm: it moves only in free drive (mode 2), and not while stopped."""
        with self.lock:
            if self.mode != 2 or self.state >= 4:
                return False
            self.joints[:6] = joints
            self.target = self.joints.copy()
            return True

    def unplug(self) -> None:
        """The link closes (cable out, control box off): the SDK disconnects and says so."""
        with self.lock:
            self.reachable = False
        for api in list(self.connections):
            api._drop()

    def go_silent(self) -> None:
        """The network stops delivering without closing: no reports, every call times out."""
        self.silent = True

    def motion_commands(self, kind: str = "servo_j") -> list[Command]:
        with self.lock:
            return [c for c in self.commands if c.kind == kind]

    # ---- the control box's loop -------------------------------------------------------------------------
    def attach(self, api: XArmAPI) -> None:
        with self.lock:
            self.connections.append(api)
            if self._thread is None:
                self._stop.clear()
                self._thread = threading.Thread(target=self._run, name=f"fake-xarm-{self.ip}", daemon=True)
                self._thread.start()

    def detach(self, api: XArmAPI) -> None:
        with self.lock:
            if api in self.connections:
                self.connections.remove(api)
            if not self.connections:
                self._stop.set()

    def join(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)

    def _run(self) -> None:
        period = 1.0 / self.report_hz
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            self._step(period)
            if self.silent:
                continue
            for api in list(self.connections):
                api._emit_report()
            self.reports += 1
        with self.lock:
            if self._thread is threading.current_thread():
                self._thread = None

    def _step(self, dt: float) -> None:
        with self.lock:
            if self.state >= 4 or self.error_code or not self.enabled or self.mode not in (1, 7):
                self.target = self.joints.copy()
            else:
                delta = self.target - self.joints
                scale = max(1.0, float(np.max(np.abs(delta))) / (self.joint_speed * dt))
                self.joints = self.joints + delta / scale
                self.state = 1 if np.max(np.abs(delta)) > 1e-6 else 2
            if self.gripper_enabled and not self.gripper_error:
                step = self.gripper_target - self.gripper_position
                self.gripper_position += float(np.clip(step, -15.0, 15.0))

    def pose(self) -> list[float]:
        """The controller's TCP pose: mm and rad."""
        with self.lock:
            tcp = flange_pose(self.joints[:6]) @ transform(np.eye(3), [0.0, 0.0, self.tcp_offset_m])
        roll, pitch, yaw = _matrix_to_rpy(tcp[:3, :3])
        x, y, z = (float(v) * 1000.0 for v in tcp[:3, 3])
        return [x, y, z, roll, pitch, yaw]


class XArmAPI:
    """The SDK's wrapper class, as the driver uses it."""

    def __init__(
        self, port: str | None = None, is_radian: bool = False, do_not_open: bool = False, **kwargs: Any
    ):
        self._port = port
        self._is_radian = is_radian
        self.kwargs = kwargs
        self.report_type = kwargs.get("report_type", "rich")
        self._controller = controller(port) if port else None
        self._connected = False
        self._report_callbacks: list[dict[str, Any]] = []
        self._connect_callbacks: list[Callable[[dict[str, bool]], None]] = []
        self._error_callbacks: list[Callable[[dict[str, int]], None]] = []
        self._error_code = 0  # the SDK's cached codes, refreshed by get_err_warn_code() only
        self._warn_code = 0
        self.callback_errors: list[BaseException] = []
        INSTANCES.append(self)
        if not do_not_open:
            self.connect()

    # ---- connection -------------------------------------------------------------------------------------
    @property
    def c(self) -> FakeController:
        assert self._controller is not None
        return self._controller

    def connect(self, port: str | None = None, **kwargs: Any) -> None:
        if self._connected:
            return
        if port is not None:
            self._port, self._controller = port, controller(port)
        if self._controller is None or not self._controller.reachable:
            raise Exception(f"can not connect to port/ip {self._port}")  # the SDK raises bare Exceptions
        self._connected = True
        self.c.attach(self)
        self._notify_error_warn()
        self._notify_connect(True, True)

    def disconnect(self) -> None:
        if not self._connected:
            return
        self._connected = False
        self.c.detach(self)
        self._notify_connect(False, False)

    def _drop(self) -> None:
        self.disconnect()

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def default_is_radian(self) -> bool:
        return self._is_radian

    @property
    def version(self) -> str:
        return self.c.version

    @property
    def mode(self) -> int:
        return self.c.mode

    @property
    def state(self) -> int:
        return self.c.state

    @property
    def error_code(self) -> int:
        return self._error_code

    @property
    def warn_code(self) -> int:
        return self._warn_code

    # ---- callbacks --------------------------------------------------------------------------------------
    def register_report_callback(
        self, callback: Any = None, report_cartesian: bool = True, **flags: bool
    ) -> bool:
        if not callable(callback):
            return False
        self._report_callbacks.append({"callback": callback, "cartesian": report_cartesian, **flags})
        return True

    def release_report_callback(self, callback: Any = None) -> bool:
        before = len(self._report_callbacks)
        self._report_callbacks = [
            item for item in self._report_callbacks if callback is not None and item["callback"] != callback
        ]
        return len(self._report_callbacks) < before

    def register_connect_changed_callback(self, callback: Any = None) -> bool:
        self._connect_callbacks.append(callback)
        return True

    def release_connect_changed_callback(self, callback: Any = None) -> bool:
        self._connect_callbacks = [
            cb for cb in self._connect_callbacks if callback is not None and cb != callback
        ]
        return True

    def register_error_warn_changed_callback(self, callback: Any = None) -> bool:
        self._error_callbacks.append(callback)
        return True

    def release_error_warn_changed_callback(self, callback: Any = None) -> bool:
        self._error_callbacks = [
            cb for cb in self._error_callbacks if callback is not None and cb != callback
        ]
        return True

    def _run_callback(self, callback: Callable[[Any], None], data: Any) -> None:
        try:
            callback(data)
        except Exception as e:  # the SDK logs a failing callback and carries on
            self.callback_errors.append(e)

    def _notify_connect(self, connected: bool, reported: bool) -> None:
        for cb in list(self._connect_callbacks):
            self._run_callback(cb, {"connected": connected, "reported": reported})

    def _notify_error_warn(self) -> None:
        for cb in list(self._error_callbacks):
            self._run_callback(cb, {"warn_code": self._warn_code, "error_code": self._error_code})

    def _emit_report(self) -> None:
        if not self._connected:
            return
        c = self.c
        with c.lock:
            angles = [float(a) for a in c.joints]
            state = c.state
        pose = c.pose()
        if not self._is_radian:
            angles = [math.degrees(a) for a in angles]
            pose = pose[:3] + [math.degrees(a) for a in pose[3:]]
        for item in list(self._report_callbacks):
            data: dict[str, Any] = {}
            if item.get("cartesian", True):
                data["cartesian"] = list(pose)
            if item.get("report_joints", True):
                data["joints"] = list(angles)
            if item.get("report_error_code", True):
                data["error_code"] = self._error_code
            if item.get("report_warn_code", True):
                data["warn_code"] = self._warn_code
            if item.get("report_state", True):
                data["state"] = state
            if item.get("report_mtable", True):
                data["mtable"] = [True] * 8
            if item.get("report_mtbrake", True):
                data["mtbrake"] = [True] * 8
            if item.get("report_cmd_num", True):
                data["cmdnum"] = 0
            self._run_callback(item["callback"], data)

    # ---- calls ------------------------------------------------------------------------------------------
    def _call(self, name: str, fn: Callable[[], Any], *, getter: bool = False) -> Any:
        if not self._connected:
            return (NOT_CONNECTED, None) if getter else NOT_CONNECTED
        c = self.c
        if c.silent:
            time.sleep(0.02)
            return (TIMEOUT, None) if getter else TIMEOUT
        with c.lock:
            c.calls.append(name)
        return fn()

    def get_version(self) -> tuple[int, str]:
        return self._call("get_version", lambda: (0, self.c.version), getter=True)

    def get_robot_sn(self) -> tuple[int, str]:
        return self._call("get_robot_sn", lambda: (0, self.c.sn), getter=True)

    def get_state(self) -> tuple[int, int]:
        return self._call("get_state", lambda: (0, self.c.state), getter=True)

    def get_err_warn_code(self, show: bool = False, lang: str = "en") -> tuple[int, list[int]]:
        def read() -> tuple[int, list[int]]:
            with self.c.lock:
                self._error_code, self._warn_code = self.c.error_code, self.c.warn_code
            return 0, [self._error_code, self._warn_code]

        return self._call("get_err_warn_code", read, getter=True)

    def clean_error(self) -> int:
        def clean() -> int:
            with self.c.lock:
                self.c.error_code = 1 if self.c.estop_pressed else 0
            return 0

        return self._call("clean_error", clean)

    def clean_warn(self) -> int:
        def clean() -> int:
            with self.c.lock:
                self.c.warn_code = 0
            return 0

        return self._call("clean_warn", clean)

    def motion_enable(self, enable: bool = True, servo_id: int | None = None) -> int:
        def apply() -> int:
            with self.c.lock:
                if not self.c.estop_pressed:
                    self.c.enabled = bool(enable)
            return 0

        return self._call("motion_enable", apply)

    def set_mode(self, mode: int = 0, detection_param: int = 0) -> int:
        def apply() -> int:
            with self.c.lock:
                self.c.requested_mode = mode
            return 0

        return self._call(f"set_mode({mode})", apply)

    def set_state(self, state: int = 0) -> int:
        def apply() -> int:
            c = self.c
            with c.lock:
                if state == 0:
                    if c.error_code == 0 and c.enabled:
                        c.state, c.mode = 2, c.requested_mode
                        c.target = c.joints.copy()
                elif state in (4, 6):
                    c.state = 4
                    c.target = c.joints.copy()
                elif state == 3:
                    c.state = 3
            return 0

        return self._call(f"set_state({state})", apply)

    def set_collision_sensitivity(self, value: int, wait: bool = True) -> int:
        def apply() -> int:
            if not 0 <= value <= 5:
                return 12
            self.c.collision_sensitivity = value
            return 0

        return self._call("set_collision_sensitivity", apply)

    def set_teach_sensitivity(self, value: int, wait: bool = True) -> int:
        def apply() -> int:
            if not 1 <= value <= 5:
                return 12
            self.c.teach_sensitivity = value
            return 0

        return self._call("set_teach_sensitivity", apply)

    def emergency_stop(self) -> None:
        """The SDK's software stop: set_state(4), retried for up to 3 s until the state reads 4."""
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            if self._connected and not self.c.silent:
                with self.c.lock:
                    self.c.calls.append("emergency_stop")
                    self.c.emergency_stops.append(time.monotonic())
                    self.c.state = 4
                    self.c.target = self.c.joints.copy()
                return
            time.sleep(0.1)

    def get_servo_angle(
        self, servo_id: int | None = None, is_radian: bool | None = None, is_real: bool = False
    ):
        rad = self._is_radian if is_radian is None else is_radian
        with self.c.lock:
            angles = [float(a) if rad else math.degrees(a) for a in self.c.joints]
        return self._call("get_servo_angle", lambda: (0, angles), getter=True)

    def get_position(self, is_radian: bool | None = None):
        rad = self._is_radian if is_radian is None else is_radian
        pose = self.c.pose()
        if not rad:
            pose = pose[:3] + [math.degrees(a) for a in pose[3:]]
        return self._call("get_position", lambda: (0, pose), getter=True)

    def _motion_code(self) -> int:
        c = self.c
        if c.error_code:
            return HAS_ERROR
        if c.state >= 4 or not c.enabled:
            return NOT_READY
        return 0

    def set_servo_angle_j(
        self,
        angles: list[float],
        speed: float | None = None,
        mvacc: float | None = None,
        mvtime: float | None = None,
        is_radian: bool | None = None,
        **kwargs: Any,
    ) -> int:
        rad = self._is_radian if is_radian is None else is_radian
        q = np.array([a if rad else math.radians(a) for a in angles], dtype=float)

        def send() -> int:
            for i in range(6):  # the SDK's own joint range check, before anything is sent
                if not JOINT_LIMITS[i, 0] <= q[i] <= JOINT_LIMITS[i, 1]:
                    return OUT_OF_RANGE
            c = self.c
            with c.lock:
                c.commands.append(Command(time.monotonic(), "servo_j", q[:6].copy()))
            if c.command_delay_s:
                time.sleep(c.command_delay_s)  # in flight
            if c.command_gate is not None:
                c.command_gate.wait(GATE_TIMEOUT_S)
            with c.lock:
                code = self._motion_code()
                if code == 0 and c.mode == 1:
                    c.target[:6] = q[:6]
            return code

        return self._call("set_servo_angle_j", send)

    def set_position(
        self,
        x: float | None = None,
        y: float | None = None,
        z: float | None = None,
        roll: float | None = None,
        pitch: float | None = None,
        yaw: float | None = None,
        radius: float | None = None,
        speed: float | None = None,
        mvacc: float | None = None,
        mvtime: float | None = None,
        relative: bool = False,
        is_radian: bool | None = None,
        wait: bool = False,
        timeout: float | None = None,
        **kwargs: Any,
    ) -> int:
        rad = self._is_radian if is_radian is None else is_radian
        values = [float(v if v is not None else 0.0) for v in (x, y, z, roll, pitch, yaw)]
        if not rad:
            values = values[:3] + [math.radians(a) for a in values[3:]]

        def send() -> int:
            c = self.c
            with c.lock:
                c.commands.append(
                    Command(
                        time.monotonic(), "set_position", np.array(values), {"speed": speed, "wait": wait}
                    )
                )
                code = self._motion_code()
                if code or c.mode != 7:
                    return code
                tcp = transform(rpy_matrix(*values[3:]), np.array(values[:3]) / 1000.0)
                flange = tcp @ transform(np.eye(3), [0.0, 0.0, -c.tcp_offset_m])
                try:
                    model = flange @ transform(np.eye(3), [0.0, 0.0, 0.172])  # the IK's TCP
                    c.target[:6] = ik(model, c.joints[:6])
                except IKError:
                    c.warn_code = 14  # "user instructions and parameters have no solution"
            return 0

        return self._call("set_position", send)

    # ---- the gripper (Modbus through the arm: every call is a slow round trip) --------------------------
    def _modbus(self, name: str, fn: Callable[[], Any], *, getter: bool = False) -> Any:
        def slow() -> Any:
            time.sleep(self.c.gripper_delay_s)
            if self.c.modbus_gate is not None:
                self.c.modbus_gate.wait(GATE_TIMEOUT_S)
            with self.c.lock:
                return fn()

        return self._call(name, slow, getter=getter)

    def set_gripper_enable(self, enable: bool, **kwargs: Any) -> int:
        def apply() -> int:
            self.c.gripper_enabled = bool(enable)
            return 0

        return self._modbus("set_gripper_enable", apply)

    def set_gripper_mode(self, mode: int, **kwargs: Any) -> int:
        def apply() -> int:
            self.c.gripper_mode = mode
            return 0

        return self._modbus("set_gripper_mode", apply)

    def set_gripper_speed(self, speed: float, **kwargs: Any) -> int:
        def apply() -> int:
            self.c.gripper_speed = speed
            return 0

        return self._modbus("set_gripper_speed", apply)

    def set_gripper_position(
        self,
        pos: float,
        wait: bool = False,
        speed: float | None = None,
        auto_enable: bool = False,
        timeout: float | None = None,
        **kwargs: Any,
    ) -> int:
        def apply() -> int:
            c = self.c
            c.gripper_commands.append((time.monotonic(), {"pos": pos, "wait": wait, **kwargs}))
            if c.gripper_error:
                return END_EFFECTOR_FAULT
            c.gripper_target = float(pos)
            return 0

        return self._modbus("set_gripper_position", apply)

    def get_gripper_position(self, **kwargs: Any) -> Any:
        def read() -> Any:
            if self.c.gripper_error:
                return END_EFFECTOR_FAULT  # a bare code, as the SDK returns here
            return 0, int(self.c.gripper_position)

        return self._modbus("get_gripper_position", read, getter=True)

    def get_gripper_err_code(self, **kwargs: Any) -> tuple[int, int]:
        return self._modbus("get_gripper_err_code", lambda: (0, self.c.gripper_error), getter=True)

    def clean_gripper_error(self, **kwargs: Any) -> int:
        def apply() -> int:
            self.c.gripper_error = 0
            return 0

        return self._modbus("clean_gripper_error", apply)
